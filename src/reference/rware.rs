//! Replay of RWARE files (docs/reference-format.md): `rware-trajectory/1`
//! episodes and one-step case files, against [`RwareEnv`].

use std::collections::HashSet;

use serde::{Deserialize, Serialize};

use super::lines::{JsonLines, parse_as};
use super::{Mismatch, ReplayError, ReplayReport, StepLabel};
use crate::envs::rware::{Action, Cell, Delivery, RwareConfig, RwareEnv, RwareSpec, RwareState};

#[derive(Deserialize)]
struct LayoutJson {
    grid_height: usize,
    grid_width: usize,
    n_shelves: usize,
    shelf_home: Vec<Cell>,
    goals: Vec<Cell>,
    highways: Vec<String>,
}

#[derive(Deserialize)]
struct Header {
    config: RwareConfig,
    seed: u64,
    layout: LayoutJson,
    obs_dim: usize,
    initial_state: RwareState,
    initial_obs: Vec<Vec<f64>>,
}

/// One joint-action entry: a bare action, or `[action, bit_1, .., bit_m]`.
#[derive(Deserialize)]
#[serde(untagged)]
enum ActionEntry {
    Plain(u64),
    WithBits(Vec<u64>),
}

/// The fields a step line and a case line share.
#[derive(Deserialize)]
struct Transition {
    state_before: RwareState,
    actions: Vec<ActionEntry>,
    effective_actions: Vec<u8>,
    rewards: Vec<f64>,
    obs: Vec<Vec<f64>>,
    done: bool,
    truncated: bool,
    deliveries: Vec<Delivery>,
    state_after: RwareState,
}

#[derive(Deserialize)]
struct StepLine {
    t: u64,
    #[serde(flatten)]
    tr: Transition,
}

#[derive(Deserialize)]
struct EndLine {
    steps: u64,
    done: bool,
    total_rewards: Vec<f64>,
    deliveries: usize,
    pickups: usize,
    drops: usize,
    blocked_forwards: usize,
}

#[derive(Deserialize)]
struct CaseLine {
    name: String,
    config: RwareConfig,
    seed: u64,
    #[serde(flatten)]
    tr: Transition,
}

/// Compares the Rust env with the recording, collecting mismatches.
#[derive(Default)]
struct Checker {
    mismatches: Vec<Mismatch>,
    obs_buf: Vec<f32>,
    actions: Vec<Action>,
    bits: Vec<u8>,
}

fn show<T: Serialize>(v: &T) -> String {
    serde_json::to_string(v).unwrap_or_default()
}

impl Checker {
    fn differ(&mut self, at: &StepLabel, field: String, expected: String, got: String) {
        self.mismatches.push(Mismatch {
            step: at.clone(),
            field,
            expected,
            got,
        });
    }

    fn json<T: Serialize + PartialEq>(
        &mut self,
        at: &StepLabel,
        field: &str,
        expected: &T,
        got: &T,
    ) {
        if expected != got {
            self.differ(at, field.to_string(), show(expected), show(got));
        }
    }

    /// Bit-exact f64 comparison.
    fn floats(&mut self, at: &StepLabel, field: &str, expected: &[f64], got: &[f64]) {
        let same = expected.len() == got.len()
            && expected
                .iter()
                .zip(got)
                .all(|(a, b)| a.to_bits() == b.to_bits());
        if !same {
            self.differ(
                at,
                field.to_string(),
                format!("{expected:?}"),
                format!("{got:?}"),
            );
        }
    }

