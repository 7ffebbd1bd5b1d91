//! The lock step every run shares: B envs of one test bed, each with its own noise
//! stream, their clean and noisy joint observations, and (in the filtered condition)
//! the filter bank that follows them.
//!
//! A [`LockStep`] does the mechanics (step an env, observe it through the noise,
//! update every filter on the joint actions, hand out what a condition shows); the
//! run that drives it decides the schedule: which seeds and streams an env starts
//! with, and what happens when an episode ends. The vector env resets on the next
//! step, the evaluation runs one episode per env, training resets at once, and the
//! bench's recording continues each env's stream past its resets.

use super::{Condition, EstimateKind, MaskSource};
use crate::budget::Budget;
use crate::filter::{BankError, FilterBank, FilterConfig, Model, NoiseModel, ObsLayout};
use crate::testbed::{EpisodeEnd, StepError, TestBed};
use rand_xoshiro::Xoshiro256PlusPlus;

/// B envs of one test bed in lock step with their noise and (optional) filter bank.
pub struct LockStep<B: TestBed> {
    bed: B,
    noise: NoiseModel,
    layout: ObsLayout,
    envs: Vec<B::Env>,
    noise_rngs: Vec<Xoshiro256PlusPlus>,
    clean: Vec<f32>,
    noisy: Vec<f32>,
    bank: Option<FilterBank<B::Model>>,
    /// An env an estimate is loaded into to observe it.
    scratch: B::Env,
    commands: Vec<<B::Model as Model>::Action>,
    /// Particle indices and one joint observation (the weighted-mean input).
    order: Vec<u32>,
    joint: Vec<f32>,
    /// The pooled-views estimate's buffers.
    pooled: super::PooledViews,
    /// Per env, the episode its filter restarts for ([`LockStep::restart_filters`]).
    restarts: Vec<Option<u64>>,
}

impl<B: TestBed> LockStep<B> {
    /// `envs` with their noise streams (one each), every env observed once.
    ///
    /// # Panics
    /// If `envs` and `noise_rngs` differ in length (a caller's bug, not input).
    pub fn new(
        bed: B,
        noise: NoiseModel,
        envs: Vec<B::Env>,
        noise_rngs: Vec<Xoshiro256PlusPlus>,
    ) -> Self {
        assert_eq!(envs.len(), noise_rngs.len(), "one noise stream per env");
        let per = bed.n_agents() * bed.obs_len();
        let mut s = Self {
            layout: bed.layout(),
            noise,
            clean: vec![0.0; envs.len() * per],
            noisy: vec![0.0; envs.len() * per],
            bank: None,
            scratch: bed.make_env(0),
            commands: Vec::with_capacity(envs.len() * bed.n_agents()),
            order: Vec::new(),
            joint: vec![0.0; per],
            pooled: super::PooledViews::default(),
            restarts: vec![None; envs.len()],
            envs,
            noise_rngs,
            bed,
        };
        for b in 0..s.envs.len() {
            s.observe(b);
        }
        s
    }

    /// The test bed.
    pub fn bed(&self) -> &B {
        &self.bed
    }

    /// How many envs step together.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// Whether there are no envs.
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// One joint observation's length (agents x obs_len).
    pub fn per_env(&self) -> usize {
        self.bed.n_agents() * self.bed.obs_len()
    }

    /// Env `b`.
    pub fn env(&self, b: usize) -> &B::Env {
        &self.envs[b]
    }

    /// Env `b`, to step or reset it the family's own way; call [`LockStep::observe`]
    /// after.
    pub fn env_mut(&mut self, b: usize) -> &mut B::Env {
        &mut self.envs[b]
    }

    /// Every env.
    pub fn envs(&self) -> &[B::Env] {
        &self.envs
    }

    /// Env `b` and its noise stream, for a recorded policy that draws from that stream.
    pub fn env_and_stream(&mut self, b: usize) -> (&B::Env, &mut Xoshiro256PlusPlus) {
        (&self.envs[b], &mut self.noise_rngs[b])
    }

