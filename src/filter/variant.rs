//! Which filter runs: the paper's Algorithm 1, or the guided variant (docs/filter.md,
//! Variants), and the weight maths and resampling the guided one adds.
//!
//! The paper's kernel `sum_j 1/sqrt(1 + d_j^2)` is nearly flat under Gaussian noise (a
//! one-entry error moves a logit by a few hundredths when the noise alone puts d^2
//! near 3), its weights remember about two updates, and its copies sit at the minimum
//! weight, so evidence never accumulates. The guided variant weighs by the noise
//! model's own (tempered) likelihood, accumulates it over updates, draws the copies'
//! sources in proportion to the weights, and lets the model move copies toward the
//! current observation.

use super::weights::{exp_nonpositive, ln_normal};
use std::iter::StepBy;
use std::ops::Range;
use wide::f32x8;

/// The filter's variant.
#[derive(Clone, Copy, Debug, PartialEq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Variant {
    /// The paper's Algorithm 1, exactly: Eq. 2 logits, the Eq. 3 blend, copies of the
    /// best at the minimum weight.
    #[default]
    Paper,
    /// Likelihood weights accumulated over updates, sources resampled by weight, and
    /// copies guided by the observation ([`Guided`]).
    Guided(Guided),
}

/// The guided variant's parameters (docs/filter.md, Variants).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Guided {
    /// The log-likelihood scale: `log w_i += -scale * sum_j ||h_j(x_i) - o_j||^2`. The
    /// exact Gaussian likelihood has `1 / (2 sigma^2)`; [`Guided::for_sigma`] tempers it.
    pub scale: f32,
    /// A copy's weight as a fraction of its source's, in `(0, 1]`: a copy overtakes its
    /// source once the observations favour it by `ln(1 / copy_weight)`.
    pub copy_weight: f32,
    /// Fraction of the copies also moved toward the current observation
    /// ([`crate::filter::Model::propose`]) past the early updates, at an update the
    /// particles do not explain ([`Guided::misfit`]), in `[0, 1]` (every `round(1 /
    /// propose)`-th copy).
    pub propose: f32,
    /// The first `propose_early` updates after a start move every copy toward the
    /// observation: the particles drawn from one noisy reading rarely hold the whole
    /// truth, and blind mutation finds it slowly.
    #[serde(default = "default_propose_early")]
    pub propose_early: u32,
    /// Proposals per copy at a filter's first update; the `u`-th update after a start
    /// makes `max(1, round(propose_burst / (1 + u)))` while `u < propose_early`, then 1.
    /// One proposal fixes one entry, and the first particles, drawn from one noisy
    /// reading, are wrong in several. Absent in files written before it existed: 1.
    #[serde(default = "one")]
    pub propose_burst: u32,
    /// Fraction of the proposed copies laid out again from the whole joint observation
    /// instead ([`Proposal::rebuild`]), in `[0, 1]`. Absent in files written before it
    /// existed: 0.
    #[serde(default)]
    pub rebuild: f32,
    /// A rebuild keeps a copy's value where the reading is within this of it
    /// ([`Proposal::keep_within`]); [`Guided::for_sigma`] sets `max(1, 2 sigma)`, and
    /// a sigma set by a sweep moves it. Absent in files written before it existed: 1.
    #[serde(default = "one_f32")]
    pub keep_within: f32,
    /// Past the early updates, copies are proposed only at an update whose reading no
    /// particle explains: where the best particle's [`misfit`] is above this many
    /// standard deviations. Where some particle fits the reading within the noise, a
    /// proposal seldom finds what the set lacks. `None`: at every update, as in files
    /// written before it existed.
    #[serde(default)]
    pub misfit: Option<f32>,
    /// The readings' noise sigma the filter was set for ([`Guided::for_sigma`]), the
    /// unit of [`misfit`]. Absent in files written before it existed: 0.5.
    #[serde(default = "half")]
    pub sigma: f32,
    /// The probability that a visible entity is read as unseen in the readings the filter
    /// was set for ([`Guided::for_noise`]). A missed entity drops its slot and shifts the
    /// rest, so the truth's distance to such a reading is not the Gaussian one
    /// [`misfit`] measures against, and where misses are read every late update
    /// proposes. Absent in files written before it existed: 0.
    #[serde(default)]
    pub miss_prob: f32,
    /// The width of a dithered reading (LBF: the proposals', the rebuilds' and the
    /// start's, [`Proposal::dither`]): a reading `v` becomes `round(v + dither (u -
    /// 1/2))` for a uniform `u`, so 1 rounds down or up by proximity and a wider dither
    /// spreads the particles over more of the cells a noisy reading leaves likely.
    /// `None` (the default, `null` in files): [`dither_for`] the filter's
    /// [`Guided::sigma`], so that a sigma set later (a sweep's) moves it; a width set
    /// stays ([`Guided::dither_width`]). Absent in files written before it existed: 1.
    #[serde(default = "some_one")]
    pub dither: Option<f32>,
}

/// [`Guided::propose_early`]'s default (docs/filter.md, Variants).
pub const PROPOSE_EARLY: u32 = 16;

fn default_propose_early() -> u32 {
    PROPOSE_EARLY
}

fn one() -> u32 {
    1
}

fn one_f32() -> f32 {
    1.0
}

fn some_one() -> Option<f32> {
    Some(1.0)
}

fn half() -> f32 {
    0.5
}

/// [`Guided::propose_burst`]'s default (docs/filter.md, Variants): on the reference
/// workloads 16 gains a little more, at 53 proposals per copy over the first 16 updates
/// against 8's 30 (and 1's 16).
pub const PROPOSE_BURST: u32 = 8;

/// [`Guided::rebuild`]'s default (docs/filter.md, Variants): on Foraging-2s-10x10-3p-3f-v3
/// at sigma 0.5, 0.1 to 0.2 find the state most often; more loses what single-entry
/// proposals keep at sigma 1.0.
pub const REBUILD: f32 = 0.1;

/// [`Guided::misfit`]'s default (docs/filter.md, Variants): past the early updates,
/// about one update in seven on the LBF reference workload proposes, at twice the share.
pub const MISFIT: f32 = 1.0;

