//! Batched, branch-free LBF kernels over [`LbfColumns`], 16 `i16` lanes at a time with `wide`.
//!
//! Data-dependent parts of the observation (the row-major order of the visible
//! food, the compacted agent slots) are computed with lane masks and ranks, not
//! per-lane branches. The squared distance is accumulated in the observation's
//! entry order, so logits equal the scalar path's bit for bit.

// Lanes of each entity field are parallel arrays indexed together by entity.
#![allow(clippy::needless_range_loop)]

use super::lanes::{IntLanes, Lanes};
use super::particles::{LbfColumns, MAX_ENTITIES};
use super::state::Action;
use crate::columns::{LaneView, LaneWindow};
use crate::filter::LogitKernel;
use wide::{f32x8, i8x32, i16x16, u32x8};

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
    /// The highest level an agent or a food can have.
    pub max_level: usize,
}

impl KernelShape {
    /// Every cell coordinate and level is below 128, so the kernels that run on
    /// [`Lanes`] take 32 particles at a time in `i8x32` instead of 16 in `i16x16`.
    pub fn byte_lanes(&self) -> bool {
        self.rows <= 127 && self.cols <= 127 && self.max_level <= 127
    }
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

/// Calls `$loop::<L, N, F, A, G, LUT>` for the shape's lane type (`i8x32` when every
/// value fits a byte lane, else `i16x16`) and whether the logits' table path applies.
macro_rules! by_lanes_and_table {
    ($byte_lanes:expr, $lut:expr, $loop:ident::<$n:ident, $f:ident, $a:ident, $g:ident>($($arg:expr),*)) => {
        match ($byte_lanes, $lut) {
            (true, true) => $loop::<i8x32, $n, $f, $a, $g, true>($($arg),*),
            (true, false) => $loop::<i8x32, $n, $f, $a, $g, false>($($arg),*),
            (false, true) => $loop::<i16x16, $n, $f, $a, $g, true>($($arg),*),
            (false, false) => $loop::<i16x16, $n, $f, $a, $g, false>($($arg),*),
        }
    };
}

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

/// Motion (lbforaging's `step`): masking, simultaneous moves with swaps and overlaps,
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
    if shape.byte_lanes() {
        motion_lanes::<i8x32, N, F, A, G>(shape, batch, actions)
    } else {
        motion_lanes::<i16x16, N, F, A, G>(shape, batch, actions)
    }
}

/// [`motion`] on `L::WIDTH` particles at a time.
#[inline(always)]
fn motion_lanes<L: Lanes, const N: usize, const F: usize, const A: usize, const G: usize>(
    shape: &KernelShape,
    batch: &mut LbfColumns,
    actions: &[Action],
) {
    let (n, nf) = counts::<N, F>(shape);
    let moves = Moves::<L, A>::new(shape, actions);
    // The column count as the shape's constant, so the window's column checks fold.
    let layout = (batch.stride(), 3 * (n + nf));
    assert_eq!(layout.1, batch.columns(), "batch and shape differ");
    let (stride, data) = (batch.stride(), batch.bytes_mut());
    // The stride is a multiple of 64 lanes, so the chunks cover it exactly.
    for at in (0..stride).step_by(L::WIDTH) {
        let mut window = LaneWindow::new(&mut *data, layout, at, L::WIDTH);
        let mut p = IntLanes::<L, A, G>::load(|c| L::load(window.get(c)), (n, nf));
        move_group(&mut p, &moves, (n, nf));
        store_moved(&p, &mut window, (n, nf));
    }
}

/// What [`move_group`] takes from a call's shape and joint action, worked out once.
struct Moves<L, const A: usize> {
    rows_m1: L,
    cols_m1: L,
    actions: [Action; A],
}

impl<L: Lanes, const A: usize> Moves<L, A> {
    #[inline(always)]
    fn new(shape: &KernelShape, actions: &[Action]) -> Self {
        Self {
            rows_m1: L::splat(shape.rows as i32 - 1),
            cols_m1: L::splat(shape.cols as i32 - 1),
            actions: std::array::from_fn(|a| actions.get(a).copied().unwrap_or(Action::None)),
        }
    }
}

