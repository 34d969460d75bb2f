//! Writes the files `lamvs infer` would write (SPEC §8.4) from a test-layout
//! scene's GT depth instead of the network — depth = GT (+ Gaussian noise of
//! σ scene units), every confidence 1 — so `lamvs fuse` and `lamvs eval` can
//! be tried and checked on a synthetic scene with known answers.
//!
//! ```text
//! cargo run --release -p mvs --example gt_as_infer -- SCENE_DIR OUT [SIGMA]
//! ```
//! writes `OUT/<scene>/{depth_est,confidence,cams,images}/`.

use mvs::fusion::gt_layout::{write_gt_as_inference, GtLayoutConfig};
use mvs::fusion::FusionPaths;
use std::process::ExitCode;

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (Some(scene), Some(out)) = (args.first(), args.get(1)) else {
        eprintln!("usage: gt_as_infer SCENE_DIR OUT [SIGMA]");
        return ExitCode::from(2);
    };
    let Ok(sigma) = args.get(2).map_or(Ok(0.0), |s| s.parse::<f64>()) else {
        eprintln!("SIGMA must be a number");
        return ExitCode::from(2);
    };
    let paths = FusionPaths::new(out, scene);
    match write_gt_as_inference(
        &paths.scene_dir,
        &paths.view_dir(),
        GtLayoutConfig {
            noise_sigma: sigma,
            seed: 1,
        },
    ) {
        Ok(views) => {
            println!(
                "wrote {} views (GT depth + N(0, {sigma}^2), confidence 1) to {}",
                views.len(),
                paths.view_dir().display()
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
