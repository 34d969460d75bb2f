//! The fused per-source pairwise cost of LAMVSNet (SPEC §4.3–4.5, §5.1–5.2):
//! homography warp + bilinear sampling + Hadamard product + Conv3d C→1, in one
//! pass that never holds the `[B, C, D, H, W]` warped or product volume.
//!
//! # Math
//!
//! Per batch element `b` with relative projection `R'`, `t'` (one
//! [`Homography`]), hypothesis `k` and reference pixel `(y, x)` with depth
//! `d = hyp[b, k, y, x]`:
//!
//! ```text
//! q      = R'·[x, y, 1]ᵀ·d + t'            (q_z == 0 exactly → q_z + 1e-5; nothing masked)
//! u, v   = q_x / q_z,  q_y / q_z
//! u_n    = u / ((W − 1)/2) − 1,   v_n = v / ((H − 1)/2) − 1          (grid, SPEC §4.4)
//! ū, v̄  = (u_n + 1)·(W − 1)/2,   (v_n + 1)·(H − 1)/2                 (grid_sample, align_corners)
//! S[c, k, y, x] = bilinear_zeros(src[b, c], ū, v̄)                       (SPEC §4.5)
//! V[c, k, y, x] = ref[b, c, y, x] · S[c, k, y, x]
//! out[b, 0, k, y, x] = Σ_{c, dk, dy, dx} w[0, c, dk, dy, dx] · V[c, k+dk−1, y+dy−1, x+dx−1]
//! ```
//!
//! with `V = 0` outside the volume (padding 1 in D, H, W) and no bias.
//! Backward (the warp coordinates are constants, SPEC §4.2), with `G = d_out`:
//!
//! ```text
//! dV[c, j, y, x]      = Σ_{dk, dy, dx} w[c, dk, dy, dx] · G[j−dk+1, y−dy+1, x−dx+1]
//! d_w[c, dk, dy, dx]  = Σ_{j, y, x} V[c, j, y, x] · G[j−dk+1, y−dy+1, x−dx+1]
//! d_ref[c, y, x]      = Σ_j dV[c, j, y, x] · S[c, j, y, x]
//! d_src[c, corner]   += bilinear weight · ref[c, y, x] · dV[c, j, y, x]   (scatter)
//! ```
//!
//! PyTorch (reference `homography_warp` + `cost_aggregation.prob.{s}`):
//! `F.conv3d(ref[:, :, None] * F.grid_sample(src, grid.view(B, D·H, W, 2),
//! mode="bilinear", padding_mode="zeros", align_corners=True).view(B, C, D, H, W),
//! weight, bias=None, stride=1, padding=1)`, the grid built under `no_grad`.
//! The coordinate arithmetic (ray rounded to `T`, then `ray·d + t'`, the
//! divisions, the normalisation and the un-normalisation) is done in `T` in the
//! reference's order, so the sample points are those of [`homography_grid`]
//! followed by `grid_sample`, bit for bit; only the convolution sums in a
//! different order.
//!
//! # Kernels
//!
//! The features are first copied channels-last (`[B, H·W, C]`), so each
//! bilinear corner is one contiguous channel vector (gathers and scatters
//! vectorise over `C`). Work is split into `(batch, tile of output rows)`
//! tasks that stream over the hypotheses. Forward: for each product plane `j` a task samples its rows
//! plus a one-row halo once into a `[C, rows + 2, W + pad]` scratch, then adds
//! that plane's contribution to output planes `j − 1, j, j + 1` (one pass over
//! the plane feeds all three, register-blocked along `x`). Backward: per plane a
//! task stages `G` (with halo) for planes `j − 1..=j + 1` in a ring of three,
//! computes `dV` for its own rows only (no halo: `G` is an input), and from
//! `dV`, the recomputed `S` and `V` forms `d_ref` (rows it owns), `d_w` (a
//! private `f64` partial) and the `d_src` scatter into one of a fixed number of
//! private accumulators, reduced at the end in a fixed order, so results do not
//! depend on the thread count. The multiply-adds of the convolution use fused
//! multiply-add (exactly rounded, so every code path gives the same bits); the
//! hot loops are compiled for AVX-512 or AVX2 when the CPU has them, with
//! register blocks of 32 columns on AVX-512 and 16 on AVX2 (whose 16 vector
//! registers would spill the wider block's accumulators), and the
//! channels-first ↔ channels-last reshuffles run on an 8 × 8 transpose
//! (`ops::transpose`).
//!
//! [`naive_cost_volume`] and [`naive_cost_volume_backward`] compose the
//! existing kernels (`grid_sample`, `mul`, `conv3d`) and are the test oracle.
//!
//! | file | content |
//! |---|---|
//! | `mod.rs` | [`Homography`], shape checks, tiling |
//! | `coords.rs` | the warp in `T` ([`homography_grid`]), bilinear corners per row, channel gathers |
//! | `forward.rs` | [`cost_volume`] |
//! | `backward.rs` | [`cost_volume_backward`] |
//! | `naive.rs` | the composed twins (test oracle) |

mod backward;
mod coords;
mod forward;
mod naive;
#[cfg(test)]
mod tests;

pub use backward::cost_volume_backward;
pub use coords::homography_grid;
pub use forward::cost_volume;
pub use naive::{naive_cost_volume, naive_cost_volume_backward};