/// One step of motion on a group's lanes, in registers.
#[inline(always)]
fn move_group<L: Lanes, const A: usize, const G: usize>(
    p: &mut IntLanes<L, A, G>,
    moves: &Moves<L, A>,
    (n, nf): (usize, usize),
) {
    // Cells and levels fit the lanes (`byte_lanes` for i8); claim counts are at most
    // n, and a loading group's level sum saturates (it is only compared with a level).
    let splat = L::splat;
    let zero = splat(0);
    let one = splat(1);
    let (rows_m1, cols_m1, actions) = (moves.rows_m1, moves.cols_m1, &moves.actions);
    let (ar, ac, al) = (&mut p.ar, &mut p.ac, &p.al);
    let (fr, fc, fl) = (&p.fr, &p.fc, &mut p.fl);
    let alive: [L; G] = std::array::from_fn(|f| fl[f].gt(zero));
    let food_at = |r: L, c: L| {
        let mut m = zero;
        for f in 0..nf {
            m |= alive[f] & fr[f].eq(r) & fc[f].eq(c);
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
                nr = (r.gt(zero) & !food_at(up, c)).choose(up, r);
            }
            Action::South => {
                let down = r + one;
                nr = (r.lt(rows_m1) & !food_at(down, c)).choose(down, r);
            }
            Action::West => {
                let left = c - one;
                nc = (c.gt(zero) & !food_at(r, left)).choose(left, c);
            }
            Action::East => {
                let right = c + one;
                nc = (c.lt(cols_m1) & !food_at(r, right)).choose(right, c);
            }
            Action::Load => {
                // |dr| + |dc| may wrap in i8 lanes (up to 252), but never to 1.
                let mut adj = zero;
                for f in 0..nf {
                    adj |= alive[f] & ((r - fr[f]).abs() + (c - fc[f]).abs()).eq(one);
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
            claims += tr[b].eq(tr[a]) & tc[b].eq(tc[a]) & one;
        }
        let taken = claims.eq(one);
        ar[a] = taken.choose(tr[a], ar[a]);
        ac[a] = taken.choose(tc[a], ac[a]);
    });
    for f in 0..nf {
        let mut group = zero;
        for a in 0..n {
            let adjacent = ((ar[a] - fr[f]).abs() + (ac[a] - fc[f]).abs()).eq(one);
            group = group.saturating_add((loader[a] & adjacent) & al[a]);
        }
        let eaten = alive[f] & !group.lt(fl[f]);
        fl[f] = eaten.choose(zero, fl[f]);
    }
}

/// Stores what motion changes, agent cells and food levels (columns as in `IntLanes`).
#[inline(always)]
fn store_moved<L: Lanes, const A: usize, const G: usize>(
    p: &IntLanes<L, A, G>,
    window: &mut LaneWindow<'_>,
    (n, nf): (usize, usize),
) {
    for a in 0..n {
        p.ar[a].store(window.get_mut(a));
        p.ac[a].store(window.get_mut(n + a));
    }
    for f in 0..nf {
        p.fl[f].store(window.get_mut(3 * n + 2 * nf + f));
    }
}

/// Inverse observation fused with the distance and Eq. 2: for every particle,
/// `logits[i] = sum_j 1/sqrt(1 + ||h_j(x_i) - o_j||^2)`, where `h_j` is agent j's
/// exact vector observation (lbforaging's `_make_gym_obs`) and `o_j` its (noisy)
/// observation; with [`LogitKernel::NegSquaredDistance`], `-sum_j ||h_j(x_i) - o_j||^2`.
pub fn logits(
    shape: &KernelShape,
    kernel: LogitKernel,
    batch: &LbfColumns,
    joint_obs: &[f32],
    out: &mut [f32],
) {
    logits_from(shape, kernel, batch, 0, joint_obs, out)
}

