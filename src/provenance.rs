//! What every result file says about how it was made: the file format's version, the
//! pfmarl version and git commit, the instruction set the build uses, and the full
//! config of the run, beside the results.
//!
//! A figure is only as good as the record of what produced it: `results.json`,
//! `sweep.json`, `train.json` and `experiment.json` all start with these fields, so a
//! file found months later still says which code, machine features and parameters
//! made it.

use serde::Serialize;

/// The version of the result files' layout; it grows when a field changes meaning or
/// goes away (new fields do not change it).
pub const SCHEMA_VERSION: u32 = 1;

/// The build: version, commit and instruction set.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct Build {
    /// The crate version (`CARGO_PKG_VERSION`).
    pub pfmarl_version: &'static str,
    /// The git commit checked out when the build ran (None outside a git checkout).
    pub git_commit: Option<&'static str>,
    /// The x86 features the build was compiled to use (its SIMD level).
    pub isa: Vec<&'static str>,
}

impl Build {
    /// This binary's build.
    pub fn this() -> Self {
        Self {
            pfmarl_version: env!("CARGO_PKG_VERSION"),
            git_commit: option_env!("PFMARL_GIT_COMMIT"),
            isa: crate::cpu::compiled_features(),
        }
    }
}

/// A result file: the schema version, the build, the config, then the result's own
/// fields (flattened into the same object when the result is one).
#[derive(Debug, Serialize)]
pub struct ResultFile<'a, C: Serialize, R: Serialize> {
    /// [`SCHEMA_VERSION`].
    pub schema_version: u32,
    /// Which code made it.
    pub build: Build,
    /// The run's full config.
    pub config: &'a C,
    /// The results.
    #[serde(flatten)]
    pub result: &'a R,
}

impl<'a, C: Serialize, R: Serialize> ResultFile<'a, C, R> {
    /// The file of `result`, made by this build from `config`.
    pub fn new(config: &'a C, result: &'a R) -> Self {
        Self {
            schema_version: SCHEMA_VERSION,
            build: Build::this(),
            config,
            result,
        }
    }

    /// Pretty JSON, floats written so that they read back bit for bit.
    pub fn to_json(&self) -> serde_json::Result<String> {
        serde_json::to_string_pretty(self)
    }
}

/// Reads a float that a result file may hold as `null`: JSON has no NaN, and
/// serde_json writes NaN (a curve point without finished episodes) as `null`.
pub fn null_as_nan<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(<Option<f64> as serde::Deserialize>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// The first top-level field in which two configs' serde forms differ: its name and
/// both values as JSON (`(absent)` where one lacks it). How a refusal names what
/// differs between a saved run or plan and the one asked for.
pub fn first_difference<T: Serialize>(a: &T, b: &T) -> Option<(String, String, String)> {
    let (va, vb) = (serde_json::to_value(a).ok()?, serde_json::to_value(b).ok()?);
    let (oa, ob) = (va.as_object()?, vb.as_object()?);
    oa.keys()
        .chain(ob.keys())
        .find(|k| oa.get(*k) != ob.get(*k))
        .map(|k| {
            let show = |v: Option<&serde_json::Value>| {
                v.map_or_else(|| "(absent)".to_string(), |v| v.to_string())
            };
            (k.clone(), show(oa.get(k)), show(ob.get(k)))
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Serialize)]
    struct Run {
        sigma: f32,
    }

    #[derive(Serialize)]
    struct Report {
        mean: f64,
        returns: Vec<f64>,
    }

    #[test]
    fn a_file_holds_the_schema_the_build_the_config_and_the_results() {
        let report = Report {
            mean: 0.1 + 0.2,
            returns: vec![1.0, 0.5],
        };
        let json = ResultFile::new(&Run { sigma: 0.5 }, &report)
            .to_json()
            .unwrap();
        let v: serde_json::Value = serde_json::from_str(&json).unwrap();
        assert_eq!(v["schema_version"], SCHEMA_VERSION);
        assert_eq!(v["build"]["pfmarl_version"], env!("CARGO_PKG_VERSION"));
        assert_eq!(v["config"]["sigma"], 0.5);
        // The result's fields sit at the top level, floats exactly.
        assert_eq!(v["mean"].as_f64(), Some(0.1 + 0.2));
        assert_eq!(v["returns"][1], 0.5);
        // This crate is built from its checkout in development and CI: a 40-hex commit.
        if let Some(commit) = v["build"]["git_commit"].as_str() {
            assert!(commit.len() == 40 && commit.chars().all(|c| c.is_ascii_hexdigit()));
        }
        assert_eq!(
            v["build"]["isa"].as_array().map(Vec::len),
            Some(crate::cpu::compiled_features().len())
        );
    }
}
