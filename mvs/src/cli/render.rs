//! `lamvs render PLY --cam CAM`: a PNG of a point cloud seen from a camera
//! (z-buffered splats, [`crate::render`]), so a result can be looked at
//! without a point-cloud viewer.

use crate::check::{outputs_apart, Place};
use crate::cli::parse_size;
use crate::error::Result;
use crate::io::cam::read_cam;
use crate::io::ply::read_ply;
use crate::render::{image_size_beside, render_cloud, RenderConfig};
use clap::Args;
use std::path::PathBuf;

/// Arguments of `lamvs render`.
#[derive(Args, Debug, Clone)]
pub struct RenderArgs {
    /// The point cloud (PLY, ASCII or binary; colours used if present, else white).
    pub ply: PathBuf,
    /// MVSNet camera file to look from (K at the picture's resolution).
    #[arg(long)]
    pub cam: PathBuf,
    /// Picture size HxW [default: the size of the view's image beside the camera,
    /// CAM_DIR/../images/{id}.jpg|png, as in the test layout and infer's output].
    #[arg(long, value_parser = parse_size)]
    pub size: Option<(usize, usize)>,
    /// Splat radius in pixels (each point paints a (2r+1)^2 square, clipped to the
    /// picture; a radius above the picture's diagonal is clamped to it; the time is
    /// the same for any radius).
    #[arg(long, default_value_t = 1)]
    pub splat: usize,
    /// Output PNG [default: the PLY's path with extension .png].
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Runs `lamvs render`.
pub fn run(args: &RenderArgs) -> Result<()> {
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| args.ply.with_extension("png"));
    let mut inputs = vec![Place::new("PLY", &args.ply), Place::new("--cam", &args.cam)];
    if args.size.is_none() {
        // The view's image beside the camera gives the size.
        let images = args
            .cam
            .parent()
            .and_then(|d| d.parent())
            .map(|d| d.join("images"));
        inputs.extend(images.map(|d| Place::new("--cam", d)));
    }
    outputs_apart(&inputs, &[Place::new("--out", &out)])?;
    let cloud = read_ply(&args.ply)?;
    let cam = read_cam(&args.cam)?;
    let (height, width) = match args.size {
        Some(s) => s,
        None => image_size_beside(&args.cam)?,
    };
    let (picture, drawn) = render_cloud(
        &cloud,
        &cam.intrinsic,
        &cam.extrinsic,
        RenderConfig {
            height,
            width,
            splat: args.splat,
            background: [0, 0, 0],
        },
    )?;
    picture.write_png(&out)?;
    println!(
        "wrote {} ({height}x{width}, {} of {} points in view, {} pixels painted{})",
        out.display(),
        drawn.landed,
        cloud.points.len(),
        drawn.painted,
        crate::cli::fuse::splat_note(args.splat, drawn.splat)
    );
    Ok(())
}
