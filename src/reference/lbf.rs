//! Replay of `lbf-ref-jsonl-v1` files (docs/reference-format.md) against [`LbfEnv`].

use super::lines::{JsonLines, parse_as};
use super::{Mismatch, ReplayError, ReplayReport, StepLabel};
use crate::envs::lbf::{Action, LbfConfig, LbfEnv, LbfState};
use serde::{Deserialize, Serialize};

#[derive(Deserialize)]
struct Header {
    config: LbfConfig,
    seed: u64,
}

#[derive(Deserialize)]
struct ResetLine {
    seed: u64,
    state: LbfState,
    valid_actions: Vec<Vec<u8>>,
    obs: Vec<Vec<f64>>,
}

#[derive(Deserialize)]
struct StepLine {
    t: u64,
    state_before: LbfState,
    valid_actions: Vec<Vec<u8>>,
    actions: Vec<u64>,
    actions_effective: Vec<u8>,
    rewards: Vec<f64>,
    terminated: bool,
    truncated: bool,
    obs: Vec<Vec<f64>>,
    state_after: LbfState,
}

#[derive(Deserialize)]
struct EndLine {
    steps: u64,
    returns: Vec<f64>,
    end_reason: String,
}

/// Compares the Rust env with the recording, collecting mismatches.
struct Checker {
    mismatches: Vec<Mismatch>,
    obs_buf: Vec<f32>,
}

impl Checker {
    fn differ(
        &mut self,
        step: &StepLabel,
        field: impl Into<String>,
        expected: String,
        got: String,
    ) {
        self.mismatches.push(Mismatch {
            step: step.clone(),
            field: field.into(),
            expected,
            got,
        });
    }

    fn json<T: Serialize + PartialEq>(
        &mut self,
        step: &StepLabel,
        field: &str,
        expected: &T,
        got: &T,
    ) {
        if expected != got {
            let show = |v: &T| serde_json::to_string(v).unwrap_or_default();
            self.differ(step, field, show(expected), show(got));
        }
    }

    fn state(&mut self, step: &StepLabel, prefix: &str, expected: &LbfState, env: &LbfEnv) {
        let got = env.state();
        self.json(
            step,
            &format!("{prefix}.current_step"),
            &expected.current_step,
            &got.current_step,
        );
        self.json(
            step,
            &format!("{prefix}.positions"),
            &expected.positions,
            &got.positions,
        );
        self.json(
            step,
            &format!("{prefix}.levels"),
            &expected.levels,
            &got.levels,
        );
        self.json(step, &format!("{prefix}.food"), &expected.food, &got.food);
        self.json(
            step,
            &format!("{prefix}.food_spawned"),
            &expected.food_spawned,
            &got.food_spawned,
        );
        self.json(
            step,
            &format!("{prefix}.game_over"),
            &expected.game_over,
            &got.game_over,
        );
    }

    fn valid_actions(&mut self, step: &StepLabel, expected: &[Vec<u8>], env: &LbfEnv) {
        let got: Vec<Vec<u8>> = (0..env.n_agents())
            .map(|i| env.valid_actions(i).iter().map(Action::code).collect())
            .collect();
        self.json(step, "valid_actions", &expected.to_vec(), &got);
    }

    fn observations(&mut self, step: &StepLabel, expected: &[Vec<f64>], env: &LbfEnv) {
        self.obs_buf.resize(env.spec().vector_obs_len(), 0.0);
        for (i, exp) in expected.iter().enumerate() {
            env.vector_observation_into(i, &mut self.obs_buf);
            let got: Vec<f64> = self.obs_buf.iter().map(|&v| f64::from(v)).collect();
            if *exp != got {
                let show = |v: &[f64]| {
                    let ints: Vec<String> = v.iter().map(|x| format!("{x}")).collect();
                    format!("[{}]", ints.join(","))
                };
                self.differ(step, format!("obs[{i}]"), show(exp), show(&got));
            }
        }
    }

    /// Bit-exact float comparison (so 0.0 and -0.0 differ, as docs/reference-format.md says).
    fn floats(&mut self, step: &StepLabel, field: &str, expected: &[f64], got: &[f64]) {
        let same = expected.len() == got.len()
            && expected
                .iter()
                .zip(got)
                .all(|(a, b)| a.to_bits() == b.to_bits());
        if !same {
            self.differ(step, field, format!("{expected:?}"), format!("{got:?}"));
        }
    }
}

