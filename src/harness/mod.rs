//! The experiment harness: agents acting on the clean observation (oracle), the
//! noisy one, the filter's estimate (`h_j(estimate)`), or the rounded noisy one, on
//! the same env seeds, with returns, confidence intervals and estimation quality.

mod eval;
mod eval_rware;
pub mod plots;
mod quality;
mod report;
pub mod stats;

pub use crate::testbed::round_and_clip;
pub use eval::{
    Condition, ConditionResult, EstimateKind, EstimationStats, EvalConfig, EvalError, EvalReport,
    MaskSource, check, run,
};
pub use eval_rware::decode as decode_rware_observation;

/// The report as a Markdown table, one row per condition (its `Display`).
pub fn markdown_table(report: &EvalReport) -> String {
    report.to_string()
}
