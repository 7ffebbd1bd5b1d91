//! The paper's Algorithm 1, made precise in docs/filter.md.

use super::model::{Kept, Model, MutationRates};
use super::phases::{Lap, Phase, PhaseTimes};
use super::variant::{Guided, LogitKernel, Variant, accumulate_weights, systematic};
use crate::rng::stream;
use rand_xoshiro::Xoshiro256PlusPlus;
use thiserror::Error;
use wide::{f32x8, i32x8, u32x8};

/// Distinguishes a filter's init stream from its update stream.
const INIT_STREAM_SALT: u64 = 0x1417_0000_0000_0001;

/// How the particles are first drawn (docs/filter.md, Initialisation).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum InitMode {
    /// From the env's reset distribution only.
    Prior,
    /// Consistent with the first joint observation, the rest from the prior.
    Observation,
}

/// The filter's hyperparameters, validated by [`FilterConfig::validate`].
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct FilterConfig {
    /// Number of particles J.
    pub particles: usize,
    /// Weight memory of Eq. 3: `w <- alpha*w + (1-alpha)*softmax(logits)`, in `[0, 1)`.
    pub alpha: f32,
    /// Fraction of particles kept each update, in `(0, 1]`; the rest are refilled.
    pub beta: f32,
    /// Mutation probabilities of a refilled copy.
    pub mutation: MutationRates,
    /// How particles are first drawn.
    pub init: InitMode,
    /// Root seed of the filter's random stream.
    pub seed: u64,
    /// The paper's filter or the guided one (docs/filter.md, Variants).
    pub variant: Variant,
}

impl Default for FilterConfig {
    /// The documented defaults (docs/filter.md).
    fn default() -> Self {
        Self {
            particles: 1024,
            alpha: 0.5,
            beta: 0.5,
            mutation: MutationRates::default(),
            init: InitMode::Observation,
            seed: 0,
            variant: Variant::Paper,
        }
    }
}

/// A filter config that cannot work, and what to change.
#[derive(Debug, Error, PartialEq)]
pub enum FilterConfigError {
    /// `particles == 0`.
    #[error("particles (J) must be at least 1")]
    NoParticles,
    /// More particles than the u32 index space.
    #[error("particles (J) = {0} is too large: at most 2^31")]
    TooManyParticles(usize),
    /// `alpha` outside `[0, 1)`.
    #[error("alpha = {0} must be in [0, 1): 1 would ignore every observation")]
    Alpha(f32),
    /// `beta` outside `(0, 1]`.
    #[error("beta = {0} must be in (0, 1]: the fraction of particles kept each update")]
    Beta(f32),
    /// A guided-variant parameter out of its range.
    #[error("guided variant: {name} = {value} must be {range}")]
    Guided {
        /// Which parameter.
        name: &'static str,
        /// Its value.
        value: f32,
        /// The range it must be in.
        range: &'static str,
    },
    /// A mutation probability outside `[0, 1]`.
    #[error("mutation rate {name} = {value} must be in [0, 1]")]
    MutationRate {
        /// Which rate.
        name: &'static str,
        /// Its value.
        value: f32,
    },
}

/// Why a filter refused an update; the filter is unchanged.
#[derive(Debug, Error, PartialEq)]
pub enum UpdateError {
    /// A joint action or observation of the wrong length.
    #[error("{what} has {got} values but the filter needs {expected}")]
    Length {
        /// Which input.
        what: &'static str,
        /// Values needed.
        expected: usize,
        /// Values given.
        got: usize,
    },
    /// An observation value that is NaN or infinite.
    #[error("joint_obs[{index}] is {value}, but observations must be finite")]
    NonFinite {
        /// Where in the joint observation.
        index: usize,
        /// The value.
        value: f32,
    },
}

impl FilterConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), FilterConfigError> {
        if self.particles == 0 {
            return Err(FilterConfigError::NoParticles);
        }
        if self.particles > 1 << 31 {
            return Err(FilterConfigError::TooManyParticles(self.particles));
        }
        if !(0.0..1.0).contains(&self.alpha) {
            return Err(FilterConfigError::Alpha(self.alpha));
        }
        if !(self.beta > 0.0 && self.beta <= 1.0) {
            return Err(FilterConfigError::Beta(self.beta));
        }
        let m = self.mutation;
        for (name, value) in [
            ("step", m.step),
            ("attribute", m.attribute),
            ("redraw", m.redraw),
        ] {
            if !(0.0..=1.0).contains(&value) {
                return Err(FilterConfigError::MutationRate { name, value });
            }
        }
        if let Variant::Guided(g) = self.variant {
            let checks = [
                (
                    "scale",
                    g.scale,
                    g.scale.is_finite() && g.scale > 0.0,
                    "finite and > 0",
                ),
                (
                    "copy_weight",
                    g.copy_weight,
                    g.copy_weight > 0.0 && g.copy_weight <= 1.0,
                    "in (0, 1]",
                ),
                (
                    "propose",
                    g.propose,
                    (0.0..=1.0).contains(&g.propose),
                    "in [0, 1]",
                ),
            ];
            for (name, value, ok, range) in checks {
                if !ok {
                    return Err(FilterConfigError::Guided { name, value, range });
                }
            }
        }
        Ok(())
    }

    /// K = round(beta * J), the particles kept (at least 1).
    pub fn kept(&self) -> usize {
        ((self.beta as f64 * self.particles as f64).round() as usize).clamp(1, self.particles)
    }
}

/// One particle filter: J particles of a [`Model`] and their weights.
#[derive(Clone)]
pub struct ParticleFilter<M: Model> {
    model: M,
    config: FilterConfig,
    rng: Xoshiro256PlusPlus,
    front: M::Batch,
    /// The second buffer, only for beta < 1/2 (M > K), where the refill cannot be in place.
    back: Option<SecondBuffer<M::Batch>>,
    weights: Vec<f32>,
    /// The scratch [`ParticleFilter::update`] uses (empty in a bank's filters, which
    /// use their thread's).
    scratch: Scratch<M::Scratch>,
    updates: u64,
    /// Copies made and copies identical to their source, counted while `count_copies`.
    copy_census: Option<CopyCensus>,
}

/// How many refilled copies came out identical to their source (the mutation and the
/// proposal changed nothing, or changed it back): such a copy is a wasted particle.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CopyCensus {
    /// Copies made.
    pub copies: u64,
    /// Of them, identical to their source.
    pub identical: u64,
}

impl CopyCensus {
    /// Adds another census.
    pub fn add(&mut self, other: CopyCensus) {
        self.copies += other.copies;
        self.identical += other.identical;
    }

    /// The identical share (0 with no copies).
    pub fn identical_share(&self) -> f64 {
        self.identical as f64 / self.copies.max(1) as f64
    }
}

/// The per-update scratch of a filter: logits, selection keys, masks and index lists.
///
/// Nothing in it outlives an update, so filters updated one after another on a thread
/// can share one: a [`crate::filter::FilterBank`] keeps one per thread, which stays
/// in that core's cache, instead of one per filter, each fetched from memory and
/// written back once per update (about 3% of a reference update on 2 threads).
///
/// `T` is the model's own scratch ([`Model::Scratch`]; `()` for LBF).
#[derive(Clone, Debug, Default)]
pub struct Scratch<T = ()> {
    /// The logits; after the selection, the packed weights (it swaps with the weights).
    logits: Vec<f32>,
    keys: Vec<u64>,
    /// The selection as sets: kept, and (when M < K) the M best; bit i of word i / 64.
    kept_mask: Vec<u64>,
    best_mask: Vec<u64>,
    /// The kept indices, ascending; then the copies' sources.
    kept: Vec<u32>,
    sources: Vec<u32>,
    /// 0..J, the sources of copies of a whole prefix (and of in-place mutations).
    slots: Vec<u32>,
    /// The model's tables.
    model: T,
}

