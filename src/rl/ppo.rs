//! Independent PPO with one policy shared by all agents (the agent index one-hot
//! in the input): clipped surrogate, entropy bonus, value regression, GAE,
//! observation normalisation, Adam with global-norm clipping.

use rand_xoshiro::Xoshiro256PlusPlus;
use serde::{Deserialize, Serialize};

use super::adam::{Adam, clip_grad_norm};
use super::mlp::{Mlp, MlpCache};
use crate::filter::noise::unit;
use crate::testbed::Family;

/// PPO hyper-parameters (defaults as common MARL baselines use on LBF).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PpoConfig {
    /// Hidden layer widths of both networks.
    pub hidden: Vec<usize>,
    /// Adam step size.
    pub lr: f32,
    /// Discount.
    pub gamma: f32,
    /// GAE lambda.
    pub lambda: f32,
    /// Surrogate clip epsilon.
    pub clip: f32,
    /// Entropy bonus weight.
    pub entropy: f32,
    /// Value loss weight.
    pub value_coef: f32,
    /// Optimisation epochs per rollout.
    pub epochs: usize,
    /// Minibatches per epoch.
    pub minibatches: usize,
    /// Global gradient-norm clip.
    pub max_grad_norm: f32,
    /// Steps per env per rollout.
    pub rollout: usize,
    /// What GAE makes of an episode cut by a time limit; `None`: the family's rule
    /// ([`TimeLimit::default_for`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_limit: Option<TimeLimit>,
}

/// What a learner makes of an episode cut by a time limit (a truncation).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TimeLimit {
    /// The cut is not part of the task: the last transition's reward gains
    /// `gamma * V(final state)`, as if the episode went on (gymnasium's truncation).
    Bootstrap,
    /// The cut ends the return: no value after it (the package's `done`).
    Terminal,
}

impl TimeLimit {
    /// LBF: terminal. lbforaging ends an episode at its step limit with `done`, and
    /// the paper's learners take that as the end. RWARE: bootstrap. The warehouse has
    /// no terminal state: every episode ends at the limit, which the observation does
    /// not show, so a terminal there would teach the critic that value collapses near
    /// step 500 for no reason it can see.
    pub fn default_for(family: Family) -> Self {
        match family {
            Family::Lbf => TimeLimit::Terminal,
            Family::Rware => TimeLimit::Bootstrap,
        }
    }

    /// Its name on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            TimeLimit::Bootstrap => "bootstrap",
            TimeLimit::Terminal => "terminal",
        }
    }
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            hidden: vec![64, 64],
            lr: 3e-4,
            gamma: 0.99,
            lambda: 0.95,
            clip: 0.2,
            entropy: 0.01,
            value_coef: 0.5,
            epochs: 4,
            minibatches: 4,
            max_grad_norm: 0.5,
            rollout: 64,
            time_limit: None,
        }
    }
}

/// Running mean and variance of the observation entries (Welford, batched).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunningNorm {
    /// Per-entry mean.
    pub mean: Vec<f64>,
    /// Per-entry variance.
    pub var: Vec<f64>,
    /// Rows seen.
    pub count: f64,
}

impl RunningNorm {
    /// Zero mean, unit variance, for `n` entries.
    pub fn new(n: usize) -> Self {
        Self {
            mean: vec![0.0; n],
            var: vec![1.0; n],
            count: 1e-4,
        }
    }

    /// Merges a batch of rows (the parallel-variance formula).
    pub fn update(&mut self, rows: &[f32], n: usize) {
        let m = (rows.len() / n) as f64;
        if m == 0.0 {
            return;
        }
        for k in 0..n {
            let col = rows.chunks_exact(n).map(|r| f64::from(r[k]));
            let bm = col.clone().sum::<f64>() / m;
            let bv = col.map(|v| (v - bm) * (v - bm)).sum::<f64>() / m;
            let delta = bm - self.mean[k];
            let total = self.count + m;
            self.mean[k] += delta * m / total;
            let m2 = self.var[k] * self.count + bv * m + delta * delta * self.count * m / total;
            self.var[k] = m2 / total;
        }
        self.count += m;
    }

    /// `(x - mean) / sqrt(var + 1e-8)`, clipped to [-10, 10].
    pub fn apply(&self, x: f32, k: usize) -> f32 {
        (((f64::from(x) - self.mean[k]) / (self.var[k] + 1e-8).sqrt()) as f32).clamp(-10.0, 10.0)
    }
}

