//! A point cloud against a ground-truth cloud.
//!
//! DTU style (SPEC §11.1, without DTU's observability mask and ground plane,
//! which are separate files of the official evaluation): thin the
//! reconstruction stochastically so that no two kept points are closer than
//! `downsample` (random visiting order from `seed`); nearest-neighbour
//! distances data → GT (accuracy) and GT → data (completeness); distances of
//! `max_dist` or more are outliers and dropped; report the mean and median of
//! the rest, overall = (accuracy + completeness) / 2, and the share dropped.
//!
//! Tanks and Temples style (SPEC §11.2, without the alignment and crop):
//! voxel-average both clouds at `τ/2`; precision = share of reconstructed
//! points whose nearest GT point is closer than `τ`, recall = share of GT
//! points with a reconstructed point closer than `τ`, F = 2PR / (P + R).
//!
//! Nearest neighbours come from [`KdTree`] (parallel over queries, results
//! in query order).

use super::grid::{thin, voxel_mean, KdTree};
use crate::error::{MvsError, Result};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde_json::{json, Value};

/// Settings of [`evaluate_cloud`]; defaults are DTU's, in millimetres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CloudEvalConfig {
    /// Thinning radius of the reconstruction (0.2 mm). 0 = no thinning.
    pub downsample: f64,
    /// Outlier distance: distances `>= max_dist` are dropped (20 mm).
    pub max_dist: f64,
    /// F-score threshold `τ` (scene units).
    pub threshold: f64,
    /// Seed of the thinning order.
    pub seed: u64,
}

impl Default for CloudEvalConfig {
    fn default() -> Self {
        CloudEvalConfig {
            downsample: 0.2,
            max_dist: 20.0,
            threshold: 1.0,
            seed: 0,
        }
    }
}

/// Mean and median of the kept distances, and how many were kept.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DistanceStats {
    pub mean: f64,
    pub median: f64,
    pub kept: usize,
    pub total: usize,
}

impl DistanceStats {
    /// Of `distances` (`None` = no neighbour within the cap): those `< max`.
    pub fn of(distances: &[Option<f64>], max: f64) -> DistanceStats {
        let mut kept: Vec<f64> = distances
            .iter()
            .filter_map(|d| d.filter(|&d| d < max))
            .collect();
        kept.sort_by(f64::total_cmp);
        let n = kept.len();
        let median = match n {
            0 => f64::NAN,
            _ if n % 2 == 1 => kept[n / 2],
            _ => 0.5 * (kept[n / 2 - 1] + kept[n / 2]),
        };
        DistanceStats {
            mean: if n == 0 {
                f64::NAN
            } else {
                kept.iter().sum::<f64>() / n as f64
            },
            median,
            kept: n,
            total: distances.len(),
        }
    }

    fn json(&self) -> Value {
        json!({"mean": self.mean, "median": self.median, "kept": self.kept, "total": self.total})
    }
}

/// All scores of [`evaluate_cloud`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CloudScores {
    pub data_points: usize,
    pub data_thinned: usize,
    pub gt_points: usize,
    pub accuracy: DistanceStats,
    pub completeness: DistanceStats,
    /// `(accuracy.mean + completeness.mean) / 2`.
    pub overall: f64,
    pub precision: f64,
    pub recall: f64,
    pub fscore: f64,
    pub config: CloudEvalConfig,
}

impl CloudScores {
    pub fn json(&self) -> Value {
        json!({
            "data_points": self.data_points,
            "data_points_after_thinning": self.data_thinned,
            "gt_points": self.gt_points,
            "downsample": self.config.downsample,
            "max_dist": self.config.max_dist,
            "seed": self.config.seed,
            "accuracy": self.accuracy.json(),
            "completeness": self.completeness.json(),
            "overall": self.overall,
            "threshold": self.config.threshold,
            "precision": self.precision,
            "recall": self.recall,
            "fscore": self.fscore,
        })
    }
}

/// Distances from every query to its nearest point in `tree`, `None` when
/// none is closer than `cap`.
pub fn nearest_distances(tree: &KdTree, queries: &[[f32; 3]], cap: f64) -> Vec<Option<f64>> {
    queries
        .par_iter()
        .map(|&q| tree.nearest(q, cap).map(|(d, _)| d))
        .collect()
}

fn share_below(d: &[Option<f64>], t: f64) -> f64 {
    if d.is_empty() {
        return f64::NAN;
    }
    d.iter().filter(|x| x.is_some_and(|x| x < t)).count() as f64 / d.len() as f64
}

