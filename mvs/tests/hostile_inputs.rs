//! One test per hole a fuzzing pass found (issue 13): each hostile input now
//! gives an error naming the file or field and the bound, never a panic, an
//! abort or a run that only fails after writing.

use crate::common;

use common::png_claiming;

use mvs::io::cam::{format_cam, parse_cam, CamFile, DepthLine, DepthStepRule};
use mvs::io::pair::parse_pair;
use nalgebra::{Matrix3, Matrix4};
use std::path::Path;
use std::process::Command;

fn err_text<T: std::fmt::Debug>(r: mvs::Result<T>) -> String {
    r.expect_err("hostile input must be refused").to_string()
}

/// Runs `lamvs ARGS` with a fixed memory limit; returns (success, stderr).
fn lamvs(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_lamvs"))
        .args(args)
        .env("LAMVS_MEMORY_LIMIT_MIB", "16384")
        .output()
        .expect("the binary runs");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn assert_refused(args: &[&str], needle: &str) {
    let (ok, stderr) = lamvs(args);
    assert!(!ok, "lamvs {args:?} must fail");
    assert!(
        stderr.contains(needle) && !stderr.contains("panicked"),
        "lamvs {args:?}: expected an error naming `{needle}`, got: {stderr}"
    );
}

// ---- pair.txt ----------------------------------------------------------

#[test]
fn pair_source_count_of_2_pow_63_is_an_error() {
    for m in ["9223372036854775808", "9223372036854775809"] {
        let text = format!("1\n0\n{m} 1 2.0\n");
        let e = err_text(parse_pair(Path::new("pair.txt"), &text));
        assert!(
            e.starts_with("pair.txt line 3: expected 1 + 2·M tokens (M = 92233720368547758"),
            "{e}"
        );
    }
}

#[test]
fn pair_with_huge_source_count_fails_the_dataset_loader_cleanly() {
    let dir = common::TempDir::new("hostile-pair");
    let scene = dir.path().join("scan1");
    std::fs::create_dir_all(&scene).unwrap();
    std::fs::write(scene.join("pair.txt"), "1\n0\n9223372036854775808 1 2.0\n").unwrap();
    let config = mvs::data::TestConfig::new(&scene);
    let e = err_text(mvs::data::TestDataset::open(config));
    assert!(e.contains("pair.txt line 3"), "{e}");
}

// ---- golden manifest ----------------------------------------------------

#[test]
fn golden_manifest_with_huge_train_view_is_an_error() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../tests/fixtures/golden/s0_64x96_v5/manifest.json");
    let text = std::fs::read_to_string(&path).unwrap();
    assert!(mvs::golden::Manifest::parse(&path, &text).is_ok());
    for n in ["18446744073709551615", "1000000000000", "4294967297", "65"] {
        let bad = text.replace("\"train_view\": 5", &format!("\"train_view\": {n}"));
        assert_ne!(bad, text);
        let e = err_text(mvs::golden::Manifest::parse(&path, &bad));
        assert!(
            e.contains("field `train_view`") && e.contains("2..=64"),
            "{n}: {e}"
        );
    }
    let bad = text.replace("\"views\": 5", "\"views\": 99999");
    let e = err_text(mvs::golden::Manifest::parse(&path, &bad));
    assert!(e.contains("field `views`") && e.contains("2..=4096"), "{e}");
}

// ---- command-line flags -------------------------------------------------

#[test]
fn synth_views_out_of_range_is_an_error() {
    let dir = common::TempDir::new("hostile-synth-views");
    let out = dir.path().join("o");
    for v in ["18446744073709551615", "100000000"] {
        assert_refused(
            &["synth", "--out", out.to_str().unwrap(), "--views", v],
            "views: need 2..=1000",
        );
    }
    assert!(!out.exists(), "nothing may be written");
}

#[test]
fn synth_num_depth_depth_min_and_distance_out_of_range_are_errors() {
    let dir = common::TempDir::new("hostile-synth-depth");
    let out = dir.path().join("o");
    let o = out.to_str().unwrap();
    assert_refused(
        &["synth", "--out", o, "--num-depth", "18446744073709551615"],
        "num_depth: need 2..=4096",
    );
    assert_refused(
        &["synth", "--out", o, "--depth-min", "1e308"],
        "depth_min: the hypotheses from depth_min 1e308",
    );
    assert_refused(
        &["synth", "--out", o, "--distance", "1e-300"],
        "distance: need a number in 0.001..=10000000",
    );
    assert!(!out.exists());
}

#[test]
fn bench_infer_with_huge_views_or_size_is_an_error() {
    assert_refused(
        &["bench", "infer", "--views", "18446744073709551615"],
        "views: need 2..=4096",
    );
    assert_refused(
        &["bench", "infer", "--size", "8192x8192"],
        "size: bench infer at 8192x8192, 5 views needs about",
    );
    assert_refused(
        &["bench", "infer", "--size", "99999x99999"],
        "expected sides of 1..=16384 pixels",
    );
}