impl<T: Default> Scratch<T> {
    /// Scratch for filters of `particles` particles (the model's part empty until the
    /// first update; [`Scratch::for_model`] sizes it too).
    pub fn new(particles: usize) -> Self {
        let mut s = Self::default();
        s.fit(particles);
        s
    }
}

impl<T> Scratch<T> {
    /// Scratch for filters of `particles` particles of `model`.
    pub fn for_model<M: Model<Scratch = T>>(model: &M, particles: usize) -> Self {
        let mut s = Scratch {
            logits: Vec::new(),
            keys: Vec::new(),
            kept_mask: Vec::new(),
            best_mask: Vec::new(),
            kept: Vec::new(),
            sources: Vec::new(),
            slots: Vec::new(),
            model: model.new_scratch(),
        };
        s.fit(particles);
        s
    }
}

impl Scratch {
    /// Bytes a scratch for `particles` particles holds.
    pub fn bytes_for(particles: usize) -> usize {
        4 * 4 * particles + 8 * (particles + 2 * particles.div_ceil(64))
    }
}

impl<T> Scratch<T> {
    /// Bytes the filter's part holds.
    pub fn bytes(&self) -> usize {
        4 * (self.logits.len() + self.kept.len() + self.sources.len() + self.slots.len())
            + 8 * (self.keys.len() + self.kept_mask.len() + self.best_mask.len())
    }
}

impl<T> Scratch<T> {
    /// Sizes every buffer for J = `particles`; allocates only if they are sized for
    /// another J (so once per thread in a bank, whose filters share J).
    fn fit(&mut self, particles: usize) {
        let j = particles;
        if self.slots.len() == j && self.logits.len() == j {
            return;
        }
        self.logits = vec![0.0; j];
        self.keys = vec![0; j];
        self.kept_mask = vec![0; j.div_ceil(64)];
        self.best_mask = vec![0; j.div_ceil(64)];
        self.kept = vec![0; j];
        self.sources = vec![0; j];
        self.slots = (0..j as u32).collect();
    }
}

/// The double buffer of the gather path, with its index scratch.
#[derive(Clone)]
struct SecondBuffer<B> {
    batch: B,
    weights: Vec<f32>,
    gather: Vec<u32>,
}

impl<M: Model> ParticleFilter<M> {
    /// A filter whose particles are drawn as `config.init` says, using stream
    /// `(config.seed, stream_index)`; `first_obs` is the joint observation at reset.
    pub fn new(
        model: M,
        config: FilterConfig,
        stream_index: u64,
        first_obs: &[f32],
    ) -> Result<Self, FilterConfigError> {
        config.validate()?;
        let mut front = model.new_batch(config.particles);
        // The init draws come from a stream of their own, so the update stream does
        // not depend on how many draws the init took.
        let mut rng = stream(config.seed ^ INIT_STREAM_SALT, stream_index);
        match config.init {
            InitMode::Prior => model.sample_prior(&mut front, &mut rng),
            InitMode::Observation => model.sample_from_observation(&mut front, first_obs, &mut rng),
        }
        let mut filter = Self::with_particles(model, config, stream_index, front)?;
        if let Variant::Guided(g) = config.variant {
            // The first observation weighs the first particles too, so that the estimate
            // at reset is the particle that agrees with it best, not the first drawn.
            let mut logits = vec![0.0; config.particles];
            let mut scratch = filter.model.new_scratch();
            filter.model.logits_with(
                LogitKernel::NegSquaredDistance,
                &filter.front,
                first_obs,
                &mut logits,
                &mut scratch,
            );
            accumulate_weights(&mut filter.weights, &mut logits, g.scale);
        }
        Ok(filter)
    }

    /// A filter over given particles (uniform weights), e.g. from a custom initialisation.
    pub fn with_particles(
        model: M,
        config: FilterConfig,
        stream_index: u64,
        particles: M::Batch,
    ) -> Result<Self, FilterConfigError> {
        config.validate()?;
        let j = config.particles;
        let needs_second_buffer = j - config.kept() > config.kept();
        let back = needs_second_buffer.then(|| SecondBuffer {
            batch: model.new_batch(j),
            weights: vec![0.0; j],
            gather: vec![0; j],
        });
        Ok(Self {
            back,
            front: particles,
            model,
            config,
            rng: stream(config.seed, stream_index),
            weights: vec![1.0 / j as f32; j],
            scratch: Scratch::new(j),
            updates: 0,
            copy_census: None,
        })
    }

    /// One update (Algorithm 1): motion, logits (Eq. 2), weights (Eq. 3), top-beta
    /// selection and refill with mutated copies of the best. Allocates nothing, except
    /// once for a filter cloned from a [`crate::filter::FilterBank`], whose filters
    /// keep no scratch of their own.
    ///
    /// Afterwards slots `0..K` hold the kept particles in index order and slots `K..J`
    /// the copies, so the mutation runs over contiguous lanes. When beta >= 1/2
    /// (M <= K) this happens in place; otherwise the new set is gathered into the
    /// second buffer (allocated only for such configs) and the buffers swap.
    pub fn update(
        &mut self,
        joint_action: &[M::Action],
        joint_obs: &[f32],
    ) -> Result<(), UpdateError> {
        self.check_inputs(joint_action, joint_obs)?;
        let mut scratch = std::mem::take(&mut self.scratch);
        self.step(&mut scratch, joint_action, joint_obs, None);
        self.scratch = scratch;
        Ok(())
    }

    /// [`ParticleFilter::update`] with the scratch given, e.g. one per thread shared by
    /// the filters that thread updates. The result is the same whatever `scratch` held
    /// before. Allocates only if `scratch` was sized for another J.
    pub fn update_with(
        &mut self,
        scratch: &mut Scratch<M::Scratch>,
        joint_action: &[M::Action],
        joint_obs: &[f32],
    ) -> Result<(), UpdateError> {
        self.check_inputs(joint_action, joint_obs)?;
        self.step(scratch, joint_action, joint_obs, None);
        Ok(())
    }

    /// Refuses inputs of the wrong length, and observations that are NaN or infinite:
    /// their logits would be NaN, and NaN weights would rank above every finite one.
    fn check_inputs(
        &self,
        joint_action: &[M::Action],
        joint_obs: &[f32],
    ) -> Result<(), UpdateError> {
        let n = self.model.n_agents();
        let lengths = [
            ("joint_action", n, joint_action.len()),
            ("joint_obs", n * self.model.obs_len(), joint_obs.len()),
        ];
        for (what, expected, got) in lengths {
            if expected != got {
                return Err(UpdateError::Length {
                    what,
                    expected,
                    got,
                });
            }
        }
        match joint_obs.iter().position(|x| !x.is_finite()) {
            Some(index) => Err(UpdateError::NonFinite {
                index,
                value: joint_obs[index],
            }),
            None => Ok(()),
        }
    }

