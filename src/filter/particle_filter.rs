//! The paper's Algorithm 1, made precise in docs/filter.md.

use super::config::{FilterConfig, FilterConfigError, InitMode};
use super::model::{Kept, Model};
use super::phases::{Lap, Phase, PhaseTimes};
use super::select::{list_marked, mark_at_most, pack_kept, threshold_key};
use super::twins::{ClassSlots, Twins, copy_from_firsts, list_firsts};
use super::variant::{
    Guided, LogitKernel, Proposed, Variant, accumulate_weights, accumulate_weights_by_ratio,
    misfit, reweigh_copies, reweigh_listed, subtract_sources, systematic, weights_of_sources,
};
use super::weights::blend_weights;
use crate::rng::stream;
use rand_xoshiro::Xoshiro256PlusPlus;
use thiserror::Error;

/// Distinguishes a filter's init stream from its update stream.
const INIT_STREAM_SALT: u64 = 0x1417_0000_0000_0001;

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
    /// The joint observations summed since the start (the guided proposal's), and how
    /// many.
    reading_sum: Vec<f32>,
    readings: u32,
    /// Copies made and copies identical to their source, counted while `count_copies`.
    copy_census: Option<CopyCensus>,
    /// The slots known to equal an earlier slot (models with [`Model::TWINS`]; empty
    /// for others), so that the paper variant's update computes their logits once.
    twins: Twins,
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
    /// The guided variant's logits at this update's observation, kept past the weights
    /// (which overwrite `logits`), so that a copy is weighed against its source.
    raw: Vec<f32>,
    /// Per twin class, the new slot of its first kept member ([`Twins::compact`]).
    classes: ClassSlots,
    /// Per copy, whether the refill left it equal to its source.
    unchanged: Vec<bool>,
    /// The slots whose logits an update computes when it knows twins (the classes'
    /// firsts), and in the guided refill the copies weighed at once.
    listed: Vec<u32>,
    /// The model's tables.
    model: T,
}

impl<T: Default> Scratch<T> {
    /// Scratch for filters of `particles` particles (the model's part empty until the
    /// first update; [`Scratch::for_model`] sizes it too).
    pub fn new(particles: usize) -> Self {
        let mut s = Self::default();
        s.fit(particles, false);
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
            raw: Vec::new(),
            classes: ClassSlots::default(),
            unchanged: Vec::new(),
            listed: Vec::new(),
            model: model.new_scratch(),
        };
        s.fit(particles, M::TWINS);
        s
    }
}

impl Scratch {
    /// Bytes a scratch for `particles` particles holds (for a model without twins).
    pub fn bytes_for(particles: usize) -> usize {
        4 * 5 * particles + 8 * (particles + 2 * particles.div_ceil(64))
    }

    /// Bytes a scratch for a model with twins ([`Model::TWINS`]) holds on top: a mark
    /// and a listed slot per particle, and the class table.
    pub fn twin_bytes_for(particles: usize) -> usize {
        (1 + 4 + 8) * particles
    }
}

impl<T> Scratch<T> {
    /// Bytes the filter's part holds.
    pub fn bytes(&self) -> usize {
        4 * (self.logits.len()
            + self.kept.len()
            + self.sources.len()
            + self.slots.len()
            + self.raw.len()
            + self.listed.len())
            + self.unchanged.len()
            + self.classes.bytes()
            + 8 * (self.keys.len() + self.kept_mask.len() + self.best_mask.len())
    }
}

