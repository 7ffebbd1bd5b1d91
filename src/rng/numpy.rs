//! A bit-exact emulation of numpy 2.x's default generator:
//! `Generator(PCG64(SeedSequence(seed)))`, as gymnasium's `reset(seed=...)` builds it.
//!
//! Only the calls the reference envs make are provided: `integers` (Lemire's
//! rejection, unit ranges consume nothing), `permutation`, and the raw 32/64-bit
//! draws with PCG64's half-word buffer (lbforaging's `reset`, `spawn_food`, `spawn_players`). Every draw path is checked
//! against values printed by numpy itself (see the tests below).

/// numpy's `SeedSequence` entropy pool (pool size 4, 32-bit words).
///
/// Only integer entropy with no spawn key is supported, which is what
/// `reset(seed=int)` uses.
#[derive(Clone, Debug)]
pub struct SeedSequence {
    pool: [u32; POOL_SIZE],
}

const POOL_SIZE: usize = 4;
const INIT_A: u32 = 0x43b0_d7e5;
const MULT_A: u32 = 0x931e_8875;
const INIT_B: u32 = 0x8b51_f9dd;
const MULT_B: u32 = 0x58f3_8ded;
const MIX_MULT_L: u32 = 0xca01_f9dd;
const MIX_MULT_R: u32 = 0x4973_f715;
const XSHIFT: u32 = 16;

impl SeedSequence {
    /// The pool numpy builds for `SeedSequence(seed)`.
    pub fn new(seed: u64) -> Self {
        // numpy splits an int into 32-bit words, least significant first; 0 is [0].
        let low = seed as u32;
        let high = (seed >> 32) as u32;
        let words: &[u32] = if high == 0 { &[low] } else { &[low, high] };
        let mut hash_const = INIT_A;
        let mut hashmix = |value: u32| {
            let mut v = value ^ hash_const;
            hash_const = hash_const.wrapping_mul(MULT_A);
            v = v.wrapping_mul(hash_const);
            v ^ (v >> XSHIFT)
        };
        let mix = |x: u32, y: u32| {
            let r = MIX_MULT_L
                .wrapping_mul(x)
                .wrapping_sub(MIX_MULT_R.wrapping_mul(y));
            r ^ (r >> XSHIFT)
        };
        let mut pool = [0u32; POOL_SIZE];
        for (i, slot) in pool.iter_mut().enumerate() {
            *slot = hashmix(words.get(i).copied().unwrap_or(0));
        }
        for src in 0..POOL_SIZE {
            for dst in 0..POOL_SIZE {
                if src != dst {
                    let h = hashmix(pool[src]);
                    pool[dst] = mix(pool[dst], h);
                }
            }
        }
        // numpy mixes entropy words beyond the pool size in here; a u64 seed has at most 2.
        Self { pool }
    }

    /// `generate_state(N, np.uint64)`: N 64-bit words, each two little-endian u32s.
    pub fn generate_state_u64<const N: usize>(&self) -> [u64; N] {
        let mut hash_const = INIT_B;
        let mut out = [0u64; N];
        for (i, word) in out.iter_mut().enumerate() {
            let mut halves = [0u32; 2];
            for (k, half) in halves.iter_mut().enumerate() {
                let mut v = self.pool[(2 * i + k) % POOL_SIZE] ^ hash_const;
                hash_const = hash_const.wrapping_mul(MULT_B);
                v = v.wrapping_mul(hash_const);
                *half = v ^ (v >> XSHIFT);
            }
            *word = u64::from(halves[0]) | (u64::from(halves[1]) << 32);
        }
        out
    }
}

/// numpy's PCG64 (128-bit LCG, XSL-RR output) with its 32-bit half-word buffer.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Pcg64 {
    state: u128,
    inc: u128,
    /// numpy's `has_uint32`: a buffered high half is waiting for the next `next_u32`.
    has_uint32: bool,
    /// numpy's `uinteger`: the last buffered half. numpy never clears it, and the
    /// RWARE reference files record the stale value, so it is kept as numpy keeps it.
    uinteger: u32,
}

/// The complete numpy PCG64 bit-generator state, as `bit_generator.state` shows it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Pcg64State {
    /// The 128-bit LCG state.
    pub state: u128,
    /// The 128-bit increment (always odd).
    pub inc: u128,
    /// Whether a buffered 32-bit half is waiting.
    pub has_uint32: bool,
    /// The buffered half (stale when `has_uint32` is false).
    pub uinteger: u32,
}

const PCG_MULT: u128 = 0x2360_ED05_1FC6_5DA4_4385_DF64_9FCC_F645;