/// [`Guided::propose`]'s default: the share of the copies proposed at an update past
/// the early ones that no particle explains ([`Guided::misfit`]).
pub const PROPOSE: f32 = 0.1;

/// [`Guided::keep_within`] for noise `sigma`: two sigmas, at least 1 (a clean reading
/// one off is evidence).
pub fn keep_within(sigma: f32) -> f32 {
    (2.0 * sigma).max(1.0)
}

/// The dither's width for noise `sigma` ([`Guided::dither`]): `4 sigma - 1`, at least 1 (rounding by
/// proximity). Past half a cell of noise a reading's own cell is no longer the likely
/// one, and the width that finds the state most often on Foraging-2s-8x8-2p-2f-v3 and
/// Foraging-2s-10x10-3p-3f-v3 grows about so from 1 at sigma 0.5 to 7 at sigma 2
/// (docs/filter.md, Variants).
pub fn dither_for(sigma: f32) -> f32 {
    (4.0 * sigma - 1.0).max(1.0)
}

/// The tempering of [`Guided::for_sigma`] up to sigma 1: the exact likelihood's scale
/// times this. Measured on Foraging-2s-8x8-2p-2f-v3 at sigma 0.5 (docs/filter.md,
/// Variants): the exact scale collapses the particle set onto few hypotheses.
pub const TEMPERING: f32 = 0.25;

/// The tempering [`Guided::for_sigma`] gives noise `sigma`: [`TEMPERING`] up to sigma 1,
/// then `TEMPERING * sigma`. Past one cell of noise a reading barely tells neighbouring
/// cells apart, so the set needs less protection from collapse and more of each
/// reading's evidence (docs/filter.md, Variants: measured at sigma 0.5 to 2).
pub fn tempering(sigma: f32) -> f32 {
    TEMPERING * sigma.max(1.0)
}

impl Guided {
    /// The documented defaults for observation noise `sigma` (a floor of 0.05 keeps
    /// the scale finite for noise-free observations).
    pub fn for_sigma(sigma: f32) -> Self {
        Self::with_tempering(tempering(sigma), sigma)
    }

    /// The defaults for readings with `noise` ([`Guided::for_sigma`] of its sigma, with
    /// its miss probability).
    pub fn for_noise(noise: &crate::filter::NoiseModel) -> Self {
        Self {
            miss_prob: noise.miss_prob,
            ..Self::for_sigma(noise.sigma)
        }
    }

    /// The defaults for `sigma` with the likelihood's scale tempered by `tempering`
    /// instead of [`tempering`]`(sigma)` (1 is the exact Gaussian likelihood).
    pub fn with_tempering(tempering: f32, sigma: f32) -> Self {
        let s = sigma.max(0.05);
        Self {
            scale: tempering / (2.0 * s * s),
            copy_weight: 0.3,
            propose: PROPOSE,
            propose_early: PROPOSE_EARLY,
            propose_burst: PROPOSE_BURST,
            rebuild: REBUILD,
            keep_within: keep_within(sigma),
            misfit: Some(MISFIT),
            sigma,
            miss_prob: 0.0,
            dither: None,
        }
    }

    /// The tempering the likelihood's scale holds: the inverse of
    /// [`Guided::with_tempering`] at the filter's sigma (1 is the exact likelihood).
    pub fn tempering_factor(&self) -> f32 {
        let s = self.sigma.max(0.05);
        self.scale * 2.0 * s * s
    }

    /// The width of the dithered readings: [`Guided::dither`] where set, else
    /// [`dither_for`] the filter's sigma.
    pub fn dither_width(&self) -> f32 {
        self.dither.unwrap_or_else(|| dither_for(self.sigma))
    }

    /// Whether the proposal at an update after `updates` earlier ones depends on how
    /// well the particles explain the update's reading ([`misfit`]): past the early
    /// updates, with a threshold, where no misses are read.
    pub fn weighs_misfit(&self, updates: u64) -> bool {
        self.misfit.is_some() && self.miss_prob == 0.0 && updates >= u64::from(self.propose_early)
    }

    /// The proposal at an update after `updates` earlier ones, whose reading the best
    /// particle misses by `misfit` ([`misfit`]; read only where [`Guided::weighs_misfit`]).
    pub fn proposal(&self, updates: u64, readings: u32, misfit: f32) -> Proposal {
        let fits = self.weighs_misfit(updates) && self.misfit.is_some_and(|t| misfit <= t);
        Proposal {
            share: if fits {
                0.0
            } else {
                self.propose_share(updates)
            },
            per_copy: self.proposals_per_copy(updates),
            rebuild: self.rebuild,
            keep_within: self.keep_within,
            dither: self.dither_width(),
            readings,
        }
    }

    /// The share of copies proposed at an update after `updates` earlier ones.
    pub fn propose_share(&self, updates: u64) -> f32 {
        if updates < u64::from(self.propose_early) {
            1.0
        } else {
            self.propose
        }
    }

    /// Proposals made on each proposed copy at an update after `updates` earlier ones.
    pub fn proposals_per_copy(&self, updates: u64) -> u32 {
        if updates < u64::from(self.propose_early) {
            let per = (f64::from(self.propose_burst) / (1 + updates) as f64).round();
            (per as u32).max(1)
        } else {
            1
        }
    }
}

/// What [`crate::filter::Model::propose`] does to the fresh copies at one update.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Proposal {
    /// Fraction of the copies moved toward the observation, in `[0, 1]`.
    pub share: f32,
    /// Single-entry proposals made on each moved copy, one after the other.
    pub per_copy: u32,
    /// Fraction of the moved copies that are instead laid out again from the whole
    /// joint observation, every entity a view ties together moved at once (a model
    /// without such a move makes single-entry proposals only). A single-entry
    /// proposal that moves an agent breaks the food and agents its view places, so a
    /// set whose particles are wrong in a cluster of entries does not repair it.
    pub rebuild: f32,
    /// A rebuild keeps a copy's value where the reading is within this of it: within
    /// about two noise sigmas a reading is no evidence against the value.
    pub keep_within: f32,
    /// The width of the proposals' and rebuilds' dithered readings ([`Guided::dither`]).
    pub dither: f32,
    /// Joint observations summed in the reading sum [`crate::filter::Model::propose`]
    /// gets (the first one's included): static entries, read again at every update,
    /// are better known from their mean than from one reading.
    pub readings: u32,
}

