//! Fusion and cloud scores end to end on a synthetic scene with exact ground
//! truth: "predicted" depth = GT (confidence 1) must fuse to a cloud whose
//! accuracy and completeness against the scene's GT cloud are below 0.1 % of
//! the scene depth; GT depth with Gaussian noise of known σ must score worse.
//! Also: every bad-input case of `lamvs fuse` is an error naming the file.

use crate::common;

use common::TempDir;
use mvs::eval::cloud::{evaluate_cloud, CloudEvalConfig, CloudScores};
use mvs::fusion::gt_layout::{write_gt_as_inference, GtLayoutConfig};
use mvs::fusion::{fuse_scene, FusionConfig, FusionPaths, Method, ViewFiles};
use mvs::io::ply::read_ply;
use mvs::synth::{generate, Layouts, SynthConfig};
use std::path::Path;

const DISTANCE: f64 = 650.0;

fn scene(dir: &Path) -> std::path::PathBuf {
    let mut config = SynthConfig::new(3, 12, 96, 128);
    config.layouts = Layouts {
        dtu: false,
        test: true,
        blended: false,
    };
    config.supersample = 1;
    config.score_points = 300;
    // A 20° arc: most of the surface is seen by enough views to pass the check.
    config.arc_degrees = 20.0;
    generate(&config, dir, &|| {}).unwrap();
    dir.join("test/scan1")
}

fn fuse_and_score(scene_dir: &Path, out: &Path, sigma: f64, method: Method) -> CloudScores {
    write_gt_as_inference(
        scene_dir,
        &out.join("scan1"),
        GtLayoutConfig {
            noise_sigma: sigma,
            seed: 7,
        },
    )
    .unwrap();
    let report = fuse_scene(
        &FusionPaths::new(out, scene_dir),
        &FusionConfig::new(method),
        &|| {},
    )
    .unwrap();
    assert!(report.ply.is_file());
    let gt = read_ply(&scene_dir.join("gt_points.ply")).unwrap();
    let config = CloudEvalConfig {
        downsample: 0.2,
        max_dist: 20.0,
        threshold: 1.0,
        seed: 0,
    };
    let s = evaluate_cloud(&report.cloud.points, &gt.points, config).unwrap();
    println!(
        "{} sigma {sigma}: {} points, acc {:.4} / {:.4}, comp {:.4} / {:.4} (mean / median), \
         kept {} / {} and {} / {}; P {:.3} R {:.3} F {:.3}",
        method.name(),
        s.data_points,
        s.accuracy.mean,
        s.accuracy.median,
        s.completeness.mean,
        s.completeness.median,
        s.accuracy.kept,
        s.accuracy.total,
        s.completeness.kept,
        s.completeness.total,
        s.precision,
        s.recall,
        s.fscore
    );
    s
}

#[test]
fn exact_depth_fuses_onto_the_surface_and_noise_raises_the_scores() {
    let tmp = TempDir::new("fusion-synth");
    let scene_dir = scene(tmp.path());
    let exact = fuse_and_score(&scene_dir, &tmp.path().join("exact"), 0.0, Method::DypcdDtu);
    let bound = 1e-3 * DISTANCE;
    assert!(
        exact.accuracy.mean < bound,
        "accuracy {}",
        exact.accuracy.mean
    );
    assert!(
        exact.completeness.mean < bound,
        "completeness {}",
        exact.completeness.mean
    );
    assert!(exact.accuracy.kept as f64 > 0.99 * exact.accuracy.total as f64);
    let noisy = fuse_and_score(&scene_dir, &tmp.path().join("noisy"), 1.0, Method::DypcdDtu);
    assert!(noisy.accuracy.mean > 1.5 * exact.accuracy.mean);
    assert!(noisy.overall > exact.overall);
    assert!(noisy.fscore < exact.fscore);
    // dypcd on exact depth lands on the surface too.
    let d = fuse_and_score(&scene_dir, &tmp.path().join("dypcd"), 0.0, Method::Dypcd);
    assert!(d.accuracy.mean < bound);
}

/// Runs fusion and returns the error text (it must fail).
fn fuse_error(out: &Path, scene_dir: &Path) -> String {
    match fuse_scene(
        &FusionPaths::new(out, scene_dir),
        &FusionConfig::new(Method::DypcdDtu),
        &|| {},
    ) {
        Ok(_) => panic!("fusion should fail"),
        Err(e) => e.to_string(),
    }
}

/// Rewrites view `id`'s completion marker with its files' current sizes
/// and the run's key, as if the run had written them.
pub fn remark(view_dir: &Path, id: usize) {
    use mvs::infer::outputs::{marker_file, output_run, write_marker, OutputRun};
    let OutputRun::Infer(key) = output_run(view_dir).unwrap() else {
        panic!("{} is not an infer output", view_dir.display())
    };
    let text = std::fs::read_to_string(view_dir.join(marker_file(id))).unwrap();
    let marker: serde_json::Value = serde_json::from_str(&text).unwrap();
    let files: Vec<(String, u64)> = marker["files"]
        .as_object()
        .unwrap()
        .keys()
        .map(|rel| {
            let len = std::fs::metadata(view_dir.join(rel)).unwrap().len();
            (rel.clone(), len)
        })
        .collect();
    write_marker(view_dir, id, &key, &files, 0.0).unwrap();
}

fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_dir() {
            copy_tree(&e.path(), &to.join(e.file_name()));
        } else {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}