/// The per-row PPO policy loss (clipped surrogate minus the entropy bonus) and its
/// gradient with respect to the logits, averaged over `rows` rows.
///
/// `logits`: rows x actions; returns `(loss, entropy mean, clip fraction)` and writes
/// dLoss/dlogits into `grad`.
#[allow(clippy::too_many_arguments)]
pub fn policy_loss(
    logits: &[f32],
    actions: &[usize],
    old_logp: &[f32],
    advantages: &[f32],
    n_actions: usize,
    clip: f32,
    entropy_coef: f32,
    grad: &mut [f32],
) -> (f32, f32, f32) {
    let rows = actions.len();
    let inv = 1.0 / rows as f32;
    let (mut loss, mut entropy, mut clipped) = (0.0f32, 0.0f32, 0usize);
    let mut p = vec![0.0f32; n_actions];
    for r in 0..rows {
        let z = &logits[r * n_actions..(r + 1) * n_actions];
        let max = z.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let sum: f32 = z.iter().map(|v| (v - max).exp()).sum();
        let log_sum = sum.ln() + max;
        for (pk, zk) in p.iter_mut().zip(z) {
            *pk = (zk - log_sum).exp();
        }
        let logp = z[actions[r]] - log_sum;
        let h: f32 = -z
            .iter()
            .zip(&p)
            .map(|(zk, pk)| pk * (zk - log_sum))
            .sum::<f32>();
        let ratio = (logp - old_logp[r]).exp();
        let a = advantages[r];
        let unclipped = ratio * a;
        let clipped_v = ratio.clamp(1.0 - clip, 1.0 + clip) * a;
        // The min picks the unclipped term exactly when its gradient flows.
        let active = unclipped <= clipped_v;
        clipped += usize::from(!active);
        loss += -unclipped.min(clipped_v) * inv - entropy_coef * h * inv;
        entropy += h * inv;
        let g_logp = if active { -a * ratio } else { 0.0 };
        let g = &mut grad[r * n_actions..(r + 1) * n_actions];
        for k in 0..n_actions {
            let onehot = if k == actions[r] { 1.0 } else { 0.0 };
            let logpk = z[k] - log_sum;
            // dH/dz_k = -p_k (log p_k + H)
            let dh = -p[k] * (logpk + h);
            g[k] = inv * (g_logp * (onehot - p[k]) - entropy_coef * dh);
        }
    }
    (loss, entropy, clipped as f32 * inv)
}

/// GAE(lambda) over one agent's trajectory slice: `advantages[t]` and `returns[t]`.
#[allow(clippy::too_many_arguments)]
pub fn gae(
    rewards: &[f32],
    values: &[f32],
    dones: &[bool],
    last_value: f32,
    gamma: f32,
    lambda: f32,
    advantages: &mut [f32],
    returns: &mut [f32],
) {
    let mut next_value = last_value;
    let mut acc = 0.0f32;
    for t in (0..rewards.len()).rev() {
        let not_done = if dones[t] { 0.0 } else { 1.0 };
        let delta = rewards[t] + gamma * next_value * not_done - values[t];
        acc = delta + gamma * lambda * not_done * acc;
        advantages[t] = acc;
        returns[t] = acc + values[t];
        next_value = values[t];
    }
}

/// The shared policy: actor and critic networks, the observation normaliser and
/// the optimisers. Input row = normalised observation ++ one-hot agent index.
#[derive(Clone, Debug)]
pub struct PpoAgent {
    /// Hyper-parameters.
    pub config: PpoConfig,
    /// Observation length (one agent).
    pub obs_len: usize,
    /// Agents (one-hot width).
    pub n_agents: usize,
    /// Actions.
    pub n_actions: usize,
    /// Policy network: logits.
    pub actor: Mlp,
    /// Value network.
    pub critic: Mlp,
    /// Observation statistics.
    pub norm: RunningNorm,
    actor_opt: Adam,
    critic_opt: Adam,
    cache_a: MlpCache,
    cache_c: MlpCache,
}

