//! `lamvs demo`: the shipped model (`models/lamvsnet_synth.safetensors`,
//! embedded in the binary) reconstructs two scenes end to end with the
//! library calls of `lamvs infer`, `fuse`, `eval` and `render`:
//!
//! 1. a synthetic scene ray-cast here with exact depth and an exact GT cloud
//!    (`mvs::synth`, test layout; a seed outside the model's training and
//!    validation seeds 1000–1999), and
//! 2. the Middlebury temple (16 real photographs, `tests/fixtures/middlebury_temple`,
//!    scored against its object silhouettes `masks/`).
//!
//! Per scene: infer (SPEC §8, preset dtu: `N' = 5`), fuse (dypcd_dtu, SPEC
//! §9.2, thresholds scaled per view by `interval' / 2.65`), eval (synthetic:
//! depth errors against the exact GT and the cloud's accuracy / completeness
//! against the GT cloud; temple: silhouette precision / completeness), a
//! panel picture of one reference view and a picture of the fused cloud from
//! that view's camera; then a summary table (stdout, `summary.md`,
//! `summary.json`). Every number printed comes from this run.

use crate::check::{outputs_apart, places_in, Place};
use crate::cli::parse_size;
use crate::eval::depth_scene::{depth_scene, depth_view, error_picture};
use crate::eval::silhouette::silhouette_views;
use crate::render::{reference_picture, render_from_view};
use std::path::{Path, PathBuf};
use std::time::Instant;

use super::progress_bar as progress;
use clap::Args;
use serde_json::{json, Value};
use tensor::Tensor;

use crate::error::{MvsError, Result};
use crate::eval::cloud::{evaluate_cloud, CloudEvalConfig, CloudScores};
use crate::eval::depth::DepthScores;
use crate::eval::silhouette::{silhouette_scores, SilhouetteScores};
use crate::fusion::{fuse_scene, mask_paths, FusionConfig, FusionPaths, FusionReport, Method};
use crate::infer::{infer_scene, InferSettings, Preset, Shard};
use crate::io::image::read_gray;
use crate::io::pfm::read_pfm;
use crate::io::ply::read_ply;
use crate::io::write_atomic;
use crate::synth::{generate, Layouts, SynthConfig};
use crate::viz::{colour_map, Picture};

pub use crate::infer::shipped::{SHIPPED_MODEL, SHIPPED_MODEL_PATH};

/// Synthetic seeds the shipped model was trained or validated on (and
/// their reserve): the demo's scene must not be one of them.
pub const TRAINING_SEEDS: std::ops::RangeInclusive<u64> = 1000..=1999;

/// Arguments of `lamvs demo`.
#[derive(Args, Debug, Clone)]
pub struct DemoArgs {
    /// Output folder: model.safetensors (the model used), scene/ (the synthetic
    /// scene), infer/ (lamvs infer and fuse outputs per scene, clouds *.ply),
    /// {synthetic,temple}_{panel,render}.png, summary.md, summary.json.
    #[arg(long, default_value = "lamvs-demo")]
    pub out: PathBuf,
    /// Seed of the synthetic scene (cameras, objects, textures); 1000-1999 are
    /// the shipped model's training and validation scenes and are refused.
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Synthetic image size HxW, pixels (multiples of 32; the network runs at
    /// this size; the shipped model was trained at 128x160).
    #[arg(long, default_value = "128x160", value_parser = parse_size)]
    pub size: (usize, usize),
    /// Cameras of the synthetic scene (>= 11 gives 10 ranked sources per view).
    #[arg(long, default_value_t = 12)]
    pub views: usize,
    /// The real scene (MVSNet test layout with masks/{id:08}.png silhouettes)
    /// [default: the repository's tests/fixtures/middlebury_temple].
    #[arg(long)]
    pub temple: Option<PathBuf>,
    /// Network input limit HxW for the real scene, pixels (floored to multiples
    /// of 32 inside it; the temple's 480x640 photographs become 288x384).
    #[arg(long, default_value = "288x384", value_parser = parse_size)]
    pub temple_size: (usize, usize),
    /// Skip the real scene.
    #[arg(long)]
    pub no_temple: bool,
    /// Weights to use instead of the embedded models/lamvsnet_synth.safetensors
    /// (safetensors, official names, N_t = 5, D = 48,32,8).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// No progress bars.
    #[arg(long)]
    pub quiet: bool,
}

const BAR: &str = "{msg} [{bar:30}] {pos}/{len} {elapsed} elapsed, eta {eta}";

/// The repository's Middlebury temple (resolved at build time, so the
/// default works from any folder while the repository is there).
fn default_temple() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/middlebury_temple")
}

