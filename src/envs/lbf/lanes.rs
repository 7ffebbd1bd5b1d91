//! The integer lane types the LBF kernels run on, behind one trait: `i16x16` (16
//! particles, any value below 256) and `i8x32` (32 particles, when every cell
//! coordinate and level is below 128, as on every grid up to 127x127). One body of
//! lane code serves both; a model picks `i8x32` when its spec allows.

use std::ops::{Add, AddAssign, BitAnd, BitAndAssign, BitOr, BitOrAssign, Not, Sub};
use wide::{f32x8, i8x16, i8x32, i16x8, i16x16, i32x8, u8x16, u32x8};

/// Integer lanes: `WIDTH` particles per vector, lane masks all ones where true.
pub trait Lanes:
    Copy
    + BitAnd<Output = Self>
    + BitOr<Output = Self>
    + Not<Output = Self>
    + Add<Output = Self>
    + Sub<Output = Self>
    + BitAndAssign
    + BitOrAssign
    + AddAssign
{
    /// Lanes per vector.
    const WIDTH: usize;
    /// A sight that sees every cell of any grid these lanes serve (every cell is within
    /// it of every other). Kernels clamp larger sights to it, so that a sight and its
    /// neighbours (sight + 1, twice the sight, saturating) fit the lanes.
    const FULL_SIGHT: usize;
    /// Every lane `v` (which must fit the lanes).
    fn splat(v: i32) -> Self;
    /// Lane masks (all ones where true).
    fn eq(self, rhs: Self) -> Self;
    /// Lane masks of `self > rhs`.
    fn gt(self, rhs: Self) -> Self;
    /// Lane masks of `self < rhs`.
    fn lt(self, rhs: Self) -> Self;
    /// `if_true` where `self` is all ones, else `if_false`.
    fn choose(self, if_true: Self, if_false: Self) -> Self;
    /// Lane-wise absolute value.
    fn abs(self) -> Self;
    /// Lane-wise maximum.
    fn max(self, rhs: Self) -> Self;
    /// Lane-wise addition that stops at the lanes' largest value (a sum compared with a
    /// value below it stays right).
    fn saturating_add(self, rhs: Self) -> Self;
    /// The lanes as 8 32-bit words (lane pairs or quadruples per word, low lane first).
    fn to_words(self) -> u32x8;
    /// The lanes as floats, 8 per vector in lane order (the first `WIDTH / 8` entries).
    fn to_f32(self) -> [f32x8; 4];
    /// `WIDTH` bytes (values below the lanes' limit) as lanes.
    fn load(bytes: &[u8]) -> Self;
    /// The lanes' low bytes into `out` (at most `WIDTH` of them).
    fn store(self, out: &mut [u8]);
}

macro_rules! lane_ops {
    ($t:ty) => {
        #[inline(always)]
        fn eq(self, rhs: Self) -> Self {
            self.simd_eq(rhs)
        }
        #[inline(always)]
        fn gt(self, rhs: Self) -> Self {
            self.simd_gt(rhs)
        }
        #[inline(always)]
        fn lt(self, rhs: Self) -> Self {
            self.simd_lt(rhs)
        }
        #[inline(always)]
        fn choose(self, if_true: Self, if_false: Self) -> Self {
            self.select(if_true, if_false)
        }
        #[inline(always)]
        fn abs(self) -> Self {
            <$t>::abs(self)
        }
        #[inline(always)]
        fn max(self, rhs: Self) -> Self {
            <$t>::max(self, rhs)
        }
        #[inline(always)]
        fn saturating_add(self, rhs: Self) -> Self {
            <$t>::saturating_add(self, rhs)
        }
        #[inline(always)]
        fn to_words(self) -> u32x8 {
            bytemuck::cast(self)
        }
    };
}

impl Lanes for i16x16 {
    const WIDTH: usize = 16;
    /// Grids below 256 (the `u8` columns).
    const FULL_SIGHT: usize = 255;
    lane_ops!(i16x16);

    #[inline(always)]
    fn to_f32(self) -> [f32x8; 4] {
        let [lo, hi]: [i16x8; 2] = bytemuck::cast(self);
        let f = |h: i16x8| f32x8::from_i32x8(i32x8::from_i16x8(h));
        [f(lo), f(hi), f32x8::ZERO, f32x8::ZERO]
    }

