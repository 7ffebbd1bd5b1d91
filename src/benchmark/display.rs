//! The `pfmarl bench` report as Markdown tables (`impl Display for BenchReport`).

use super::{BenchReport, Profile, Spread};
use std::fmt;

impl fmt::Display for BenchReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let opt =
            |v: Option<f64>, scale: f64| v.map_or("-".to_string(), |x| format!("{:.2}", x / scale));
        writeln!(
            f,
            "{}: {} filters x {} particles, {} filter, beta {}, {} ({} bank updates timed)",
            self.env,
            self.filters,
            self.particles,
            self.filter_variant,
            self.beta,
            self.isa,
            self.bank_updates_timed
        )?;
        writeln!(f)?;
        let rate = |r: Option<f64>| {
            r.map_or("-".to_string(), |x| {
                format!("{:.2} M particle-updates/s", x / 1e6)
            })
        };
        let spread = |s: &Spread| {
            format!(
                "{:.0} / {:.0} / {:.0} / {:.0} us",
                s.p10, s.p50, s.p90, s.max
            )
        };
        let t = self.threads;
        let threads = |n: usize| format!("{n} thread{}", if n == 1 { "" } else { "s" });
        // The side-by-side banks: one per thread, at most one per filter.
        let banks = t.min(self.filters);
        let mut rows = vec![
            (
                format!("SIMD bank, {}", threads(t)),
                rate(Some(self.updates_per_s)),
            ),
            ("SIMD bank, 1 thread".into(), rate(self.updates_per_s_1t)),
            (
                "scalar reference, 1 thread".into(),
                rate(self.scalar_updates_per_s_1t),
            ),
            (
                "SIMD / scalar (1 thread)".into(),
                opt(self.ratio_simd_vs_scalar, 1.0),
            ),
            (
                format!("{} / 1 thread", threads(t)),
                opt(self.ratio_2t_vs_1t, 1.0),
            ),
            (
                format!(
                    "{banks} one-thread bank{} side by side (the machine's {banks}-thread rate)",
                    if banks == 1 { "" } else { "s" }
                ),
                rate(self.side_by_side_updates_per_s),
            ),
            (
                "bank / side by side".into(),
                opt(self.ratio_bank_vs_side_by_side, 1.0),
            ),
            (
                "particle storage".into(),
                format!(
                    "{} bytes/particle (+{} scratch: {} per particle of one filter, per thread)",
                    self.bytes_per_particle,
                    self.scratch_bytes_per_particle,
                    self.scratch_bytes_per_thread_per_particle
                ),
            ),
            (
                "allocations per bank update".into(),
                format!("{:.2}", self.allocations_per_update),
            ),
            (
                "refilled copies identical to their source".into(),
                self.identical_copy_share
                    .map_or("-".into(), |x| format!("{:.1}%", 100.0 * x)),
            ),
            (
                format!("bank update time, {} (p10 / p50 / p90 / max)", threads(t)),
                spread(&self.update_us),
            ),
        ];
        if let Some(one) = &self.update_us_1t {
            rows.push((
                "bank update time, 1 thread (p10 / p50 / p90 / max)".into(),
                spread(one),
            ));
        }
        let us = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.1} us"));
        let share = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{:.1}%", 100.0 * x));
        if self.filter_us.is_some() {
            rows.extend([
                (
                    format!("{} / 1 thread, median updates", threads(t)),
                    opt(self.ratio_2t_vs_1t_median_update, 1.0),
                ),
                (
                    format!(
                        "one filter update: bank, {} / 1 thread / side by side",
                        threads(t)
                    ),
                    format!(
                        "{} / {} / {}",
                        us(self.filter_us),
                        us(self.filter_us_1t),
                        us(self.filter_us_side_by_side)
                    ),
                ),
                (
                    format!("the bank's own cost per update, {}", threads(t)),
                    us(self.overhead_us),
                ),
                (
                    format!(
                        "time beyond the median update, {} (caller last) / 1 thread",
                        threads(t)
                    ),
                    format!(
                        "{} ({}) / {}",
                        share(self.slow_update_share),
                        share(self.slow_update_share_caller_last),
                        share(self.slow_update_share_1t)
                    ),
                ),
            ]);
        }
        writeln!(f, "| figure | value |")?;
        writeln!(f, "|---|---|")?;
        for (figure, value) in rows {
            writeln!(f, "| {figure} | {value} |")?;
        }
        if let Some(profile) = &self.profile {
            write_profile(f, profile, self.threads)?;
        }
        Ok(())
    }
}

/// The `--profile` tables: time by phase, then the hardware counters or why not.
fn write_profile(f: &mut fmt::Formatter<'_>, profile: &Profile, threads: usize) -> fmt::Result {
    writeln!(f)?;
    writeln!(
        f,
        "Phases of the {threads}-thread bank's filter updates ({} timed):",
        profile.filter_updates
    )?;
    writeln!(f)?;
    writeln!(
        f,
        "| phase | share of time | us per filter update | ns per particle |"
    )?;
    writeln!(f, "|---|---|---|---|")?;
    for p in &profile.phases {
        writeln!(
            f,
            "| {} | {:.1}% | {:.2} | {:.2} |",
            p.name,
            100.0 * p.share,
            p.us_per_filter_update,
            p.ns_per_particle
        )?;
    }
    writeln!(f)?;
    match (&profile.hardware, &profile.hardware_unavailable) {
        (Some(h), _) => writeln!(
            f,
            "Hardware counters, one-thread bank, per particle-update: {:.1} instructions, \
             {:.1} cycles (IPC {:.2}), {:.3} cache misses",
            h.instructions, h.cycles, h.ipc, h.cache_misses
        )?,
        (None, Some(why)) => writeln!(f, "No hardware counters: {why}.")?,
        (None, None) => {}
    }
    writeln!(
        f,
        "Instructions per phase: scripts/phase_instructions.py (callgrind; each phase is a \
         function of its own)."
    )?;
    Ok(())
}