    /// Env `b`'s last clean joint observation.
    pub fn clean(&self, b: usize) -> &[f32] {
        let per = self.per_env();
        &self.clean[b * per..(b + 1) * per]
    }

    /// Env `b`'s last noisy joint observation.
    pub fn noisy(&self, b: usize) -> &[f32] {
        let per = self.per_env();
        &self.noisy[b * per..(b + 1) * per]
    }

    /// Every env's clean joint observation, env after env.
    pub fn clean_all(&self) -> &[f32] {
        &self.clean
    }

    /// Every env's noisy joint observation, env after env.
    pub fn noisy_all(&self) -> &[f32] {
        &self.noisy
    }

    /// The filter bank, once started.
    pub fn bank(&self) -> Option<&FilterBank<B::Model>> {
        self.bank.as_ref()
    }

    /// Starts one filter per env on the current noisy observations (replacing any
    /// bank), within `budget` when one is given.
    pub fn start_filters(
        &mut self,
        model: B::Model,
        filter: FilterConfig,
        threads: usize,
        budget: Option<&Budget>,
    ) -> Result<(), BankError> {
        let n = self.envs.len();
        self.bank = Some(match budget {
            Some(budget) => {
                FilterBank::with_budget(model, filter, n, threads, &self.noisy, budget)?
            }
            None => FilterBank::new(model, filter, n, threads, &self.noisy)?,
        });
        Ok(())
    }

    /// Restarts the filter of every env `(b, episode)` in `restarts` names on its
    /// current noisy observation, on the bank's `(b, episode)` stream, the starts
    /// spread over the bank's threads ([`FilterBank::reset_filters`]; no-op without a
    /// bank).
    ///
    /// # Panics
    /// If an env index is out of range (a caller's bug, not input).
    pub fn restart_filters(
        &mut self,
        restarts: impl IntoIterator<Item = (usize, u64)>,
    ) -> Result<(), BankError> {
        let Some(bank) = &mut self.bank else {
            return Ok(());
        };
        self.restarts.fill(None);
        for (b, episode) in restarts {
            self.restarts[b] = Some(episode);
        }
        bank.reset_filters(&self.restarts, &self.noisy)
    }

    /// Replaces env `b`'s noise stream (a new episode's).
    pub fn set_noise_stream(&mut self, b: usize, rng: Xoshiro256PlusPlus) {
        self.noise_rngs[b] = rng;
    }

    /// Steps env `b` with action indices; writes its agents' rewards and returns the
    /// team reward and how the episode stands. Call [`LockStep::observe`] after.
    pub fn step_env(
        &mut self,
        b: usize,
        picks: &[usize],
        rewards: &mut [f32],
    ) -> Result<(f64, EpisodeEnd), StepError> {
        self.bed.step(&mut self.envs[b], picks, rewards)
    }

    /// `reset(seed)` on env `b` (`None` continues its generator). Call
    /// [`LockStep::observe`] after.
    pub fn reset_env(&mut self, b: usize, seed: Option<u64>) {
        self.bed.reset(&mut self.envs[b], seed);
    }

    /// Env `b`'s clean joint observation, and its noisy one from env `b`'s stream.
    pub fn observe(&mut self, b: usize) {
        let len = self.bed.obs_len();
        let per = self.per_env();
        let range = b * per..(b + 1) * per;
        self.bed
            .observe(&self.envs[b], &mut self.clean[range.clone()]);
        self.noise.apply_joint(
            &self.layout,
            len,
            &self.clean[range.clone()],
            &mut self.noisy[range],
            &mut self.noise_rngs[b],
        );
    }

