//! The scalar reference path: the same update particle by particle with the exact env.

use super::*;

/// The scalar reference path: the same update, particle by particle, with the
/// exact env's `step` and FLATTENED observation. Slow on purpose.
#[derive(Clone, Debug)]
pub struct RwareScalarModel {
    inner: RwareModel,
}

impl RwareScalarModel {
    /// The scalar model of `spec`.
    pub fn new(spec: RwareSpec) -> Result<Self, RwareModelError> {
        Ok(Self {
            inner: RwareModel::new(spec)?,
        })
    }

    /// The batched model it shadows.
    pub fn inner(&self) -> &RwareModel {
        &self.inner
    }

    /// Squared distances of the exact observation of `env` to `joint_obs`, grouped
    /// as the batched kernel groups them (self block, then window blocks in order).
    pub fn distances(&self, env: &RwareEnv, joint_obs: &[f32], obs: &mut [f32], out: &mut [f32]) {
        let m = &self.inner;
        let block = 7 + m.msg_bits;
        for j in 0..m.shape.agents {
            env.observe_into(j, obs);
            let o = &joint_obs[j * m.obs_len..(j + 1) * m.obs_len];
            let mut dirpart = 0.0f32;
            for k in 0..4 {
                dirpart += sq(obs[3 + k] - o[3 + k]);
            }
            let mut dist = sq(obs[0] - o[0])
                + sq(obs[1] - o[1])
                + sq(obs[2] - o[2])
                + dirpart
                + sq(obs[7] - o[7]);
            for k in 0..m.side * m.side {
                let at = 8 + k * block;
                let mut acc = 0.0f32;
                for e in 0..block {
                    acc += sq(obs[at + e] - o[at + e]);
                }
                dist += acc;
            }
            out[j] = dist;
        }
    }
}

impl Model for RwareScalarModel {
    type Batch = RwareColumns;
    type Action = RwareCommand;
    type State = RwareState;
    type Scratch = ();

    fn n_agents(&self) -> usize {
        self.inner.n_agents()
    }
    fn obs_len(&self) -> usize {
        self.inner.obs_len()
    }
    fn new_batch(&self, particles: usize) -> RwareColumns {
        self.inner.new_batch(particles)
    }
    fn sample_prior(&self, batch: &mut RwareColumns, rng: &mut Xoshiro256PlusPlus) {
        self.inner.sample_prior(batch, rng)
    }
    fn sample_from_observation(
        &self,
        batch: &mut RwareColumns,
        joint_obs: &[f32],
        rng: &mut Xoshiro256PlusPlus,
    ) {
        self.inner.sample_from_observation(batch, joint_obs, rng)
    }

    fn motion(&self, batch: &mut RwareColumns, joint_action: &[RwareCommand]) {
        let m = &self.inner;
        m.store_messages(batch, joint_action);
        let mut env = RwareEnv::new(m.spec.clone(), 0);
        let actions: Vec<Action> = joint_action.iter().map(|c| c.action).collect();
        let bits: Vec<u8> = batch.messages.clone();
        for i in 0..batch.len() {
            let p = batch.get(i);
            let state = p.to_state(&m.shape, m.msg_bits, &batch.messages);
            let mut stream = p.rng;
            let mut redraw = |count: usize| uniform_u64(splitmix(&mut stream), count);
            if env.set_state(&state).is_err()
                || env.step_with_redraw(&actions, &bits, &mut redraw).is_err()
            {
                continue; // particles keep the invariants, so this does not happen
            }
            let q = RwareParticle::from_state(&env.state(), &m.shape, m.width, stream);
            batch.set(i, &q);
        }
    }

    fn logits_with(
        &self,
        kernel: LogitKernel,
        batch: &RwareColumns,
        joint_obs: &[f32],
        logits: &mut [f32],
        _scratch: &mut (),
    ) {
        let m = &self.inner;
        let mut env = RwareEnv::new(m.spec.clone(), 0);
        let mut obs = vec![0.0f32; m.obs_len];
        let mut d = vec![0.0f32; m.shape.agents];
        for (i, out) in logits.iter_mut().enumerate().take(batch.len()) {
            let state = m.state(batch, i);
            if env.set_state(&state).is_err() {
                *out = 0.0;
                continue;
            }
            self.distances(&env, joint_obs, &mut obs, &mut d);
            *out = match kernel {
                LogitKernel::Paper => d.iter().map(|&v| 1.0 / (1.0 + v).sqrt()).sum(),
                // 0.0 starts the sum, as the lanes' does.
                LogitKernel::NegSquaredDistance => d.iter().fold(0.0, |acc, &v| acc - v),
            };
        }
    }

    fn compact(&self, batch: &mut RwareColumns, kept: &Kept<'_>) {
        self.inner.compact(batch, kept)
    }
    fn refill(
        &self,
        batch: &mut RwareColumns,
        sources: &[u32],
        at: usize,
        rates: &MutationRates,
        rng: &mut Xoshiro256PlusPlus,
    ) {
        self.inner.refill(batch, sources, at, rates, rng)
    }
    fn propose(
        &self,
        batch: &mut RwareColumns,
        slots: std::ops::Range<usize>,
        joint_obs: &[f32],
        reading_sum: &[f32],
        plan: crate::filter::Proposal,
        rng: &mut Xoshiro256PlusPlus,
    ) -> Proposed {
        // The proposal is per particle already: the batched model's own.
        self.inner
            .propose(batch, slots, joint_obs, reading_sum, plan, rng)
    }
    fn gather(&self, src: &RwareColumns, indices: &[u32], dst: &mut RwareColumns) {
        self.inner.gather(src, indices, dst)
    }
    fn state(&self, batch: &RwareColumns, i: usize) -> RwareState {
        self.inner.state(batch, i)
    }
    fn key(&self, batch: &RwareColumns, i: usize, out: &mut Vec<u8>) {
        self.inner.key(batch, i, out)
    }
    fn bytes_per_particle(&self) -> usize {
        self.inner.bytes_per_particle()
    }
}
