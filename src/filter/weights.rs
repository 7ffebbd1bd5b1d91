//! The weight maths of an update, as pure functions over slices: the paper's Eq. 3
//! blend (SIMD softmax with a fast `exp`), and the index of the largest weight.

use wide::{f32x8, i32x8, u32x8};

/// The index of the largest value, the first of equals (0 for an empty slice); NaNs
/// are never the largest. One pass of 8-lane maxima, then the first chunk that holds
/// the maximum: a few hundred nanoseconds for J = 4096, against microseconds for a
/// compare-and-branch loop, once per filter whenever an estimate is read.
pub fn first_max_index(values: &[f32]) -> usize {
    let (chunks, tail) = values.as_chunks::<8>();
    let mut lanes = f32x8::splat(f32::NEG_INFINITY);
    for c in chunks {
        // `max` keeps the running lane on a NaN input.
        lanes = lanes.max(f32x8::from(*c));
    }
    let max = lanes
        .to_array()
        .into_iter()
        .chain(tail.iter().copied())
        .fold(f32::NEG_INFINITY, |m, x| if x > m { x } else { m });
    let target = f32x8::splat(max);
    let at = chunks
        .iter()
        .position(|c| f32x8::from(*c).simd_eq(target).any())
        .map_or(8 * chunks.len(), |k| 8 * k);
    values[at..]
        .iter()
        .position(|&x| x == max)
        .map_or(0, |i| at + i)
}

/// Eq. 3: `w_i <- alpha*w_i + (1-alpha)*softmax(logits)_i`, the max subtracted
/// before `exp`. `logits` is overwritten with `exp(logit - max)`. Returns `min_i w_i`.
pub fn blend_weights(weights: &mut [f32], logits: &mut [f32], alpha: f32) -> f32 {
    let j = weights.len();
    let logits = &mut logits[..j];
    let chunks = j / 8;
    // The max and min in four independent lanes-wide accumulators with plain
    // `vmaxps`/`vminps`: `f32x8::max`'s NaN handling adds a compare and a blend to one
    // serial chain. Neither logits nor weights are NaN, and a max or min is the same in
    // any order.
    let max = max_of(logits);
    let mut sum = f32x8::ZERO;
    for c in logits.chunks_exact_mut(8) {
        let e = exp_nonpositive(load8(c) - f32x8::splat(max));
        c.copy_from_slice(&e.to_array());
        sum += e;
    }
    let mut total = sum.reduce_add();
    for l in &mut logits[8 * chunks..] {
        *l = (*l - max).exp();
        total += *l;
    }
    let scale = (1.0 - alpha) / total;
    let (alpha8, scale8) = (f32x8::splat(alpha), f32x8::splat(scale));
    let mut min_w = [f32x8::splat(f32::INFINITY); 4];
    let (groups, _) = weights.as_chunks_mut::<32>();
    for (g, e) in groups.iter_mut().zip(logits.as_chunks::<32>().0) {
        for (k, m) in min_w.iter_mut().enumerate() {
            let nw = load8(&g[8 * k..]) * alpha8 + load8(&e[8 * k..]) * scale8;
            g[8 * k..8 * k + 8].copy_from_slice(&nw.to_array());
            *m = m.fast_min(nw);
        }
    }
    let lanes = min_w[0]
        .fast_min(min_w[1])
        .fast_min(min_w[2].fast_min(min_w[3]));
    let mut min_w = lanes.to_array().into_iter().fold(f32::INFINITY, f32::min);
    let tail = 32 * (j / 32);
    for (w, &e) in weights[tail..].iter_mut().zip(&logits[tail..]) {
        *w = alpha * *w + e * scale;
        min_w = min_w.min(*w);
    }
    min_w
}

/// The max of `values` (none NaN), 32 at a time in four accumulators, then the tail.
#[inline(always)]
fn max_of(values: &[f32]) -> f32 {
    let mut acc = [f32x8::splat(f32::NEG_INFINITY); 4];
    let (groups, rest) = values.as_chunks::<32>();
    for g in groups {
        for (k, a) in acc.iter_mut().enumerate() {
            *a = a.fast_max(load8(&g[8 * k..]));
        }
    }
    let lanes = acc[0].fast_max(acc[1]).fast_max(acc[2].fast_max(acc[3]));
    lanes
        .to_array()
        .into_iter()
        .chain(rest.iter().copied())
        .fold(f32::NEG_INFINITY, f32::max)
}

