//! Lane windows onto byte columns: the same lanes of every column of a
//! structure-of-arrays buffer (`columns` columns, `stride` bytes apart), bounds-checked
//! once when the window is taken rather than at every column's load and store. The
//! kernels of both test beds touch every column of each group of lanes, and a slice
//! per column costs a multiply and a bounds check each time.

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
