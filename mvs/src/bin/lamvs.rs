//! `lamvs`: the LAMVSNet command line (`lamvs <command> --help` documents
//! every option). Each command's arguments and runner live in
//! `mvs/src/cli/<command>.rs`, except `synth`, which is defined here;
//! "SPEC §x.y" means the heading of docs/SPEC.md.
//!
//! * `demo`: the shipped model reconstructs a synthetic scene and the
//!   Middlebury temple, with scores and pictures.
//! * `synth`: a synthetic dataset with exact ground truth in the DTU
//!   training, MVSNet test and BlendedMVS layouts.
//! * `train`: training on a DTU or BlendedMVS layout (SPEC §7); `export`:
//!   a checkpoint's weights as safetensors with the official names.
//! * `infer`: depth maps for whole scenes, the test recipe (SPEC §8).
//! * `fuse`: depth filtering and fusion into one point cloud (SPEC §9).
//! * `eval depth|cloud|silhouette`: scores (SPEC §11); `render`: a picture
//!   of a point cloud from a camera.
//! * `import`: COLMAP or Middlebury cameras to the test layout, an official
//!   PyTorch checkpoint to safetensors.
//! * `reconstruct`: photographs to a point cloud in one command, the cameras
//!   by COLMAP, then import, infer, fuse, a picture and a report; resumable.
//! * `forward`: one golden case against the PyTorch reference; `bench`:
//!   timings with the reference script's protocol.