/// `exp(x)` for `x <= 0` (what the softmax takes after the max subtraction), within
/// about 2 ulp of `f32::exp` down to -87 (below: a subnormal-or-zero result, here the
/// value at -87, which is negligible next to the max's exp(0) = 1). A short range
/// reduction and polynomial: `wide`'s general `exp` checks ranges the softmax never
/// reaches and costs several times more.
#[inline(always)]
pub fn exp_nonpositive(x: f32x8) -> f32x8 {
    let x = x.fast_max(f32x8::splat(-87.0));
    // exp(x) = 2^k e^r, k = round(x log2 e), r = x - k ln 2 in two parts (Cody-Waite),
    // so that r keeps its precision for large |x|; |r| <= ln 2 / 2.
    let m = neg_round_nonpositive(x * f32x8::splat(std::f32::consts::LOG2_E));
    let r = m.mul_add(f32x8::splat(0.693_359_4), x);
    let r = m.mul_add(f32x8::splat(-2.121_944_4e-4), r);
    // e^r, Taylor terms to degree 6 (relative error about 1.2e-7 on |r| <= ln 2 / 2).
    let c = [
        1.0,
        1.0,
        0.5,
        1.0 / 6.0,
        1.0 / 24.0,
        1.0 / 120.0,
        1.0 / 720.0,
    ];
    let mut p = f32x8::splat(c[6]);
    for &ci in c[..6].iter().rev() {
        p = p.mul_add(r, f32x8::splat(ci));
    }
    // 2^k with k = -m, an integer in -126..=0.
    let scale = bytemuck::cast::<i32x8, f32x8>((i32x8::splat(127) - m.fast_round_int()) << 23);
    p * scale
}

/// `wide`'s `f32x8::ln` for finite normal `x > 0` (the guided weights, floored at
/// `f32::MIN_POSITIVE`), bit for bit: the same reduction and polynomial in the same
/// order, without the test for zero, subnormal, negative or infinite lanes that the
/// weights never hold (a compare, a mask and a branch per eight lanes, a tenth of the
/// accumulation).
#[inline(always)]
pub fn ln_normal(x: f32x8) -> f32x8 {
    let c = |v: f32| f32x8::splat(v);
    let bits = bytemuck::cast::<f32x8, u32x8>(x);
    // The mantissa in [0.5, 1) and the unbiased exponent, as `wide` takes them.
    let m = bytemuck::cast::<u32x8, f32x8>(
        (bits & u32x8::splat(0x007F_FFFF)) | u32x8::splat(0x3F00_0000),
    );
    let e = bytemuck::cast::<u32x8, f32x8>((bits >> 23) | u32x8::splat(0x4B00_0000))
        - c(8_388_608.0 + 127.0);
    let above = m.simd_gt(c(std::f32::consts::SQRT_2 * 0.5));
    let m = (!above).select(m + m, m);
    let fe = above.select(e + c(1.0), e);
    let x = m - c(1.0);
    // `wide`'s coefficients (P0..P8) and ln 2 in two parts, by their bits, so that the
    // constants are the same floats whatever a decimal literal would round to.
    let p = [
        0x3eaa_aaaa,
        0xbe7f_fffc,
        0x3e4c_ceac,
        0xbe2a_ae50,
        0x3e11_e9bf,
        0xbdfe_5d4f,
        0x3def_251a,
        0xbdeb_d1b8,
        0x3d90_21bb,
    ]
    .map(f32::from_bits);
    let (ln2_hi, ln2_lo) = (f32::from_bits(0x3f31_8000), f32::from_bits(0xb95e_8083));
    let x2 = x * x;
    let (x4, xp) = (x2 * x2, |hi: f32, lo: f32| x.mul_add(c(hi), c(lo)));
    let x8 = x4 * x4;
    let poly = x4.mul_add(
        x2.mul_add(c(p[7]).mul_add(x, c(p[6])), xp(p[5], p[4])),
        x8.mul_add(c(p[8]), x2.mul_add(xp(p[3], p[2]), xp(p[1], p[0]))),
    );
    let res = x2 * x * poly;
    let res = fe.mul_add(c(ln2_lo), res);
    let res = res + x2.mul_neg_add(c(0.5), x);
    fe.mul_add(c(ln2_hi), res)
}