    /// The update on inputs already checked (the bank checks a whole update's once),
    /// with its phases timed into `phases` when given. It reads as the paper's
    /// outline: reweight (motion, logits, blend), select, then compact and refill.
    pub(super) fn step(
        &mut self,
        scratch: &mut Scratch<M::Scratch>,
        joint_action: &[M::Action],
        joint_obs: &[f32],
        phases: Option<&mut PhaseTimes>,
    ) {
        let j = self.config.particles;
        scratch.fit(j);
        let s = scratch;
        let mut lap = Lap::start(phases);
        let variant = self.config.variant;
        self.motion_logits(
            variant.kernel(),
            joint_action,
            joint_obs,
            &mut s.logits,
            &mut s.model,
        );
        lap.end(Phase::MotionLogits);
        let min_w = match variant {
            Variant::Paper => blend(&mut self.weights, &mut s.logits, self.config.alpha),
            Variant::Guided(g) => accumulate(&mut self.weights, &mut s.logits, g.scale),
        };
        lap.end(Phase::Blend);
        let guided = match variant {
            Variant::Paper => None,
            Variant::Guided(g) => Some(g),
        };
        let kept = self.config.kept();
        if kept < j {
            if j - kept <= kept {
                let from_slots = self.select_in_place(s, guided.is_none());
                lap.end(Phase::Select);
                self.compact_in_place(s);
                lap.end(Phase::Compact);
                match guided {
                    None => self.refill_in_place(s, from_slots, min_w),
                    Some(g) => self.refill_guided_in_place(s, g, joint_obs),
                }
                lap.end(Phase::Refill);
                if self.copy_census.is_some() {
                    let sources = if from_slots && guided.is_none() {
                        &s.slots[..j - kept]
                    } else {
                        &s.sources[..j - kept]
                    };
                    self.census(sources, false);
                }
            } else if self.back.is_some() {
                self.select_into_back(s, guided);
                lap.end(Phase::Select);
                self.gather_into_back();
                lap.end(Phase::Compact);
                self.refill_back_and_swap(s, min_w, guided, joint_obs);
                lap.end(Phase::Refill);
                if self.copy_census.is_some() {
                    self.census(&[], true);
                }
            }
        }
        // beta = 1: every particle is kept with its weight, in its slot.
        self.updates += 1;
        lap.finish();
    }

    /// Moves the particles by the joint action and writes each one's logit (Eq. 2).
    #[inline(never)]
    fn motion_logits(
        &mut self,
        kernel: LogitKernel,
        joint_action: &[M::Action],
        joint_obs: &[f32],
        logits: &mut [f32],
        model_scratch: &mut M::Scratch,
    ) {
        self.model.motion_logits_with(
            kernel,
            &mut self.front,
            joint_action,
            joint_obs,
            logits,
            model_scratch,
        );
    }

    /// The M best are all kept (beta >= 1/2): marks and lists the kept, packs their
    /// weights to the front, and lists the copies' sources; true when the sources are
    /// a whole prefix (`Scratch::slots`), false when listed in `Scratch::sources`. The
    /// guided variant draws its sources itself (`list_best` false).
    #[inline(never)]
    fn select_in_place(&mut self, s: &mut Scratch<M::Scratch>, list_best: bool) -> bool {
        let (j, kept) = (self.config.particles, self.config.kept());
        let refill = j - kept;
        // The kept are the particles whose selection key is at most the K-th's.
        let kept_key = threshold_key(&self.weights, &mut s.keys, kept);
        // The logits are spent: their buffer takes the packed weights.
        let listed = pack_kept(
            &self.weights,
            &mut s.logits,
            kept_key,
            &mut s.kept_mask,
            &mut s.kept,
            M::KEPT_LIST,
        );
        std::mem::swap(&mut self.weights, &mut s.logits);
        debug_assert_eq!(listed, kept);
        if refill == kept || refill == 0 || !list_best {
            return true;
        }
        // Compaction keeps the index order, so ties between the kept still go to the
        // lower (original) index.
        let front = &self.weights[..kept];
        let best_key = threshold_key(front, &mut s.keys, refill);
        mark_at_most(front, best_key, &mut s.best_mask);
        let listed = list_marked(&s.best_mask, kept, &mut s.sources);
        debug_assert_eq!(listed, refill);
        false
    }

    /// Left-packs the kept particles' columns (their weights are packed already).
    #[inline(never)]
    fn compact_in_place(&mut self, s: &Scratch<M::Scratch>) {
        let kept = self.config.kept();
        let survivors = Kept {
            mask: &s.kept_mask,
            len: kept,
            indices: &s.kept[..if M::KEPT_LIST { kept } else { 0 }],
        };
        self.model.compact(&mut self.front, &survivors);
    }

    /// Copies the best onto slots K..J at the minimum weight and mutates the copies.
    #[inline(never)]
    fn refill_in_place(&mut self, s: &Scratch<M::Scratch>, from_slots: bool, min_w: f32) {
        let (j, kept) = (self.config.particles, self.config.kept());
        let refill = j - kept;
        let sources = if from_slots {
            &s.slots[..refill]
        } else {
            &s.sources[..refill]
        };
        self.weights[kept..].fill(min_w);
        self.model.refill(
            &mut self.front,
            sources,
            kept,
            &self.config.mutation,
            &mut self.rng,
        );
    }

    /// The guided refill in place: the copies' sources drawn from the kept by weight
    /// (systematic resampling), each copy at `copy_weight` times its source's weight,
    /// mutated, then moved toward the observation by the model's proposal.
    #[inline(never)]
    fn refill_guided_in_place(
        &mut self,
        s: &mut Scratch<M::Scratch>,
        g: Guided,
        joint_obs: &[f32],
    ) {
        let (j, kept) = (self.config.particles, self.config.kept());
        let u = crate::filter::noise::unit(&mut self.rng);
        let sources = &mut s.sources[..j - kept];
        systematic(&self.weights[..kept], u, sources);
        let (front, copies) = self.weights.split_at_mut(kept);
        for (w, &src) in copies.iter_mut().zip(sources.iter()) {
            *w = front[src as usize] * g.copy_weight;
        }
        self.model.refill(
            &mut self.front,
            sources,
            kept,
            &self.config.mutation,
            &mut self.rng,
        );
        self.model.propose(
            &mut self.front,
            kept..j,
            joint_obs,
            g.propose,
            &mut self.rng,
        );
    }

    /// Some of the M best are dropped ones (beta < 1/2): lists the new set for the
    /// second buffer, the kept and then the best, each in index order. The guided
    /// variant lists, after the kept, sources drawn from the kept by weight, and
    /// writes the new set's weights.
    #[inline(never)]
    fn select_into_back(&mut self, s: &mut Scratch<M::Scratch>, guided: Option<Guided>) {
        let (j, kept) = (self.config.particles, self.config.kept());
        let Some(back) = &mut self.back else { return };
        let kept_key = threshold_key(&self.weights, &mut s.keys, kept);
        mark_at_most(&self.weights, kept_key, &mut s.kept_mask);
        let listed = list_marked(&s.kept_mask, j, &mut back.gather[..kept]);
        debug_assert_eq!(listed, kept);
        if let Some(g) = guided {
            for (w, &i) in back.weights[..kept].iter_mut().zip(&back.gather[..kept]) {
                *w = self.weights[i as usize];
            }
            let u = crate::filter::noise::unit(&mut self.rng);
            let sources = &mut s.sources[..j - kept];
            systematic(&back.weights[..kept], u, sources);
            let (gather_kept, gather_copies) = back.gather.split_at_mut(kept);
            let (w_kept, w_copies) = back.weights.split_at_mut(kept);
            for ((to, w), &src) in gather_copies.iter_mut().zip(w_copies).zip(sources.iter()) {
                *to = gather_kept[src as usize];
                *w = w_kept[src as usize] * g.copy_weight;
            }
            return;
        }
        let best_key = threshold_key(&self.weights, &mut s.keys, j - kept);
        mark_at_most(&self.weights, best_key, &mut s.best_mask);
        let listed = list_marked(&s.best_mask, j, &mut back.gather[kept..]);
        debug_assert_eq!(listed, j - kept);
    }

    /// Gathers the listed particles and the kept weights into the second buffer.
    #[inline(never)]
    fn gather_into_back(&mut self) {
        let kept = self.config.kept();
        let Some(back) = &mut self.back else { return };
        self.model
            .gather(&self.front, &back.gather, &mut back.batch);
        for (w, &i) in back.weights[..kept].iter_mut().zip(&back.gather[..kept]) {
            *w = self.weights[i as usize];
        }
    }