impl Proposal {
    /// Every copy gets `per_copy` single-entry proposals, and none is rebuilt.
    pub fn every_copy(per_copy: u32) -> Self {
        Self {
            share: 1.0,
            per_copy,
            rebuild: 0.0,
            keep_within: 1.0,
            dither: 1.0,
            readings: 0,
        }
    }
}

/// How far the best of the particles is from the joint reading of `entries` entries,
/// in standard deviations of the truth's own distance: `(min_i d_i / sigma^2 -
/// entries) / sqrt(2 entries)`, with `d_i = -logits[i]` particle i's squared distance
/// ([`LogitKernel::NegSquaredDistance`]). Under Gaussian noise the truth's `d /
/// sigma^2` is chi-squared with `entries` degrees of freedom (mean `entries`, variance
/// `2 entries`), so a set that holds the truth rarely misses by more than one or two.
/// `sigma` is floored at 0.05, as [`Guided::for_sigma`]'s scale is.
pub fn misfit(logits: &[f32], entries: usize, sigma: f32) -> f32 {
    let (chunks, tail) = logits.as_chunks::<8>();
    let best8 = chunks.iter().fold(f32x8::splat(f32::NEG_INFINITY), |m, l| {
        m.fast_max(f32x8::from(*l))
    });
    let best = tail.iter().fold(lanes_max(best8), |m, &l| m.max(l));
    let (e, s) = (entries.max(1) as f32, sigma.max(0.05));
    (-best / (s * s) - e) / (2.0 * e).sqrt()
}

/// Which copies a proposal rate reaches: every `round(1 / rate)`-th, so one draw (the
/// start) per refill instead of one per copy, and, as the copies of a source sit side
/// by side, proposals spread evenly over the sources. `None` for a rate of 0.
pub fn proposal_stride(rate: f32) -> Option<usize> {
    (rate > 0.0).then(|| (1.0 / rate).round().max(1.0) as usize)
}

/// The copies a proposal reached ([`crate::filter::Model::propose`]): every
/// `stride`-th slot from `first`, below `end`. Only these are weighed against the
/// reading that selected their sources; a copy that only the blind mutation moved
/// keeps its source's weight times the copy weight until the next reading weighs it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Proposed {
    /// The first slot reached.
    pub first: usize,
    /// The distance between the slots reached (at least 1).
    pub stride: usize,
    /// The end of the slots (exclusive).
    pub end: usize,
}

impl Proposed {
    /// No slot.
    pub const NONE: Proposed = Proposed {
        first: 0,
        stride: 1,
        end: 0,
    };

    /// Every slot of `slots`.
    pub fn all(slots: Range<usize>) -> Self {
        Self {
            first: slots.start,
            stride: 1,
            end: slots.end,
        }
    }

    /// The slots reached, ascending.
    pub fn slots(self) -> StepBy<Range<usize>> {
        (self.first..self.end.max(self.first)).step_by(self.stride.max(1))
    }

    /// Whether every slot of `slots` was reached.
    pub fn covers(self, slots: Range<usize>) -> bool {
        slots.is_empty() || (self.stride == 1 && self.first <= slots.start && self.end >= slots.end)
    }
}

/// What [`crate::filter::Model::logits_with`] computes per particle.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LogitKernel {
    /// Eq. 2: `sum_j 1/sqrt(1 + ||h_j(x_i) - o_j||^2)`.
    Paper,
    /// `-sum_j ||h_j(x_i) - o_j||^2`, the Gaussian log-likelihood up to its scale.
    NegSquaredDistance,
}

impl Variant {
    /// `paper` or `guided`, as the CLI and reports name it.
    pub fn name(&self) -> &'static str {
        match self {
            Variant::Paper => "paper",
            Variant::Guided(_) => "guided",
        }
    }

    /// The kernel its logits use.
    pub fn kernel(&self) -> LogitKernel {
        match self {
            Variant::Paper => LogitKernel::Paper,
            Variant::Guided(_) => LogitKernel::NegSquaredDistance,
        }
    }
}

/// The guided weights: `w_i <- exp(L_i - max_k L_k)` with `L_i = ln w_i + scale *
/// logit_i`, so the largest weight is 1 and the weights are the normalised product of
/// the likelihoods seen so far. Weights that underflowed (0) stay at the floor of
/// `f32::MIN_POSITIVE`'s log, which `exp` takes back to about 0. `logits` is overwritten
/// with `L`. Returns `min_i w_i`.
pub fn accumulate_weights(weights: &mut [f32], logits: &mut [f32], scale: f32) -> f32 {
    let max = log_weights(weights, logits, scale);
    exp_shifted(weights, logits, max)
}

/// [`accumulate_weights`] with the logits left as they are: `L` goes to `scratch`
/// instead (at least as long as `weights`). The same weights, bit for bit.
pub fn accumulate_weights_keeping(
    weights: &mut [f32],
    logits: &[f32],
    scratch: &mut [f32],
    scale: f32,
) -> f32 {
    let max = log_weights_into(weights, logits, scratch, scale);
    exp_shifted(weights, scratch, max)
}