/// Replays an LBF file whose header (`header`, at `header_line`) was already read.
pub(super) fn replay(
    lines: &mut JsonLines,
    header_line: usize,
    header: serde_json::Value,
) -> Result<ReplayReport, ReplayError> {
    let file = lines.file().to_path_buf();
    let header: Header = parse_as(&file, header_line, header, "header")?;
    let spec = header
        .config
        .validate()
        .map_err(|e| lines.malformed(header_line, format!("the config cannot be built: {e}")))?;
    let n = spec.players();
    let obs_len = spec.vector_obs_len();
    let Some((reset_no, reset)) = lines.next_as::<ResetLine>("reset")? else {
        return Err(lines.malformed(
            header_line,
            "the file ends after the header (truncated?)".into(),
        ));
    };
    let check_shape = |line: usize, valid: &[Vec<u8>], obs: &[Vec<f64>], lines: &JsonLines| {
        if valid.len() != n || obs.len() != n || obs.iter().any(|o| o.len() != obs_len) {
            return Err(lines.malformed(
                line,
                format!("valid_actions and obs need {n} entries of length {obs_len}"),
            ));
        }
        Ok(())
    };
    if reset.seed != header.seed {
        return Err(lines.malformed(
            reset_no,
            format!("reset.seed {} != header.seed {}", reset.seed, header.seed),
        ));
    }
    check_shape(reset_no, &reset.valid_actions, &reset.obs, lines)?;
    let mut c = Checker {
        mismatches: Vec::new(),
        obs_buf: Vec::new(),
    };
    let mut env = LbfEnv::new(spec, header.seed);
    c.state(&StepLabel::Reset, "reset.state", &reset.state, &env);
    resync(&mut env, &reset.state, lines, reset_no)?;
    c.valid_actions(&StepLabel::Reset, &reset.valid_actions, &env);
    c.observations(&StepLabel::Reset, &reset.obs, &env);

    let mut prev_state = reset.state;
    let mut returns = vec![0.0f64; n];
    let mut last_terminated = false;
    let mut steps = 0u64;
    let mut actions = vec![Action::None; n];
    loop {
        let (line_no, kind, value) = lines.next_record(reset_no + steps as usize)?;
        match kind.as_str() {
            "step" => {
                let s: StepLine = parse_as(&file, line_no, value, "step")?;
                if last_terminated {
                    return Err(
                        lines.malformed(line_no, "a step line follows a terminated step".into())
                    );
                }
                if s.t != steps + 1 {
                    return Err(lines.malformed(
                        line_no,
                        format!("step t = {} where {} was due", s.t, steps + 1),
                    ));
                }
                if s.state_before != prev_state {
                    return Err(lines.malformed(
                        line_no,
                        "state_before differs from the previous state".into(),
                    ));
                }
                if s.t == 1 && s.valid_actions != reset.valid_actions {
                    return Err(lines.malformed(
                        line_no,
                        "valid_actions of step 1 differ from the reset's".into(),
                    ));
                }
                check_shape(line_no, &s.valid_actions, &s.obs, lines)?;
                if s.actions.len() != n || s.actions_effective.len() != n || s.rewards.len() != n {
                    return Err(lines.malformed(
                        line_no,
                        format!("actions, actions_effective and rewards need {n} entries"),
                    ));
                }
                for (slot, &code) in actions.iter_mut().zip(&s.actions) {
                    *slot = Action::from_code(code).ok_or_else(|| {
                        lines.malformed(line_no, format!("action {code} is not in 0..=5"))
                    })?;
                }
                let t = s.t;
                if t > 1 {
                    // Step 1's mask is the reset's, already checked.
                    c.valid_actions(&StepLabel::Step(t), &s.valid_actions, &env);
                }
                let effective: Vec<u8> = actions
                    .iter()
                    .enumerate()
                    .map(|(i, &a)| env.effective_action(i, a).code())
                    .collect();
                c.json(
                    &StepLabel::Step(t),
                    "actions_effective",
                    &s.actions_effective,
                    &effective,
                );
                let outcome = env
                    .step(&actions)
                    .map_err(|e| lines.malformed(line_no, e.to_string()))?;
                c.floats(&StepLabel::Step(t), "rewards", &s.rewards, env.rewards());
                for (acc, r) in returns.iter_mut().zip(env.rewards()) {
                    *acc += r;
                }
                c.json(
                    &StepLabel::Step(t),
                    "terminated",
                    &s.terminated,
                    &outcome.terminated,
                );
                c.json(
                    &StepLabel::Step(t),
                    "truncated",
                    &s.truncated,
                    &outcome.truncated,
                );
                c.state(&StepLabel::Step(t), "state_after", &s.state_after, &env);
                resync(&mut env, &s.state_after, lines, line_no)?;
                c.observations(&StepLabel::Step(t), &s.obs, &env);
                last_terminated = s.terminated;
                prev_state = s.state_after;
                steps = t;
            }
            "end" => {
                let e: EndLine = parse_as(&file, line_no, value, "end")?;
                if e.steps != steps {
                    return Err(lines.malformed(
                        line_no,
                        format!("end.steps {} but {} step lines", e.steps, steps),
                    ));
                }
                if e.returns.len() != n {
                    return Err(lines.malformed(line_no, format!("returns needs {n} entries")));
                }
                c.floats(&StepLabel::End, "end.returns", &e.returns, &returns);
                let reason = if !last_terminated {
                    "max_steps_recorded"
                } else if env.food().next().is_none() {
                    "all_food_collected"
                } else {
                    "max_episode_steps"
                };
                c.json(
                    &StepLabel::End,
                    "end.end_reason",
                    &e.end_reason,
                    &reason.to_string(),
                );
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

/// After a state mismatch, continue from the recorded state so later steps are still checked.
fn resync(
    env: &mut LbfEnv,
    recorded: &LbfState,
    lines: &JsonLines,
    line: usize,
) -> Result<(), ReplayError> {
    if env.state() != *recorded {
        env.set_state(recorded).map_err(|e| {
            lines.malformed(
                line,
                format!("the recorded state is not a valid LBF state: {e}"),
            )
        })?;
    }
    Ok(())
}
