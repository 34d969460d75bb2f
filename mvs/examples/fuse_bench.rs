//! Benchmark of `lamvs fuse` (not a test): writes the infer layout (SPEC §8.4)
//! from a test-layout scene's exact GT depth plus Gaussian noise, then times
//! [`fuse_scene`] (reading every map, filtering, writing masks and the PLY)
//! and prints one JSON line. `scripts/bench_fuse.sh` runs it beside the NumPy
//! transcription on the same files.
//!
//! ```text
//! cargo run --release -p mvs --example fuse_bench -- SCENE_DIR OUT [--sigma 0.5] [--method dypcd_dtu|dypcd] [--reuse] [--refs N]
//! ```
//!
//! `--reuse` keeps an existing OUT/<scene> (no re-preparation); `--refs N`
//! fuses only the first N reference views of pair.txt (with all their sources). Reported:
//! wall seconds and process CPU seconds (all threads) of `fuse_scene`; on a
//! busy machine the CPU time is the measure (an idle 2-core machine needs
//! at least CPU / 2 of wall time).
//!
//! ```text
//! ```

use mvs::cli::bench::process_cpu_s;
use mvs::fusion::gt_layout::{write_gt_as_inference, GtLayoutConfig};
use mvs::fusion::{fuse_scene, FusionConfig, FusionPaths, Method};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (mut sigma, mut method, mut pos, mut reuse) = (0.5, Method::DypcdDtu, Vec::new(), false);
    let mut refs: Option<usize> = None;
    let mut i = 0;
    while i < args.len() {
        match args[i].as_str() {
            "--sigma" => {
                i += 1;
                sigma = args.get(i).and_then(|s| s.parse().ok()).unwrap_or(f64::NAN);
            }
            "--method" => {
                i += 1;
                method = match args.get(i).map(String::as_str) {
                    Some("dypcd") => Method::Dypcd,
                    _ => Method::DypcdDtu,
                };
            }
            "--reuse" => reuse = true,
            "--refs" => {
                i += 1;
                refs = args.get(i).and_then(|s| s.parse().ok());
            }
            other => pos.push(PathBuf::from(other)),
        }
        i += 1;
    }
    let [scene, out] = pos.as_slice() else {
        eprintln!("usage: fuse_bench SCENE_DIR OUT [--sigma S] [--method dypcd_dtu|dypcd]");
        return ExitCode::from(2);
    };
    let run = || -> mvs::Result<()> {
        let mut paths = FusionPaths::new(out, scene);
        if let Some(n) = refs {
            // The first n reference views of pair.txt (all their sources stay).
            let mut pair = mvs::io::pair::read_pair(&paths.pair)?;
            pair.entries.truncate(n);
            paths.pair = out.join(format!("pair_first_{n}.txt"));
            mvs::io::pair::write_pair(&paths.pair, &pair)?;
        }
        let prep = Instant::now();
        if !(reuse && paths.view_dir().join("depth_est").is_dir()) {
            write_gt_as_inference(
                scene,
                &paths.view_dir(),
                GtLayoutConfig {
                    noise_sigma: sigma,
                    seed: 1,
                },
            )?;
        }
        let prep = prep.elapsed().as_secs_f64();
        let start = Instant::now();
        let cpu0 = process_cpu_s();
        let report = fuse_scene(&paths, &FusionConfig::new(method), &|| {})?;
        let seconds = start.elapsed().as_secs_f64();
        let cpu = process_cpu_s() - cpu0;
        println!(
            "{}",
            serde_json::json!({
                "impl": "lamvs", "method": method.name(), "views": report.views.len(),
                "threads": rayon::current_num_threads(), "refs": refs, "sigma": sigma,
                "points": report.cloud.points.len(), "prepare_seconds": prep, "seconds": seconds, "cpu_seconds": cpu,
            })
        );
        Ok(())
    };
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