/// [`logits`] for particles `from..`: the group holding `from` starts at a lane
/// boundary, so `out[..from]` may be written too (with those particles' logits).
pub fn logits_from(
    shape: &KernelShape,
    kernel: LogitKernel,
    batch: &LbfColumns,
    from: usize,
    joint_obs: &[f32],
    out: &mut [f32],
) {
    dispatch!(
        shape,
        logits_impl(shape, kernel, batch, from, joint_obs, out)
    )
}

fn logits_impl<const N: usize, const F: usize, const A: usize, const G: usize>(
    shape: &KernelShape,
    kernel: LogitKernel,
    batch: &LbfColumns,
    from: usize,
    joint_obs: &[f32],
    out: &mut [f32],
) {
    if shape.byte_lanes() {
        logits_lanes::<i8x32, N, F, A, G>(shape, kernel, batch, from, joint_obs, out)
    } else {
        logits_lanes::<i16x16, N, F, A, G>(shape, kernel, batch, from, joint_obs, out)
    }
}

/// [`logits`] on `L::WIDTH` particles at a time.
#[inline(always)]
fn logits_lanes<L: Lanes, const N: usize, const F: usize, const A: usize, const G: usize>(
    shape: &KernelShape,
    kernel: LogitKernel,
    batch: &LbfColumns,
    from: usize,
    joint_obs: &[f32],
    out: &mut [f32],
) {
    let (n, nf) = counts::<N, F>(shape);
    let layout = (batch.stride(), 3 * (n + nf));
    assert_eq!(layout.1, batch.columns(), "batch and shape differ");
    let (lut, tables) = entry_tables::<N, F>(shape, joint_obs);
    let inputs = LogitInputs::<L>::new(shape, kernel, &tables, joint_obs);
    let first = from - from % L::WIDTH;
    if lut {
        logits_groups::<L, N, F, A, G, true>(shape, batch, layout, first, &inputs, out);
    } else {
        logits_groups::<L, N, F, A, G, false>(shape, batch, layout, first, &inputs, out);
    }
}

/// Whether the table path applies, and its tables. When every entry takes at most 8
/// values (-1 to 6: a view of sight <= 3 and levels <= 6), each entry's squared
/// difference (h - o)^2 comes from an 8-lane table, computed once per call with the
/// scalar path's operations: a shift and a permute per 8 lanes instead of a widen,
/// convert, subtract and multiply.
#[inline(always)]
fn entry_tables<const N: usize, const F: usize>(
    shape: &KernelShape,
    joint_obs: &[f32],
) -> (bool, [[u32x8; LUT_ENTRIES]; LUT_AGENTS]) {
    let (n, nf) = counts::<N, F>(shape);
    let width = if shape.levels { 3 } else { 2 };
    let obs_len = 3 * nf + width * n;
    let lut = N != DYN && shape.sight <= 3 && shape.max_level <= 6;
    // Each table written once (the unused ones as zeros), not zeroed first and then
    // filled: the tables are 3 KB, a kernel call's largest write outside the columns.
    let tables = std::array::from_fn(|j| {
        std::array::from_fn(|e| {
            if !(lut && j < n && e < obs_len) {
                return u32x8::splat(0);
            }
            let o = joint_obs[j * obs_len + e];
            // Entry value h sits at index h & 7 (-1 at 7): see `add_table`.
            u32x8::from(std::array::from_fn(|v| {
                let h = if v == 7 { -1.0 } else { v as f32 };
                let d = h - o;
                (d * d).to_bits()
            }))
        })
    });
    (lut && n <= LUT_AGENTS && obs_len <= LUT_ENTRIES, tables)
}

/// [`motion`] then [`logits`] in one pass: each group is moved in registers, stored,
/// and its logits computed from the same registers. The same values as the two
/// kernels one after the other (a group's motion reads only its own lanes), with one
/// load of the group instead of two, and motion's integer work beside the logits'
/// square roots and divisions, which hold up one port.
pub fn motion_logits(
    shape: &KernelShape,
    kernel: LogitKernel,
    batch: &mut LbfColumns,
    actions: &[Action],
    joint_obs: &[f32],
    out: &mut [f32],
) {
    dispatch!(
        shape,
        motion_logits_impl(shape, kernel, batch, actions, joint_obs, out)
    )
}

