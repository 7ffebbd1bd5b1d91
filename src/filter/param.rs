//! The noise and filter parameters that sweeps and experiment plans vary, by name.

use super::config::FilterConfig;
use super::noise::NoiseModel;
use super::variant::{Guided, Variant};
use thiserror::Error;

/// A parameter a sweep or a plan sets to each of its values.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Param {
    /// The noise's Gaussian sigma (the guided variant's likelihood follows it).
    Sigma,
    /// The probability that an entity drops out of an observation.
    Miss,
    /// The probability that a binary entry flips.
    Flip,
    /// Particles per filter (a whole number).
    Particles,
    /// The weight memory alpha.
    Alpha,
    /// The kept fraction beta.
    Beta,
    /// The mutation rate of a position step.
    Step,
    /// The mutation rate of an attribute.
    Attribute,
    /// The mutation rate of a redraw from the prior.
    Redraw,
    /// The guided variant's tempering: its likelihood scale is `tempering / (2 sigma^2)`.
    Tempering,
    /// The guided variant's copy weight, a fraction of the source's.
    #[serde(rename = "copy-weight")]
    CopyWeight,
    /// The guided variant's share of copies moved toward the observation.
    Propose,
    /// The guided variant's count of first updates that move every copy (whole).
    #[serde(rename = "propose-early")]
    ProposeEarly,
    /// The guided variant's proposals per copy at a start (whole, at least 1).
    #[serde(rename = "propose-burst")]
    ProposeBurst,
    /// The guided variant's share of proposed copies laid out again from the whole
    /// observation.
    Rebuild,
    /// The guided variant's misfit past which a late update proposes (standard
    /// deviations; a large negative value proposes at every update).
    Misfit,
    /// The guided variant's width of a dithered reading (1 rounds by proximity).
    Dither,
}

/// A name that is no parameter, or a value a parameter cannot take.
#[derive(Debug, Error, PartialEq)]
pub enum ParamError {
    /// Not one of [`Param::ALL`].
    #[error(
        "unknown parameter '{0}': expected one of sigma, miss, flip, particles, alpha, beta, step, attribute, redraw, tempering, copy-weight, propose, propose-early, propose-burst, rebuild, misfit, dither"
    )]
    Unknown(String),
    /// `tempering`, `copy-weight`, `propose`, `propose-early`, `propose-burst`,
    /// `rebuild`, `misfit` and `dither` set the guided variant's parameters.
    #[error("{0} is a parameter of the guided variant: add --variant guided")]
    NotGuided(&'static str),
    /// `alpha` is the paper variant's weight memory; the guided variant has none.
    #[error(
        "alpha is a parameter of the paper variant (the guided one does not use it): add --variant paper"
    )]
    NotPaper,
    /// `particles` takes whole numbers of at least 1.
    #[error("particles = {0}: expected a whole number of at least 1")]
    Particles(f64),
    /// `propose-early` takes whole numbers of at least 0.
    #[error("propose-early = {0}: expected a whole number of at least 0")]
    ProposeEarly(f64),
    /// `propose-burst` takes whole numbers of at least 1.
    #[error("propose-burst = {0}: expected a whole number of at least 1")]
    ProposeBurst(f64),
    /// Every value must be finite.
    #[error("{param} = {value}: expected a finite number")]
    NotFinite {
        /// The parameter.
        param: &'static str,
        /// Its value.
        value: f64,
    },
}

impl Param {
    /// Every parameter, in the order of the docs.
    pub const ALL: [Param; 17] = [
        Param::Sigma,
        Param::Miss,
        Param::Flip,
        Param::Particles,
        Param::Alpha,
        Param::Beta,
        Param::Step,
        Param::Attribute,
        Param::Redraw,
        Param::Tempering,
        Param::CopyWeight,
        Param::Propose,
        Param::ProposeEarly,
        Param::ProposeBurst,
        Param::Rebuild,
        Param::Misfit,
        Param::Dither,
    ];

    /// The guided variant's own parameters, the ones [`Param::apply`] refuses for the
    /// paper variant: the last of [`Param::ALL`], from `tempering` on.
    pub const GUIDED: &'static [Param] = Param::ALL.as_slice().split_at(9).1;

    /// Whether this is one of [`Param::GUIDED`].
    pub fn is_guided(self) -> bool {
        Param::GUIDED.contains(&self)
    }

