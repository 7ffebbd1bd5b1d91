//! `pfmarl bench`: particle-updates per second of a filter bank, and `--profile`.

use super::fail;
use crate::allocations;
use clap::Args;
use pfmarl::benchmark::{self, BenchConfig};
use std::process::ExitCode;

/// The options of `pfmarl bench`.
#[derive(Args)]
pub(crate) struct BenchArgs {
    /// An LBF id (`Foraging-...`) or an RWARE id (`rware-...`); `pfmarl envs` lists them.
    #[arg(long, default_value = "Foraging-2s-8x8-2p-2f-v3")]
    env: String,
    /// Filters in the bank.
    #[arg(long, default_value_t = 64)]
    filters: usize,
    /// Particles per filter.
    #[arg(long, default_value_t = 4096)]
    particles: usize,
    /// Fraction of particles kept each update, in (0, 1]; 1 turns the refill
    /// off (the kernels, weights and selection alone). Default: the filter's.
    #[arg(long, default_value_t = pfmarl::filter::FilterConfig::default().beta)]
    beta: f32,
    /// Threads of the main variant.
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Observation noise sigma.
    #[arg(long, default_value_t = 0.5)]
    sigma: f32,
    /// Run exactly N bank updates of the main variant only (fixed work, to time the process from outside).
    #[arg(long)]
    updates: Option<usize>,
    /// Alternation rounds.
    #[arg(long, default_value_t = 5)]
    rounds: usize,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
    /// Also show where a filter update's time goes, phase by phase (motion and
    /// logits, blend, selection, compaction, refill), from in-process timers, and the
    /// hardware counters (instructions, cycles, cache misses per particle-update)
    /// of the one-thread bank where the machine gives them.
    #[arg(long)]
    profile: bool,
    /// The filter measured: the paper's (the reference workload's), or the guided
    /// variant (its likelihood scaled to --sigma).
    #[arg(long, value_enum, default_value_t = super::VariantArg::Paper)]
    variant: super::VariantArg,
    /// The refill's chance to move an entity of a copy one cell (mutation: step).
    #[arg(long, default_value_t = pfmarl::filter::MutationRates::default().step)]
    step_rate: f32,
    /// The chance to change an attribute of a copy (mutation: attribute).
    #[arg(long, default_value_t = pfmarl::filter::MutationRates::default().attribute)]
    attribute_rate: f32,
    /// The chance to redraw an unseen entity of a copy (mutation: redraw).
    #[arg(long, default_value_t = pfmarl::filter::MutationRates::default().redraw)]
    redraw_rate: f32,
}

impl From<&BenchArgs> for BenchConfig {
    fn from(a: &BenchArgs) -> Self {
        BenchConfig {
            env: a.env.clone(),
            filters: a.filters,
            particles: a.particles,
            beta: a.beta,
            threads: a.threads,
            sigma: a.sigma,
            updates: a.updates,
            rounds: a.rounds,
            seed: 0,
            profile: a.profile,
            filter_variant: a
                .variant
                .variant(&pfmarl::filter::NoiseModel::gaussian(a.sigma)),
            mutation: pfmarl::filter::MutationRates {
                step: a.step_rate,
                attribute: a.attribute_rate,
                redraw: a.redraw_rate,
            },
        }
    }
}

impl BenchArgs {
    /// Runs the bench and prints its report.
    pub(crate) fn run(&self) -> ExitCode {
        bench(&BenchConfig::from(self), self.json)
    }
}

fn bench(cfg: &BenchConfig, json: bool) -> ExitCode {
    let report = match benchmark::run(cfg, &allocations) {
        Ok(r) => r,
        Err(e) => return fail(e),
    };
    if json {
        println!("{}", serde_json::to_string(&report).unwrap_or_default());
        return ExitCode::SUCCESS;
    }
    print!("{report}");
    ExitCode::SUCCESS
}