    /// Mutates the copies where they now are (slots K..J of the second buffer) at the
    /// minimum weight (the guided variant: at the weights its selection wrote, then
    /// its proposal), and makes the second buffer the front.
    #[inline(never)]
    fn refill_back_and_swap(
        &mut self,
        s: &Scratch<M::Scratch>,
        min_w: f32,
        guided: Option<Guided>,
        joint_obs: &[f32],
    ) {
        let (j, kept) = (self.config.particles, self.config.kept());
        let Some(back) = &mut self.back else { return };
        if guided.is_none() {
            back.weights[kept..].fill(min_w);
        }
        self.model.refill(
            &mut back.batch,
            &s.slots[kept..],
            kept,
            &self.config.mutation,
            &mut self.rng,
        );
        if let Some(g) = guided {
            self.model.propose(
                &mut back.batch,
                kept..j,
                joint_obs,
                g.propose,
                &mut self.rng,
            );
        }
        std::mem::swap(&mut self.front, &mut back.batch);
        std::mem::swap(&mut self.weights, &mut back.weights);
    }

    /// Counts the last refill's copies identical to their sources: `sources[t]` is copy
    /// `K + t`'s, in the front; with `gathered`, the sources are the second buffer's
    /// gather list, in the previous front (now the back), and `sources` is not read.
    fn census(&mut self, sources: &[u32], gathered: bool) {
        let kept = self.config.kept();
        let (old, sources) = match (&self.back, gathered) {
            (Some(back), true) => (&back.batch, &back.gather[kept..]),
            _ => (&self.front, sources),
        };
        let identical = sources
            .iter()
            .enumerate()
            .filter(|&(t, &src)| {
                self.model
                    .same_particle(&self.front, kept + t, old, src as usize)
            })
            .count() as u64;
        if let Some(c) = &mut self.copy_census {
            c.add(CopyCensus {
                copies: sources.len() as u64,
                identical,
            });
        }
    }

    /// Starts (`true`, from zero) or stops counting the refills' copies that come out
    /// identical to their source ([`ParticleFilter::copy_census`]). A diagnostic: it
    /// compares every copy with its source after each update.
    pub fn count_copies(&mut self, on: bool) {
        self.copy_census = on.then(CopyCensus::default);
    }

    /// The copies counted since [`ParticleFilter::count_copies`] (`None` when off).
    pub fn copy_census(&self) -> Option<CopyCensus> {
        self.copy_census
    }

    /// The model.
    pub fn model(&self) -> &M {
        &self.model
    }

    /// The config.
    pub fn config(&self) -> &FilterConfig {
        &self.config
    }

    /// The current particles.
    pub fn particles(&self) -> &M::Batch {
        &self.front
    }

    /// The current (un-normalised) weights; selection only uses their order.
    pub fn weights(&self) -> &[f32] {
        &self.weights
    }

    /// Bytes of per-update scratch the filter holds beside its particles and weights:
    /// its [`Scratch`] (none in a bank's filters) and the second buffer's gather
    /// indices.
    pub fn scratch_bytes(&self) -> usize {
        self.scratch.bytes() + self.back.as_ref().map_or(0, |b| 4 * b.gather.len())
    }

    /// Drops the filter's own scratch, for a filter that is only updated with
    /// [`ParticleFilter::update_with`] (a bank's). A later `update` allocates it again.
    pub(crate) fn release_scratch(&mut self) {
        self.scratch = Scratch::default();
    }

    /// Updates done since construction.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// The index of the highest-weight particle (ties: lower index).
    pub fn map_index(&self) -> usize {
        first_max_index(&self.weights)
    }

    /// The MAP estimate: the highest-weight particle (the paper's).
    pub fn map_estimate(&self) -> M::State {
        self.model.state(&self.front, self.map_index())
    }

    /// The weighted mode: identical particles pooled, their weights summed; the
    /// state of largest total (ties: the one whose first particle has the lower index).
    pub fn mode_estimate(&self) -> (M::State, f32) {
        let j = self.config.particles;
        let mut keys = Vec::new();
        let mut bounds = Vec::with_capacity(j + 1);
        bounds.push(0);
        for i in 0..j {
            self.model.key(&self.front, i, &mut keys);
            bounds.push(keys.len());
        }
        let key = |i: usize| &keys[bounds[i]..bounds[i + 1]];
        let mut idx: Vec<usize> = (0..j).collect();
        idx.sort_by(|&a, &b| key(a).cmp(key(b)).then(a.cmp(&b)));
        let (mut best, mut best_w) = (idx[0], f32::NEG_INFINITY);
        let mut start = 0;
        while start < j {
            let mut end = start;
            let mut total = 0.0f64;
            while end < j && key(idx[end]) == key(idx[start]) {
                total += f64::from(self.weights[idx[end]]);
                end += 1;
            }
            let first = idx[start]; // the lowest index of the group
            let total = total as f32;
            if total > best_w || (total == best_w && first < best) {
                best = first;
                best_w = total;
            }
            start = end;
        }
        let sum: f32 = self.weights.iter().sum();
        (self.model.state(&self.front, best), best_w / sum)
    }
}

/// The index of the largest value, the first of equals (0 for an empty slice); NaNs
/// are never the largest. One pass of 8-lane maxima, then the first chunk that holds
/// the maximum: a few hundred nanoseconds for J = 4096, against microseconds for a
/// compare-and-branch loop, once per filter whenever an estimate is read.
pub fn first_max_index(values: &[f32]) -> usize {
    let (chunks, tail) = values.as_chunks::<8>();
    let mut lanes = f32x8::splat(f32::NEG_INFINITY);
    for c in chunks {
        // `max` keeps the running lane on a NaN input.
        lanes = lanes.max(f32x8::from(*c));
    }
    let max = lanes
        .to_array()
        .into_iter()
        .chain(tail.iter().copied())
        .fold(f32::NEG_INFINITY, |m, x| if x > m { x } else { m });
    let target = f32x8::splat(max);
    let at = chunks
        .iter()
        .position(|c| f32x8::from(*c).simd_eq(target).any())
        .map_or(8 * chunks.len(), |k| 8 * k);
    values[at..]
        .iter()
        .position(|&x| x == max)
        .map_or(0, |i| at + i)
}

/// [`accumulate_weights`], kept out of line so that profiles see the phase.
#[inline(never)]
fn accumulate(weights: &mut [f32], logits: &mut [f32], scale: f32) -> f32 {
    accumulate_weights(weights, logits, scale)
}

/// [`blend_weights`], kept out of line so that profiles (callgrind) see the phase.
#[inline(never)]
fn blend(weights: &mut [f32], logits: &mut [f32], alpha: f32) -> f32 {
    blend_weights(weights, logits, alpha)
}

/// Eq. 3: `w_i <- alpha*w_i + (1-alpha)*softmax(logits)_i`, the max subtracted
/// before `exp`. `logits` is overwritten with `exp(logit - max)`. Returns `min_i w_i`.
pub fn blend_weights(weights: &mut [f32], logits: &mut [f32], alpha: f32) -> f32 {
    let j = weights.len();
    let logits = &mut logits[..j];
    let chunks = j / 8;
    // The max and min in four independent lanes-wide accumulators with plain
    // `vmaxps`/`vminps`: `f32x8::max`'s NaN handling adds a compare and a blend to one
    // serial chain. Neither logits nor weights are NaN, and a max or min is the same in
    // any order.
    let max = max_of(logits);
    let mut sum = f32x8::ZERO;
    for c in logits.chunks_exact_mut(8) {
        let e = exp_nonpositive(load8(c) - f32x8::splat(max));
        c.copy_from_slice(&e.to_array());
        sum += e;
    }
    let mut total = sum.reduce_add();
    for l in &mut logits[8 * chunks..] {
        *l = (*l - max).exp();
        total += *l;
    }
    let scale = (1.0 - alpha) / total;
    let (alpha8, scale8) = (f32x8::splat(alpha), f32x8::splat(scale));
    let mut min_w = [f32x8::splat(f32::INFINITY); 4];
    let (groups, _) = weights.as_chunks_mut::<32>();
    for (g, e) in groups.iter_mut().zip(logits.as_chunks::<32>().0) {
        for (k, m) in min_w.iter_mut().enumerate() {
            let nw = load8(&g[8 * k..]) * alpha8 + load8(&e[8 * k..]) * scale8;
            g[8 * k..8 * k + 8].copy_from_slice(&nw.to_array());
            *m = m.fast_min(nw);
        }
    }
    let lanes = min_w[0]
        .fast_min(min_w[1])
        .fast_min(min_w[2].fast_min(min_w[3]));
    let mut min_w = lanes.to_array().into_iter().fold(f32::INFINITY, f32::min);
    let tail = 32 * (j / 32);
    for (w, &e) in weights[tail..].iter_mut().zip(&logits[tail..]) {
        *w = alpha * *w + e * scale;
        min_w = min_w.min(*w);
    }
    min_w
}

