//! Training and evaluating the shared PPO policy on LBF or RWARE, over B envs in
//! lock step with their filter bank (the filtered condition updates every filter
//! each step).

use std::path::{Path, PathBuf};

use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::ppo::{PpoAgent, PpoConfig, Rollout, TimeLimit, UpdateStats, gae};
use super::resume::{self, ActionLog, STATE_FORMAT, SavedRun, Saving, TrainState};
use crate::filter::{FilterConfig, NoiseModel};
use crate::harness::stats::MeanCi;
use crate::rng::{episode_seed, stream};
use crate::runner::Condition;
use crate::runner::{EstimateKind, LockStep};
use crate::testbed::{AnyTestBed, EpisodeEnd, Family, resolve};
pub use crate::testbed::{Lbf, Rware, TestBed};

/// Why a training run (or the evaluation of a trained policy) cannot start or go on.
#[derive(Debug, Error, PartialEq)]
pub enum TrainError {
    /// A count that must be at least 1.
    #[error("--envs, --threads, --steps and the rollout length must be at least 1")]
    Empty,
    /// A condition that is not oracle, noisy, filtered or rounded.
    #[error("unknown condition '{0}': expected oracle, noisy, filtered or rounded")]
    Condition(String),
    /// A filtered input that is not map, mean or mean:K.
    #[error("unknown filtered input '{0}': expected map, mean or mean:K (K >= 1)")]
    FilteredInput(String),
    /// The env id or its filter model.
    #[error(transparent)]
    TestBed(#[from] crate::testbed::TestBedError),
    /// A step the test bed refused.
    #[error(transparent)]
    Step(#[from] crate::testbed::StepError),
    /// A bad noise model.
    #[error(transparent)]
    Noise(#[from] crate::filter::noise::NoiseError),
    /// The filter bank refused.
    #[error(transparent)]
    Bank(#[from] crate::filter::BankError),
    /// The run would not fit the machine.
    #[error(transparent)]
    Budget(#[from] crate::budget::BudgetError),
    /// A policy evaluated on an env of other sizes than it was trained for.
    #[error(
        "the policy was trained for {trained_agents} agents with observations of {trained_obs_len}, but {env} has {agents} and {obs_len}"
    )]
    PolicyMismatch {
        /// The env id.
        env: String,
        /// Agents the policy was trained for.
        trained_agents: usize,
        /// The observation length it was trained for.
        trained_obs_len: usize,
        /// The env's agents.
        agents: usize,
        /// The env's observation length.
        obs_len: usize,
    },
    /// A saved run's file that cannot be read or written, or does not fit the run.
    #[error("saved run {}: {reason}", path.display())]
    Saved {
        /// The file or folder.
        path: PathBuf,
        /// What went wrong.
        reason: String,
    },
    /// A save folder holding a run of another config than the one asked for.
    #[error(
        "{} holds a saved run of another config (its {field} is {there}, this run's {here}): resume it with its own config, or save elsewhere",
        dir.display()
    )]
    OtherRun {
        /// The save folder.
        dir: PathBuf,
        /// The first field that differs.
        field: String,
        /// Its value in the saved run.
        there: String,
        /// Its value in this run.
        here: String,
    },
}

/// One training run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// An LBF id or an RWARE id.
    pub env: String,
    /// What the agents see while training.
    pub condition: Condition,
    /// Observation noise.
    pub noise: NoiseModel,
    /// Total env steps (summed over the envs).
    pub steps: u64,
    /// Envs stepped in lock step.
    pub envs: usize,
    /// Seed of envs, noise, policy and filters.
    pub seed: u64,
    /// Threads of the filter bank.
    pub threads: usize,
    /// The filter (filtered condition).
    pub filter: FilterConfig,
    /// What the filtered condition hands the policy.
    pub filtered_input: FilteredInput,
    /// PPO hyper-parameters.
    pub ppo: PpoConfig,
    /// Held-out episodes of the final evaluation.
    pub eval_episodes: usize,
    /// Show a progress bar.
    #[serde(skip)]
    pub progress: bool,
}

