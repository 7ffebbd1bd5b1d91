//! The selection of an update, as pure functions over slices: the top K by weight
//! (a partial selection on `u64` keys, never a full sort, ties to the lower index),
//! the kept set as a bit mask, and the left-packing of the kept indices.

use wide::{i32x8, u32x8};

/// Whether bit `i` of `mask` is set.
#[inline(always)]
fn bit(mask: &[u64], i: usize) -> bool {
    mask[i / 64] >> (i % 64) & 1 == 1
}

/// The lanes of 8 weights at `i..i + 8` whose selection key is at most `threshold`, as
/// the low 8 bits: weight above the threshold's, or equal to it at an index at most its.
#[inline(always)]
fn at_most(w: &[f32], i: usize, threshold: u64) -> u32 {
    at_most_chunk(w[i..i + 8].try_into().expect("8 lanes"), i, threshold)
}

/// [`at_most`] of the 8 weights `chunk`, particles `i..i + 8`.
#[inline(always)]
fn at_most_chunk(chunk: [f32; 8], i: usize, threshold: u64) -> u32 {
    // Weights are non-negative, so their bits order like their values, as i32 too.
    let t_bits = i32x8::splat(!((threshold >> 32) as u32) as i32);
    let t_index = i32x8::splat((threshold as u32) as i32);
    let bits = bytemuck::cast::<[f32; 8], i32x8>(chunk);
    let idx = i32x8::from([0, 1, 2, 3, 4, 5, 6, 7]) + i32x8::splat(i as i32);
    let hit = bits.simd_gt(t_bits) | (bits.simd_eq(t_bits) & !idx.simd_gt(t_index));
    bytemuck::cast::<i32x8, u32x8>(hit).to_bitmask()
}

/// Sets in `mask` exactly the bits of the particles whose selection key is at most
/// `threshold` (bit i of word i / 64), 8 weights per compare.
pub(super) fn mark_at_most(weights: &[f32], threshold: u64, mask: &mut [u64]) {
    let j = weights.len();
    mask.fill(0);
    for chunk in 0..j / 8 {
        mask[chunk / 8] |= u64::from(at_most(weights, 8 * chunk, threshold)) << (8 * (chunk % 8));
    }
    for i in 8 * (j / 8)..j {
        if selection_key(weights[i], i) <= threshold {
            mask[i / 64] |= 1 << (i % 64);
        }
    }
}