    fn state(&mut self, at: &StepLabel, prefix: &str, expected: &RwareState, got: &RwareState) {
        if expected.agents.len() != got.agents.len() {
            self.json(
                at,
                &format!("{prefix}.agents"),
                &expected.agents,
                &got.agents,
            );
        } else {
            for (i, (e, g)) in expected.agents.iter().zip(&got.agents).enumerate() {
                self.json(at, &format!("{prefix}.agents[{i}]"), e, g);
            }
        }
        if expected.shelves.len() != got.shelves.len() {
            self.json(
                at,
                &format!("{prefix}.shelves"),
                &expected.shelves,
                &got.shelves,
            );
        } else {
            for (i, (e, g)) in expected.shelves.iter().zip(&got.shelves).enumerate() {
                self.json(at, &format!("{prefix}.shelves[{i}]"), e, g);
            }
        }
        self.json(
            at,
            &format!("{prefix}.request_queue"),
            &expected.request_queue,
            &got.request_queue,
        );
        self.json(
            at,
            &format!("{prefix}.cur_steps"),
            &expected.cur_steps,
            &got.cur_steps,
        );
        self.json(
            at,
            &format!("{prefix}.cur_inactive_steps"),
            &expected.cur_inactive_steps,
            &got.cur_inactive_steps,
        );
        let (e, g) = (&expected.rng, &got.rng);
        if e.state != g.state {
            self.differ(
                at,
                format!("{prefix}.rng.state"),
                format!("{:#x}", e.state),
                format!("{:#x}", g.state),
            );
        }
        if e.inc != g.inc {
            self.differ(
                at,
                format!("{prefix}.rng.inc"),
                format!("{:#x}", e.inc),
                format!("{:#x}", g.inc),
            );
        }
        self.json(
            at,
            &format!("{prefix}.rng.has_uint32"),
            &u8::from(e.has_uint32),
            &u8::from(g.has_uint32),
        );
        self.json(
            at,
            &format!("{prefix}.rng.uinteger"),
            &e.uinteger,
            &g.uinteger,
        );
    }

    fn observations(&mut self, at: &StepLabel, expected: &[Vec<f64>], env: &RwareEnv) {
        self.obs_buf.resize(env.obs_len(), 0.0);
        for (i, exp) in expected.iter().enumerate() {
            env.observe_into(i, &mut self.obs_buf);
            let got: Vec<f64> = self.obs_buf.iter().map(|&v| f64::from(v)).collect();
            let same = exp.len() == got.len()
                && exp
                    .iter()
                    .zip(&got)
                    .all(|(a, b)| a.to_bits() == b.to_bits());
            if !same {
                // Name the first differing entry; the whole vectors would be unreadable.
                let j = exp
                    .iter()
                    .zip(&got)
                    .position(|(a, b)| a.to_bits() != b.to_bits())
                    .unwrap_or(0);
                self.differ(
                    at,
                    format!("obs[{i}][{j}]"),
                    format!("{:?}", exp.get(j)),
                    format!("{:?}", got.get(j)),
                );
            }
        }
    }

    /// Loads `state_before`, applies the actions once and compares every result field.
    fn transition(
        &mut self,
        at: &StepLabel,
        env: &mut RwareEnv,
        tr: &Transition,
        lines: &JsonLines,
        line: usize,
    ) -> Result<(), ReplayError> {
        let n = env.n_agents();
        let bits = env.spec().config.msg_bits;
        let obs_len = env.obs_len();
        if tr.actions.len() != n
            || tr.effective_actions.len() != n
            || tr.rewards.len() != n
            || tr.obs.len() != n
            || tr.obs.iter().any(|o| o.len() != obs_len)
        {
            return Err(lines.malformed(
                line,
                format!("actions, effective_actions, rewards and obs need {n} entries (obs of length {obs_len})"),
            ));
        }
        env.set_state(&tr.state_before).map_err(|e| {
            lines.malformed(
                line,
                format!("state_before is not a valid state for this config: {e}"),
            )
        })?;
        self.actions.clear();
        self.bits.clear();
        for (i, entry) in tr.actions.iter().enumerate() {
            let (code, msg): (u64, &[u64]) = match (entry, bits) {
                (ActionEntry::Plain(a), 0) => (*a, &[]),
                (ActionEntry::WithBits(v), m) if m > 0 && v.len() == m + 1 => (v[0], &v[1..]),
                _ => {
                    return Err(lines.malformed(
                        line,
                        format!(
                            "actions[{i}]: expected {}",
                            if bits == 0 {
                                "an int 0..4".to_string()
                            } else {
                                format!("[action, {bits} bits]")
                            }
                        ),
                    ));
                }
            };
            let action = Action::from_code(code).ok_or_else(|| {
                lines.malformed(line, format!("actions[{i}]: {code} is not an action 0..4"))
            })?;
            self.actions.push(action);
            for &b in msg {
                if b > 1 {
                    return Err(lines
                        .malformed(line, format!("actions[{i}]: message bit {b} is not 0 or 1")));
                }
                self.bits.push(b as u8);
            }
        }
        let outcome = env
            .step_with_messages(&self.actions, &self.bits)
            .map_err(|e| lines.malformed(line, e.to_string()))?;
        let effective: Vec<u8> = env.effective_actions().iter().map(|a| a.code()).collect();
        self.json(at, "effective_actions", &tr.effective_actions, &effective);
        self.floats(at, "rewards", &tr.rewards, env.rewards());
        self.observations(at, &tr.obs, env);
        self.json(at, "done", &tr.done, &outcome.done);
        self.json(at, "truncated", &tr.truncated, &false);
        if tr.deliveries.len() != env.deliveries().len() {
            self.json(at, "deliveries", &tr.deliveries, &env.deliveries().to_vec());
        } else {
            for (k, (e, g)) in tr.deliveries.iter().zip(env.deliveries()).enumerate() {
                self.json(at, &format!("deliveries[{k}]"), e, g);
            }
        }
        let after = env.state();
        self.state(at, "state_after", &tr.state_after, &after);
        Ok(())
    }
}