/// What one scene's run produced.
struct SceneRun {
    label: &'static str,
    dir: PathBuf,
    name: String,
    views: usize,
    size: (usize, usize),
    infer_seconds: f64,
    fusion: FusionReport,
    fuse_seconds: f64,
    depth: Option<DepthScores>,
    cloud: Option<CloudScores>,
    silhouette: Option<SilhouetteScores>,
    panel: PathBuf,
    render: PathBuf,
    panel_view: usize,
}

/// `lamvs infer` on one scene with the demo's settings; returns (views,
/// seconds).
fn infer(
    settings: &InferSettings,
    dir: &Path,
    max: (usize, usize),
    quiet: bool,
    label: &str,
) -> Result<(usize, f64)> {
    let name = crate::infer::plan::scene_name(dir)?;
    let mut scene = Preset::Dtu.scene(&name);
    (scene.max_h, scene.max_w) = max;
    let views = crate::io::pair::read_pair(&dir.join("pair.txt"))?
        .entries
        .iter()
        .filter(|e| !e.sources.is_empty())
        .count();
    let bar = progress(views as u64, quiet, BAR);
    bar.set_message(format!("infer {label}"));
    let summary = infer_scene(settings, dir, &scene, &mut |_| bar.inc(1))?;
    bar.finish_and_clear();
    Ok((summary.inferred, summary.seconds))
}

/// Fusion with dypcd_dtu's defaults (thresholds scaled per view by the
/// interval, SPEC §9.2) and its seconds.
fn fuse(out: &Path, dir: &Path, quiet: bool, label: &str) -> Result<(FusionReport, f64)> {
    let paths = FusionPaths::new(out, dir);
    let refs = crate::io::pair::read_pair(&paths.pair)?.entries.len();
    let bar = progress(refs as u64, quiet, BAR);
    bar.set_message(format!("fuse {label}"));
    let start = Instant::now();
    let report = fuse_scene(&paths, &FusionConfig::new(Method::DypcdDtu), &|| bar.inc(1))?;
    bar.finish_and_clear();
    Ok((report, start.elapsed().as_secs_f64()))
}

/// Smallest and largest value where `valid` (a unit range if none).
fn range_where(map: &[f32], valid: impl Iterator<Item = bool>) -> (f32, f32) {
    let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
    for (&v, ok) in map.iter().zip(valid) {
        if ok && v.is_finite() {
            lo = lo.min(v);
            hi = hi.max(v);
        }
    }
    if lo < hi {
        (lo, hi)
    } else {
        (0.0, 1.0)
    }
}

/// A gray 8-bit image as a picture.
fn gray_picture(path: &Path) -> Result<Picture> {
    let g = read_gray(path)?;
    Ok(Picture {
        height: g.height,
        width: g.width,
        rgb: g.data.iter().flat_map(|&v| [v, v, v]).collect(),
    })
}

