//! Batched, branch-free LBF kernels over [`LbfColumns`], 8 lanes at a time with `wide`.
//!
//! Data-dependent parts of the observation (the row-major order of the visible
//! food, the compacted agent slots) are computed with lane masks and ranks, not
//! per-lane branches. The squared distance is accumulated in the observation's
//! entry order, so logits equal the scalar path's bit for bit.

// Lanes of each entity field are parallel arrays indexed together by entity.
#![allow(clippy::needless_range_loop)]

use super::particles::LbfColumns;
use super::state::Action;
use wide::{f32x8, i8x16, i16x8, i16x16, i32x8, u8x16};

/// The static numbers a kernel needs.
#[derive(Clone, Copy, Debug)]
pub struct KernelShape {
    /// Grid rows.
    pub rows: usize,
    /// Grid columns.
    pub cols: usize,
    /// View radius.
    pub sight: usize,
    /// Agents.
    pub agents: usize,
    /// Food slots.
    pub foods: usize,
    /// Whether agent entries carry levels.
    pub levels: bool,
}

/// Marks the runtime-sized instantiation of a kernel.
pub(crate) const DYN: usize = usize::MAX;

/// Entity counts: compile-time constants in the specialised kernels (so loops
/// unroll and lanes stay in registers), the shape's values in the `DYN` one.
#[inline(always)]
pub(crate) fn counts<const N: usize, const F: usize>(shape: &KernelShape) -> (usize, usize) {
    (
        if N == DYN { shape.agents } else { N },
        if F == DYN { shape.foods } else { F },
    )
}

/// Calls the kernel specialised for the shape's entity counts (1-4 agents, 0-4
/// food slots, which cover the common configs), else the runtime-sized one.
macro_rules! dispatch {
    ($shape:expr, $kernel:ident($($arg:expr),*)) => {
        match ($shape.agents, $shape.foods) {
            (1, 0) => $kernel::<1, 0, 1, 0>($($arg),*),
            (1, 1) => $kernel::<1, 1, 1, 1>($($arg),*),
            (1, 2) => $kernel::<1, 2, 1, 2>($($arg),*),
            (1, 3) => $kernel::<1, 3, 1, 3>($($arg),*),
            (1, 4) => $kernel::<1, 4, 1, 4>($($arg),*),
            (2, 0) => $kernel::<2, 0, 2, 0>($($arg),*),
            (2, 1) => $kernel::<2, 1, 2, 1>($($arg),*),
            (2, 2) => $kernel::<2, 2, 2, 2>($($arg),*),
            (2, 3) => $kernel::<2, 3, 2, 3>($($arg),*),
            (2, 4) => $kernel::<2, 4, 2, 4>($($arg),*),
            (3, 0) => $kernel::<3, 0, 3, 0>($($arg),*),
            (3, 1) => $kernel::<3, 1, 3, 1>($($arg),*),
            (3, 2) => $kernel::<3, 2, 3, 2>($($arg),*),
            (3, 3) => $kernel::<3, 3, 3, 3>($($arg),*),
            (3, 4) => $kernel::<3, 4, 3, 4>($($arg),*),
            (4, 0) => $kernel::<4, 0, 4, 0>($($arg),*),
            (4, 1) => $kernel::<4, 1, 4, 1>($($arg),*),
            (4, 2) => $kernel::<4, 2, 4, 2>($($arg),*),
            (4, 3) => $kernel::<4, 3, 4, 3>($($arg),*),
            (4, 4) => $kernel::<4, 4, 4, 4>($($arg),*),
            _ => $kernel::<
                { $crate::envs::lbf::kernels::DYN },
                { $crate::envs::lbf::kernels::DYN },
                { $crate::envs::lbf::particles::MAX_ENTITIES },
                { $crate::envs::lbf::particles::MAX_ENTITIES },
            >($($arg),*),
        }
    };
}

pub(crate) use dispatch;

/// `for $j in 0..$n $body`, written out for n = 1..=4 so that `$j` is a constant in
/// each copy (the observer's index then folds away in the agent-slot selects).
macro_rules! unroll {
    ($n:expr, $j:ident, $body:block) => {
        match $n {
            1 => unroll!(@ $j, $body, 0),
            2 => unroll!(@ $j, $body, 0, 1),
            3 => unroll!(@ $j, $body, 0, 1, 2),
            4 => unroll!(@ $j, $body, 0, 1, 2, 3),
            _ => {
                for $j in 0..$n $body
            }
        }
    };
    (@ $j:ident, $body:block, $($k:literal),*) => {{
        $({
            let $j: usize = $k;
            $body
        })*
    }};
}

const LANES: usize = 8;

/// Lanes of the `i16x16` kernels.
const WIDE: usize = 16;