    #[inline(always)]
    fn splat(v: i32) -> Self {
        i16x16::splat(v as i16)
    }

    #[inline(always)]
    fn load(bytes: &[u8]) -> Self {
        let bytes: [u8; 16] = bytes[..16].try_into().expect("16 lanes");
        i16x16::from(u8x16::new(bytes))
    }

    #[inline(always)]
    fn store(self, out: &mut [u8]) {
        let bytes: [u8; 16] = bytemuck::cast(i8x16::from_i16x16_truncate(self));
        if out.len() == 16 {
            out.copy_from_slice(&bytes);
        } else {
            out.copy_from_slice(&bytes[..out.len()]);
        }
    }
}

impl Lanes for i8x32 {
    const WIDTH: usize = 32;
    /// Grids up to 127 (`KernelShape::byte_lanes`).
    const FULL_SIGHT: usize = 126;
    lane_ops!(i8x32);

    #[inline(always)]
    fn to_f32(self) -> [f32x8; 4] {
        let [lo, hi]: [i8x16; 2] = bytemuck::cast(self);
        let (x, y) = (i16x16::from(lo).to_f32(), i16x16::from(hi).to_f32());
        [x[0], x[1], y[0], y[1]]
    }

    #[inline(always)]
    fn splat(v: i32) -> Self {
        i8x32::splat(v as i8)
    }

    #[inline(always)]
    fn load(bytes: &[u8]) -> Self {
        let bytes: [u8; 32] = bytes[..32].try_into().expect("32 lanes");
        bytemuck::cast(bytes)
    }

    #[inline(always)]
    fn store(self, out: &mut [u8]) {
        let bytes: [u8; 32] = bytemuck::cast(self);
        if out.len() == 32 {
            out.copy_from_slice(&bytes);
        } else {
            out.copy_from_slice(&bytes[..out.len()]);
        }
    }
}

/// A group of particles' fields as lanes, `A` agent and `G` food slots of capacity
/// (particle c of the group in lane c): what motion, logits and the refill's mutation
/// load from the columns and store back.
pub struct IntLanes<L, const A: usize, const G: usize> {
    /// Agent rows.
    pub ar: [L; A],
    /// Agent columns.
    pub ac: [L; A],
    /// Agent levels.
    pub al: [L; A],
    /// Food rows.
    pub fr: [L; G],
    /// Food columns.
    pub fc: [L; G],
    /// Food levels (0: no food).
    pub fl: [L; G],
}

impl<L: Lanes, const A: usize, const G: usize> IntLanes<L, A, G> {
    /// A group's fields from a batch's columns in their order (agent rows, columns
    /// and levels, then food rows, columns and levels): `column(c)` loads column c's
    /// lanes. Slots past the `n` agents and `nf` foods are zero.
    #[inline(always)]
    pub fn load(column: impl Fn(usize) -> L, (n, nf): (usize, usize)) -> Self {
        let zero = L::splat(0);
        let agents = |field: usize| {
            std::array::from_fn(|a| if a < n { column(field * n + a) } else { zero })
        };
        let foods = |field: usize| {
            std::array::from_fn(|f| {
                if f < nf {
                    column(3 * n + field * nf + f)
                } else {
                    zero
                }
            })
        };
        Self {
            ar: agents(0),
            ac: agents(1),
            al: agents(2),
            fr: foods(0),
            fc: foods(1),
            fl: foods(2),
        }
    }

    /// Every field back through `store(c, lanes)`, column c as in [`IntLanes::load`].
    #[inline(always)]
    pub fn store(&self, mut store: impl FnMut(usize, L), (n, nf): (usize, usize)) {
        for a in 0..n {
            store(a, self.ar[a]);
            store(n + a, self.ac[a]);
            store(2 * n + a, self.al[a]);
        }
        for f in 0..nf {
            store(3 * n + f, self.fr[f]);
            store(3 * n + nf + f, self.fc[f]);
            store(3 * n + 2 * nf + f, self.fl[f]);
        }
    }
}
