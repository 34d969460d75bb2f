//! Near-ties of the winner-take-all depth and the pixels downstream of them
//! (see [`super::compare`]'s module docs for why they are excluded).

use tensor::Tensor;

/// Per pixel of `[Q, D, h, w]` (batch 1): is the reference's winner ambiguous?
/// The winning pass `q*` has the largest maximum; a near-tie is a top-2 gap
/// below `gap` inside `q*`, or a second pass whose maximum is within `gap`.
pub(super) fn near_ties(prob: &Tensor, gap: f32) -> Vec<bool> {
    let &[q, d, h, w] = prob.shape() else {
        return Vec::new();
    };
    let plane = h * w;
    let p = prob.data();
    (0..plane)
        .map(|px| {
            let mut pass_best: Vec<(f32, f32)> = Vec::with_capacity(q);
            for qi in 0..q {
                let (mut first, mut second) = (f32::NEG_INFINITY, f32::NEG_INFINITY);
                for k in 0..d {
                    let v = p[(qi * d + k) * plane + px];
                    if v > first {
                        second = first;
                        first = v;
                    } else if v > second {
                        second = v;
                    }
                }
                pass_best.push((first, second));
            }
            let winner = (0..q).fold(0, |best, qi| {
                if pass_best[qi].0 > pass_best[best].0 {
                    qi
                } else {
                    best
                }
            });
            let (top, runner_up) = pass_best[winner];
            let inside = top - runner_up < gap;
            let across =
                (0..q).any(|qi| qi != winner && pass_best[winner].0 - pass_best[qi].0 < gap);
            inside || across
        })
        .collect()
}

/// Spatial receptive-field radius, in pixels of a stage, of one output of the
/// per-view cost convolution followed by the 3-D U-Net (SPEC §3.3–3.4): the
/// sum over layers of (kernel radius 1) × (input pixel spacing): cost conv 1,
/// encoder conv0 1, conv1 1, conv2 2, conv3 2, conv4 4, conv5 4, conv6 8,
/// decoder conv7 8, conv9 4, conv11 2, prob 1.
pub const COST_RECEPTIVE_RADIUS: usize = 38;

/// The stage-(s+1) pixels (`2h × 2w`) whose outputs can depend on a marked
/// stage-s pixel (`h × w`): the bilinear ×2 footprint of its hypotheses
/// (outputs `2i − 1 … 2i + 2`), dilated by the regulariser's receptive
/// field `radius` (square window, separable max filter).
pub(super) fn downstream(marked: &[bool], h: usize, w: usize, radius: usize) -> Vec<bool> {
    let (h2, w2) = (2 * h, 2 * w);
    // 1. Upsampling footprint, extended by `radius` along x: one row pass.
    let mut rows = vec![false; h2 * w2];
    for y in 0..h {
        for x in 0..w {
            if !marked[y * w + x] {
                continue;
            }
            let x_lo = (2 * x).saturating_sub(1 + radius);
            let x_hi = (2 * x + 3 + radius).min(w2);
            for oy in (2 * y).saturating_sub(1)..(2 * y + 3).min(h2) {
                rows[oy * w2 + x_lo..oy * w2 + x_hi].fill(true);
            }
        }
    }
    // 2. The same extension along y.
    let mut out = vec![false; h2 * w2];
    for y in 0..h2 {
        for x in 0..w2 {
            if rows[y * w2 + x] {
                for oy in y.saturating_sub(radius)..(y + radius + 1).min(h2) {
                    out[oy * w2 + x] = true;
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn near_ties_find_close_top_two_and_close_passes() {
        // [Q=2, D=3, h=1, w=3]: pixel 0 clear winner; pixel 1 tie inside the
        // winning pass; pixel 2 two passes with nearly equal maxima.
        let p = Tensor::from_vec(
            &[2, 3, 1, 3],
            vec![
                0.8,
                0.5,
                0.6, //
                0.1,
                0.5 - 5e-6,
                0.2, //
                0.1,
                0.0,
                0.2, //
                0.1,
                0.1,
                0.6 - 5e-6, //
                0.1,
                0.1,
                0.2, //
                0.3,
                0.3,
                0.2,
            ],
        )
        .unwrap();
        assert_eq!(near_ties(&p, 1e-5), vec![false, true, true]);
        assert_eq!(near_ties(&p, 1e-7), vec![false, false, false]);
    }

    #[test]
    fn downstream_covers_the_bilinear_footprint_and_the_receptive_field() {
        // 2×2 input, pixel (0, 1) marked → output rows 0..2, columns 1..3.
        let out = downstream(&[false, true, false, false], 2, 2, 0);
        let marked: Vec<(usize, usize)> = (0..16)
            .filter(|&i| out[i])
            .map(|i| (i / 4, i % 4))
            .collect();
        let footprint: Vec<(usize, usize)> =
            (0..3).flat_map(|y| (1..4).map(move |x| (y, x))).collect();
        assert_eq!(marked, footprint);
        // 4×4 input, pixel (3, 0) marked, radius 2 → rows 3..7, columns 0..4 of 8×8.
        let mut input = vec![false; 16];
        input[12] = true;
        let out = downstream(&input, 4, 4, 2);
        let marked: Vec<(usize, usize)> = (0..64)
            .filter(|&i| out[i])
            .map(|i| (i / 8, i % 8))
            .collect();
        let window: Vec<(usize, usize)> =
            (3..8).flat_map(|y| (0..5).map(move |x| (y, x))).collect();
        assert_eq!(marked, window);
    }
}