    /// Its name on the command line, in plans and in result files.
    pub fn name(self) -> &'static str {
        match self {
            Param::Sigma => "sigma",
            Param::Miss => "miss",
            Param::Flip => "flip",
            Param::Particles => "particles",
            Param::Alpha => "alpha",
            Param::Beta => "beta",
            Param::Step => "step",
            Param::Attribute => "attribute",
            Param::Redraw => "redraw",
            Param::Tempering => "tempering",
            Param::CopyWeight => "copy-weight",
            Param::Propose => "propose",
            Param::ProposeEarly => "propose-early",
            Param::ProposeBurst => "propose-burst",
            Param::Rebuild => "rebuild",
            Param::Misfit => "misfit",
            Param::Dither => "dither",
        }
    }

    /// Sets the parameter to `v` in `noise` or `filter`. Range checks are left to
    /// [`NoiseModel::validate`] and [`FilterConfig::validate`], which every run calls.
    pub fn apply(
        self,
        v: f64,
        noise: &mut NoiseModel,
        filter: &mut FilterConfig,
    ) -> Result<(), ParamError> {
        if !v.is_finite() {
            return Err(ParamError::NotFinite {
                param: self.name(),
                value: v,
            });
        }
        let x = v as f32;
        match self {
            Param::Sigma => {
                if let Variant::Guided(g) = &mut filter.variant {
                    // The likelihood follows sigma at the tempering's ratio to the
                    // default it has.
                    g.scale = Guided::for_sigma(x).scale
                        * (g.scale / Guided::for_sigma(noise.sigma).scale);
                    g.keep_within = super::variant::keep_within(x);
                    // A dither's width not set follows `g.sigma` (`Guided::dither`).
                    g.sigma = x;
                }
                noise.sigma = x;
            }
            Param::Miss => {
                if let Variant::Guided(g) = &mut filter.variant {
                    g.miss_prob = x;
                }
                noise.miss_prob = x;
            }
            Param::Flip => noise.flip_prob = x,
            Param::Particles => {
                if v < 1.0 || v.fract() != 0.0 || v > usize::MAX as f64 {
                    return Err(ParamError::Particles(v));
                }
                filter.particles = v as usize;
            }
            Param::Alpha => {
                if filter.variant != Variant::Paper {
                    return Err(ParamError::NotPaper);
                }
                filter.alpha = x;
            }
            Param::Beta => filter.beta = x,
            Param::Step => filter.mutation.step = x,
            Param::Attribute => filter.mutation.attribute = x,
            Param::Redraw => filter.mutation.redraw = x,
            Param::Tempering
            | Param::CopyWeight
            | Param::Propose
            | Param::ProposeEarly
            | Param::ProposeBurst
            | Param::Rebuild
            | Param::Misfit
            | Param::Dither => {
                let Variant::Guided(g) = &mut filter.variant else {
                    return Err(ParamError::NotGuided(self.name()));
                };
                match self {
                    Param::Tempering => g.scale = Guided::with_tempering(x, noise.sigma).scale,
                    Param::CopyWeight => g.copy_weight = x,
                    Param::Propose => g.propose = x,
                    Param::Rebuild => g.rebuild = x,
                    Param::Misfit => g.misfit = Some(x),
                    Param::Dither => g.dither = Some(x),
                    Param::ProposeBurst => {
                        if v < 1.0 || v.fract() != 0.0 || v > f64::from(u32::MAX) {
                            return Err(ParamError::ProposeBurst(v));
                        }
                        g.propose_burst = v as u32;
                    }
                    _ => {
                        if v < 0.0 || v.fract() != 0.0 || v > f64::from(u32::MAX) {
                            return Err(ParamError::ProposeEarly(v));
                        }
                        g.propose_early = v as u32;
                    }
                }
            }
        }
        Ok(())
    }
}

impl std::str::FromStr for Param {
    type Err = ParamError;

    fn from_str(s: &str) -> Result<Self, ParamError> {
        Param::ALL
            .into_iter()
            .find(|p| p.name() == s.trim().to_ascii_lowercase())
            .ok_or_else(|| ParamError::Unknown(s.to_string()))
    }
}