impl TrainConfig {
    /// The filter variant the policy learned from (its checkpoint's
    /// `filter_variant`): the filter's, when it trains on the filtered condition.
    pub fn trained_variant(&self) -> Option<String> {
        (self.condition == Condition::Filtered).then(|| self.filter.variant.name().to_string())
    }
}

/// One point of the learning curve.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CurvePoint {
    /// Env steps so far (all envs).
    pub env_steps: u64,
    /// PPO updates so far.
    pub update: usize,
    /// Episodes finished so far.
    pub episodes: usize,
    /// Mean team return of the episodes finished since the previous point (NaN if
    /// none; JSON has no NaN, so files hold `null` there).
    #[serde(deserialize_with = "crate::provenance::null_as_nan")]
    pub mean_return: f64,
    /// The update's statistics.
    pub stats: UpdateStats,
}

/// What a run produced.
#[derive(Clone, Debug, Serialize)]
pub struct TrainReport {
    /// The env id.
    pub env: String,
    /// The training condition.
    pub condition: String,
    /// What the filtered condition handed the policy.
    pub filtered_input: String,
    /// Env steps trained.
    pub env_steps: u64,
    /// Wall-clock seconds of training.
    pub seconds: f64,
    /// Training throughput.
    pub env_steps_per_s: f64,
    /// The learning curve.
    pub curve: Vec<CurvePoint>,
    /// What GAE made of episodes cut by the time limit.
    pub time_limit: TimeLimit,
    /// Final evaluation: mean team return over held episodes, same condition.
    pub final_return: f64,
    /// Its 95% interval.
    pub final_ci95: [f64; 2],
    /// Each held episode's team return, in the order they finished.
    pub eval_returns: Vec<f64>,
    /// Held episodes of the final evaluation.
    pub eval_episodes: usize,
}

impl std::fmt::Display for TrainReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} / {}: {} env steps in {:.1} s ({:.0} env steps/s, time limit: {}); final return over {} held episodes {:.3} [{:.3}, {:.3}]",
            self.env,
            self.condition,
            self.env_steps,
            self.seconds,
            self.env_steps_per_s,
            self.time_limit.name(),
            self.eval_episodes,
            self.final_return,
            self.final_ci95[0],
            self.final_ci95[1]
        )
    }
}

/// What the filtered condition hands the policy: the exact observation of the MAP
/// particle, or the weight-averaged exact observations of the `K` heaviest particles.
///
/// The mean exists because a learned policy, unlike a heuristic, can use a soft input:
/// where the particles disagree, the mean says so (values between cells), where the
/// MAP states one guess with full confidence. `K` bounds the cost (K observations per
/// env per step, against J for the full posterior mean).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum FilteredInput {
    /// `h_j(MAP particle)`.
    Map,
    /// `sum_i w_i h_j(x_i) / sum_i w_i` over the `K` heaviest particles.
    Mean(usize),
}

impl FilteredInput {
    /// The default `K` of `mean`.
    pub const DEFAULT_MEAN_PARTICLES: usize = 32;

    /// `map`, or `mean:K`.
    pub fn name(&self) -> String {
        match self {
            Self::Map => "map".into(),
            Self::Mean(k) => format!("mean:{k}"),
        }
    }
}

impl std::str::FromStr for FilteredInput {
    type Err = TrainError;

    /// `map`, `mean` (K = 32) or `mean:K` with K >= 1.
    fn from_str(s: &str) -> Result<Self, TrainError> {
        let bad = || TrainError::FilteredInput(s.to_string());
        match s.to_ascii_lowercase().as_str() {
            "map" => Ok(Self::Map),
            "mean" => Ok(Self::Mean(Self::DEFAULT_MEAN_PARTICLES)),
            other => match other.strip_prefix("mean:").map(str::parse::<usize>) {
                Some(Ok(k)) if k >= 1 => Ok(Self::Mean(k)),
                _ => Err(bad()),
            },
        }
    }
}

/// Salts of the streams of a run.
const TRAIN_NOISE: u64 = 0x7EA1_0001;
const TRAIN_POLICY: u64 = 0x7EA1_0002;
/// The key of a run's final evaluation: `seed + EVAL_SEED_OFFSET`. Its held episodes
/// reset from [`episode_seed`] under that key, a sequence apart from the training
/// episodes' (keyed by `seed`) and from every other seed's.
pub const EVAL_SEED_OFFSET: u64 = 1 << 40;

