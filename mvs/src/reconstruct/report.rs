//! What `lamvs reconstruct` reports: each step's details (kept in its
//! completion marker, so a skipped step still reports), the step records and
//! the whole report (`report.json`, and the lines printed at the end).

use super::{Layout, Step, SCENE_NAME};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use std::path::PathBuf;

/// The mapper's result (a marker's details).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapperDetails {
    /// The model used, relative to the run folder (`colmap/sparse/0`).
    pub model_dir: String,
    /// Photographs in each model COLMAP made (largest used).
    pub model_sizes: Vec<usize>,
    pub registered: Vec<String>,
    pub not_registered: Vec<String>,
    /// Mean over the model's 3-D points of their reprojection error, pixels
    /// (COLMAP's `model_analyzer` figure).
    pub mean_reprojection_error_px: f64,
    pub points: usize,
    pub observations: usize,
    /// The fitted camera(s): model name and parameters.
    pub cameras: Vec<(String, Vec<f64>)>,
    pub colmap_version: String,
}

/// One view's depth range (import details).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ViewRange {
    pub id: usize,
    pub name: String,
    pub depth_min: f64,
    pub depth_max: f64,
}

/// The import's result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImportDetails {
    pub views: usize,
    /// Registered photographs without a depth range: name, reason.
    pub skipped: Vec<(String, String)>,
    pub undistorted: usize,
    pub depth_ranges: Vec<ViewRange>,
}

/// The inference's result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InferDetails {
    pub views: usize,
    /// Views computed when the step last ran (the rest were complete from an
    /// interrupted run with the same settings).
    pub inferred: usize,
    /// Network input sizes `[h, w]`.
    pub sizes: Vec<(usize, usize)>,
    pub n_views: usize,
    pub model_fnv1a64: String,
}

/// Fusion's result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FuseDetails {
    pub points: usize,
    /// Relative to the run folder.
    pub ply: String,
    pub refs: Vec<usize>,
    pub pixels: usize,
    pub photometric: usize,
    pub geometric: usize,
    pub thresholds: Vec<String>,
}

/// The picture's result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RenderDetails {
    pub view: usize,
    pub view_name: String,
    pub points_in_view: usize,
    pub png: String,
}

/// One step in the report.
#[derive(Debug, Clone, PartialEq)]
pub struct StepRecord {
    pub step: Step,
    /// Ran in this call (false: complete from an earlier one).
    pub ran: bool,
    /// Wall time when it ran.
    pub seconds: f64,
}

/// The report of a run (printed and written to `DIR/report.json`).
#[derive(Debug, Clone, PartialEq)]
pub struct ReconstructReport {
    pub photos: PathBuf,
    pub images_found: Vec<String>,
    pub ignored: Vec<(String, String)>,
    pub mapper: MapperDetails,
    pub import: ImportDetails,
    pub infer: InferDetails,
    pub fuse: FuseDetails,
    pub render: RenderDetails,
    pub steps: Vec<StepRecord>,
    /// This call's wall time.
    pub seconds: f64,
    pub out: PathBuf,
}

