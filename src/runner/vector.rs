//! A vector of envs in lock step with their noise and (filtered) filter bank.

use super::{Condition, EstimateKind, LockStep, MaskSource};
use crate::budget::{Budget, BudgetError};
use crate::filter::{BankError, FilterBank, FilterConfig, NoiseModel};
use crate::rng::stream;
use crate::testbed::TestBed;
use thiserror::Error;

/// Salt of the observation-noise streams of a vector run.
const NOISE_SALT: u64 = 0x5EC7_0001;

/// One vector run.
#[derive(Clone, Copy, Debug)]
pub struct VecConfig {
    /// Envs B.
    pub envs: usize,
    /// What [`StepBuffers::obs`] holds.
    pub condition: Condition,
    /// The observation noise.
    pub noise: NoiseModel,
    /// The filters of the filtered condition (their `seed` is replaced by the run's).
    pub filter: FilterConfig,
    /// The estimate the filtered condition observes.
    pub estimate: EstimateKind,
    /// Where [`StepBuffers::action_mask`] comes from.
    pub mask: MaskSource,
    /// Seed of the first `reset` when it is given none.
    pub seed: u64,
    /// Threads of the filter bank (results do not depend on it).
    pub threads: usize,
    /// The memory the run may use (None: the machine's available memory).
    pub max_memory: Option<u64>,
}

