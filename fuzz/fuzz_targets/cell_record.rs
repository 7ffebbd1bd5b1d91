//! A `cell.json` of any bytes: parsed and checked as `pfmarl aggregate` reads it, or
//! refused, never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(record) = pfmarl::rl::cell::parse_record(text, Path::new("cell.json")) {
        let _ = serde_json::to_string(&record.result);
    }
});