/// What a runner hands the policy, and how it is made.
#[derive(Clone, Copy, Debug)]
struct Inputs {
    condition: Condition,
    noise: NoiseModel,
    filter: FilterConfig,
    filtered_input: FilteredInput,
}

/// B envs of one test bed in lock step, and the policy inputs of the chosen condition.
/// A finished episode's env resets at once with the next seed of the run's sequence
/// (episode `k` resets with `episode_seed(seed, k)`; env `e` starts with episode `e`).
pub struct BankRunner<B: TestBed> {
    lock: LockStep<B>,
    condition: Condition,
    filtered_input: FilteredInput,
    /// No env is ever idle: a finished episode resets within its step.
    idle: Vec<bool>,
    episodes_started: u64,
    seed: u64,
    running_return: Vec<f64>,
    /// How each env's episode stood after the last step (before any reset).
    ends: Vec<EpisodeEnd>,
    /// Whether a truncated episode's final input is kept.
    keep_final: bool,
    /// Per env: the policy input of the final state of an episode truncated at the
    /// last step (what a learner bootstraps from), written before the env resets.
    final_inputs: Vec<f32>,
    /// The envs whose episode ended at this step, with the episode each starts.
    restarts: Vec<(usize, u64)>,
}

impl<B: TestBed> BankRunner<B> {
    fn new(
        bed: B,
        inputs: Inputs,
        envs: usize,
        threads: usize,
        seed: u64,
    ) -> Result<Self, TrainError> {
        let Inputs {
            condition,
            noise,
            filter,
            filtered_input,
        } = inputs;
        noise.validate()?;
        let model = (condition == Condition::Filtered)
            .then(|| bed.model())
            .transpose()?;
        let made = (0..envs)
            .map(|e| bed.make_env(episode_seed(seed, e as u64)))
            .collect();
        let rngs = (0..envs)
            .map(|e| stream(seed ^ TRAIN_NOISE, e as u64))
            .collect();
        let mut lock = LockStep::new(bed, noise, made, rngs);
        if let Some(model) = model {
            lock.start_filters(model, FilterConfig { seed, ..filter }, threads, None)?;
        }
        Ok(Self {
            lock,
            condition,
            filtered_input,
            idle: vec![false; envs],
            episodes_started: envs as u64,
            seed,
            running_return: vec![0.0; envs],
            ends: vec![EpisodeEnd::default(); envs],
            keep_final: false,
            restarts: Vec::with_capacity(envs),
            final_inputs: Vec::new(),
        })
    }

    /// Env `e`'s policy input, as the condition says.
    fn input_of(&mut self, e: usize, out: &mut [f32]) {
        match (self.condition, self.filtered_input) {
            (Condition::Filtered, FilteredInput::Mean(k)) => self.lock.mean_input(e, k, out),
            (condition, _) => {
                self.lock.input(condition, EstimateKind::Map, e, out);
            }
        }
    }

    fn policy_obs(&mut self, out: &mut [f32]) {
        let per = self.lock.per_env();
        for (e, out) in out.chunks_exact_mut(per).enumerate() {
            self.input_of(e, out);
        }
    }

    fn step(
        &mut self,
        picks: &[usize],
        rewards: &mut [f32],
        dones: &mut [bool],
        finished: &mut Vec<f64>,
    ) -> Result<(), TrainError> {
        let n = self.lock.bed().n_agents();
        for e in 0..self.lock.len() {
            let (team, end) = self.lock.step_env(
                e,
                &picks[e * n..(e + 1) * n],
                &mut rewards[e * n..(e + 1) * n],
            )?;
            self.running_return[e] += team;
            dones[e] = end.done();
            self.ends[e] = end;
        }
        for e in 0..self.lock.len() {
            self.lock.observe(e);
        }
        self.lock.update_filters(picks, &self.idle)?;
        let per = self.lock.per_env();
        if self.keep_final {
            self.final_inputs.resize(self.lock.len() * per, 0.0);
            let mut finals = std::mem::take(&mut self.final_inputs);
            for (e, out) in finals.chunks_exact_mut(per).enumerate() {
                if self.ends[e].truncated && !self.ends[e].terminated {
                    self.input_of(e, out);
                }
            }
            self.final_inputs = finals;
        }
        self.restarts.clear();
        for (e, &done) in dones.iter().enumerate().take(self.lock.len()) {
            if done {
                finished.push(self.running_return[e]);
                self.running_return[e] = 0.0;
                let episode = self.episodes_started;
                self.episodes_started += 1;
                self.lock
                    .reset_env(e, Some(episode_seed(self.seed, episode)));
                self.lock.observe(e);
                self.restarts.push((e, episode));
            }
        }
        // The step's new episodes start their filters together, on the bank's threads.
        self.lock.restart_filters(self.restarts.iter().copied())?;
        Ok(())
    }
}