use clap::{Args, Parser, Subcommand, ValueEnum};
use mvs::cli::parse_size;
use mvs::synth::{generate, total_steps, ImageFormat, Layouts, Rig, ShapeSet, SynthConfig};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "lamvs",
    version,
    about = "LAMVSNet multi-view stereo in pure Rust"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Generate a synthetic multi-view scene with exact ground truth.
    ///
    /// Ray casts (analytically, in f64) textured spheres and boxes over a
    /// background plane from N cameras on a DTU-like arc, and writes it in the
    /// DTU training layout (OUT/dtu: 7 lights, ¼-size cameras, full-resolution
    /// GT depth), the MVSNet test layout (OUT/test/scanK) and the BlendedMVS
    /// layout (OUT/blended/scanK), with pair.txt scores computed from the
    /// geometry as MVSNet's colmap2mvsnet does. Deterministic from --seed.
    Synth(SynthArgs),
    /// Run the network on a golden case and compare with the reference.
    ///
    /// Reads CASE_DIR (manifest.json, weights.safetensors, inputs as .npy),
    /// runs eval mode (and with --train train mode with the loss, parameter
    /// gradients and BN running statistics), optionally writes every output
    /// into --out, and prints per tensor the max abs and relative difference
    /// from the reference outputs the case holds. Exit status 0: all within
    /// tolerance; 1: a tolerance is exceeded; 2: the case is unreadable.
    Forward(mvs::cli::forward::ForwardArgs),
    /// Record every op of one run: paper step, shapes, statistics, content hash.
    ///
    /// Runs a golden case or one view of a test-layout scene (eval mode, or
    /// --backward: train mode + loss + backward) and writes OUT/trace.jsonl and
    /// an aligned table OUT/trace.txt; --f64 adds the float64 twin run and the
    /// per-op float32 error; --dump writes matching tensors as .npy; --pictures
    /// draws what each step holds at one pixel; --compare A B finds the first
    /// op where two traces differ (exit 1) or reports agreement (exit 0).
    Audit(mvs::cli::audit::AuditArgs),
    /// The shipped model reconstructs a synthetic scene and the Middlebury temple.
    ///
    /// Uses the embedded models/lamvsnet_synth.safetensors (or --model): ray-casts
    /// a synthetic scene with exact depth and GT cloud (a seed the model was not
    /// trained on), takes the temple photographs of tests/fixtures, runs infer,
    /// fuse (dypcd_dtu) and eval on both (depth errors and cloud accuracy /
    /// completeness against the exact GT; silhouette precision / completeness
    /// on the temple), and writes a depth / confidence / error panel and a
    /// picture of each fused cloud plus a summary table (summary.md, .json).
    Demo(mvs::cli::demo::DemoArgs),
    /// Time the network (train step, inference) or its kernels (micro) on
    /// synthetic inputs; one JSON line per case, with the field names of the
    /// PyTorch reference script reference/bench_torch.py.
    Bench(mvs::cli::bench::BenchArgs),
    /// Train LAMVSNet on a DTU or BlendedMVS layout (SPEC §7): per-step and
    /// validation logs, curves.png, checkpoints, bit-identical --resume.
    Train(Box<mvs::cli::train::TrainArgs>),
    /// Write a checkpoint's weights as safetensors with the official names.
    Export(mvs::cli::export::ExportArgs),
    /// Depth maps for whole scenes: the test recipe (SPEC 8) for every
    /// reference view of pair.txt.
    ///
    /// Writes OUT/<scene>/depth_est, confidence, cams and images (the
    /// official per-view files `lamvs fuse` reads), colour pictures, and
    /// infer.json with the settings used. Resumable: complete views are
    /// skipped (--force redoes them); --shard i/n splits the views across
    /// machines. Every input is checked before the first forward pass.
    Infer(mvs::cli::infer::InferArgs),
    /// Filter and fuse the depth maps of `lamvs infer` into one point cloud (SPEC §9).
    ///
    /// Photometric mask from the three confidences, the level-wise reprojection test
    /// against every source of pair.txt (dypcd_dtu: absolute depth bounds scaled by the
    /// scene's interval / 2.65 mm, plus the source confidence; dypcd: relative bounds),
    /// fused depth, masks per view, one binary PLY, and a picture of the cloud.
    Fuse(mvs::cli::fuse::FuseArgs),
    /// Score depth maps, point clouds or silhouettes (JSON plus a table).
    Eval(mvs::cli::eval::EvalArgs),
    /// Picture of a point cloud from a camera (z-buffered splats) as PNG.
    Render(mvs::cli::render::RenderArgs),
    /// Import real inputs: a COLMAP sparse model or Middlebury `*_par.txt`
    /// cameras (to the MVSNet test layout), or an official PyTorch checkpoint
    /// (to safetensors).
    Import(mvs::cli::import::ImportArgs),
    /// Photographs to a point cloud: COLMAP for the cameras, then import, infer,
    /// fuse, a picture and a report.
    ///
    /// Runs COLMAP's feature_extractor (CPU SIFT), exhaustive_matcher and mapper
    /// on the photographs (output captured to DIR/colmap.log), imports the largest
    /// model to the MVSNet test layout (DIR/scene), infers every view with the
    /// shipped model (or --model), fuses the depth maps (DIR/infer/scene.ply) and
    /// draws the cloud from the middle view's camera (DIR/render.png); prints and
    /// writes a report (DIR/report.json). Resumable: every step ends with a
    /// completion marker (DIR/steps/), a rerun continues after the last completed
    /// step and redoes the steps whose settings changed. Photographs COLMAP cannot
    /// register are named and left out. Needs COLMAP: scripts/install_colmap.sh.
    Reconstruct(Box<mvs::cli::reconstruct::ReconstructArgs>),
    /// Analyses of trained models: the preservation ratio of late vs early aggregation.
    Analyze(mvs::cli::analyze::AnalyzeArgs),
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Layout {
    /// DTU training layout (Rectified/, Cameras/, Depths_raw/).
    Dtu,
    /// MVSNet test layout (images/, cams/, pair.txt, depth_gt/).
    Test,
    /// BlendedMVS layout (blended_images/, cams/, rendered_depth_maps/).
    Blended,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Preset {
    /// The original scenes: a tilted plane, spheres and boxes on a DTU-like
    /// arc, fixed depth range, no photometric variation.
    Basic,
    /// The rich training corpus: --rig mixed --shapes rich --photo-textures
    /// 0.35 --specular 0.6 --photometric 1 --scale-range 3 --depth-range
    /// auto --noise 1.
    Rich,
    /// Turntable captures of one weakly textured, shaded object on a dark or
    /// uniform ground (the rich preset with --studio 1).
    Studio,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum RigArg {
    /// DTU-like arc of 1-3 rows of views in front of the objects.
    Arc,
    /// Turntable ring all around the object at a latitude of 15-55 degrees.
    Ring,
    /// Forward-moving path through a field of objects.
    Forward,
    /// One of the three per seed (arc 40 %, ring 35 %, forward 25 %).
    Mixed,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum ShapesArg {
    /// Spheres and boxes (the arc rig keeps the original plane + 2-3 of each).
    Basic,
    /// Spheres, boxes, capped cylinders and cones, tori, thin poles,
    /// occluders, height-field terrain, dark and void backgrounds.
    Rich,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum DepthRangeArg {
    /// Every view: --depth-min and --depth-interval.
    Fixed,
    /// Per view, from the visible extent of the stage (background and object boxes).
    Auto,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Format {
    Png,
    Jpg,
}

#[derive(Args)]
struct SynthArgs {
    /// Output folder (created; existing files with the same names are replaced).
    #[arg(long)]
    out: PathBuf,
    /// Master seed: cameras depend on it alone, scene K's objects on (seed, K).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Number of cameras (>= 11 gives DTU's 10 ranked sources per view).
    #[arg(long, default_value_t = 16)]
    views: usize,
    /// Image size HxW in pixels (the network wants multiples of 32).
    #[arg(long, default_value = "128x160", value_parser = parse_size)]
    size: (usize, usize),
    /// Number of scenes scan1..scanK (shared cameras, different objects).
    #[arg(long, default_value_t = 1)]
    scenes: usize,
    /// Camera distance to the look-at point, in scene units (DTU-like: mm).
    #[arg(long, default_value_t = 650.0)]
    distance: f64,
    /// Total azimuth span of the camera arc, degrees.
    #[arg(long, default_value_t = 40.0)]
    arc: f64,
    /// depth_min written to the cameras [default: 425 * distance / 650].
    #[arg(long)]
    depth_min: Option<f64>,
    /// Depth interval written to the cameras [default: 2.5 * distance / 650].
    #[arg(long)]
    depth_interval: Option<f64>,
    /// Number of intervals in the test-layout depth line (and the loaders' L).
    #[arg(long, default_value_t = 192)]
    num_depth: usize,
    /// Sub-pixel rays per axis for the colours (s x s per pixel).
    #[arg(long, default_value_t = 2)]
    supersample: usize,
    /// Gaussian image noise, standard deviation in 8-bit levels [default: 0; rich preset: 1].
    #[arg(long)]
    noise: Option<f64>,
    /// Option set the options below default to.
    #[arg(long, value_enum, default_value = "basic")]
    preset: Preset,
    /// Camera rig [default: arc; rich preset: mixed].
    #[arg(long, value_enum)]
    rig: Option<RigArg>,
    /// Shape set [default: basic; rich preset: rich].
    #[arg(long, value_enum)]
    shapes: Option<ShapesArg>,
    /// Rich shapes: objects per scene are drawn from ceil(M/2)..=M.
    #[arg(long, default_value_t = 12)]
    objects: usize,
    /// Share (0..1) of rich-scene surfaces textured with an embedded
    /// public-domain / CC0 photograph [default: 0; rich preset: 0.35].
    #[arg(long)]
    photo_textures: Option<f64>,
    /// Largest Blinn-Phong specular strength of rich-scene objects
    /// (0 = matte) [default: 0; rich preset: 0.6].
    #[arg(long)]
    specular: Option<f64>,
    /// Amplitude of per-view exposure (+-30 %), white balance (+-8 %), gamma
    /// (+-12 %) and blur (sigma up to 0.9 px) differences, 0 = none
    /// [default: 0; rich preset: 1].
    #[arg(long)]
    photometric: Option<f64>,
    /// Camera distance varies per seed by a factor in [1/R, R] (rigs other than the
    /// basic arc) [default: 1; rich preset: 3].
    #[arg(long)]
    scale_range: Option<f64>,
    /// Share (0..1) of seeds that give a studio scene: a ring of cameras around one
    /// weakly textured, shaded object on a dark or uniform ground, per-view depth
    /// ranges [default: 0; studio preset: 1].
    #[arg(long)]
    studio: Option<f64>,
    /// Depth range of the camera files [default: fixed; rich preset: auto].
    #[arg(long, value_enum)]
    depth_range: Option<DepthRangeArg>,
    /// Layouts to write (comma-separated).
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "dtu,test,blended"
    )]
    layouts: Vec<Layout>,
    /// Image format of the test layout.
    #[arg(long, value_enum, default_value = "png")]
    image_format: Format,
    /// Surface points sampled per view for the pair.txt view-selection scores.
    #[arg(long, default_value_t = 2000)]
    score_points: usize,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

fn synth(args: SynthArgs) -> mvs::Result<()> {
    let (height, width) = args.size;
    // The preset's configuration (the one `lamvs train --layout synth` uses),
    // then the flags given.
    let mut config = match args.preset {
        Preset::Basic => SynthConfig::new(args.seed, args.views, height, width),
        Preset::Rich => SynthConfig::rich(args.seed, args.views, height, width),
        Preset::Studio => SynthConfig {
            studio: 1.0,
            ..SynthConfig::rich(args.seed, args.views, height, width)
        },
    };
    config.scenes = args.scenes;
    config.distance = args.distance;
    config.arc_degrees = args.arc;
    config.depth_min = args.depth_min.unwrap_or(425.0 * args.distance / 650.0);
    config.depth_interval = args.depth_interval.unwrap_or(2.5 * args.distance / 650.0);
    config.num_depth = args.num_depth;
    config.supersample = args.supersample;
    if let Some(noise) = args.noise {
        config.noise = noise;
    }
    if let Some(rig) = args.rig {
        config.rig = match rig {
            RigArg::Arc => Rig::Arc,
            RigArg::Ring => Rig::Ring,
            RigArg::Forward => Rig::Forward,
            RigArg::Mixed => Rig::Mixed,
        };
    }
    if let Some(shapes) = args.shapes {
        config.shapes = match shapes {
            ShapesArg::Rich => ShapeSet::Rich,
            ShapesArg::Basic => ShapeSet::Basic,
        };
    }
    config.max_objects = args.objects;
    let set = |field: &mut f64, value: Option<f64>| {
        if let Some(v) = value {
            *field = v;
        }
    };
    set(&mut config.photo_textures, args.photo_textures);
    set(&mut config.specular, args.specular);
    set(&mut config.photometric, args.photometric);
    set(&mut config.scale_range, args.scale_range);
    set(&mut config.studio, args.studio);
    if let Some(range) = args.depth_range {
        config.auto_depth = matches!(range, DepthRangeArg::Auto);
    }
    if config.auto_depth && (args.depth_min.is_some() || args.depth_interval.is_some()) {
        return Err(mvs::MvsError::invalid(
            "depth_range",
            "--depth-min / --depth-interval need --depth-range fixed",
        ));
    }
    config.layouts = Layouts {
        dtu: args.layouts.contains(&Layout::Dtu),
        test: args.layouts.contains(&Layout::Test),
        blended: args.layouts.contains(&Layout::Blended),
    };
    config.test_image_format = match args.image_format {
        Format::Png => ImageFormat::Png,
        Format::Jpg => ImageFormat::Jpg,
    };
    config.score_points = args.score_points;
    config.validate()?;
    // One run at a time writes OUT (its completion marker lists one run's files).
    let _lock = mvs::io::lock::lock_output(
        "out",
        &args.out,
        "lamvs synth",
        mvs::io::lock::LockMode::Exclusive,
    )?;
    let bar = mvs::cli::progress_bar(
        total_steps(&config),
        args.quiet,
        "{msg} [{bar:40}] {pos}/{len} views, {elapsed} elapsed, eta {eta}",
    );
    bar.set_message("synth");
    let start = std::time::Instant::now();
    let names = generate(&config, &args.out, &|| bar.inc(1))?;
    bar.finish_and_clear();
    let range = if config.auto_depth {
        "per view (depth lines of the camera files)".to_string()
    } else {
        format!("{} .. {:.4}", config.depth_min, config.depth_max())
    };
    println!(
        "wrote {} scene(s) ({}) of {} views at {}x{} to {} in {:.1} s; valid depth {range}",
        names.len(),
        names.join(", "),
        config.views,
        height,
        width,
        args.out.display(),
        start.elapsed().as_secs_f64(),
    );
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if let Err(e) = mvs::check::rayon_threads_env() {
        eprintln!("error: {e}");
        return ExitCode::FAILURE;
    }
    let result = match cli.command {
        Command::Synth(args) => synth(args),
        Command::Forward(args) => return mvs::cli::forward::run(&args),
        Command::Audit(args) => return mvs::cli::audit::run(&args),
        Command::Demo(args) => mvs::cli::demo::run(&args),
        Command::Bench(args) => return mvs::cli::bench::run(&args),
        Command::Train(args) => mvs::cli::train::run(&args),
        Command::Export(args) => mvs::cli::export::run(&args),
        Command::Infer(args) => mvs::cli::infer::run(&args),
        Command::Fuse(args) => mvs::cli::fuse::run(&args),
        Command::Eval(args) => mvs::cli::eval::run(&args),
        Command::Render(args) => mvs::cli::render::run(&args),
        Command::Import(args) => mvs::cli::import::run(&args),
        Command::Reconstruct(args) => mvs::cli::reconstruct::run(&args),
        Command::Analyze(args) => mvs::cli::analyze::run(&args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
