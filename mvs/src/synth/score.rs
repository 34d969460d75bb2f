//! View-selection scores for `pair.txt`, computed from the scene geometry
//! the way MVSNet's `colmap2mvsnet.py` does from a sparse model:
//!
//! `score(i, j) = Σ_{p seen by i and j} G(θ_ij(p))`, where `θ_ij(p)` is the
//! triangulation angle at `p` between the rays to the camera centres (degrees)
//! and `G(θ) = exp(−(θ − θ₀)² / (2σ²))` with `σ = σ₁` for `θ ≤ θ₀`, else
//! `σ₂` (`θ₀ = 5°`, `σ₁ = 1`, `σ₂ = 10`).
//!
//! Points: surface points sampled from every view's ground truth (a regular
//! pixel grid with about `points_per_view` valid samples per view), with exact
//! visibility by ray casting ([`SynthScene::visible`]). Sources per reference:
//! the other views by descending score (ties: lower id first), at most 10,
//! zero scores kept ([`crate::data::views::pair_from_scores`]) —
//! `colmap2mvsnet` also keeps the top 10 regardless of score, but it could
//! list the reference itself when there are ≤ 10 views; here it never does.

use super::geometry::camera_ray;
use super::SynthScene;
use crate::data::views::{angle_score, pair_from_scores};
use crate::io::pair::PairFile;
use nalgebra::Vector3;
use rayon::prelude::*;

/// Surface points sampled from every view's pixel grid (valid depth only).
pub fn sample_points(scene: &SynthScene, points_per_view: usize) -> Vec<Vector3<f64>> {
    let (h, w) = (scene.height, scene.width);
    let stride = (((h * w) as f64 / points_per_view.max(1) as f64)
        .sqrt()
        .ceil() as usize)
        .max(1);
    let mut points = Vec::new();
    for (view, cam) in scene.cameras.iter().enumerate() {
        for y in (stride / 2..h).step_by(stride) {
            for x in (stride / 2..w).step_by(stride) {
                let ray = camera_ray(cam, &cam.intrinsic, x as f64, y as f64);
                if let Some((t, _, _)) = scene.cast(&ray) {
                    if scene.in_view_range(view, t) {
                        points.push(ray.origin + ray.dir * t);
                    }
                }
            }
        }
    }
    points
}

/// The `N × N` score matrix (diagonal 0).
pub fn score_matrix(scene: &SynthScene, points: &[Vector3<f64>]) -> Vec<Vec<f64>> {
    let n = scene.cameras.len();
    let centers: Vec<Vector3<f64>> = scene.cameras.iter().map(|c| c.center()).collect();
    // Per point: the views that see it, then its contribution to every pair.
    let partial: Vec<Vec<f64>> = points
        .par_chunks(256)
        .map(|chunk| {
            let mut acc = vec![0.0; n * n];
            for p in chunk {
                let seen: Vec<usize> = (0..n).filter(|&v| scene.visible(v, p)).collect();
                for (a, &i) in seen.iter().enumerate() {
                    for &j in &seen[a + 1..] {
                        let (ri, rj) = (centers[i] - p, centers[j] - p);
                        let cos = (ri.dot(&rj) / (ri.norm() * rj.norm())).clamp(-1.0, 1.0);
                        let s = angle_score(cos.acos().to_degrees());
                        acc[i * n + j] += s;
                        acc[j * n + i] += s;
                    }
                }
            }
            acc
        })
        .collect();
    let mut score = vec![vec![0.0; n]; n];
    for acc in partial {
        for i in 0..n {
            for j in 0..n {
                score[i][j] += acc[i * n + j];
            }
        }
    }
    score
}

/// The pair file: for every view, the others ranked by score, at most 10.
pub fn view_selection(scene: &SynthScene, points_per_view: usize) -> PairFile {
    let points = sample_points(scene, points_per_view);
    let score = score_matrix(scene, &points);
    let n = scene.cameras.len();
    let flat: Vec<f64> = score.concat();
    pair_from_scores(&flat, n, 10, true)
}