/// [`accumulate_weights_keeping`] by ratios, one `exp` per particle and no `ln`:
/// `w_i <- w_i exp(scale logit_i - m) / c`, with `m = max_k scale logit_k` and `c`
/// the largest product, so the largest weight is again 1 (the same weights up to
/// rounding), each held at the floor `exp` gives at -87, as on the log path. Where the
/// reading disfavours every heavy particle (the largest product below 2^-40), the
/// products would lose the light particles to f32's range, and the log path
/// ([`accumulate_weights_keeping`]) runs instead. `scratch` (at least as long as
/// `weights`) is overwritten; `logits` is not. Returns `min_i w_i`.
pub fn accumulate_weights_by_ratio(
    weights: &mut [f32],
    logits: &[f32],
    scratch: &mut [f32],
    scale: f32,
) -> f32 {
    let j = weights.len();
    let (logits, products) = (&logits[..j], &mut scratch[..j]);
    let scale8 = f32x8::splat(scale);
    let (lc, lt) = logits.as_chunks::<8>();
    let mut top8 = f32x8::splat(f32::NEG_INFINITY);
    for l in lc {
        top8 = top8.fast_max(f32x8::from(*l) * scale8);
    }
    let top = lt.iter().fold(lanes_max(top8), |m, &l| m.max(l * scale));
    let top8 = f32x8::splat(top);
    let (wc, wt) = weights.as_chunks::<8>();
    let (pc, pt) = products.as_chunks_mut::<8>();
    let mut largest8 = f32x8::splat(0.0);
    for ((w, l), p) in wc.iter().zip(lc).zip(pc.iter_mut()) {
        let v = f32x8::from(*w) * exp_nonpositive(f32x8::from(*l) * scale8 - top8);
        *p = v.to_array();
        largest8 = largest8.fast_max(v);
    }
    let mut largest = lanes_max(largest8);
    for ((w, l), p) in wt.iter().zip(lt).zip(pt.iter_mut()) {
        *p = w * (l * scale - top).exp();
        largest = largest.max(*p);
    }
    if largest.is_nan() || largest < LARGEST_PRODUCT {
        return accumulate_weights_keeping(weights, logits, scratch, scale);
    }
    let floor8 = exp_nonpositive(f32x8::splat(-87.0));
    let inv8 = f32x8::splat(1.0 / largest);
    let mut min8 = f32x8::splat(f32::INFINITY);
    let (wc, wt) = weights.as_chunks_mut::<8>();
    for (w, p) in wc.iter_mut().zip(pc.iter()) {
        let v = (f32x8::from(*p) * inv8).fast_max(floor8);
        *w = v.to_array();
        min8 = min8.fast_min(v);
    }
    let floor = floor8.to_array()[0];
    let mut min = min8.to_array().into_iter().fold(f32::INFINITY, f32::min);
    for (w, p) in wt.iter_mut().zip(pt.iter()) {
        *w = (p / largest).max(floor);
        min = min.min(*w);
    }
    min
}

/// Below this largest product, [`accumulate_weights_by_ratio`] takes the log path.
const LARGEST_PRODUCT: f32 = 1.0 / (1u64 << 40) as f32;

/// The guided copies weighed by the current observation as well: copy t's weight (its
/// source's times the copy weight, in `weights[kept + t]`) times `exp(scale * delta[t])`,
/// where `delta[t]` is the copy's logit minus its source's. A copy then heavier than 1
/// makes itself the new 1: every weight is divided by it, so the largest weight is 1, as
/// after [`accumulate_weights`]. `delta` is overwritten.
pub fn reweigh_copies(weights: &mut [f32], kept: usize, delta: &mut [f32], scale: f32) {
    let (front, copies) = weights.split_at_mut(kept);
    let max = log_weights(copies, delta, scale).max(0.0);
    exp_shifted(copies, delta, max);
    if max > 0.0 {
        let shrink = (-max).exp();
        for w in front {
            *w *= shrink;
        }
    }
}

/// [`reweigh_copies`] for the listed copies only: copy slot `i` of `listed` (each at
/// least `kept`) takes `delta[i]`, its logit minus its source's, and every other weight
/// is as it was, unless a listed copy then weighs more than 1: it becomes the new 1 and
/// every weight is divided by it. Scalar, one `exp` per listed copy: the list is a few
/// copies in ten or twenty. The ratio is taken in f64 and a weight held to `f32::MAX`
/// before the division (a copy more than e^88 times the heaviest weight, which would
/// leave every other weight below f32's normal range anyway). `delta` is overwritten.
pub fn reweigh_listed(weights: &mut [f32], listed: &[u32], delta: &mut [f32], scale: f32) {
    let mut max = 1.0f32;
    for &i in listed {
        let i = i as usize;
        let w = f64::from(weights[i]) * (f64::from(scale) * f64::from(delta[i])).exp();
        delta[i] = w.min(f64::from(f32::MAX)) as f32;
        max = max.max(delta[i]);
    }
    if max > 1.0 {
        for w in weights.iter_mut() {
            *w /= max;
        }
    }
    for &i in listed {
        let i = i as usize;
        weights[i] = delta[i] / max;
    }
}

/// `logits[i] <- ln(max(w_i, f32::MIN_POSITIVE)) + scale * logits[i]`; returns the largest.
fn log_weights(weights: &[f32], logits: &mut [f32], scale: f32) -> f32 {
    let j = weights.len();
    let logits = &mut logits[..j];
    let mut max8 = f32x8::splat(f32::NEG_INFINITY);
    let (wc, wt) = weights.as_chunks::<8>();
    let (lc, lt) = logits.as_chunks_mut::<8>();
    for (w, l) in wc.iter().zip(lc.iter_mut()) {
        let total = log_lanes(*w, *l, scale);
        *l = total.to_array();
        max8 = max8.fast_max(total);
    }
    let mut max = lanes_max(max8);
    for (w, l) in wt.iter().zip(lt.iter_mut()) {
        *l = log_one(*w, *l, scale);
        max = max.max(*l);
    }
    max
}

/// [`log_weights`] with the logits read from `logits` and the sums written to `out`,
/// so that the caller keeps its logits without a copy.
fn log_weights_into(weights: &[f32], logits: &[f32], out: &mut [f32], scale: f32) -> f32 {
    let j = weights.len();
    let (logits, out) = (&logits[..j], &mut out[..j]);
    let mut max8 = f32x8::splat(f32::NEG_INFINITY);
    let (wc, wt) = weights.as_chunks::<8>();
    let (lc, lt) = logits.as_chunks::<8>();
    let (oc, ot) = out.as_chunks_mut::<8>();
    for ((w, l), o) in wc.iter().zip(lc).zip(oc.iter_mut()) {
        let total = log_lanes(*w, *l, scale);
        *o = total.to_array();
        max8 = max8.fast_max(total);
    }
    let mut max = lanes_max(max8);
    for ((w, l), o) in wt.iter().zip(lt).zip(ot.iter_mut()) {
        *o = log_one(*w, *l, scale);
        max = max.max(*o);
    }
    max
}