impl std::fmt::Display for Param {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_parameter_sets_its_own_field_and_names_round_trip() {
        for p in Param::ALL {
            assert_eq!(p.name().parse::<Param>(), Ok(p));
            // alpha belongs to the paper variant, every other filter parameter to both
            // or to the guided one.
            let variant = if p == Param::Alpha {
                Variant::Paper
            } else {
                Variant::Guided(Guided::for_sigma(0.5))
            };
            let (mut noise, mut filter) = (
                NoiseModel::gaussian(0.5),
                FilterConfig {
                    variant,
                    ..FilterConfig::default()
                },
            );
            p.apply(3.0, &mut noise, &mut filter).unwrap();
            let g = match filter.variant {
                Variant::Guided(g) if variant != Variant::Paper => g,
                Variant::Paper if variant == Variant::Paper => Guided::for_sigma(0.5),
                _ => panic!("{p}: the variant changed"),
            };
            let set = [
                noise.sigma,
                noise.miss_prob,
                noise.flip_prob,
                filter.particles as f32,
                filter.alpha,
                filter.beta,
                filter.mutation.step,
                filter.mutation.attribute,
                filter.mutation.redraw,
                g.scale * 2.0 * noise.sigma * noise.sigma,
                g.copy_weight,
                g.propose,
                g.propose_early as f32,
                g.propose_burst as f32,
                g.rebuild,
                g.misfit.unwrap_or(0.0),
                g.dither.unwrap_or(0.0),
            ];
            // Exactly the parameter's own field became 3.
            let threes: Vec<usize> = (0..set.len()).filter(|&k| set[k] == 3.0).collect();
            assert_eq!(
                threes,
                vec![Param::ALL.iter().position(|&q| q == p).unwrap()],
                "{p}"
            );
        }
    }

    #[test]
    fn the_guided_parameters_are_the_ones_the_paper_variant_refuses() {
        for p in Param::ALL {
            let (mut noise, mut paper) = (NoiseModel::gaussian(0.5), FilterConfig::default());
            let refused =
                p.apply(1.0, &mut noise, &mut paper) == Err(ParamError::NotGuided(p.name()));
            assert_eq!(p.is_guided(), refused, "{p}");
        }
    }

    #[test]
    fn sigma_rescales_the_guided_likelihood_and_bad_values_are_refused() {
        let mut noise = NoiseModel::gaussian(0.5);
        let mut filter = FilterConfig {
            variant: Variant::Guided(Guided::for_sigma(0.5)),
            ..FilterConfig::default()
        };
        Param::Sigma.apply(1.0, &mut noise, &mut filter).unwrap();
        assert_eq!(filter.variant, Variant::Guided(Guided::for_sigma(1.0)));
        // A tempering set before sigma keeps its ratio to the default: 0.5 at sigma 1 is
        // twice the default 0.25, so after sigma 2 twice its 0.5: 1 / (2 * 2^2).
        Param::Tempering
            .apply(0.5, &mut noise, &mut filter)
            .unwrap();
        Param::CopyWeight
            .apply(0.1, &mut noise, &mut filter)
            .unwrap();
        Param::Sigma.apply(2.0, &mut noise, &mut filter).unwrap();
        let Variant::Guided(g) = filter.variant else {
            panic!("not guided")
        };
        assert!((g.scale - 0.125).abs() < 1e-7, "{}", g.scale);
        assert_eq!(g.copy_weight, 0.1);
        // The dither's width followed sigma to 2's default, 7; one set stays, even
        // one equal to the default of the sigma it was set at (1 at sigma 0.5).
        assert_eq!(g.dither_width(), 7.0);
        Param::Sigma.apply(0.5, &mut noise, &mut filter).unwrap();
        Param::Dither.apply(1.0, &mut noise, &mut filter).unwrap();
        Param::Sigma.apply(1.0, &mut noise, &mut filter).unwrap();
        let Variant::Guided(g) = filter.variant else {
            panic!("not guided")
        };
        assert_eq!((g.dither_width(), g.sigma), (1.0, 1.0));
        Param::ProposeEarly
            .apply(4.0, &mut noise, &mut filter)
            .unwrap();
        assert_eq!(
            Param::ProposeEarly.apply(1.5, &mut noise, &mut filter),
            Err(ParamError::ProposeEarly(1.5))
        );
        let Variant::Guided(g) = filter.variant else {
            panic!("not guided")
        };
        assert_eq!(
            (g.propose_early, g.propose_share(3), g.propose_share(4)),
            (4, 1.0, g.propose)
        );
        // The paper's filter has no guided parameters, the guided one no alpha.
        let mut paper = FilterConfig::default();
        assert_eq!(
            Param::Propose.apply(0.5, &mut noise, &mut paper),
            Err(ParamError::NotGuided("propose"))
        );
        assert_eq!(
            Param::Alpha.apply(0.5, &mut noise, &mut filter),
            Err(ParamError::NotPaper)
        );
        assert_eq!(
            Param::Particles.apply(2.5, &mut noise, &mut filter),
            Err(ParamError::Particles(2.5))
        );
        assert!(
            Param::Alpha
                .apply(f64::NAN, &mut noise, &mut filter)
                .is_err()
        );
        assert!("temperature".parse::<Param>().is_err());
    }
}
