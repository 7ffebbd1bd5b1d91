//! What the agents act on, and which estimate the filtered condition hands them.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// What the agents act on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Condition {
    /// The clean observation.
    Oracle,
    /// The noisy observation of the noise model.
    Noisy,
    /// `h_j(estimate)`: the exact observation of the filter's estimate.
    Filtered,
    /// The noisy observation rounded and clipped to the valid range.
    Rounded,
}

impl Condition {
    /// The three conditions of the paper, then the rounding baseline.
    pub const ALL: [Condition; 4] = [
        Condition::Oracle,
        Condition::Noisy,
        Condition::Filtered,
        Condition::Rounded,
    ];

    /// Its name in tables and `results.json`.
    pub fn name(self) -> &'static str {
        match self {
            Condition::Oracle => "oracle",
            Condition::Noisy => "noisy",
            Condition::Filtered => "filtered",
            Condition::Rounded => "rounded",
        }
    }
}

impl fmt::Display for Condition {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Which estimate the filtered condition hands to the policy.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum EstimateKind {
    /// The highest-weight particle (the paper's).
    Map,
    /// The weighted mode (identical particles pooled).
    Mode,
    /// Each agent's view of largest pooled weight among the heaviest particles
    /// ([`crate::runner::pooled_views`]); the state it reports is the MAP's.
    Views,
}

/// Where the agents' valid-action masks come from.
///
/// MARL frameworks hand agents the env's true mask (`avail_actions`) whatever they
/// observe, so only the observation carries the noise: that is `Env`, the default.
/// `Observed` derives each agent's mask from the observation it acts on under its
/// condition (clean, noisy, rounded, or the estimate's), so a study can charge the
/// noise to the mask too. RWARE has no invalid actions: both give all-true masks.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum MaskSource {
    /// The env's valid actions, from the true state.
    #[default]
    Env,
    /// The valid actions the agent's own observation shows.
    Observed,
}

impl MaskSource {
    /// Its name on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            MaskSource::Env => "env",
            MaskSource::Observed => "observed",
        }
    }
}

impl fmt::Display for MaskSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for MaskSource {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "env" => Ok(MaskSource::Env),
            "observed" => Ok(MaskSource::Observed),
            _ => Err(format!("unknown mask '{s}': expected env or observed")),
        }
    }
}

impl EstimateKind {
    /// Every estimate, in the order the CLI lists them.
    pub const ALL: [EstimateKind; 3] = [EstimateKind::Map, EstimateKind::Mode, EstimateKind::Views];

    /// The name the CLI and Python take (`--estimate`, `estimate=`).
    pub fn name(self) -> &'static str {
        match self {
            EstimateKind::Map => "map",
            EstimateKind::Mode => "mode",
            EstimateKind::Views => "views",
        }
    }
}

impl fmt::Display for EstimateKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for EstimateKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let lower = s.to_ascii_lowercase();
        EstimateKind::ALL
            .into_iter()
            .find(|e| e.name() == lower)
            .ok_or_else(|| format!("unknown estimate '{s}': expected map, mode or views"))
    }
}

impl FromStr for Condition {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let lower = s.to_ascii_lowercase();
        Condition::ALL
            .into_iter()
            .find(|c| c.name() == lower)
            .ok_or_else(|| {
                format!("unknown condition '{s}': expected oracle, noisy, filtered or rounded")
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn estimate_names_parse_back_and_match_the_written_files() {
        for e in EstimateKind::ALL {
            assert_eq!(e.name().parse::<EstimateKind>(), Ok(e));
            assert_eq!(e.to_string().to_uppercase().parse::<EstimateKind>(), Ok(e));
            // results.json writes the estimate by serde's name, which must be the same.
            assert_eq!(serde_json::to_string(&e).unwrap(), format!("\"{e}\""));
        }
        assert!("best".parse::<EstimateKind>().is_err());
    }
}