/// The max of `values` (none NaN), 32 at a time in four accumulators, then the tail.
#[inline(always)]
fn max_of(values: &[f32]) -> f32 {
    let mut acc = [f32x8::splat(f32::NEG_INFINITY); 4];
    let (groups, rest) = values.as_chunks::<32>();
    for g in groups {
        for (k, a) in acc.iter_mut().enumerate() {
            *a = a.fast_max(load8(&g[8 * k..]));
        }
    }
    let lanes = acc[0].fast_max(acc[1]).fast_max(acc[2].fast_max(acc[3]));
    lanes
        .to_array()
        .into_iter()
        .chain(rest.iter().copied())
        .fold(f32::NEG_INFINITY, f32::max)
}

/// `exp(x)` for `x <= 0` (what the softmax takes after the max subtraction), within
/// about 2 ulp of `f32::exp` down to -87 (below: a subnormal-or-zero result, here the
/// value at -87, which is negligible next to the max's exp(0) = 1). A short range
/// reduction and polynomial: `wide`'s general `exp` checks ranges the softmax never
/// reaches and costs several times more.
#[inline(always)]
pub fn exp_nonpositive(x: f32x8) -> f32x8 {
    let x = x.fast_max(f32x8::splat(-87.0));
    // exp(x) = 2^k e^r, k = round(x log2 e), r = x - k ln 2 in two parts (Cody-Waite),
    // so that r keeps its precision for large |x|; |r| <= ln 2 / 2.
    let m = neg_round_nonpositive(x * f32x8::splat(std::f32::consts::LOG2_E));
    let r = m.mul_add(f32x8::splat(0.693_359_4), x);
    let r = m.mul_add(f32x8::splat(-2.121_944_4e-4), r);
    // e^r, Taylor terms to degree 6 (relative error about 1.2e-7 on |r| <= ln 2 / 2).
    let c = [
        1.0,
        1.0,
        0.5,
        1.0 / 6.0,
        1.0 / 24.0,
        1.0 / 120.0,
        1.0 / 720.0,
    ];
    let mut p = f32x8::splat(c[6]);
    for &ci in c[..6].iter().rev() {
        p = p.mul_add(r, f32x8::splat(ci));
    }
    // 2^k with k = -m, an integer in -126..=0.
    let scale = bytemuck::cast::<i32x8, f32x8>((i32x8::splat(127) - m.fast_round_int()) << 23);
    p * scale
}

/// `-y.round()` (half away from zero, as `f32::round`) for `-2^23 < y <= 0`, in five
/// operations where `f32x8::round`'s general case (any sign, any size) takes eleven:
/// `trunc(|y| + 0.5)`, except that 0.5's predecessor, which the addition rounds up
/// to 1, gives 0.
#[inline(always)]
fn neg_round_nonpositive(y: f32x8) -> f32x8 {
    let a = -y;
    (a + f32x8::HALF).trunc() & a.simd_ne(f32x8::splat(0.5f32.next_down()))
}

/// Eight lanes from a slice of at least 8.
#[inline(always)]
fn load8(s: &[f32]) -> f32x8 {
    f32x8::new([s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7]])
}

/// Whether bit `i` of `mask` is set.
#[inline(always)]
fn bit(mask: &[u64], i: usize) -> bool {
    mask[i / 64] >> (i % 64) & 1 == 1
}

/// The lanes of 8 weights at `i..i + 8` whose selection key is at most `threshold`, as
/// the low 8 bits: weight above the threshold's, or equal to it at an index at most its.
#[inline(always)]
fn at_most(w: &[f32], i: usize, threshold: u64) -> u32 {
    at_most_chunk(w[i..i + 8].try_into().expect("8 lanes"), i, threshold)
}

/// [`at_most`] of the 8 weights `chunk`, particles `i..i + 8`.
#[inline(always)]
fn at_most_chunk(chunk: [f32; 8], i: usize, threshold: u64) -> u32 {
    // Weights are non-negative, so their bits order like their values, as i32 too.
    let t_bits = i32x8::splat(!((threshold >> 32) as u32) as i32);
    let t_index = i32x8::splat((threshold as u32) as i32);
    let bits = bytemuck::cast::<[f32; 8], i32x8>(chunk);
    let idx = i32x8::from([0, 1, 2, 3, 4, 5, 6, 7]) + i32x8::splat(i as i32);
    let hit = bits.simd_gt(t_bits) | (bits.simd_eq(t_bits) & !idx.simd_gt(t_index));
    bytemuck::cast::<i32x8, u32x8>(hit).to_bitmask()
}

/// Sets in `mask` exactly the bits of the particles whose selection key is at most
/// `threshold` (bit i of word i / 64), 8 weights per compare.
fn mark_at_most(weights: &[f32], threshold: u64, mask: &mut [u64]) {
    let j = weights.len();
    mask.fill(0);
    for chunk in 0..j / 8 {
        mask[chunk / 8] |= u64::from(at_most(weights, 8 * chunk, threshold)) << (8 * (chunk % 8));
    }
    for i in 8 * (j / 8)..j {
        if selection_key(weights[i], i) <= threshold {
            mask[i / 64] |= 1 << (i % 64);
        }
    }
}

/// The kept particles (selection key at most `threshold`) in one pass, 8 weights at a
/// time: their bits set in `mask`, their indices ascending into `out` (if `list`), and their
/// weights packed, in index order, to the front of `packed`; returns how many.
///
/// # Panics
/// If `packed` (or `out`, if `list`) is shorter than `weights`, or `mask` does not
/// cover it.
#[inline(always)]
fn pack_kept(
    weights: &[f32],
    packed: &mut [f32],
    threshold: u64,
    mask: &mut [u64],
    out: &mut [u32],
    list: bool,
) -> usize {
    let j = weights.len();
    assert!(packed.len() >= j && (!list || out.len() >= j) && mask.len() * 64 >= j);
    mask.fill(0);
    let iota = u32x8::from([0, 1, 2, 3, 4, 5, 6, 7]);
    let mut count = 0;
    // Chunk i's kept weights (and indices) packed on at `count`; count <= i, so both
    // 8-lane stores end by i + 8 <= j.
    let mut pack = |chunk: [f32; 8], i: usize, count: &mut usize| -> u32 {
        let bits = at_most_chunk(chunk, i, threshold);
        let perm = u32x8::from(LEFT_PACK[bits as usize]);
        if list {
            let idx = (iota + u32x8::splat(i as u32)).shuffle(perm);
            out[*count..*count + 8].copy_from_slice(&idx.to_array());
        }
        let w = bytemuck::cast::<[f32; 8], u32x8>(chunk).shuffle(perm);
        packed[*count..*count + 8].copy_from_slice(&bytemuck::cast::<u32x8, [f32; 8]>(w));
        *count += bits.count_ones() as usize;
        bits
    };
    // Whole mask words: 8 chunks each, the word built in a register.
    let (blocks, rest) = weights.as_chunks::<64>();
    for (w, (block, word)) in blocks.iter().zip(mask.iter_mut()).enumerate() {
        let (chunks, _) = block.as_chunks::<8>();
        for (k, &chunk) in chunks.iter().enumerate() {
            *word |= u64::from(pack(chunk, 64 * w + 8 * k, &mut count)) << (8 * k);
        }
    }
    let (chunks, tail) = rest.as_chunks::<8>();
    for (k, &chunk) in chunks.iter().enumerate() {
        let i = 64 * blocks.len() + 8 * k;
        mask[i / 64] |= u64::from(pack(chunk, i, &mut count)) << (i % 64);
    }
    for (t, &w) in tail.iter().enumerate() {
        let i = j - tail.len() + t;
        if selection_key(w, i) <= threshold {
            mask[i / 64] |= 1 << (i % 64);
            if list {
                out[count] = i as u32;
            }
            packed[count] = w;
            count += 1;
        }
    }
    count
}

