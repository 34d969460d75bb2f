//! `lamvs import {colmap|middlebury|torch}`: real inputs from other tools.

use crate::check::{outputs_apart, places_in, Place};
use crate::import::colmap::{colmap_scene, ColmapImportConfig, ModelFormat};
use crate::import::middlebury::{middlebury_scene, MiddleburyConfig, MiddleburyDepth};
use crate::import::scene::{write_scene, DepthRule, ImportedScene};
use crate::import::torch::{load_into, read_checkpoint};
use crate::model::{Aggregation, LamvsConfig, LamvsNet};
use crate::{MvsError, Result};
use clap::{Args, Subcommand};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// `lamvs import …`.
#[derive(Args, Debug)]
pub struct ImportArgs {
    #[command(subcommand)]
    pub what: ImportCommand,
}

#[derive(Subcommand, Debug)]
pub enum ImportCommand {
    /// A COLMAP sparse model (TEXT or BIN) to the MVSNet test layout.
    ///
    /// Reads cameras, images and points3D (.bin preferred when both exist;
    /// COLMAP 4's frames/rigs files are ignored), writes OUT/images (copied,
    /// or undistorted to a pinhole camera with bilinear resampling for the
    /// SIMPLE_RADIAL, RADIAL and OPENCV models), OUT/cams with K in the
    /// MVSNet pixel convention (COLMAP's principal point − 0.5) and a depth
    /// line from the points each image sees, OUT/pair.txt by the MVSNet
    /// view-selection score (θ0 = 5°, σ1 = 1, σ2 = 10) over shared points,
    /// and OUT/views.txt (id → image name). Views are numbered in image-name
    /// order; an image without a depth range is skipped and named.
    Colmap(ColmapArgs),
    /// Middlebury `*_par.txt` cameras to the MVSNet test layout.
    ///
    /// One camera per line: `name k11..k33 r11..r33 t1 t2 t3` (K already in
    /// the MVSNet pixel convention). Depth ranges from --bbox (the corners'
    /// depths widened by --bbox-margin) or one --depth-range for all views;
    /// pair.txt scored over points of the box (or the views' frusta).
    Middlebury(MiddleburyArgs),
    /// An official LAMVSNet PyTorch checkpoint (.ckpt) to safetensors.
    ///
    /// Reads the torch.save zip archive with an allowlist unpickler (only
    /// OrderedDict / Counter, _rebuild_tensor_v2, _rebuild_parameter and
    /// torch.*Storage; any other global is refused by name and nothing is
    /// executed), takes the state_dict under "model" (or "state_dict"),
    /// strips "module." prefixes, loads it strictly into LAMVSNet with the
    /// official names and writes it with `--out`.
    Torch(TorchArgs),
}