fn motion_logits_impl<const N: usize, const F: usize, const A: usize, const G: usize>(
    shape: &KernelShape,
    kernel: LogitKernel,
    batch: &mut LbfColumns,
    actions: &[Action],
    joint_obs: &[f32],
    out: &mut [f32],
) {
    let (lut, tables) = entry_tables::<N, F>(shape, joint_obs);
    by_lanes_and_table!(
        shape.byte_lanes(),
        lut,
        moved_logits::<N, F, A, G>(shape, kernel, batch, actions, &tables, joint_obs, out)
    )
}

/// The loop of [`motion_logits`] on `L::WIDTH` particles at a time.
#[inline(always)]
fn moved_logits<
    L: Lanes,
    const N: usize,
    const F: usize,
    const A: usize,
    const G: usize,
    const LUT: bool,
>(
    shape: &KernelShape,
    kernel: LogitKernel,
    batch: &mut LbfColumns,
    actions: &[Action],
    tables: &[[u32x8; LUT_ENTRIES]; LUT_AGENTS],
    joint_obs: &[f32],
    out: &mut [f32],
) {
    let (n, nf) = counts::<N, F>(shape);
    let moves = Moves::<L, A>::new(shape, actions);
    let inputs = LogitInputs::<L>::new(shape, kernel, tables, joint_obs);
    let layout = (batch.stride(), 3 * (n + nf));
    assert_eq!(layout.1, batch.columns(), "batch and shape differ");
    let (stride, particles) = (batch.stride(), batch.len());
    let data = batch.bytes_mut();
    // Motion covers the whole stride (as `motion` does); logits only the particles.
    for at in (0..stride).step_by(L::WIDTH) {
        let mut window = LaneWindow::new(&mut *data, layout, at, L::WIDTH);
        let mut p = IntLanes::<L, A, G>::load(|c| L::load(window.get(c)), (n, nf));
        move_group(&mut p, &moves, (n, nf));
        store_moved(&p, &mut window, (n, nf));
        if at < particles {
            let values = logit_group::<L, A, G, LUT>(&p, &inputs, (n, nf));
            store_logits::<L>(&values, out, at, particles);
        }
    }
}

/// The loop of [`logits_lanes`] over groups of `L::WIDTH` particles, with the table
/// path (`LUT`) chosen once per call rather than at every entry.
#[inline(always)]
fn logits_groups<
    L: Lanes,
    const N: usize,
    const F: usize,
    const A: usize,
    const G: usize,
    const LUT: bool,
>(
    shape: &KernelShape,
    batch: &LbfColumns,
    layout: (usize, usize),
    first: usize,
    inputs: &LogitInputs<'_, L>,
    out: &mut [f32],
) {
    let (particles, bytes) = (batch.len(), batch.bytes());
    let (n, nf) = counts::<N, F>(shape);
    for start in (first..particles).step_by(L::WIDTH) {
        // Lanes past the particles are read (the stride is a multiple of 64), not used.
        let window = LaneView::new(bytes, layout, start, L::WIDTH);
        let p = IntLanes::<L, A, G>::load(|c| L::load(window.get(c)), (n, nf));
        let values = logit_group::<L, A, G, LUT>(&p, inputs, (n, nf));
        store_logits::<L>(&values, out, start, particles);
    }
}

/// [`logits`] for the particles of `list` only: `out[i]` for each listed `i`, the bits
/// [`logits`] gives it; the rest of `out` is not written. The listed particles' bytes
/// are gathered into lanes, `L::WIDTH` at a time (a short last group repeats its first
/// particle), and observed by the same group kernel: for a list of a few particles in
/// ten or twenty, far less work than every group of the batch.
///
/// # Panics
/// If a listed index is not below the batch's length, or `out` is shorter than it.
pub fn logits_listed(
    shape: &KernelShape,
    kernel: LogitKernel,
    batch: &LbfColumns,
    list: &[u32],
    joint_obs: &[f32],
    out: &mut [f32],
) {
    assert!(
        list.iter()
            .all(|&i| (i as usize) < batch.len() && (i as usize) < out.len()),
        "listed particle out of range"
    );
    dispatch!(
        shape,
        listed_impl(shape, kernel, batch, list, joint_obs, out)
    )
}