/// Eight `u8` lanes of one column.
type Chunk = [u8; LANES];

/// Eight `u8` lanes widened to `f32x8` (zero-extend, then convert: 2 instructions on AVX2).
#[inline(always)]
fn widen(chunk: &Chunk) -> f32x8 {
    let mut bytes = [0u8; 16];
    bytes[..LANES].copy_from_slice(chunk);
    f32x8::from_i32x8(i32x8::from_i16x8(i16x8::from_u8x16_low(u8x16::new(bytes))))
}

#[inline(always)]
fn ones(mask: f32x8) -> f32x8 {
    mask & f32x8::ONE
}

/// The batch's columns as 8-lane chunks, one slice per field and entity, each
/// exactly `stride / 8` chunks long (so indexing by chunk needs no bounds check in
/// the loop). `A` and `G` are the agent and food capacities of the arrays; slots
/// past the batch's counts hold empty slices.
struct Columns<C, const A: usize, const G: usize> {
    ar: [C; A],
    ac: [C; A],
    al: [C; A],
    fr: [C; G],
    fc: [C; G],
    fl: [C; G],
}

impl<C, const A: usize, const G: usize> Columns<C, A, G> {
    /// Splits `columns` (whole columns of `stride` bytes in the batch's order) into
    /// per-field chunk slices; `empty` fills the unused slots.
    fn split<I: Iterator<Item = C>>(
        mut columns: I,
        n: usize,
        nf: usize,
        empty: impl Fn() -> C,
    ) -> Self {
        let mut take = |count: usize, k: usize| {
            if k < count {
                columns.next().unwrap_or_else(&empty)
            } else {
                empty()
            }
        };
        let ar = std::array::from_fn(|a| take(n, a));
        let ac = std::array::from_fn(|a| take(n, a));
        let al = std::array::from_fn(|a| take(n, a));
        let fr = std::array::from_fn(|f| take(nf, f));
        let fc = std::array::from_fn(|f| take(nf, f));
        let fl = std::array::from_fn(|f| take(nf, f));
        Self {
            ar,
            ac,
            al,
            fr,
            fc,
            fl,
        }
    }
}

/// Read-only chunk views of a batch.
fn chunks<const A: usize, const G: usize>(
    batch: &LbfColumns,
    n: usize,
    nf: usize,
) -> Columns<&[Chunk], A, G> {
    let (stride, count) = (batch.stride(), batch.columns());
    let columns = batch.bytes()[..count * stride]
        .chunks_exact(stride)
        .map(|c| c.as_chunks::<LANES>().0);
    Columns::split(columns, n, nf, || &[])
}

/// Mutable chunk views of a batch, `W` lanes per chunk.
fn chunks_mut<const A: usize, const G: usize, const W: usize>(
    batch: &mut LbfColumns,
    n: usize,
    nf: usize,
) -> Columns<&mut [[u8; W]], A, G> {
    let (stride, count) = (batch.stride(), batch.columns());
    let columns = batch.bytes_mut()[..count * stride]
        .chunks_exact_mut(stride)
        .map(|c| c.as_chunks_mut::<W>().0);
    Columns::split(columns, n, nf, || &mut [])
}

/// Motion (SPEC_LBF §6): masking, simultaneous moves with swaps and overlaps,
/// loading groups and food removal, for every particle at once.
///
/// Loading by groups of the adjacent loaders equals the package's set-order loop
/// on every reachable state (no cell touches two foods), which mutation keeps.
pub fn motion(shape: &KernelShape, batch: &mut LbfColumns, actions: &[Action]) {
    dispatch!(shape, motion_impl(shape, batch, actions))
}

