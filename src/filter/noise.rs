//! The observation noise model (docs/filter.md): misses, Gaussian noise, rounding.

use rand_xoshiro::Xoshiro256PlusPlus;
use rand_xoshiro::rand_core::Rng;
use thiserror::Error;

/// A run of entity slots in an observation vector (e.g. LBF's food triples).
#[derive(Clone, Debug, PartialEq)]
pub struct EntityGroup {
    /// Index of the first slot's first value.
    pub offset: usize,
    /// Number of slots.
    pub slots: usize,
    /// The value of an empty slot, one per entry (its length is the slot width).
    pub padding: Vec<f32>,
    /// Slots before this one can never be missed (LBF: the observer itself, slot 0).
    pub first_missable: usize,
}

/// Where the entities sit in one agent's observation vector, for misses.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct ObsLayout {
    /// The entity groups; every group keeps its visible slots first, then padding.
    pub groups: Vec<EntityGroup>,
    /// Indices of 0/1 features, which the flip noise may invert (RWARE: all but x, y).
    pub binary: Vec<usize>,
}

impl ObsLayout {
    /// Whether a miss can drop anything: some group has a slot past its unmissable ones.
    pub fn can_miss(&self) -> bool {
        self.groups.iter().any(|g| g.first_missable < g.slots)
    }

    /// Whether a flip can invert anything: the layout lists a binary feature.
    pub fn can_flip(&self) -> bool {
        !self.binary.is_empty()
    }
}

/// Noise applied to each agent's clean observation, per step, from a seeded stream.
#[derive(Clone, Copy, Debug, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct NoiseModel {
    /// Standard deviation of the additive Gaussian on every entry.
    pub sigma: f32,
    /// Probability that a visible entity is reported as unseen (its slot dropped, the rest compacted).
    pub miss_prob: f32,
    /// Round every entry to the nearest integer after the noise.
    pub round: bool,
    /// Probability that a binary feature (see [`ObsLayout::binary`]) is inverted, before the Gaussian.
    pub flip_prob: f32,
}

/// A noise model that cannot be used, and what to change.
#[derive(Debug, Error, PartialEq)]
pub enum NoiseError {
    /// sigma negative or not finite.
    #[error("noise sigma = {0} must be a finite number >= 0")]
    Sigma(f32),
    /// miss probability outside [0, 1].
    #[error("miss probability = {0} must be in [0, 1]")]
    Miss(f32),
    /// flip probability outside [0, 1].
    #[error("flip probability = {0} must be in [0, 1]")]
    Flip(f32),
    /// A miss probability on observations with no entity slot to drop (RWARE's).
    #[error(
        "miss probability = {0}, but these observations have no entity slots to drop (RWARE's); use the flip probability"
    )]
    NothingToMiss(f32),
    /// A flip probability on observations with no binary feature (LBF's).
    #[error(
        "flip probability = {0}, but these observations have no binary features to invert (LBF's); use the miss probability"
    )]
    NothingToFlip(f32),
}

impl NoiseModel {
    /// Gaussian noise of `sigma` only.
    pub fn gaussian(sigma: f32) -> Self {
        Self {
            sigma,
            miss_prob: 0.0,
            round: false,
            flip_prob: 0.0,
        }
    }

    /// Checks the parameters.
    pub fn validate(&self) -> Result<(), NoiseError> {
        if !(self.sigma.is_finite() && self.sigma >= 0.0) {
            return Err(NoiseError::Sigma(self.sigma));
        }
        if !(0.0..=1.0).contains(&self.miss_prob) {
            return Err(NoiseError::Miss(self.miss_prob));
        }
        if !(0.0..=1.0).contains(&self.flip_prob) {
            return Err(NoiseError::Flip(self.flip_prob));
        }
        Ok(())
    }

    /// [`NoiseModel::validate`], and that every kind of noise it asks for has something
    /// to act on in observations of `layout`: a miss probability needs an entity slot
    /// that can be dropped, a flip probability a binary feature. Otherwise it would
    /// run as if that kind were 0.
    pub fn validate_for(&self, layout: &ObsLayout) -> Result<(), NoiseError> {
        self.validate()?;
        if self.miss_prob > 0.0 && !layout.can_miss() {
            return Err(NoiseError::NothingToMiss(self.miss_prob));
        }
        if self.flip_prob > 0.0 && !layout.can_flip() {
            return Err(NoiseError::NothingToFlip(self.flip_prob));
        }
        Ok(())
    }