/// `-y.round()` (half away from zero, as `f32::round`) for `-2^23 < y <= 0`, in five
/// operations where `f32x8::round`'s general case (any sign, any size) takes eleven:
/// `trunc(|y| + 0.5)`, except that 0.5's predecessor, which the addition rounds up
/// to 1, gives 0.
#[inline(always)]
fn neg_round_nonpositive(y: f32x8) -> f32x8 {
    let a = -y;
    (a + f32x8::HALF).trunc() & a.simd_ne(f32x8::splat(0.5f32.next_down()))
}

/// Eight lanes from a slice of at least 8.
#[inline(always)]
fn load8(s: &[f32]) -> f32x8 {
    f32x8::new([s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7]])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_max_index_is_the_scalar_argmax_with_ties_to_the_lower_index() {
        // The compare-and-branch loop it replaces: the first index of the largest.
        fn scalar(w: &[f32]) -> usize {
            let mut best = 0;
            for (i, &x) in w.iter().enumerate() {
                if x > w[best] {
                    best = i;
                }
            }
            best
        }
        let mut rng = crate::rng::stream(7, 7);
        use rand_xoshiro::rand_core::Rng;
        for len in [0usize, 1, 7, 8, 9, 31, 64, 100, 4096] {
            for round in 0..20 {
                // Few distinct values, so ties (and ties across chunks) are common.
                let w: Vec<f32> = (0..len)
                    .map(|_| (rng.next_u32() % (3 + round)) as f32 * 0.25)
                    .collect();
                assert_eq!(super::first_max_index(&w), scalar(&w), "{w:?}");
            }
        }
        let mut w = vec![0.5f32; 20];
        w[3] = f32::NAN;
        w[11] = 0.75;
        assert_eq!(super::first_max_index(&w), 11);
    }

    #[test]
    fn ln_normal_is_wides_ln_bit_for_bit_on_normal_numbers() {
        // Against `f32x8::ln` itself: every exponent from the smallest normal up, with
        // mantissas at and around the reduction's split (sqrt(2)/2) and at random, and
        // the guided weights' range (MIN_POSITIVE to 1) densely.
        let mut rng = crate::rng::stream(7, 7);
        let mut xs = vec![
            f32::MIN_POSITIVE,
            1.0,
            0.5,
            f32::MAX,
            std::f32::consts::FRAC_1_SQRT_2,
        ];
        for e in 1u32..255 {
            for m in [0u32, 1, 0x3504F3, 0x3504F4, 0x3504F2, 0x7F_FFFF] {
                xs.push(f32::from_bits(e << 23 | m));
            }
            for _ in 0..64 {
                let m = crate::rng::uniform_index(&mut rng, 1 << 23) as u32;
                xs.push(f32::from_bits(e << 23 | m));
            }
        }
        for k in 0..200_000u32 {
            xs.push(f32::from_bits(f32::MIN_POSITIVE.to_bits() + k * 5323));
        }
        xs.retain(|x| x.is_normal() && *x > 0.0);
        for chunk in xs.chunks_exact(8) {
            let x = f32x8::from(<[f32; 8]>::try_from(chunk).unwrap());
            let (got, want) = (ln_normal(x).to_array(), x.ln().to_array());
            for i in 0..8 {
                assert_eq!(got[i].to_bits(), want[i].to_bits(), "ln({:e})", chunk[i]);
            }
        }
    }

    #[test]
    fn exp_nonpositive_is_within_two_ulp_of_exp() {
        // Error in units of want * epsilon (between a half and one ulp of want).
        let mut worst = 0.0f64;
        for i in 0..=86_000 {
            let x = -(i as f32) * 0.001;
            let got = exp_nonpositive(f32x8::splat(x)).to_array()[0];
            let want = x.exp();
            let ulp = f64::from(want) * f64::from(f32::EPSILON);
            worst = worst.max((f64::from(got) - f64::from(want)).abs() / ulp);
        }
        assert!(worst <= 2.5, "{worst} ulp");
        assert_eq!(exp_nonpositive(f32x8::splat(0.0)).to_array()[0], 1.0);
        // Far below the range: tiny and finite.
        let v = exp_nonpositive(f32x8::splat(-1e4)).to_array()[0];
        assert!(v > 0.0 && v < 1e-37);
    }

    #[test]
    fn neg_round_nonpositive_is_minus_f32_round() {
        // Every f32 from -0 down to -126 at a stride of 7 bit patterns, then the
        // halves and their neighbours, where rounding turns.
        let mut ys: Vec<f32> = (0x8000_0000u32..=(-126.0f32).to_bits())
            .step_by(7)
            .map(f32::from_bits)
            .collect();
        for h in 0..126 {
            let half = -(h as f32) - 0.5;
            ys.extend([half, half.next_up(), half.next_down(), -(h as f32)]);
        }
        ys.extend([0.0, -0.5f32.next_down(), -0.5f32.next_down().next_down()]);
        for y in ys {
            let got = neg_round_nonpositive(f32x8::splat(y)).to_array()[0];
            assert_eq!(got, -y.round(), "y = {y:e}");
        }
    }

    #[test]
    fn blend_matches_eq3_by_hand() {
        // logits of the hand case in tests/filter_engine.rs; weights uniform, alpha 0.5.
        let mut logits = [
            2.0f32,
            2.0 / 2f32.sqrt(),
            2.0 / 3f32.sqrt(),
            2.0 / 20f32.sqrt(),
        ];
        let mut w = [0.25f32; 4];
        let min_w = blend_weights(&mut w, &mut logits, 0.5);
        // Computed in float64 with numpy: 0.5*0.25 + 0.5*softmax(logits).
        let expected = [
            0.3525049855750723,
            0.2516447237052508,
            0.22269717964659574,
            0.17315311107308118,
        ];
        for (got, want) in w.iter().zip(expected) {
            assert!((f64::from(*got) - want).abs() < 1e-6, "{got} vs {want}");
        }
        assert_eq!(min_w, w[3]);
    }

    #[test]
    fn blend_is_the_same_on_the_simd_body_and_the_tail() {
        // 19 lanes: two 8-lane chunks and a 3-lane tail, identical values.
        let mut logits = [1.5f32; 19];
        let mut w = [0.1f32; 19];
        blend_weights(&mut w, &mut logits, 0.25);
        assert!(w.iter().all(|&x| (x - w[0]).abs() < 1e-7), "{w:?}");
        assert!((w[0] - (0.025 + 0.75 / 19.0)).abs() < 1e-6);
    }

    #[test]
    fn blend_finds_the_max_and_the_min_at_every_length() {
        // Lengths around the 8- and 32-lane blocks; the max and min anywhere, the
        // tail included. exp(max - max) is exactly 1, so the max's slot shows it.
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 40) as f32 / (1u64 << 24) as f32
        };
        for j in [1, 7, 8, 9, 31, 32, 33, 63, 100, 1000, 4096, 4103] {
            for spot in [0, j / 2, j - 1] {
                let mut logits: Vec<f32> = (0..j).map(|_| 2.0 * next()).collect();
                let mut w: Vec<f32> = (0..j).map(|_| 0.5 + next()).collect();
                logits[spot] = 3.0;
                w[(spot + 1) % j] = 0.01;
                let min_w = blend_weights(&mut w, &mut logits, 0.5);
                assert_eq!(logits[spot], 1.0, "J {j}, max at {spot}");
                assert!(logits.iter().all(|&e| e <= 1.0));
                let want = w.iter().copied().fold(f32::INFINITY, f32::min);
                assert_eq!(min_w, want, "J {j}");
            }
        }
    }
}