fn listed_impl<const N: usize, const F: usize, const A: usize, const G: usize>(
    shape: &KernelShape,
    kernel: LogitKernel,
    batch: &LbfColumns,
    list: &[u32],
    joint_obs: &[f32],
    out: &mut [f32],
) {
    let (lut, tables) = entry_tables::<N, F>(shape, joint_obs);
    by_lanes_and_table!(
        shape.byte_lanes(),
        lut,
        listed_groups::<N, F, A, G>(shape, kernel, batch, list, &tables, joint_obs, out)
    )
}

/// The loop of [`logits_listed`] over groups of `L::WIDTH` listed particles.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn listed_groups<
    L: Lanes,
    const N: usize,
    const F: usize,
    const A: usize,
    const G: usize,
    const LUT: bool,
>(
    shape: &KernelShape,
    kernel: LogitKernel,
    batch: &LbfColumns,
    list: &[u32],
    tables: &[[u32x8; LUT_ENTRIES]; LUT_AGENTS],
    joint_obs: &[f32],
    out: &mut [f32],
) {
    let (n, nf) = counts::<N, F>(shape);
    assert_eq!(3 * (n + nf), batch.columns(), "batch and shape differ");
    let inputs = LogitInputs::<L>::new(shape, kernel, tables, joint_obs);
    let (stride, bytes) = (batch.stride(), batch.bytes());
    // One lane vector's bytes per column (at most MAX_ENTITIES agents and food slots).
    let mut gathered = [[0u8; 32]; 3 * 2 * MAX_ENTITIES];
    for group in list.chunks(L::WIDTH) {
        let mut at = [group[0] as usize; 32];
        for (a, &i) in at.iter_mut().zip(group) {
            *a = i as usize;
        }
        for (c, lanes) in gathered.iter_mut().enumerate().take(3 * (n + nf)) {
            let col = &bytes[c * stride..(c + 1) * stride];
            for (b, &i) in lanes.iter_mut().zip(&at).take(L::WIDTH) {
                *b = col[i];
            }
        }
        let p = IntLanes::<L, A, G>::load(|c| L::load(&gathered[c]), (n, nf));
        let values = logit_group::<L, A, G, LUT>(&p, &inputs, (n, nf));
        for (&i, &v) in group.iter().zip(&values) {
            out[i as usize] = v;
        }
    }
}

/// What [`logit_group`] takes from a call's shape and joint observation, worked out once.
struct LogitInputs<'a, L> {
    /// The sight (clamped to `Lanes::FULL_SIGHT`) and twice it, saturated.
    s: L,
    two_s: L,
    levels: bool,
    /// Eq. 2 (true) or the negated squared distance.
    eq2: bool,
    obs_len: usize,
    tables: &'a [[u32x8; LUT_ENTRIES]; LUT_AGENTS],
    joint_obs: &'a [f32],
}

impl<'a, L: Lanes> LogitInputs<'a, L> {
    #[inline(always)]
    fn new(
        shape: &KernelShape,
        kernel: LogitKernel,
        tables: &'a [[u32x8; LUT_ENTRIES]; LUT_AGENTS],
        joint_obs: &'a [f32],
    ) -> Self {
        // Larger sights see no more cells (`Lanes::FULL_SIGHT`); twice the sight saturates.
        let s = L::splat(shape.sight.min(L::FULL_SIGHT) as i32);
        let width = if shape.levels { 3 } else { 2 };
        Self {
            s,
            two_s: s.saturating_add(s),
            levels: shape.levels,
            eq2: kernel == LogitKernel::Paper,
            obs_len: 3 * shape.foods + width * shape.agents,
            tables,
            joint_obs,
        }
    }
}