/// The set bits of `mask` below `j`, ascending, into `out`; returns how many. Eight
/// bits at a time by left-packing, wherever `out` has room for a full 8-lane store.
fn list_marked(mask: &[u64], j: usize, out: &mut [u32]) -> usize {
    let iota = u32x8::from([0, 1, 2, 3, 4, 5, 6, 7]);
    let mut count = 0;
    for chunk in 0..j / 8 {
        let bits = (mask[chunk / 8] >> (8 * (chunk % 8))) as u32 & 0xFF;
        if count + 8 <= out.len() {
            count += left_pack(
                &mut out[count..],
                iota + u32x8::splat(8 * chunk as u32),
                bits,
            );
        } else {
            for lane in 0..8 {
                if bits >> lane & 1 == 1 {
                    out[count] = (8 * chunk + lane) as u32;
                    count += 1;
                }
            }
        }
    }
    for i in 8 * (j / 8)..j {
        if bit(mask, i) {
            out[count] = i as u32;
            count += 1;
        }
    }
    count
}

/// The selection key of particle `i`: ascending keys are descending weights, ties by
/// lower index. Weights are non-negative, so their bit patterns order like their values.
#[inline(always)]
fn selection_key(weight: f32, i: usize) -> u64 {
    (u64::from(!weight.to_bits()) << 32) | i as u64
}

/// The selection key of the k-th highest weight (1 <= k <= J, ties by lower index):
/// particle i is among the k highest iff its key is at most this one. O(J), never a
/// full sort: nearly always a sample brackets the k-th and one vectorised pass leaves
/// only the few weights inside the bracket to `select_nth_unstable`
/// (`threshold_by_sample`); otherwise `select_nth_unstable` over all keys. `keys`
/// is scratch of at least J.
///
/// # Panics
/// If k is 0 or above J, or `keys` is short.
pub fn threshold_key(weights: &[f32], keys: &mut [u64], k: usize) -> u64 {
    let j = weights.len();
    assert!(
        (1..=j).contains(&k) && keys.len() >= j,
        "k must be in 1..=J"
    );
    if let Some(t) = threshold_by_sample(weights, keys, k) {
        return t;
    }
    for (i, (key, &w)) in keys.iter_mut().zip(weights).enumerate() {
        *key = selection_key(w, i);
    }
    *keys[..j].select_nth_unstable(k - 1).1
}

/// Partial selection (O(J), never a full sort): afterwards `order[..kept]` holds the
/// `kept` highest-weight indices and `order[..best]` the `best` highest, in no
/// particular order within each set. Ties go to the lower index. `keys` is scratch
/// of the same length. (The filter itself works from [`threshold_key`] and masks.)
pub fn select_top(weights: &[f32], keys: &mut [u64], order: &mut [u32], kept: usize, best: usize) {
    let j = order.len();
    if kept == 0 || kept >= j {
        for (i, o) in order.iter_mut().enumerate() {
            *o = i as u32;
        }
    } else {
        let threshold = threshold_key(&weights[..j], keys, kept);
        let (mut front, mut back) = (0, kept);
        for (i, &w) in weights[..j].iter().enumerate() {
            if selection_key(w, i) <= threshold {
                order[front] = i as u32;
                front += 1;
            } else {
                order[back] = i as u32;
                back += 1;
            }
        }
    }
    if best > 0 && best < kept {
        refine(weights, keys, &mut order[..kept], best);
    } else if best > kept && best < j {
        refine(weights, keys, &mut order[kept..], best - kept);
    }
}

/// Reorders `part` so that its `k` highest-weight indices come first.
fn refine(weights: &[f32], keys: &mut [u64], part: &mut [u32], k: usize) {
    let keys = &mut keys[..part.len()];
    for (key, &i) in keys.iter_mut().zip(part.iter()) {
        *key = selection_key(weights[i as usize], i as usize);
    }
    keys.select_nth_unstable(k);
    for (o, &key) in part.iter_mut().zip(keys.iter()) {
        *o = key as u32;
    }
}

/// For each 8-bit mask, the lanes of its set bits in order (a left-pack permutation).
static LEFT_PACK: [[u32; 8]; 256] = left_pack_table();

const fn left_pack_table() -> [[u32; 8]; 256] {
    let mut table = [[0u32; 8]; 256];
    let mut mask = 0;
    while mask < 256 {
        let (mut lane, mut k) = (0, 0);
        while lane < 8 {
            if mask & (1 << lane) != 0 {
                table[mask][k] = lane as u32;
                k += 1;
            }
            lane += 1;
        }
        mask += 1;
    }
    table
}

/// `idx` lanes selected by the low 8 bits of `mask`, packed to the front of `out[..8]`;
/// returns how many.
#[inline(always)]
fn left_pack(out: &mut [u32], idx: u32x8, mask: u32) -> usize {
    let mask = mask & 0xFF;
    let packed = idx.shuffle(u32x8::from(LEFT_PACK[mask as usize]));
    out[..8].copy_from_slice(&packed.to_array());
    mask.count_ones() as usize
}

