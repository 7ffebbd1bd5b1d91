//! Lane windows onto byte columns: the same lanes of every column of a
//! structure-of-arrays buffer (`columns` columns, `stride` bytes apart), bounds-checked
//! once when the window is taken rather than at every column's load and store. The
//! kernels of both test beds touch every column of each group of lanes, and a slice
//! per column costs a multiply and a bounds check each time. And the compaction of byte
//! columns by a kept mask, which both test beds' filters run every update.

use wide::u8x16;

/// The shape of a lane window: `width` bytes at the same start in each of `columns`
/// columns `stride` bytes apart, checked to fit its buffer when taken.
#[derive(Clone, Copy)]
struct WindowSpan {
    stride: usize,
    columns: usize,
    width: usize,
}

impl WindowSpan {
    /// The span at lane `start` of a buffer of `len` bytes.
    ///
    /// # Panics
    /// If a column's `width` bytes at `start` run past the buffer.
    #[inline(always)]
    fn checked(len: usize, (stride, columns): (usize, usize), start: usize, width: usize) -> Self {
        let end = columns
            .checked_sub(1)
            .and_then(|last| last.checked_mul(stride))
            .and_then(|last| last.checked_add(start))
            .and_then(|first| first.checked_add(width));
        assert!(
            end.is_some_and(|end| end <= len),
            "lane window out of range"
        );
        Self {
            stride,
            columns,
            width,
        }
    }

    /// Column `c`'s offset from the window's start.
    ///
    /// # Panics
    /// If `c` is not a column (a constant check when the column count is one).
    #[inline(always)]
    fn offset(self, c: usize) -> usize {
        assert!(c < self.columns, "column out of range");
        c * self.stride
    }
}

/// One group's lanes, `width` bytes at the same start in every column of a batch
/// buffer, bounds-checked once when the window is taken rather than at every
/// column's load and store (the kernels touch all columns of each group).
pub struct LaneWindow<'a> {
    base: *mut u8,
    span: WindowSpan,
    _data: std::marker::PhantomData<&'a mut [u8]>,
}

impl<'a> LaneWindow<'a> {
    /// The window at lane `start` of the columns `layout` = (stride, count) in `data`.
    ///
    /// # Panics
    /// If a column's `width` bytes at `start` run past `data`.
    #[inline(always)]
    pub fn new(data: &'a mut [u8], layout: (usize, usize), start: usize, width: usize) -> Self {
        let span = WindowSpan::checked(data.len(), layout, start, width);
        let base = data.as_mut_ptr().wrapping_add(start);
        Self {
            base,
            span,
            _data: std::marker::PhantomData,
        }
    }

    /// Column `c`'s bytes in the window.
    ///
    /// # Panics
    /// If `c` is not a column.
    #[inline(always)]
    pub fn get(&self, c: usize) -> &[u8] {
        // SAFETY: `checked` made sure that offset(c) + width bytes past `base` lie in
        // the buffer for every column c (`offset` panics for others), and `self`
        // borrows the buffer for 'a.
        unsafe { std::slice::from_raw_parts(self.base.add(self.span.offset(c)), self.span.width) }
    }

    /// Column `c`'s bytes in the window, mutable.
    ///
    /// # Panics
    /// As [`LaneWindow::get`].
    #[inline(always)]
    pub fn get_mut(&mut self, c: usize) -> &mut [u8] {
        // SAFETY: as in `get`; `&mut self` makes this the one live slice of the window.
        unsafe {
            std::slice::from_raw_parts_mut(self.base.add(self.span.offset(c)), self.span.width)
        }
    }
}

/// [`LaneWindow`] over a shared buffer: reads only.
pub struct LaneView<'a> {
    base: *const u8,
    span: WindowSpan,
    _data: std::marker::PhantomData<&'a [u8]>,
}

impl<'a> LaneView<'a> {
    /// As [`LaneWindow::new`].
    ///
    /// # Panics
    /// If a column's `width` bytes at `start` run past `data`.
    #[inline(always)]
    pub fn new(data: &'a [u8], layout: (usize, usize), start: usize, width: usize) -> Self {
        let span = WindowSpan::checked(data.len(), layout, start, width);
        let base = data.as_ptr().wrapping_add(start);
        Self {
            base,
            span,
            _data: std::marker::PhantomData,
        }
    }

