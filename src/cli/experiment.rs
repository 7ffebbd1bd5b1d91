//! `pfmarl experiment`: the paper's comparison, trained and evaluated in one command.

use super::fail;
use clap::Args;
use pfmarl::rl::experiment::{Arm, ExperimentConfig, ExperimentError};
use std::path::PathBuf;
use std::process::ExitCode;

/// The options of `pfmarl experiment`.
#[derive(Args, serde::Serialize, serde::Deserialize)]
pub(crate) struct ExperimentArgs {
    /// Env ids, LBF or RWARE (the paper's three by default).
    #[arg(
        long,
        default_value = "Foraging-2s-8x8-2p-2f-v3,Foraging-2s-10x10-3p-3f-v3,rware-tiny-2ag-v2",
        value_delimiter = ','
    )]
    envs: Vec<String>,
    /// Conditions: oracle, noisy, filtered (the MAP particle's observation),
    /// filtered-mean[:K] (the weighted mean observation of the K heaviest
    /// particles, K = 32 by default) and rounded.
    #[arg(
        long,
        default_value = "oracle,noisy,filtered,rounded",
        value_delimiter = ','
    )]
    conditions: Vec<String>,
    /// Seeds per env and condition.
    #[arg(long, default_value_t = 3)]
    seeds: u64,
    /// Env steps per run on LBF ids.
    #[arg(long, default_value_t = 300_000)]
    steps: u64,
    /// Env steps per run on RWARE ids (sparse rewards: PPO needs about 2M to learn
    /// tiny-2ag from exact observations).
    #[arg(long, default_value_t = 3_000_000)]
    rware_steps: u64,
    /// Observation noise sigma.
    #[arg(long, default_value_t = 0.5, allow_negative_numbers = true)]
    noise_sigma: f32,
    /// Envs per run.
    #[arg(long, default_value_t = 16)]
    envs_per_run: usize,
    /// Particles per filter.
    #[arg(long, default_value_t = 1024)]
    particles: usize,
    /// The filter of the filtered condition: the paper's, or the guided variant (its
    /// likelihood scaled to --noise-sigma).
    #[arg(long, value_enum, default_value_t = super::VariantArg::Paper)]
    variant: super::VariantArg,
    /// Held episodes per final evaluation.
    #[arg(long, default_value_t = 200)]
    eval_episodes: usize,
    /// Threads of the filter bank.
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Output folder (required: here or as `out` in --config).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Options from a TOML file (keys are the long option names, e.g.
    /// `noise-sigma = 1.0`, `out = "runs/a"`); flags given here override it.
    #[arg(long, value_name = "FILE.toml")]
    #[serde(skip)]
    pub(crate) config: Option<PathBuf>,
}

impl TryFrom<&ExperimentArgs> for ExperimentConfig {
    type Error = ExperimentError;

    fn try_from(a: &ExperimentArgs) -> Result<Self, ExperimentError> {
        let conditions = a
            .conditions
            .iter()
            .map(|name| name.parse::<Arm>())
            .collect::<Result<Vec<_>, _>>()?;
        Ok(ExperimentConfig {
            envs: a.envs.clone(),
            conditions,
            seeds: a.seeds,
            steps: a.steps,
            rware_steps: a.rware_steps,
            sigma: a.noise_sigma,
            envs_per_run: a.envs_per_run,
            threads: a.threads,
            particles: a.particles,
            variant: a.variant.variant(a.noise_sigma),
            eval_episodes: a.eval_episodes,
            out: a.out.clone().unwrap_or_default(),
        })
    }
}

impl ExperimentArgs {
    /// Runs every training run and evaluation, with a progress bar, and writes the files.
    pub(crate) fn run(&self) -> ExitCode {
        if self.out.is_none() {
            return fail("--out is required (or `out` in the --config file)");
        }
        let cfg = match ExperimentConfig::try_from(self) {
            Ok(cfg) => cfg,
            Err(e) => return fail(&e),
        };
        let runs = (cfg.envs.len() * cfg.conditions.len()) as u64 * cfg.seeds;
        let bar = indicatif::ProgressBar::new(runs);
        bar.set_style(
            indicatif::ProgressStyle::with_template("experiment {bar:30} run {pos}/{len} {msg}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        let start = std::time::Instant::now();
        let result = pfmarl::rl::experiment::run(&cfg, &|msg| {
            bar.set_message(msg.to_string());
            bar.inc(1);
        });
        bar.finish_and_clear();
        match result {
            Ok(md) => {
                print!("{md}");
                println!(
                    "({:.0} s; wrote {}/experiment.{{md,json}} and curves_<env>.{{png,svg}})",
                    start.elapsed().as_secs_f64(),
                    cfg.out.display()
                );
                ExitCode::SUCCESS
            }
            Err(e) => fail(&e),
        }
    }
}