/// The memory plan takes the process's own limits, not only the machine's
/// RAM: under `ulimit -v` (RLIMIT_AS) of 2 GiB a 1024x1280 inference (about
/// 3 GiB by the plan) is refused naming that limit, and the environment
/// variable can lower the limit but not raise it.
#[test]
fn the_memory_plan_obeys_the_address_space_limit() {
    let run = |env: &str| {
        let out = Command::new("bash")
            .arg("-c")
            .arg(format!(
                "ulimit -v 2097152 && {env} exec \"$0\" bench infer --size 1024x1280 --repeats 1"
            ))
            .arg(env!("CARGO_BIN_EXE_lamvs"))
            .env_remove("LAMVS_MEMORY_LIMIT_MIB")
            .output()
            .unwrap();
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    for env in ["", "LAMVS_MEMORY_LIMIT_MIB=100000"] {
        let (code, stderr) = run(env);
        assert_eq!(code, Some(1), "{env}: {stderr}");
        assert!(
            stderr.contains("more than the 2048 MiB this process may use (set by RLIMIT_AS"),
            "{env}: {stderr}"
        );
    }
    let (code, stderr) = run("LAMVS_MEMORY_LIMIT_MIB=1000");
    assert_eq!(code, Some(1), "{stderr}");
    assert!(
        stderr
            .contains("more than the 1000 MiB this process may use (set by LAMVS_MEMORY_LIMIT_MIB"),
        "{stderr}"
    );
}

#[test]
fn demo_with_zero_views_or_odd_size_fails_before_writing() {
    let dir = common::TempDir::new("hostile-demo");
    let out = dir.path().join("o");
    let o = out.to_str().unwrap();
    assert_refused(
        &["demo", "--out", o, "--no-temple", "--views", "0"],
        "views: need 2..=1000, got 0",
    );
    assert_refused(
        &["demo", "--out", o, "--no-temple", "--size", "40x40"],
        "size: expected multiples of 32",
    );
    assert!(!out.exists(), "the demo wrote before refusing");
}

#[test]
fn forward_with_nan_tolerances_is_an_error() {
    let case = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/golden/s0_64x96_v5");
    let case = case.to_str().unwrap();
    assert_refused(
        &["forward", case, "--tie-gap", "nan", "--prob-tol", "nan"],
        "tie_gap: need a number in 0..=1000000, got NaN",
    );
    assert_refused(
        &["forward", case, "--prob-tol=-1"],
        "prob_tol: need a number in 0..=1000000, got -1",
    );
}

// ---- camera files -------------------------------------------------------

fn cam_text(k: Matrix3<f64>, depth: &str) -> String {
    let cam = CamFile {
        extrinsic: Matrix4::identity(),
        intrinsic: k,
        depth: None,
    };
    // The first 11 lines (extrinsic, blank, intrinsic, blank), then our depth line.
    let full = format_cam(&cam);
    let head: Vec<&str> = full.lines().take(11).collect();
    format!("{}\n{depth}\n", head.join("\n"))
}

fn good_k() -> Matrix3<f64> {
    Matrix3::new(361.5, 0.0, 80.0, 0.0, 361.5, 64.0, 0.0, 0.0, 1.0)
}

fn hypotheses(line: &str, rule: DepthStepRule) -> mvs::Result<Vec<f32>> {
    let path = Path::new("cams/00000000_cam.txt");
    let cam = parse_cam(path, &cam_text(good_k(), line))?;
    cam.depth_line(path)?.hypotheses(rule, 192, 1.06)
}

#[test]
fn cam_depth_line_1e308_1e308_is_an_error() {
    assert!(hypotheses("425 2.5", DepthStepRule::Rescaled).is_ok());
    let e = err_text(hypotheses("1e308 1e308", DepthStepRule::FirstTwo));
    assert!(
        e.starts_with("depth line: the hypotheses of depth_min 1e308 interval 1e308"),
        "{e}"
    );
    assert!(e.contains("need every value finite"), "{e}");
}

#[test]
fn cam_depth_line_with_huge_num_is_an_error() {
    // A count of 1e300 intervals is no count: refused by the depth-range check.
    let e = err_text(hypotheses("425 2.5 1e300", DepthStepRule::Rescaled));
    assert!(
        e.contains("the depth line `425.0 2.5 1e300` is not a depth range: need num"),
        "{e}"
    );
}

#[test]
fn cam_depth_line_with_tiny_interval_is_an_error() {
    let e = err_text(hypotheses("425 1e-300", DepthStepRule::FirstTwo));
    assert!(e.contains("need a strictly increasing list"), "{e}");
}

#[test]
fn cam_with_zero_or_singular_k_is_an_error() {
    let path = Path::new("cams/00000000_cam.txt");
    for k in [
        Matrix3::zeros(),
        Matrix3::new(361.5, 0.0, 80.0, 0.0, 361.5, 64.0, 0.0, 0.0, 0.0),
        Matrix3::new(361.5, 0.0, 80.0, 361.5, 0.0, 64.0, 0.0, 0.0, 1.0),
        Matrix3::new(1e-300, 0.0, 80.0, 0.0, 1e-300, 64.0, 0.0, 0.0, 1e-300),
    ] {
        let e = err_text(parse_cam(path, &cam_text(k, "425 2.5")));
        assert!(
            e.starts_with("cams/00000000_cam.txt lines 8-10: intrinsic K is not a pinhole camera"),
            "{k:?}: {e}"
        );
    }
}

#[test]
fn num_depth_beyond_the_bound_is_an_error() {
    let line = DepthLine {
        depth_min: 425.0,
        interval: 2.5,
        num: None,
        depth_max: None,
    };
    let e = err_text(line.hypotheses(DepthStepRule::FirstTwo, usize::MAX, 1.0));
    assert!(e.starts_with("num_depth: need 2..=4096"), "{e}");
}

// ---- images --------------------------------------------------------------

#[test]
fn png_decompression_bomb_is_refused_by_the_pixel_budget() {
    let path = Path::new("images/00000000.png");
    let bomb = png_claiming(8000, 8000);
    assert!(bomb.len() < 100);
    let e = err_text(mvs::io::image::parse_rgb(path, &bomb));
    assert!(
        e.contains("8000 x 8000 = 64000000 pixels exceeds the pixel budget of 50000000")
            && e.contains("LAMVS_MAX_PIXELS"),
        "{e}"
    );
    // A raised budget lets the header through; the (truncated) data then
    // fails as a decoding error instead.
    let e = err_text(mvs::io::image::decode_with_budget(path, &bomb, 100_000_000));
    assert!(e.contains("cannot decode"), "{e}");
    assert_eq!(mvs::io::image::DEFAULT_MAX_PIXELS, 50_000_000);
}

// ---- interrupted writes ---------------------------------------------------

#[test]
fn temp_files_of_interrupted_writes_are_removed_on_the_next_write() {
    let dir = common::TempDir::new("hostile-tmp");
    let d = dir.path();
    let me = std::process::id();
    // PID 999999999 is above Linux's pid_max (4194304): never alive.
    let dead = d.join(".depth.pfm.999999999-0.tmp");
    let live = d.join(format!(".depth.pfm.{me}-7.tmp"));
    let others = [
        d.join(".notours.tmp"),
        d.join("x.12-3.tmp"),
        d.join(".a.b-c.tmp"),
    ];
    for p in others.iter().chain([&dead, &live]) {
        std::fs::write(p, b"partial").unwrap();
    }
    mvs::io::write_atomic(&d.join("out.txt"), b"new").unwrap();
    assert!(!dead.exists(), "a dead writer's temp file must be removed");
    assert!(live.exists(), "a live writer's temp file must stay");
    for p in &others {
        assert!(p.exists(), "{} is not ours and must stay", p.display());
    }
    assert_eq!(std::fs::read(d.join("out.txt")).unwrap(), b"new");
    // The age rule: a temp file older than the limit goes even if its PID lives.
    assert_eq!(mvs::io::remove_stale_temps(d, std::time::Duration::ZERO), 1);
    assert!(!live.exists());
    assert_eq!(mvs::io::temp_file_pid(".a.txt.123-4.tmp"), Some(123));
    assert_eq!(mvs::io::temp_file_pid(".a.txt.123-.tmp"), None);
}

#[test]
fn an_interrupted_scene_overwrite_is_recognised_and_redone() {
    let dir = common::TempDir::new("hostile-scene");
    let out = dir.path().join("s");
    let mut config = mvs::synth::SynthConfig::new(3, 4, 32, 40);
    config.layouts = mvs::synth::Layouts {
        dtu: false,
        test: true,
        blended: false,
    };
    config.score_points = 50;
    config.supersample = 1;
    mvs::synth::generate(&config, &out, &|| {}).unwrap();
    assert!(mvs::synth::is_complete(&out));
    let view3 = out.join("test/scan1/cams/00000003_cam.txt");
    assert!(view3.is_file());
    // An interruption: the marker is missing, the folder is recognised as half-written.
    let marker = out.join(mvs::synth::write::COMPLETE_MARKER);
    let saved = std::fs::read(&marker).unwrap();
    std::fs::remove_file(&marker).unwrap();
    assert!(!mvs::synth::is_complete(&out));
    std::fs::write(&marker, saved).unwrap();
    // An overwrite with fewer views removes the old set first: no view 3 left.
    config.views = 3;
    mvs::synth::generate(&config, &out, &|| {}).unwrap();
    assert!(mvs::synth::is_complete(&out));
    assert!(
        !view3.exists(),
        "an old view was left mixed with the new set"
    );
    let listed = std::fs::read_to_string(&marker).unwrap();
    assert!(
        listed.contains("test/scan1/cams/00000002_cam.txt"),
        "{listed}"
    );
    assert!(!listed.contains("00000003"), "{listed}");
}

/// `fuse` plans its memory from the depth maps' PFM headers before loading
/// any: in another tool's folder (no markers to disown it), a (sparse)
/// 30000 x 30000 map, about 44 GB of work as a reference view, is refused
/// naming OUT and the limit, with nothing written.
#[test]
fn fuse_plans_its_memory_from_the_map_headers() {
    let tmp = common::TempDir::new("hostile-fuse-memory");
    let scene = common::test_layout_scene(tmp.path(), 1, 4, (32, 48), 100, Some(15.0));
    let out = tmp.path().join("out");
    common::gt_as_inference(&scene, &out.join("scan1"));
    // Another tool's maps (no infer.json, no markers): read as they are.
    std::fs::remove_file(out.join("scan1/infer.json")).unwrap();
    std::fs::remove_dir_all(out.join("scan1/done")).unwrap();
    let header = b"Pf\n30000 30000\n-1.000000\n";
    let depth = out.join("scan1/depth_est/00000001.pfm");
    std::fs::write(&depth, header).unwrap();
    let file = std::fs::OpenOptions::new()
        .write(true)
        .open(&depth)
        .unwrap();
    file.set_len(header.len() as u64 + 4 * 30000 * 30000)
        .unwrap();
    drop(file);
    assert_refused(
        &[
            "fuse",
            out.to_str().unwrap(),
            "--scene",
            scene.to_str().unwrap(),
            "--quiet",
        ],
        "OUT: fusing 4 reference views (4 depth maps, 900.0 Mpx)",
    );
    assert_refused(
        &[
            "fuse",
            out.to_str().unwrap(),
            "--scene",
            scene.to_str().unwrap(),
            "--quiet",
        ],
        "needs about 42057 MiB, more than the 16384 MiB",
    );
    assert!(!out.join("mvsnet001_l3.ply").exists());
    // A header whose size disagrees with the file is named before any load.
    std::fs::write(&depth, b"Pf\n48 32\n-1.000000\n\0\0\0\0").unwrap();
    assert_refused(
        &[
            "fuse",
            out.to_str().unwrap(),
            "--scene",
            scene.to_str().unwrap(),
            "--quiet",
        ],
        "00000001.pfm pixel data: expected 6144 bytes (48 x 32 x 1 float32), got 4",
    );
}

/// `eval cloud` plans from the PLY headers before reading either cloud: a
/// header claiming 10^9 vertices is refused naming PLY and the limit.
#[test]
fn eval_cloud_plans_its_memory_from_the_ply_headers() {
    let tmp = common::TempDir::new("hostile-eval-cloud-memory");
    let ply = tmp.path().join("huge.ply");
    std::fs::write(
        &ply,
        "ply\nformat binary_little_endian 1.0\nelement vertex 1000000000\n\
         property float x\nproperty float y\nproperty float z\nend_header\n",
    )
    .unwrap();
    let p = ply.to_str().unwrap();
    assert_refused(&["eval", "cloud", p, "--gt", p], "PLY: scoring");
    assert_refused(
        &["eval", "cloud", p, "--gt", p],
        "(2000000000 points in all) needs about 244140 MiB, more than the 16384 MiB",
    );
}

/// A file read whole that is larger than the process may allocate (here a
/// sparse 3 GiB "checkpoint" under `ulimit -v` 2 GiB) is an error naming the
/// file, not an abort in the allocator (`layers::read_file`).
#[test]
fn a_file_larger_than_the_address_space_is_an_error_not_an_abort() {
    let tmp = common::TempDir::new("hostile-huge-file");
    let ckpt = tmp.path().join("huge.ckpt");
    let file = std::fs::File::create(&ckpt).unwrap();
    file.set_len(3 << 30).unwrap();
    drop(file);
    let out = Command::new("bash")
        .arg("-c")
        .arg("ulimit -v 2097152 && exec \"$0\" export \"$1\" --out \"$2\"")
        .arg(env!("CARGO_BIN_EXE_lamvs"))
        .arg(&ckpt)
        .arg(tmp.path().join("w.safetensors"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("huge.ckpt")
            && stderr
                .contains("the file holds 3221225472 bytes, more than this process can allocate")
            && !stderr.contains("panicked"),
        "{stderr}"
    );
}