fn build_spec(
    config: &RwareConfig,
    lines: &JsonLines,
    line: usize,
) -> Result<RwareSpec, ReplayError> {
    config
        .build()
        .map_err(|e| lines.malformed(line, format!("the config cannot be built: {e}")))
}

/// Replays a `rware-trajectory/1` file whose header was already read.
pub(super) fn replay_trajectory(
    lines: &mut JsonLines,
    header_line: usize,
    header: serde_json::Value,
) -> Result<ReplayReport, ReplayError> {
    let file = lines.file().to_path_buf();
    let header: Header = parse_as(&file, header_line, header, "header")?;
    let spec = build_spec(&header.config, lines, header_line)?;
    let mut c = Checker::default();
    let at = StepLabel::Initial;

    // Static check (§5.2 step 2).
    let l = &spec.layout;
    c.json(
        &at,
        "layout.grid_height",
        &header.layout.grid_height,
        &l.height,
    );
    c.json(
        &at,
        "layout.grid_width",
        &header.layout.grid_width,
        &l.width,
    );
    c.json(
        &at,
        "layout.n_shelves",
        &header.layout.n_shelves,
        &l.n_shelves(),
    );
    c.json(
        &at,
        "layout.shelf_home",
        &header.layout.shelf_home,
        &l.shelf_home,
    );
    c.json(&at, "layout.goals", &header.layout.goals, &l.goals);
    c.json(
        &at,
        "layout.highways",
        &header.layout.highways,
        &l.highway_rows(),
    );
    c.json(&at, "obs_dim", &header.obs_dim, &spec.obs_len());
    let hl = &header.layout;
    if hl.n_shelves != hl.shelf_home.len()
        || hl.n_shelves != header.initial_state.shelves.len()
        || hl.highways.len() != hl.grid_height
        || hl.highways.iter().any(|r| r.len() != hl.grid_width)
        || header.initial_state.shelves != hl.shelf_home
    {
        return Err(lines.malformed(
            header_line,
            "layout is inconsistent (n_shelves, shelf_home, highways, initial shelves)".into(),
        ));
    }
    if header.initial_obs.len() != spec.n_agents()
        || header.initial_obs.iter().any(|o| o.len() != header.obs_dim)
    {
        return Err(lines.malformed(
            header_line,
            "initial_obs needs one obs_dim vector per agent".into(),
        ));
    }

    // Reset check (§5.2 step 3).
    let mut env = RwareEnv::new(spec, header.seed);
    c.state(&at, "initial_state", &header.initial_state, &env.state());
    c.observations(&at, &header.initial_obs, &env);

    // Steps (§5.2 step 4) and the end line's integrity (§3.8, §3.9).
    let n = env.n_agents();
    let mut prev_state = header.initial_state;
    let mut steps = 0u64;
    let mut last_done = false;
    let mut totals = vec![0.0f64; n];
    let (mut deliveries, mut pickups, mut drops, mut blocked) = (0usize, 0usize, 0usize, 0usize);
    loop {
        let (line_no, kind, value) = lines.next_record(header_line + steps as usize)?;
        match kind.as_str() {
            "step" => {
                let s: StepLine = parse_as(&file, line_no, value, "step")?;
                if last_done {
                    return Err(lines.malformed(line_no, "a step line follows a done step".into()));
                }
                if s.t != steps {
                    return Err(lines
                        .malformed(line_no, format!("step t = {} where {} was due", s.t, steps)));
                }
                if s.tr.state_before != prev_state || s.tr.state_before.cur_steps != s.t {
                    return Err(lines.malformed(
                        line_no,
                        "state_before differs from the previous state (or its cur_steps from t)"
                            .into(),
                    ));
                }
                c.transition(&StepLabel::Step(s.t), &mut env, &s.tr, lines, line_no)?;
                for (acc, r) in totals.iter_mut().zip(&s.tr.rewards) {
                    *acc += r;
                }
                deliveries += s.tr.deliveries.len();
                for i in 0..n {
                    let before = s.tr.state_before.agents[i].carrying;
                    let after = s.tr.state_after.agents.get(i).and_then(|a| a.carrying);
                    pickups += usize::from(before.is_none() && after.is_some());
                    drops += usize::from(before.is_some() && after.is_none());
                    let requested = match &s.tr.actions[i] {
                        ActionEntry::Plain(a) => *a,
                        ActionEntry::WithBits(v) => v[0],
                    };
                    blocked += usize::from(requested == 1 && s.tr.effective_actions[i] == 0);
                }
                last_done = s.tr.done;
                prev_state = s.tr.state_after;
                steps += 1;
            }
            "end" => {
                let e: EndLine = parse_as(&file, line_no, value, "end")?;
                let totals_match = e.total_rewards.len() == n
                    && e.total_rewards
                        .iter()
                        .zip(&totals)
                        .all(|(a, b)| a.to_bits() == b.to_bits());
                let problems: Vec<String> = [
                    (
                        e.steps != steps,
                        format!("end.steps {} but {steps} step lines", e.steps),
                    ),
                    (
                        e.done != last_done,
                        format!("end.done {} but the last step says {last_done}", e.done),
                    ),
                    (
                        !totals_match,
                        format!(
                            "end.total_rewards {:?} but the steps sum to {totals:?}",
                            e.total_rewards
                        ),
                    ),
                    (
                        e.deliveries != deliveries,
                        format!(
                            "end.deliveries {} but the steps list {deliveries}",
                            e.deliveries
                        ),
                    ),
                    (
                        e.pickups != pickups,
                        format!("end.pickups {} but the states show {pickups}", e.pickups),
                    ),
                    (
                        e.drops != drops,
                        format!("end.drops {} but the states show {drops}", e.drops),
                    ),
                    (
                        e.blocked_forwards != blocked,
                        format!(
                            "end.blocked_forwards {} but the steps show {blocked}",
                            e.blocked_forwards
                        ),
                    ),
                ]
                .into_iter()
                .filter_map(|(bad, msg)| bad.then_some(msg))
                .collect();
                if !problems.is_empty() {
                    return Err(lines.malformed(line_no, problems.join("; ")));
                }
                if let Some((extra, _)) = lines.next_value()? {
                    return Err(lines.malformed(extra, "a line follows the end line".into()));
                }
                return Ok(ReplayReport {
                    steps,
                    mismatches: c.mismatches,
                });
            }
            other => {
                return Err(lines.malformed(
                    line_no,
                    format!("expected a step or end line, found type '{other}'"),
                ));
            }
        }
    }
}

