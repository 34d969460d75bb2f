//! The cascade's per-stage pieces (SPEC §5.4–5.6): depth hypotheses, the
//! adaptation of the view-preserved cost to `N_t − 1` channels, and the
//! depth head (softmax, winner-take-all depth, max-probability confidence).

use autograd::Var;
use tensor::ops::interpolate::resize_bilinear;
use tensor::{Element, Tensor};

use crate::error::{MvsError, Result};

/// `Δ = (dv[0, L−1] − dv[0, 0]) / L` from the hypothesis list `[B, L]`
/// (batch element 0; divides by `L`, not `L − 1`).
pub fn base_interval<T: Element>(depth_values: &Tensor<T>) -> Result<T> {
    let l = list_len(depth_values)?;
    let dv = depth_values.data();
    Ok((dv[l - 1] - dv[0]) / T::of(l as f64))
}

fn list_len<T: Element>(depth_values: &Tensor<T>) -> Result<usize> {
    match depth_values.shape() {
        &[b, l] if b >= 1 && l >= 2 => {
            if depth_values.all_finite() {
                Ok(l)
            } else {
                Err(MvsError::invalid(
                    "depth_values",
                    "the hypothesis list contains a non-finite value",
                ))
            }
        }
        other => Err(MvsError::invalid(
            "depth_values",
            format!("expected [B, L] with B >= 1 and L >= 2, got {other:?}"),
        )),
    }
}

/// Stage 1: `d_k = dv_0 + k·(dv_{L−1} − dv_0)/(D − 1)` at every pixel, per
/// batch element; returns `([B, D, h, w], interval of batch element 0)`.
/// Reference: `depth_hypotheses` with a 2-D `last_depth`.
pub fn initial_hypotheses<T: Element>(
    depth_values: &Tensor<T>,
    ndepth: usize,
    h: usize,
    w: usize,
) -> Result<(Tensor<T>, T)> {
    let l = list_len(depth_values)?;
    if ndepth < 2 {
        return Err(MvsError::invalid(
            "ndepths",
            format!("need at least 2 hypotheses, got {ndepth}"),
        ));
    }
    let b = depth_values.shape()[0];
    let dv = depth_values.data();
    let steps: Vec<T> = (0..b)
        .map(|bi| (dv[bi * l + l - 1] - dv[bi * l]) / T::of((ndepth - 1) as f64))
        .collect();
    let plane = h * w;
    let hyp = Tensor::from_fn(&[b, ndepth, h, w], |i| {
        let (bi, k) = (i / (ndepth * plane), (i / plane) % ndepth);
        dv[bi * l] + T::of(k as f64) * steps[bi]
    }); // [B, D, h, w]
    Ok((hyp, steps[0]))
}

/// Stage `s ≥ 2`: around the previous WTA depth `prev [B, h', w']` (already
/// detached), `half = (D/2)·iv`, `step = ((d + half) − (d − half))/(D − 1)`
/// per pixel, `base_k = (d − half) + k·step`, then bilinear resize to `h × w`
/// (align_corners = False). `iv = ratio · Δ`. Returns the hypotheses and the
/// loss interval `D·iv/(D − 1)`. Reference: `depth_hypotheses` + `F.interpolate`.
pub fn refined_hypotheses<T: Element>(
    prev: &Tensor<T>,
    ndepth: usize,
    interval_px: T,
    h: usize,
    w: usize,
) -> Result<(Tensor<T>, T)> {
    let &[b, ph, pw] = prev.shape() else {
        return Err(MvsError::invalid(
            "depth",
            format!("previous depth must be [B, h, w], got {:?}", prev.shape()),
        ));
    };
    if ndepth < 2 {
        return Err(MvsError::invalid(
            "ndepths",
            format!("need at least 2 hypotheses, got {ndepth}"),
        ));
    }
    let half = T::of(ndepth as f64 / 2.0) * interval_px;
    let last = T::of((ndepth - 1) as f64);
    let plane = ph * pw;
    let pd = prev.data();
    let base = Tensor::from_fn(&[b, ndepth, ph, pw], |i| {
        let (bi, k, p) = (i / (ndepth * plane), (i / plane) % ndepth, i % plane);
        let d = pd[bi * plane + p];
        let (dmin, dmax) = (d - half, d + half);
        dmin + T::of(k as f64) * ((dmax - dmin) / last)
    }); // [B, D, h', w']
    let hyp = resize_bilinear(&base, h, w, false)?; // [B, D, h, w]
    let interval = (T::of(ndepth as f64) * interval_px) / last;
    Ok((hyp, interval))
}