/// One rollout's samples, flat over (step, env, agent).
#[derive(Clone, Debug, Default)]
pub struct Rollout {
    /// Raw observations (rows x obs_len).
    pub obs: Vec<f32>,
    /// Agent index per row.
    pub agent: Vec<usize>,
    /// Actions taken.
    pub actions: Vec<usize>,
    /// Their log-probabilities under the behaviour policy.
    pub logp: Vec<f32>,
    /// Advantages (after [`gae`]).
    pub advantages: Vec<f32>,
    /// Value targets (after [`gae`]).
    pub returns: Vec<f32>,
}

/// What one PPO update did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct UpdateStats {
    /// Mean policy loss over the minibatches.
    pub policy_loss: f32,
    /// Mean value loss.
    pub value_loss: f32,
    /// Mean policy entropy.
    pub entropy: f32,
    /// Fraction of clipped rows.
    pub clip_fraction: f32,
}

impl PpoAgent {
    /// A fresh agent.
    pub fn new(
        config: PpoConfig,
        obs_len: usize,
        n_agents: usize,
        n_actions: usize,
        rng: &mut Xoshiro256PlusPlus,
    ) -> Self {
        let input = obs_len + n_agents;
        let mut sizes = vec![input];
        sizes.extend_from_slice(&config.hidden);
        let actor = Mlp::new(&[sizes.clone(), vec![n_actions]].concat(), 0.01, rng);
        let critic = Mlp::new(&[sizes, vec![1]].concat(), 1.0, rng);
        Self {
            actor_opt: Adam::new(actor.n_params(), config.lr),
            critic_opt: Adam::new(critic.n_params(), config.lr),
            norm: RunningNorm::new(obs_len),
            actor,
            critic,
            config,
            obs_len,
            n_agents,
            n_actions,
            cache_a: MlpCache::default(),
            cache_c: MlpCache::default(),
        }
    }

    /// Network input rows for observations `obs` (rows x obs_len) of agents `agent`.
    pub fn inputs(&self, obs: &[f32], agent: &[usize], out: &mut Vec<f32>) {
        let width = self.obs_len + self.n_agents;
        out.clear();
        out.resize(agent.len() * width, 0.0);
        for (r, (row, &a)) in out.chunks_exact_mut(width).zip(agent).enumerate() {
            for k in 0..self.obs_len {
                row[k] = self.norm.apply(obs[r * self.obs_len + k], k);
            }
            row[self.obs_len + a] = 1.0;
        }
    }

    /// Logits for input rows.
    pub fn logits(&mut self, inputs: &[f32], rows: usize) -> Vec<f32> {
        self.actor.forward(inputs, rows, &mut self.cache_a).to_vec()
    }

    /// Values for input rows.
    pub fn values(&mut self, inputs: &[f32], rows: usize) -> Vec<f32> {
        self.critic
            .forward(inputs, rows, &mut self.cache_c)
            .to_vec()
    }

    /// Samples one action per row (or the argmax with `greedy`); returns (action, log-prob).
    pub fn sample(
        &self,
        logits: &[f32],
        greedy: bool,
        rng: &mut Xoshiro256PlusPlus,
    ) -> Vec<(usize, f32)> {
        logits
            .chunks_exact(self.n_actions)
            .map(|z| {
                let max = z.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let sum: f32 = z.iter().map(|v| (v - max).exp()).sum();
                let log_sum = sum.ln() + max;
                let a = if greedy {
                    (0..z.len())
                        .max_by(|&i, &j| z[i].total_cmp(&z[j]))
                        .unwrap_or(0)
                } else {
                    let u = unit(rng) as f32;
                    let mut acc = 0.0;
                    let mut pick = z.len() - 1;
                    for (k, zk) in z.iter().enumerate() {
                        acc += (zk - log_sum).exp();
                        if u < acc {
                            pick = k;
                            break;
                        }
                    }
                    pick
                };
                (a, z[a] - log_sum)
            })
            .collect()
    }