/// The panel of view `id`: reference | GT depth | depth | |error| (0–8
/// intervals) | confidence with GT; reference | depth | confidence | the
/// pixels fusion kept without. Depth colours span the GT's range, or
/// without GT the range of the pixels fusion kept (of all if none).
fn write_panel(
    view_dir: &Path,
    scene: &Path,
    id: usize,
    gt: bool,
    settings: &InferSettings,
    path: &Path,
) -> Result<(usize, usize)> {
    let files = crate::fusion::ViewFiles::new(view_dir, id);
    let depth = read_pfm(&files.depth)?; // [h, w]
    let confidence = read_pfm(&files.conf[2])?; // [h, w]
    let reference = reference_picture(view_dir, id)?;
    let size = (reference.height, reference.width);
    let kept = mask_paths(view_dir, id)[2].clone();
    let pictures = if gt {
        let gt_dir = scene.join("depth_gt");
        let view = depth_view(
            view_dir,
            scene,
            &gt_dir,
            id,
            settings.num_depth,
            settings.interval_scale,
        )?
        .ok_or_else(|| {
            MvsError::dataset(&files.depth, "the demo's own inference output is missing")
        })?;
        let (gt_path, mask_path) = crate::eval::depth::gt_files(&gt_dir, id)
            .ok_or_else(|| MvsError::dataset(&gt_dir, format!("no GT depth for view {id}")))?;
        let gt_map = crate::eval::depth::read_gt(&gt_path, mask_path.as_deref())?;
        if (gt_map.height, gt_map.width) != (reference.height, reference.width) {
            return Err(MvsError::dataset(
                &gt_path,
                format!(
                    "expected the GT at the network size {} x {}, got {} x {}",
                    reference.height, reference.width, gt_map.height, gt_map.width
                ),
            ));
        }
        let (lo, hi) = range_where(&gt_map.depth, gt_map.valid.iter().copied());
        let gt_depth = Tensor::from_vec(&[gt_map.height, gt_map.width], gt_map.depth.clone())?; // [H, W]
        let valid = Tensor::from_fn(&[gt_map.height, gt_map.width], |i| {
            f32::from(u8::from(gt_map.valid[i]))
        }); // [H, W]
        vec![
            reference,
            colour_map(&gt_depth, lo, hi, Some(&valid))?,
            colour_map(&depth, lo, hi, None)?,
            error_picture(&view)?,
            colour_map(&confidence, 0.0, 1.0, None)?,
        ]
    } else {
        let mask = read_gray(&kept)?;
        // Fusion may keep nothing (an untrained model): then the whole map.
        let any = mask.data.iter().any(|&m| m > 127);
        let (lo, hi) = range_where(depth.data(), mask.data.iter().map(|&m| !any || m > 127));
        vec![
            reference,
            colour_map(&depth, lo, hi, None)?,
            colour_map(&confidence, 0.0, 1.0, None)?,
            gray_picture(&kept)?,
        ]
    };
    Picture::side_by_side(&pictures, 4)?.write_png(path)?;
    Ok(size)
}

/// reference | the fused cloud | (the GT cloud), seen from view `id`'s camera.
fn write_render(
    view_dir: &Path,
    fusion: &FusionReport,
    gt_cloud: Option<&crate::io::ply::PointCloud>,
    id: usize,
    path: &Path,
) -> Result<()> {
    let mut pictures = vec![
        reference_picture(view_dir, id)?,
        render_from_view(&fusion.cloud, view_dir, id, 0)?.0,
    ];
    if let Some(gt) = gt_cloud {
        pictures.push(render_from_view(gt, view_dir, id, 0)?.0);
    }
    Picture::side_by_side(&pictures, 4)?.write_png(path)
}

fn fmt(v: Option<f64>, digits: usize) -> String {
    match v {
        Some(v) if v.is_finite() => format!("{v:.digits$}"),
        _ => "–".into(),
    }
}

fn pct(v: Option<f64>) -> String {
    fmt(v.map(|v| 100.0 * v), 1)
}