impl<T> Scratch<T> {
    /// Sizes every buffer for J = `particles`, and with `twins` the twin classes' too;
    /// allocates only if they are sized for another J (so once per thread in a bank,
    /// whose filters share J).
    fn fit(&mut self, particles: usize, twins: bool) {
        let j = particles;
        if twins && self.unchanged.len() != j {
            self.unchanged = vec![false; j];
            self.classes.fit(j);
        }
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
        self.raw = vec![0.0; j];
        self.listed = vec![0; j];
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
            InitMode::Observation => match config.variant {
                Variant::Paper => model.sample_from_observation(&mut front, first_obs, &mut rng),
                Variant::Guided(g) => {
                    model.sample_guided(&mut front, first_obs, g.dither_width(), &mut rng)
                }
            },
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
            filter.reading_sum.copy_from_slice(first_obs);
            filter.readings = 1;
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
        let reading_sum = vec![0.0; model.n_agents() * model.obs_len()];
        let scratch = Scratch::for_model(&model, j);
        Ok(Self {
            back,
            front: particles,
            model,
            config,
            rng: stream(config.seed, stream_index),
            weights: vec![1.0 / j as f32; j],
            scratch,
            updates: 0,
            reading_sum,
            readings: 0,
            copy_census: None,
            twins: Twins::new(if M::TWINS { j } else { 0 }),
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
        scratch.fit(j, M::TWINS);
        let s = scratch;
        let mut lap = Lap::start(phases);
        let variant = self.config.variant;
        self.motion_logits(
            variant,
            joint_action,
            joint_obs,
            (&mut s.logits, &mut s.listed, &mut s.model),
        );
        lap.end(Phase::MotionLogits);
        let min_w = match variant {
            Variant::Paper => blend(&mut self.weights, &mut s.logits, self.config.alpha),
            Variant::Guided(g) => {
                // The raw logits stay in `raw` (the copies are weighed against them);
                // `logits` takes the log-weights.
                std::mem::swap(&mut s.raw, &mut s.logits);
                for (sum, o) in self.reading_sum.iter_mut().zip(joint_obs) {
                    *sum += o;
                }
                self.readings = self.readings.saturating_add(1);
                accumulate(&mut self.weights, &s.raw, &mut s.logits, g.scale)
            }
        };
        // How well the best particle explains the reading, where the refill's proposals
        // depend on it (read before the selection, over every particle).
        let fit = match variant {
            Variant::Guided(g) if g.weighs_misfit(self.updates) => {
                misfit(&s.raw[..j], joint_obs.len(), g.sigma)
            }
            _ => f32::NAN,
        };
        lap.end(Phase::Blend);
        let guided = match variant {
            Variant::Paper => None,
            Variant::Guided(g) => Some(g),
        };
        let kept = self.config.kept();
        if kept < j {
            if j - kept <= kept {
                let from_slots = self.select_in_place(s, guided.is_some());
                lap.end(Phase::Select);
                self.compact_in_place(s);
                lap.end(Phase::Compact);
                match guided {
                    None => self.refill_in_place(s, from_slots, min_w),
                    Some(g) => self.refill_guided_in_place(s, g, (joint_obs, fit)),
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
                self.refill_back_and_swap(s, min_w, guided, (joint_obs, fit));
                self.twins.forget();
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

    /// Moves the particles by the joint action and writes each one's logit (Eq. 2),
    /// once per known twin class when the last refill said which copies are unchanged:
    /// on the classes' first slots (listed into `firsts`), copied to the rest.
    #[inline(never)]
    fn motion_logits(
        &mut self,
        variant: Variant,
        joint_action: &[M::Action],
        joint_obs: &[f32],
        (logits, firsts, model_scratch): (&mut [f32], &mut [u32], &mut M::Scratch),
    ) {
        let kernel = variant.kernel();
        let (front, model) = (&mut self.front, &self.model);
        match self.twins.known() {
            Some(first) if M::TWINS => {
                model.motion_keeping_twins(front, joint_action, first);
                let n = list_firsts(first, firsts);
                model.logits_listed_with(
                    kernel,
                    front,
                    &firsts[..n],
                    joint_obs,
                    logits,
                    model_scratch,
                );
                copy_from_firsts(first, logits);
            }
            _ => model.motion_logits_with(
                kernel,
                front,
                joint_action,
                joint_obs,
                logits,
                model_scratch,
            ),
        }
    }

    /// The M best are all kept (beta >= 1/2): marks and lists the kept, packs their
    /// weights to the front, and lists the copies' sources; true when the sources are
    /// a whole prefix (`Scratch::slots`), false when listed in `Scratch::sources`. The
    /// guided variant draws its sources itself, and packs the kept's raw logits too.
    #[inline(never)]
    fn select_in_place(&mut self, s: &mut Scratch<M::Scratch>, guided: bool) -> bool {
        let (j, kept) = (self.config.particles, self.config.kept());
        let refill = j - kept;
        // The kept are the particles whose selection key is at most the K-th's.
        let kept_key = threshold_key(&self.weights, &mut s.keys, kept);
        // The logits are spent: their buffer takes the packed weights. The guided
        // refill weighs the copies against the kept's raw logits, packed in the same
        // pass as the weights (slot t: the t-th kept).
        let listing = (&mut s.kept[..], M::KEPT_LIST);
        let listed = if !guided {
            pack_kept::<false>(
                &self.weights,
                &mut s.logits,
                kept_key,
                &mut s.kept_mask,
                listing,
                &mut [],
            )
        } else {
            let raw = &mut s.raw[..];
            pack_kept::<true>(
                &self.weights,
                &mut s.logits,
                kept_key,
                &mut s.kept_mask,
                listing,
                raw,
            )
        };
        std::mem::swap(&mut self.weights, &mut s.logits);
        debug_assert_eq!(listed, kept);
        if refill == kept || refill == 0 || guided {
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
    fn compact_in_place(&mut self, s: &mut Scratch<M::Scratch>) {
        let kept = self.config.kept();
        let survivors = Kept {
            mask: &s.kept_mask,
            len: kept,
            indices: &s.kept[..if M::KEPT_LIST { kept } else { 0 }],
        };
        self.model.compact(&mut self.front, &survivors);
        if M::TWINS && M::KEPT_LIST {
            self.twins.compact(&s.kept[..kept], &mut s.classes);
        } else {
            self.twins.forget();
        }
    }

    /// Copies the best onto slots K..J at the minimum weight and mutates the copies.
    #[inline(never)]
    fn refill_in_place(&mut self, s: &mut Scratch<M::Scratch>, from_slots: bool, min_w: f32) {
        let (j, kept) = (self.config.particles, self.config.kept());
        let refill = j - kept;
        let sources = if from_slots {
            &s.slots[..refill]
        } else {
            &s.sources[..refill]
        };
        self.weights[kept..].fill(min_w);
        if !M::TWINS {
            self.model.refill(
                &mut self.front,
                sources,
                kept,
                &self.config.mutation,
                &mut self.rng,
            );
            return;
        }
        let unchanged = &mut s.unchanged[..refill];
        self.model.refill_marking(
            &mut self.front,
            sources,
            kept,
            &self.config.mutation,
            &mut self.rng,
            unchanged,
        );
        self.twins.refill(sources, kept, unchanged);
    }

    /// The guided refill in place: the copies' sources drawn from the kept by weight
    /// (systematic resampling), each copy at `copy_weight` times its source's weight,
    /// mutated, then moved toward the observation by the model's proposal.
    #[inline(never)]
    fn refill_guided_in_place(
        &mut self,
        s: &mut Scratch<M::Scratch>,
        g: Guided,
        (joint_obs, fit): (&[f32], f32),
    ) {
        let (j, kept) = (self.config.particles, self.config.kept());
        let u = crate::filter::noise::unit(&mut self.rng);
        let sources = &mut s.sources[..j - kept];
        systematic(&self.weights[..kept], u, sources);
        let (front, copies) = self.weights.split_at_mut(kept);
        weights_of_sources(front, sources, g.copy_weight, copies);
        let plan = g.proposal(self.updates, self.readings, fit);
        if !(M::TWINS && M::KEPT_LIST) {
            self.model.refill(
                &mut self.front,
                sources,
                kept,
                &self.config.mutation,
                &mut self.rng,
            );
            let reached = self.model.propose(
                &mut self.front,
                kept..j,
                joint_obs,
                &self.reading_sum,
                plan,
                &mut self.rng,
            );
            weigh_reached(
                &self.model,
                &self.front,
                &mut self.weights,
                (reached, &s.sources[..j - kept]),
                (&mut s.logits, &s.raw, &mut s.model, &mut s.listed),
                joint_obs,
                g.scale,
            );
            return;
        }
        let unchanged = &mut s.unchanged[..j - kept];
        self.model.refill_marking(
            &mut self.front,
            sources,
            kept,
            &self.config.mutation,
            &mut self.rng,
            unchanged,
        );
        let reached = self.model.propose_marking(
            &mut self.front,
            kept..j,
            joint_obs,
            &self.reading_sum,
            plan,
            &mut self.rng,
            unchanged,
        );
        if !reached.covers(kept..j) {
            // Only the reached copies are weighed, and of those, a copy equal to its
            // source would take its weight as it is: the changed reached ones.
            let mut n = 0;
            for i in reached.slots() {
                s.listed[n] = i as u32;
                n += usize::from(!unchanged[i - kept]);
            }
            weigh_listed(
                &self.model,
                &self.front,
                &mut self.weights,
                (&s.listed[..n], &s.sources[..j - kept]),
                (&mut s.logits, &s.raw, &mut s.model),
                joint_obs,
                g.scale,
            );
            self.twins
                .refill(&s.sources[..j - kept], kept, &s.unchanged[..j - kept]);
            return;
        }
        // A copy equal to its source has its source's logit: only the changed are computed.
        let mut n = 0;
        for (i, &same) in (kept..j).zip(unchanged.iter()) {
            s.listed[n] = i as u32;
            n += usize::from(!same);
        }
        let listed = &s.listed[..n];
        let kernel = LogitKernel::NegSquaredDistance;
        self.model.logits_listed_with(
            kernel,
            &self.front,
            listed,
            joint_obs,
            &mut s.logits,
            &mut s.model,
        );
        for ((logit, &same), &src) in s.logits[kept..j]
            .iter_mut()
            .zip(unchanged.iter())
            .zip(sources.iter())
        {
            if same {
                *logit = s.raw[src as usize];
            }
        }
        subtract_sources(&mut s.logits[kept..j], &s.raw, sources);
        reweigh_copies(&mut self.weights, kept, &mut s.logits[kept..j], g.scale);
        self.twins.refill(sources, kept, unchanged);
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
        s: &mut Scratch<M::Scratch>,
        min_w: f32,
        guided: Option<Guided>,
        (joint_obs, fit): (&[f32], f32),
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
            let reached = self.model.propose(
                &mut back.batch,
                kept..j,
                joint_obs,
                &self.reading_sum,
                g.proposal(self.updates, self.readings, fit),
                &mut self.rng,
            );
            // The copies' sources are slots of the previous front, which `raw` follows.
            weigh_reached(
                &self.model,
                &back.batch,
                &mut back.weights,
                (reached, &back.gather[kept..]),
                (&mut s.logits, &s.raw, &mut s.model, &mut s.listed),
                joint_obs,
                g.scale,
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
}

/// The guided copies (the last `sources.len()` slots of `batch`, copy t of source
/// `sources[t]`, whose logit at this observation is `raw[sources[t]]`) weighed against
/// the observation that selected their sources ([`reweigh_copies`]). `logits` is
/// scratch; `model_scratch` the model's.
fn weigh_copies<M: Model>(
    model: &M,
    batch: &M::Batch,
    weights: &mut [f32],
    sources: &[u32],
    (logits, raw, model_scratch): (&mut [f32], &[f32], &mut M::Scratch),
    joint_obs: &[f32],
    scale: f32,
) {
    let (j, kept) = (weights.len(), weights.len() - sources.len());
    let kernel = LogitKernel::NegSquaredDistance;
    model.logits_from_with(kernel, batch, kept, joint_obs, logits, model_scratch);
    subtract_sources(&mut logits[kept..j], raw, sources);
    reweigh_copies(weights, kept, &mut logits[kept..j], scale);
}

/// The copies (slots `K..J`, `sources` their sources) weighed against the reading that
/// selected their sources, as far as the proposals `reached` them: all of them by
/// [`weigh_copies`] when it reached every copy, else the reached ones listed in
/// `listed` and [`weigh_listed`].
fn weigh_reached<M: Model>(
    model: &M,
    batch: &M::Batch,
    weights: &mut [f32],
    (reached, sources): (Proposed, &[u32]),
    (logits, raw, model_scratch, listed): (&mut [f32], &[f32], &mut M::Scratch, &mut [u32]),
    joint_obs: &[f32],
    scale: f32,
) {
    let kept = weights.len() - sources.len();
    if reached.covers(kept..weights.len()) {
        let parts = (logits, raw, model_scratch);
        weigh_copies(model, batch, weights, sources, parts, joint_obs, scale);
        return;
    }
    let mut n = 0;
    for i in reached.slots() {
        listed[n] = i as u32;
        n += 1;
    }
    let parts = (logits, raw, model_scratch);
    weigh_listed(
        model,
        batch,
        weights,
        (&listed[..n], sources),
        parts,
        joint_obs,
        scale,
    );
}

/// [`weigh_copies`] for the listed copies only (slots `K..J`, ascending; `sources`
/// holds every copy's source), when the proposals reached only some: each listed
/// copy is weighed by its likelihood ratio to its source ([`reweigh_listed`]), and
/// the others keep their source's weight times the copy weight.
fn weigh_listed<M: Model>(
    model: &M,
    batch: &M::Batch,
    weights: &mut [f32],
    (listed, sources): (&[u32], &[u32]),
    (logits, raw, model_scratch): (&mut [f32], &[f32], &mut M::Scratch),
    joint_obs: &[f32],
    scale: f32,
) {
    // Most late updates propose nothing (the misfit rule): then no copy changes weight,
    // and the kernel's tables for the reading need not be built.
    if listed.is_empty() {
        return;
    }
    let kept = weights.len() - sources.len();
    let kernel = LogitKernel::NegSquaredDistance;
    model.logits_listed_with(kernel, batch, listed, joint_obs, logits, model_scratch);
    for &i in listed {
        let i = i as usize;
        logits[i] -= raw[sources[i - kept] as usize];
    }
    reweigh_listed(weights, listed, logits, scale);
}

/// [`accumulate_weights_by_ratio`], kept out of line so that profiles see the phase.
#[inline(never)]
fn accumulate(weights: &mut [f32], logits: &[f32], scratch: &mut [f32], scale: f32) -> f32 {
    accumulate_weights_by_ratio(weights, logits, scratch, scale)
}

/// [`blend_weights`], kept out of line so that profiles (callgrind) see the phase.
#[inline(never)]
fn blend(weights: &mut [f32], logits: &mut [f32], alpha: f32) -> f32 {
    blend_weights(weights, logits, alpha)
}
