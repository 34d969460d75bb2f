//! Runtime CPU dispatch for hot loops written as plain Rust, and the
//! machine's measured multiply-add peak ([`fma_peak_gflops`]).
//!
//! The crate builds for the x86-64 baseline (SSE2), where the compiler
//! vectorises only 128 bits wide. [`simd_dispatch`] compiles one
//! `#[inline(always)]` function body a second (and third) time with wider
//! instruction sets enabled and picks the best the CPU has at run time. The
//! results are identical on every path: Rust never contracts `a * b + c` into
//! a fused multiply-add by itself, and reductions are not reordered, so the
//! only fused operations are explicit `mul_add`s (exactly rounded everywhere).

/// Defines `fn $name<T: Element>(args)`, which runs `$body(args)` compiled for
/// the best of the listed levels the CPU has, else for the baseline:
///
/// * `simd_dispatch!(fma: name => body(a: A, …))`: AVX-512 (F + VL, with
///   AVX2 and FMA), then AVX2 + FMA;
/// * `simd_dispatch!(avx2: name => body(a: A, …))`: AVX2.
///
/// `$body` must be `#[inline(always)]` so each copy is compiled with the
/// features of the function it is inlined into.
macro_rules! simd_dispatch {
    (fma: $name:ident => $body:ident ($($arg:ident : $ty:ty),* $(,)?)) => {
        #[allow(clippy::too_many_arguments)]
        fn $name<T: Element>($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn avx512<T: Element>($($arg: $ty),*) {
                    $body($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn avx2<T: Element>($($arg: $ty),*) {
                    $body($($arg),*)
                }
                if std::is_x86_feature_detected!("avx512f")
                    && std::is_x86_feature_detected!("avx512vl")
                    && std::is_x86_feature_detected!("fma")
                {
                    // SAFETY: the CPU has these features (checked just above).
                    return unsafe { avx512($($arg),*) };
                }
                if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                    // SAFETY: as above.
                    return unsafe { avx2($($arg),*) };
                }
            }
            $body($($arg),*)
        }
    };
    (avx2: $name:ident => $body:ident ($($arg:ident : $ty:ty),* $(,)?)) => {
        #[allow(clippy::too_many_arguments)]
        fn $name<T: Element>($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn avx2<T: Element>($($arg: $ty),*) {
                    $body($($arg),*)
                }
                if std::is_x86_feature_detected!("avx2") {
                    // SAFETY: the CPU supports AVX2 (checked just above).
                    return unsafe { avx2($($arg),*) };
                }
            }
            $body($($arg),*)
        }
    };
}

pub(crate) use simd_dispatch;

use crate::element::Element;
use std::time::{Duration, Instant};

/// Independent multiply-add chains of [`fma_chains`]: 12 vectors of 16
/// `f32` lanes, more than FMA latency × FMA ports (4 × 2 on current x86),
/// so the loop is bound by FMA throughput alone.
const CHAINS: usize = 12;
const LANES: usize = 16;

simd_dispatch!(fma: fma_chains => fma_chains_body(iters: usize, out: &mut T));

/// `iters` rounds of `v = v·a + b` on every lane of [`CHAINS`] × [`LANES`]
/// accumulators; writes their sum to `out` so nothing is optimised away.
/// The accumulators are named locals (as in the cost kernels) so they stay
/// in registers: one vector FMA per chain and round.
#[inline(always)]
fn fma_chains_body<T: Element>(iters: usize, out: &mut T) {
    let (a, b) = (T::of(0.999_999), T::of(1e-6));
    let one = [T::one(); LANES];
    let [mut c0, mut c1, mut c2, mut c3, mut c4, mut c5] = [one; 6];
    let [mut c6, mut c7, mut c8, mut c9, mut c10, mut c11] = [one; 6];
    for _ in 0..iters {
        for i in 0..LANES {
            c0[i] = c0[i].mul_add(a, b);
            c1[i] = c1[i].mul_add(a, b);
            c2[i] = c2[i].mul_add(a, b);
            c3[i] = c3[i].mul_add(a, b);
            c4[i] = c4[i].mul_add(a, b);
            c5[i] = c5[i].mul_add(a, b);
            c6[i] = c6[i].mul_add(a, b);
            c7[i] = c7[i].mul_add(a, b);
            c8[i] = c8[i].mul_add(a, b);
            c9[i] = c9[i].mul_add(a, b);
            c10[i] = c10[i].mul_add(a, b);
            c11[i] = c11[i].mul_add(a, b);
        }
    }
    let all = [c0, c1, c2, c3, c4, c5, c6, c7, c8, c9, c10, c11];
    *out = all.iter().flatten().fold(T::zero(), |s, &v| s + v);
}

/// The machine's measured `f32` multiply-add peak in GFLOP/s (an FMA counts
/// as 2 FLOPs) with `threads` threads running [`fma_chains`] together for
/// about `seconds`, compiled for the widest FMA instructions the CPU has
/// (AVX-512, else AVX2, else the baseline's separate multiply and add).
/// The ceiling any kernel's GFLOP/s is compared with.
pub fn fma_peak_gflops(threads: usize, seconds: f64) -> f64 {
    const ITERS: usize = 1 << 16;
    let threads = threads.max(1);
    let budget = Duration::from_secs_f64(seconds.max(0.01));
    let barrier = std::sync::Barrier::new(threads);
    let start = Instant::now();
    let rounds: usize = std::thread::scope(|scope| {
        let workers: Vec<_> = (0..threads)
            .map(|_| {
                scope.spawn(|| {
                    barrier.wait();
                    let (t0, mut rounds, mut sink) = (Instant::now(), 0usize, 0f32);
                    while t0.elapsed() < budget {
                        fma_chains(ITERS, &mut sink);
                        rounds += 1;
                    }
                    std::hint::black_box(sink);
                    rounds
                })
            })
            .collect();
        workers.into_iter().map(|w| w.join().unwrap_or(0)).sum()
    });
    let flops = 2.0 * (rounds * ITERS * CHAINS * LANES) as f64;
    flops / start.elapsed().as_secs_f64() / 1e9
}

#[cfg(test)]
mod tests {
    #[test]
    fn fma_peak_is_positive_and_finite() {
        let g = super::fma_peak_gflops(1, 0.02);
        assert!(g.is_finite() && g > 0.1, "{g} GFLOP/s");
    }
}
