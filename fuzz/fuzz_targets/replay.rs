//! A reference file of any bytes (plain or gzip JSON Lines): replay either reports or
//! refuses it with the file and line, never panics or hangs.
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let _ = pfmarl::reference::replay_bytes(Path::new("fuzz.jsonl"), data.to_vec());
});
