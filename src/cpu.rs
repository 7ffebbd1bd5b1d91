//! The instruction-set check: `wide` picks its SIMD width when pfmarl is compiled
//! (`.cargo/config.toml` sets x86-64-v3), so a binary run on a CPU without those
//! instructions would die of SIGILL in the first kernel. The CLI and the Python
//! module call [`missing_features`] first and refuse to start, saying why.

/// The x86 features this build was compiled to use (those `wide` and the compiler
/// may emit), in the names `/proc/cpuinfo` and `is_x86_feature_detected!` use.
pub fn compiled_features() -> Vec<&'static str> {
    let mut out = Vec::new();
    macro_rules! each {
        ($($f:tt),*) => {$(
            if cfg!(target_feature = $f) {
                out.push($f);
            }
        )*};
    }
    each!(
        "sse3", "ssse3", "sse4.1", "sse4.2", "popcnt", "avx", "avx2", "fma", "bmi1", "bmi2",
        "lzcnt", "movbe", "f16c", "avx512f"
    );
    out
}

/// The compiled-in features this CPU lacks (empty when the build can run here).
pub fn missing_features() -> Vec<&'static str> {
    #[cfg(any(target_arch = "x86_64", target_arch = "x86"))]
    {
        let mut missing = Vec::new();
        macro_rules! each {
            ($($f:tt),*) => {$(
                if cfg!(target_feature = $f) && !std::arch::is_x86_feature_detected!($f) {
                    missing.push($f);
                }
            )*};
        }
        each!(
            "sse3", "ssse3", "sse4.1", "sse4.2", "popcnt", "avx", "avx2", "fma", "bmi1", "bmi2",
            "lzcnt", "movbe", "f16c", "avx512f"
        );
        missing
    }
    #[cfg(not(any(target_arch = "x86_64", target_arch = "x86")))]
    {
        Vec::new()
    }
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