/// `ln(max(w, f32::MIN_POSITIVE)) + scale * l`, 8 lanes.
#[inline(always)]
fn log_lanes(w: [f32; 8], l: [f32; 8], scale: f32) -> f32x8 {
    let floor = f32x8::splat(f32::MIN_POSITIVE);
    ln_normal(f32x8::from(w).fast_max(floor)) + f32x8::from(l) * f32x8::splat(scale)
}

/// [`log_lanes`] for one value (the tail past the last whole 8).
#[inline(always)]
fn log_one(w: f32, l: f32, scale: f32) -> f32 {
    w.max(f32::MIN_POSITIVE).ln() + l * scale
}

/// The largest of 8 lanes.
fn lanes_max(v: f32x8) -> f32 {
    v.to_array().into_iter().fold(f32::NEG_INFINITY, f32::max)
}

/// `w_i <- exp(logits[i] - max)` for `max >= logits[i]`; returns the smallest.
fn exp_shifted(weights: &mut [f32], logits: &[f32], max: f32) -> f32 {
    let logits = &logits[..weights.len()];
    let (lc, lt) = logits.as_chunks::<8>();
    let max8 = f32x8::splat(max);
    let mut min8 = f32x8::splat(f32::INFINITY);
    let (wc, wt) = weights.as_chunks_mut::<8>();
    for (w, l) in wc.iter_mut().zip(lc.iter()) {
        let e = exp_nonpositive(f32x8::from(*l) - max8);
        *w = e.to_array();
        min8 = min8.fast_min(e);
    }
    let mut min = min8.to_array().into_iter().fold(f32::INFINITY, f32::min);
    for (w, l) in wt.iter_mut().zip(lt.iter()) {
        *w = (*l - max).exp();
        min = min.min(*w);
    }
    min
}

/// `out[t] = from[sources[t]] * factor`: the copies' weights from their sources', eight
/// by one gather.
///
/// # Panics
/// If a source is not below `from.len()`, or `out` is shorter than `sources`.
pub fn weights_of_sources(from: &[f32], sources: &[u32], factor: f32, out: &mut [f32]) {
    let factor8 = f32x8::splat(factor);
    by_sources(from, sources, out, |_, w| w * factor8, |_, w| w * factor);
}

/// `delta[t] -= from[sources[t]]`: the copies' logits made relative to their sources'.
///
/// # Panics
/// If a source is not below `from.len()`, or `delta` is shorter than `sources`.
pub fn subtract_sources(delta: &mut [f32], from: &[f32], sources: &[u32]) {
    by_sources(from, sources, delta, |d, w| d - w, |d, w| d - w);
}

/// `out[t] = f(out[t], from[sources[t]])` (8 lanes by `lanes`, the tail by `one`), the
/// sources' values read eight by one gather.
fn by_sources(
    from: &[f32],
    sources: &[u32],
    out: &mut [f32],
    lanes: impl Fn(f32x8, f32x8) -> f32x8,
    one: impl Fn(f32, f32) -> f32,
) {
    assert!(out.len() >= sources.len(), "one value per source");
    assert!(
        sources.is_empty() || sources.iter().copied().fold(0, u32::max) < from.len() as u32,
        "source out of range"
    );
    let (groups, tail) = sources.as_chunks::<8>();
    let (out8, out_tail) = out[..sources.len()].as_chunks_mut::<8>();
    for (o, group) in out8.iter_mut().zip(groups) {
        // In range (checked above), so the gather's clamp never moves an index.
        let idx = bytemuck::cast::<[u32; 8], wide::i32x8>(*group);
        let w = bytemuck::cast::<wide::u32x8, f32x8>(crate::simd::gather_words(
            bytemuck::cast_slice(from),
            idx,
        ));
        *o = lanes(f32x8::from(*o), w).to_array();
    }
    for (o, &src) in out_tail.iter_mut().zip(tail) {
        *o = one(*o, from[src as usize]);
    }
}