    /// Updates every filter on the joint action indices `picks` (envs x agents) and
    /// the current noisy observations, but the filter of an env with `idle[b]` set,
    /// a finished episode's (no longer read) or a restarting one's, which is left as
    /// it is ([`FilterBank::update_except`]). No-op without a bank.
    pub fn update_filters(&mut self, picks: &[usize], idle: &[bool]) -> Result<(), BankError> {
        let Some(bank) = &mut self.bank else {
            return Ok(());
        };
        self.commands.clear();
        let bed = &self.bed;
        self.commands.extend(picks.iter().map(|&p| bed.command(p)));
        bank.update_except(&self.commands, &self.noisy, idle)
    }

    /// Env `b`'s filter estimate.
    ///
    /// # Panics
    /// Without a bank (a filtered run starts its filters before it reads them).
    pub fn estimate(&self, b: usize, kind: EstimateKind) -> B::State {
        let f = &self
            .bank
            .as_ref()
            .expect("a filtered run has a bank")
            .filters()[b];
        super::estimate_state(f, kind)
    }

    /// The joint observation of a state (`h(state)`).
    pub fn observe_state(&mut self, state: &B::State, out: &mut [f32]) {
        self.bed.estimate_obs(&mut self.scratch, state, out);
    }

    /// What env `b`'s agents see under `condition` (a joint observation) into `out`;
    /// the filtered condition observes the `kind` estimate, and returns it.
    pub fn input(
        &mut self,
        condition: Condition,
        kind: EstimateKind,
        b: usize,
        out: &mut [f32],
    ) -> Option<B::State> {
        let per = self.per_env();
        let range = b * per..(b + 1) * per;
        match condition {
            Condition::Oracle => out.copy_from_slice(&self.clean[range]),
            Condition::Noisy => out.copy_from_slice(&self.noisy[range]),
            Condition::Rounded => self.bed.rounded(&self.noisy[range], out),
            Condition::Filtered => {
                let f = &self
                    .bank
                    .as_ref()
                    .expect("a filtered run has a bank")
                    .filters()[b];
                return Some(super::estimate_observation(
                    &self.bed,
                    f,
                    kind,
                    &mut self.scratch,
                    &mut self.pooled,
                    out,
                ));
            }
        }
        None
    }

    /// The weight-averaged exact observations of env `b`'s `k` heaviest particles
    /// (ties to the lower index, like the filter's selection) into `out`.
    ///
    /// # Panics
    /// Without a bank.
    pub fn mean_input(&mut self, b: usize, k: usize, out: &mut [f32]) {
        let f = &self
            .bank
            .as_ref()
            .expect("a filtered run has a bank")
            .filters()[b];
        let w = f.weights();
        let k = k.min(w.len());
        self.order.clear();
        self.order.extend(0..w.len() as u32);
        let heavier = |a: &u32, b: &u32| w[*b as usize].total_cmp(&w[*a as usize]).then(a.cmp(b));
        if k < w.len() {
            self.order.select_nth_unstable_by(k - 1, heavier);
        }
        out.fill(0.0);
        // Weights relative to the heaviest: it counts exactly 1, so K = 1 hands over
        // its observation bit for bit (`w * x / w` may miss `x` by an ulp).
        let heaviest = self.order[..k]
            .iter()
            .map(|&i| w[i as usize])
            .fold(0.0f32, f32::max);
        let mut total = 0.0f32;
        for &i in &self.order[..k] {
            let state = f.model().state(f.particles(), i as usize);
            self.bed
                .estimate_obs(&mut self.scratch, &state, &mut self.joint);
            let wi = if heaviest > 0.0 {
                w[i as usize] / heaviest
            } else {
                1.0
            };
            total += wi;
            for (d, &x) in out.iter_mut().zip(&self.joint) {
                *d += wi * x;
            }
        }
        if total > 0.0 {
            out.iter_mut().for_each(|d| *d /= total);
        }
    }