#[derive(Args, Debug)]
pub struct ColmapArgs {
    /// The sparse model folder (cameras, images, points3D as .bin or .txt; e.g. sparse/0).
    pub sparse: PathBuf,
    /// The folder of the images the model names.
    #[arg(long)]
    pub images: PathBuf,
    /// Output scene folder (created; files with the same names are replaced).
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub ranges: ColmapImportOptions,
    /// Number of depth intervals written to the depth line (the loader's L).
    #[arg(long, default_value_t = 192)]
    pub num_depth: usize,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

/// The depth-range and view-selection options of a COLMAP import, shared with
/// `lamvs reconstruct` (flattened into both).
#[derive(Args, Debug, Clone)]
pub struct ColmapImportOptions {
    /// Sources per view in pair.txt (best first; only views sharing points).
    #[arg(long, default_value_t = 10)]
    pub max_sources: usize,
    /// Percentiles LO,HI (percent) of the depths of the points a view sees.
    #[arg(long, default_value = "1,99", value_parser = parse_pair_f64)]
    pub depth_percentiles: (f64, f64),
    /// Multiplicative widening m of the percentile depths: the range is
    /// [z_LO·(1 − m), z_HI·(1 + m)] (0.25 = MVSNet's colmap2mvsnet.py).
    #[arg(long, default_value_t = 0.1)]
    pub depth_margin: f64,
}

impl ColmapImportOptions {
    /// The library configuration, with `num_depth` intervals in the depth lines.
    pub fn config(&self, num_depth: usize) -> ColmapImportConfig {
        ColmapImportConfig {
            depth: DepthRule {
                percentiles: self.depth_percentiles,
                margin: self.depth_margin,
                num_depth,
            },
            max_sources: self.max_sources,
        }
    }
}

#[derive(Args, Debug)]
pub struct MiddleburyArgs {
    /// The `*_par.txt` file.
    pub par: PathBuf,
    /// The folder of the images it names [default: the par file's folder].
    #[arg(long)]
    pub images: Option<PathBuf>,
    /// Output scene folder (created; files with the same names are replaced).
    #[arg(long)]
    pub out: PathBuf,
    /// Object bounding box XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX in world units (the
    /// dataset README's); per-view depth range = the corners' depths.
    #[arg(long, value_parser = parse_bbox, conflicts_with = "depth_range", required_unless_present = "depth_range")]
    pub bbox: Option<[f64; 6]>,
    /// Widening of each view's corner-depth range on each side, as a fraction of its length.
    #[arg(long, default_value_t = 0.05)]
    pub bbox_margin: f64,
    /// One depth range MIN,MAX (world units) for every view, instead of --bbox.
    #[arg(long, value_parser = parse_pair_f64)]
    pub depth_range: Option<(f64, f64)>,
    /// Number of depth intervals written to the depth line (the loader's L).
    #[arg(long, default_value_t = 192)]
    pub num_depth: usize,
    /// Sources per view in pair.txt.
    #[arg(long, default_value_t = 10)]
    pub max_sources: usize,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

#[derive(Args, Debug)]
pub struct TorchArgs {
    /// The checkpoint written by torch.save (PyTorch >= 1.6 zip format).
    pub ckpt: PathBuf,
    /// Output weights (safetensors, official state_dict names).
    #[arg(long)]
    pub out: PathBuf,
    /// N_t, the views the model was trained with [default: read from the
    /// checkpoint's cost_regularization.0.conv0 weight, else 5].
    #[arg(long)]
    pub train_views: Option<usize>,
}

fn parse_pair_f64(text: &str) -> std::result::Result<(f64, f64), String> {
    let v = parse_list(text, 2)?;
    Ok((v[0], v[1]))
}

fn parse_bbox(text: &str) -> std::result::Result<[f64; 6], String> {
    let v = parse_list(text, 6)?;
    let mut a = [0.0; 6];
    a.copy_from_slice(&v);
    Ok(a)
}

fn parse_list(text: &str, n: usize) -> std::result::Result<Vec<f64>, String> {
    let v: Vec<f64> = text
        .split([',', ' '])
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.trim()
                .parse::<f64>()
                .map_err(|_| format!("`{s}` is not a number"))
        })
        .collect::<std::result::Result<_, _>>()?;
    if v.len() != n || v.iter().any(|x| !x.is_finite()) {
        return Err(format!(
            "expected {n} comma-separated finite numbers, got `{text}`"
        ));
    }
    Ok(v)
}

/// Runs `lamvs import …`.
pub fn run(args: &ImportArgs) -> Result<()> {
    match &args.what {
        ImportCommand::Colmap(a) => colmap(a),
        ImportCommand::Middlebury(a) => middlebury(a),
        ImportCommand::Torch(a) => torch(a),
    }
}

/// Refuses an output scene folder whose files would overwrite the inputs:
/// `model` (the sparse model or par file, named by `model_flag`) or an image
/// a view is made from.
fn check_apart(
    model_flag: &'static str,
    model: &Path,
    scene: &ImportedScene,
    out: &Path,
) -> Result<()> {
    let mut inputs = vec![Place::new(model_flag, model)];
    for view in &scene.views {
        inputs.push(Place::new("--images", view.image.path()));
    }
    outputs_apart(
        &inputs,
        &places_in("--out", out, &["images", "cams", "pair.txt", "views.txt"]),
    )
}

fn write_with_progress(out: &Path, scene: &ImportedScene, quiet: bool) -> Result<()> {
    let bar = super::progress_bar(
        scene.views.len() as u64,
        quiet,
        "writing views [{bar:40}] {pos}/{len}, {elapsed} elapsed, eta {eta}",
    );
    write_scene(out, scene, &|| bar.inc(1))?;
    bar.finish_and_clear();
    Ok(())
}

fn print_scene(scene: &ImportedScene) {
    for (name, why) in &scene.skipped {
        println!("skipped {name}: {why}");
    }
    if let (Some(first), Some(last)) = (
        scene
            .views
            .iter()
            .map(|v| v.depth.depth_min)
            .reduce(f64::min),
        scene
            .views
            .iter()
            .filter_map(|v| v.depth.depth_max)
            .reduce(f64::max),
    ) {
        let sources: Vec<usize> = scene.pair.entries.iter().map(|e| e.sources.len()).collect();
        println!(
            "depth ranges {first:.4} .. {last:.4}; sources per view {} .. {}",
            sources.iter().min().unwrap_or(&0),
            sources.iter().max().unwrap_or(&0)
        );
    }
}