/// The kept particles (selection key at most `threshold`) in one pass, 8 weights at a
/// time: their bits set in `mask`, their indices ascending into `out` (if `list`), and their
/// weights packed, in index order, to the front of `packed`; returns how many. With
/// `ALSO`, the values of `also` at the kept indices are left-packed in place the same
/// way, in the same pass (the guided refill's raw logits of the kept). In place is safe
/// because the t-th kept index is at least t.
///
/// # Panics
/// If `packed` (or `out`, if `list`; `also`, with `ALSO`) is shorter than `weights`, or
/// `mask` does not cover it.
#[inline(always)]
pub(super) fn pack_kept<const ALSO: bool>(
    weights: &[f32],
    packed: &mut [f32],
    threshold: u64,
    mask: &mut [u64],
    (out, list): (&mut [u32], bool),
    also: &mut [f32],
) -> usize {
    let j = weights.len();
    assert!(packed.len() >= j && (!list || out.len() >= j) && mask.len() * 64 >= j);
    assert!(!ALSO || also.len() >= j, "one companion value per weight");
    mask.fill(0);
    let iota = u32x8::from([0, 1, 2, 3, 4, 5, 6, 7]);
    let mut count = 0;
    // Chunk i's kept weights (and indices) packed on at `count`; count <= i, so every
    // 8-lane store ends by i + 8 <= j, and the in-place store into `also` never reaches
    // a chunk not yet read.
    let mut pack = |chunk: [f32; 8], i: usize, count: &mut usize| -> u32 {
        let bits = at_most_chunk(chunk, i, threshold);
        let perm = u32x8::from(LEFT_PACK[bits as usize]);
        if list {
            let idx = (iota + u32x8::splat(i as u32)).shuffle(perm);
            out[*count..*count + 8].copy_from_slice(&idx.to_array());
        }
        let w = bytemuck::cast::<[f32; 8], u32x8>(chunk).shuffle(perm);
        packed[*count..*count + 8].copy_from_slice(&bytemuck::cast::<u32x8, [f32; 8]>(w));
        if ALSO {
            let lanes: [f32; 8] = also[i..i + 8].try_into().expect("8 values");
            let v = bytemuck::cast::<[f32; 8], u32x8>(lanes).shuffle(perm);
            also[*count..*count + 8].copy_from_slice(&bytemuck::cast::<u32x8, [f32; 8]>(v));
        }
        *count += bits.count_ones() as usize;
        bits
    };
    // Whole mask words: 8 chunks each, the word built in a register.
    let (blocks, rest) = weights.as_chunks::<64>();
    for (w, (block, word)) in blocks.iter().zip(mask.iter_mut()).enumerate() {
        let (chunks, _) = block.as_chunks::<8>();
        for (k, &chunk) in chunks.iter().enumerate() {
            *word |= u64::from(pack(chunk, 64 * w + 8 * k, &mut count)) << (8 * k);
        }
    }
    let (chunks, tail) = rest.as_chunks::<8>();
    for (k, &chunk) in chunks.iter().enumerate() {
        let i = 64 * blocks.len() + 8 * k;
        mask[i / 64] |= u64::from(pack(chunk, i, &mut count)) << (i % 64);
    }
    for (t, &w) in tail.iter().enumerate() {
        let i = j - tail.len() + t;
        if selection_key(w, i) <= threshold {
            mask[i / 64] |= 1 << (i % 64);
            if list {
                out[count] = i as u32;
            }
            if ALSO {
                also[count] = also[i];
            }
            packed[count] = w;
            count += 1;
        }
    }
    count
}

/// The set bits of `mask` below `j`, ascending, into `out`; returns how many. Eight
/// bits at a time by left-packing, wherever `out` has room for a full 8-lane store.
pub(super) fn list_marked(mask: &[u64], j: usize, out: &mut [u32]) -> usize {
    let iota = u32x8::from([0, 1, 2, 3, 4, 5, 6, 7]);
    let mut count = 0;
    for chunk in 0..j / 8 {
        let bits = (mask[chunk / 8] >> (8 * (chunk % 8))) as u32 & 0xFF;
        if count + 8 <= out.len() {
            count += left_pack(
                &mut out[count..],
                iota + u32x8::splat(8 * chunk as u32),
                bits,
            );
        } else {
            for lane in 0..8 {
                if bits >> lane & 1 == 1 {
                    out[count] = (8 * chunk + lane) as u32;
                    count += 1;
                }
            }
        }
    }
    for i in 8 * (j / 8)..j {
        if bit(mask, i) {
            out[count] = i as u32;
            count += 1;
        }
    }
    count
}

/// The selection key of particle `i`: ascending keys are descending weights, ties by
/// lower index. Weights are non-negative, so their bit patterns order like their values.
#[inline(always)]
fn selection_key(weight: f32, i: usize) -> u64 {
    (u64::from(!weight.to_bits()) << 32) | i as u64
}

/// The selection key of the k-th highest weight (1 <= k <= J, ties by lower index):
/// particle i is among the k highest iff its key is at most this one. O(J), never a
/// full sort: nearly always a sample brackets the k-th and one vectorised pass leaves
/// only the few weights inside the bracket to `select_nth_unstable`
/// (`threshold_by_sample`); otherwise `select_nth_unstable` over all keys. `keys`
/// is scratch of at least J.
///
/// # Panics
/// If k is 0 or above J, or `keys` is short.
pub fn threshold_key(weights: &[f32], keys: &mut [u64], k: usize) -> u64 {
    let j = weights.len();
    assert!(
        (1..=j).contains(&k) && keys.len() >= j,
        "k must be in 1..=J"
    );
    if let Some(t) = threshold_by_sample(weights, keys, k) {
        return t;
    }
    for (i, (key, &w)) in keys.iter_mut().zip(weights).enumerate() {
        *key = selection_key(w, i);
    }
    *keys[..j].select_nth_unstable(k - 1).1
}

