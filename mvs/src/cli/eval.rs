//! `lamvs eval depth|cloud|silhouette`: scores of depth maps, point clouds
//! and silhouettes; a JSON file plus a table on stdout.

use crate::error::{MvsError, Result};
use crate::eval::cloud::{evaluate_cloud, CloudEvalConfig};
use crate::eval::depth::{gt_files, mean_scores, read_gt, score_depth, DepthScores};
use crate::eval::silhouette::{silhouette_scores, SilhouetteView};
use crate::io::cam::{read_cam, DepthStepRule};
use crate::io::image::read_gray;
use crate::io::pair::read_pair;
use crate::io::pfm::read_pfm;
use crate::io::ply::read_ply;
use crate::viz::colour_map;
use clap::{Args, Subcommand};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use tensor::Tensor;

/// Arguments of `lamvs eval`.
#[derive(Args, Debug, Clone)]
pub struct EvalArgs {
    #[command(subcommand)]
    pub what: EvalCommand,
}

#[derive(Subcommand, Debug, Clone)]
pub enum EvalCommand {
    /// Depth maps OUT/<scene>/depth_est/{id}.pfm against GT: mean abs error and the
    /// share of pixels with error > 2, 4, 8, in scene units and in hypothesis
    /// intervals, per view and per scene (mean over views). Writes
    /// OUT/<scene>/eval/depth.json and OUT/<scene>/eval/{id}_error.png (|error| from
    /// 0 to 8 intervals, black = no GT).
    Depth(EvalDepthArgs),
    /// A point cloud against a GT cloud: DTU accuracy / completeness (thinning,
    /// outlier distance, mean and median, overall = their mean; without DTU's
    /// observability mask and ground plane) and precision / recall / F-score at a
    /// threshold (Tanks and Temples style, without alignment and crop).
    Cloud(EvalCloudArgs),
    /// Silhouette precision (share of points inside every view's silhouette) and
    /// completeness (share of silhouette pixels the projected cloud covers), for scenes
    /// with masks (Middlebury).
    Silhouette(EvalSilhouetteArgs),
}

#[derive(Args, Debug, Clone)]
pub struct EvalDepthArgs {
    /// Output root of lamvs infer (reads OUT/<scene>/depth_est/).
    pub out: PathBuf,
    /// Input scene folder: <scene> is its name; pair.txt lists the views; cams/ depth
    /// lines give each view's hypothesis interval (SPEC §8.2).
    #[arg(long)]
    pub scene: PathBuf,
    /// GT folder [default: SCENE/depth_gt]: {id:08}.pfm (+ _mask.png) or DTU's
    /// depth_map_{id:04}.pfm (+ depth_visual_{id:04}.png); mask > 10 = valid.
    #[arg(long)]
    pub gt: Option<PathBuf>,
    /// Hypothesis count L of the §8.2 interval rule.
    #[arg(long, default_value_t = 192)]
    pub num_depth: usize,
    /// Interval scale of the §8.2 interval rule.
    #[arg(long, default_value_t = 1.06)]
    pub interval_scale: f64,
    /// JSON output [default: OUT/<scene>/eval/depth.json].
    #[arg(long)]
    pub json: Option<PathBuf>,
}

#[derive(Args, Debug, Clone)]
pub struct EvalCloudArgs {
    /// The reconstruction (PLY).
    pub ply: PathBuf,
    /// The ground-truth cloud (PLY), e.g. a synthetic scene's test/scanK/gt_points.ply.
    #[arg(long)]
    pub gt: PathBuf,
    /// Thinning radius of the reconstruction, scene units (DTU: 0.2 mm); 0 = none.
    #[arg(long, default_value_t = 0.2)]
    pub downsample: f64,
    /// Outlier distance: nearest-neighbour distances >= this are dropped, scene units
    /// (DTU: 20 mm).
    #[arg(long, default_value_t = 20.0)]
    pub max_dist: f64,
    /// F-score threshold tau, scene units (clouds voxel-averaged at tau/2 first).
    #[arg(long, default_value_t = 1.0)]
    pub threshold: f64,
    /// Seed of the random thinning order.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// JSON output [default: the PLY's path with extension .eval.json].
    #[arg(long)]
    pub json: Option<PathBuf>,
}

