//! A `plan.json` of any bytes: parsed, validated, expanded into its cells and each
//! cell's training config, or refused, never a panic or an endless loop.
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(plan) = pfmarl::rl::experiment::parse_plan(text, Path::new("plan.json")) else {
        return;
    };
    // Validation bounds the cell count; keep a fuzz iteration short all the same.
    for cell in plan.cells().iter().take(10_000) {
        let _ = plan.train_config(cell, 1);
        let _ = plan.cell(&cell.id);
    }
});