/// Replays a case file whose first line was already read.
pub(super) fn replay_cases(
    lines: &mut JsonLines,
    first_line: usize,
    first: serde_json::Value,
) -> Result<ReplayReport, ReplayError> {
    let file = lines.file().to_path_buf();
    let mut c = Checker::default();
    let mut names = HashSet::new();
    let mut steps = 0u64;
    let mut next = Some((first_line, first));
    while let Some((line_no, value)) = next {
        let kind = value.get("type").and_then(|v| v.as_str()).unwrap_or("");
        if kind != "case" {
            return Err(lines.malformed(
                line_no,
                format!("expected a case line, found type '{kind}'"),
            ));
        }
        let case: CaseLine = parse_as(&file, line_no, value, "case")?;
        if !names.insert(case.name.clone()) {
            return Err(lines.malformed(line_no, format!("case name {:?} is repeated", case.name)));
        }
        let spec = build_spec(&case.config, lines, line_no)?;
        let mut env = RwareEnv::new(spec, case.seed);
        let at = StepLabel::Case {
            line: line_no,
            name: case.name,
        };
        c.transition(&at, &mut env, &case.tr, lines, line_no)?;
        steps += 1;
        next = lines.next_value()?;
    }
    Ok(ReplayReport {
        steps,
        mismatches: c.mismatches,
    })
}