#[test]
fn bad_inputs_are_errors_naming_the_file() {
    let tmp = TempDir::new("fusion-bad");
    let mut config = SynthConfig::new(5, 4, 32, 40);
    config.layouts = Layouts {
        dtu: false,
        test: true,
        blended: false,
    };
    config.supersample = 1;
    config.score_points = 100;
    generate(&config, tmp.path(), &|| {}).unwrap();
    let scene_dir = tmp.path().join("test/scan1");
    let good = tmp.path().join("good");
    write_gt_as_inference(
        &scene_dir,
        &good.join("scan1"),
        GtLayoutConfig {
            noise_sigma: 0.0,
            seed: 0,
        },
    )
    .unwrap();
    fuse_scene(
        &FusionPaths::new(&good, &scene_dir),
        &FusionConfig::new(Method::DypcdDtu),
        &|| {},
    )
    .unwrap();
    let fresh = |name: &str| {
        let out = tmp.path().join(name);
        copy_tree(&good.join("scan1"), &out.join("scan1"));
        out
    };

    // A view whose file went missing after its marker: not of the current
    // run any more, so skipped as a reference and left out as a source.
    let out = fresh("missing");
    std::fs::remove_file(ViewFiles::new(&out.join("scan1"), 2).depth).unwrap();
    let report = fuse_scene(
        &FusionPaths::new(&out, &scene_dir),
        &FusionConfig::new(Method::DypcdDtu),
        &|| {},
    )
    .unwrap();
    assert_eq!(report.skipped.len(), 1, "{:?}", report.skipped);
    assert_eq!(report.skipped[0].id, 2);
    assert!(report.skipped[0].reason.contains("depth_est/00000002.pfm"));
    assert!(!report.refs.contains(&2));
    assert!(report.dropped_sources.iter().all(|d| d.source == 2));
    assert!(!report.dropped_sources.is_empty());

    // A scene camera without a depth line (dypcd_dtu needs the interval).
    let bad_scene = tmp.path().join("scene_nodepth/scan1");
    copy_tree(&scene_dir, &bad_scene);
    let cam = bad_scene.join("cams/00000000_cam.txt");
    let text = std::fs::read_to_string(&cam).unwrap();
    let cut: Vec<&str> = text.lines().take(10).collect();
    std::fs::write(&cam, cut.join("\n") + "\n").unwrap();
    let e = fuse_error(&good, &bad_scene);
    assert!(
        e.contains("00000000_cam.txt") && e.contains("depth line"),
        "{e}"
    );

    // Depth maps of the wrong size.
    let out = fresh("size");
    let files = ViewFiles::new(&out.join("scan1"), 1);
    mvs::io::pfm::write_pfm(
        &files.conf[2],
        &tensor::Tensor::from_vec(&[16, 20], vec![1.0f32; 320]).unwrap(),
    )
    .unwrap();
    // Marked as of the run again (else the view is skipped, not read).
    remark(&out.join("scan1"), 1);
    let e = fuse_error(&out, &scene_dir);
    assert!(
        e.contains("00000001.pfm") && e.contains("expected a 32 x 40"),
        "{e}"
    );

    // NaN and negative depths.
    for (name, bad) in [("nan", f32::NAN), ("negative", -3.0)] {
        let out = fresh(name);
        let files = ViewFiles::new(&out.join("scan1"), 0);
        let mut d = vec![500.0f32; 32 * 40];
        d[45] = bad;
        mvs::io::pfm::write_pfm(
            &files.depth,
            &tensor::Tensor::from_vec(&[32, 40], d).unwrap(),
        )
        .unwrap();
        let e = fuse_error(&out, &scene_dir);
        assert!(
            e.contains("depth_est/00000000.pfm")
                && e.contains("row 1, col 5")
                && e.contains(">= 0"),
            "{e}"
        );
    }

    // An output folder that cannot be written (a file where the mask folder goes).
    let out = fresh("readonly");
    std::fs::remove_dir_all(out.join("scan1/mask")).unwrap();
    std::fs::write(out.join("scan1/mask"), b"not a folder").unwrap();
    let e = fuse_error(&out, &scene_dir);
    assert!(e.contains("mask"), "{e}");

    // No per-view folder at all.
    let e = fuse_error(&tmp.path().join("nothing"), &scene_dir);
    assert!(e.contains("nothing") && e.contains("lamvs infer"), "{e}");
}

#[test]
fn middlebury_metres_scale_the_absolute_thresholds_by_the_interval() {
    // The temple is in metres: s = interval' / 2.65 per view, ~2.4e-4 .. 3.5e-4.
    let scene = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/middlebury_temple");
    let config = FusionConfig::new(Method::DypcdDtu);
    let refs: Vec<usize> = (0..16).collect();
    let scales = mvs::fusion::abs_scales(&config, &scene, &refs).unwrap();
    for (&id, &s) in &scales.per_view {
        let cam = mvs::io::cam::read_cam(&scene.join(format!("cams/{id:08}_cam.txt"))).unwrap();
        let d = cam.depth.unwrap();
        let expected = (d.num.unwrap().floor() * d.interval / 192.0 * 1.06) / 2.65;
        assert!(
            (s - expected).abs() <= 1e-12 * expected && s > 2e-4 && s < 4e-4,
            "view {id}: {s}"
        );
    }
    let lines = mvs::fusion::describe_thresholds(&config, &scales);
    assert!(
        lines.iter().any(|l| l.contains("interval' / 2.65")),
        "{lines:?}"
    );
    assert!(
        lines.iter().any(|l| l.contains("over 16 views")),
        "{lines:?}"
    );
    let fixed = FusionConfig {
        abs_scale: Some(0.001),
        ..config
    };
    let scales = mvs::fusion::abs_scales(&fixed, &scene, &refs).unwrap();
    assert!(scales.overridden && scales.per_view.values().all(|&s| s == 0.001));
}
