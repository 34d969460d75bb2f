//! The bilinear corners of one sample point, shared by [`grid_sample`] and
//! the fused cost volume (which must sample exactly as `grid_sample` does).
//!
//! A normalised coordinate is un-normalised per axis,
//!
//! ```text
//! align_corners = true :  ix = (x + 1) · (W − 1)/2
//! align_corners = false:  ix = (x + 1) · W/2 − 1/2
//! ```
//!
//! then with `x0 = ⌊ix⌋`, `y0 = ⌊iy⌋`, `w = ix − x0`, `e = 1 − w`,
//! `n = iy − y0`, `s = 1 − n` the four corners nw, ne, sw, se get weights
//! `s·e, s·w, n·e, n·w`; a corner outside the image is dropped (zero padding,
//! weights not renormalised), and a non-finite or far-away point has none.
//! The evaluation order follows ATen's CPU kernel.
//!
//! [`grid_sample`]: super::grid_sample::grid_sample

use crate::element::Element;

/// The un-normalisation `pixel = (coord + 1) · scale − shift` of one axis of
/// `size` pixels.
#[derive(Clone, Copy)]
pub(crate) struct Axis<T> {
    pub scale: T,
    pub shift: T,
    pub size: usize,
}

impl<T: Element> Axis<T> {
    pub fn new(size: usize, align_corners: bool) -> Self {
        let two = T::of(2.0);
        if align_corners {
            Axis {
                scale: T::of((size.max(1) - 1) as f64) / two,
                shift: T::zero(),
                size,
            }
        } else {
            Axis {
                scale: T::of(size as f64) / two,
                shift: T::of(0.5),
                size,
            }
        }
    }

    /// The pixel coordinate of normalised `coord`.
    #[inline(always)]
    pub fn pixel(&self, coord: T) -> T {
        (coord + T::one()) * self.scale - self.shift
    }

    /// `⌊pixel⌋` if the pixel is close enough to the image to touch it;
    /// `None` for NaN, ±∞ and anything a pixel or more outside.
    #[inline(always)]
    fn floor(&self, pixel: T) -> Option<isize> {
        let inside = pixel > T::of(-1.0) && pixel < T::of(self.size as f64);
        inside.then(|| pixel.floor().as_f64() as isize)
    }
}

/// The four corners of one sample point: flat offsets into a channel plane,
/// bilinear weights (order nw, ne, sw, se), which corners are inside, and the
/// fractional parts needed by the grid gradient.
#[derive(Clone, Copy, Default)]
pub(crate) struct Corners<T> {
    pub offset: [usize; 4],
    pub weight: [T; 4],
    /// Bit k set = corner k inside the image. 0 = the point samples nothing.
    pub mask: u8,
    /// `w = ix − x0`, `n = iy − y0`.
    pub w: T,
    pub n: T,
}

/// [`Corners::mask`] with all four corners inside.
pub(crate) const ALL_CORNERS: u8 = 0b1111;

/// The corners of the sample at pixel coordinates `(ix, iy)` (already
/// un-normalised by `ax`, `ay`).
#[inline(always)]
pub(crate) fn pixel_corners<T: Element>(ix: T, iy: T, ax: &Axis<T>, ay: &Axis<T>) -> Corners<T> {
    let (Some(x0), Some(y0)) = (ax.floor(ix), ay.floor(iy)) else {
        return Corners::default();
    };
    let w = ix - T::of(x0 as f64);
    let n = iy - T::of(y0 as f64);
    let (e, s) = (T::one() - w, T::one() - n);
    let mut c = Corners {
        offset: [0; 4],
        weight: [s * e, s * w, n * e, n * w],
        mask: 0,
        w,
        n,
    };
    for (k, (dy, dx)) in [(0, 0), (0, 1), (1, 0), (1, 1)].into_iter().enumerate() {
        let (cx, cy) = (x0 + dx, y0 + dy);
        if cx >= 0 && cy >= 0 && (cx as usize) < ax.size && (cy as usize) < ay.size {
            c.offset[k] = cy as usize * ax.size + cx as usize;
            c.mask |= 1 << k;
        }
    }
    c
}

/// The corners of the normalised point `(x, y)`.
#[inline(always)]
pub(crate) fn corners<T: Element>(x: T, y: T, ax: &Axis<T>, ay: &Axis<T>) -> Corners<T> {
    pixel_corners(ax.pixel(x), ay.pixel(y), ax, ay)
}