/// The env bank of a run: LBF or RWARE, chosen by the id.
pub enum Runner {
    /// Level-Based Foraging.
    Lbf(Box<BankRunner<Lbf>>),
    /// The warehouse.
    Rware(Box<BankRunner<Rware>>),
}

/// Calls the same method on whichever bank the runner holds.
macro_rules! on_bank {
    ($self:expr, $r:ident => $body:expr) => {
        match $self {
            Runner::Lbf($r) => $body,
            Runner::Rware($r) => $body,
        }
    };
}

impl Runner {
    /// B envs of `id`, env `e` reset with `episode_seed(seed, e)`.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        id: &str,
        condition: Condition,
        noise: NoiseModel,
        filter: FilterConfig,
        filtered_input: FilteredInput,
        envs: usize,
        threads: usize,
        seed: u64,
    ) -> Result<Self, TrainError> {
        let inputs = Inputs {
            condition,
            noise,
            filter,
            filtered_input,
        };
        match resolve(id)? {
            AnyTestBed::Rware(bed) => {
                let r = BankRunner::new(bed, inputs, envs, threads, seed)?;
                Ok(Self::Rware(Box::new(r)))
            }
            AnyTestBed::Lbf(bed) => {
                let r = BankRunner::new(bed, inputs, envs, threads, seed)?;
                Ok(Self::Lbf(Box::new(r)))
            }
        }
    }

    /// Agents per env.
    pub fn n_agents(&self) -> usize {
        on_bank!(self, r => r.lock.bed().n_agents())
    }

    /// One agent's observation length.
    pub fn obs_len(&self) -> usize {
        on_bank!(self, r => r.lock.bed().obs_len())
    }

    /// Actions per agent.
    pub fn n_actions(&self) -> usize {
        on_bank!(self, r => r.lock.bed().n_actions())
    }

    /// Longest episode.
    pub fn max_episode_steps(&self) -> usize {
        on_bank!(self, r => r.lock.bed().max_episode_steps())
    }

    /// Every agent's policy input (envs x agents x obs_len), as the condition says.
    pub fn policy_obs(&mut self, out: &mut [f32]) {
        on_bank!(self, r => r.policy_obs(out))
    }

    /// Keep, from the next step on, the final policy input of every truncated episode
    /// ([`Runner::final_inputs`]).
    pub fn keep_final_inputs(&mut self, on: bool) {
        on_bank!(self, r => r.keep_final = on)
    }

    /// How each env's episode stood after the last step (before its reset).
    pub fn last_ends(&self) -> &[EpisodeEnd] {
        on_bank!(self, r => &r.ends)
    }

    /// Per env (envs x agents x obs_len): the policy input of the final state of an
    /// episode truncated at the last step; other envs' entries are stale. Empty unless
    /// [`Runner::keep_final_inputs`] is on.
    pub fn final_inputs(&self) -> &[f32] {
        on_bank!(self, r => &r.final_inputs)
    }

    /// The family's env ends at its time limit: see [`TimeLimit::default_for`].
    pub fn family(&self) -> Family {
        match self {
            Runner::Lbf(_) => Family::Lbf,
            Runner::Rware(_) => Family::Rware,
        }
    }

    /// Steps every env with action indices; finished episodes are reset (fresh
    /// seeds) and their team returns pushed to `finished`.
    pub fn step(
        &mut self,
        picks: &[usize],
        rewards: &mut [f32],
        dones: &mut [bool],
        finished: &mut Vec<f64>,
    ) -> Result<(), TrainError> {
        on_bank!(self, r => r.step(picks, rewards, dones, finished))
    }
}

