//! `lamvs eval depth|cloud|silhouette|cams|tracks`: scores of depth maps, point
//! clouds, silhouettes and cameras, and depth maps at re-triangulated COLMAP
//! tracks; a JSON file plus a table on stdout.

use crate::check::{outputs_apart, places_in, Place};
use crate::cli::DepthLineArgs;
use crate::error::{MvsError, Result};
use crate::eval::align::{camera_alignment_with, AlignFit, CameraAlignment, Similarity};
use crate::eval::cloud::{evaluate_cloud, CloudEvalConfig};
use crate::eval::depth::DepthScores;
use crate::eval::depth_scene::{depth_scene, scene_name, DepthSceneEval};
use crate::eval::silhouette::{silhouette_scores, silhouette_views};
use crate::eval::tracks::{evaluate_tracks, reprojection_summary, ErrorStats, TracksConfig};
use crate::infer::outputs::settings_key;
use crate::io::lock::{lock_output, LockMode};
use crate::io::ply::{read_ply, read_ply_vertex_count};
use crate::io::{path_text, path_text_opt};
use clap::{Args, Subcommand};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

/// Arguments of `lamvs eval`.
#[derive(Args, Debug, Clone)]
pub struct EvalArgs {
    #[command(subcommand)]
    pub what: EvalCommand,
}

#[derive(Subcommand, Debug, Clone)]
pub enum EvalCommand {
    /// Depth maps OUT/<scene>/depth_est/{id}.pfm of the current infer run (views whose
    /// marker done/{id}.json carries infer.json's settings key; others are skipped and
    /// listed; a folder with neither, from another tool, is read as it is) against GT: mean abs error and the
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
    /// The cameras of a scene against the same views' cameras in another frame (e.g. a
    /// `lamvs import colmap` scene against the ground truth): the least-squares
    /// similarity of the camera centres (Umeyama), the centre errors after it, and the
    /// angle between the viewing directions; writes the similarity for `--sim3` of
    /// `eval cloud` and `eval silhouette`. Views are matched by id.
    Cams(EvalCamsArgs),
    /// Depth maps OUT/<scene>/depth_est/{id}.pfm at the feature tracks of a COLMAP
    /// sparse model, each track re-triangulated with the scene's GT cameras (DLT +
    /// Gauss-Newton; COLMAP's pixel centres at 0.5 shifted to 0): relative error
    /// |d - z| / z at the nearest pixel of every observation, over all observations
    /// (raw) and over those the fused final mask OUT/<scene>/mask/{id}_final.png keeps,
    /// and the share the mask keeps (coverage). Writes OUT/<scene>/eval/tracks.json.
    Tracks(EvalTracksArgs),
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
    #[command(flatten)]
    pub depth_line: DepthLineArgs,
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
    /// Move the reconstruction by this similarity before scoring (the five-line
    /// file `lamvs eval cams --sim3-out` writes: s; R's rows; t; y = s R x + t).
    #[arg(long)]
    pub sim3: Option<PathBuf>,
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
    /// Move the reconstruction by this similarity before scoring (the five-line
    /// file `lamvs eval cams --sim3-out` writes: s; R's rows; t; y = s R x + t).
    #[arg(long)]
    pub sim3: Option<PathBuf>,
    /// JSON output [default: the PLY's path with extension .silhouette.json].
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// `eval cams --fit`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum FitArg {
    /// Least squares over the camera centres (Umeyama).
    Centres,
    /// Least squares over the rays' distances inside the depth ranges.
    Rays,
}

#[derive(Args, Debug, Clone)]
pub struct EvalCamsArgs {
    /// The scene whose cameras are scored (MVSNet layout: pair.txt, cams/).
    pub scene: PathBuf,
    /// The reference scene (e.g. the ground truth) with the same view ids.
    #[arg(long)]
    pub gt: PathBuf,
    /// Where to write the fitted similarity (SCENE frame -> GT frame).
    #[arg(long)]
    pub sim3_out: Option<PathBuf>,
    /// What the similarity is fitted to: the camera centres, or the cameras'
    /// rays inside SCENE's depth ranges (distance of SCENE's rays from the GT
    /// rays through the same pixels: how the pictures agree, see
    /// mvs::eval::align; it needs depth lines in SCENE's cams).
    #[arg(long, value_enum, default_value = "centres")]
    pub fit: FitArg,
    /// JSON output [default: SCENE/cams_eval.json].
    #[arg(long)]
    pub json: Option<PathBuf>,
}

