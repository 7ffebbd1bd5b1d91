//! The instruction-set check: `wide` picks its SIMD width when pfmarl is compiled
//! (`.cargo/config.toml` sets x86-64-v3), so a binary run on a CPU without those
//! instructions would die of SIGILL in the first kernel. The CLI and the Python
//! module call [`missing_features`] first and refuse to start, saying why.

/// Every feature the check knows: (its name, compiled in, present on this CPU).
fn features() -> [(&'static str, bool, bool); 14] {
    macro_rules! row {
        ($f:tt) => {
            ($f, cfg!(target_feature = $f), {
                #[cfg(any(target_arch = "x86_64", target_arch = "x86"))]
                let present = std::arch::is_x86_feature_detected!($f);
                #[cfg(not(any(target_arch = "x86_64", target_arch = "x86")))]
                let present = true;
                present
            })
        };
    }
    [
        row!("sse3"),
        row!("ssse3"),
        row!("sse4.1"),
        row!("sse4.2"),
        row!("popcnt"),
        row!("avx"),
        row!("avx2"),
        row!("fma"),
        row!("bmi1"),
        row!("bmi2"),
        row!("lzcnt"),
        row!("movbe"),
        row!("f16c"),
        row!("avx512f"),
    ]
}

/// The x86 features this build was compiled to use (those `wide` and the compiler
/// may emit), in the names `/proc/cpuinfo` and `is_x86_feature_detected!` use.
pub fn compiled_features() -> Vec<&'static str> {
    features()
        .into_iter()
        .filter_map(|(name, compiled, _)| compiled.then_some(name))
        .collect()
}

/// The compiled-in features this CPU lacks (empty when the build can run here).
pub fn missing_features() -> Vec<&'static str> {
    features()
        .into_iter()
        .filter_map(|(name, compiled, present)| (compiled && !present).then_some(name))
        .collect()
}

/// The refusal message for a CPU that lacks `missing`.
pub fn refusal(missing: &[&str]) -> String {
    format!(
        "this pfmarl build uses CPU instructions this machine lacks ({}); rebuild it for this \
         CPU with RUSTFLAGS=\"-C target-cpu=native\" (or change target-cpu in .cargo/config.toml)",
        missing.join(", ")
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_build_can_run_on_the_machine_that_built_it() {
        // The tests run where they were built, so nothing compiled in is missing,
        // and the reference build (x86-64-v3) has AVX2 and FMA.
        assert!(missing_features().is_empty(), "{:?}", missing_features());
        if cfg!(target_feature = "avx2") {
            assert!(compiled_features().contains(&"avx2"));
        }
        assert!(refusal(&["avx2", "fma"]).contains("(avx2, fma)"));
    }
}
