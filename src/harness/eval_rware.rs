//! The evaluation on RWARE: robots planning with pfmarl's warehouse heuristic on
//! what they believe the state is.
//!
//! The heuristic plans on a full state (it walks to shelves it cannot see), so each
//! condition hands it a belief state: oracle, noisy and rounded decode the joint
//! FLATTENED observation (clean, noisy, noisy rounded) into a state with the
//! decoder below; filtered hands over the filter's estimate. The decoder has no
//! memory: requests it does not see now are unknown to it (it fills the queue with
//! random shelves), where the filter's particles remember what was seen.

use super::quality::{Quality, StateMatch};
use super::report::{
    ConditionResult, EvalConfig, EvalError, EvalReport, Outcome, POLICY_SALT, check_budget,
    checked_filter, condition_result, end_step, episode_lock, progress_bar, run_conditions,
};
use crate::envs::lbf::heuristics::HeuristicKind;
use crate::envs::rware::heuristic::RwareHeuristic;
use crate::envs::rware::{
    Action, AgentState, Cell, Direction, RwareEnv, RwareModel, RwareSpec, RwareState,
    parse_rware_id, rware_obs_layout,
};
use crate::filter::FilterConfig;
use crate::rng::{stream, uniform_index};
use crate::runner::Condition;
use crate::testbed::Rware;
use rand_xoshiro::Xoshiro256PlusPlus;

/// Salt of the decoder's stream (the random fill of unseen requests).
const DECODE_SALT: u64 = 0xDEC0_DE00;

/// Per-episode state of one condition beside the lock step (one env per episode).
struct Episode {
    agent: RwareHeuristic,
    policy_rng: Xoshiro256PlusPlus,
    decode_rng: Xoshiro256PlusPlus,
    done: bool,
    team_return: f64,
    steps: u64,
    deliveries: usize,
}

/// Runs every condition of `cfg` on an RWARE id.
pub(super) fn run(cfg: &EvalConfig) -> Result<EvalReport, EvalError> {
    let (spec, filter) = checked(cfg)?;
    // The report names `cfg.mask`, though rware has no invalid actions: either source
    // gives every action.
    let policies = vec!["rware-heuristic".into()];
    run_conditions(cfg, &filter, policies, |condition| {
        run_condition(cfg, &spec, filter, condition)
    })
}

/// `harness::check` on a warehouse config: its spec, and the filter to run.
pub(super) fn checked(cfg: &EvalConfig) -> Result<(RwareSpec, FilterConfig), EvalError> {
    let input = |e: String| EvalError::Input(e);
    let spec = parse_rware_id(&cfg.env)
        .map_err(|e| input(e.to_string()))?
        .build()
        .map_err(|e| input(e.to_string()))?;
    let filter = checked_filter(cfg, &rware_obs_layout(&spec))?;
    // H1-H4 are LBF's heuristics; the warehouse runs its own. Asking for another one
    // than the default is refused rather than ignored.
    if cfg.policies.iter().any(|&k| k != HeuristicKind::H1) {
        let asked: Vec<String> = cfg.policies.iter().map(|k| k.to_string()).collect();
        return Err(input(format!(
            "--policy {}: H1-H4 are Level-Based Foraging's heuristics; on RWARE the agents run the warehouse heuristic, so leave --policy out",
            asked.join(",")
        )));
    }
    check_budget(
        cfg,
        &filter,
        8192 + 8 * spec.layout.width * spec.layout.height + 16 * spec.n_agents() * spec.obs_len(),
        || RwareModel::new(spec.clone()),
    )?;
    Ok((spec, filter))
}