fn motion_impl<const N: usize, const F: usize, const A: usize, const G: usize>(
    shape: &KernelShape,
    batch: &mut LbfColumns,
    actions: &[Action],
) {
    let (n, nf) = counts::<N, F>(shape);
    // Sixteen lanes of i16: every value (cells, levels, their sums) is below 2^15.
    let zero = i16x16::splat(0);
    let one = i16x16::splat(1);
    let rows_m1 = i16x16::splat(shape.rows as i16 - 1);
    let cols_m1 = i16x16::splat(shape.cols as i16 - 1);
    let chunk_count = batch.stride() / WIDE;
    let cols = chunks_mut::<A, G, WIDE>(batch, n, nf);
    let actions: [Action; A] =
        std::array::from_fn(|a| actions.get(a).copied().unwrap_or(Action::None));
    let widen = |c: &[u8; WIDE]| i16x16::from(u8x16::new(*c));
    let agents = |c: &[&mut [[u8; WIDE]]; A], k: usize| -> [i16x16; A] {
        std::array::from_fn(|a| if a < n { widen(&c[a][k]) } else { zero })
    };
    let foods = |c: &[&mut [[u8; WIDE]]; G], k: usize| -> [i16x16; G] {
        std::array::from_fn(|f| if f < nf { widen(&c[f][k]) } else { zero })
    };
    let narrow = |v: i16x16| -> [u8; WIDE] { bytemuck::cast(i8x16::from_i16x16_truncate(v)) };
    for k in 0..chunk_count {
        let (mut ar, mut ac, al) = (
            agents(&cols.ar, k),
            agents(&cols.ac, k),
            agents(&cols.al, k),
        );
        let (fr, fc, mut fl) = (foods(&cols.fr, k), foods(&cols.fc, k), foods(&cols.fl, k));
        let alive: [i16x16; G] = std::array::from_fn(|f| fl[f].simd_gt(zero));
        let food_at = |r: i16x16, c: i16x16| {
            let mut m = zero;
            for f in 0..nf {
                m |= alive[f] & fr[f].simd_eq(r) & fc[f].simd_eq(c);
            }
            m
        };
        let mut tr = [zero; A];
        let mut tc = [zero; A];
        let mut loader = [zero; A];
        unroll!(n, a, {
            let (r, c) = (ar[a], ac[a]);
            let (mut nr, mut nc) = (r, c);
            match actions[a] {
                Action::None => {}
                Action::North => {
                    let up = r - one;
                    nr = (r.simd_gt(zero) & !food_at(up, c)).select(up, r);
                }
                Action::South => {
                    let down = r + one;
                    nr = (r.simd_lt(rows_m1) & !food_at(down, c)).select(down, r);
                }
                Action::West => {
                    let left = c - one;
                    nc = (c.simd_gt(zero) & !food_at(r, left)).select(left, c);
                }
                Action::East => {
                    let right = c + one;
                    nc = (c.simd_lt(cols_m1) & !food_at(r, right)).select(right, c);
                }
                Action::Load => {
                    let mut adj = zero;
                    for f in 0..nf {
                        adj |= alive[f] & ((r - fr[f]).abs() + (c - fc[f]).abs()).simd_eq(one);
                    }
                    loader[a] = adj;
                }
            }
            tr[a] = nr;
            tc[a] = nc;
        });
        // A cell claimed by exactly one agent is taken; the claim counts include the mover.
        unroll!(n, a, {
            let mut claims = zero;
            for b in 0..n {
                claims += tr[b].simd_eq(tr[a]) & tc[b].simd_eq(tc[a]) & one;
            }
            let moves = claims.simd_eq(one);
            ar[a] = moves.select(tr[a], ar[a]);
            ac[a] = moves.select(tc[a], ac[a]);
        });
        for f in 0..nf {
            let mut group = zero;
            for a in 0..n {
                let adjacent = ((ar[a] - fr[f]).abs() + (ac[a] - fc[f]).abs()).simd_eq(one);
                group += (loader[a] & adjacent) & al[a];
            }
            let eaten = alive[f] & !group.simd_lt(fl[f]);
            fl[f] = eaten.select(zero, fl[f]);
        }
        for a in 0..n {
            cols.ar[a][k] = narrow(ar[a]);
            cols.ac[a][k] = narrow(ac[a]);
        }
        for f in 0..nf {
            cols.fl[f][k] = narrow(fl[f]);
        }
    }
}

/// Inverse observation fused with the distance and Eq. 2: for every particle,
/// `logits[i] = sum_j 1/sqrt(1 + ||h_j(x_i) - o_j||^2)`, where `h_j` is agent j's
/// exact vector observation (SPEC_LBF §7.1) and `o_j` its (noisy) observation.
pub fn logits(shape: &KernelShape, batch: &LbfColumns, joint_obs: &[f32], out: &mut [f32]) {
    dispatch!(shape, logits_impl(shape, batch, joint_obs, out))
}

