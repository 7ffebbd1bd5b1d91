//! SIMD primitives `wide` does not provide: an AVX2 gather, with the indices clamped
//! so that no lane can ever read outside its table.

use wide::{i32x8, u32x8};

/// `tab[idx[l]]` for the 8 lanes, of 32-bit words. Indices are clamped into `tab`
/// (two vector ops), so a bad index can never read out of bounds; debug builds
/// panic on one. Callers' indices are in range by construction, and their
/// lane-by-lane tests against scalar paths would see a clamped read as a wrong result.
#[inline]
pub fn gather_words(tab: &[u32], idx: i32x8) -> u32x8 {
    debug_assert!(
        idx.to_array()
            .iter()
            .all(|&k| k >= 0 && (k as usize) < tab.len()),
        "table index out of range"
    );
    assert!(!tab.is_empty() && tab.len() <= i32::MAX as usize);
    let idx = idx
        .max(i32x8::splat(0))
        .min(i32x8::splat(tab.len() as i32 - 1));
    // SAFETY: every lane's index is in 0..tab.len() (clamped above, tab not empty), so
    // each 4-byte read at byte 4 * idx[l] of `tab` is inside `tab`.
    let v = unsafe { gather32::<4, _>(tab, idx) };
    bytemuck::cast::<i32x8, u32x8>(v)
}

/// Eight 32-bit reads at byte `SCALE * idx[l]` of `table` (unaligned is fine).
///
/// # Safety
/// Every one of the eight 4-byte reads must lie inside `table`.
#[inline(always)]
unsafe fn gather32<const SCALE: i32, T: bytemuck::Pod>(table: &[T], idx: i32x8) -> i32x8 {
    #[cfg(all(target_arch = "x86_64", target_feature = "avx2"))]
    {
        use std::arch::x86_64::{__m256i, _mm256_i32gather_epi32};
        let base = table.as_ptr().cast::<i32>();
        let idx: __m256i = bytemuck::cast(idx);
        // SAFETY: AVX2 is enabled at compile time (the cfg above); the caller
        // guarantees that every read is inside the table. `__m256i` and `i32x8`
        // are both 32 bytes.
        unsafe { bytemuck::cast::<__m256i, i32x8>(_mm256_i32gather_epi32::<SCALE>(base, idx)) }
    }
    #[cfg(not(all(target_arch = "x86_64", target_feature = "avx2")))]
    {
        let bytes: &[u8] = bytemuck::cast_slice(table);
        i32x8::from(idx.to_array().map(|k| {
            let at = k as usize * SCALE as usize;
            i32::from_le_bytes([bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]])
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DEBUG: bool = cfg!(debug_assertions);

    #[test]
    fn word_gathers_read_the_indexed_entries_and_never_outside_the_table() {
        let words: Vec<u32> = (0..20).map(|v| 0xFFFF_FFF0 - v * 3).collect();
        let got = gather_words(&words, i32x8::from([0, 19, 3, 3, 7, 11, 2, 18])).to_array();
        let want = [0, 19, 3, 3, 7, 11, 2, 18].map(|k: u32| 0xFFFF_FFF0 - k * 3);
        assert_eq!(got, want);
        for (bad, last) in [
            ([0, 1, 2, 3, 4, 5, 6, 20], words[19]),
            ([0, 0, 0, 0, 0, 0, 0, -1], words[0]),
        ] {
            let r = std::panic::catch_unwind(|| gather_words(&words, i32x8::from(bad)));
            match (r, DEBUG) {
                (Err(_), true) => {}
                (Ok(v), false) => assert_eq!(v.to_array()[7], last, "{bad:?}"),
                (r, _) => panic!("{bad:?}: {:?} with debug assertions {DEBUG}", r.is_ok()),
            }
        }
    }
}