fn run_condition(
    cfg: &EvalConfig,
    spec: &RwareSpec,
    filter: FilterConfig,
    condition: Condition,
) -> Result<ConditionResult, EvalError> {
    let n = spec.n_agents();
    let len = spec.obs_len();
    let step_cap = spec
        .config
        .max_steps
        .filter(|&m| m > 0)
        .unwrap_or(500)
        .min(10_000);
    let mut lock = episode_lock(Rware::from_spec(spec.clone()), cfg);
    let mut episodes: Vec<Episode> = (0..cfg.episodes)
        .map(|e| Episode {
            agent: RwareHeuristic::new(),
            policy_rng: stream(cfg.seed ^ POLICY_SALT, e as u64),
            decode_rng: stream(cfg.seed ^ DECODE_SALT, e as u64),
            done: false,
            team_return: 0.0,
            steps: 0,
            deliveries: 0,
        })
        .collect();
    if condition == Condition::Filtered {
        let model = RwareModel::new(spec.clone()).map_err(|e| EvalError::Input(e.to_string()))?;
        lock.start_filters(model, filter, cfg.threads, None)
            .map_err(|e| EvalError::Input(e.to_string()))?;
    }
    let bar = progress_bar(cfg.progress, step_cap, condition);
    let mut quality = Quality::default();
    let mut belief = RwareEnv::new(spec.clone(), 0);
    let mut cleaned = vec![0.0f32; n * len];
    let mut belief_obs = vec![0.0f32; len];
    let mut actions = vec![Action::Noop; n];
    let mut picks = vec![0usize; cfg.episodes * n];
    let mut idle = vec![false; cfg.episodes];
    let mut step = 0usize;
    while episodes.iter().any(|ep| !ep.done) {
        for (e, ep) in episodes.iter_mut().enumerate() {
            if ep.done {
                continue;
            }
            let truth = lock.env(e).state();
            let state = match condition {
                Condition::Filtered => lock.estimate(e, cfg.estimate),
                Condition::Oracle => decode(spec, lock.clean(e), &truth, &mut ep.decode_rng),
                Condition::Noisy | Condition::Rounded => {
                    let clean_up = if condition == Condition::Noisy {
                        f32::trunc
                    } else {
                        f32::round
                    };
                    for (r, v) in cleaned.iter_mut().zip(lock.noisy(e)) {
                        *r = clean_up(*v);
                    }
                    decode(spec, &cleaned, &truth, &mut ep.decode_rng)
                }
            };
            // A belief carries the true counters and RNG (they do not affect planning).
            let state = RwareState {
                cur_steps: truth.cur_steps,
                cur_inactive_steps: truth.cur_inactive_steps,
                rng: truth.rng,
                ..state
            };
            if belief.set_state(&state).is_err() {
                return Err(EvalError::Input(
                    "internal: a belief state broke the invariants of play".into(),
                ));
            }
            quality.state(
                step,
                state_match(&state, &truth),
                position_errors(&state, &truth),
            );
            for i in 0..n {
                belief.observe_into(i, &mut belief_obs);
                quality.observation(belief_obs == lock.clean(e)[i * len..(i + 1) * len]);
            }
            let last = lock.env(e).effective_actions().to_vec();
            ep.agent
                .act_on(&belief, &last, &mut ep.policy_rng, &mut actions);
            // The family's own step: the evaluation counts deliveries.
            let outcome = lock
                .env_mut(e)
                .step(&actions)
                .map_err(|err| EvalError::Input(err.to_string()))?;
            ep.team_return += lock.env(e).rewards().iter().sum::<f64>();
            ep.deliveries += outcome.deliveries;
            ep.steps += 1;
            ep.done = outcome.done || ep.steps >= step_cap;
            for (p, &a) in picks[e * n..(e + 1) * n].iter_mut().zip(&actions) {
                *p = a as usize;
            }
            lock.observe(e);
        }
        step += 1;
        let done = episodes.iter().map(|ep| ep.done);
        end_step(&mut lock, done, (&picks, &mut idle), step, &bar)?;
    }
    bar.finish_and_clear();
    let outcomes: Vec<Outcome> = episodes
        .iter()
        .map(|ep| Outcome {
            team_return: ep.team_return,
            steps: ep.steps,
            collected: ep.deliveries,
        })
        .collect();
    Ok(condition_result(&outcomes, Some(quality.finish(true))))
}

/// What an RWARE estimate got right (agents: cells, headings and loads; objects: the
/// shelf cells and the request queue as a set).
fn state_match(est: &RwareState, truth: &RwareState) -> StateMatch {
    let pose = |s: &RwareState| {
        s.agents
            .iter()
            .map(|a| (a.x, a.y, a.dir, a.carrying))
            .collect::<Vec<_>>()
    };
    let agents = pose(est) == pose(truth);
    let mut q1 = est.request_queue.clone();
    let mut q2 = truth.request_queue.clone();
    q1.sort_unstable();
    q2.sort_unstable();
    let objects = q1 == q2 && est.shelves == truth.shelves;
    StateMatch {
        agents,
        objects,
        whole: agents && objects,
    }
}

/// Each robot's (x, y) error in cells.
fn position_errors<'a>(
    est: &'a RwareState,
    truth: &'a RwareState,
) -> impl Iterator<Item = (f64, f64)> + 'a {
    est.agents
        .iter()
        .zip(&truth.agents)
        .map(|(a, b)| (a.x as f64 - b.x as f64, a.y as f64 - b.y as f64))
}

