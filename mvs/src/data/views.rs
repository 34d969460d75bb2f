//! Source-view selection (SPEC §5.3 training rule, §5.4 / §8.3 test rule),
//! the seeded per-sample shuffle, and the triangulation-angle score that
//! ranks sources for `pair.txt` (MVSNet's `colmap2mvsnet.py`; used by
//! `synth` and `import`).

use crate::error::{MvsError, Result};
use crate::io::pair::{PairEntry, PairFile};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The training rule ("anti view noisy"): with `k = ⌊(N − 1)/2⌋`, the first
/// `k` ranked sources followed by the last `k`, with Python slice semantics
/// (`S[:k] + S[-k:]`, so a list shorter than `2k` repeats entries). For even
/// `N` this yields `N − 2` sources (SPEC §5.3 caveat). `N < 3` is rejected:
/// `k = 0` would make Python's `S[-0:]` the whole list.
pub fn training_sources(ranked: &[usize], n_views: usize) -> Result<Vec<usize>> {
    if n_views < 3 {
        return Err(MvsError::invalid(
            "n_views",
            format!("the training view rule needs N >= 3 views, got {n_views}"),
        ));
    }
    let k = (n_views - 1) / 2;
    let m = ranked.len();
    let mut out: Vec<usize> = ranked[..k.min(m)].to_vec();
    out.extend_from_slice(&ranked[m.saturating_sub(k)..]);
    Ok(out)
}

/// The test rule: the top `N' − 1` ranked sources in ranked order; if fewer
/// are listed, pad by repeating the first one. `None` if there is no source
/// (such reference views are skipped).
pub fn test_sources(ranked: &[usize], n_views: usize) -> Option<Vec<usize>> {
    let first = *ranked.first()?;
    let want = n_views.saturating_sub(1);
    let mut out: Vec<usize> = ranked.iter().copied().take(want).collect();
    out.resize(want, first);
    Some(out)
}

/// SplitMix64 finaliser: decorrelates nearby `(seed, index)` pairs.
pub(crate) fn mix(seed: u64, index: u64) -> u64 {
    let mut z = seed ^ index.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A uniformly random permutation of `sources` (Fisher–Yates with ChaCha8
/// seeded from `(seed, index)`). The reference view is not part of it.
pub fn shuffle_sources(sources: &mut [usize], seed: u64, index: usize) {
    let mut rng = ChaCha8Rng::seed_from_u64(mix(seed, index as u64));
    sources.shuffle(&mut rng);
}

/// The `pair.txt` of `n` views from their pairwise scores (`score[i · n +
/// j]`, symmetric, diagonal unused): per view the others by descending score,
/// ties by lower id, at most `max_sources`. `keep_unscored` keeps views that
/// share no scored point (score 0) at the end of the list: the synthetic
/// generator does (every view of a synthetic rig gets its full list, as
/// `colmap2mvsnet` gives); an import drops them (a camera that sees none of
/// the reference's points adds only noise to its cost).
pub fn pair_from_scores(
    score: &[f64],
    n: usize,
    max_sources: usize,
    keep_unscored: bool,
) -> PairFile {
    let entries = (0..n)
        .map(|i| {
            let row = &score[i * n..][..n];
            let mut others: Vec<usize> = (0..n)
                .filter(|&j| j != i && (keep_unscored || row[j] > 0.0))
                .collect();
            others.sort_by(|&a, &b| row[b].total_cmp(&row[a]).then(a.cmp(&b)));
            others.truncate(max_sources);
            PairEntry {
                ref_id: i,
                sources: others.into_iter().map(|j| (j, row[j])).collect(),
            }
        })
        .collect();
    PairFile { entries }
}

/// θ₀ in degrees.
pub const THETA0: f64 = 5.0;
/// σ below θ₀.
pub const SIGMA1: f64 = 1.0;
/// σ above θ₀.
pub const SIGMA2: f64 = 10.0;

/// The piecewise Gaussian of the triangulation angle `theta` (degrees).
pub fn angle_score(theta: f64) -> f64 {
    let sigma = if theta <= THETA0 { SIGMA1 } else { SIGMA2 };
    (-(theta - THETA0) * (theta - THETA0) / (2.0 * sigma * sigma)).exp()
}

#[cfg(test)]
mod tests {
    #[test]
    fn angle_score_peaks_at_theta0() {
        assert_eq!(super::angle_score(5.0), 1.0);
        assert!((super::angle_score(4.0) - (-0.5f64).exp()).abs() < 1e-15);
        assert!((super::angle_score(15.0) - (-0.5f64).exp()).abs() < 1e-15);
    }

    use super::*;

    #[test]
    fn training_rule_takes_both_ends() {
        let ranked: Vec<usize> = (10..20).collect();
        assert_eq!(training_sources(&ranked, 5).unwrap(), vec![10, 11, 18, 19]);
        assert_eq!(
            training_sources(&ranked, 9).unwrap(),
            vec![10, 11, 12, 13, 16, 17, 18, 19]
        );
        assert_eq!(training_sources(&ranked, 4).unwrap(), vec![10, 19]);
        assert_eq!(training_sources(&[1, 2, 3], 5).unwrap(), vec![1, 2, 2, 3]);
        assert!(training_sources(&ranked, 2).is_err());
    }

    #[test]
    fn test_rule_pads_with_first() {
        assert_eq!(test_sources(&[4, 5], 5), Some(vec![4, 5, 4, 4]));
        assert_eq!(test_sources(&[4, 5, 6, 7, 8, 9], 3), Some(vec![4, 5]));
        assert_eq!(test_sources(&[], 5), None);
    }

    #[test]
    fn shuffle_is_a_seeded_permutation() {
        let mut a = vec![1, 2, 3, 4, 5, 6, 7, 8];
        let mut b = a.clone();
        shuffle_sources(&mut a, 7, 3);
        shuffle_sources(&mut b, 7, 3);
        assert_eq!(a, b);
        let mut sorted = a.clone();
        sorted.sort();
        assert_eq!(sorted, vec![1, 2, 3, 4, 5, 6, 7, 8]);
        let distinct: std::collections::HashSet<Vec<usize>> = (0..20)
            .map(|i| {
                let mut v = vec![1, 2, 3, 4, 5, 6, 7, 8];
                shuffle_sources(&mut v, 7, i);
                v
            })
            .collect();
        assert!(distinct.len() > 15, "shuffles should differ per index");
    }
}