/// The summary table (markdown; printed and written as summary.md).
fn table(runs: &[SceneRun]) -> String {
    let mut s = String::new();
    s.push_str(
        "| scene | views | input | infer s (s/view) | points | depth abs (intervals) | >2 iv % | >8 iv % | accuracy | completeness | F@1 % | silhouette precision % | silhouette completeness % |\n",
    );
    s.push_str("|---|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for r in runs {
        let d = r.depth.as_ref();
        let c = r.cloud.as_ref();
        let si = r.silhouette.as_ref();
        s.push_str(&format!(
            "| {} | {} | {}x{} | {:.1} ({:.2}) | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r.label,
            r.views,
            r.size.0,
            r.size.1,
            r.infer_seconds,
            r.infer_seconds / r.views.max(1) as f64,
            r.fusion.cloud.points.len(),
            match d {
                Some(d) => format!("{:.2} ({:.2})", d.units.abs_error, d.intervals.abs_error),
                None => "–".into(),
            },
            pct(d.map(|d| d.intervals.thres2)),
            pct(d.map(|d| d.intervals.thres8)),
            fmt(c.map(|c| c.accuracy.mean), 2),
            fmt(c.map(|c| c.completeness.mean), 2),
            pct(c.map(|c| c.fscore)),
            pct(si.map(|s| s.precision)),
            pct(si.map(|s| s.completeness)),
        ));
    }
    s
}

fn scene_json(r: &SceneRun) -> Value {
    json!({
        "scene": r.label,
        "dir": crate::io::path_text(&r.dir),
        "name": r.name,
        "views": r.views,
        "input_size": [r.size.0, r.size.1],
        "infer_seconds": r.infer_seconds,
        "fuse_seconds": r.fuse_seconds,
        "points": r.fusion.cloud.points.len(),
        "ply": crate::io::path_text(&r.fusion.ply),
        "depth": r.depth.as_ref().map(|d| d.json()),
        "cloud": r.cloud.as_ref().map(|c| c.json()),
        "silhouette": r.silhouette.as_ref().map(|s| {
            json!({"points": s.points, "precision": s.precision,
                   "completeness": s.completeness, "radius_px": s.radius})
        }),
        "panel_view": r.panel_view,
        "panel": r.panel,
        "render": r.render,
    })
}

impl DemoArgs {
    /// Checks every flag before anything is written: the seed is not a
    /// training seed, `--size` is multiples of 32, `--temple-size` at least
    /// 32 x 32, and the synthetic scene's settings pass
    /// [`SynthConfig::validate`] (2..=1000 views, 8..=8192 pixels a side).
    pub fn validate(&self) -> Result<()> {
        if TRAINING_SEEDS.contains(&self.seed) {
            return Err(MvsError::invalid(
                "seed",
                format!(
                    "seeds {}..={} are the shipped model's training and validation scenes; got {} \
                     (use another seed, e.g. 7)",
                    TRAINING_SEEDS.start(),
                    TRAINING_SEEDS.end(),
                    self.seed
                ),
            ));
        }
        let (height, width) = self.size;
        if height % 32 != 0 || width % 32 != 0 || height == 0 || width == 0 {
            return Err(MvsError::invalid(
                "size",
                format!("expected multiples of 32 (the network's input), got {height}x{width}"),
            ));
        }
        let (th, tw) = self.temple_size;
        if th < 32 || tw < 32 {
            return Err(MvsError::invalid(
                "temple_size",
                format!("expected at least 32x32 (one network input), got {th}x{tw}"),
            ));
        }
        self.synth_config().validate()
    }

    /// The synthetic scene's settings: `--seed`, `--views`, `--size`, the test layout.
    fn synth_config(&self) -> SynthConfig {
        let (height, width) = self.size;
        let mut synth = SynthConfig::new(self.seed, self.views, height, width);
        synth.layouts = Layouts {
            dtu: false,
            test: true,
            blended: false,
        };
        synth
    }
}