use crate::element::Element;
use crate::error::{Result, TensorError};
use crate::Tensor;

/// The relative projection `T = M_src · M_ref⁻¹` of one batch element, split
/// as `R' = T[0:3, 0:3]` and `t' = T[0:3, 3]` (SPEC §4.2), in `f64`; it is
/// rounded to the element type before use, as the reference does in float32.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Homography {
    /// `R'`, row-major.
    pub rot: [[f64; 3]; 3],
    /// `t'`.
    pub trans: [f64; 3],
}

impl Homography {
    /// The identity warp (source camera = reference camera).
    pub fn identity() -> Self {
        Homography {
            rot: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            trans: [0.0; 3],
        }
    }
}

/// Sizes of one call, checked by [`check_inputs`].
#[derive(Clone, Copy, Debug)]
struct Dims {
    batch: usize,
    channels: usize,
    depth: usize,
    height: usize,
    width: usize,
}

impl Dims {
    fn plane(&self) -> usize {
        self.height * self.width
    }
}

fn check_hypotheses(
    op: &'static str,
    homographies: &[Homography],
    hyp: &[usize],
) -> Result<(usize, usize, usize, usize)> {
    let &[b, d, h, w] = hyp else {
        return Err(TensorError::BadRank {
            op,
            shape: hyp.to_vec(),
            expected: "hypotheses of rank 4 [B, D, H, W]".into(),
        });
    };
    if homographies.len() != b {
        return Err(TensorError::InvalidArgument {
            op,
            message: format!(
                "{} homographies for a batch of {b} (hypotheses {hyp:?})",
                homographies.len()
            ),
        });
    }
    if h < 2 || w < 2 {
        return Err(TensorError::InvalidArgument {
            op,
            message: format!("the align_corners normalisation needs H, W >= 2, got {h}x{w}"),
        });
    }
    Ok((b, d, h, w))
}

fn check_inputs<T: Element>(
    op: &'static str,
    ref_feat: &Tensor<T>,
    src_feat: &Tensor<T>,
    homographies: &[Homography],
    hypotheses: &Tensor<T>,
    weight: &Tensor<T>,
) -> Result<Dims> {
    let (ref_feat, src_feat) = (ref_feat.shape(), src_feat.shape());
    let (hyp, weight) = (hypotheses.shape(), weight.shape());
    let (b, d, h, w) = check_hypotheses(op, homographies, hyp)?;
    if ref_feat.len() != 4 {
        return Err(TensorError::BadRank {
            op,
            shape: ref_feat.to_vec(),
            expected: "ref_feat of rank 4 [B, C, H, W]".into(),
        });
    }
    let c = ref_feat[1];
    if ref_feat != [b, c, h, w] {
        return Err(TensorError::ShapeMismatch {
            op,
            lhs: ref_feat.to_vec(),
            rhs: hyp.to_vec(),
            expected: "ref_feat [B, C, H, W] with B, H, W of hypotheses [B, D, H, W]".into(),
        });
    }
    if src_feat != ref_feat {
        return Err(TensorError::ShapeMismatch {
            op,
            lhs: src_feat.to_vec(),
            rhs: ref_feat.to_vec(),
            expected: "src_feat of the same shape as ref_feat".into(),
        });
    }
    if weight != [1, c, 3, 3, 3] {
        return Err(TensorError::ShapeMismatch {
            op,
            lhs: weight.to_vec(),
            rhs: ref_feat.to_vec(),
            expected: format!("weight [1, C, 3, 3, 3] with C = {c}"),
        });
    }
    Ok(Dims {
        batch: b,
        channels: c,
        depth: d,
        height: h,
        width: w,
    })
}

fn check_d_out(op: &'static str, d: &Dims, d_out: &[usize]) -> Result<()> {
    let expected = [d.batch, 1, d.depth, d.height, d.width];
    if d_out != expected {
        return Err(TensorError::ShapeMismatch {
            op,
            lhs: d_out.to_vec(),
            rhs: expected.to_vec(),
            expected: "d_out of the output shape [B, 1, D, H, W]".into(),
        });
    }
    Ok(())
}

// ---------------------------------------------------------------------------
// Tiling and scratch layout
// ---------------------------------------------------------------------------

/// Output positions per register block along `x` (and the lane count of the
/// backward's `d_w` partial sums, so the scratch layout never changes).
const BLOCK: usize = 32;

/// The register block along `x` the convolution loops use on this CPU: all of
/// [`BLOCK`] with 32 vector registers (AVX-512), half of it with 16 (AVX2 and
/// the baseline), where `3 × 32` or `4 × 32` accumulator lanes would spill to
/// the stack. Every output sums its products in the same order either way, so
/// the choice never changes a bit.
fn register_block() -> usize {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("avx512vl") {
        return BLOCK;
    }
    BLOCK / 2
}

/// Rows per task: enough tasks to balance two threads (≥ 8 per image) while
/// keeping the one-row halo that the forward samples twice small.
fn rows_per_tile(height: usize) -> usize {
    height.div_ceil(8).clamp(4, 32).min(height)
}

/// A padded scratch row: column 0 is `x = −1`, columns `1..=W` the image,
/// the rest zeros, so every `BLOCK` plus its ±1 neighbours is in bounds.
fn padded_stride(width: usize) -> usize {
    width.div_ceil(BLOCK) * BLOCK + 2
}
