//! `lamvs reconstruct PHOTOS --out DIR`: photographs to a point cloud, the
//! cameras by COLMAP (library: [`crate::reconstruct`]). Arguments → a
//! [`ReconstructConfig`] → one [`reconstruct`] call, with progress bars.

use crate::cli::fuse::FilterOptions;
use crate::cli::import::ColmapImportOptions;
use crate::cli::infer::InferOptions;
use crate::error::Result;
use crate::import::colmap::CameraModel;
use crate::reconstruct::{reconstruct, ModelSource, Progress, ReconstructConfig, SfmConfig, Step};
use clap::{Args, ValueEnum};
use indicatif::ProgressBar;
use std::path::PathBuf;

/// The camera models COLMAP may fit (those `lamvs import colmap` reads).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum CameraModelArg {
    /// f, cx, cy.
    #[value(name = "SIMPLE_PINHOLE")]
    SimplePinhole,
    /// fx, fy, cx, cy.
    #[value(name = "PINHOLE")]
    Pinhole,
    /// f, cx, cy, k (COLMAP's default; phones).
    #[value(name = "SIMPLE_RADIAL")]
    SimpleRadial,
    /// f, cx, cy, k1, k2.
    #[value(name = "RADIAL")]
    Radial,
    /// fx, fy, cx, cy, k1, k2, p1, p2.
    #[value(name = "OPENCV")]
    Opencv,
}

/// `--redo STEP`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum StepArg {
    Features,
    Matches,
    Mapper,
    Import,
    Infer,
    Fuse,
    Render,
}

/// Arguments of `lamvs reconstruct`.
#[derive(Args, Debug, Clone)]
pub struct ReconstructArgs {
    /// Folder of photographs (.jpg, .jpeg, .png, top level only; other files are
    /// ignored with a note).
    pub photos: PathBuf,
    /// Run folder (created): colmap/ and colmap.log, scene/ (the MVSNet test layout),
    /// infer/scene/ and the cloud infer/scene.ply, render.png, report.json, steps/.
    #[arg(long)]
    pub out: PathBuf,
    /// The COLMAP program [default: `colmap` on PATH; scripts/install_colmap.sh installs it].
    #[arg(long)]
    pub colmap: Option<PathBuf>,
    /// Weights instead of the embedded models/lamvsnet_synth.safetensors
    /// (safetensors, official names; written to DIR/model.safetensors when not given).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Camera model COLMAP fits (distorted models are undistorted at import).
    #[arg(long, value_enum, default_value = "SIMPLE_RADIAL")]
    pub camera_model: CameraModelArg,
    /// One camera per photograph instead of one shared camera (photographs of
    /// different sizes, zoom changes, several devices).
    #[arg(long)]
    pub multiple_cameras: bool,
    /// Longest side, pixels, of the photographs as COLMAP's SIFT sees them.
    #[arg(long, default_value_t = SfmConfig::default().max_image_size)]
    pub sift_max_image_size: usize,
    /// Most SIFT features per photograph.
    #[arg(long, default_value_t = SfmConfig::default().max_features)]
    pub max_features: usize,
    /// Least 2-D/3-D inliers for COLMAP to register a photograph (COLMAP's own: 30).
    #[arg(long, default_value_t = SfmConfig::default().abs_pose_min_inliers)]
    pub abs_pose_min_inliers: usize,
    /// Least inlier matches of COLMAP's initial pair (COLMAP's own: 100).
    #[arg(long, default_value_t = SfmConfig::default().init_min_inliers)]
    pub init_min_inliers: usize,
    /// Smallest model COLMAP keeps, photographs (COLMAP's own: 10).
    #[arg(long, default_value_t = SfmConfig::default().min_model_size)]
    pub min_model_size: usize,
    #[command(flatten)]
    pub import: ColmapImportOptions,
    #[command(flatten)]
    pub infer: InferOptions,
    #[command(flatten)]
    pub filter: FilterOptions,
    /// Do not write the colour pictures of every depth and confidence map.
    #[arg(long)]
    pub no_pictures: bool,
    /// Splat radius of render.png, pixels.
    #[arg(long, default_value_t = 1)]
    pub splat: usize,
    /// Redo this step and every one after it, even if complete (steps whose
    /// settings changed are redone anyway).
    #[arg(long, value_enum)]
    pub redo: Option<StepArg>,
    /// No progress bars (step lines and the report are still printed).
    #[arg(long)]
    pub quiet: bool,
}