    /// Column `c`'s bytes in the window.
    ///
    /// # Panics
    /// If `c` is not a column.
    #[inline(always)]
    pub fn get(&self, c: usize) -> &'a [u8] {
        // SAFETY: as in `LaneWindow::get`; the buffer stays borrowed (shared) for 'a.
        unsafe { std::slice::from_raw_parts(self.base.add(self.span.offset(c)), self.span.width) }
    }
}

/// Keeps the lanes whose bit is set in `mask` (bit `i % 64` of word `i / 64`, for lanes
/// `0..j`), moved to the front of each of the `columns` byte columns `stride` apart in
/// `data`, in index order; returns how many. 32 lanes at a time: one 256-bit byte shuffle
/// per column packs the kept bytes of two 16-lane pairs together, the shuffles and their
/// destinations worked out once per mask word for all columns; then 8 lanes at a time,
/// then lane by lane. Bytes past the kept count are left unspecified. Inlined, so that a
/// caller that knows `columns` as a constant gets the column loops unrolled.
///
/// # Panics
/// If `mask` has fewer than `j.div_ceil(64)` words, `j` exceeds `stride`, or `data` is
/// shorter than `columns * stride`.
#[inline(always)]
pub fn compact_byte_columns(
    data: &mut [u8],
    (stride, columns): (usize, usize),
    j: usize,
    mask: &[u64],
) -> usize {
    assert!(mask.len() * 64 >= j, "the mask must cover every particle");
    assert!(j <= stride, "more particles than lanes");
    assert!(
        data.len() >= columns * stride,
        "the buffer must hold every column"
    );
    let base = data.as_mut_ptr();
    /// Lanes `i..i + 8` at `src` packed by `shuffle` to the 8 bytes at `dst`.
    ///
    /// # Safety
    /// Both 8-byte ranges must lie inside one allocation.
    #[inline(always)]
    unsafe fn pack(src: *const u8, dst: *mut u8, shuffle: u8x16) {
        // SAFETY: the caller's contract.
        unsafe {
            let lanes = u64::from_le_bytes(src.cast::<[u8; 8]>().read_unaligned());
            let packed = bytemuck::cast::<[u64; 2], u8x16>([lanes, 0]).shuffle(shuffle);
            let packed = bytemuck::cast::<u8x16, [u64; 2]>(packed)[0];
            dst.cast::<[u8; 8]>().write_unaligned(packed.to_le_bytes());
        }
    }
    /// Lanes `i..i + 32` at `src` packed as two 16-lane halves, by `shuffles[0]` to
    /// the 16 bytes at `dst[0]` and then by `shuffles[1]` to those at `dst[1]` (one
    /// 256-bit byte shuffle on AVX2).
    ///
    /// # Safety
    /// The 32 bytes at `src` and the 16 at each `dst` must lie inside one allocation.
    #[inline(always)]
    unsafe fn pack32(src: *const u8, dst: [*mut u8; 2], shuffles: [u8x16; 2]) {
        #[cfg(all(target_arch = "x86_64", target_feature = "avx2"))]
        {
            use std::arch::x86_64::{
                __m256i, _mm_storeu_si128, _mm256_castsi256_si128, _mm256_extracti128_si256,
                _mm256_loadu_si256, _mm256_shuffle_epi8,
            };
            // SAFETY: AVX2 is enabled at compile time (the cfg above); the caller's
            // contract covers the 32-byte read and both 16-byte writes, which are
            // made in order (the second may overwrite the first's unused tail).
            unsafe {
                let lanes = _mm256_loadu_si256(src.cast::<__m256i>());
                let packed = _mm256_shuffle_epi8(lanes, bytemuck::cast(shuffles));
                _mm_storeu_si128(dst[0].cast(), _mm256_castsi256_si128(packed));
                _mm_storeu_si128(dst[1].cast(), _mm256_extracti128_si256::<1>(packed));
            }
        }
        #[cfg(not(all(target_arch = "x86_64", target_feature = "avx2")))]
        {
            // SAFETY: the caller's contract, half by half (both halves read first).
            unsafe {
                let halves = [
                    u8x16::new(src.cast::<[u8; 16]>().read_unaligned()),
                    u8x16::new(src.add(16).cast::<[u8; 16]>().read_unaligned()),
                ];
                for h in 0..2 {
                    dst[h]
                        .cast::<[u8; 16]>()
                        .write_unaligned(halves[h].shuffle(shuffles[h]).to_array());
                }
            }
        }
    }
    // Column c's chunk of 8 lanes at lane i packed to lane `out`.
    // SAFETY (every call): out <= i and i + 8 <= j <= stride, so both ranges stay
    // inside column c (`data` holds `columns * stride` bytes, asserted above). The store may overwrite
    // lanes out + kept .. i + 8, all of which are read already.
    let chunk_to = |c: usize, i: usize, out: usize, shuffle: u8x16| {
        let column = c * stride;
        debug_assert!(out <= i && i + 8 <= j && c < columns);
        // SAFETY: see above; `pack`'s ranges are column + i and column + out.
        unsafe { pack(base.add(column + i), base.add(column + out), shuffle) }
    };
    // Two pairs (32 lanes at i) packed to lanes `out[0]` and `out[1]`, with
    // out[0] <= out[1] <= i + 16 and i + 32 <= j, so that as above both stores stay
    // in column c and overwrite only lanes already read.
    let pairs_to = |c: usize, i: usize, out: [usize; 2], shuffles: [u8x16; 2]| {
        let column = c * stride;
        debug_assert!(out[0] <= i && out[1] <= i + 16 && i + 32 <= j && c < columns);
        let dst = out.map(|o| base.wrapping_add(column + o));
        // SAFETY: see above; `pack32`'s ranges are column + i (32 bytes) and
        // column + out[h] (16 bytes each).
        unsafe { pack32(base.add(column + i), dst, shuffles) }
    };
    let mut out = 0;
    // Whole mask words first: the shuffles of the 4 pairs of chunks (16 lanes each)
    // and their destinations worked out once, then each column packed pair after pair.
    for (w, &word) in mask[..j / 64].iter().enumerate() {
        let mut shuffles = [u8x16::splat(0); 4];
        let mut starts = [0usize; 4];
        for k in 0..4 {
            let bits = (word >> (16 * k)) as u16;
            shuffles[k] = pack_pair_shuffle(bits);
            starts[k] = out;
            out += bits.count_ones() as usize;
        }
        for c in 0..columns {
            for h in 0..2 {
                // starts[k] <= 64 w + 16 k (the kept before a pair), as `pairs_to` needs.
                let (k0, k1) = (2 * h, 2 * h + 1);
                pairs_to(
                    c,
                    64 * w + 32 * h,
                    [starts[k0], starts[k1]],
                    [shuffles[k0], shuffles[k1]],
                );
            }
        }
    }
    for chunk in 8 * (j / 64)..j / 8 {
        let bits = (mask[chunk / 8] >> (8 * (chunk % 8))) as u8;
        let shuffle = u8x16::from(PACK_BYTES[usize::from(bits)]);
        for c in 0..columns {
            chunk_to(c, 8 * chunk, out, shuffle);
        }
        out += bits.count_ones() as usize;
    }
    for i in 8 * (j / 8)..j {
        if mask[i / 64] >> (i % 64) & 1 == 1 {
            for c in 0..columns {
                data[c * stride + out] = data[c * stride + i];
            }
            out += 1;
        }
    }
    out
}