/// Partial selection (O(J), never a full sort): afterwards `order[..kept]` holds the
/// `kept` highest-weight indices and `order[..best]` the `best` highest, in no
/// particular order within each set. Ties go to the lower index. `keys` is scratch
/// of the same length. (The filter itself works from [`threshold_key`] and masks.)
pub fn select_top(weights: &[f32], keys: &mut [u64], order: &mut [u32], kept: usize, best: usize) {
    let j = order.len();
    if kept == 0 || kept >= j {
        for (i, o) in order.iter_mut().enumerate() {
            *o = i as u32;
        }
    } else {
        let threshold = threshold_key(&weights[..j], keys, kept);
        let (mut front, mut back) = (0, kept);
        for (i, &w) in weights[..j].iter().enumerate() {
            if selection_key(w, i) <= threshold {
                order[front] = i as u32;
                front += 1;
            } else {
                order[back] = i as u32;
                back += 1;
            }
        }
    }
    if best > 0 && best < kept {
        refine(weights, keys, &mut order[..kept], best);
    } else if best > kept && best < j {
        refine(weights, keys, &mut order[kept..], best - kept);
    }
}

/// Reorders `part` so that its `k` highest-weight indices come first.
fn refine(weights: &[f32], keys: &mut [u64], part: &mut [u32], k: usize) {
    let keys = &mut keys[..part.len()];
    for (key, &i) in keys.iter_mut().zip(part.iter()) {
        *key = selection_key(weights[i as usize], i as usize);
    }
    keys.select_nth_unstable(k);
    for (o, &key) in part.iter_mut().zip(keys.iter()) {
        *o = key as u32;
    }
}

/// For each 8-bit mask, the lanes of its set bits in order (a left-pack permutation).
static LEFT_PACK: [[u32; 8]; 256] = left_pack_table();

const fn left_pack_table() -> [[u32; 8]; 256] {
    let mut table = [[0u32; 8]; 256];
    let mut mask = 0;
    while mask < 256 {
        let (mut lane, mut k) = (0, 0);
        while lane < 8 {
            if mask & (1 << lane) != 0 {
                table[mask][k] = lane as u32;
                k += 1;
            }
            lane += 1;
        }
        mask += 1;
    }
    table
}

/// `idx` lanes selected by the low 8 bits of `mask`, packed to the front of `out[..8]`;
/// returns how many.
#[inline(always)]
pub(super) fn left_pack(out: &mut [u32], idx: u32x8, mask: u32) -> usize {
    let mask = mask & 0xFF;
    let packed = idx.shuffle(u32x8::from(LEFT_PACK[mask as usize]));
    out[..8].copy_from_slice(&packed.to_array());
    mask.count_ones() as usize
}

