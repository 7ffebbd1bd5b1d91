//! `--config FILE.toml`: a command's options read from a file, with the flags given
//! on the command line taking precedence.
//!
//! A key is an option's long name (`noise-sigma` or `noise_sigma`), its value what the
//! flag takes: a number, a string, or for list options an array or a comma list
//! (`conditions = ["oracle", "filtered"]` or `conditions = "oracle,filtered"`). The
//! file is laid over the options' serde form, so the same parsing and checks apply to
//! it as to the flags, and an unknown key or a value of the wrong type names the file
//! and the key.

use clap::ArgMatches;
use clap::parser::ValueSource;
use serde::Serialize;
use serde::de::DeserializeOwned;
use serde_json::{Map, Value};
use std::path::{Path, PathBuf};

/// Why a config file cannot be used.
#[derive(Debug, thiserror::Error)]
pub(crate) enum ConfigError {
    /// The file cannot be read.
    #[error("cannot read the config file {}: {source}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// The system's error.
        source: std::io::Error,
    },
    /// The file is not TOML.
    #[error("{} is not a valid TOML file: {message}", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// The parser's message, with the line and column.
        message: String,
    },
    /// A key that is not an option of the command.
    #[error("{}: '{key}' is not an option of `pfmarl {command}`; its options: {known}", path.display())]
    UnknownKey {
        /// The file.
        path: PathBuf,
        /// The key.
        key: String,
        /// The command.
        command: &'static str,
        /// The options there are.
        known: String,
    },
    /// A value the option does not take.
    #[error("{}: bad value for '{key}': {message}", path.display())]
    BadValue {
        /// The file.
        path: PathBuf,
        /// The key.
        key: String,
        /// What was wrong.
        message: String,
    },
}

/// `args` with the options of the TOML file at `path` laid over every option the
/// command line did not give (`matches` says which it gave).
pub(crate) fn layered<A: Serialize + DeserializeOwned>(
    args: &A,
    matches: &ArgMatches,
    path: &Path,
    command: &'static str,
) -> Result<A, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    layered_text(args, matches, &text, path, command)
}

/// [`layered`] over the TOML `text` of the file at `path` (named in errors).
pub(crate) fn layered_text<A: Serialize + DeserializeOwned>(
    args: &A,
    matches: &ArgMatches,
    text: &str,
    path: &Path,
    command: &'static str,
) -> Result<A, ConfigError> {
    let table: toml::Table = text
        .parse()
        .map_err(|e: toml::de::Error| ConfigError::Parse {
            path: path.to_path_buf(),
            message: e.to_string().trim_end().to_string(),
        })?;
    let bad = |key: &str, message: String| ConfigError::BadValue {
        path: path.to_path_buf(),
        key: key.to_string(),
        message,
    };
    let Ok(Value::Object(base)) = serde_json::to_value(args) else {
        return Err(bad("", "the options have no serde form".into()));
    };
    let mut fields = base.clone();
    let mut given = Vec::new();
    for (key, value) in table {
        let id = key.replace('-', "_");
        let Some(current) = fields.get(&id) else {
            let mut known: Vec<String> = base.keys().map(|k| k.replace('_', "-")).collect();
            known.sort_unstable();
            return Err(ConfigError::UnknownKey {
                path: path.to_path_buf(),
                key,
                command,
                known: known.join(", "),
            });
        };
        if matches.value_source(&id) == Some(ValueSource::CommandLine) {
            continue;
        }
        let value = serde_json::to_value(&value).map_err(|e| bad(&key, e.to_string()))?;
        // A list option also takes the comma list its flag takes.
        let value = match (current, value) {
            (Value::Array(_), Value::String(s)) => {
                Value::Array(s.split(',').map(|v| Value::String(v.into())).collect())
            }
            (_, v) => v,
        };
        fields.insert(id.clone(), value.clone());
        given.push((key, id, value));
    }
    serde_json::from_value(Value::Object(fields)).map_err(|e| {
        // Name the key: the first one that fails on its own.
        let culprit = given.iter().find_map(|(key, id, value)| {
            let mut one: Map<String, Value> = base.clone();
            one.insert(id.clone(), value.clone());
            serde_json::from_value::<A>(Value::Object(one))
                .err()
                .map(|e| bad(key, format!("{value}: {e}")))
        });
        culprit.unwrap_or_else(|| bad("", e.to_string()))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::{CommandFactory, FromArgMatches, Parser};
    use serde::Deserialize;

    #[derive(Parser, Serialize, Deserialize, Debug, PartialEq)]
    struct Opts {
        #[arg(long, default_value_t = 1.5)]
        sigma: f32,
        #[arg(long, default_value_t = 10)]
        episodes: usize,
        #[arg(long, default_value = "a,b", value_delimiter = ',')]
        names: Vec<String>,
        #[arg(long)]
        out: Option<PathBuf>,
    }

    fn parse(argv: &[&str], file: &str) -> Result<Opts, ConfigError> {
        let matches = Opts::command().get_matches_from(argv);
        let opts = Opts::from_arg_matches(&matches).unwrap();
        let dir = std::env::temp_dir().join(format!("pfmarl-config-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        // One file per call: the tests run in parallel.
        static CALLS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let k = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let path = dir.join(format!("{k}.toml"));
        std::fs::write(&path, file).unwrap();
        layered(&opts, &matches, &path, "test")
    }

    #[test]
    fn the_file_fills_what_the_flags_leave_and_flags_win() {
        let got = parse(
            &["t", "--episodes", "3"],
            "episodes = 7\nsigma = 2\nnames = \"x,y\"\nout = \"d\"",
        )
        .unwrap();
        assert_eq!(
            got,
            Opts {
                sigma: 2.0,
                episodes: 3,
                names: vec!["x".into(), "y".into()],
                out: Some("d".into()),
            }
        );
        let got = parse(&["t"], "names = [\"p\"]").unwrap();
        assert_eq!(got.names, ["p"]);
        assert_eq!(got.episodes, 10);
    }

    #[test]
    fn unknown_keys_bad_values_and_bad_files_name_the_file_and_the_key() {
        let e = parse(&["t"], "epsiodes = 3").unwrap_err().to_string();
        assert!(
            e.contains("'epsiodes'") && e.contains("episodes, names, out, sigma"),
            "{e}"
        );
        let e = parse(&["t"], "episodes = -3").unwrap_err().to_string();
        assert!(e.contains("bad value for 'episodes'"), "{e}");
        let e = parse(&["t"], "episodes = ").unwrap_err().to_string();
        assert!(
            e.contains("not a valid TOML file") && e.contains("line 1"),
            "{e}"
        );
        let missing = layered(
            &Opts::parse_from(["t"]),
            &Opts::command().get_matches_from(["t"]),
            Path::new("/nonexistent/pfmarl.toml"),
            "test",
        );
        assert!(matches!(missing, Err(ConfigError::Read { .. })));
    }
}