/// For each 8-bit mask, the byte shuffle that packs the bytes of its set bits (of 8)
/// to the front, in order (the other lanes: 0x80, which zeroes).
static PACK_BYTES: [[u8; 16]; 256] = pack_bytes_table();

const fn pack_bytes_table() -> [[u8; 16]; 256] {
    let mut table = [[0x80u8; 16]; 256];
    let mut mask = 0;
    while mask < 256 {
        let (mut lane, mut k) = (0, 0);
        while lane < 8 {
            if mask & (1 << lane) != 0 {
                table[mask][k] = lane as u8;
                k += 1;
            }
            lane += 1;
        }
        mask += 1;
    }
    table
}

/// The byte shuffle that packs the bytes of the set bits of a 16-bit mask (of 16
/// lanes) to the front, in order (the other lanes zero): the two 8-lane shuffles side
/// by side, the second's indices moved up 8 lanes, then closed up over the first's
/// unused lanes.
#[inline(always)]
fn pack_pair_shuffle(bits: u16) -> u8x16 {
    let [low, high] = bits.to_le_bytes();
    let first = u64::from_le_bytes(first_half(&PACK_BYTES[usize::from(low)]));
    // Entries are 0..=7 or 0x80, so the bytewise + 8 never carries.
    let second =
        u64::from_le_bytes(first_half(&PACK_BYTES[usize::from(high)])) + 0x0808_0808_0808_0808;
    let side_by_side = bytemuck::cast::<[u64; 2], u8x16>([first, second]);
    side_by_side.shuffle(u8x16::from(CLOSE_UP[low.count_ones() as usize]))
}

