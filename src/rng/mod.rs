//! Random-number generation: numpy's generator (to reproduce the reference
//! packages' `reset(seed)` bit for bit) and pfmarl's own seeded streams.

pub mod numpy;

use rand_xoshiro::Xoshiro256PlusPlus;
use rand_xoshiro::rand_core::{Rng, SeedableRng};

/// The independent stream number `index` under `root_seed`.
///
/// Streams are keyed by (root, index) rather than handed out in order, so a
/// stream's draws do not depend on how work is split over threads.
pub fn stream(root_seed: u64, index: u64) -> Xoshiro256PlusPlus {
    // SplitMix64-style finaliser on the pair, then the crate's own seeding expands it.
    let mut z = root_seed ^ index.wrapping_mul(0x9E37_79B9_7F4A_7C15).rotate_left(17);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    Xoshiro256PlusPlus::seed_from_u64(z ^ (z >> 31))
}

/// The env reset seed of episode `k` of the episode sequence keyed by `key`.
///
/// A keyed draw rather than `key + k`: the sequences of two keys share no seed (but
/// for a 2^-64 chance per pair), so runs with different seeds train and evaluate on
/// different episodes, and their spread over seeds is not understated.
pub fn episode_seed(key: u64, k: u64) -> u64 {
    stream(key ^ EPISODE_SEEDS, k).next_u64()
}

/// The salt of [`episode_seed`]'s streams (apart from every other stream of a key).
const EPISODE_SEEDS: u64 = 0xE915_0DE5_5EED_0001;

/// A uniform index in `0..len` (`len > 0`) by Lemire's multiply-shift on 64 bits.
///
/// The bias is below `len / 2^64`, far under anything a policy could notice.
pub fn uniform_index(rng: &mut impl Rng, len: usize) -> usize {
    debug_assert!(len > 0);
    ((u128::from(rng.next_u64()) * len as u128) >> 64) as usize
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_differ_by_index_and_repeat_by_key() {
        let a: Vec<u64> = (0..4)
            .map(|_| 0)
            .scan(stream(5, 0), |r, _| Some(r.next_u64()))
            .collect();
        let b: Vec<u64> = (0..4)
            .map(|_| 0)
            .scan(stream(5, 0), |r, _| Some(r.next_u64()))
            .collect();
        let c: Vec<u64> = (0..4)
            .map(|_| 0)
            .scan(stream(5, 1), |r, _| Some(r.next_u64()))
            .collect();
        assert_eq!(a, b);
        assert_ne!(a, c);
    }

    #[test]
    fn uniform_index_covers_the_range() {
        let mut rng = stream(1, 2);
        let mut seen = [0usize; 5];
        for _ in 0..5000 {
            seen[uniform_index(&mut rng, 5)] += 1;
        }
        // Each bucket expects 1000; 800 is more than 6 standard deviations away.
        assert!(seen.iter().all(|&n| n > 800), "{seen:?}");
    }
}
