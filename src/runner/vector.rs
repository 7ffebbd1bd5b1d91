//! A vector of envs in lock step with their noise and (filtered) filter bank.

use super::{Condition, EstimateKind, MaskSource};
use crate::budget::{Budget, BudgetError};
use crate::filter::{BankError, FilterBank, FilterConfig, Model, NoiseModel, ObsLayout};
use crate::rng::stream;
use crate::testbed::TestBed;
use rand_xoshiro::Xoshiro256PlusPlus;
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
    bed: B,
    cfg: VecConfig,
    layout: ObsLayout,
    envs: Vec<B::Env>,
    episode: Vec<u64>,
    pending_reset: Vec<bool>,
    /// The envs resetting in this step (a copy of `pending_reset` taken at its start).
    resetting: Vec<bool>,
    noise_rngs: Vec<Xoshiro256PlusPlus>,
    clean: Vec<f32>,
    noisy: Vec<f32>,
    bank: Option<FilterBank<B::Model>>,
    /// The seed the bank's streams are keyed by.
    bank_seed: u64,
    scratch: B::Env,
    commands: Vec<<B::Model as Model>::Action>,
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
        cfg.noise.validate().map_err(|e| input(e.to_string()))?;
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
        let per = bed.n_agents() * bed.obs_len();
        Ok(Self {
            layout: bed.layout(),
            // Made by the first reset: a fresh env's first reset differs from a later
            // one (LBF keeps the last episode's player cells out of the spawn).
            envs: Vec::new(),
            episode: vec![0; cfg.envs],
            pending_reset: vec![false; cfg.envs],
            resetting: vec![false; cfg.envs],
            noise_rngs: (0..cfg.envs).map(|b| stream(cfg.seed, b as u64)).collect(),
            clean: vec![0.0; cfg.envs * per],
            noisy: vec![0.0; cfg.envs * per],
            bank: None,
            bank_seed: cfg.seed,
            scratch: bed.make_env(0),
            commands: Vec::with_capacity(cfg.envs * bed.n_agents()),
            root: None,
            cfg,
            bed,
        })
    }

    fn budget_of(cfg: &VecConfig) -> Budget {
        cfg.max_memory
            .map_or_else(Budget::of_machine, Budget::with_memory)
    }

    /// The test bed.
    pub fn bed(&self) -> &B {
        &self.bed
    }

    /// The config.
    pub fn config(&self) -> &VecConfig {
        &self.cfg
    }

    /// The envs' true states, env after env (none before the first reset).
    pub fn states(&self) -> Vec<B::State> {
        self.envs.iter().map(|e| self.bed.state(e)).collect()
    }

    /// The filter bank (filtered condition only, after the first reset).
    pub fn bank(&self) -> Option<&FilterBank<B::Model>> {
        self.bank.as_ref()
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
        if self.envs.is_empty() {
            let s = seed.unwrap_or(self.cfg.seed);
            self.envs = (0..self.cfg.envs)
                .map(|b| self.bed.make_env(s.wrapping_add(b as u64)))
                .collect();
            self.episode.fill(0);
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
        for b in 0..self.envs.len() {
            match seed {
                Some(s) => {
                    self.bed
                        .reset(&mut self.envs[b], Some(s.wrapping_add(b as u64)));
                    self.episode[b] = 0;
                }
                None => {
                    self.bed.reset(&mut self.envs[b], None);
                    self.episode[b] += 1;
                }
            }
        }
    }

    /// Fresh noise streams and filters for every env after a reset, and the outputs.
    fn restart_all(&mut self, out: &mut StepBuffers<'_>) -> Result<(), VecRunnerError> {
        for b in 0..self.envs.len() {
            self.restart_noise(b);
            self.observe(b);
        }
        if self.cfg.condition == Condition::Filtered {
            let root = self.root.unwrap_or(self.cfg.seed);
            match &mut self.bank {
                Some(bank) if self.bank_seed == root => {
                    let per = self.bed.n_agents() * self.bed.obs_len();
                    for b in 0..self.envs.len() {
                        bank.reset_filter(b, self.episode[b], &self.noisy[b * per..(b + 1) * per])?;
                    }
                }
                _ => {
                    let model = self.bed.model()?;
                    let filter = FilterConfig {
                        seed: root,
                        ..self.cfg.filter
                    };
                    // A bank starts its filters on the (b, 0) streams; an unseeded
                    // reset after seeded ones moves them on below.
                    let mut bank = FilterBank::with_budget(
                        model,
                        filter,
                        self.envs.len(),
                        self.cfg.threads,
                        &self.noisy,
                        &Self::budget_of(&self.cfg),
                    )?;
                    let per = self.bed.n_agents() * self.bed.obs_len();
                    for b in 0..self.envs.len() {
                        if self.episode[b] > 0 {
                            bank.reset_filter(
                                b,
                                self.episode[b],
                                &self.noisy[b * per..(b + 1) * per],
                            )?;
                        }
                    }
                    self.bank = Some(bank);
                    self.bank_seed = root;
                }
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
        let n = self.bed.n_agents();
        let actions = self.bed.n_actions();
        if picks.len() != self.envs.len() * n {
            return Err(VecRunnerError::Input(format!(
                "actions has {} entries but the run needs {} ({} envs x {} agents)",
                picks.len(),
                self.envs.len() * n,
                self.envs.len(),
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
        for b in 0..self.envs.len() {
            let rewards = &mut out.rewards[b * n..(b + 1) * n];
            if self.resetting[b] {
                rewards.fill(0.0);
                out.terminated[b] = false;
                out.truncated[b] = false;
                continue;
            }
            let (_, end) = self
                .bed
                .step(&mut self.envs[b], &picks[b * n..(b + 1) * n], rewards)?;
            out.terminated[b] = end.terminated;
            out.truncated[b] = end.truncated;
            self.pending_reset[b] = end.done();
            self.observe(b);
        }
        if let Some(bank) = &mut self.bank {
            self.commands.clear();
            for (b, picks) in picks.chunks_exact(n).enumerate() {
                // A filter about to restart takes a no-op step; it is replaced below.
                let rest = self.resetting[b];
                self.commands.extend(
                    picks
                        .iter()
                        .map(|&p| self.bed.command(if rest { 0 } else { p })),
                );
            }
            bank.update(&self.commands, &self.noisy)?;
        }
        let per = n * self.bed.obs_len();
        for b in 0..self.envs.len() {
            if !self.resetting[b] {
                continue;
            }
            self.bed.reset(&mut self.envs[b], None);
            self.episode[b] += 1;
            self.pending_reset[b] = false;
            self.restart_noise(b);
            self.observe(b);
            if let Some(bank) = &mut self.bank {
                bank.reset_filter(b, self.episode[b], &self.noisy[b * per..(b + 1) * per])?;
            }
        }
        self.write_observations(out);
        Ok(())
    }

    fn check_buffers(&self, out: &StepBuffers<'_>) -> Result<(), VecRunnerError> {
        let (b, n) = (self.cfg.envs, self.bed.n_agents());
        let obs = b * n * self.bed.obs_len();
        for (what, got, want) in [
            ("obs", out.obs.len(), obs),
            ("clean", out.clean.len(), obs),
            ("rewards", out.rewards.len(), b * n),
            ("terminated", out.terminated.len(), b),
            ("truncated", out.truncated.len(), b),
            (
                "action_mask",
                out.action_mask.len(),
                b * n * self.bed.n_actions(),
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
        self.noise_rngs[b] = stream(root ^ NOISE_SALT, (self.episode[b] << 32) | b as u64);
    }

    fn observe(&mut self, b: usize) {
        let len = self.bed.obs_len();
        let per = self.bed.n_agents() * len;
        let range = b * per..(b + 1) * per;
        self.bed
            .observe(&self.envs[b], &mut self.clean[range.clone()]);
        self.cfg.noise.apply_joint(
            &self.layout,
            len,
            &self.clean[range.clone()],
            &mut self.noisy[range],
            &mut self.noise_rngs[b],
        );
    }

    fn write_observations(&mut self, out: &mut StepBuffers<'_>) {
        out.clean.copy_from_slice(&self.clean);
        match self.cfg.condition {
            Condition::Oracle => out.obs.copy_from_slice(&self.clean),
            Condition::Noisy => out.obs.copy_from_slice(&self.noisy),
            Condition::Rounded => {
                let per = self.bed.n_agents() * self.bed.obs_len();
                for (o, v) in out
                    .obs
                    .chunks_exact_mut(per)
                    .zip(self.noisy.chunks_exact(per))
                {
                    self.bed.rounded(v, o);
                }
            }
            Condition::Filtered => {
                let bank = self
                    .bank
                    .as_ref()
                    .expect("a filtered run has a bank after reset");
                estimate_observations(
                    &self.bed,
                    bank,
                    self.cfg.estimate,
                    &mut self.scratch,
                    out.obs,
                );
            }
        }
        let (n, a, len) = (
            self.bed.n_agents(),
            self.bed.n_actions(),
            self.bed.obs_len(),
        );
        for (b, env) in self.envs.iter().enumerate() {
            for i in 0..n {
                let at = (b * n + i) * a;
                let mask = &mut out.action_mask[at..at + a];
                match self.cfg.mask {
                    MaskSource::Env => self.bed.action_mask(env, i, mask),
                    MaskSource::Observed => {
                        let o = (b * n + i) * len;
                        self.bed.observed_action_mask(&out.obs[o..o + len], mask);
                    }
                }
            }
        }
    }
}

/// `h_j(estimate)` of every filter of `bank`, filter after filter, into `out`
/// (`filters x agents x obs_len`); `scratch` is an env the estimates are loaded into.
pub fn estimate_observations<B: TestBed>(
    bed: &B,
    bank: &FilterBank<B::Model>,
    kind: EstimateKind,
    scratch: &mut B::Env,
    out: &mut [f32],
) {
    let per = bed.n_agents() * bed.obs_len();
    for (f, o) in bank.filters().iter().zip(out.chunks_exact_mut(per)) {
        let estimate = match kind {
            EstimateKind::Map => f.map_estimate(),
            EstimateKind::Mode => f.mode_estimate().0,
        };
        bed.estimate_obs(scratch, &estimate, o);
    }
}