impl Pcg64 {
    /// `PCG64(SeedSequence(seed))`.
    pub fn from_seed(seed: u64) -> Self {
        let [s0, s1, i0, i1] = SeedSequence::new(seed).generate_state_u64::<4>();
        let initstate = (u128::from(s0) << 64) | u128::from(s1);
        let initseq = (u128::from(i0) << 64) | u128::from(i1);
        let mut rng = Self {
            state: 0,
            inc: (initseq << 1) | 1,
            has_uint32: false,
            uinteger: 0,
        };
        rng.step();
        rng.state = rng.state.wrapping_add(initstate);
        rng.step();
        rng
    }

    /// The full state, numpy's `bit_generator.state` in typed form.
    pub fn state(&self) -> Pcg64State {
        Pcg64State {
            state: self.state,
            inc: self.inc,
            has_uint32: self.has_uint32,
            uinteger: self.uinteger,
        }
    }

    /// Restores a state saved by [`Pcg64::state`] or read from a reference file.
    pub fn from_state(s: Pcg64State) -> Self {
        Self {
            state: s.state,
            inc: s.inc,
            has_uint32: s.has_uint32,
            uinteger: s.uinteger,
        }
    }

    fn step(&mut self) {
        self.state = self.state.wrapping_mul(PCG_MULT).wrapping_add(self.inc);
    }

    /// One 64-bit output: step, then XSL-RR of the new state.
    pub fn next_u64(&mut self) -> u64 {
        self.step();
        let xored = ((self.state >> 64) as u64) ^ (self.state as u64);
        xored.rotate_right((self.state >> 122) as u32)
    }

    /// numpy's `next_uint32`: the low half of a fresh 64-bit draw, then its high half.
    pub fn next_u32(&mut self) -> u32 {
        if self.has_uint32 {
            self.has_uint32 = false;
            return self.uinteger;
        }
        let word = self.next_u64();
        self.has_uint32 = true;
        self.uinteger = (word >> 32) as u32;
        word as u32
    }
}

/// `numpy.random.Generator` over PCG64, restricted to the calls the envs use.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct NumpyGenerator {
    bits: Pcg64,
}

impl NumpyGenerator {
    /// `np.random.default_rng(seed)` / gymnasium's `np_random` after `reset(seed=seed)`.
    pub fn from_seed(seed: u64) -> Self {
        Self {
            bits: Pcg64::from_seed(seed),
        }
    }

    /// A generator continuing from a saved bit-generator state.
    pub fn from_state(state: Pcg64State) -> Self {
        Self {
            bits: Pcg64::from_state(state),
        }
    }

    /// The bit-generator state (numpy's `bit_generator.state`).
    pub fn state(&self) -> Pcg64State {
        self.bits.state()
    }

    /// The bit generator, for raw draws.
    pub fn bit_generator(&mut self) -> &mut Pcg64 {
        &mut self.bits
    }

    /// `integers(low, high)` for int64 output (`high` exclusive).
    ///
    /// Returns `None` when `low >= high` (numpy raises `ValueError: low >= high`).
    pub fn integers(&mut self, low: i64, high: i64) -> Option<i64> {
        if low >= high {
            return None;
        }
        // numpy works with the inclusive range `rng = high - 1 - low`.
        let offset = self.bounded((high as i128 - 1 - low as i128) as u64);
        Some((low as i128 + offset as i128) as i64)
    }

    /// `integers(low, high)` on non-negative ranges, as `usize`; `None` if `low >= high`.
    pub fn integers_usize(&mut self, low: usize, high: usize) -> Option<usize> {
        self.integers(low as i64, high as i64).map(|v| v as usize)
    }

    /// numpy's `random_bounded_uint64(0, max)` (Lemire, unmasked): uniform on `0..=max`.
    ///
    /// `max = 0` consumes nothing. This is the draw behind `choice` (rware's `reset`).
    pub fn bounded(&mut self, max: u64) -> u64 {
        if max == 0 {
            0
        } else if max < u64::from(u32::MAX) {
            u64::from(self.bounded_lemire_u32(max as u32))
        } else if max == u64::from(u32::MAX) {
            u64::from(self.bits.next_u32())
        } else if max == u64::MAX {
            self.bits.next_u64()
        } else {
            self.bounded_lemire_u64(max)
        }
    }