/// Runs the demo.
pub fn run(args: &DemoArgs) -> Result<()> {
    let start = Instant::now();
    args.validate()?;
    let (height, width) = args.size;
    let temple = args.temple.clone().unwrap_or_else(default_temple);
    if !args.no_temple && !temple.join("masks").is_dir() {
        return Err(MvsError::dataset(
            &temple,
            "expected the Middlebury temple (pair.txt, cams/, images/, masks/); pass --temple DIR \
             or --no-temple",
        ));
    }
    let mut inputs = Vec::new();
    if !args.no_temple {
        inputs.extend(places_in(
            "--temple",
            &temple,
            &["pair.txt", "cams", "images", "masks"],
        ));
    }
    inputs.extend(args.model.as_ref().map(|p| Place::new("--model", p)));
    let mut written = vec![
        "scene",
        "infer",
        "summary.json",
        "summary.md",
        "synthetic_panel.png",
        "synthetic_render.png",
        "temple_panel.png",
        "temple_render.png",
    ];
    if args.model.is_none() {
        written.push("model.safetensors");
    }
    outputs_apart(&inputs, &places_in("--out", &args.out, &written))?;
    let _lock = crate::io::lock::lock_output(
        "out",
        &args.out,
        "lamvs demo",
        crate::io::lock::LockMode::Exclusive,
    )?;

    // 0. The model.
    let model = match &args.model {
        Some(path) => path.clone(),
        None => {
            let path = args.out.join("model.safetensors");
            write_atomic(&path, SHIPPED_MODEL)?;
            path
        }
    };
    let settings = InferSettings {
        model: model.clone(),
        preset: Preset::Dtu,
        network: Preset::Dtu.network(),
        num_depth: 192,
        interval_scale: 1.06,
        out: args.out.join("infer"),
        batch: 1,
        shard: Shard { index: 0, count: 1 },
        ref_ids: None,
        // Every run computes its own numbers.
        force: true,
        pictures: false,
        // a small --views scene pads as the reference test loader does
        pad_sources: true,
    };
    let loaded = crate::infer::load_model(&model, &settings.network)?;
    let n = &settings.network;
    println!(
        "model {}{}: {} parameters, N_t = {}, D = {:?}, ratios {:?}, fnv1a64 {}",
        if args.model.is_some() {
            model.display().to_string()
        } else {
            SHIPPED_MODEL_PATH.into()
        },
        if args.model.is_some() {
            ""
        } else {
            " (embedded)"
        },
        loaded.net.num_parameters(),
        n.train_views,
        n.ndepths,
        n.interval_ratios,
        loaded.digest
    );
    drop(loaded);

    // 1. The synthetic scene.
    let t0 = Instant::now();
    let synth = args.synth_config();
    let bar = progress(crate::synth::total_steps(&synth), args.quiet, BAR);
    bar.set_message("synthetic scene");
    let names = generate(&synth, &args.out.join("scene"), &|| bar.inc(1))?;
    bar.finish_and_clear();
    let synth_dir = args.out.join("scene").join("test").join(&names[0]);
    println!(
        "1. synthetic scene, seed {} (not a training seed): {} views at {height}x{width}, exact depth {:.0}..{:.0}, in {:.1} s -> {}",
        args.seed,
        args.views,
        synth.depth_min,
        synth.depth_max(),
        t0.elapsed().as_secs_f64(),
        synth_dir.display()
    );

    // 2.–4. Per scene: infer, fuse, eval, pictures.
    let mut scenes: Vec<(&'static str, PathBuf, (usize, usize))> =
        vec![("synthetic", synth_dir.clone(), (height, width))];
    if !args.no_temple {
        scenes.push(("temple", temple.clone(), args.temple_size));
    }
    let mut runs = Vec::new();
    for (label, dir, max) in scenes {
        let (views, infer_seconds) = infer(&settings, &dir, max, args.quiet, label)?;
        let name = crate::infer::plan::scene_name(&dir)?;
        let view_dir = settings.out.join(&name);
        let (fusion, fuse_seconds) = fuse(&settings.out, &dir, args.quiet, label)?;
        let synthetic = label == "synthetic";
        let bar = progress(if synthetic { 2 } else { 1 }, args.quiet, BAR);
        bar.set_message(format!("eval {label}"));
        let (mut depth, mut cloud, mut silhouette, mut gt_cloud) = (None, None, None, None);
        if synthetic {
            let mean = depth_scene(
                &settings.out,
                &dir,
                &dir.join("depth_gt"),
                settings.num_depth,
                settings.interval_scale,
            )?
            .mean;
            depth = Some(mean);
            bar.inc(1);
            let gt = read_ply(&dir.join("gt_points.ply"))?;
            // An empty cloud has no scores (the table shows –).
            if !fusion.cloud.points.is_empty() {
                cloud = Some(evaluate_cloud(
                    &fusion.cloud.points,
                    &gt.points,
                    CloudEvalConfig::default(),
                )?);
            }
            gt_cloud = Some(gt);
        } else if !fusion.cloud.points.is_empty() {
            let views = silhouette_views(&dir, &dir.join("masks"))?;
            silhouette = Some(silhouette_scores(&fusion.cloud.points, &views, 1)?);
        }
        bar.inc(1);
        bar.finish_and_clear();
        // The panel shows the middle reference view.
        let panel_view = fusion.refs[fusion.refs.len() / 2];
        let panel = args.out.join(format!("{label}_panel.png"));
        let size = write_panel(&view_dir, &dir, panel_view, synthetic, &settings, &panel)?;
        let render = args.out.join(format!("{label}_render.png"));
        write_render(&view_dir, &fusion, gt_cloud.as_ref(), panel_view, &render)?;
        let run = SceneRun {
            label,
            dir,
            name,
            views,
            size,
            infer_seconds,
            fusion,
            fuse_seconds,
            depth,
            cloud,
            silhouette,
            panel,
            render,
            panel_view,
        };
        println!(
            "{}. {label}: inferred {} views at {}x{} in {:.1} s, fused {} points in {:.1} s -> {}",
            runs.len() + 2,
            run.views,
            size.0,
            size.1,
            infer_seconds,
            run.fusion.cloud.points.len(),
            fuse_seconds,
            run.fusion.ply.display()
        );
        runs.push(run);
    }

    // 5. Summary.
    let md = table(&runs);
    println!("\n{md}");
    println!(
        "depth: mean |error| in scene units (in hypothesis intervals, 2.65 on the synthetic scene), \
         >k iv: share of GT pixels off by more than k intervals; accuracy / completeness: mean \
         distances fused cloud -> GT cloud / GT -> fused (DTU rule, outliers >= 20 dropped), F@1: \
         F-score at 1 unit; silhouette: share of points inside every view's mask / of mask pixels \
         covered (radius 1 px)."
    );
    let seconds = start.elapsed().as_secs_f64();
    let summary = json!({
        "model": crate::io::path_text(&model),
        "embedded_model": args.model.is_none(),
        "seed": args.seed,
        "scenes": runs.iter().map(scene_json).collect::<Vec<_>>(),
        "seconds": seconds,
    });
    let text = serde_json::to_string_pretty(&summary)
        .map_err(|e| MvsError::invalid("summary", e.to_string()))?;
    write_atomic(
        &args.out.join("summary.json"),
        format!("{text}\n").as_bytes(),
    )?;
    write_atomic(&args.out.join("summary.md"), md.as_bytes())?;
    let pictures: Vec<String> = runs
        .iter()
        .flat_map(|r| {
            [
                r.panel.display().to_string(),
                r.render.display().to_string(),
            ]
        })
        .collect();
    println!(
        "wrote {}, {}/summary.{{md,json}}; total {:.1} s",
        pictures.join(", "),
        args.out.display(),
        seconds
    );
    Ok(())
}