    /// PPO epochs over a rollout (advantages normalised per minibatch).
    pub fn update(&mut self, data: &Rollout, rng: &mut Xoshiro256PlusPlus) -> UpdateStats {
        let rows = data.actions.len();
        let mut order: Vec<usize> = (0..rows).collect();
        let mb = rows.div_ceil(self.config.minibatches.max(1));
        let (mut inputs, mut obs, mut agent) = (Vec::new(), Vec::new(), Vec::new());
        let mut grad_a = vec![0.0f32; self.actor.n_params()];
        let mut grad_c = vec![0.0f32; self.critic.n_params()];
        let mut stats = UpdateStats::default();
        let mut batches = 0.0f32;
        for _ in 0..self.config.epochs {
            // Fisher-Yates with our stream: the order is part of the seeded run.
            for i in (1..rows).rev() {
                let j = crate::rng::uniform_index(rng, i + 1);
                order.swap(i, j);
            }
            for chunk in order.chunks(mb) {
                obs.clear();
                agent.clear();
                for &r in chunk {
                    obs.extend_from_slice(&data.obs[r * self.obs_len..(r + 1) * self.obs_len]);
                    agent.push(data.agent[r]);
                }
                self.inputs(&obs, &agent, &mut inputs);
                let m = chunk.len();
                let actions: Vec<usize> = chunk.iter().map(|&r| data.actions[r]).collect();
                let old: Vec<f32> = chunk.iter().map(|&r| data.logp[r]).collect();
                let mut adv: Vec<f32> = chunk.iter().map(|&r| data.advantages[r]).collect();
                let mean = adv.iter().sum::<f32>() / m as f32;
                let sd =
                    (adv.iter().map(|a| (a - mean) * (a - mean)).sum::<f32>() / m as f32).sqrt();
                adv.iter_mut().for_each(|a| *a = (*a - mean) / (sd + 1e-8));
                // Actor.
                let logits = self.actor.forward(&inputs, m, &mut self.cache_a).to_vec();
                let mut dlogits = vec![0.0f32; logits.len()];
                let (pl, ent, cf) = policy_loss(
                    &logits,
                    &actions,
                    &old,
                    &adv,
                    self.n_actions,
                    self.config.clip,
                    self.config.entropy,
                    &mut dlogits,
                );
                grad_a.fill(0.0);
                self.actor
                    .backward(&mut self.cache_a, &dlogits, &mut grad_a);
                clip_grad_norm(&mut grad_a, self.config.max_grad_norm);
                self.actor_opt.step(&mut self.actor.params, &grad_a);
                // Critic: value_coef * mean (V - R)^2.
                let values = self.critic.forward(&inputs, m, &mut self.cache_c).to_vec();
                let mut dv = vec![0.0f32; m];
                let mut vl = 0.0f32;
                for (k, &r) in chunk.iter().enumerate() {
                    let e = values[k] - data.returns[r];
                    vl += e * e / m as f32;
                    dv[k] = self.config.value_coef * 2.0 * e / m as f32;
                }
                grad_c.fill(0.0);
                self.critic.backward(&mut self.cache_c, &dv, &mut grad_c);
                clip_grad_norm(&mut grad_c, self.config.max_grad_norm);
                self.critic_opt.step(&mut self.critic.params, &grad_c);
                stats.policy_loss += pl;
                stats.value_loss += vl;
                stats.entropy += ent;
                stats.clip_fraction += cf;
                batches += 1.0;
            }
        }
        let b = batches.max(1.0);
        UpdateStats {
            policy_loss: stats.policy_loss / b,
            value_loss: stats.value_loss / b,
            entropy: stats.entropy / b,
            clip_fraction: stats.clip_fraction / b,
        }
    }
}

/// A trained policy as saved to disk (`policy.json`, format `pfmarl-ppo/1`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Checkpoint {
    /// `"pfmarl-ppo/1"`.
    pub format: String,
    /// The env id it was trained on.
    pub env: String,
    /// The observation condition it was trained under.
    pub condition: String,
    /// What the filtered condition handed the policy (`map` or `mean:K`); `map` when
    /// absent (checkpoints written before the field existed).
    #[serde(default = "map_input")]
    pub filtered_input: String,
    /// The filter variant of that condition (`paper` or `guided`), which `pfmarl eval
    /// --policy` runs unless asked for another; absent in checkpoints that do not say.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub filter_variant: Option<String>,
    /// Env steps trained.
    pub env_steps: u64,
    /// Hyper-parameters.
    pub config: PpoConfig,
    /// Observation length, agents, actions.
    pub obs_len: usize,
    /// Agents (one-hot width).
    pub n_agents: usize,
    /// Actions.
    pub n_actions: usize,
    /// Policy network.
    pub actor: Mlp,
    /// Value network.
    pub critic: Mlp,
    /// Observation statistics.
    pub norm: RunningNorm,
}