/// [`threshold_key`] in one vectorised pass, nearly always: two ranks of a sample of
/// 128 weights bracket the k-th; 8 weights at a time, those above the bracket are
/// counted and the indices of those inside it left-packed to the front of `keys`
/// (viewed as `u32`), where they are widened to keys and `select_nth_unstable` picks
/// the k-th. Returns None, with nothing decided, when the bracket missed or J is small.
fn threshold_by_sample(weights: &[f32], keys: &mut [u64], k: usize) -> Option<u64> {
    // 128 +- 7: half the sample of 256 +- 16 for a quarter more weights inside, and a
    // narrower bracket than +- 10, whose rarer misses do not pay for it. On the bench
    // workloads +- 7 falls back in 1.8-4.6% of the paper filter's selections (sigma
    // 0.2-1; 4.8-5.8% at beta 0.25 and 0.75; 9% in the guided filter, whose copies tie)
    // against 1.3-4.7% at +- 10, mostly where ties fill more than half the room, and
    // the selection costs 0.02-0.85 fewer instructions per particle-update (1.1-1.6 in
    // the guided filter).
    const SAMPLE: usize = 128;
    const MARGIN: usize = 7;
    let j = weights.len();
    if j < 4 * SAMPLE || k == 0 || k > j || keys.len() < j {
        return None;
    }
    // Weights are non-negative: their bits order like their values, as i32 too.
    let bits = |i: usize| weights[i].to_bits() as i32;
    // The sample negated, so that ascending ranks are descending weights. Only its two
    // ranks around q are needed, so two partial selections stand in for a sort (the
    // second within the first's lower part).
    let mut sample: [i32; SAMPLE] =
        std::array::from_fn(|s| -bits(s * j / SAMPLE + j / (2 * SAMPLE)));
    let q = (k - 1) * SAMPLE / j;
    let mut below = &mut sample[..];
    // Surely not among the k: below `lo`; surely among them: above `hi` (the bounds
    // are inside).
    let lo = if q + MARGIN < SAMPLE {
        let (lower, &mut at, _) = below.select_nth_unstable(q + MARGIN);
        below = lower;
        -at
    } else {
        -1
    };
    let hi = if q >= MARGIN {
        -*below.select_nth_unstable(q - MARGIN).1
    } else {
        i32::MAX
    };
    if lo == hi {
        // The whole bracket is one weight: most likely the k-th is one of many ties (the
        // guided filter's weights that underflowed, or copies of one source).
        return threshold_in_tie(weights, k, hi);
    }
    // `keys` as 2j words: the inside's indices listed in the upper j words and their
    // weights' bits in the lower j, then the bits moved up after the indices and the
    // chosen bucket widened to u64 keys in the lower j (room for j / 2 keys; a larger
    // inside, which a bracket of 20 in 128 makes rare, takes the full selection).
    // Before chunk c at most 8c are listed, so every 8-lane store fits.
    let words: &mut [u32] = bytemuck::cast_slice_mut(&mut keys[..j]);
    let (front, listed) = words.split_at_mut(j);
    let mut inside = 0usize;
    // Per-lane counts of the weights above the bracket (a true compare lane is -1).
    let mut above_lanes = i32x8::splat(0);
    let iota = u32x8::from([0, 1, 2, 3, 4, 5, 6, 7]);
    let (hi_v, lo_v) = (i32x8::splat(hi), i32x8::splat(lo));
    for (c, chunk) in weights.as_chunks::<8>().0.iter().enumerate() {
        let w = bytemuck::cast::<[f32; 8], i32x8>(*chunk);
        let up = w.simd_gt(hi_v);
        let in_mask = bytemuck::cast::<i32x8, u32x8>(!(up | w.simd_lt(lo_v))).to_bitmask();
        above_lanes -= up;
        left_pack(
            &mut front[inside..],
            bytemuck::cast::<i32x8, u32x8>(w),
            in_mask,
        );
        inside += left_pack(
            &mut listed[inside..],
            iota + u32x8::splat(8 * c as u32),
            in_mask,
        );
    }
    let mut above: usize = above_lanes.to_array().iter().map(|&a| a as usize).sum();
    for i in 8 * (j / 8)..j {
        let b = bits(i);
        if b > hi {
            above += 1;
        } else if b >= lo {
            listed[inside] = i as u32;
            front[inside] = b as u32;
            inside += 1;
        }
    }
    if above >= k || above + inside < k || 2 * inside > j || inside / 4 + 3 > u16::MAX.into() {
        return None;
    }
    // The bits read from here on sequentially, beside the indices (2 inside <= j).
    let (listed, after) = listed.split_at_mut(inside);
    let inside_bits = &mut after[..inside];
    inside_bits.copy_from_slice(&front[..inside]);
    // The inside's key of rank k - above - 1 (keys ascend as weights descend). One
    // counting pass buckets the inside by weight bits, 256 buckets over lo..=hi with
    // the highest weights first (so buckets order like keys); only the bucket holding
    // that rank is widened to keys for `select_nth_unstable`.
    // Inside weights' bits b are in max(lo, 0)..=hi (weights are non-negative), so
    // hi - b fits a u32, and the span's top 8 significant bits index the buckets.
    let top = hi as u32;
    let span = top - lo.max(0) as u32;
    let shift = (u32::BITS - span.leading_zeros()).saturating_sub(8);
    let bucket = |b: u32| ((top - b) >> shift) as usize;
    // Four histograms, the listed taken in turn: nearby weights share buckets, and
    // increments of one counter in a row wait on each other's store. Each counts at
    // most a quarter of the inside and three more, which a u16 holds (checked above).
    let mut counts = [[0u16; 256]; 4];
    let (quads, rest) = inside_bits.as_chunks::<4>();
    for quad in quads {
        for (h, &b) in counts.iter_mut().zip(quad) {
            h[bucket(b) & 255] += 1;
        }
    }
    for &b in rest {
        counts[0][bucket(b) & 255] += 1;
    }
    let count = |b: usize| counts.iter().map(|h| h[b] as usize).sum::<usize>();
    let mut rank = k - above - 1;
    let mut chosen = 0;
    while rank >= count(chosen) {
        rank -= count(chosen);
        chosen += 1;
    }
    let chosen_count = count(chosen);
    // The lower words start at keys[0], so they are u64-aligned; the bucket holds at
    // most `inside` <= j / 2 keys.
    let bucket_keys: &mut [u64] = bytemuck::cast_slice_mut(&mut front[..2 * chosen_count]);
    let mut n = 0;
    for (&i, &b) in listed.iter().zip(inside_bits.iter()) {
        if bucket(b) == chosen {
            bucket_keys[n] = selection_key(f32::from_bits(b), i as usize);
            n += 1;
        }
    }
    let bucket_keys = &mut bucket_keys[..n];
    // Keys of one weight come out in index order, so a bucket of ties (the guided
    // filter's copies share their source's weight) is sorted already.
    if bucket_keys.is_sorted() {
        return Some(bucket_keys[rank]);
    }
    Some(*bucket_keys.select_nth_unstable(rank).1)
}