/// A valid state read off a joint FLATTENED observation (values already cleaned
/// up by the condition): each robot's own block gives its cell (clipped into the
/// map), heading (largest one-hot entry) and load; shelves stand at home unless
/// carried; requested shelves seen in any window start the queue, the rest is
/// filled with random shelves (the decoder has no memory). Robots decoded onto an
/// occupied cell are moved to the nearest free one.
pub fn decode(
    spec: &RwareSpec,
    joint_obs: &[f32],
    truth: &RwareState,
    rng: &mut Xoshiro256PlusPlus,
) -> RwareState {
    let l = &spec.layout;
    let c = &spec.config;
    let n = c.n_agents;
    let len = spec.obs_len();
    let r = c.sensor_range as isize;
    let block = 7 + c.msg_bits;
    let coord = |v: f32, extent: usize| {
        let raw = if c.normalised_coordinates {
            v * (extent - 1) as f32
        } else {
            v
        };
        raw.round().clamp(0.0, (extent - 1) as f32) as usize
    };
    let mut shelves = l.shelf_home.clone();
    let mut carried = vec![false; shelves.len()];
    let mut agents: Vec<AgentState> = Vec::with_capacity(n);
    for a in 0..n {
        let o = &joint_obs[a * len..(a + 1) * len];
        let mut cell = Cell::new(coord(o[0], l.width), coord(o[1], l.height));
        if agents.iter().any(|b| b.cell() == cell) {
            cell = nearest_free(l.width, l.height, cell, &agents);
        }
        let dir = (0..4)
            .max_by(|&i, &j| o[3 + i].total_cmp(&o[3 + j]))
            .unwrap_or(0);
        let loaded = o[2] >= 0.5;
        let mut carrying = None;
        if loaded {
            // The shelf at home here, else the nearest free home shelf.
            let here = shelves
                .iter()
                .position(|&s| s == cell)
                .filter(|&s| !carried[s]);
            let pick = here.or_else(|| {
                (0..shelves.len())
                    .filter(|&s| !carried[s] && !agents.iter().any(|b| b.cell() == shelves[s]))
                    .min_by_key(|&s| shelves[s].manhattan(cell))
            });
            if let Some(s) = pick {
                // A standing shelf there must be the carried one (shelves never share cells).
                let blocked = shelves
                    .iter()
                    .enumerate()
                    .any(|(t, &p)| t != s && p == cell && !carried[t]);
                if !blocked {
                    carried[s] = true;
                    shelves[s] = cell;
                    carrying = Some(s + 1);
                }
            }
        }
        agents.push(AgentState {
            x: cell.x,
            y: cell.y,
            dir: Direction::from_code(dir as u64).unwrap_or_default(),
            carrying,
            has_delivered: false,
            message: (c.msg_bits > 0).then(|| truth.agents[a].message.clone().unwrap_or_default()),
        });
    }
    // Requests seen in the windows.
    let mut queue: Vec<usize> = Vec::with_capacity(c.request_queue_size);
    for a in 0..n {
        let o = &joint_obs[a * len..(a + 1) * len];
        let me = agents[a].cell();
        let mut k = 0;
        for dy in -r..=r {
            for dx in -r..=r {
                let b = &o[8 + k * block..8 + (k + 1) * block];
                k += 1;
                let (x, y) = (me.x as isize + dx, me.y as isize + dy);
                if x < 0 || y < 0 || x >= l.width as isize || y >= l.height as isize {
                    continue;
                }
                if b[5 + c.msg_bits] >= 0.5 && b[6 + c.msg_bits] >= 0.5 {
                    let cell = Cell::new(x as usize, y as usize);
                    let seen = shelves.iter().position(|&p| p == cell);
                    let room = queue.len() < c.request_queue_size;
                    if let Some(s) = seen.filter(|s| room && !queue.contains(&(s + 1))) {
                        queue.push(s + 1);
                    }
                }
            }
        }
    }
    while queue.len() < c.request_queue_size {
        let s = uniform_index(rng, shelves.len()) + 1;
        if !queue.contains(&s) {
            queue.push(s);
        }
    }
    RwareState {
        agents,
        shelves,
        request_queue: queue,
        cur_steps: truth.cur_steps,
        cur_inactive_steps: truth.cur_inactive_steps,
        rng: truth.rng,
    }
}

fn nearest_free(width: usize, height: usize, from: Cell, agents: &[AgentState]) -> Cell {
    (0..width * height)
        .map(|i| Cell::new(i % width, i / width))
        .filter(|&c| !agents.iter().any(|b| b.cell() == c))
        .min_by_key(|&c| (c.manhattan(from), c.y, c.x))
        .unwrap_or(from)
}