fn map_input() -> String {
    "map".into()
}

/// The checkpoint format tag.
pub const CHECKPOINT_FORMAT: &str = "pfmarl-ppo/1";

impl PpoAgent {
    /// The agent's networks and statistics as a checkpoint.
    pub fn checkpoint(&self, env: &str, condition: &str, env_steps: u64) -> Checkpoint {
        Checkpoint {
            format: CHECKPOINT_FORMAT.into(),
            env: env.into(),
            condition: condition.into(),
            filtered_input: map_input(),
            filter_variant: None,
            env_steps,
            config: self.config.clone(),
            obs_len: self.obs_len,
            n_agents: self.n_agents,
            n_actions: self.n_actions,
            actor: self.actor.clone(),
            critic: self.critic.clone(),
            norm: self.norm.clone(),
        }
    }

    /// An agent restored from a checkpoint (fresh optimiser state).
    pub fn from_checkpoint(c: &Checkpoint) -> Result<Self, CheckpointError> {
        if c.format != CHECKPOINT_FORMAT {
            return Err(CheckpointError::Format(c.format.clone()));
        }
        let input = c.obs_len + c.n_agents;
        let ok = |m: &Mlp, out: usize| {
            m.sizes.first() == Some(&input)
                && m.sizes.last() == Some(&out)
                && m.params.len() == expected_params(&m.sizes)
        };
        if !ok(&c.actor, c.n_actions)
            || !ok(&c.critic, 1)
            || c.norm.mean.len() != c.obs_len
            || c.norm.var.len() != c.obs_len
        {
            return Err(CheckpointError::Shapes);
        }
        Ok(Self {
            actor_opt: Adam::new(c.actor.n_params(), c.config.lr),
            critic_opt: Adam::new(c.critic.n_params(), c.config.lr),
            config: c.config.clone(),
            obs_len: c.obs_len,
            n_agents: c.n_agents,
            n_actions: c.n_actions,
            actor: c.actor.clone(),
            critic: c.critic.clone(),
            norm: c.norm.clone(),
            cache_a: MlpCache::default(),
            cache_c: MlpCache::default(),
        })
    }
}

/// A learner's whole state: its policy checkpoint and both optimisers' moments and
/// step counts, what a resumed training run needs to go on bit for bit (a
/// [`Checkpoint`] alone restarts Adam from zero).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AgentState {
    /// Networks, normaliser and shapes.
    pub policy: Checkpoint,
    /// The actor's optimiser.
    pub actor_opt: Adam,
    /// The critic's optimiser.
    pub critic_opt: Adam,
}

impl PpoAgent {
    /// The learner's whole state (the checkpoint's env, condition and steps as given).
    pub fn state(&self, env: &str, condition: &str, env_steps: u64) -> AgentState {
        AgentState {
            policy: self.checkpoint(env, condition, env_steps),
            actor_opt: self.actor_opt.clone(),
            critic_opt: self.critic_opt.clone(),
        }
    }

    /// The learner restored from its state, optimisers included.
    pub fn from_state(s: &AgentState) -> Result<Self, CheckpointError> {
        let mut agent = Self::from_checkpoint(&s.policy)?;
        if !s.actor_opt.fits(agent.actor.n_params()) || !s.critic_opt.fits(agent.critic.n_params())
        {
            return Err(CheckpointError::Optimiser);
        }
        agent.actor_opt = s.actor_opt.clone();
        agent.critic_opt = s.critic_opt.clone();
        Ok(agent)
    }
}

/// Why a checkpoint cannot be restored.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CheckpointError {
    /// Another format (or version) than this build writes.
    #[error("not a {CHECKPOINT_FORMAT} checkpoint (format {0:?})")]
    Format(String),
    /// Layer sizes or normaliser lengths that do not fit the recorded shapes.
    #[error(
        "checkpoint shapes are inconsistent: the layer sizes or the normaliser do not match its obs_len, n_agents and n_actions"
    )]
    Shapes,
    /// Optimiser moments of another length than the networks' parameters.
    #[error("the optimiser state does not fit the networks' parameter counts")]
    Optimiser,
}

fn expected_params(sizes: &[usize]) -> usize {
    sizes.windows(2).map(|w| w[0] * w[1] + w[1]).sum()
}