    /// A noisy joint observation: each agent's slice of `clean` (agent after agent,
    /// `obs_len` values each) through [`NoiseModel::apply`], in agent order.
    pub fn apply_joint(
        &self,
        layout: &ObsLayout,
        obs_len: usize,
        clean: &[f32],
        out: &mut [f32],
        rng: &mut Xoshiro256PlusPlus,
    ) {
        for (c, o) in clean
            .chunks_exact(obs_len)
            .zip(out.chunks_exact_mut(obs_len))
        {
            self.apply(layout, c, o, rng);
        }
    }

    /// One agent's noisy observation of `clean` into `out` (same length).
    pub fn apply(
        &self,
        layout: &ObsLayout,
        clean: &[f32],
        out: &mut [f32],
        rng: &mut Xoshiro256PlusPlus,
    ) {
        out.copy_from_slice(clean);
        if self.miss_prob > 0.0 {
            for g in &layout.groups {
                let w = g.padding.len();
                let mut write = g.first_missable;
                for slot in g.first_missable..g.slots {
                    let at = g.offset + slot * w;
                    let visible = out[at..at + w] != g.padding[..];
                    if visible && unit(rng) >= f64::from(self.miss_prob) {
                        out.copy_within(at..at + w, g.offset + write * w);
                        write += 1;
                    }
                }
                for slot in write..g.slots {
                    let at = g.offset + slot * w;
                    out[at..at + w].copy_from_slice(&g.padding);
                }
            }
        }
        if self.flip_prob > 0.0 {
            for &k in &layout.binary {
                if unit(rng) < f64::from(self.flip_prob) {
                    out[k] = 1.0 - out[k];
                }
            }
        }
        if self.sigma > 0.0 {
            let mut k = 0;
            while k < out.len() {
                let (a, b) = standard_normal_pair(rng);
                out[k] += self.sigma * a as f32;
                if k + 1 < out.len() {
                    out[k + 1] += self.sigma * b as f32;
                }
                k += 2;
            }
        }
        if self.round {
            for v in out.iter_mut() {
                *v = v.round();
            }
        }
    }
}

