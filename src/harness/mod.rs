//! The experiment harness: agents acting on the clean observation (oracle), the
//! noisy one, the filter's estimate (`h_j(estimate)`), or the rounded noisy one, on
//! the same env seeds, with returns, confidence intervals and estimation quality.

mod eval;
mod eval_rware;
pub mod plots;
mod report;
pub mod stats;

pub use crate::testbed::round_and_clip;
pub use eval::{
    Condition, ConditionResult, EstimateKind, EstimationStats, EvalConfig, EvalError, EvalReport,
    MaskSource, run,
};
pub use eval_rware::decode as decode_rware_observation;

/// The report as a Markdown table, one row per condition.
pub fn markdown_table(report: &EvalReport) -> String {
    let mut out = String::new();
    if crate::testbed::family_of(&report.env) == Ok(crate::testbed::Family::Rware) {
        out.push_str("| condition | mean return | 95% CI | deliveries | length | state exact | agents exact | shelves+queue exact | pos. error | obs exact |\n");
    } else {
        out.push_str("| condition | mean return | 95% CI | foods | length | state exact | agents exact | food exact | pos. error | obs exact |\n");
    }
    out.push_str("|---|---|---|---|---|---|---|---|---|---|\n");
    for c in Condition::ALL {
        let Some(r) = report.conditions.get(c.name()) else {
            continue;
        };
        let pct = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{:.1}%", 100.0 * x));
        let est = r.estimation.as_ref();
        out.push_str(&format!(
            "| {} | {:.3} | [{:.3}, {:.3}] | {:.2} | {:.1} | {} | {} | {} | {} | {} |\n",
            c.name(),
            r.mean_return,
            r.ci95[0],
            r.ci95[1],
            r.mean_foods,
            r.mean_length,
            pct(est.and_then(|e| e.state_exact_rate)),
            pct(est.and_then(|e| e.agent_position_exact_rate)),
            pct(est.and_then(|e| e.food_exact_rate)),
            est.and_then(|e| e.mean_position_error)
                .map_or("-".to_string(), |x| format!("{x:.2}")),
            pct(est.map(|e| e.observation_exact_rate)),
        ));
    }
    out
}
