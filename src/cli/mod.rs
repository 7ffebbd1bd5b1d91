//! The commands of the `pfmarl` binary, one file each: an `Args` struct (the flags,
//! with their help), its conversion into the library's config, and the printing of
//! the report. The library does the work.

pub(crate) mod bench;
pub(crate) mod config;
pub(crate) mod envs;
pub(crate) mod eval;
pub(crate) mod experiment;
pub(crate) mod replay;
pub(crate) mod train;

use clap::ValueEnum;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::process::ExitCode;

/// `--variant`: which particle filter runs (docs/filter.md, Variants).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub(crate) enum VariantArg {
    /// The paper's Algorithm 1, exactly (Eq. 2 logits, Eq. 3 blend, copies at the minimum weight).
    Paper,
    /// Tempered likelihood weights accumulated over updates, copies resampled by weight and
    /// moved toward the observation (alpha is not used). The default of every command
    /// but `bench`: its estimates are exact far more often (docs/filter.md, Variants).
    #[default]
    Guided,
}

impl VariantArg {
    /// The filter variant, set for readings with `noise` (the guided likelihood scaled
    /// to its sigma).
    pub(crate) fn variant(self, noise: &pfmarl::filter::NoiseModel) -> pfmarl::filter::Variant {
        match self {
            VariantArg::Paper => pfmarl::filter::Variant::Paper,
            VariantArg::Guided => {
                pfmarl::filter::Variant::Guided(pfmarl::filter::Guided::for_noise(noise))
            }
        }
    }
}

/// `--mask`: where the heuristics' valid-action masks come from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub(crate) enum MaskArg {
    /// The env's true valid actions, whatever the agents observe (the MARL convention).
    #[default]
    Env,
    /// The valid actions each agent's own observation shows under its condition (food
    /// and edges as seen; an edge the view cannot show counts as open).
    Observed,
}

impl From<MaskArg> for pfmarl::runner::MaskSource {
    fn from(m: MaskArg) -> Self {
        match m {
            MaskArg::Env => pfmarl::runner::MaskSource::Env,
            MaskArg::Observed => pfmarl::runner::MaskSource::Observed,
        }
    }
}

/// A command line the library's configs cannot be made from.
#[derive(Debug, thiserror::Error)]
pub(crate) enum CliError {
    /// A flag's value its parser refused (the parser's message names the flag's values).
    #[error("{0}")]
    Flag(String),
    /// A condition that is not oracle, noisy, filtered or rounded.
    #[error("unknown condition '{0}': expected oracle, noisy, filtered or rounded")]
    Condition(String),
    /// `--alpha` with the guided filter, which has no weight memory to set.
    #[error(
        "--alpha is the paper filter's weight memory; the guided filter (the default) has none: add --variant paper"
    )]
    AlphaWithGuided,
    /// An output folder that cannot be created or written.
    #[error("cannot write to --out {}: {source}", dir.display())]
    OutDir {
        /// The folder.
        dir: PathBuf,
        /// The operating system's error.
        source: std::io::Error,
    },
}

/// Prints `error: message` and returns the exit status of a refused run (2).
pub(crate) fn fail(message: impl std::fmt::Display) -> ExitCode {
    eprintln!("error: {message}");
    ExitCode::from(2)
}
