//! SIMD primitives `wide` does not provide: an AVX2 gather, with the indices clamped
//! so that no lane can ever read outside its table, byte and 64-bit gathers, a split of
//! 64-bit words into halves, a two-register
//! narrowing, and a four-register interleave.

use wide::{f32x8, i8x32, i16x16, i32x8, u32x8};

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

/// [`gather_words`] for a table whose length is a power of two: the indices are masked
/// into it (one vector op, where the clamp takes two), so a bad index can never read
/// out of bounds; debug builds panic on one. For indices in range, the same reads.
///
/// # Panics
/// If `tab`'s length is not a power of two that fits an `i32`.
#[inline]
pub fn gather_words_pow2(tab: &[u32], idx: i32x8) -> u32x8 {
    debug_assert!(
        idx.to_array()
            .iter()
            .all(|&k| k >= 0 && (k as usize) < tab.len()),
        "table index out of range"
    );
    assert!(tab.len().is_power_of_two() && tab.len() <= i32::MAX as usize);
    let idx = idx & i32x8::splat(tab.len() as i32 - 1);
    // SAFETY: every lane's index is in 0..tab.len() (masked above by len - 1, len a
    // power of two), so each 4-byte read at byte 4 * idx[l] of `tab` is inside `tab`.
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

/// The bytes at `table[idx[l]]` for the 8 lanes, in lane order: one 32-bit gather and
/// one byte shuffle, where a lane loop loads each byte on its own.
///
/// # Safety
/// Every lane must satisfy `0 <= idx[l]` and `idx[l] + 4 <= table.len()`: the gather
/// reads the four bytes from each index on.
#[inline(always)]
pub unsafe fn gather_bytes(table: &[u8], idx: i32x8) -> [u8; 8] {
    // SAFETY: the caller's guarantee, passed on.
    low_bytes(unsafe { gather_four_bytes(table, idx) })
}

/// The four bytes from each `table[idx[l]]` on, as the 8 lanes' words.
///
/// # Safety
/// As [`gather_bytes`].
#[inline(always)]
unsafe fn gather_four_bytes(table: &[u8], idx: i32x8) -> i32x8 {
    debug_assert!(
        idx.to_array()
            .iter()
            .all(|&k| k >= 0 && k as usize + 4 <= table.len()),
        "byte gather index out of range"
    );
    // SAFETY: the caller guarantees that each 4-byte read at byte idx[l] is in `table`.
    unsafe { gather32::<1, _>(table, idx) }
}

/// The bytes `table[idx[l]]` for the 8 lanes, widened to 32 bits: one AVX2 gather of the
/// four bytes from each index, masked to the first.
///
/// # Safety
/// As [`gather_bytes`]: every lane must satisfy `0 <= idx[l]` and `idx[l] + 4 <=
/// table.len()`.
#[inline(always)]
pub unsafe fn gather_byte_lanes(table: &[u8], idx: i32x8) -> i32x8 {
    // SAFETY: the caller's guarantee, passed on.
    unsafe { gather_four_bytes(table, idx) & i32x8::splat(0xFF) }
}

/// `table[idx[l]]` for 4 lanes of 64-bit words: one AVX2 gather, where a lane loop
/// loads each word on its own.
///
/// # Safety
/// Every lane must satisfy `0 <= idx[l] < table.len()`.
#[inline(always)]
pub unsafe fn gather_u64x4(table: &[u64], idx: [i32; 4]) -> [u64; 4] {
    debug_assert!(
        idx.iter().all(|&k| k >= 0 && (k as usize) < table.len()),
        "word gather index out of range"
    );
    #[cfg(all(target_arch = "x86_64", target_feature = "avx2"))]
    {
        use std::arch::x86_64::{__m128i, __m256i, _mm256_i32gather_epi64};
        let idx: __m128i = bytemuck::cast(idx);
        // SAFETY: AVX2 is enabled at compile time (the cfg above); the caller guarantees
        // that each 8-byte read at word idx[l] is inside `table`.
        let v: __m256i = unsafe { _mm256_i32gather_epi64::<8>(table.as_ptr().cast::<i64>(), idx) };
        bytemuck::cast(v)
    }
    #[cfg(not(all(target_arch = "x86_64", target_feature = "avx2")))]
    {
        idx.map(|k| table[k as usize])
    }
}

/// Eight 64-bit words split into their low and high 32-bit halves, each in lane order:
/// two shuffles and two lane permutes, where a lane loop spends a shift and two
/// stores on every word.
#[inline(always)]
pub fn split_halves(words: [u64; 8]) -> ([u32; 8], [u32; 8]) {
    #[cfg(all(target_arch = "x86_64", target_feature = "avx2"))]
    {
        use std::arch::x86_64::{
            __m256, _mm256_castpd_ps, _mm256_castps_pd, _mm256_permute4x64_pd, _mm256_shuffle_ps,
        };
        let [a, b]: [__m256; 2] = bytemuck::cast(words);
        // SAFETY: AVX2 is enabled at compile time (the cfg above), and the intrinsics
        // only compute on registers. Within each 128-bit half the shuffles take the
        // even (low) or odd (high) 32-bit parts of a's two words then b's two; the
        // permutes put the 64-bit pairs in order (a0 a1 b0 b1 | a2 a3 b2 b3 ->
        // a0 a1 a2 a3 b0 b1 b2 b3). `__m256` is 32 bytes, as `[u32; 8]`.
        unsafe {
            let lo = _mm256_shuffle_ps::<0b10_00_10_00>(a, b);
            let hi = _mm256_shuffle_ps::<0b11_01_11_01>(a, b);
            let order = |v: __m256| {
                _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(v)))
            };
            (bytemuck::cast(order(lo)), bytemuck::cast(order(hi)))
        }
    }
    #[cfg(not(all(target_arch = "x86_64", target_feature = "avx2")))]
    {
        (words.map(|w| w as u32), words.map(|w| (w >> 32) as u32))
    }
}

