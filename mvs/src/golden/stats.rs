//! Element statistics of a tensor against its reference, for the
//! comparison rows of [`super::compare`].

/// Element statistics of `a` against the reference `b`, skipping `skip(i)`.
pub(super) struct Stats {
    pub max_abs: f64,
    pub diff_sq: f64,
    pub ref_sq: f64,
    pub compared: usize,
    /// First few `(index, a, b)` with |a − b| above the tolerance given.
    pub first_bad: Vec<(usize, f32, f32)>,
    pub bad: usize,
}

pub(super) fn stats(a: &[f32], b: &[f32], tol: f64, skip: impl Fn(usize) -> bool) -> Stats {
    let mut s = Stats {
        max_abs: 0.0,
        diff_sq: 0.0,
        ref_sq: 0.0,
        compared: 0,
        first_bad: Vec::new(),
        bad: 0,
    };
    for (i, (&x, &y)) in a.iter().zip(b).enumerate() {
        if skip(i) {
            continue;
        }
        s.compared += 1;
        let d = (x as f64 - y as f64).abs();
        let d = if x.is_nan() != y.is_nan() || (d.is_nan() && x.to_bits() != y.to_bits()) {
            f64::INFINITY
        } else if d.is_nan() {
            0.0
        } else {
            d
        };
        s.max_abs = s.max_abs.max(d);
        s.diff_sq += d * d;
        s.ref_sq += (y as f64) * (y as f64);
        if d > tol {
            s.bad += 1;
            if s.first_bad.len() < 3 {
                s.first_bad.push((i, x, y));
            }
        }
    }
    s
}

/// `‖a − b‖ / ‖b‖` from the squared sums (0 when equal, ∞ against a zero reference).
pub(super) fn rel_of(diff_sq: f64, ref_sq: f64) -> f64 {
    if diff_sq == 0.0 {
        0.0
    } else if ref_sq == 0.0 {
        f64::INFINITY
    } else {
        (diff_sq / ref_sq).sqrt()
    }
}

/// Row-major multi-index of flat index `i` in `shape`.
fn unravel(mut i: usize, shape: &[usize]) -> Vec<usize> {
    let mut idx = vec![0; shape.len()];
    for (k, &d) in shape.iter().enumerate().rev() {
        if d > 0 {
            idx[k] = i % d;
            i /= d;
        }
    }
    idx
}

/// The count above tolerance and the first few of them, by multi-index.
pub(super) fn mismatch_note(
    first_bad: &[(usize, f32, f32)],
    bad: usize,
    shape: &[usize],
) -> String {
    if first_bad.is_empty() {
        return String::new();
    }
    let shown: Vec<String> = first_bad
        .iter()
        .map(|&(i, x, y)| format!("{:?}: rust {x:.7e} ref {y:.7e}", unravel(i, shape)))
        .collect();
    format!("{bad} above tolerance; {}", shown.join("; "))
}