/// [`threshold_key`] in one vectorised pass, nearly always: two weights from a sorted
/// sample of 128 bracket the k-th; 8 weights at a time, those above the bracket are
/// counted and the indices of those inside it left-packed to the front of `keys`
/// (viewed as `u32`), where they are widened to keys and `select_nth_unstable` picks
/// the k-th. Returns None, with nothing decided, when the bracket missed or J is small.
fn threshold_by_sample(weights: &[f32], keys: &mut [u64], k: usize) -> Option<u64> {
    // 128 +- 10 (rather than 256 +- 16) halves the sort for a quarter more weights
    // inside: 77.0 -> 75.0 instructions per particle-update on the bench workload,
    // where the bracket missed in 0.2-0.6% of selections (sigma 0.2-1, beta 0.25-0.75).
    const SAMPLE: usize = 128;
    const MARGIN: usize = 10;
    let j = weights.len();
    if j < 4 * SAMPLE || k == 0 || k > j || keys.len() < j {
        return None;
    }
    // Weights are non-negative: their bits order like their values, as i32 too.
    let bits = |i: usize| weights[i].to_bits() as i32;
    // The sample in descending order (one sort).
    let mut sample: [i32; SAMPLE] =
        std::array::from_fn(|s| -bits(s * j / SAMPLE + j / (2 * SAMPLE)));
    sample.sort_unstable();
    let q = (k - 1) * SAMPLE / j;
    // Surely among the k: above `hi`; surely not: below `lo` (the bounds are inside).
    let hi = if q >= MARGIN {
        -sample[q - MARGIN]
    } else {
        i32::MAX
    };
    let lo = if q + MARGIN < SAMPLE {
        -sample[q + MARGIN]
    } else {
        -1
    };
    // `keys` as 2j words: the inside's indices listed in the upper j words, then widened
    // to u64 keys in the lower j (room for j / 2 keys; a larger inside, which a bracket
    // of 20 in 128 makes rare, takes the full selection). Before chunk c at most 8c are
    // listed, so every 8-lane store fits.
    let words: &mut [u32] = bytemuck::cast_slice_mut(&mut keys[..j]);
    let (front, listed) = words.split_at_mut(j);
    let mut inside = 0usize;
    // Per-lane counts of the weights above the bracket (a true compare lane is -1).
    let mut above_lanes = i32x8::splat(0);
    let iota = u32x8::from([0, 1, 2, 3, 4, 5, 6, 7]);
    let (hi_v, lo_v) = (i32x8::splat(hi), i32x8::splat(lo));
    for (c, chunk) in weights.as_chunks::<8>().0.iter().enumerate() {
        let w = bytemuck::cast::<[f32; 8], i32x8>(*chunk);
        let up = w.simd_gt(hi_v);
        let in_mask = bytemuck::cast::<i32x8, u32x8>(!(up | w.simd_lt(lo_v))).to_bitmask();
        above_lanes -= up;
        inside += left_pack(
            &mut listed[inside..],
            iota + u32x8::splat(8 * c as u32),
            in_mask,
        );
    }
    let mut above: usize = above_lanes.to_array().iter().map(|&a| a as usize).sum();
    for i in 8 * (j / 8)..j {
        let b = bits(i);
        if b > hi {
            above += 1;
        } else if b >= lo {
            listed[inside] = i as u32;
            inside += 1;
        }
    }
    if above >= k || above + inside < k || 2 * inside > j {
        return None;
    }
    // The inside's key of rank k - above - 1 (keys ascend as weights descend). One
    // counting pass buckets the inside by weight bits, 256 buckets over lo..=hi with
    // the highest weights first (so buckets order like keys); only the bucket holding
    // that rank is widened to keys for `select_nth_unstable`.
    let listed = &listed[..inside];
    // Inside weights' bits b are in max(lo, 0)..=hi (weights are non-negative), so
    // hi - b fits a u32, and the span's top 8 significant bits index the buckets.
    let top = hi as u32;
    let span = top - lo.max(0) as u32;
    let shift = (u32::BITS - span.leading_zeros()).saturating_sub(8);
    #[inline(always)]
    fn bucket(weights: &[f32], i: u32, top: u32, shift: u32) -> usize {
        ((top - weights[i as usize].to_bits()) >> shift) as usize
    }
    let bucket = |i: u32| bucket(weights, i, top, shift);
    // Four histograms, the listed taken in turn: nearby weights share buckets, and
    // increments of one counter in a row wait on each other's store.
    let mut counts = [[0u32; 256]; 4];
    let (quads, rest) = listed.as_chunks::<4>();
    for quad in quads {
        for (h, &i) in counts.iter_mut().zip(quad) {
            h[bucket(i) & 255] += 1;
        }
    }
    for &i in rest {
        counts[0][bucket(i) & 255] += 1;
    }
    let count = |b: usize| counts.iter().map(|h| h[b] as usize).sum::<usize>();
    let mut rank = k - above - 1;
    let mut chosen = 0;
    while rank >= count(chosen) {
        rank -= count(chosen);
        chosen += 1;
    }
    let chosen_count = count(chosen);
    // The lower words start at keys[0], so they are u64-aligned; the bucket holds at
    // most `inside` <= j / 2 keys.
    let bucket_keys: &mut [u64] = bytemuck::cast_slice_mut(&mut front[..2 * chosen_count]);
    let mut n = 0;
    for &i in listed {
        if bucket(i) == chosen {
            bucket_keys[n] = selection_key(weights[i as usize], i as usize);
            n += 1;
        }
    }
    Some(*bucket_keys.select_nth_unstable(rank).1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_max_index_is_the_scalar_argmax_with_ties_to_the_lower_index() {
        // The compare-and-branch loop it replaces: the first index of the largest.
        fn scalar(w: &[f32]) -> usize {
            let mut best = 0;
            for (i, &x) in w.iter().enumerate() {
                if x > w[best] {
                    best = i;
                }
            }
            best
        }
        let mut rng = crate::rng::stream(7, 7);
        use rand_xoshiro::rand_core::Rng;
        for len in [0usize, 1, 7, 8, 9, 31, 64, 100, 4096] {
            for round in 0..20 {
                // Few distinct values, so ties (and ties across chunks) are common.
                let w: Vec<f32> = (0..len)
                    .map(|_| (rng.next_u32() % (3 + round)) as f32 * 0.25)
                    .collect();
                assert_eq!(super::first_max_index(&w), scalar(&w), "{w:?}");
            }
        }
        let mut w = vec![0.5f32; 20];
        w[3] = f32::NAN;
        w[11] = 0.75;
        assert_eq!(super::first_max_index(&w), 11);
    }

    #[test]
    fn exp_nonpositive_is_within_two_ulp_of_exp() {
        // Error in units of want * epsilon (between a half and one ulp of want).
        let mut worst = 0.0f64;
        for i in 0..=86_000 {
            let x = -(i as f32) * 0.001;
            let got = exp_nonpositive(f32x8::splat(x)).to_array()[0];
            let want = x.exp();
            let ulp = f64::from(want) * f64::from(f32::EPSILON);
            worst = worst.max((f64::from(got) - f64::from(want)).abs() / ulp);
        }
        assert!(worst <= 2.5, "{worst} ulp");
        assert_eq!(exp_nonpositive(f32x8::splat(0.0)).to_array()[0], 1.0);
        // Far below the range: tiny and finite.
        let v = exp_nonpositive(f32x8::splat(-1e4)).to_array()[0];
        assert!(v > 0.0 && v < 1e-37);
    }

    #[test]
    fn neg_round_nonpositive_is_minus_f32_round() {
        // Every f32 from -0 down to -126 at a stride of 7 bit patterns, then the
        // halves and their neighbours, where rounding turns.
        let mut ys: Vec<f32> = (0x8000_0000u32..=(-126.0f32).to_bits())
            .step_by(7)
            .map(f32::from_bits)
            .collect();
        for h in 0..126 {
            let half = -(h as f32) - 0.5;
            ys.extend([half, half.next_up(), half.next_down(), -(h as f32)]);
        }
        ys.extend([0.0, -0.5f32.next_down(), -0.5f32.next_down().next_down()]);
        for y in ys {
            let got = neg_round_nonpositive(f32x8::splat(y)).to_array()[0];
            assert_eq!(got, -y.round(), "y = {y:e}");
        }
    }

    #[test]
    fn blend_matches_eq3_by_hand() {
        // logits of the hand case in tests/filter_engine.rs; weights uniform, alpha 0.5.
        let mut logits = [
            2.0f32,
            2.0 / 2f32.sqrt(),
            2.0 / 3f32.sqrt(),
            2.0 / 20f32.sqrt(),
        ];
        let mut w = [0.25f32; 4];
        let min_w = blend_weights(&mut w, &mut logits, 0.5);
        // Computed in float64 with numpy: 0.5*0.25 + 0.5*softmax(logits).
        let expected = [
            0.3525049855750723,
            0.2516447237052508,
            0.22269717964659574,
            0.17315311107308118,
        ];
        for (got, want) in w.iter().zip(expected) {
            assert!((f64::from(*got) - want).abs() < 1e-6, "{got} vs {want}");
        }
        assert_eq!(min_w, w[3]);
    }

    #[test]
    fn blend_is_the_same_on_the_simd_body_and_the_tail() {
        // 19 lanes: two 8-lane chunks and a 3-lane tail, identical values.
        let mut logits = [1.5f32; 19];
        let mut w = [0.1f32; 19];
        blend_weights(&mut w, &mut logits, 0.25);
        assert!(w.iter().all(|&x| (x - w[0]).abs() < 1e-7), "{w:?}");
        assert!((w[0] - (0.025 + 0.75 / 19.0)).abs() < 1e-6);
    }

    #[test]
    fn blend_finds_the_max_and_the_min_at_every_length() {
        // Lengths around the 8- and 32-lane blocks; the max and min anywhere, the
        // tail included. exp(max - max) is exactly 1, so the max's slot shows it.
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 40) as f32 / (1u64 << 24) as f32
        };
        for j in [1, 7, 8, 9, 31, 32, 33, 63, 100, 1000, 4096, 4103] {
            for spot in [0, j / 2, j - 1] {
                let mut logits: Vec<f32> = (0..j).map(|_| 2.0 * next()).collect();
                let mut w: Vec<f32> = (0..j).map(|_| 0.5 + next()).collect();
                logits[spot] = 3.0;
                w[(spot + 1) % j] = 0.01;
                let min_w = blend_weights(&mut w, &mut logits, 0.5);
                assert_eq!(logits[spot], 1.0, "J {j}, max at {spot}");
                assert!(logits.iter().all(|&e| e <= 1.0));
                let want = w.iter().copied().fold(f32::INFINITY, f32::min);
                assert_eq!(min_w, want, "J {j}");
            }
        }
    }

    #[test]
    fn selection_is_partial_and_ties_go_to_the_lower_index() {
        let w = [0.3f32, 0.5, 0.5, 0.5, 0.1, 0.9];
        let mut order = [0u32; 6];
        let mut keys = [0u64; 6];
        select_top(&w, &mut keys, &mut order, 3, 2);
        let mut kept: Vec<u32> = order[..3].to_vec();
        kept.sort();
        assert_eq!(kept, [1, 2, 5]); // 3 loses the tie with 1 and 2
        let mut best: Vec<u32> = order[..2].to_vec();
        best.sort();
        assert_eq!(best, [1, 5]);
        // More copies than kept: the best 4 are the kept 2 and the next 2.
        select_top(&w, &mut keys, &mut order, 2, 4);
        let mut best: Vec<u32> = order[..4].to_vec();
        best.sort();
        assert_eq!(best, [1, 2, 3, 5]);
    }

    #[test]
    fn selection_equals_a_full_sort_on_large_sets_with_ties() {
        // Sizes around the vectorised split's threshold and tails, many ties; the kept
        // and best sets checked against a sort by (weight descending, index).
        for (seed, levels, j) in [
            (1u64, 7u64, 1000),
            (2, 1000, 1031),
            (3, 1, 1024),
            (4, 50, 4096),
            (5, 3, 2053),
        ] {
            let mut x = seed;
            let w: Vec<f32> = (0..j)
                .map(|_| {
                    x = x
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    ((x >> 33) % levels) as f32 / levels as f32
                })
                .collect();
            let mut sorted: Vec<u32> = (0..j as u32).collect();
            sorted.sort_by(|&a, &b| w[b as usize].total_cmp(&w[a as usize]).then(a.cmp(&b)));
            for (kept, best) in [
                (j / 2, j / 2),
                (3 * j / 4, j / 3),
                (j / 4, 3 * j / 5),
                (1, 1),
                (j - 1, j - 1),
                (j - 1, j),
            ] {
                let mut order = vec![0u32; j];
                let mut keys = vec![0u64; j];
                select_top(&w, &mut keys, &mut order, kept, best);
                for (n, what) in [(kept, "kept"), (best, "best")] {
                    let t = sorted[n - 1] as usize;
                    assert_eq!(
                        threshold_key(&w, &mut keys, n),
                        selection_key(w[t], t),
                        "threshold: levels {levels} j {j} {what} {n}"
                    );
                    let mut got: Vec<u32> = order[..n].to_vec();
                    got.sort();
                    let mut want: Vec<u32> = sorted[..n].to_vec();
                    want.sort();
                    assert_eq!(got, want, "levels {levels} j {j} {what} {n}");
                }
                let mut all = order.clone();
                all.sort();
                assert_eq!(all, (0..j as u32).collect::<Vec<u32>>(), "a permutation");
            }
        }
    }

    #[test]
    fn threshold_keys_of_weights_spread_over_many_exponents_equal_a_sort() {
        use rand_xoshiro::rand_core::Rng;
        let mut rng = crate::rng::stream(5, 9);
        for j in [512, 4096, 5000] {
            // exp(-20 u): weights from 1 down to about 2e-9, so the bracket spans
            // many exponents and the bucketing shifts by many bits; a few zeros too.
            let w: Vec<f32> = (0..j)
                .map(|i| {
                    let u = (rng.next_u32() >> 8) as f32 / (1 << 24) as f32;
                    if i % 97 == 0 { 0.0 } else { (-20.0 * u).exp() }
                })
                .collect();
            let mut sorted: Vec<u64> = (0..j).map(|i| selection_key(w[i], i)).collect();
            sorted.sort_unstable();
            let mut keys = vec![0u64; j];
            for k in [1, 2, 11, j / 7, j / 2, j - 13, j - 1, j] {
                assert_eq!(
                    threshold_key(&w, &mut keys, k),
                    sorted[k - 1],
                    "J = {j}, k = {k}"
                );
            }
        }
    }

    #[test]
    fn pack_kept_packs_the_kept_particles_in_index_order() {
        use rand_xoshiro::rand_core::Rng;
        let mut rng = crate::rng::stream(11, 3);
        // Whole mask words, a rest of whole chunks, a scalar tail, and J below a chunk.
        for j in [5, 64, 100, 1000, 4096 + 13] {
            // Few distinct values, so ties straddle the threshold.
            let weights: Vec<f32> = (0..j).map(|_| (rng.next_u32() % 7) as f32 * 0.25).collect();
            let mut keys = vec![0u64; j];
            for k in [1, j / 3 + 1, j] {
                let threshold = threshold_key(&weights, &mut keys, k);
                let want: Vec<usize> = (0..j)
                    .filter(|&i| selection_key(weights[i], i) <= threshold)
                    .collect();
                let mut packed = vec![-1.0f32; j];
                let mut mask = vec![0u64; j.div_ceil(64)];
                let mut list = vec![0u32; j];
                let count = pack_kept(&weights, &mut packed, threshold, &mut mask, &mut list, true);
                assert_eq!(count, k, "J = {j}");
                assert_eq!(count, want.len());
                let want_w: Vec<f32> = want.iter().map(|&i| weights[i]).collect();
                assert_eq!(&packed[..count], &want_w[..], "J = {j}, k = {k}");
                let want_l: Vec<u32> = want.iter().map(|&i| i as u32).collect();
                assert_eq!(&list[..count], &want_l[..]);
                for i in 0..j {
                    assert_eq!(bit(&mask, i), want.contains(&i), "J = {j}, bit {i}");
                }
            }
        }
    }

    #[test]
    fn configs_are_validated() {
        let ok = FilterConfig::default();
        assert!(ok.validate().is_ok());
        assert_eq!(
            FilterConfig { particles: 0, ..ok }.validate(),
            Err(FilterConfigError::NoParticles)
        );
        assert!(FilterConfig { alpha: 1.0, ..ok }.validate().is_err());
        assert!(FilterConfig { alpha: -0.1, ..ok }.validate().is_err());
        assert!(FilterConfig { beta: 0.0, ..ok }.validate().is_err());
        assert!(FilterConfig { beta: 1.5, ..ok }.validate().is_err());
        assert!(
            FilterConfig {
                beta: f32::NAN,
                ..ok
            }
            .validate()
            .is_err()
        );
        let bad = MutationRates {
            step: 2.0,
            ..MutationRates::default()
        };
        assert!(
            FilterConfig {
                mutation: bad,
                ..ok
            }
            .validate()
            .is_err()
        );
        assert_eq!(
            FilterConfig {
                particles: 10,
                beta: 0.75,
                ..ok
            }
            .kept(),
            8
        );
        assert_eq!(
            FilterConfig {
                particles: 10,
                beta: 0.01,
                ..ok
            }
            .kept(),
            1
        );
    }
}
