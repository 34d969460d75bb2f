//! The scalar types a [`Tensor`](crate::Tensor) can hold: `f32` for the network,
//! `f64` for gradient checks and audit runs.

use num_traits::Float;
use std::fmt::{Debug, Display};
use std::iter::Sum;

/// A floating-point element type. Everything numeric goes through this trait so
/// one kernel serves both precisions; only GEMM needs a per-type entry point.
pub trait Element:
    Float
    + Debug
    + Display
    + Default
    + Sum
    + Send
    + Sync
    + 'static
    + std::ops::AddAssign
    + std::ops::MulAssign
{
    /// `"f32"` or `"f64"`, for error messages and dumps.
    const NAME: &'static str;

    /// Converts from `f64` (rounding to nearest for `f32`). Named `of` to stay clear of `num_traits::FromPrimitive`.
    fn of(value: f64) -> Self;

    /// Widens to `f64` exactly (never fails, unlike `ToPrimitive::to_f64`).
    fn as_f64(self) -> f64;

    /// `C = alpha · A·B + beta · C` on raw row-major-or-strided matrices
    /// (`matrixmultiply::sgemm` / `dgemm`; strides in elements).
    ///
    /// # Safety
    /// The pointers and strides must describe valid `m×k`, `k×n` and `m×n`
    /// matrices; `c` must not alias `a` or `b`.
    #[allow(clippy::too_many_arguments)]
    unsafe fn gemm(
        m: usize,
        k: usize,
        n: usize,
        alpha: Self,
        a: *const Self,
        rsa: isize,
        csa: isize,
        b: *const Self,
        rsb: isize,
        csb: isize,
        beta: Self,
        c: *mut Self,
        rsc: isize,
        csc: isize,
    );

    /// This type's buffer pool ([`crate::pool`]).
    fn pool() -> &'static crate::pool::Pool<Self>;
}

impl Element for f32 {
    const NAME: &'static str = "f32";
    fn pool() -> &'static crate::pool::Pool<Self> {
        static POOL: crate::pool::Pool<f32> = crate::pool::Pool::new();
        &POOL
    }
    fn of(value: f64) -> Self {
        value as f32
    }
    fn as_f64(self) -> f64 {
        self as f64
    }
    unsafe fn gemm(
        m: usize,
        k: usize,
        n: usize,
        alpha: Self,
        a: *const Self,
        rsa: isize,
        csa: isize,
        b: *const Self,
        rsb: isize,
        csb: isize,
        beta: Self,
        c: *mut Self,
        rsc: isize,
        csc: isize,
    ) {
        matrixmultiply::sgemm(m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc)
    }
}

impl Element for f64 {
    const NAME: &'static str = "f64";
    fn pool() -> &'static crate::pool::Pool<Self> {
        static POOL: crate::pool::Pool<f64> = crate::pool::Pool::new();
        &POOL
    }
    fn of(value: f64) -> Self {
        value
    }
    fn as_f64(self) -> f64 {
        self
    }
    unsafe fn gemm(
        m: usize,
        k: usize,
        n: usize,
        alpha: Self,
        a: *const Self,
        rsa: isize,
        csa: isize,
        b: *const Self,
        rsb: isize,
        csb: isize,
        beta: Self,
        c: *mut Self,
        rsc: isize,
        csc: isize,
    ) {
        matrixmultiply::dgemm(m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc)
    }
}