/// The low byte of each 32-bit lane, in lane order.
#[inline(always)]
pub fn low_bytes(v: i32x8) -> [u8; 8] {
    #[cfg(all(target_arch = "x86_64", target_feature = "avx2"))]
    {
        use std::arch::x86_64::{
            __m256i, _mm_cvtsi128_si64, _mm256_castsi256_si128, _mm256_permutevar8x32_epi32,
            _mm256_set_epi8, _mm256_setr_epi32, _mm256_shuffle_epi8,
        };
        let v: __m256i = bytemuck::cast(v);
        // SAFETY: AVX2 is enabled at compile time (the cfg above), and the intrinsics
        // only compute on registers. The shuffle packs each 128-bit half's four low
        // bytes into that half's first 32 bits (the rest zeroed), the permute puts the
        // two 32-bit groups side by side, and the low 64 bits are the eight bytes.
        let packed = unsafe {
            let pick = _mm256_set_epi8(
                -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, 12, 8, 4, 0, //
                -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, 12, 8, 4, 0,
            );
            let halves = _mm256_shuffle_epi8(v, pick);
            let joined =
                _mm256_permutevar8x32_epi32(halves, _mm256_setr_epi32(0, 4, 0, 0, 0, 0, 0, 0));
            _mm_cvtsi128_si64(_mm256_castsi256_si128(joined))
        };
        packed.to_le_bytes()
    }
    #[cfg(not(all(target_arch = "x86_64", target_feature = "avx2")))]
    {
        v.to_array().map(|w| w as u8)
    }
}