/// Trains a shared PPO policy; returns it with the learning curve and final evaluation.
pub fn train(cfg: &TrainConfig) -> Result<(PpoAgent, TrainReport), TrainError> {
    train_saving(cfg, None)
}

/// [`train`], saving the run's state into `saving.dir` as it goes and resuming the
/// state already there (a run of the same config; the thread count may differ, as the
/// results do not depend on it): a run killed at any point and resumed ends with the
/// same policy, curve and evaluation, bit for bit, as one never interrupted. The
/// folder stays until the caller, its results written, removes it
/// ([`resume::clear`]).
pub fn train_saving(
    cfg: &TrainConfig,
    saving: Option<&Saving>,
) -> Result<(PpoAgent, TrainReport), TrainError> {
    if cfg.envs == 0 || cfg.threads == 0 || cfg.steps == 0 || cfg.ppo.rollout == 0 {
        return Err(TrainError::Empty);
    }
    crate::budget::Budget::of_machine().check_threads(cfg.threads, "--threads")?;
    let saved = match saving {
        Some(s) => resume::load(&s.dir)?,
        None => None,
    };
    if let (Some(s), Some(saved)) = (saving, &saved) {
        same_run(&saved.state.config, cfg, &s.dir)?;
    }
    let b = cfg.envs;
    let mut runner = Runner::new(
        &cfg.env,
        cfg.condition,
        cfg.noise,
        cfg.filter,
        cfg.filtered_input,
        b,
        cfg.threads,
        cfg.seed,
    )?;
    let (n, len) = (runner.n_agents(), runner.obs_len());
    let rows = b * n;
    let time_limit = cfg
        .ppo
        .time_limit
        .unwrap_or_else(|| TimeLimit::default_for(runner.family()));
    runner.keep_final_inputs(time_limit == TimeLimit::Bootstrap);
    let mut cut = Bootstrap::default();
    let t_len = cfg.ppo.rollout;
    let updates = (cfg.steps as usize).div_ceil(t_len * b);
    let mut run = match saved {
        Some(saved) => {
            let dir = saving.map(|s| s.dir.as_path()).unwrap_or(Path::new("."));
            Progress::resumed(saved, &mut runner, t_len, updates, dir, cfg.progress)?
        }
        None => {
            let mut rng = stream(cfg.seed ^ TRAIN_POLICY, 0);
            let agent = PpoAgent::new(cfg.ppo.clone(), len, n, runner.n_actions(), &mut rng);
            Progress::fresh(agent, rng)
        }
    };
    let mut log = saving
        .map(|s| ActionLog::open(&s.dir, (run.updates * t_len * rows) as u64))
        .transpose()?;
    let (mut agent, mut rng) = (run.agent, run.rng);
    let (mut curve, mut episodes, mut env_steps) = (run.curve, run.episodes, run.env_steps);
    let agents: Vec<usize> = (0..rows).map(|r| r % n).collect();
    let (mut obs, mut inputs) = (vec![0.0f32; rows * len], Vec::new());
    let (mut rewards, mut dones_env) = (vec![0.0f32; rows], vec![false; b]);
    let mut actions = vec![0usize; rows];
    let mut finished = Vec::new();
    let bar = if cfg.progress {
        ProgressBar::new(updates as u64)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template("train {bar:30} update {pos}/{len} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_position(run.updates as u64);
    let start = std::time::Instant::now();
    let steps_before = env_steps;
    for update in run.updates..updates {
        // Buffers indexed [t][row].
        let mut roll = Rollout::default();
        let mut values = vec![0.0f32; t_len * rows];
        let mut rew = vec![0.0f32; t_len * rows];
        let mut done = vec![false; t_len * rows];
        for t in 0..t_len {
            runner.policy_obs(&mut obs);
            agent.inputs(&obs, &agents, &mut inputs);
            let logits = agent.logits(&inputs, rows);
            let v = agent.values(&inputs, rows);
            let picks = agent.sample(&logits, false, &mut rng);
            for (r, &(a, lp)) in picks.iter().enumerate() {
                actions[r] = a;
                roll.obs.extend_from_slice(&obs[r * len..(r + 1) * len]);
                roll.agent.push(agents[r]);
                roll.actions.push(a);
                roll.logp.push(lp);
            }
            values[t * rows..(t + 1) * rows].copy_from_slice(&v);
            if let Some(log) = &mut log {
                log.push(&actions);
            }
            runner.step(&actions, &mut rewards, &mut dones_env, &mut finished)?;
            rew[t * rows..(t + 1) * rows].copy_from_slice(&rewards);
            if time_limit == TimeLimit::Bootstrap {
                cut.add_final_values(
                    &mut agent,
                    &runner,
                    cfg.ppo.gamma,
                    &mut rew[t * rows..(t + 1) * rows],
                );
            }
            for r in 0..rows {
                done[t * rows + r] = dones_env[r / n];
            }
            env_steps += b as u64;
        }
        // Bootstrap and GAE per (env, agent) sequence.
        runner.policy_obs(&mut obs);
        agent.inputs(&obs, &agents, &mut inputs);
        let last = agent.values(&inputs, rows);
        roll.advantages = vec![0.0; t_len * rows];
        roll.returns = vec![0.0; t_len * rows];
        let (mut sr, mut sv, mut sd, mut sa, mut sret) = (
            vec![0.0f32; t_len],
            vec![0.0f32; t_len],
            vec![false; t_len],
            vec![0.0f32; t_len],
            vec![0.0f32; t_len],
        );
        for r in 0..rows {
            for t in 0..t_len {
                sr[t] = rew[t * rows + r];
                sv[t] = values[t * rows + r];
                sd[t] = done[t * rows + r];
            }
            gae(
                &sr,
                &sv,
                &sd,
                last[r],
                cfg.ppo.gamma,
                cfg.ppo.lambda,
                &mut sa,
                &mut sret,
            );
            for t in 0..t_len {
                roll.advantages[t * rows + r] = sa[t];
                roll.returns[t * rows + r] = sret[t];
            }
        }
        let stats = agent.update(&roll, &mut rng);
        agent.norm.update(&roll.obs, len);
        episodes += finished.len();
        let mean_return = if finished.is_empty() {
            f64::NAN
        } else {
            finished.iter().sum::<f64>() / finished.len() as f64
        };
        finished.clear();
        curve.push(CurvePoint {
            env_steps,
            update: update + 1,
            episodes,
            mean_return,
            stats,
        });
        if let (Some(s), Some(log)) = (saving, &mut log) {
            let done = update + 1;
            if done == updates || (s.every > 0 && done % s.every == 0) {
                let state = TrainState {
                    format: STATE_FORMAT.into(),
                    config: cfg.clone(),
                    updates: done,
                    env_steps,
                    episodes,
                    seconds: run.seconds + start.elapsed().as_secs_f64(),
                    curve: curve.clone(),
                    agent: agent.state(&cfg.env, cfg.condition.name(), env_steps),
                    rng: rng.clone(),
                    actions: 0,
                };
                log.save(&s.dir, state)?;
            }
        }
        bar.inc(1);
        bar.set_message(format!(
            "{:.0} steps/s, return {:.3}",
            (env_steps - steps_before) as f64 / start.elapsed().as_secs_f64(),
            mean_return
        ));
    }
    bar.finish_and_clear();
    run.seconds += start.elapsed().as_secs_f64();
    let seconds = run.seconds;
    let eval = evaluate(
        &mut agent,
        &cfg.env,
        cfg.condition,
        cfg.noise,
        cfg.filter,
        cfg.filtered_input,
        cfg.eval_episodes,
        cfg.seed + EVAL_SEED_OFFSET,
        cfg.threads,
    )?;
    let summary = MeanCi::of(&eval);
    Ok((
        agent,
        TrainReport {
            env: cfg.env.clone(),
            condition: cfg.condition.name().into(),
            filtered_input: cfg.filtered_input.name(),
            env_steps,
            seconds,
            env_steps_per_s: env_steps as f64 / seconds.max(1e-9),
            curve,
            time_limit,
            final_return: summary.mean,
            final_ci95: summary.ci95,
            eval_returns: eval,
            eval_episodes: cfg.eval_episodes,
        },
    ))
}

/// Where a run stands at an update boundary: fresh, or as a saved state left it.
struct Progress {
    agent: PpoAgent,
    rng: rand_xoshiro::Xoshiro256PlusPlus,
    updates: usize,
    env_steps: u64,
    episodes: usize,
    seconds: f64,
    curve: Vec<CurvePoint>,
}

impl Progress {
    fn fresh(agent: PpoAgent, rng: rand_xoshiro::Xoshiro256PlusPlus) -> Self {
        Self {
            agent,
            rng,
            updates: 0,
            env_steps: 0,
            episodes: 0,
            seconds: 0.0,
            curve: Vec::new(),
        }
    }

    /// The saved state, with `runner` (fresh) stepped through the saved actions to
    /// where the run stood.
    fn resumed(
        saved: SavedRun,
        runner: &mut Runner,
        t_len: usize,
        updates: usize,
        dir: &Path,
        progress: bool,
    ) -> Result<Self, TrainError> {
        let SavedRun { state, actions } = saved;
        let bad = |path: &Path, reason: String| TrainError::Saved {
            path: path.to_path_buf(),
            reason,
        };
        let state_path = dir.join(resume::STATE_FILE);
        let agent =
            PpoAgent::from_state(&state.agent).map_err(|e| bad(&state_path, e.to_string()))?;
        if agent.obs_len != runner.obs_len()
            || agent.n_agents != runner.n_agents()
            || agent.n_actions != runner.n_actions()
        {
            return Err(bad(&state_path, "its policy does not fit the env".into()));
        }
        let rows = runner.n_agents() * runner_envs(runner);
        let per_update = t_len * rows;
        if state.updates > updates || actions.len() != state.updates * per_update {
            return Err(bad(
                &dir.join(resume::ACTIONS_FILE),
                format!(
                    "{} actions for {} updates of {per_update}",
                    actions.len(),
                    state.updates
                ),
            ));
        }
        if let Some(a) = actions
            .iter()
            .find(|&&a| usize::from(a) >= runner.n_actions())
        {
            return Err(bad(
                &dir.join(resume::ACTIONS_FILE),
                format!("action {a}, but the env has {}", runner.n_actions()),
            ));
        }
        let bar = if progress {
            ProgressBar::new(state.updates as u64)
        } else {
            ProgressBar::hidden()
        };
        bar.set_style(
            ProgressStyle::with_template("resume: replaying {bar:30} update {pos}/{len}")
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        replay(runner, &actions, t_len, rows, &bar)?;
        bar.finish_and_clear();
        Ok(Self {
            agent,
            rng: state.rng,
            updates: state.updates,
            env_steps: state.env_steps,
            episodes: state.episodes,
            seconds: state.seconds,
            curve: state.curve,
        })
    }
}

/// The runner's env count.
fn runner_envs(runner: &Runner) -> usize {
    on_bank!(runner, r => r.lock.len())
}

/// Steps `runner` through recorded actions, update by update, making the same calls
/// as training made (inputs read before each step and after each rollout), so envs,
/// noise streams and filters end where training left them.
fn replay(
    runner: &mut Runner,
    actions: &[u8],
    t_len: usize,
    rows: usize,
    bar: &ProgressBar,
) -> Result<(), TrainError> {
    let b = runner_envs(runner);
    let mut obs = vec![0.0f32; rows * runner.obs_len()];
    let (mut rewards, mut dones) = (vec![0.0f32; rows], vec![false; b]);
    let mut picks = vec![0usize; rows];
    let mut finished = Vec::new();
    for rollout in actions.chunks_exact(t_len * rows) {
        for step in rollout.chunks_exact(rows) {
            runner.policy_obs(&mut obs);
            for (p, &a) in picks.iter_mut().zip(step) {
                *p = usize::from(a);
            }
            runner.step(&picks, &mut rewards, &mut dones, &mut finished)?;
        }
        runner.policy_obs(&mut obs);
        finished.clear();
        bar.inc(1);
    }
    Ok(())
}

/// Refuses a saved run of another config than `cfg` (the thread count aside).
fn same_run(saved: &TrainConfig, cfg: &TrainConfig, dir: &Path) -> Result<(), TrainError> {
    let saved = TrainConfig {
        threads: cfg.threads,
        progress: cfg.progress,
        ..saved.clone()
    };
    match crate::provenance::first_difference(&saved, cfg) {
        None => Ok(()),
        Some((field, there, here)) => Err(TrainError::OtherRun {
            dir: dir.to_path_buf(),
            field,
            there,
            here,
        }),
    }
}

/// Bootstraps the episodes a step truncated: each of their agents' rewards gains
/// `gamma * V(final input)`, so GAE's terminal there ends nothing the task ends.
#[derive(Default)]
struct Bootstrap {
    obs: Vec<f32>,
    agents: Vec<usize>,
    inputs: Vec<f32>,
}

impl Bootstrap {
    fn add_final_values(
        &mut self,
        agent: &mut PpoAgent,
        runner: &Runner,
        gamma: f32,
        rewards: &mut [f32],
    ) {
        let n = runner.n_agents();
        let per = n * runner.obs_len();
        let cut: Vec<usize> = (runner.last_ends().iter().enumerate())
            .filter(|(_, end)| end.truncated && !end.terminated)
            .map(|(e, _)| e)
            .collect();
        if cut.is_empty() {
            return;
        }
        self.obs.clear();
        self.agents.clear();
        for &e in &cut {
            self.obs
                .extend_from_slice(&runner.final_inputs()[e * per..(e + 1) * per]);
            self.agents.extend(0..n);
        }
        agent.inputs(&self.obs, &self.agents, &mut self.inputs);
        let values = agent.values(&self.inputs, cut.len() * n);
        for (k, &e) in cut.iter().enumerate() {
            for i in 0..n {
                rewards[e * n + i] += gamma * values[k * n + i];
            }
        }
    }
}

/// The team return of each of `episodes` episodes (the sequence keyed by `seed`) with the policy
/// acting (sampled actions) on the condition's inputs, in the order they finished (the
/// envs run in lock step, so a short episode finishes first); `MeanCi::of` summarises them.
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    agent: &mut PpoAgent,
    env: &str,
    condition: Condition,
    noise: NoiseModel,
    filter: FilterConfig,
    filtered_input: FilteredInput,
    episodes: usize,
    seed: u64,
    threads: usize,
) -> Result<Vec<f64>, TrainError> {
    let b = episodes.clamp(1, 64);
    let mut runner = Runner::new(
        env,
        condition,
        noise,
        filter,
        filtered_input,
        b,
        threads,
        seed,
    )?;
    let (n, len) = (runner.n_agents(), runner.obs_len());
    if agent.obs_len != len || agent.n_agents != n || agent.n_actions != runner.n_actions() {
        return Err(TrainError::PolicyMismatch {
            env: env.to_string(),
            trained_agents: agent.n_agents,
            trained_obs_len: agent.obs_len,
            agents: n,
            obs_len: len,
        });
    }
    let rows = b * n;
    let agents: Vec<usize> = (0..rows).map(|r| r % n).collect();
    let mut rng = stream(seed ^ TRAIN_POLICY, 1);
    let (mut obs, mut inputs) = (vec![0.0f32; rows * len], Vec::new());
    let (mut rewards, mut dones) = (vec![0.0f32; rows], vec![false; b]);
    let mut actions = vec![0usize; rows];
    let mut finished = Vec::new();
    let cap = 100 * runner.max_episode_steps() * episodes.div_ceil(b);
    let mut steps = 0;
    while finished.len() < episodes && steps < cap {
        runner.policy_obs(&mut obs);
        agent.inputs(&obs, &agents, &mut inputs);
        let logits = agent.logits(&inputs, rows);
        for (r, (a, _)) in agent
            .sample(&logits, false, &mut rng)
            .into_iter()
            .enumerate()
        {
            actions[r] = a;
        }
        runner.step(&actions, &mut rewards, &mut dones, &mut finished)?;
        steps += 1;
    }
    finished.truncate(episodes);
    Ok(finished)
}