/// Systematic resampling: `out.len()` indices into `weights`, ascending, index i drawn
/// about `out.len() * w_i / sum(w)` times (within one), from one uniform `u` in [0, 1):
/// target t is `(u + t) * sum(w) / out.len()` (summed step by step), and it draws the
/// first index whose running sum of weights passes it. The weights are not negative;
/// all-zero weights draw every index in turn.
pub fn systematic(weights: &[f32], u: f64, out: &mut [u32]) {
    let m = out.len();
    if m == 0 || weights.is_empty() {
        return;
    }
    let total: f64 = weights.iter().map(|&w| f64::from(w)).sum();
    if total.is_nan() || total <= 0.0 {
        for (t, o) in out.iter_mut().enumerate() {
            *o = (t % weights.len()) as u32;
        }
        return;
    }
    let step = total / m as f64;
    let mut target = u * step;
    let (mut i, mut cum) = (0usize, f64::from(weights[0]));
    let last = weights.len() - 1;
    for o in out.iter_mut() {
        while cum <= target && i < last {
            i += 1;
            cum += f64::from(weights[i]);
        }
        *o = i as u32;
        target += step;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accumulated_weights_are_the_normalised_likelihood_product_by_hand() {
        // w = (1, 0.5, 0.25, ...), logits l: L = ln w + 2 l, then exp(L - max L).
        let mut w: Vec<f32> = (0..11).map(|i| 0.5f32.powi(i)).collect();
        let l0: Vec<f32> = (0..11).map(|i| -(i as f32) * 0.1).collect();
        let mut l = l0.clone();
        let min = accumulate_weights(&mut w, &mut l, 2.0);
        let want: Vec<f64> = (0..11)
            .map(|i| {
                let big = (0.5f64.powi(i)).ln() + 2.0 * -(f64::from(i) * 0.1);
                big.exp() // max is at i = 0 with L = 0
            })
            .collect();
        for (got, want) in w.iter().zip(&want) {
            assert!(
                (f64::from(*got) - want).abs() <= 1e-6 * want.max(1e-30),
                "{got} vs {want}"
            );
        }
        assert_eq!(w[0], 1.0);
        assert_eq!(min, w[10]);
    }

    #[test]
    fn accumulating_into_scratch_gives_the_same_weights_and_keeps_the_logits() {
        let w0: Vec<f32> = (0..21).map(|i| 1.0 / (1.0 + i as f32)).collect();
        let l: Vec<f32> = (0..21).map(|i| -0.37 * i as f32).collect();
        let (mut w_in_place, mut l_in_place) = (w0.clone(), l.clone());
        let min_in_place = accumulate_weights(&mut w_in_place, &mut l_in_place, 1.7);
        let (mut w_kept, mut scratch) = (w0.clone(), vec![0.0; 21]);
        let min_kept = accumulate_weights_keeping(&mut w_kept, &l, &mut scratch, 1.7);
        assert_eq!((w_kept, min_kept), (w_in_place, min_in_place));
        assert_eq!(scratch, l_in_place);
    }

    #[test]
    fn underflowed_weights_stay_near_zero_and_the_max_is_one() {
        let mut w = vec![0.0f32, 1.0, 0.0, 1e-30, 0.0, 0.0, 0.0, 0.0, 0.0];
        let mut l = vec![0.0f32, -50.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        accumulate_weights(&mut w, &mut l, 1.0);
        // ln(1e-30) - 1 = -70.1 beats ln(1) - 50 = -50? No: -50 is larger.
        assert_eq!(w[1], 1.0);
        assert!(w[3] < 1e-8 && w[0] < 1e-8, "{w:?}");
        assert!(w.iter().all(|x| x.is_finite() && *x >= 0.0));
    }

    #[test]
    fn reweighed_copies_carry_their_likelihood_ratio_by_hand() {
        // Two kept (weights 1 and 0.5), eleven copies (8 in lanes, 3 in the tail) at
        // 0.3 of their source with logit differences -1, -0.9, ..., 0: each copy weighs
        // 0.3 w_src exp(0.5 delta) <= 1, so the kept keep theirs.
        let mut w = vec![1.0f32, 0.5];
        let mut delta = Vec::new();
        for t in 0..11 {
            w.push(0.3 * if t % 2 == 0 { 1.0 } else { 0.5 });
            delta.push(-1.0 + 0.1 * t as f32);
        }
        let want: Vec<f64> = (0..11)
            .map(|t| {
                let src = if t % 2 == 0 { 1.0 } else { 0.5 };
                0.3 * src * (0.5 * f64::from(delta[t])).exp()
            })
            .collect();
        reweigh_copies(&mut w, 2, &mut delta, 0.5);
        assert_eq!(&w[..2], &[1.0, 0.5]);
        for (got, want) in w[2..].iter().zip(&want) {
            assert!((f64::from(*got) - want).abs() <= 1e-6, "{got} vs {want}");
        }
        // A copy that agrees far better than its source (delta 10, scale 0.5: 0.3 e^5
        // = 44.5) becomes the largest weight, 1, and every weight is divided by 44.5.
        let mut w = vec![1.0f32, 0.5, 0.3, 0.15];
        let mut delta = vec![10.0f32, 0.0];
        reweigh_copies(&mut w, 2, &mut delta, 0.5);
        let top = 0.3f64 * 5f64.exp();
        let want = [1.0 / top, 0.5 / top, 1.0, 0.15 / top];
        for (got, want) in w.iter().zip(want) {
            assert!((f64::from(*got) - want).abs() <= 1e-6 * want, "{w:?}");
        }
    }

    #[test]
    fn accumulating_by_ratio_gives_the_log_paths_weights_and_falls_back_to_it() {
        // 21 particles (two 8-lane chunks and a tail), weights and logits of either
        // sign's spread: the ratio path's weights are the log path's to rounding, the
        // largest is 1, and the logits are left as they were.
        let w0: Vec<f32> = (0..21).map(|i| 1.0 / (1.0 + (i * 7 % 5) as f32)).collect();
        let l: Vec<f32> = (0..21).map(|i| -0.37 * ((i * 3) % 11) as f32).collect();
        let (mut by_log, mut scratch) = (w0.clone(), vec![0.0; 21]);
        let min_log = accumulate_weights_keeping(&mut by_log, &l, &mut scratch, 1.7);
        let mut by_ratio = w0.clone();
        let min_ratio = accumulate_weights_by_ratio(&mut by_ratio, &l, &mut scratch, 1.7);
        for (a, b) in by_ratio.iter().zip(&by_log) {
            assert!((a - b).abs() <= 4e-7 * b.max(1e-30), "{a} vs {b}");
        }
        assert!((min_ratio - min_log).abs() <= 4e-7 * min_log);
        assert_eq!(by_ratio.iter().copied().fold(0.0, f32::max), 1.0);
        // The reading far against every heavy particle: the only good logit is on a
        // weight of 1e-20 and the others are e^-60 behind it, so the largest product is
        // below 2^-40, the log path's weights come out bit for bit, and the light
        // particle (ln 1e-20 = -46 against -60) is the new 1.
        let mut w = vec![1.0f32; 16];
        w[5] = 1e-20;
        let mut l = vec![-60.0f32; 16];
        l[5] = 0.0;
        let (mut by_log, mut by_ratio) = (w.clone(), w.clone());
        accumulate_weights_keeping(&mut by_log, &l, &mut scratch, 1.0);
        accumulate_weights_by_ratio(&mut by_ratio, &l, &mut scratch, 1.0);
        assert_eq!(by_ratio, by_log);
        assert_eq!(by_ratio[5], 1.0);
    }

    #[test]
    fn listed_copies_alone_carry_their_likelihood_ratio_by_hand() {
        // Kept 1 and 0.5; copies 0.3 and 0.15 at slots 2 and 3; only slot 3 listed,
        // with delta ln(2) / 0.5: it doubles to 0.3, and the rest stay as they were.
        let mut w = vec![1.0f32, 0.5, 0.3, 0.15];
        let mut delta = vec![0.0, 0.0, 7.0, 2f32.ln() / 0.5];
        reweigh_listed(&mut w, &[3], &mut delta, 0.5);
        assert_eq!(&w[..3], &[1.0, 0.5, 0.3]);
        assert!((w[3] - 0.3).abs() <= 1e-7, "{w:?}");
        // A listed copy at 0.3 e^5 = 44.5 becomes the largest weight, 1, and every
        // other weight, listed or not, is divided by 44.5.
        let mut w = vec![1.0f32, 0.5, 0.3, 0.15];
        let mut delta = vec![0.0, 0.0, 10.0, 0.0];
        reweigh_listed(&mut w, &[2, 3], &mut delta, 0.5);
        let top = 0.3f64 * 5f64.exp();
        let want = [1.0 / top, 0.5 / top, 1.0, 0.15 / top];
        for (got, want) in w.iter().zip(want) {
            assert!((f64::from(*got) - want).abs() <= 1e-6 * want, "{w:?}");
        }
    }

    #[test]
    fn proposed_slots_are_every_stride_th_from_the_first() {
        let every_third = Proposed {
            first: 11,
            stride: 3,
            end: 20,
        };
        assert_eq!(every_third.slots().collect::<Vec<_>>(), [11, 14, 17]);
        assert!(!every_third.covers(10..20));
        assert!(Proposed::all(10..20).covers(10..20));
        assert_eq!(Proposed::all(10..20).slots().count(), 10);
        assert_eq!(Proposed::NONE.slots().count(), 0);
        assert!(!Proposed::NONE.covers(10..20));
        assert!(Proposed::NONE.covers(5..5));
    }

    #[test]
    fn the_default_tempering_grows_with_sigma_past_one_by_hand() {
        // scale = tempering / (2 sigma^2): 0.25 up to sigma 1, then 0.25 sigma.
        for (sigma, scale) in [(0.5, 0.5), (1.0, 0.125), (1.5, 0.375 / 4.5), (2.0, 0.0625)] {
            let g = Guided::for_sigma(sigma);
            assert!((g.scale - scale).abs() < 1e-7, "sigma {sigma}: {}", g.scale);
        }
        assert_eq!(tempering(0.05), TEMPERING);
        assert_eq!(tempering(4.0), 1.0);
        // The factor read back from the scale is the one it was made with.
        for (t, sigma) in [(0.25, 0.5), (0.3, 1.0), (0.5, 2.0), (0.7, 0.0)] {
            let g = Guided::with_tempering(t, sigma);
            assert!((g.tempering_factor() - t).abs() < 1e-6, "{t} at {sigma}");
        }
    }

    #[test]
    fn the_default_dither_widens_past_half_a_cell_of_noise_by_hand() {
        // 4 sigma - 1, at least 1: sigma 0.5 and below round by proximity.
        for (sigma, width) in [(0.0, 1.0), (0.5, 1.0), (0.75, 2.0), (1.0, 3.0), (2.0, 7.0)] {
            assert_eq!(
                Guided::for_sigma(sigma).dither_width(),
                width,
                "sigma {sigma}"
            );
        }
        // The default is written as null and read back as the default; a width set is
        // kept whatever the sigma.
        let g = Guided::for_sigma(1.0);
        let text = serde_json::to_string(&g).unwrap();
        assert!(text.contains(r#""dither":null"#), "{text}");
        assert_eq!(serde_json::from_str::<Guided>(&text).unwrap(), g);
        let set = Guided {
            dither: Some(1.0),
            sigma: 2.0,
            ..g
        };
        assert_eq!(set.dither_width(), 1.0);
    }

    #[test]
    fn a_start_makes_a_burst_of_proposals_per_copy_that_decays_by_hand() {
        let g = Guided::for_sigma(0.5);
        // 8 / (1 + u), rounded, at least 1, within the first 16 updates; 1 after.
        let per: Vec<u32> = (0..18).map(|u| g.proposals_per_copy(u)).collect();
        assert_eq!(per, [8, 4, 3, 2, 2, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1]);
        let late = Guided {
            propose_burst: 16,
            propose_early: 2,
            ..g
        };
        assert_eq!(
            (0..4)
                .map(|u| late.proposals_per_copy(u))
                .collect::<Vec<_>>(),
            [16, 8, 1, 1]
        );
        // A file written without the field reads as one proposal per copy.
        let text = r#"{"scale":0.5,"copy_weight":0.3,"propose":0.1,"propose_early":16}"#;
        let old: Guided = serde_json::from_str(text).unwrap();
        assert_eq!(old.propose_burst, 1);
        assert_eq!(old.proposals_per_copy(0), 1);
        // ... and rebuilds nothing, and dithers by proximity.
        assert_eq!(old.rebuild, 0.0);
        assert_eq!(old.dither, Some(1.0));
        assert_eq!(old.proposal(0, 1, f32::NAN).dither, 1.0);
        let wide = Guided {
            dither: Some(3.0),
            ..g
        };
        assert_eq!(wide.proposal(0, 1, f32::NAN).dither, 3.0);
        assert_eq!(old.proposal(0, 1, f32::NAN).rebuild, 0.0);
        assert_eq!(old.keep_within, 1.0);
        // ... and proposes at every update, whatever the misfit.
        assert_eq!((old.misfit, old.sigma, old.miss_prob), (None, 0.5, 0.0));
        assert!(!old.weighs_misfit(100));
        assert_eq!(old.proposal(100, 1, -10.0).share, 0.1);
    }

    #[test]
    fn misfit_is_the_best_particles_distance_in_standard_deviations_by_hand() {
        // Best logit -3: d / sigma^2 = 3 / 0.25 = 12 against the truth's mean of 24
        // entries and standard deviation sqrt(48).
        let logits = [-6.0, -10.0, -3.0, -7.5, -4.0, -9.0, -8.0, -5.0, -3.5];
        let m = misfit(&logits, 24, 0.5);
        assert!((m - (12.0 - 24.0) / 48f32.sqrt()).abs() < 1e-6, "{m}");
        // The best in the tail of eight-lane groups counts as well.
        let mut tail = logits;
        tail[8] = -1.0;
        assert!((misfit(&tail, 24, 0.5) - (4.0 - 24.0) / 48f32.sqrt()).abs() < 1e-6);
        // Sigma is floored as the scale is.
        assert_eq!(misfit(&logits, 24, 0.0), misfit(&logits, 24, 0.05));
    }

    #[test]
    fn the_truths_misfit_has_mean_zero_and_unit_variance_under_gaussian_noise() {
        // The truth's squared distance to readings with Gaussian noise of sigma 0.7 on
        // 24 entries, over many readings: its misfit should be a standardised score.
        let mut rng = crate::rng::stream(7, 0);
        let (entries, sigma, n) = (24, 0.7f32, 20_000);
        let scores: Vec<f64> = (0..n)
            .map(|_| {
                let d: f64 = (0..entries / 2)
                    .map(|_| {
                        let (a, b) = crate::filter::noise::standard_normal_pair(&mut rng);
                        f64::from(sigma).powi(2) * (a * a + b * b)
                    })
                    .sum();
                f64::from(misfit(&[-d as f32], entries, sigma))
            })
            .collect();
        let mean = scores.iter().sum::<f64>() / n as f64;
        let var = scores.iter().map(|z| (z - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.03, "mean {mean}");
        assert!((var - 1.0).abs() < 0.05, "variance {var}");
    }

    #[test]
    fn late_updates_propose_only_past_the_misfit_and_early_ones_always() {
        let g = Guided::for_sigma(0.5);
        let t = g.misfit.unwrap();
        // The first 16 updates propose on every copy, whatever the fit.
        assert!(!g.weighs_misfit(15));
        assert_eq!(g.proposal(15, 1, t - 5.0).share, 1.0);
        // Later ones on `propose` of the copies past the misfit, none within it.
        assert!(g.weighs_misfit(16));
        assert_eq!(g.proposal(16, 1, t + 0.01).share, g.propose);
        assert_eq!(g.proposal(16, 1, t).share, 0.0);
        assert_eq!(proposal_stride(g.proposal(40, 1, t - 1.0).share), None);
        // An unknown fit proposes.
        assert_eq!(g.proposal(16, 1, f32::NAN).share, g.propose);
        // Where misses are read, every late update proposes.
        let missing = Guided::for_noise(&crate::filter::NoiseModel {
            miss_prob: 0.1,
            ..crate::filter::NoiseModel::gaussian(0.5)
        });
        assert_eq!((missing.miss_prob, missing.scale), (0.1, g.scale));
        assert!(!missing.weighs_misfit(16));
        assert_eq!(missing.proposal(16, 1, t - 1.0).share, g.propose);
        assert_eq!(
            Guided::for_noise(&crate::filter::NoiseModel::gaussian(0.5)),
            g
        );
    }

    #[test]
    fn copies_weigh_their_sources_times_the_factor_and_subtract_their_logits() {
        let from: Vec<f32> = (0..20).map(|i| 1.0 / (1.0 + i as f32)).collect();
        let sources: Vec<u32> = (0..19).map(|t| (t * 7 % 20) as u32).collect(); // 2 groups + 3
        let mut out = vec![0.0; 19];
        weights_of_sources(&from, &sources, 0.1, &mut out);
        for (t, &src) in sources.iter().enumerate() {
            assert_eq!(out[t], from[src as usize] * 0.1, "copy {t}");
        }
        let r = std::panic::catch_unwind(|| weights_of_sources(&from, &[20], 0.1, &mut [0.0]));
        assert!(r.is_err());
        let mut delta: Vec<f32> = (0..19).map(|t| t as f32).collect();
        subtract_sources(&mut delta, &from, &sources);
        for (t, &src) in sources.iter().enumerate() {
            assert_eq!(delta[t], t as f32 - from[src as usize], "copy {t}");
        }
    }

    #[test]
    fn systematic_resampling_draws_in_proportion_and_in_order() {
        let w = [0.0f32, 1.0, 0.0, 3.0];
        let mut out = [0u32; 8];
        systematic(&w, 0.5, &mut out);
        assert_eq!(out, [1, 1, 3, 3, 3, 3, 3, 3]);
        systematic(&w, 0.0, &mut out);
        assert_eq!(out, [1, 1, 3, 3, 3, 3, 3, 3]);
        // Every u: counts within one of m * w / sum, ascending.
        let w: Vec<f32> = (0..37).map(|i| ((i * 7919) % 13) as f32).collect();
        let total: f32 = w.iter().sum();
        let mut out = vec![0u32; 100];
        for k in 0..20 {
            systematic(&w, f64::from(k) / 20.0, &mut out);
            assert!(out.windows(2).all(|p| p[0] <= p[1]));
            for (i, &wi) in w.iter().enumerate() {
                let n = out.iter().filter(|&&o| o as usize == i).count() as f32;
                assert!((n - 100.0 * wi / total).abs() <= 1.0 + 1e-4, "{i}: {n}");
            }
        }
        let mut out = [9u32; 5];
        systematic(&[0.0, 0.0], 0.3, &mut out);
        assert_eq!(out, [0, 1, 0, 1, 0]);
    }

    #[test]
    fn systematic_resampling_draws_the_first_index_past_each_target() {
        // Against a search per target, with the same sums in the same order: weights
        // with zeros, runs of ties and a heavy few, more and fewer targets than weights.
        let mut rng = crate::rng::stream(11, 3);
        for case in 0..200 {
            let n = 1 + crate::rng::uniform_index(&mut rng, 60);
            let m = 1 + crate::rng::uniform_index(&mut rng, 90);
            // Every other case dyadic, so that targets fall on running sums exactly.
            let dyadic = case % 2 == 0;
            let w: Vec<f32> = (0..n)
                .map(|i| match ((case + i) % 4, dyadic) {
                    (0, _) => 0.0,
                    (1, _) => 0.25,
                    (_, true) => 0.5,
                    (_, false) => crate::filter::noise::unit(&mut rng) as f32 * 3.0,
                })
                .collect();
            let u = match case % 3 {
                0 => 0.0,
                1 => 0.5,
                _ => crate::filter::noise::unit(&mut rng),
            };
            let mut out = vec![u32::MAX; m];
            systematic(&w, u, &mut out);
            let total: f64 = w.iter().map(|&x| f64::from(x)).sum();
            if total <= 0.0 {
                continue;
            }
            let sums: Vec<f64> = w
                .iter()
                .scan(0.0f64, |c, &x| {
                    *c += f64::from(x);
                    Some(*c)
                })
                .collect();
            let step = total / m as f64;
            let mut target = u * step;
            for (t, &got) in out.iter().enumerate() {
                let want = sums[..n - 1]
                    .iter()
                    .position(|&c| c > target)
                    .unwrap_or(n - 1);
                assert_eq!(got as usize, want, "case {case}, target {t}");
                target += step;
            }
        }
    }
}