    /// Agent `agent` of env `b`'s valid actions (one flag per action index): the
    /// env's, or those its observation `obs` shows.
    pub fn action_mask(
        &self,
        source: MaskSource,
        b: usize,
        agent: usize,
        obs: &[f32],
        out: &mut [bool],
    ) {
        match source {
            MaskSource::Env => self.bed.action_mask(&self.envs[b], agent, out),
            MaskSource::Observed => self.bed.observed_action_mask(obs, out),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{stream, uniform_index};
    use crate::testbed::{AnyTestBed, resolve};

    fn lbf() -> crate::testbed::Lbf {
        match resolve("Foraging-2s-8x8-2p-2f-v3") {
            Ok(AnyTestBed::Lbf(bed)) => bed,
            _ => panic!("the LBF reference id resolves"),
        }
    }

    fn lock_of(seeds: &[u64]) -> LockStep<crate::testbed::Lbf> {
        let bed = lbf();
        let envs = seeds.iter().map(|&s| bed.make_env(s)).collect();
        let rngs = seeds.iter().map(|&s| stream(99, s)).collect();
        LockStep::new(bed, NoiseModel::gaussian(0.5), envs, rngs)
    }

    /// Lock step changes nothing of an env's run: each env of a bank of three,
    /// stepped, reset and observed together, matches the same env run on its own.
    #[test]
    fn envs_in_lock_step_match_envs_run_alone() {
        let seeds = [4u64, 9, 17];
        let mut together = lock_of(&seeds);
        let mut alone: Vec<_> = seeds.iter().map(|&s| lock_of(&[s])).collect();
        let n = together.bed().n_agents();
        let mut rng = stream(5, 0);
        let (mut picks, mut rewards, mut own) = (vec![0; n], vec![0.0; n], vec![0.0; n]);
        for step in 0..120u64 {
            for (b, single) in alone.iter_mut().enumerate() {
                picks
                    .iter_mut()
                    .for_each(|p| *p = uniform_index(&mut rng, 6));
                let got = together.step_env(b, &picks, &mut rewards).unwrap();
                let want = single.step_env(0, &picks, &mut own).unwrap();
                assert_eq!(got, want);
                assert_eq!(rewards, own);
                if got.1.done() {
                    together.reset_env(b, Some(step));
                    single.reset_env(0, Some(step));
                }
                together.observe(b);
                single.observe(0);
                assert_eq!(together.clean(b), single.clean(0));
                assert_eq!(together.noisy(b), single.noisy(0));
            }
        }
    }

    /// An idle env's filter is left as it was; the others update as without it.
    #[test]
    fn idle_envs_leave_their_filters_as_they_are() {
        let filter = FilterConfig {
            particles: 64,
            ..FilterConfig::default()
        };
        let [mut idle, mut all, fresh] = [0, 1, 2].map(|_| {
            let mut lock = lock_of(&[1, 2]);
            let model = lock.bed().model().unwrap();
            lock.start_filters(model, filter, 1, None).unwrap();
            lock
        });
        let n = idle.bed().n_agents();
        let picks: Vec<usize> = (0..2 * n).map(|k| 1 + k % 5).collect();
        idle.update_filters(&picks, &[true, false]).unwrap();
        all.update_filters(&picks, &[false, false]).unwrap();
        let filter_of = |lock: &LockStep<crate::testbed::Lbf>, b: usize| {
            lock.bank().unwrap().filters()[b].clone()
        };
        let (kept, started) = (filter_of(&idle, 0), filter_of(&fresh, 0));
        assert_eq!(kept.updates(), 0);
        assert_eq!(kept.weights(), started.weights());
        assert_eq!(kept.particles().bytes(), started.particles().bytes());
        let (moved, also) = (filter_of(&idle, 1), filter_of(&all, 1));
        assert_eq!(moved.updates(), 1);
        assert_eq!(moved.weights(), also.weights());
        assert_eq!(moved.particles().bytes(), also.particles().bytes());
        // Updated, env 0's filter changes.
        assert_ne!(
            filter_of(&all, 0).particles().bytes(),
            started.particles().bytes()
        );
    }
}