#[derive(Args, Debug, Clone)]
pub struct EvalTracksArgs {
    /// Output root of lamvs infer (reads OUT/<scene>/{depth_est,cams,mask}/).
    pub out: PathBuf,
    /// Input scene folder: <scene> is its name; pair.txt lists the views, cams/ holds
    /// the ground-truth cameras the tracks are re-triangulated with.
    #[arg(long)]
    pub scene: PathBuf,
    /// COLMAP sparse model folder (cameras, images, points3D as .txt, or .bin);
    /// image NAME {id}.{ext} is scene view id, other images are skipped.
    #[arg(long)]
    pub colmap: PathBuf,
    /// Largest mean reprojection error under the GT cameras of a kept track, pixels.
    #[arg(long, default_value_t = 1.0)]
    pub max_reproj: f64,
    /// Smallest angle (degrees) two of a track's rays must make at the point.
    #[arg(long, default_value_t = 1.5)]
    pub min_angle: f64,
    /// JSON output [default: OUT/<scene>/eval/tracks.json].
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
    let path = args
        .json
        .clone()
        .unwrap_or_else(|| view_dir.join("eval").join("depth.json"));
    let mut inputs = places_in("--scene", &args.scene, &["pair.txt", "cams"]);
    inputs.push(Place::new("OUT", view_dir.join("depth_est")));
    inputs.push(Place::new("--gt", &gt_dir));
    outputs_apart(
        &inputs,
        &[
            Place::new("OUT", view_dir.join("eval")),
            Place::new("--json", &path),
        ],
    )?;
    // Infer or fuse writing OUT meanwhile would change what is scored.
    let _lock = match args.out.is_dir() {
        true => Some(lock_output(
            "OUT",
            &args.out,
            "lamvs eval depth",
            LockMode::Exclusive,
        )?),
        false => None,
    };
    let DepthSceneEval {
        views,
        mean,
        skipped,
        run,
    } = depth_scene(
        &args.out,
        &args.scene,
        &gt_dir,
        args.depth_line.num_depth,
        args.depth_line.interval_scale,
    )?;
    println!(
        "{:>10} {:>9} {:>10} {:>7} {:>7} {:>7} {:>9} {:>7} {:>7} {:>7}",
        "view", "pixels", "abs", ">2 %", ">4 %", ">8 %", "abs/int", ">2i %", ">4i %", ">8i %"
    );
    let mut json_views = Vec::new();
    for (id, scores, png) in &views {
        println!("{}", depth_row(&format!("{id}"), scores));
        json_views.push(json!({"id": id, "scores": scores.json(), "error_png": path_text(png)}));
    }
    println!("{}", depth_row("scene", &mean));
    for (id, why) in &skipped {
        println!("skipped view {id}: {why}");
    }
    println!("(abs in scene units, abs/int in hypothesis intervals; >k: share of valid pixels with error > k)");
    write_json(
        &path,
        &json!({
            "scene": scene, "gt": path_text(&gt_dir), "settings_key": settings_key(&run),
            "views": json_views, "scene_mean": mean.json(),
            "skipped": skipped.iter().map(|(id, why)| json!({"id": id, "reason": why})).collect::<Vec<_>>(),
        }),
    )
}

/// The reconstruction's points, moved by the similarity file if one is given.
fn read_points(ply: &Path, sim3: Option<&Path>) -> Result<Vec<[f32; 3]>> {
    let mut points = read_ply(ply)?.points;
    if let Some(path) = sim3 {
        let similarity = Similarity::read(path)?;
        println!(
            "moved {} points by {} (scale {:.6})",
            points.len(),
            path.display(),
            similarity.scale
        );
        for p in &mut points {
            *p = similarity.apply_f32(*p);
        }
    }
    Ok(points)
}