/// The key of the k-th highest weight when it is the weight of bits `tie`: one pass
/// counts the weights above it and the ties, a second finds the tie of the right rank
/// (ties rank by index). None, with nothing decided, when the k-th is not a tie.
fn threshold_in_tie(weights: &[f32], k: usize, tie: i32) -> Option<u64> {
    let (chunks, tail) = weights.as_chunks::<8>();
    let tie_v = i32x8::splat(tie);
    let lanes = |chunk: &[f32; 8]| bytemuck::cast::<[f32; 8], i32x8>(*chunk);
    // Per-lane counts (a true compare lane is -1).
    let (mut above8, mut equal8) = (i32x8::splat(0), i32x8::splat(0));
    for chunk in chunks {
        let w = lanes(chunk);
        above8 -= w.simd_gt(tie_v);
        equal8 -= w.simd_eq(tie_v);
    }
    let sum = |v: i32x8| v.to_array().iter().map(|&c| c as usize).sum::<usize>();
    let bits = |w: f32| w.to_bits() as i32;
    let above = sum(above8) + tail.iter().filter(|&&w| bits(w) > tie).count();
    let equal = sum(equal8) + tail.iter().filter(|&&w| bits(w) == tie).count();
    if above >= k || above + equal < k {
        return None;
    }
    // The tie of rank k - above (from 1), in index order.
    let mut rest = k - above;
    for (c, chunk) in chunks.iter().enumerate() {
        let mut eq = bytemuck::cast::<i32x8, u32x8>(lanes(chunk).simd_eq(tie_v)).to_bitmask();
        let here = eq.count_ones() as usize;
        if rest > here {
            rest -= here;
            continue;
        }
        for _ in 1..rest {
            eq &= eq - 1;
        }
        let i = 8 * c + eq.trailing_zeros() as usize;
        return Some(selection_key(weights[i], i));
    }
    let start = 8 * chunks.len();
    let t = tail
        .iter()
        .enumerate()
        .filter(|&(_, &w)| bits(w) == tie)
        .nth(rest - 1)?
        .0;
    Some(selection_key(tail[t], start + t))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn selection_is_partial_and_ties_go_to_the_lower_index() {
        let w = [0.3f32, 0.5, 0.5, 0.5, 0.1, 0.9];
        let mut order = [0u32; 6];
        let mut keys = [0u64; 6];
        select_top(&w, &mut keys, &mut order, 3, 2);
        let mut kept: Vec<u32> = order[..3].to_vec();
        kept.sort();
        assert_eq!(kept, [1, 2, 5]); // 3 loses the tie with 1 and 2
        let mut best: Vec<u32> = order[..2].to_vec();
        best.sort();
        assert_eq!(best, [1, 5]);
        // More copies than kept: the best 4 are the kept 2 and the next 2.
        select_top(&w, &mut keys, &mut order, 2, 4);
        let mut best: Vec<u32> = order[..4].to_vec();
        best.sort();
        assert_eq!(best, [1, 2, 3, 5]);
    }

    #[test]
    fn selection_equals_a_full_sort_on_large_sets_with_ties() {
        // Sizes around the vectorised split's threshold and tails, many ties; the kept
        // and best sets checked against a sort by (weight descending, index).
        for (seed, levels, j) in [
            (1u64, 7u64, 1000),
            (2, 1000, 1031),
            (3, 1, 1024),
            (4, 50, 4096),
            (5, 3, 2053),
        ] {
            let mut x = seed;
            let w: Vec<f32> = (0..j)
                .map(|_| {
                    x = x
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    ((x >> 33) % levels) as f32 / levels as f32
                })
                .collect();
            let mut sorted: Vec<u32> = (0..j as u32).collect();
            sorted.sort_by(|&a, &b| w[b as usize].total_cmp(&w[a as usize]).then(a.cmp(&b)));
            for (kept, best) in [
                (j / 2, j / 2),
                (3 * j / 4, j / 3),
                (j / 4, 3 * j / 5),
                (1, 1),
                (j - 1, j - 1),
                (j - 1, j),
            ] {
                let mut order = vec![0u32; j];
                let mut keys = vec![0u64; j];
                select_top(&w, &mut keys, &mut order, kept, best);
                for (n, what) in [(kept, "kept"), (best, "best")] {
                    let t = sorted[n - 1] as usize;
                    assert_eq!(
                        threshold_key(&w, &mut keys, n),
                        selection_key(w[t], t),
                        "threshold: levels {levels} j {j} {what} {n}"
                    );
                    let mut got: Vec<u32> = order[..n].to_vec();
                    got.sort();
                    let mut want: Vec<u32> = sorted[..n].to_vec();
                    want.sort();
                    assert_eq!(got, want, "levels {levels} j {j} {what} {n}");
                }
                let mut all = order.clone();
                all.sort();
                assert_eq!(all, (0..j as u32).collect::<Vec<u32>>(), "a permutation");
            }
        }
    }

    #[test]
    fn threshold_keys_of_weights_spread_over_many_exponents_equal_a_sort() {
        use rand_xoshiro::rand_core::Rng;
        let mut rng = crate::rng::stream(5, 9);
        for j in [512, 4096, 5000] {
            // exp(-20 u): weights from 1 down to about 2e-9, so the bracket spans
            // many exponents and the bucketing shifts by many bits; a few zeros too.
            let w: Vec<f32> = (0..j)
                .map(|i| {
                    let u = (rng.next_u32() >> 8) as f32 / (1 << 24) as f32;
                    if i % 97 == 0 { 0.0 } else { (-20.0 * u).exp() }
                })
                .collect();
            let mut sorted: Vec<u64> = (0..j).map(|i| selection_key(w[i], i)).collect();
            sorted.sort_unstable();
            let mut keys = vec![0u64; j];
            for k in [1, 2, 11, j / 7, j / 2, j - 13, j - 1, j] {
                assert_eq!(
                    threshold_key(&w, &mut keys, k),
                    sorted[k - 1],
                    "J = {j}, k = {k}"
                );
            }
        }
    }

    #[test]
    fn thresholds_inside_a_run_of_ties_equal_a_sort() {
        use rand_xoshiro::rand_core::Rng;
        let mut rng = crate::rng::stream(7, 2);
        // Most weights one value (as the guided filter's underflowed ones), the rest
        // spread above and below it; whole chunks and a scalar tail.
        for (j, tied) in [(4096, 0.6), (4096 + 5, 0.9), (1000, 0.97)] {
            let tie = 1.0e-30f32;
            let w: Vec<f32> = (0..j)
                .map(|_| {
                    let u = (rng.next_u32() >> 8) as f32 / (1 << 24) as f32;
                    if u < tied {
                        tie
                    } else if u < (1.0 + tied) / 2.0 {
                        u
                    } else {
                        u * 1.0e-35
                    }
                })
                .collect();
            let mut sorted: Vec<u64> = (0..j).map(|i| selection_key(w[i], i)).collect();
            sorted.sort_unstable();
            let above = w.iter().filter(|&&x| x > tie).count();
            let equal = w.iter().filter(|&&x| x == tie).count();
            let mut keys = vec![0u64; j];
            for k in [
                1,
                above,
                above + 1,
                above + 2,
                above + equal / 2,
                above + equal,
                above + equal + 1,
                j,
            ] {
                let k = k.clamp(1, j);
                let want = sorted[k - 1];
                assert_eq!(threshold_key(&w, &mut keys, k), want, "J = {j}, k = {k}");
                let inside = (above + 1..=above + equal).contains(&k);
                assert_eq!(
                    threshold_in_tie(&w, k, tie.to_bits() as i32),
                    inside.then_some(want),
                    "J = {j}, k = {k}"
                );
            }
        }
    }

    #[test]
    fn pack_kept_packs_the_kept_particles_in_index_order() {
        use rand_xoshiro::rand_core::Rng;
        let mut rng = crate::rng::stream(11, 3);
        // Whole mask words, a rest of whole chunks, a scalar tail, and J below a chunk.
        for j in [5, 64, 100, 1000, 4096 + 13] {
            // Few distinct values, so ties straddle the threshold.
            let weights: Vec<f32> = (0..j).map(|_| (rng.next_u32() % 7) as f32 * 0.25).collect();
            let mut keys = vec![0u64; j];
            for k in [1, j / 3 + 1, j] {
                let threshold = threshold_key(&weights, &mut keys, k);
                let want: Vec<usize> = (0..j)
                    .filter(|&i| selection_key(weights[i], i) <= threshold)
                    .collect();
                let mut packed = vec![-1.0f32; j];
                let mut mask = vec![0u64; j.div_ceil(64)];
                let mut list = vec![0u32; j];
                let count = pack_kept::<false>(
                    &weights,
                    &mut packed,
                    threshold,
                    &mut mask,
                    (&mut list, true),
                    &mut [],
                );
                // The companion values, packed in place in the same pass, as the list.
                let mut also: Vec<f32> = (0..j).map(|i| i as f32).collect();
                let (mut packed_too, mut mask_too) = (vec![-1.0f32; j], vec![0u64; mask.len()]);
                let count_too = pack_kept::<true>(
                    &weights,
                    &mut packed_too,
                    threshold,
                    &mut mask_too,
                    (&mut [], false),
                    &mut also,
                );
                assert_eq!(
                    (count_too, &packed_too[..count], &mask_too),
                    (count, &packed[..count], &mask)
                );
                let want_also: Vec<f32> = (0..j)
                    .filter(|&i| selection_key(weights[i], i) <= threshold)
                    .map(|i| i as f32)
                    .collect();
                assert_eq!(&also[..count], &want_also[..], "J = {j}, k = {k}");
                assert_eq!(count, k, "J = {j}");
                assert_eq!(count, want.len());
                let want_w: Vec<f32> = want.iter().map(|&i| weights[i]).collect();
                assert_eq!(&packed[..count], &want_w[..], "J = {j}, k = {k}");
                let want_l: Vec<u32> = want.iter().map(|&i| i as u32).collect();
                assert_eq!(&list[..count], &want_l[..]);
                for i in 0..j {
                    assert_eq!(bit(&mask, i), want.contains(&i), "J = {j}, bit {i}");
                }
            }
        }
    }
}