/// A group's logits, in particle order (the first `L::WIDTH` values).
#[inline(always)]
fn logit_group<L: Lanes, const A: usize, const G: usize, const LUT: bool>(
    p: &IntLanes<L, A, G>,
    inputs: &LogitInputs<'_, L>,
    (n, nf): (usize, usize),
) -> [f32; 32] {
    // The observation's entries are small integers: computed in integer lanes, then
    // turned into f32 only for the distance, summed in the entry order.
    let splat = L::splat;
    let zero = splat(0);
    let one = splat(1);
    let minus1 = splat(-1);
    let (s, two_s, obs_len) = (inputs.s, inputs.two_s, inputs.obs_len);
    let (tables, joint_obs) = (inputs.tables, inputs.joint_obs);
    let width = if inputs.levels { 3 } else { 2 };
    // Lanes per 32-bit word, and f32 vectors per lane vector.
    let per_word = L::WIDTH / 8;
    let add = |d2: &mut [f32x8; 4], h: L, j: usize, e: usize| {
        if LUT {
            add_table(d2, h, &tables[j][e]);
        } else {
            add_sq(d2, h, joint_obs[j * obs_len + e]);
        }
    };
    let (ar, ac, al, fr, fc, fl) = (&p.ar, &p.ac, &p.al, &p.fr, &p.fc, &p.fl);
    let alive: [L; G] = std::array::from_fn(|f| fl[f].gt(zero));
    // Sums start at -0.0, which adds as the identity (-0 + x = x for every x, +0
    // included), so the first add folds away; the scalar path's 0.0 start gives the
    // same sums, as its terms are never -0.
    let mut logit = [f32x8::splat(-0.0); 4];
    unroll!(n, j, {
        let (pr, pc) = (ar[j], ac[j]);
        let (or, oc) = ((pr - s).max(zero), (pc - s).max(zero));
        let mut vis = [zero; G];
        for f in 0..nf {
            vis[f] = alive[f] & !(fr[f] - pr).abs().gt(s) & !(fc[f] - pc).abs().gt(s);
        }
        // Visible food in row-major order: rank = visible foods before it.
        let mut rank = [zero; G];
        for f in 0..nf {
            for g in 0..nf {
                if g != f {
                    let before = fr[g].lt(fr[f]) | (fr[g].eq(fr[f]) & fc[g].lt(fc[f]));
                    rank[f] += vis[g] & before & one;
                }
            }
        }
        let mut d2 = [f32x8::splat(-0.0); 4];
        for slot in 0..nf {
            let slot_v = splat(slot as i32);
            let (mut hr, mut hc, mut hl) = (minus1, minus1, zero);
            for f in 0..nf {
                let m = vis[f] & rank[f].eq(slot_v);
                hr = m.choose(fr[f] - or, hr);
                hc = m.choose(fc[f] - oc, hc);
                hl = m.choose(fl[f], hl);
            }
            add(&mut d2, hr, j, 3 * slot);
            add(&mut d2, hc, j, 3 * slot + 1);
            add(&mut d2, hl, j, 3 * slot + 2);
        }
        // Agent slots: self first, then the visible others by index, compacted.
        let mut slot_of = [zero; A];
        let mut seen = [zero; A];
        let mut count = one;
        for b in 0..n {
            if b == j {
                continue;
            }
            let (lr, lc) = (ar[b] - or, ac[b] - oc);
            seen[b] = !lr.lt(zero) & !lr.gt(two_s) & !lc.lt(zero) & !lc.gt(two_s);
            slot_of[b] = count;
            count += seen[b] & one;
        }
        let base = 3 * nf;
        for m in 0..n {
            let (hr, hc, hl) = if m == 0 {
                (pr - or, pc - oc, al[j])
            } else {
                let slot = splat(m as i32);
                let (mut hr, mut hc, mut hl) = (minus1, minus1, zero);
                for b in 0..n {
                    if b != j {
                        let mm = seen[b] & slot_of[b].eq(slot);
                        hr = mm.choose(ar[b] - or, hr);
                        hc = mm.choose(ac[b] - oc, hc);
                        hl = mm.choose(al[b], hl);
                    }
                }
                (hr, hc, hl)
            };
            let e = base + width * m;
            add(&mut d2, hr, j, e);
            add(&mut d2, hc, j, e + 1);
            if inputs.levels {
                add(&mut d2, hl, j, e + 2);
            }
        }
        if inputs.eq2 {
            for (l, d) in logit.iter_mut().zip(d2).take(per_word) {
                *l += f32x8::ONE / (f32x8::ONE + d).sqrt();
            }
        } else {
            for (l, d) in logit.iter_mut().zip(d2).take(per_word) {
                *l -= d;
            }
        }
    });
    let mut values = [0.0f32; 32];
    if LUT && per_word == 4 {
        // The table path sums lane g of every word in `logit[g]` (see `add_table`).
        values = crate::simd::interleave4(logit);
    } else if LUT {
        for (g, v) in logit.iter().enumerate().take(per_word) {
            for (w, x) in v.to_array().into_iter().enumerate() {
                values[per_word * w + g] = x;
            }
        }
    } else {
        for (g, v) in logit.iter().enumerate().take(per_word) {
            values[8 * g..8 * g + 8].copy_from_slice(&v.to_array());
        }
    }
    values
}