/// Two vectors of 16 `i16` lanes narrowed to one of 32 `i8` lanes, `lo`'s first, each
/// value saturated to -128..=127 (callers pass values that fit). On AVX2 one pack and
/// one lane permute; `wide`'s per-half truncation costs about three times that.
#[inline(always)]
pub fn narrow_pair(lo: i16x16, hi: i16x16) -> i8x32 {
    #[cfg(all(target_arch = "x86_64", target_feature = "avx2"))]
    {
        use std::arch::x86_64::{__m256i, _mm256_packs_epi16, _mm256_permute4x64_epi64};
        let (a, b): (__m256i, __m256i) = (bytemuck::cast(lo), bytemuck::cast(hi));
        // SAFETY: AVX2 is enabled at compile time (the cfg above), and both intrinsics
        // only compute on registers. The pack interleaves the 128-bit halves (lo's
        // first 8, hi's first 8, lo's last 8, hi's last 8); the permute restores order.
        // `__m256i` and `i8x32` are both 32 bytes.
        unsafe {
            bytemuck::cast::<__m256i, i8x32>(_mm256_permute4x64_epi64::<0b11_01_10_00>(
                _mm256_packs_epi16(a, b),
            ))
        }
    }
    #[cfg(not(all(target_arch = "x86_64", target_feature = "avx2")))]
    {
        let (a, b) = (lo.to_array(), hi.to_array());
        let sat = |v: i16| v.clamp(-128, 127) as i8;
        let halves = [
            wide::i8x16::from(std::array::from_fn::<i8, 16, _>(|k| sat(a[k]))),
            wide::i8x16::from(std::array::from_fn::<i8, 16, _>(|k| sat(b[k]))),
        ];
        bytemuck::cast(halves)
    }
}