#[derive(Args, Debug, Clone)]
pub struct EvalSilhouetteArgs {
    /// The reconstruction (PLY).
    pub ply: PathBuf,
    /// Scene folder: pair.txt lists the views, cams/ the cameras (K at mask size).
    #[arg(long)]
    pub scene: PathBuf,
    /// Mask folder [default: SCENE/masks]: {id:08}.png, > 127 = object.
    #[arg(long)]
    pub masks: Option<PathBuf>,
    /// Pixels around each projected point counted as covered (a (2r+1)^2 square).
    #[arg(long, default_value_t = 1)]
    pub radius: usize,
    /// JSON output [default: the PLY's path with extension .silhouette.json].
    #[arg(long)]
    pub json: Option<PathBuf>,
}

fn write_json(path: &Path, value: &Value) -> Result<()> {
    let text = serde_json::to_string_pretty(value)
        .map_err(|e| MvsError::invalid("json", format!("cannot serialise the scores: {e}")))?;
    crate::io::write_atomic(path, format!("{text}\n").as_bytes())?;
    println!("wrote {}", path.display());
    Ok(())
}

fn scene_views(scene: &Path) -> Result<Vec<usize>> {
    let pair = read_pair(&scene.join("pair.txt"))?;
    let mut ids: Vec<usize> = pair.entries.iter().map(|e| e.ref_id).collect();
    ids.dedup();
    Ok(ids)
}