/// A uniform draw in [0, 1) with 53 random bits.
pub fn unit(rng: &mut Xoshiro256PlusPlus) -> f64 {
    (rng.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// Two independent standard normal draws (Marsaglia's polar method).
pub fn standard_normal_pair(rng: &mut Xoshiro256PlusPlus) -> (f64, f64) {
    loop {
        let u = 2.0 * unit(rng) - 1.0;
        let v = 2.0 * unit(rng) - 1.0;
        let s = u * u + v * v;
        if s > 0.0 && s < 1.0 {
            let f = (-2.0 * s.ln() / s).sqrt();
            return (u * f, v * f);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::stream;

    fn layout() -> ObsLayout {
        ObsLayout {
            groups: vec![EntityGroup {
                offset: 0,
                slots: 3,
                padding: vec![-1.0, -1.0, 0.0],
                first_missable: 0,
            }],
            binary: Vec::new(),
        }
    }

    #[test]
    fn flips_invert_only_binary_features() {
        let mut rng = stream(4, 0);
        let noise = NoiseModel {
            flip_prob: 1.0,
            ..NoiseModel::default()
        };
        let layout = ObsLayout {
            groups: Vec::new(),
            binary: vec![1, 2],
        };
        let mut out = [0.0; 4];
        noise.apply(&layout, &[5.0, 0.0, 1.0, 3.0], &mut out, &mut rng);
        assert_eq!(out, [5.0, 1.0, 0.0, 3.0]);
        let half = NoiseModel {
            flip_prob: 0.5,
            ..NoiseModel::default()
        };
        let layout = ObsLayout {
            groups: Vec::new(),
            binary: (0..10_000).collect(),
        };
        let clean = vec![0.0f32; 10_000];
        let mut out = vec![0.0f32; 10_000];
        half.apply(&layout, &clean, &mut out, &mut rng);
        let flipped = out.iter().filter(|&&v| v == 1.0).count();
        assert!((4_800..5_200).contains(&flipped), "{flipped}");
        assert!(
            NoiseModel {
                flip_prob: -0.1,
                ..NoiseModel::default()
            }
            .validate()
            .is_err()
        );
    }

    /// A miss needs a slot past the unmissable ones, a flip a binary feature; a
    /// kind at 0 needs nothing.
    #[test]
    fn a_kind_of_noise_is_checked_against_what_the_layout_carries() {
        // Every slot of the group unmissable (as LBF's observer slot is).
        let unmissable = ObsLayout {
            groups: vec![EntityGroup {
                first_missable: 3,
                ..layout().groups[0].clone()
            }],
            binary: Vec::new(),
        };
        let misses = NoiseModel {
            miss_prob: 0.2,
            ..NoiseModel::gaussian(0.5)
        };
        let flips = NoiseModel {
            flip_prob: 0.2,
            ..NoiseModel::gaussian(0.5)
        };
        assert_eq!(misses.validate_for(&layout()), Ok(()));
        assert_eq!(
            misses.validate_for(&unmissable),
            Err(NoiseError::NothingToMiss(0.2))
        );
        assert_eq!(
            flips.validate_for(&layout()),
            Err(NoiseError::NothingToFlip(0.2))
        );
        let binary = ObsLayout {
            binary: vec![0],
            ..ObsLayout::default()
        };
        assert_eq!(flips.validate_for(&binary), Ok(()));
        assert_eq!(
            NoiseModel::gaussian(0.5).validate_for(&ObsLayout::default()),
            Ok(())
        );
        // The ranges are still checked first.
        let bad = NoiseModel {
            miss_prob: 2.0,
            ..misses
        };
        assert_eq!(bad.validate_for(&layout()), Err(NoiseError::Miss(2.0)));
    }

    #[test]
    fn gaussian_noise_has_the_asked_spread() {
        let mut rng = stream(3, 0);
        let noise = NoiseModel::gaussian(0.5);
        let clean = vec![2.0f32; 10_000];
        let mut out = vec![0.0; clean.len()];
        noise.apply(&ObsLayout::default(), &clean, &mut out, &mut rng);
        let n = out.len() as f64;
        let mean = out.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
        let var = out
            .iter()
            .map(|&v| (f64::from(v) - mean).powi(2))
            .sum::<f64>()
            / n;
        assert!((mean - 2.0).abs() < 0.02, "mean {mean}");
        assert!((var.sqrt() - 0.5).abs() < 0.02, "sd {}", var.sqrt());
    }

    #[test]
    fn a_miss_drops_the_slot_and_compacts() {
        let mut rng = stream(1, 1);
        let noise = NoiseModel {
            sigma: 0.0,
            miss_prob: 1.0,
            round: false,
            flip_prob: 0.0,
        };
        let clean = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, -1.0, -1.0, 0.0];
        let mut out = [0.0; 9];
        noise.apply(&layout(), &clean, &mut out, &mut rng);
        assert_eq!(out, [-1.0, -1.0, 0.0, -1.0, -1.0, 0.0, -1.0, -1.0, 0.0]);
        let mut keep_first = layout();
        keep_first.groups[0].first_missable = 1;
        noise.apply(&keep_first, &clean, &mut out, &mut rng);
        assert_eq!(out, [1.0, 2.0, 3.0, -1.0, -1.0, 0.0, -1.0, -1.0, 0.0]);
    }

    #[test]
    fn rounding_and_validation() {
        let mut rng = stream(2, 0);
        let noise = NoiseModel {
            sigma: 0.2,
            miss_prob: 0.0,
            round: true,
            flip_prob: 0.0,
        };
        let clean = [3.0f32; 64];
        let mut out = [0.0; 64];
        noise.apply(&ObsLayout::default(), &clean, &mut out, &mut rng);
        assert!(out.iter().all(|v| v.fract() == 0.0));
        assert!(NoiseModel::gaussian(-1.0).validate().is_err());
        assert!(
            NoiseModel {
                miss_prob: 1.5,
                ..NoiseModel::default()
            }
            .validate()
            .is_err()
        );
    }
}
