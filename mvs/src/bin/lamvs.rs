//! `lamvs`: the LAMVSNet command line.
//!
//! Subcommands (more — `forward`, `infer`, `train`, `bench` — plug into
//! [`Command`]):
//!
//! * `lamvs synth --out DIR …`: write a synthetic dataset with exact ground
//!   truth in the DTU training, test and BlendedMVS layouts.

use clap::{Args, Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use mvs::cli::parse_size;
use mvs::synth::{generate, total_steps, ImageFormat, Layouts, SynthConfig};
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
    /// The whole pipeline on a synthetic scene lamvs makes itself.
    ///
    /// Ray-casts a scene with exact ground truth, builds LAMVSNet with
    /// PyTorch's default initialisation, measures depth error on held-out
    /// views, trains briefly with the paper's recipe (Adam, warm-up,
    /// classification loss, view shuffle), measures again, and writes depth,
    /// confidence and error pictures plus the trained weights.
    Demo(mvs::cli::demo::DemoArgs),
    /// Time the network (train step, inference) or its kernels (micro) on
    /// synthetic inputs; one JSON line per case, with the field names of the
    /// PyTorch reference script ref/bench_torch.py.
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
    /// Gaussian image noise, standard deviation in 8-bit levels.
    #[arg(long, default_value_t = 0.0)]
    noise: f64,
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
    let mut config = SynthConfig::new(args.seed, args.views, height, width);
    config.scenes = args.scenes;
    config.distance = args.distance;
    config.arc_degrees = args.arc;
    config.depth_min = args.depth_min.unwrap_or(425.0 * args.distance / 650.0);
    config.depth_interval = args.depth_interval.unwrap_or(2.5 * args.distance / 650.0);
    config.num_depth = args.num_depth;
    config.supersample = args.supersample;
    config.noise = args.noise;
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
    let bar = if args.quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(total_steps(&config))
    };
    bar.set_style(
        ProgressStyle::with_template(
            "{msg} [{bar:40}] {pos}/{len} views, {elapsed} elapsed, eta {eta}",
        )
        .expect("the template is valid")
        .progress_chars("=> "),
    );
    bar.set_message("synth");
    let start = std::time::Instant::now();
    let names = generate(&config, &args.out, &|| bar.inc(1))?;
    bar.finish_and_clear();
    println!(
        "wrote {} scene(s) ({}) of {} views at {}x{} to {} in {:.1} s; valid depth {} .. {:.4}",
        names.len(),
        names.join(", "),
        config.views,
        height,
        width,
        args.out.display(),
        start.elapsed().as_secs_f64(),
        config.depth_min,
        config.depth_max()
    );
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Synth(args) => synth(args),
        Command::Forward(args) => return mvs::cli::forward::run(&args),
        Command::Demo(args) => mvs::cli::demo::run(&args),
        Command::Bench(args) => return mvs::cli::bench::run(&args),
        Command::Train(args) => mvs::cli::train::run(&args),
        Command::Export(args) => mvs::cli::export::run(&args),
        Command::Infer(args) => mvs::cli::infer::run(&args),
        Command::Fuse(args) => mvs::cli::fuse::run(&args),
        Command::Eval(args) => mvs::cli::eval::run(&args),
        Command::Render(args) => mvs::cli::render::run(&args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