/// Bytes `eval cloud` holds per point of either cloud besides the file
/// itself (read whole): the point and colour, the thinned copy, a k-d tree
/// index, a nearest distance, a voxel-mean point and its tree (measured
/// order of magnitude, rounded up).
const CLOUD_BYTES_PER_POINT: u64 = 128;

/// Refuses clouds that would not fit in memory, from their PLY headers
/// (vertex counts) and file sizes, before any is loaded; names `PLY`.
fn plan_cloud_memory(clouds: &[&Path]) -> Result<()> {
    let mut estimate = Some(0u64);
    let mut points = 0u64;
    for &path in clouds {
        let n = read_ply_vertex_count(path)? as u64;
        let bytes = std::fs::metadata(path)
            .map_err(|e| MvsError::io(path, "reading the size of", e))?
            .len();
        points = points.saturating_add(n);
        estimate = estimate
            .and_then(|e| e.checked_add(bytes))
            .and_then(|e| e.checked_add(n.checked_mul(CLOUD_BYTES_PER_POINT)?));
    }
    crate::check::fits_in_memory(
        "PLY",
        &format!(
            "scoring {} ({points} points in all)",
            clouds
                .iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(" against ")
        ),
        estimate,
    )
}

fn run_cloud(args: &EvalCloudArgs) -> Result<()> {
    let path = args
        .json
        .clone()
        .unwrap_or_else(|| args.ply.with_extension("eval.json"));
    let mut inputs = vec![Place::new("PLY", &args.ply), Place::new("--gt", &args.gt)];
    inputs.extend(args.sim3.as_ref().map(|p| Place::new("--sim3", p)));
    outputs_apart(&inputs, &[Place::new("--json", &path)])?;
    plan_cloud_memory(&[&args.ply, &args.gt])?;
    let points = read_points(&args.ply, args.sim3.as_deref())?;
    let gt = read_ply(&args.gt)?;
    let config = CloudEvalConfig {
        downsample: args.downsample,
        max_dist: args.max_dist,
        threshold: args.threshold,
        seed: args.seed,
    };
    let s = evaluate_cloud(&points, &gt.points, config)?;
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
    let mut value = s.json();
    value["ply"] = json!(path_text(&args.ply));
    value["gt"] = json!(path_text(&args.gt));
    value["sim3"] = json!(path_text_opt(args.sim3.as_deref()));
    write_json(&path, &value)
}

fn run_silhouette(args: &EvalSilhouetteArgs) -> Result<()> {
    let mask_dir = args
        .masks
        .clone()
        .unwrap_or_else(|| args.scene.join("masks"));
    let path = args
        .json
        .clone()
        .unwrap_or_else(|| args.ply.with_extension("silhouette.json"));
    let mut inputs = places_in("--scene", &args.scene, &["pair.txt", "cams"]);
    inputs.push(Place::new("PLY", &args.ply));
    inputs.push(Place::new("--masks", &mask_dir));
    inputs.extend(args.sim3.as_ref().map(|p| Place::new("--sim3", p)));
    outputs_apart(&inputs, &[Place::new("--json", &path)])?;
    plan_cloud_memory(&[&args.ply])?;
    let points = read_points(&args.ply, args.sim3.as_deref())?;
    let views = silhouette_views(&args.scene, &mask_dir)?;
    let s = silhouette_scores(&points, &views, args.radius)?;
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
    let mut value = s.json();
    value["ply"] = json!(path_text(&args.ply));
    value["masks"] = json!(path_text(&mask_dir));
    value["sim3"] = json!(path_text_opt(args.sim3.as_deref()));
    write_json(&path, &value)
}

