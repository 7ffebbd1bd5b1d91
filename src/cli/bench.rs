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
    /// The filter measured: the paper's, or the guided variant (its likelihood scaled
    /// to --sigma).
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
            filter_variant: a.variant.variant(a.sigma),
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
    let opt =
        |v: Option<f64>, scale: f64| v.map_or("-".to_string(), |x| format!("{:.2}", x / scale));
    println!(
        "{}: {} filters x {} particles, {} filter, beta {}, {} ({} bank updates timed)",
        report.env,
        report.filters,
        report.particles,
        report.filter_variant,
        report.beta,
        report.isa,
        report.bank_updates_timed
    );
    println!();
    let rate = |r: Option<f64>| {
        r.map_or("-".to_string(), |x| {
            format!("{:.2} M particle-updates/s", x / 1e6)
        })
    };
    let spread = |s: &benchmark::Spread| {
        format!(
            "{:.0} / {:.0} / {:.0} / {:.0} us",
            s.p10, s.p50, s.p90, s.max
        )
    };
    let t = report.threads;
    let threads = |n: usize| format!("{n} thread{}", if n == 1 { "" } else { "s" });
    // The side-by-side banks: one per thread, at most one per filter.
    let banks = t.min(report.filters);
    let mut rows = vec![
        (
            format!("SIMD bank, {}", threads(t)),
            rate(Some(report.updates_per_s)),
        ),
        ("SIMD bank, 1 thread".into(), rate(report.updates_per_s_1t)),
        (
            "scalar reference, 1 thread".into(),
            rate(report.scalar_updates_per_s_1t),
        ),
        (
            "SIMD / scalar (1 thread)".into(),
            opt(report.ratio_simd_vs_scalar, 1.0),
        ),
        (
            format!("{} / 1 thread", threads(t)),
            opt(report.ratio_2t_vs_1t, 1.0),
        ),
        (
            format!(
                "{banks} one-thread bank{} side by side (the machine's {banks}-thread rate)",
                if banks == 1 { "" } else { "s" }
            ),
            rate(report.side_by_side_updates_per_s),
        ),
        (
            "bank / side by side".into(),
            opt(report.ratio_bank_vs_side_by_side, 1.0),
        ),
        (
            "particle storage".into(),
            format!(
                "{} bytes/particle (+{} scratch: {} per particle of one filter, per thread)",
                report.bytes_per_particle,
                report.scratch_bytes_per_particle,
                report.scratch_bytes_per_thread_per_particle
            ),
        ),
        (
            "allocations per bank update".into(),
            format!("{:.2}", report.allocations_per_update),
        ),
        (
            "refilled copies identical to their source".into(),
            report
                .identical_copy_share
                .map_or("-".into(), |x| format!("{:.1}%", 100.0 * x)),
        ),
        (
            format!("bank update time, {} (p10 / p50 / p90 / max)", threads(t)),
            spread(&report.update_us),
        ),
    ];
    if let Some(one) = &report.update_us_1t {
        rows.push((
            "bank update time, 1 thread (p10 / p50 / p90 / max)".into(),
            spread(one),
        ));
    }
    let us = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.1} us"));
    let share = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{:.1}%", 100.0 * x));
    if report.filter_us.is_some() {
        rows.extend([
            (
                format!("{} / 1 thread, median updates", threads(t)),
                opt(report.ratio_2t_vs_1t_median_update, 1.0),
            ),
            (
                format!(
                    "one filter update: bank, {} / 1 thread / side by side",
                    threads(t)
                ),
                format!(
                    "{} / {} / {}",
                    us(report.filter_us),
                    us(report.filter_us_1t),
                    us(report.filter_us_side_by_side)
                ),
            ),
            (
                format!("the bank's own cost per update, {}", threads(t)),
                us(report.overhead_us),
            ),
            (
                format!(
                    "time beyond the median update, {} (caller last) / 1 thread",
                    threads(t)
                ),
                format!(
                    "{} ({}) / {}",
                    share(report.slow_update_share),
                    share(report.slow_update_share_caller_last),
                    share(report.slow_update_share_1t)
                ),
            ),
        ]);
    }
    println!("| figure | value |");
    println!("|---|---|");
    for (figure, value) in rows {
        println!("| {figure} | {value} |");
    }
    if let Some(profile) = &report.profile {
        print_profile(profile, report.threads);
    }
    ExitCode::SUCCESS
}

/// The `--profile` tables: time by phase, then the hardware counters or why not.
fn print_profile(profile: &benchmark::Profile, threads: usize) {
    println!();
    println!(
        "Phases of the {threads}-thread bank's filter updates ({} timed):",
        profile.filter_updates
    );
    println!();
    println!("| phase | share of time | us per filter update | ns per particle |");
    println!("|---|---|---|---|");
    for p in &profile.phases {
        println!(
            "| {} | {:.1}% | {:.2} | {:.2} |",
            p.name,
            100.0 * p.share,
            p.us_per_filter_update,
            p.ns_per_particle
        );
    }
    println!();
    match (&profile.hardware, &profile.hardware_unavailable) {
        (Some(h), _) => println!(
            "Hardware counters, one-thread bank, per particle-update: {:.1} instructions, \
             {:.1} cycles (IPC {:.2}), {:.3} cache misses",
            h.instructions, h.cycles, h.ipc, h.cache_misses
        ),
        (None, Some(why)) => println!("No hardware counters: {why}."),
        (None, None) => {}
    }
    println!(
        "Instructions per phase: scripts/phase_instructions.py (callgrind; each phase is a \
         function of its own)."
    );
}