    /// `choice(n, size=k, replace=False)` into `out` (rware's request queue draw).
    ///
    /// Floyd's algorithm then a shuffle of the k picks when `n <= 10000` or
    /// `k <= n / 50`, otherwise a tail shuffle of `0..n`. `None` when `k > n`
    /// (numpy raises `ValueError`).
    pub fn choice_without_replacement(
        &mut self,
        n: usize,
        k: usize,
        out: &mut Vec<usize>,
    ) -> Option<()> {
        out.clear();
        if k > n {
            return None;
        }
        if n > 10_000 && k > n / 50 {
            out.extend(0..n);
            let first = (n - k).max(1);
            for i in (first..n).rev() {
                let j = self.bounded(i as u64) as usize;
                out.swap(i, j);
            }
            out.drain(..n - k);
            return Some(());
        }
        for j in n - k..n {
            let v = self.bounded(j as u64) as usize;
            // k is small here (a few dozen at most), so a linear membership test wins.
            let pick = if out.contains(&v) { j } else { v };
            out.push(pick);
        }
        for i in (1..k).rev() {
            let j = self.bounded(i as u64) as usize;
            out.swap(i, j);
        }
        Some(())
    }

    /// numpy's `buffered_bounded_lemire_uint32` for an inclusive range `rng`.
    fn bounded_lemire_u32(&mut self, rng: u32) -> u32 {
        let rng_excl = rng + 1;
        let mut m = u64::from(self.bits.next_u32()) * u64::from(rng_excl);
        let mut leftover = m as u32;
        if leftover < rng_excl {
            let threshold = (u32::MAX - rng) % rng_excl;
            while leftover < threshold {
                m = u64::from(self.bits.next_u32()) * u64::from(rng_excl);
                leftover = m as u32;
            }
        }
        (m >> 32) as u32
    }

    /// numpy's `bounded_lemire_uint64` for an inclusive range `rng`.
    fn bounded_lemire_u64(&mut self, rng: u64) -> u64 {
        let rng_excl = rng + 1;
        let mut m = u128::from(self.bits.next_u64()) * u128::from(rng_excl);
        let mut leftover = m as u64;
        if leftover < rng_excl {
            let threshold = (u64::MAX - rng) % rng_excl;
            while leftover < threshold {
                m = u128::from(self.bits.next_u64()) * u128::from(rng_excl);
                leftover = m as u64;
            }
        }
        (m >> 64) as u64
    }

    /// numpy's `random_interval(max)`: masked rejection for `0..=max`.
    fn random_interval(&mut self, max: u64) -> u64 {
        if max == 0 {
            return 0;
        }
        let mask = u64::MAX >> max.leading_zeros();
        if max <= u64::from(u32::MAX) {
            loop {
                let v = u64::from(self.bits.next_u32()) & mask;
                if v <= max {
                    return v;
                }
            }
        }
        loop {
            let v = self.bits.next_u64() & mask;
            if v <= max {
                return v;
            }
        }
    }

    /// `permutation(k)`: Fisher-Yates from the end over `arange(k)`, written into `out`.
    pub fn permutation_into(&mut self, out: &mut Vec<usize>, k: usize) {
        out.clear();
        out.extend(0..k);
        for i in (1..k).rev() {
            let j = self.random_interval(i as u64) as usize;
            out.swap(i, j);
        }
    }

    /// `permutation(k)` as a new vector.
    pub fn permutation(&mut self, k: usize) -> Vec<usize> {
        let mut out = Vec::with_capacity(k);
        self.permutation_into(&mut out, k);
        out
    }
}

#[cfg(test)]
mod tests {
    //! Expected values were printed by numpy 2.4.6 (`SeedSequence(s).generate_state(4, np.uint64)`,
    //! `Generator(PCG64(s)).bit_generator.random_raw(3)`, `integers`, `permutation`).
    use super::*;

    #[test]
    fn seed_sequence_matches_numpy() {
        let cases: [(u64, [u64; 4]); 4] = [
            (
                0,
                [
                    0xdb2cd7e7b0f478be,
                    0xabf4641a2c71ba49,
                    0x20c6ed6d9d7b8d41,
                    0x2c4099de223c39d4,
                ],
            ),
            (
                42,
                [
                    0x9f1e2e6dcd540ab7,
                    0xd57873dc79fb94b6,
                    0x7d282a1b64d420b7,
                    0x336579714692d5ff,
                ],
            ),
            (
                (1 << 32) + 5,
                [
                    0xf9c15bd6e249d9ac,
                    0xb2021b4036320ed7,
                    0x9388b47fe6dcf739,
                    0x5eeba8d9ad6439e1,
                ],
            ),
            (
                12345678901234567890,
                [
                    0x3adce17e346514ac,
                    0x59e9bcc388fa7613,
                    0xf848c11a70fd2314,
                    0x2fce4134a50badc2,
                ],
            ),
        ];
        for (seed, expected) in cases {
            assert_eq!(
                SeedSequence::new(seed).generate_state_u64::<4>(),
                expected,
                "seed {seed}"
            );
        }
    }