/// Why a vector run cannot be built or stepped; nothing changed when refused.
#[derive(Debug, Error, PartialEq)]
pub enum VecRunnerError {
    /// A bad parameter, and what to change.
    #[error("{0}")]
    Input(String),
    /// The filter bank refused.
    #[error(transparent)]
    Bank(#[from] BankError),
    /// The test bed has no filter model for its config.
    #[error(transparent)]
    TestBed(#[from] crate::testbed::TestBedError),
    /// The test bed refused a step.
    #[error(transparent)]
    Step(#[from] crate::testbed::StepError),
    /// The run would not fit the machine.
    #[error(transparent)]
    Budget(#[from] BudgetError),
    /// `step` before the first `reset`.
    #[error("call reset() before step()")]
    NotReset,
}

/// Where a [`VecRunner`] writes a step, env after env, agent after agent.
pub struct StepBuffers<'a> {
    /// What the agents see under the condition: `envs x agents x obs_len`.
    pub obs: &'a mut [f32],
    /// The clean observations, same shape.
    pub clean: &'a mut [f32],
    /// Per-agent rewards: `envs x agents`.
    pub rewards: &'a mut [f32],
    /// Per env: the episode reached a terminal state at this step.
    pub terminated: &'a mut [bool],
    /// Per env: the episode was cut by a limit at this step.
    pub truncated: &'a mut [bool],
    /// The valid actions (the env's, or what `obs` shows; [`VecConfig::mask`]):
    /// `envs x agents x actions`.
    pub action_mask: &'a mut [bool],
}

/// B envs of one test bed under one condition, with gymnasium's vector conventions:
/// `terminated` and `truncated` apart, and next-step autoreset (the step after an
/// episode ends resets that env, ignores its actions and reports reward 0).
///
/// Env b's first episode after `reset(Some(s))` is the package's `reset(seed=s + b)`;
/// its later episodes continue the env's own generator, as the package's `reset()`
/// does. The noise of env b's k-th episode draws from stream `(seed, b, k)` and its
/// filter from the bank's `(b, k)` stream, so results do not depend on the threads.
pub struct VecRunner<B: TestBed> {
    cfg: VecConfig,
    lock: LockStep<B>,
    /// Whether the first reset has made the envs (before it, `lock` holds placeholders).
    started: bool,
    episode: Vec<u64>,
    pending_reset: Vec<bool>,
    /// The envs resetting in this step (a copy of `pending_reset` taken at its start).
    resetting: Vec<bool>,
    /// The seed the bank's streams are keyed by.
    bank_seed: u64,
    /// The seed of the current streams; `None` before the first reset.
    root: Option<u64>,
}

impl<B: TestBed> VecRunner<B> {
    /// A run of `cfg.envs` envs of `bed`; nothing is observed before [`VecRunner::reset`].
    pub fn new(bed: B, cfg: VecConfig) -> Result<Self, VecRunnerError> {
        let input = |m: String| VecRunnerError::Input(m);
        if cfg.envs == 0 {
            return Err(input("num_envs must be at least 1".into()));
        }
        if cfg.threads == 0 {
            return Err(input("threads must be at least 1".into()));
        }
        cfg.noise
            .validate_for(&bed.layout())
            .map_err(|e| input(e.to_string()))?;
        cfg.filter.validate().map_err(|e| input(e.to_string()))?;
        let budget = Self::budget_of(&cfg);
        budget.check_threads(cfg.threads, "threads")?;
        if cfg.condition == Condition::Filtered {
            let model = bed.model()?;
            FilterBank::check_fits(
                &model,
                &cfg.filter,
                cfg.envs,
                cfg.threads,
                &budget,
                "particles or num_envs",
            )?;
        }
        // Placeholders until the first reset: a fresh env's first reset differs from
        // a later one (LBF keeps the last episode's player cells out of the spawn).
        let envs = (0..cfg.envs).map(|_| bed.make_env(0)).collect();
        let rngs = (0..cfg.envs).map(|b| stream(cfg.seed, b as u64)).collect();
        Ok(Self {
            lock: LockStep::new(bed, cfg.noise, envs, rngs),
            started: false,
            episode: vec![0; cfg.envs],
            pending_reset: vec![false; cfg.envs],
            resetting: vec![false; cfg.envs],
            bank_seed: cfg.seed,
            root: None,
            cfg,
        })
    }

    fn budget_of(cfg: &VecConfig) -> Budget {
        cfg.max_memory
            .map_or_else(Budget::of_machine, Budget::with_memory)
    }

    /// The test bed.
    pub fn bed(&self) -> &B {
        self.lock.bed()
    }

    /// The config.
    pub fn config(&self) -> &VecConfig {
        &self.cfg
    }

    /// The envs' true states, env after env (none before the first reset).
    pub fn states(&self) -> Vec<B::State> {
        if !self.started {
            return Vec::new();
        }
        self.lock
            .envs()
            .iter()
            .map(|e| self.bed().state(e))
            .collect()
    }

    /// The filter bank (filtered condition only, after the first reset).
    pub fn bank(&self) -> Option<&FilterBank<B::Model>> {
        self.lock.bank()
    }

    /// Starts every env afresh: with `Some(s)`, env b resets with seed `s + b` and
    /// the noise and filter streams are keyed by `s`; with `None`, the first reset
    /// uses the config's seed and later ones continue each env's generator.
    pub fn reset(
        &mut self,
        seed: Option<u64>,
        out: &mut StepBuffers<'_>,
    ) -> Result<(), VecRunnerError> {
        self.check_buffers(out)?;
        let seed = match (seed, self.root) {
            (Some(s), _) => Some(s),
            (None, None) => Some(self.cfg.seed),
            (None, Some(_)) => None,
        };
        if !self.started {
            let s = seed.unwrap_or(self.cfg.seed);
            for b in 0..self.cfg.envs {
                let env = self.bed().make_env(s.wrapping_add(b as u64));
                *self.lock.env_mut(b) = env;
            }
            self.episode.fill(0);
            self.started = true;
        } else {
            self.reset_envs(seed);
        }
        self.pending_reset.fill(false);
        if let Some(s) = seed {
            self.root = Some(s);
        }
        self.restart_all(out)
    }

    /// Every env's `reset`: seeded (`s + b`) or continuing its generator.
    fn reset_envs(&mut self, seed: Option<u64>) {
        for b in 0..self.cfg.envs {
            match seed {
                Some(s) => {
                    self.lock.reset_env(b, Some(s.wrapping_add(b as u64)));
                    self.episode[b] = 0;
                }
                None => {
                    self.lock.reset_env(b, None);
                    self.episode[b] += 1;
                }
            }
        }
    }

    /// Fresh noise streams and filters for every env after a reset, and the outputs.
    fn restart_all(&mut self, out: &mut StepBuffers<'_>) -> Result<(), VecRunnerError> {
        for b in 0..self.cfg.envs {
            self.restart_noise(b);
            self.lock.observe(b);
        }
        if self.cfg.condition == Condition::Filtered {
            let root = self.root.unwrap_or(self.cfg.seed);
            if self.lock.bank().is_some() && self.bank_seed == root {
                let episodes = self.episode.iter().copied().enumerate();
                self.lock.restart_filters(episodes)?;
            } else {
                let model = self.bed().model()?;
                let filter = FilterConfig {
                    seed: root,
                    ..self.cfg.filter
                };
                // A bank starts its filters on the (b, 0) streams; an unseeded reset
                // after seeded ones moves them on below.
                let budget = Self::budget_of(&self.cfg);
                self.lock
                    .start_filters(model, filter, self.cfg.threads, Some(&budget))?;
                let later = self.episode.iter().copied().enumerate();
                self.lock.restart_filters(later.filter(|&(_, e)| e > 0))?;
                self.bank_seed = root;
            }
        }
        out.rewards.fill(0.0);
        out.terminated.fill(false);
        out.truncated.fill(false);
        self.write_observations(out);
        Ok(())
    }

    /// One step of every env: `picks` holds `envs x agents` action indices. Envs whose
    /// episode ended at the previous step reset instead (their actions are ignored).
    pub fn step(
        &mut self,
        picks: &[usize],
        out: &mut StepBuffers<'_>,
    ) -> Result<(), VecRunnerError> {
        self.check_buffers(out)?;
        if self.root.is_none() {
            return Err(VecRunnerError::NotReset);
        }
        let n = self.bed().n_agents();
        let actions = self.bed().n_actions();
        let envs = self.cfg.envs;
        if picks.len() != envs * n {
            return Err(VecRunnerError::Input(format!(
                "actions has {} entries but the run needs {} ({} envs x {} agents)",
                picks.len(),
                envs * n,
                envs,
                n
            )));
        }
        if let Some(k) = picks.iter().position(|&p| p >= actions) {
            return Err(VecRunnerError::Input(format!(
                "actions[{}][{}] = {} is not an action index (0..{actions})",
                k / n,
                k % n,
                picks[k]
            )));
        }
        self.resetting.copy_from_slice(&self.pending_reset);
        for b in 0..envs {
            let rewards = &mut out.rewards[b * n..(b + 1) * n];
            if self.resetting[b] {
                rewards.fill(0.0);
                out.terminated[b] = false;
                out.truncated[b] = false;
                continue;
            }
            let (_, end) = self.lock.step_env(b, &picks[b * n..(b + 1) * n], rewards)?;
            out.terminated[b] = end.terminated;
            out.truncated[b] = end.truncated;
            self.pending_reset[b] = end.done();
            self.lock.observe(b);
        }
        // A filter about to restart is left out of the update; it is replaced below.
        self.lock.update_filters(picks, &self.resetting)?;
        for b in 0..envs {
            if !self.resetting[b] {
                continue;
            }
            self.lock.reset_env(b, None);
            self.episode[b] += 1;
            self.pending_reset[b] = false;
            self.restart_noise(b);
            self.lock.observe(b);
        }
        // Every restarting env observed first, so that the starts run together.
        let episodes = self.episode.iter().copied().enumerate();
        let restarting = episodes.filter(|&(b, _)| self.resetting[b]);
        self.lock.restart_filters(restarting)?;
        self.write_observations(out);
        Ok(())
    }

    fn check_buffers(&self, out: &StepBuffers<'_>) -> Result<(), VecRunnerError> {
        let (b, n) = (self.cfg.envs, self.bed().n_agents());
        let obs = b * n * self.bed().obs_len();
        for (what, got, want) in [
            ("obs", out.obs.len(), obs),
            ("clean", out.clean.len(), obs),
            ("rewards", out.rewards.len(), b * n),
            ("terminated", out.terminated.len(), b),
            ("truncated", out.truncated.len(), b),
            (
                "action_mask",
                out.action_mask.len(),
                b * n * self.bed().n_actions(),
            ),
        ] {
            if got != want {
                return Err(VecRunnerError::Input(format!(
                    "the {what} buffer has {got} entries but the run needs {want}"
                )));
            }
        }
        Ok(())
    }

    fn restart_noise(&mut self, b: usize) {
        let root = self.root.unwrap_or(self.cfg.seed);
        self.lock.set_noise_stream(
            b,
            stream(root ^ NOISE_SALT, (self.episode[b] << 32) | b as u64),
        );
    }

    fn write_observations(&mut self, out: &mut StepBuffers<'_>) {
        out.clean.copy_from_slice(self.lock.clean_all());
        let per = self.lock.per_env();
        for (b, obs) in out.obs.chunks_exact_mut(per).enumerate() {
            self.lock
                .input(self.cfg.condition, self.cfg.estimate, b, obs);
        }
        let (n, a, len) = (
            self.bed().n_agents(),
            self.bed().n_actions(),
            self.bed().obs_len(),
        );
        for b in 0..self.cfg.envs {
            for i in 0..n {
                let at = (b * n + i) * a;
                let o = (b * n + i) * len;
                self.lock.action_mask(
                    self.cfg.mask,
                    b,
                    i,
                    &out.obs[o..o + len],
                    &mut out.action_mask[at..at + a],
                );
            }
        }
    }
}

/// Every filter of `bank`'s observed estimate ([`super::estimate_observation`]),
/// filter after filter, into `out` (`filters x agents x obs_len`); `scratch` is an env
/// the estimates are loaded into.
pub fn estimate_observations<B: TestBed>(
    bed: &B,
    bank: &FilterBank<B::Model>,
    kind: EstimateKind,
    scratch: &mut B::Env,
    out: &mut [f32],
) {
    let per = bed.n_agents() * bed.obs_len();
    let mut pooled = super::PooledViews::default();
    for (f, o) in bank.filters().iter().zip(out.chunks_exact_mut(per)) {
        super::estimate_observation(bed, f, kind, scratch, &mut pooled, o);
    }
}