fn logits_impl<const N: usize, const F: usize, const A: usize, const G: usize>(
    shape: &KernelShape,
    batch: &LbfColumns,
    joint_obs: &[f32],
    out: &mut [f32],
) {
    let (n, nf) = counts::<N, F>(shape);
    let zero = f32x8::ZERO;
    let minus1 = f32x8::splat(-1.0);
    let s = f32x8::splat(shape.sight as f32);
    let two_s = f32x8::splat(2.0 * shape.sight as f32);
    let grid_cols = f32x8::splat(shape.cols as f32);
    let width = if shape.levels { 3 } else { 2 };
    let obs_len = 3 * nf + width * n;
    let particles = batch.len();
    let cols = chunks::<A, G>(batch, n, nf);
    let (full, tail) = out[..particles].as_chunks_mut::<LANES>();
    for k in 0..full.len() + usize::from(!tail.is_empty()) {
        let Lanes {
            ar,
            ac,
            al,
            fr,
            fc,
            fl,
        } = Lanes::<A, G>::load(&cols, k, n, nf);
        let key: [f32x8; G] = std::array::from_fn(|f| fr[f] * grid_cols + fc[f]);
        let mut logit = zero;
        unroll!(n, j, {
            let o = &joint_obs[j * obs_len..(j + 1) * obs_len];
            let (pr, pc) = (ar[j], ac[j]);
            let (or, oc) = ((pr - s).fast_max(zero), (pc - s).fast_max(zero));
            let mut vis = [zero; G];
            for f in 0..nf {
                vis[f] = fl[f].simd_gt(zero)
                    & (fr[f] - pr).abs().simd_le(s)
                    & (fc[f] - pc).abs().simd_le(s);
            }
            let mut rank = [zero; G];
            for f in 0..nf {
                for g in 0..nf {
                    if g != f {
                        rank[f] += ones(vis[g] & key[g].simd_lt(key[f]));
                    }
                }
            }
            let mut d2 = zero;
            for slot in 0..nf {
                let slot_v = f32x8::splat(slot as f32);
                let (mut hr, mut hc, mut hl) = (minus1, minus1, zero);
                for f in 0..nf {
                    let m = vis[f] & rank[f].simd_eq(slot_v);
                    hr = m.select(fr[f] - or, hr);
                    hc = m.select(fc[f] - oc, hc);
                    hl = m.select(fl[f], hl);
                }
                d2 += sq(hr - f32x8::splat(o[3 * slot]));
                d2 += sq(hc - f32x8::splat(o[3 * slot + 1]));
                d2 += sq(hl - f32x8::splat(o[3 * slot + 2]));
            }
            // Agent slots: self first, then the visible others by index, compacted.
            let mut slot_of = [zero; A];
            let mut seen = [zero; A];
            let mut count = f32x8::ONE;
            for b in 0..n {
                if b == j {
                    continue;
                }
                let (lr, lc) = (ar[b] - or, ac[b] - oc);
                seen[b] =
                    lr.simd_ge(zero) & lr.simd_le(two_s) & lc.simd_ge(zero) & lc.simd_le(two_s);
                slot_of[b] = count;
                count += ones(seen[b]);
            }
            let base = 3 * nf;
            for m in 0..n {
                let (hr, hc, hl) = if m == 0 {
                    (pr - or, pc - oc, al[j])
                } else {
                    let slot = f32x8::splat(m as f32);
                    let (mut hr, mut hc, mut hl) = (minus1, minus1, zero);
                    for b in 0..n {
                        if b != j {
                            let mm = seen[b] & slot_of[b].simd_eq(slot);
                            hr = mm.select(ar[b] - or, hr);
                            hc = mm.select(ac[b] - oc, hc);
                            hl = mm.select(al[b], hl);
                        }
                    }
                    (hr, hc, hl)
                };
                let e = base + width * m;
                d2 += sq(hr - f32x8::splat(o[e]));
                d2 += sq(hc - f32x8::splat(o[e + 1]));
                if shape.levels {
                    d2 += sq(hl - f32x8::splat(o[e + 2]));
                }
            }
            logit += f32x8::ONE / (f32x8::ONE + d2).sqrt();
        });
        let values = logit.to_array();
        match full.get_mut(k) {
            Some(chunk) => *chunk = values,
            None => tail.copy_from_slice(&values[..tail.len()]),
        }
    }
}

#[inline(always)]
fn sq(v: f32x8) -> f32x8 {
    v * v
}

/// Eight particles' fields as lanes (entries past the entity counts stay zero).
struct Lanes<const A: usize, const G: usize> {
    ar: [f32x8; A],
    ac: [f32x8; A],
    al: [f32x8; A],
    fr: [f32x8; G],
    fc: [f32x8; G],
    fl: [f32x8; G],
}

impl<const A: usize, const G: usize> Lanes<A, G> {
    /// Chunk `k` of every field column.
    #[inline(always)]
    fn load<C: AsRef<[Chunk]>>(cols: &Columns<C, A, G>, k: usize, n: usize, nf: usize) -> Self {
        let agents = |c: &[C; A]| {
            std::array::from_fn(|a| {
                if a < n {
                    widen(&c[a].as_ref()[k])
                } else {
                    f32x8::ZERO
                }
            })
        };
        let foods = |c: &[C; G]| {
            std::array::from_fn(|f| {
                if f < nf {
                    widen(&c[f].as_ref()[k])
                } else {
                    f32x8::ZERO
                }
            })
        };
        Lanes {
            ar: agents(&cols.ar),
            ac: agents(&cols.ac),
            al: agents(&cols.al),
            fr: foods(&cols.fr),
            fc: foods(&cols.fc),
            fl: foods(&cols.fl),
        }
    }
}