/// Stores a group's logits at `start` (fewer past the last particle).
#[inline(always)]
fn store_logits<L: Lanes>(values: &[f32; 32], out: &mut [f32], start: usize, particles: usize) {
    let end = (start + L::WIDTH).min(particles);
    if end - start == L::WIDTH {
        // A whole group: a fixed-length copy, so no call to memcpy.
        out[start..start + L::WIDTH].copy_from_slice(&values[..L::WIDTH]);
    } else {
        out[start..end].copy_from_slice(&values[..end - start]);
    }
}

/// Agents and entries per agent the logits' tables hold (the specialised shapes: up to
/// 4 agents, 4 food slots).
const LUT_AGENTS: usize = 4;
const LUT_ENTRIES: usize = 3 * 4 + 3 * 4;

/// `d2 += table[h & 7]` for integer lanes in -1..=6, lane g of every 32-bit word
/// (`WIDTH / 8` lanes per word) summed in `d2[g]`: viewed as words, the lanes need only
/// a shift each to become table indices. The table holds `(h - o)^2` as f32 bits (-1
/// at index 7), so each particle's sum is the scalar path's, bit for bit.
#[inline(always)]
fn add_table<L: Lanes>(d2: &mut [f32x8; 4], h: L, table: &u32x8) {
    let per_word = L::WIDTH / 8;
    let words = h.to_words();
    for (g, d) in d2.iter_mut().enumerate().take(per_word) {
        let idx = words >> (32 / per_word * g) as u32;
        *d += bytemuck::cast::<u32x8, f32x8>(lookup8(table, idx));
    }
}

/// `table[idx & 7]` in every lane. AVX2's permute reads only the low 3 bits of each
/// index; other targets' `shuffle` zeroes lanes of larger indices, so they mask first.
#[inline(always)]
fn lookup8(table: &u32x8, idx: u32x8) -> u32x8 {
    #[cfg(target_feature = "avx2")]
    {
        table.shuffle(idx)
    }
    #[cfg(not(target_feature = "avx2"))]
    {
        table.shuffle(idx & u32x8::splat(7))
    }
}

/// `d2 += (h - o)^2` on the lanes as f32, 8 at a time in lane order (h exact in f32),
/// the same operations, in the same order, as the scalar path's distance.
#[inline(always)]
fn add_sq<L: Lanes>(d2: &mut [f32x8; 4], h: L, o: f32) {
    let values = h.to_f32();
    for (d, v) in d2.iter_mut().zip(values).take(L::WIDTH / 8) {
        *d += sq(v - f32x8::splat(o));
    }
}

#[inline(always)]
fn sq(v: f32x8) -> f32x8 {
    v * v
}
