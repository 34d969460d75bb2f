//! Scoring `lamvs infer`'s outputs against the GT: one view
//! ([`depth_view`]: the estimate, the view's hypothesis interval from its
//! camera file, [`score_depth`]) and a scene ([`depth_scene`]: every view of
//! the current infer run, with its error picture). `lamvs eval depth` and
//! the demo print these.

use super::depth::{gt_files, mean_scores, read_gt, score_depth, DepthScores, GroundTruthMap};
use crate::error::{MvsError, Result};
use crate::infer::outputs::{official_files, output_run, view_state, OutputRun, ViewState};
use crate::io::cam::{read_cam, DepthStepRule};
use crate::io::pair::read_pair;
use crate::io::pfm::read_pfm;
use crate::viz::colour_map;
use std::path::{Path, PathBuf};
use tensor::Tensor;

/// The reference views of `scene/pair.txt`.
pub fn scene_views(scene: &Path) -> Result<Vec<usize>> {
    Ok(read_pair(&scene.join("pair.txt"))?.reference_ids())
}

/// A scene's folder name: its outputs' folder under `lamvs infer --out`.
pub fn scene_name(scene: &Path) -> String {
    scene
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// One view of [`depth_view`]: its scores and the `|error|` map (scene
/// units, NaN where the GT is not valid) at the estimate's resolution.
pub struct ViewDepthEval {
    pub id: usize,
    pub scores: DepthScores,
    /// `[h, w]`.
    pub error: Tensor,
}

/// Scores `view_dir/depth_est/{id:08}.pfm` (the output of `lamvs infer` for
/// scene folder `scene`) against the GT in `gt_dir`, with the view's
/// hypothesis interval `interval'` (SPEC §8.2) from `scene/cams/`.
/// `Ok(None)` if the view has no estimate.
pub fn depth_view(
    view_dir: &Path,
    scene: &Path,
    gt_dir: &Path,
    id: usize,
    num_depth: usize,
    interval_scale: f64,
) -> Result<Option<ViewDepthEval>> {
    let est_path = view_dir.join("depth_est").join(format!("{id:08}.pfm"));
    if !est_path.is_file() {
        return Ok(None);
    }
    let (gt_path, mask_path) = gt_files(gt_dir, id).ok_or_else(|| {
        MvsError::dataset(
            gt_dir,
            format!("no GT depth for view {id} (expected {id:08}.pfm or depth_map_{id:04}.pfm)"),
        )
    })?;
    let gt = read_gt(&gt_path, mask_path.as_deref())?;
    let est = read_pfm(&est_path)?;
    let &[h, w] = est.shape() else {
        return Err(MvsError::dataset(
            &est_path,
            "expected a 1-channel depth map",
        ));
    };
    check_estimate(&est_path, est.data(), h, w, &gt)?;
    let cam_path = scene.join("cams").join(format!("{id:08}_cam.txt"));
    let line = read_cam(&cam_path)?.depth_line(&cam_path)?;
    let interval = line.step(DepthStepRule::Rescaled, num_depth, interval_scale);
    let (scores, error) = score_depth(est.data(), h, w, &gt, interval)?;
    Ok(Some(ViewDepthEval {
        id,
        scores,
        error: Tensor::from_vec(&[h, w], error)?, // [h, w]
    }))
}

/// How far an estimate's aspect ratio may be from its GT's: the network
/// size rounds each side down to a multiple of 32 (SPEC §8.1), which moves
/// the ratio by a few percent, never by more.
const MAX_ASPECT_MISMATCH: f64 = 0.1;

/// An estimate `eval depth` can score against `gt`: finite and non-negative
/// everywhere (lamvs infer writes neither NaN nor negative depths: one
/// means broken weights or a foreign file) and of the GT's aspect ratio
/// (it is resampled to the GT's grid by nearest neighbour).
fn check_estimate(
    path: &Path,
    data: &[f32],
    h: usize,
    w: usize,
    gt: &GroundTruthMap,
) -> Result<()> {
    if let Some(i) = data.iter().position(|d| !(d.is_finite() && *d >= 0.0)) {
        return Err(MvsError::dataset(
            path,
            format!(
                "pixel (row {}, column {}) holds {}; expected finite depths >= 0",
                i / w,
                i % w,
                data[i]
            ),
        ));
    }
    let (ratio, gt_ratio) = (h as f64 / w as f64, gt.height as f64 / gt.width as f64);
    if ((ratio - gt_ratio) / gt_ratio).abs() > MAX_ASPECT_MISMATCH {
        return Err(MvsError::dataset(
            path,
            format!(
                "a {h} x {w} estimate cannot be scored against the {} x {} GT: their aspect \
                 ratios differ by more than {:.0} %",
                gt.height,
                gt.width,
                100.0 * MAX_ASPECT_MISMATCH
            ),
        ));
    }
    Ok(())
}

/// The colour picture of an `|error|` map: 0 to 8 hypothesis intervals
/// (the coarsest threshold of SPEC §6.2), black where there is no GT.
pub fn error_picture(view: &ViewDepthEval) -> Result<crate::viz::Picture> {
    colour_map(&view.error, 0.0, (8.0 * view.scores.interval) as f32, None)
}

/// What [`depth_scene`] returns.
pub struct DepthSceneEval {
    /// Per view: id, scores, the error picture written.
    pub views: Vec<(usize, DepthScores, PathBuf)>,
    /// The mean over views ([`mean_scores`]).
    pub mean: DepthScores,
    /// Views of pair.txt not scored because their estimate is not of the
    /// scene's current infer run: id and why.
    pub skipped: Vec<(usize, String)>,
    /// Whose views were scored.
    pub run: OutputRun,
}

/// [`depth_view`] over every view of `scene`'s `pair.txt` whose estimate
/// under `out/<scene>/` belongs to the current infer run (its marker carries
/// the settings key of `infer.json`, [`view_state`]); writes each view's
/// `out/<scene>/eval/{id}_error.png` ([`error_picture`]). Returns the
/// per-view scores (error maps dropped), their mean and the views skipped.
pub fn depth_scene(
    out: &Path,
    scene: &Path,
    gt_dir: &Path,
    num_depth: usize,
    interval_scale: f64,
) -> Result<DepthSceneEval> {
    let view_dir = out.join(scene_name(scene));
    let run = output_run(&view_dir)?;
    let mut views = Vec::new();
    let mut skipped = Vec::new();
    for id in scene_views(scene)? {
        let needed = [official_files(id)[0].clone()];
        let state = view_state(&view_dir, id, &run, &needed);
        if state != ViewState::Current {
            skipped.push((id, state.reason()));
            continue;
        }
        let Some(v) = depth_view(&view_dir, scene, gt_dir, id, num_depth, interval_scale)? else {
            continue;
        };
        let png = view_dir.join("eval").join(format!("{id:08}_error.png"));
        error_picture(&v)?.write_png(&png)?;
        views.push((id, v.scores, png));
    }
    if views.is_empty() {
        let list: Vec<String> = skipped
            .iter()
            .map(|(id, why)| format!("view {id}: {why}"))
            .collect();
        return Err(MvsError::dataset(
            &view_dir,
            format!(
                "no view is usable ({}): {}",
                run.describe(),
                list.join("; ")
            ),
        ));
    }
    let rows: Vec<DepthScores> = views.iter().map(|v| v.1).collect();
    let mean = mean_scores(&rows).ok_or_else(|| {
        MvsError::dataset(
            &view_dir,
            "no view with both an estimate and valid GT pixels",
        )
    })?;
    Ok(DepthSceneEval {
        views,
        mean,
        skipped,
        run,
    })
}