fn run_cams(args: &EvalCamsArgs) -> Result<()> {
    let fit = match args.fit {
        FitArg::Centres => AlignFit::Centres,
        FitArg::Rays => AlignFit::Rays,
    };
    let path = args
        .json
        .clone()
        .unwrap_or_else(|| args.scene.join("cams_eval.json"));
    let mut inputs = places_in("SCENE", &args.scene, &["pair.txt", "cams"]);
    inputs.extend(places_in("--gt", &args.gt, &["pair.txt", "cams"]));
    let mut outputs = vec![Place::new("--json", &path)];
    outputs.extend(args.sim3_out.as_ref().map(|p| Place::new("--sim3-out", p)));
    outputs_apart(&inputs, &outputs)?;
    let CameraAlignment {
        similarity,
        views,
        ray_px,
    } = camera_alignment_with(&args.scene, &args.gt, fit)?;
    println!(
        "{:>6} {:>14} {:>10} {:>8}",
        "view", "centre error", "axis deg", "rays px"
    );
    for (k, (id, centre, angle)) in views.iter().enumerate() {
        let px = ray_px.get(k).map_or("–".into(), |p| format!("{p:.3}"));
        println!("{id:>6} {centre:>14.6} {angle:>10.4} {px:>8}");
    }
    let n = views.len() as f64;
    let mean = views.iter().map(|v| v.1).sum::<f64>() / n;
    let max = views.iter().map(|v| v.1).fold(0.0, f64::max);
    let mean_angle = views.iter().map(|v| v.2).sum::<f64>() / n;
    let ray_mean = (!ray_px.is_empty()).then(|| ray_px.iter().sum::<f64>() / ray_px.len() as f64);
    println!(
        "{} views, fit to the {}: centre error mean {mean:.6} max {max:.6} (GT units), axis error mean {mean_angle:.4} deg, rays {} px; scale {:.8}",
        views.len(),
        match fit {
            AlignFit::Centres => "centres",
            AlignFit::Rays => "rays",
        },
        ray_mean.map_or("–".into(), |p| format!("{p:.3}")),
        similarity.scale
    );
    if let Some(path) = &args.sim3_out {
        let comment = format!(
            "{} -> {}: least-squares similarity of {} cameras' {} (lamvs eval cams)",
            args.scene.display(),
            args.gt.display(),
            views.len(),
            match fit {
                AlignFit::Centres => "centres",
                AlignFit::Rays => "rays",
            }
        );
        similarity.write(path, &comment)?;
        println!("wrote {}", path.display());
    }
    let r = &similarity.rotation;
    write_json(
        &path,
        &json!({
            "scene": path_text(&args.scene), "gt": path_text(&args.gt),
            "scale": similarity.scale,
            "rotation": [[r[(0, 0)], r[(0, 1)], r[(0, 2)]], [r[(1, 0)], r[(1, 1)], r[(1, 2)]], [r[(2, 0)], r[(2, 1)], r[(2, 2)]]],
            "translation": [similarity.translation.x, similarity.translation.y, similarity.translation.z],
            "fit": match fit { AlignFit::Centres => "centres", AlignFit::Rays => "rays" },
            "centre_error_mean": mean, "centre_error_max": max, "axis_error_mean_deg": mean_angle,
            "ray_px_mean": ray_mean,
            "views": views.iter().enumerate().map(|(k, (id, c, a))| json!({"id": id, "centre_error": c, "axis_error_deg": a, "ray_px": ray_px.get(k)})).collect::<Vec<_>>(),
        }),
    )
}

fn pct(v: Option<f64>, digits: usize) -> String {
    v.map_or("-".into(), |v| format!("{:.*}", digits, 100.0 * v))
}

/// `count median% <=0.1% <=1%` of one error set, `-` where empty.
fn stats_cells(s: &Option<ErrorStats>) -> String {
    format!(
        "{:>6} {:>8} {:>7} {:>7}",
        s.map_or(0, |s| s.count),
        pct(s.map(|s| s.median), 3),
        pct(s.map(|s| s.within_0p1), 1),
        pct(s.map(|s| s.within_1), 1)
    )
}

