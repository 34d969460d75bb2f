//! Disjoint writes from parallel tasks into one output buffer.
//!
//! Several kernels split their output into pieces (rows of a plane, planes of
//! a volume) that rayon tasks fill independently, but the pieces are not the
//! contiguous chunks `par_chunks_mut` hands out (e.g. row `y` of every
//! channel). [`SharedMut`] is the one place that lends such pieces out.

use std::marker::PhantomData;

/// A mutable buffer that parallel tasks write in disjoint ranges.
///
/// Created from a `&mut [T]` by [`SharedMut::new`], whose contract makes every
/// later [`slice`](SharedMut::slice) call sound; the buffer stays borrowed for
/// `'a`, so nothing else can touch it meanwhile.
pub(crate) struct SharedMut<'a, T> {
    ptr: *mut T,
    len: usize,
    _buffer: PhantomData<&'a mut [T]>,
}

impl<T> Clone for SharedMut<'_, T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for SharedMut<'_, T> {}

// SAFETY: the handle only gives out `&mut [T]` ranges that, by the contract of
// `new`, no two tasks hold at once, which is what sending `&mut [T]` pieces to
// other threads needs (`T: Send`).
unsafe impl<T: Send> Send for SharedMut<'_, T> {}
unsafe impl<T: Send> Sync for SharedMut<'_, T> {}

impl<'a, T> SharedMut<'a, T> {
    /// Lends `buffer` out to parallel tasks.
    ///
    /// # Safety
    ///
    /// As long as the handle (or any copy of it) is used, no two slices
    /// obtained through [`slice`](Self::slice) that are alive at the same
    /// time may overlap: each range is written by one task only, and a task
    /// asks for each of its ranges while no other task holds it. (Bounds are
    /// checked by `slice`; disjointness is the caller's to guarantee, usually
    /// because each task owns distinct rows.)
    pub(crate) unsafe fn new(buffer: &'a mut [T]) -> Self {
        SharedMut {
            ptr: buffer.as_mut_ptr(),
            len: buffer.len(),
            _buffer: PhantomData,
        }
    }

    /// A raw pointer to `buffer[offset]`, for a task whose piece is strided
    /// (e.g. a tile's rows in every output channel, written by a GEMM or a
    /// SIMD kernel with a row stride) and so is not one slice. Writing through
    /// it is `unsafe`: every element written must lie inside the buffer and
    /// belong to this task alone (the contract of [`new`](Self::new), per
    /// element). Panics if `offset` is past the end.
    #[inline]
    pub(crate) fn ptr_at(self, offset: usize) -> *mut T {
        assert!(
            offset <= self.len,
            "SharedMut::ptr_at: {offset} outside a buffer of {}",
            self.len
        );
        self.ptr.wrapping_add(offset)
    }

    /// `buffer[offset..offset + len]`. Panics if the range leaves the buffer.
    #[inline]
    pub(crate) fn slice(self, offset: usize, len: usize) -> &'a mut [T] {
        assert!(
            offset <= self.len && len <= self.len - offset,
            "SharedMut::slice: {offset}..{} outside a buffer of {}",
            offset.saturating_add(len),
            self.len
        );
        // SAFETY: in bounds (checked just above), and by the contract of `new`
        // no other live slice overlaps this range.
        unsafe { std::slice::from_raw_parts_mut(self.ptr.add(offset), len) }
    }
}