/// Adapts per-source costs `c_1 … c_n` (each `[B, 1, D, h, w]`, in source
/// order) to the `n_t = N_t − 1` channels the regulariser takes (SPEC §5.4).
/// Returns the `Q` volumes `[B, n_t, D, h, w]` to regularise:
/// * `n = n_t`: one, `[c_1 … c_n]`;
/// * `n < n_t`: one, `[c_1 … c_n, c_1, …, c_1]` (first source repeated);
/// * `n > n_t`: `Q = n − n_t + 1`, `X_q = [c_1 … c_{n_t−1}, c_{n_t+q}]`.
pub fn fit_views<T: Element>(costs: &[Var<T>], n_t: usize) -> Result<Vec<Var<T>>> {
    let _step = autograd::scope("view-preserved volume");
    let n = costs.len();
    if n == 0 || n_t == 0 {
        return Err(MvsError::invalid(
            "views",
            format!("need at least one source view and N_t >= 2 (n = {n}, n_t = {n_t})"),
        ));
    }
    let cat = |parts: Vec<&Var<T>>| -> Result<Var<T>> { Ok(Var::concat(&parts, 1)?) };
    if n <= n_t {
        let mut parts: Vec<&Var<T>> = costs.iter().collect();
        parts.extend((n..n_t).map(|_| &costs[0]));
        return Ok(vec![cat(parts)?]); // [B, n_t, D, h, w]
    }
    (0..=n - n_t)
        .map(|q| {
            let mut parts: Vec<&Var<T>> = costs[..n_t - 1].iter().collect();
            parts.push(&costs[n_t - 1 + q]);
            cat(parts) // [B, n_t, D, h, w]
        })
        .collect()
}

/// Winner-take-all over `prob [B, D, h, w]`: the hypothesis of the first
/// maximum and that maximum (the confidence), each `[B, h, w]`.
pub fn winner_take_all<T: Element>(
    prob: &Tensor<T>,
    hyp: &Tensor<T>,
) -> Result<(Tensor<T>, Tensor<T>)> {
    let &[b, d, h, w] = prob.shape() else {
        return Err(MvsError::invalid(
            "prob_volume",
            format!("expected [B, D, h, w], got {:?}", prob.shape()),
        ));
    };
    if hyp.shape() != prob.shape() || d == 0 {
        return Err(MvsError::invalid(
            "hypotheses",
            format!(
                "hypotheses {:?} must match the probability volume {:?}",
                hyp.shape(),
                prob.shape()
            ),
        ));
    }
    let plane = h * w;
    let (p, hv) = (prob.data(), hyp.data());
    let mut depth = Vec::with_capacity(b * plane);
    let mut conf = Vec::with_capacity(b * plane);
    for bi in 0..b {
        for px in 0..plane {
            let at = |k: usize| bi * d * plane + k * plane + px;
            let mut best = 0;
            for k in 1..d {
                if p[at(k)] > p[at(best)] {
                    best = k;
                }
            }
            depth.push(hv[at(best)]);
            conf.push(p[at(best)]);
        }
    }
    Ok((
        Tensor::from_vec(&[b, h, w], depth)?,
        Tensor::from_vec(&[b, h, w], conf)?,
    ))
}

/// Per pixel, the pass with the highest confidence (first on ties): from
/// `Q` pairs `(depth_q, conf_q)`, each `[B, h, w]`, the fused depth and confidence.
pub fn select_most_confident<T: Element>(
    passes: &[(Tensor<T>, Tensor<T>)],
) -> Result<(Tensor<T>, Tensor<T>)> {
    let Some((first_depth, first_conf)) = passes.first() else {
        return Err(MvsError::invalid("views", "no pass to select from"));
    };
    let mut depth = first_depth.clone();
    let mut conf = first_conf.clone();
    for (d_q, c_q) in &passes[1..] {
        if d_q.shape() != depth.shape() || c_q.shape() != conf.shape() {
            return Err(MvsError::invalid("views", "passes of different shapes"));
        }
        for i in 0..conf.numel() {
            if c_q.data()[i] > conf.data()[i] {
                conf.data_mut()[i] = c_q.data()[i];
                depth.data_mut()[i] = d_q.data()[i];
            }
        }
    }
    Ok((depth, conf))
}
