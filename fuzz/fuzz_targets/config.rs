//! A `--config FILE.toml` of any bytes laid over a command's options: the options, or
//! an error naming the file (and the key or line), never a panic.
//!
//! The reader is the binary's `cli/config.rs`, compiled in as it is; the command is a
//! stand-in with every kind of option the real ones have (floats, counts, seeds,
//! strings, comma lists, paths, value enums, flags), one of them given on the command
//! line (a flag the file must not override).
#![no_main]

#[allow(dead_code)]
#[path = "../../src/cli/config.rs"]
mod config;

use clap::{CommandFactory, FromArgMatches, Parser, ValueEnum};
use libfuzzer_sys::fuzz_target;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Clone, Copy, ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
enum Variant {
    Paper,
    Guided,
}

#[derive(Parser, Serialize, Deserialize)]
struct Opts {
    #[arg(long, default_value_t = 0.5, allow_negative_numbers = true)]
    noise_sigma: f32,
    #[arg(long, default_value_t = 16)]
    envs: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value = "oracle")]
    condition: String,
    #[arg(long, default_value = "oracle,noisy", value_delimiter = ',')]
    conditions: Vec<String>,
    #[arg(long, value_enum, default_value_t = Variant::Paper)]
    variant: Variant,
    #[arg(long)]
    out: Option<PathBuf>,
    #[arg(long)]
    quiet: bool,
}

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let matches = Opts::command().get_matches_from(["fuzz", "--seed", "3"]);
    let Ok(opts) = Opts::from_arg_matches(&matches) else {
        return;
    };
    if let Ok(laid) = config::layered_text(&opts, &matches, text, Path::new("f.toml"), "fuzz") {
        assert_eq!(
            laid.seed, 3,
            "the file overrode a flag given on the command line"
        );
    }
});