/// Scores `data` against `gt` (module docs).
pub fn evaluate_cloud(
    data: &[[f32; 3]],
    gt: &[[f32; 3]],
    config: CloudEvalConfig,
) -> Result<CloudScores> {
    for (field, v) in [
        ("max_dist", config.max_dist),
        ("threshold", config.threshold),
    ] {
        if !(v > 0.0 && v.is_finite()) {
            return Err(MvsError::invalid(
                field,
                format!("expected a positive distance, got {v}"),
            ));
        }
    }
    if !(config.downsample >= 0.0 && config.downsample.is_finite()) {
        return Err(MvsError::invalid(
            "downsample",
            format!("expected a distance >= 0, got {}", config.downsample),
        ));
    }
    if data.is_empty() || gt.is_empty() {
        return Err(MvsError::invalid(
            "cloud",
            format!(
                "need points in both clouds, got {} and {} (GT)",
                data.len(),
                gt.len()
            ),
        ));
    }
    let finite = |c: &[[f32; 3]]| c.iter().all(|p| p.iter().all(|v| v.is_finite()));
    if !finite(data) || !finite(gt) {
        return Err(MvsError::invalid(
            "cloud",
            "a point has a non-finite coordinate",
        ));
    }
    // The grids' cells must resolve the clouds (check::grid_cell).
    if config.downsample > 0.0 {
        crate::check::grid_cell("downsample", config.downsample, data)?;
    }
    let voxel = config.threshold / 2.0;
    crate::check::grid_cell("threshold", voxel, data)?;
    crate::check::grid_cell("threshold", voxel, gt)?;
    let thinned: Vec<[f32; 3]> = if config.downsample > 0.0 {
        let mut visit: Vec<usize> = (0..data.len()).collect();
        visit.shuffle(&mut ChaCha8Rng::seed_from_u64(config.seed));
        thin(data, config.downsample, &visit)
            .into_iter()
            .map(|i| data[i])
            .collect()
    } else {
        data.to_vec()
    };
    let gt_tree = KdTree::new(gt);
    let data_tree = KdTree::new(&thinned);
    let acc = nearest_distances(&gt_tree, &thinned, config.max_dist);
    let comp = nearest_distances(&data_tree, gt, config.max_dist);
    let accuracy = DistanceStats::of(&acc, config.max_dist);
    let completeness = DistanceStats::of(&comp, config.max_dist);

    let (dv, gv) = (voxel_mean(data, voxel), voxel_mean(gt, voxel));
    let (dt, gtt) = (KdTree::new(&dv), KdTree::new(&gv));
    let precision = share_below(
        &nearest_distances(&gtt, &dv, config.threshold),
        config.threshold,
    );
    let recall = share_below(
        &nearest_distances(&dt, &gv, config.threshold),
        config.threshold,
    );
    let fscore = if precision + recall > 0.0 {
        2.0 * precision * recall / (precision + recall)
    } else {
        0.0
    };
    Ok(CloudScores {
        data_points: data.len(),
        data_thinned: thinned.len(),
        gt_points: gt.len(),
        accuracy,
        completeness,
        overall: 0.5 * (accuracy.mean + completeness.mean),
        precision,
        recall,
        fscore,
        config,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shifted_copy_scores_its_shift() {
        // A 1-unit grid plane and the same plane lifted by 0.3: every distance is 0.3.
        let gt: Vec<[f32; 3]> = (0..400)
            .map(|i| [(i % 20) as f32, (i / 20) as f32, 0.0])
            .collect();
        let data: Vec<[f32; 3]> = gt.iter().map(|p| [p[0], p[1], 0.3]).collect();
        let s = evaluate_cloud(
            &data,
            &gt,
            CloudEvalConfig {
                downsample: 0.0,
                max_dist: 20.0,
                threshold: 0.5,
                seed: 0,
            },
        )
        .unwrap();
        assert!((s.accuracy.mean - 0.3).abs() < 1e-6 && (s.completeness.median - 0.3).abs() < 1e-6);
        assert!((s.overall - 0.3).abs() < 1e-6);
        assert_eq!((s.precision, s.recall, s.fscore), (1.0, 1.0, 1.0));
        // Outliers beyond max_dist are dropped, not averaged.
        let mut far = data.clone();
        far.push([5.0, 5.0, 100.0]);
        let s2 = evaluate_cloud(
            &far,
            &gt,
            CloudEvalConfig {
                downsample: 0.0,
                ..s.config
            },
        )
        .unwrap();
        assert_eq!(s2.accuracy.kept, 400);
        assert_eq!(s2.accuracy.total, 401);
        assert!(s2.precision < 1.0);
    }
}