impl ReconstructReport {
    /// The report as JSON (`report.json`).
    pub fn json(&self) -> Value {
        let lo = self
            .import
            .depth_ranges
            .iter()
            .map(|r| r.depth_min)
            .fold(f64::INFINITY, f64::min);
        let hi = self
            .import
            .depth_ranges
            .iter()
            .map(|r| r.depth_max)
            .fold(f64::NEG_INFINITY, f64::max);
        json!({
            "format": "lamvs reconstruct report 1",
            "photos": crate::io::path_text(&self.photos),
            "out": crate::io::path_text(&self.out),
            "images_found": self.images_found.len(),
            "images": self.images_found,
            "ignored_files": self.ignored.iter().map(|(n, w)| json!({"name": n, "reason": w})).collect::<Vec<_>>(),
            "colmap_version": self.mapper.colmap_version,
            "images_registered": self.mapper.registered.len(),
            "registered": self.mapper.registered,
            "not_registered": self.mapper.not_registered,
            "colmap_models": self.mapper.model_sizes,
            "colmap_model": self.mapper.model_dir,
            "mean_reprojection_error_px": self.mapper.mean_reprojection_error_px,
            "sparse_points": self.mapper.points,
            "cameras": self.mapper.cameras.iter().map(|(m, p)| json!({"model": m, "params": p})).collect::<Vec<_>>(),
            "views": self.import.views,
            "views_without_depth_range": self.import.skipped.iter().map(|(n, w)| json!({"name": n, "reason": w})).collect::<Vec<_>>(),
            "depth_range": [lo, hi],
            "depth_ranges": self.import.depth_ranges,
            "network_input_sizes": self.infer.sizes,
            "views_per_sample": self.infer.n_views,
            "model_fnv1a64": self.infer.model_fnv1a64,
            "points_fused": self.fuse.points,
            "cloud": self.out.join(&self.fuse.ply),
            "fusion_thresholds": self.fuse.thresholds,
            "render": self.out.join(&self.render.png),
            "render_view": self.render.view,
            "steps": self.steps.iter().map(|s| json!({"step": s.step.name(), "seconds": s.seconds, "ran": s.ran})).collect::<Vec<_>>(),
            "seconds_this_run": self.seconds,
            "seconds_all_steps": self.steps.iter().map(|s| s.seconds).sum::<f64>(),
            "scene": self.out.join(SCENE_NAME),
            "colmap_log": Layout::new(&self.out).log(),
        })
    }

    /// The terminal report, one line each.
    pub fn lines(&self) -> Vec<String> {
        let m = &self.mapper;
        let mut lines = vec![format!(
            "photographs: {} found in {}{}",
            self.images_found.len(),
            self.photos.display(),
            if self.ignored.is_empty() {
                String::new()
            } else {
                format!(" ({} other files ignored)", self.ignored.len())
            }
        )];
        lines.push(format!(
            "COLMAP ({}): {} of {} registered{}, mean reprojection error {:.3} px, {} sparse points",
            m.colmap_version,
            m.registered.len(),
            self.images_found.len(),
            if m.not_registered.is_empty() {
                String::new()
            } else {
                format!(" (not registered: {})", m.not_registered.join(", "))
            },
            m.mean_reprojection_error_px,
            m.points
        ));
        let (lo, hi) = self
            .import
            .depth_ranges
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), r| {
                (lo.min(r.depth_min), hi.max(r.depth_max))
            });
        lines.push(format!(
            "scene: {} views, depth ranges {lo:.4} .. {hi:.4} (COLMAP units){}",
            self.import.views,
            if self.import.skipped.is_empty() {
                String::new()
            } else {
                let names: Vec<&str> = self.import.skipped.iter().map(|s| s.0.as_str()).collect();
                format!("; without a depth range, left out: {}", names.join(", "))
            }
        ));
        let sizes: Vec<String> = self
            .infer
            .sizes
            .iter()
            .map(|(h, w)| format!("{h}x{w}"))
            .collect();
        lines.push(format!(
            "depth maps: {} views at {}, N' = {}",
            self.infer.views,
            sizes.join(", "),
            self.infer.n_views
        ));
        lines.push(format!(
            "cloud: {} points -> {}",
            self.fuse.points,
            self.out.join(&self.fuse.ply).display()
        ));
        lines.push(format!(
            "picture: {} (view {}, {}: reference | cloud)",
            self.out.join(&self.render.png).display(),
            self.render.view,
            self.render.view_name
        ));
        let times: Vec<String> = self
            .steps
            .iter()
            .map(|s| {
                format!(
                    "{} {:.1}{}",
                    s.step.name(),
                    s.seconds,
                    if s.ran { "" } else { " (done before)" }
                )
            })
            .collect();
        lines.push(format!("seconds: {}", times.join(", ")));
        lines.push(format!(
            "total {:.1} s in this run; report {}",
            self.seconds,
            Layout::new(&self.out).report().display()
        ));
        lines
    }
}