impl ReconstructArgs {
    /// The library configuration these arguments describe.
    pub fn config(&self) -> Result<ReconstructConfig> {
        let model = match &self.model {
            Some(p) => ModelSource::File(p.clone()),
            None => ModelSource::Shipped,
        };
        let mut c = ReconstructConfig::new(&self.photos, &self.out, model);
        c.colmap = self.colmap.clone();
        c.sfm = SfmConfig {
            camera_model: match self.camera_model {
                CameraModelArg::SimplePinhole => CameraModel::SimplePinhole,
                CameraModelArg::Pinhole => CameraModel::Pinhole,
                CameraModelArg::SimpleRadial => CameraModel::SimpleRadial,
                CameraModelArg::Radial => CameraModel::Radial,
                CameraModelArg::Opencv => CameraModel::Opencv,
            },
            single_camera: !self.multiple_cameras,
            max_image_size: self.sift_max_image_size,
            max_features: self.max_features,
            abs_pose_min_inliers: self.abs_pose_min_inliers,
            init_min_inliers: self.init_min_inliers,
            min_model_size: self.min_model_size,
        };
        self.infer.apply(&mut c.infer)?;
        c.infer.pictures = !self.no_pictures;
        c.scene = self.infer.overrides()?;
        c.import = self.import.config(c.infer.num_depth);
        c.fusion = self
            .filter
            .config(c.infer.num_depth, c.infer.interval_scale)?;
        c.splat = self.splat;
        c.redo = self.redo.map(|s| match s {
            StepArg::Features => Step::Features,
            StepArg::Matches => Step::Matches,
            StepArg::Mapper => Step::Mapper,
            StepArg::Import => Step::Import,
            StepArg::Infer => Step::Infer,
            StepArg::Fuse => Step::Fuse,
            StepArg::Render => Step::Render,
        });
        c.validate()?;
        Ok(c)
    }
}

/// One progress bar, reset per step; step lines and notes above it.
struct Bars {
    bar: ProgressBar,
}

impl Progress for Bars {
    fn begin(&self, step: Step, total: u64, unit: &str) {
        self.bar.reset();
        self.bar.set_length(total);
        self.bar
            .set_message(format!("{} ({unit})", step.describe()));
    }

    fn position(&self, done: u64, total: u64) {
        if total > 0 {
            self.bar.set_length(total);
        }
        self.bar.set_position(done);
    }

    fn end(&self, step: Step, seconds: f64, skipped: bool) {
        self.bar.suspend(|| {
            if skipped {
                println!(
                    "{:<9} complete from an earlier run ({seconds:.1} s then)",
                    step.name()
                );
            } else {
                println!("{:<9} done in {seconds:.1} s", step.name());
            }
        });
        self.bar.set_length(0);
        self.bar.set_position(0);
        self.bar.set_message("");
    }

    fn note(&self, text: &str) {
        self.bar.suspend(|| println!("  {text}"));
    }
}

/// Runs `lamvs reconstruct`.
pub fn run(args: &ReconstructArgs) -> Result<()> {
    let config = args.config()?;
    let bars = Bars {
        bar: super::progress_bar(
            0,
            args.quiet,
            "{msg} [{bar:30}] {pos}/{len} {elapsed} elapsed",
        ),
    };
    let result = reconstruct(&config, &bars);
    bars.bar.finish_and_clear();
    let report = result?;
    println!();
    for line in report.lines() {
        println!("{line}");
    }
    Ok(())
}