fn colmap(a: &ColmapArgs) -> Result<()> {
    let start = Instant::now();
    let config = a.ranges.config(a.num_depth);
    let (scene, report) = colmap_scene(&a.sparse, &a.images, &config)?;
    if scene.views.is_empty() {
        return Err(MvsError::dataset(
            &a.sparse,
            "no image has a depth range (no 3-D point is seen by 2 or more images); nothing to write",
        ));
    }
    println!(
        "read {} model {}: {} images, {} points ({} seen by fewer than 2 images, ignored)",
        match report.format {
            ModelFormat::Text => "TEXT",
            ModelFormat::Binary => "BIN",
        },
        a.sparse.display(),
        report.images,
        report.points,
        report.points_ignored
    );
    check_apart("SPARSE", &a.sparse, &scene, &a.out)?;
    write_with_progress(&a.out, &scene, a.quiet)?;
    print_scene(&scene);
    println!(
        "wrote {} views ({} undistorted) to {} in {:.1} s",
        scene.views.len(),
        report.undistorted,
        a.out.display(),
        start.elapsed().as_secs_f64()
    );
    Ok(())
}

fn middlebury(a: &MiddleburyArgs) -> Result<()> {
    let start = Instant::now();
    let depth = match (a.bbox, a.depth_range) {
        (Some(b), _) => MiddleburyDepth::BBox {
            min: [b[0], b[1], b[2]],
            max: [b[3], b[4], b[5]],
            margin: a.bbox_margin,
        },
        (None, Some((lo, hi))) => MiddleburyDepth::Range(lo, hi),
        (None, None) => {
            return Err(MvsError::invalid("bbox", "give --bbox or --depth-range"));
        }
    };
    let images = match &a.images {
        Some(d) => d.clone(),
        None => a.par.parent().map(Path::to_path_buf).unwrap_or_default(),
    };
    let config = MiddleburyConfig {
        depth,
        num_depth: a.num_depth,
        max_sources: a.max_sources,
    };
    let scene = middlebury_scene(&a.par, &images, &config)?;
    println!("read {}: {} cameras", a.par.display(), scene.views.len());
    check_apart("PAR", &a.par, &scene, &a.out)?;
    write_with_progress(&a.out, &scene, a.quiet)?;
    print_scene(&scene);
    println!(
        "wrote {} views to {} in {:.1} s",
        scene.views.len(),
        a.out.display(),
        start.elapsed().as_secs_f64()
    );
    Ok(())
}

fn torch(a: &TorchArgs) -> Result<()> {
    outputs_apart(
        &[Place::new("CKPT", &a.ckpt)],
        &[Place::new("--out", &a.out)],
    )?;
    let ckpt = read_checkpoint(&a.ckpt)?;
    let conv0 = ckpt
        .tensors
        .iter()
        .find(|(n, _)| n == "cost_regularization.0.conv0.conv.weight")
        .map(|(_, t)| t.shape.clone());
    let has_late = ckpt
        .tensors
        .iter()
        .any(|(n, _)| n.starts_with("cost_aggregation."));
    let mut config = LamvsConfig::default();
    if !has_late {
        config.aggregation = Aggregation::Variance;
    }
    config.train_views = match (a.train_views, &conv0) {
        (Some(n), _) => n,
        (None, Some(shape)) if has_late && shape.len() == 5 => shape[1] + 1,
        _ => config.train_views,
    };
    let mut net = LamvsNet::<f32>::new(config.clone(), 0)?;
    load_into(net.params_mut(), &ckpt, &a.ckpt)?;
    net.save_safetensors(&a.out)?;
    println!(
        "read {}: top-level keys [{}], state_dict from {}{}, epoch {}",
        a.ckpt.display(),
        ckpt.top_level_keys.join(", "),
        ckpt.state_key
            .as_deref()
            .map(|k| format!("\"{k}\""))
            .unwrap_or_else(|| "the saved object".into()),
        if ckpt.prefix_stripped > 0 {
            format!(" ({} `module.` prefixes stripped)", ckpt.prefix_stripped)
        } else {
            String::new()
        },
        ckpt.epoch
            .map(|e| e.to_string())
            .unwrap_or_else(|| "-".into())
    );
    println!(
        "loaded strictly: {} tensors, {} trainable parameters ({:?} aggregation, N_t = {}); wrote {}",
        ckpt.tensors.len(),
        net.num_parameters(),
        config.aggregation,
        config.train_views,
        a.out.display()
    );
    Ok(())
}