fn run_tracks(args: &EvalTracksArgs) -> Result<()> {
    let scene = scene_name(&args.scene);
    let view_dir = args.out.join(&scene);
    let config = TracksConfig {
        max_reproj: args.max_reproj,
        min_angle_deg: args.min_angle,
        ..TracksConfig::default()
    };
    let path = args
        .json
        .clone()
        .unwrap_or_else(|| view_dir.join("eval").join("tracks.json"));
    let mut inputs = places_in("--scene", &args.scene, &["pair.txt", "cams"]);
    inputs.extend(places_in("OUT", &view_dir, &["depth_est", "cams", "mask"]));
    inputs.push(Place::new("--colmap", &args.colmap));
    outputs_apart(&inputs, &[Place::new("--json", &path)])?;
    let report = evaluate_tracks(&view_dir, &args.scene, &args.colmap, &config)?;
    let (t, s) = (&report.tracks, &report.scores);
    println!(
        "{}: {} images, {} matched to views of {scene}",
        args.colmap.display(),
        t.images,
        t.matched.len()
    );
    for im in &t.skipped {
        println!("  skipped image {}: {}", im.name, im.reason);
    }
    if t.observations_skipped > 0 {
        println!(
            "  {} of {} observations are in skipped images",
            t.observations_skipped, t.observations_read
        );
    }
    let d = &t.dropped;
    println!(
        "tracks: {} read, {} kept, {} dropped ({} in < 2 views, {} degenerate, {} rays < {} deg apart, \
         {} behind a camera, {} mean reprojection > {} px)",
        t.tracks_read,
        t.kept.len(),
        d.total(),
        d.few_views,
        d.degenerate,
        d.small_angle,
        config.min_angle_deg,
        d.behind_camera,
        d.reprojection,
        config.max_reproj
    );
    if let Some((mean, median)) = reprojection_summary(t) {
        println!(
            "kept tracks under the GT cams: reprojection mean {mean:.3} px, median {median:.3} px; \
             keypoint sigma {:.3} px",
            t.sigma_px
        );
    }
    for (id, n) in &s.not_inferred {
        println!("  view {id}: no depth map, {n} observations not scored");
    }
    println!(
        "{:>6} {:>6} | {:>6} {:>8} {:>7} {:>7} | {:>6} {:>8} {:>7} {:>7} | {:>8}",
        "view",
        "obs",
        "raw",
        "median%",
        "<=0.1%",
        "<=1%",
        "mask",
        "median%",
        "<=0.1%",
        "<=1%",
        "cover%"
    );
    let mut json_value = report.json();
    for v in &s.views {
        println!(
            "{:>6} {:>6} | {} | {} | {:>8}",
            v.id,
            v.observations,
            stats_cells(&v.raw),
            if v.has_mask {
                stats_cells(&v.masked)
            } else {
                format!("{:>31}", "no final mask")
            },
            pct(v.coverage, 2)
        );
    }
    println!(
        "{:>6} {:>6} | {} | {} | {:>8}",
        "all",
        s.observations,
        stats_cells(&s.raw),
        if s.views_with_mask > 0 {
            stats_cells(&s.masked)
        } else {
            format!("{:>31}", "no final mask")
        },
        pct(s.coverage, 2)
    );
    println!(
        "(relative depth error |d - z| / z at the nearest pixel; raw: every observation in the map, \
         mask: those the final mask keeps; cover: share of observations the final mask keeps)"
    );
    if s.views_with_mask == 0 {
        println!(
            "no final masks under {} (run lamvs fuse first): raw figures only",
            view_dir.join("mask").display()
        );
    } else if s.views_with_mask < s.views.len() {
        println!(
            "{} of {} views have a final mask; mask and coverage figures are over those",
            s.views_with_mask,
            s.views.len()
        );
    }
    if let Some(sig) = s.reference_sigma_median {
        println!(
            "reference depth uncertainty (1 sigma, from the keypoint sigma): median {:.4} % of z",
            100.0 * sig
        );
    }
    json_value["scene"] = json!(path_text(&args.scene));
    json_value["colmap"] = json!(path_text(&args.colmap));
    json_value["out"] = json!(path_text(&view_dir));
    write_json(&path, &json_value)
}

/// Runs `lamvs eval`.
pub fn run(args: &EvalArgs) -> Result<()> {
    match &args.what {
        EvalCommand::Depth(a) => run_depth(a),
        EvalCommand::Cloud(a) => run_cloud(a),
        EvalCommand::Silhouette(a) => run_silhouette(a),
        EvalCommand::Cams(a) => run_cams(a),
        EvalCommand::Tracks(a) => run_tracks(a),
    }
}