/// Four vectors interleaved lane by lane: `out[4 w + g] = v[g][w]` (a 4 x 8 transpose).
/// On AVX one unpack, shuffle and 128-bit permute stage each, 12 operations, where
/// 32 lane stores and reloads did it before.
#[inline(always)]
pub fn interleave4(v: [f32x8; 4]) -> [f32; 32] {
    #[cfg(all(target_arch = "x86_64", target_feature = "avx"))]
    {
        use std::arch::x86_64::{
            __m256, _mm256_permute2f128_ps, _mm256_shuffle_ps, _mm256_unpackhi_ps,
            _mm256_unpacklo_ps,
        };
        let [a, b, c, d]: [__m256; 4] = v.map(bytemuck::cast::<f32x8, __m256>);
        // SAFETY: AVX is enabled at compile time (the cfg above), and the intrinsics
        // only compute on registers. Within each 128-bit half: the unpacks pair v0
        // with v1 and v2 with v3, the shuffles join the pairs into the 4-lane groups
        // of words w (low half) and w + 4 (high half); the permutes put the halves
        // in order. `__m256` and `f32x8` are both 32 bytes.
        let out: [__m256; 4] = unsafe {
            let (ab_lo, ab_hi) = (_mm256_unpacklo_ps(a, b), _mm256_unpackhi_ps(a, b));
            let (cd_lo, cd_hi) = (_mm256_unpacklo_ps(c, d), _mm256_unpackhi_ps(c, d));
            let w0 = _mm256_shuffle_ps::<0b01_00_01_00>(ab_lo, cd_lo); // words 0, 4
            let w1 = _mm256_shuffle_ps::<0b11_10_11_10>(ab_lo, cd_lo); // words 1, 5
            let w2 = _mm256_shuffle_ps::<0b01_00_01_00>(ab_hi, cd_hi); // words 2, 6
            let w3 = _mm256_shuffle_ps::<0b11_10_11_10>(ab_hi, cd_hi); // words 3, 7
            [
                _mm256_permute2f128_ps::<0x20>(w0, w1),
                _mm256_permute2f128_ps::<0x20>(w2, w3),
                _mm256_permute2f128_ps::<0x31>(w0, w1),
                _mm256_permute2f128_ps::<0x31>(w2, w3),
            ]
        };
        bytemuck::cast(out)
    }
    #[cfg(not(all(target_arch = "x86_64", target_feature = "avx")))]
    {
        let v = v.map(|x| x.to_array());
        std::array::from_fn(|k| v[k % 4][k / 4])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DEBUG: bool = cfg!(debug_assertions);

    #[test]
    fn interleave4_transposes_four_vectors() {
        let v: [f32x8; 4] = std::array::from_fn(|g| {
            f32x8::from(std::array::from_fn::<f32, 8, _>(|w| (10 * g + w) as f32))
        });
        let got = interleave4(v);
        let want: [f32; 32] = std::array::from_fn(|k| (10 * (k % 4) + k / 4) as f32);
        assert_eq!(got, want);
    }

    #[test]
    fn narrowing_a_pair_keeps_lane_order_and_saturates() {
        let lo = i16x16::from(std::array::from_fn::<i16, 16, _>(|k| k as i16 - 3));
        let hi = i16x16::from(std::array::from_fn::<i16, 16, _>(|k| 100 + 2 * k as i16));
        let got = narrow_pair(lo, hi).to_array();
        let want: [i8; 32] = std::array::from_fn(|k| {
            if k < 16 {
                k as i8 - 3
            } else {
                (100 + 2 * (k as i16 - 16)).min(127) as i8
            }
        });
        assert_eq!(got, want);
        let extremes = narrow_pair(i16x16::splat(-1000), i16x16::splat(-1)).to_array();
        assert_eq!(&extremes[..16], &[-128; 16]);
        assert_eq!(&extremes[16..], &[-1; 16]);
    }

    #[test]
    fn words_split_into_their_halves_in_lane_order() {
        let words: [u64; 8] =
            std::array::from_fn(|k| (0x1000 + k as u64) << 32 | (0x20 + k as u64));
        let (lo, hi) = split_halves(words);
        assert_eq!(lo, std::array::from_fn(|k| 0x20 + k as u32));
        assert_eq!(hi, std::array::from_fn(|k| 0x1000 + k as u32));
    }

    #[test]
    fn byte_gathers_read_each_indexed_byte_up_to_the_tables_end() {
        let table: Vec<u8> = (0..40).map(|v| 200 - 3 * v as u8).collect();
        let idx = [0, 36, 5, 5, 17, 1, 30, 9];
        // SAFETY: every index is at most 36 = 40 - 4.
        let got = unsafe { gather_bytes(&table, i32x8::from(idx)) };
        assert_eq!(got, idx.map(|k| table[k as usize]));
        let v = i32x8::from([0x1ff, -1, 0x7f, 0x100, 0x12345678, 3, 0x80, 0xfe]);
        assert_eq!(low_bytes(v), [0xff, 0xff, 0x7f, 0, 0x78, 3, 0x80, 0xfe]);
        let words: Vec<u64> = (0..9).map(|v| u64::MAX / 7 * v).collect();
        // SAFETY: every index is at most 36 = 40 - 4.
        let widened = unsafe { gather_byte_lanes(&table, i32x8::from(idx)) };
        let expect: Vec<i32> = idx.iter().map(|&k| i32::from(table[k as usize])).collect();
        assert_eq!(widened.to_array().to_vec(), expect);
        // SAFETY: every index is below 9.
        let got = unsafe { gather_u64x4(&words, [8, 0, 3, 3]) };
        assert_eq!(got, [words[8], words[0], words[3], words[3]]);
    }

    #[test]
    fn masked_word_gathers_read_the_indexed_entries_and_wrap_inside_the_table() {
        let words: Vec<u32> = (0..16).map(|v| 0xFFFF_FFF0 - v * 3).collect();
        let idx = [0, 15, 3, 3, 7, 11, 2, 14];
        let got = gather_words_pow2(&words, i32x8::from(idx)).to_array();
        assert_eq!(got, idx.map(|k: i32| words[k as usize]));
        // Out of range: a panic in debug builds, else the index modulo the length.
        for (bad, wrapped) in [(16, 0), (-1, 15), (37, 5)] {
            let mut lanes = idx;
            lanes[7] = bad;
            let r = std::panic::catch_unwind(|| gather_words_pow2(&words, i32x8::from(lanes)));
            match (r, DEBUG) {
                (Err(_), true) => {}
                (Ok(v), false) => assert_eq!(v.to_array()[7], words[wrapped], "{bad}"),
                (r, _) => panic!("{bad}: {:?} with debug assertions {DEBUG}", r.is_ok()),
            }
        }
        // A length that is not a power of two is refused.
        let r = std::panic::catch_unwind(|| gather_words_pow2(&words[..12], i32x8::splat(0)));
        assert!(r.is_err());
    }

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