    #[test]
    fn pcg64_raw_outputs_match_numpy() {
        let cases: [(u64, [u64; 3]); 4] = [
            (
                0,
                [0xa30febcfd9c2825f, 0x4510bdf882d9d721, 0x0a7d3da94ecde8b8],
            ),
            (
                1,
                [0x8306bdf37922e4ff, 0xf35196bbc152a866, 0x24e7a4f608ec18cd],
            ),
            (
                (1 << 63) + 3,
                [0x6912e75480d2c229, 0x4fa28348b8b93650, 0xc8a6af6a9aad5ed1],
            ),
            (
                12345678901234567890,
                [0x0114e1b88d306508, 0xa700042781d3a29c, 0x9b9e0e7dc8c7370c],
            ),
        ];
        for (seed, expected) in cases {
            let mut rng = Pcg64::from_seed(seed);
            let got = [rng.next_u64(), rng.next_u64(), rng.next_u64()];
            assert_eq!(got, expected, "seed {seed}");
        }
    }

    #[test]
    fn integers_and_permutation_match_numpy() {
        let mut g = NumpyGenerator::from_seed(7);
        let small: Vec<i64> = (0..12).map(|_| g.integers(0, 7).unwrap()).collect();
        assert_eq!(small, [6, 4, 4, 6, 4, 5, 5, 1, 0, 2, 1, 6]);
        let unit: Vec<i64> = (0..3).map(|_| g.integers(1, 2).unwrap()).collect();
        assert_eq!(unit, [1, 1, 1]);
        let wide: Vec<i64> = (0..5).map(|_| g.integers(3, 1000).unwrap()).collect();
        assert_eq!(wide, [912, 8, 501, 821, 134]);
        assert_eq!(g.permutation(10), [3, 8, 4, 6, 5, 2, 0, 7, 1, 9]);
        assert_eq!(g.integers(0, 1 << 40), Some(554756677498));
        assert_eq!(g.integers(5, 6), Some(5));
        assert_eq!(g.integers(0, 3), Some(1));

        let mut g = NumpyGenerator::from_seed(2024);
        assert_eq!(g.permutation(1), [0]);
        assert_eq!(g.permutation(5), [3, 4, 1, 2, 0]);
        let signed: Vec<i64> = (0..6).map(|_| g.integers(-3, 3).unwrap()).collect();
        assert_eq!(signed, [-2, -2, 2, 1, 2, 2]);
        assert_eq!(
            g.permutation(37),
            [
                26, 13, 25, 28, 22, 11, 9, 12, 5, 17, 24, 19, 14, 7, 18, 23, 16, 2, 1, 27, 32, 33,
                0, 29, 20, 15, 3, 31, 30, 10, 34, 21, 4, 6, 36, 35, 8
            ]
        );
    }

    #[test]
    fn choice_and_full_state_match_numpy() {
        let mut g = NumpyGenerator::from_seed(11);
        let mut out = Vec::new();
        g.choice_without_replacement(110, 5, &mut out).unwrap();
        assert_eq!(out, [13, 64, 14, 86, 54]);
        g.choice_without_replacement(32, 16, &mut out).unwrap();
        assert_eq!(
            out,
            [2, 28, 23, 25, 1, 22, 14, 11, 17, 18, 4, 7, 24, 10, 15, 16]
        );
        // The buffer was consumed, but numpy keeps the stale half.
        let expected = Pcg64State {
            state: 0x7782a442f53a00de2d58df9124a80692,
            inc: 0x5f8ac07ffe071c3b00016928186734b,
            has_uint32: false,
            uinteger: 2358260322,
        };
        assert_eq!(g.state(), expected);
        let dirs: Vec<u64> = (0..3).map(|_| g.bounded(3)).collect();
        assert_eq!(dirs, [3, 3, 0]);
        assert!(g.state().has_uint32);
        assert_eq!(g.state().uinteger, 878361448);
        // A restored state continues identically.
        let mut copy = NumpyGenerator::from_state(g.state());
        assert_eq!(copy.bounded(1000), g.bounded(1000));

        // The tail-shuffle branch (n > 10000 and k > n / 50).
        let mut g = NumpyGenerator::from_seed(5);
        g.choice_without_replacement(20000, 500, &mut out).unwrap();
        assert_eq!(out.len(), 500);
        assert_eq!(out[..6], [18134, 18689, 1322, 2064, 372, 16640]);
        assert_eq!(g.integers(0, 100), Some(83));
        assert_eq!(g.choice_without_replacement(3, 4, &mut out), None);
    }

    #[test]
    fn empty_range_is_refused() {
        let mut g = NumpyGenerator::from_seed(0);
        assert_eq!(g.integers(3, 3), None);
        assert_eq!(g.integers(4, 3), None);
    }
}