fn scene_name(scene: &Path) -> String {
    scene
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

fn depth_row(name: &str, s: &DepthScores) -> String {
    format!(
        "{name:>10} {:>9} {:>10.4} {:>7.2} {:>7.2} {:>7.2} {:>9.4} {:>7.2} {:>7.2} {:>7.2}",
        s.valid_pixels,
        s.units.abs_error,
        100.0 * s.units.thres2,
        100.0 * s.units.thres4,
        100.0 * s.units.thres8,
        s.intervals.abs_error,
        100.0 * s.intervals.thres2,
        100.0 * s.intervals.thres4,
        100.0 * s.intervals.thres8
    )
}

fn run_depth(args: &EvalDepthArgs) -> Result<()> {
    let scene = scene_name(&args.scene);
    let view_dir = args.out.join(&scene);
    let gt_dir = args
        .gt
        .clone()
        .unwrap_or_else(|| args.scene.join("depth_gt"));
    let mut rows = Vec::new();
    let mut json_views = Vec::new();
    println!(
        "{:>10} {:>9} {:>10} {:>7} {:>7} {:>7} {:>9} {:>7} {:>7} {:>7}",
        "view", "pixels", "abs", ">2 %", ">4 %", ">8 %", "abs/int", ">2i %", ">4i %", ">8i %"
    );
    for id in scene_views(&args.scene)? {
        let est_path = view_dir.join("depth_est").join(format!("{id:08}.pfm"));
        if !est_path.is_file() {
            continue;
        }
        let (gt_path, mask_path) = gt_files(&gt_dir, id).ok_or_else(|| {
            MvsError::dataset(
                &gt_dir,
                format!(
                    "no GT depth for view {id} (expected {id:08}.pfm or depth_map_{id:04}.pfm)"
                ),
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
        let cam_path = args.scene.join("cams").join(format!("{id:08}_cam.txt"));
        let line = read_cam(&cam_path)?.depth_line(&cam_path)?;
        let interval = line.step(DepthStepRule::Rescaled, args.num_depth, args.interval_scale);
        let (scores, error) = score_depth(est.data(), h, w, &gt, interval)?;
        let err_map = Tensor::from_vec(&[h, w], error)?;
        let png = view_dir.join("eval").join(format!("{id:08}_error.png"));
        colour_map(&err_map, 0.0, (8.0 * interval) as f32, None)?.write_png(&png)?;
        println!("{}", depth_row(&format!("{id}"), &scores));
        json_views.push(json!({"id": id, "scores": scores.json(), "error_png": png}));
        rows.push(scores);
    }
    let mean = mean_scores(&rows).ok_or_else(|| {
        MvsError::dataset(
            &view_dir,
            "no view with both an estimate and valid GT pixels",
        )
    })?;
    println!("{}", depth_row("scene", &mean));
    println!("(abs in scene units, abs/int in hypothesis intervals; >k: share of valid pixels with error > k)");
    let path = args
        .json
        .clone()
        .unwrap_or_else(|| view_dir.join("eval").join("depth.json"));
    write_json(
        &path,
        &json!({"scene": scene, "gt": gt_dir, "views": json_views, "scene_mean": mean.json()}),
    )
}

fn run_cloud(args: &EvalCloudArgs) -> Result<()> {
    let data = read_ply(&args.ply)?;
    let gt = read_ply(&args.gt)?;
    let config = CloudEvalConfig {
        downsample: args.downsample,
        max_dist: args.max_dist,
        threshold: args.threshold,
        seed: args.seed,
    };
    let s = evaluate_cloud(&data.points, &gt.points, config)?;
    println!(
        "{} points ({} after thinning at {}) against {} GT points",
        s.data_points, s.data_thinned, args.downsample, s.gt_points
    );
    println!("{:>14} {:>10} {:>10} {:>8}", "", "mean", "median", "kept %");
    for (name, d) in [("accuracy", &s.accuracy), ("completeness", &s.completeness)] {
        println!(
            "{name:>14} {:>10.4} {:>10.4} {:>8.2}",
            d.mean,
            d.median,
            100.0 * d.kept as f64 / d.total as f64
        );
    }
    println!("{:>14} {:>10.4}", "overall", s.overall);
    println!(
        "at {}: precision {:.2} %, recall {:.2} %, F-score {:.2} %",
        args.threshold,
        100.0 * s.precision,
        100.0 * s.recall,
        100.0 * s.fscore
    );
    let path = args
        .json
        .clone()
        .unwrap_or_else(|| args.ply.with_extension("eval.json"));
    let mut value = s.json();
    value["ply"] = json!(args.ply);
    value["gt"] = json!(args.gt);
    write_json(&path, &value)
}

fn run_silhouette(args: &EvalSilhouetteArgs) -> Result<()> {
    let cloud = read_ply(&args.ply)?;
    let mask_dir = args
        .masks
        .clone()
        .unwrap_or_else(|| args.scene.join("masks"));
    let mut views = Vec::new();
    for id in scene_views(&args.scene)? {
        let mask_path = mask_dir.join(format!("{id:08}.png"));
        let mask = read_gray(&mask_path)?;
        let cam = read_cam(&args.scene.join("cams").join(format!("{id:08}_cam.txt")))?;
        views.push(SilhouetteView {
            id,
            k: cam.intrinsic,
            e: cam.extrinsic,
            height: mask.height,
            width: mask.width,
            inside: mask.data.iter().map(|&v| v > 127).collect(),
        });
    }
    let s = silhouette_scores(&cloud.points, &views, args.radius)?;
    println!("{:>6} {:>10} {:>10}", "view", "inside %", "covered %");
    for v in &s.views {
        println!(
            "{:>6} {:>10.2} {:>10.2}",
            v.id,
            100.0 * v.inside,
            100.0 * v.coverage
        );
    }
    println!(
        "{} points: silhouette precision {:.2} % (inside every view), completeness {:.2} % \
         (silhouette pixels covered, radius {} px)",
        s.points,
        100.0 * s.precision,
        100.0 * s.completeness,
        args.radius
    );
    let path = args
        .json
        .clone()
        .unwrap_or_else(|| args.ply.with_extension("silhouette.json"));
    let mut value = s.json();
    value["ply"] = json!(args.ply);
    value["masks"] = json!(mask_dir);
    write_json(&path, &value)
}

/// Runs `lamvs eval`.
pub fn run(args: &EvalArgs) -> Result<()> {
    match &args.what {
        EvalCommand::Depth(a) => run_depth(a),
        EvalCommand::Cloud(a) => run_cloud(a),
        EvalCommand::Silhouette(a) => run_silhouette(a),
    }
}
