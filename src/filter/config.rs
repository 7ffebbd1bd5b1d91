//! The filter's hyperparameters and their validation.

use super::model::MutationRates;
use super::variant::Variant;
use thiserror::Error;

/// How the particles are first drawn (docs/filter.md, Initialisation).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum InitMode {
    /// From the env's reset distribution only.
    Prior,
    /// Consistent with the first joint observation, the rest from the prior.
    Observation,
}

/// The filter's hyperparameters, validated by [`FilterConfig::validate`].
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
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
            let dither = g.dither_width();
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
                (
                    "rebuild",
                    g.rebuild,
                    (0.0..=1.0).contains(&g.rebuild),
                    "in [0, 1]",
                ),
                (
                    "misfit",
                    g.misfit.unwrap_or(0.0),
                    g.misfit.is_none_or(f32::is_finite),
                    "finite",
                ),
                (
                    "sigma",
                    g.sigma,
                    g.sigma.is_finite() && g.sigma >= 0.0,
                    "finite and >= 0",
                ),
                (
                    "miss_prob",
                    g.miss_prob,
                    (0.0..=1.0).contains(&g.miss_prob),
                    "in [0, 1]",
                ),
                (
                    "dither",
                    dither,
                    dither.is_finite() && dither >= 0.0,
                    "finite and >= 0",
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::filter::Guided;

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
        // The guided variant's misfit and sigma must be finite.
        let guided = |g: Guided| FilterConfig {
            variant: Variant::Guided(g),
            ..ok
        };
        let g = Guided::for_sigma(0.5);
        assert!(guided(g).validate().is_ok());
        assert!(guided(Guided { misfit: None, ..g }).validate().is_ok());
        for misfit in [f32::NAN, f32::INFINITY] {
            assert_eq!(
                guided(Guided {
                    misfit: Some(misfit),
                    ..g
                })
                .validate()
                .map_err(|e| e.to_string().contains("misfit")),
                Err(true)
            );
        }
        assert!(guided(Guided { sigma: -1.0, ..g }).validate().is_err());
        assert!(
            guided(Guided {
                miss_prob: f32::NAN,
                ..g
            })
            .validate()
            .is_err()
        );
        // The dither's width must be finite and not negative; 0 (plain rounding) is a width.
        for dither in [f32::NAN, f32::INFINITY, -0.5] {
            assert_eq!(
                guided(Guided {
                    dither: Some(dither),
                    ..g
                })
                .validate()
                .map_err(|e| e.to_string().contains("dither")),
                Err(true)
            );
        }
        assert!(
            guided(Guided {
                dither: Some(0.0),
                ..g
            })
            .validate()
            .is_ok()
        );
    }
}