/// The first 8 bytes of a shuffle.
#[inline(always)]
fn first_half(shuffle: &[u8; 16]) -> [u8; 8] {
    let mut half = [0; 8];
    half.copy_from_slice(&shuffle[..8]);
    half
}

/// For each count p of 0..=8: the shuffle that keeps lanes 0..p and moves lanes
/// 8..16 down to p..p + 8 (the rest zero).
static CLOSE_UP: [[u8; 16]; 9] = close_up_table();

const fn close_up_table() -> [[u8; 16]; 9] {
    let mut table = [[0x80u8; 16]; 9];
    let mut p = 0;
    while p <= 8 {
        let mut t = 0;
        while t < 16 {
            if t < p {
                table[p][t] = t as u8;
            } else if t < p + 8 {
                table[p][t] = (t + 8 - p) as u8;
            }
            t += 1;
        }
        p += 1;
    }
    table
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lane_windows_read_and_write_each_columns_own_bytes() {
        // Three columns of stride 8 in a 24-byte buffer, byte = 10 * column + lane.
        let mut data: Vec<u8> = (0..24u8).map(|i| 10 * (i / 8) + i % 8).collect();
        let mut window = LaneWindow::new(&mut data, (8, 3), 5, 3);
        assert_eq!(window.get(0), &[5, 6, 7]);
        assert_eq!(window.get(2), &[25, 26, 27]);
        window.get_mut(1).copy_from_slice(&[0, 1, 2]);
        assert_eq!(&data[8..16], &[10, 11, 12, 13, 14, 0, 1, 2]);
        // The last column's bytes end exactly at the buffer's end: the largest window.
        let _ = LaneWindow::new(&mut data, (8, 3), 0, 8);
        // One byte further, a column index past the last, or no columns: refused.
        for (start, width, columns) in [(1, 8, 3), (17, 8, 1), (0, 1, 0)] {
            let taken = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                let _ = LaneWindow::new(&mut data, (8, columns), start, width);
            }));
            assert!(
                taken.is_err(),
                "start {start} width {width} columns {columns}"
            );
        }
        let window = LaneWindow::new(&mut data, (8, 3), 0, 8);
        let read = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| window.get(3).len()));
        assert!(read.is_err());
        // The shared view reads the same bytes and refuses the same ranges.
        let view = LaneView::new(&data, (8, 3), 5, 3);
        assert_eq!(view.get(1), &[0, 1, 2]);
        assert_eq!(view.get(2), &[25, 26, 27]);
        for (start, width, columns) in [(1, 8, 3), (17, 8, 1), (0, 1, 0)] {
            let taken = std::panic::catch_unwind(|| {
                LaneView::new(&data, (8, columns), start, width)
                    .get(0)
                    .len()
            });
            assert!(
                taken.is_err(),
                "start {start} width {width} columns {columns}"
            );
        }
        let read = std::panic::catch_unwind(|| LaneView::new(&data, (8, 3), 0, 8).get(3).len());
        assert!(read.is_err());
    }
}
