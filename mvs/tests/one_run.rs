//! Issue 24 items 5 and 6, end to end on tiny inputs: `fuse` and `eval
//! depth` read only the views of the scene's current infer run (its
//! `infer.json` key and each view's marker) and list the others; one run at
//! a time writes an output folder (the lock names the PID holding it, and a
//! killed holder frees it); work is bounded by what it can produce (huge
//! splats, tiny grid cells, thread counts).

use crate::common;

use common::TempDir;
use mvs::infer::outputs::{marker_file, write_marker};
use mvs::io::lock::{lock_output, LockMode, LOCK_FILE};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::Instant;

fn lamvs(args: &[&str]) -> Output {
    lamvs_env(args, &[])
}

fn lamvs_env(args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_lamvs"));
    c.args(args).env("LAMVS_MEMORY_LIMIT_MIB", "16384");
    for (k, v) in env {
        c.env(k, v);
    }
    c.output().unwrap()
}

fn text(run: &Output) -> (String, String) {
    (
        String::from_utf8_lossy(&run.stdout).into_owned(),
        String::from_utf8_lossy(&run.stderr).into_owned(),
    )
}

/// Exit 1 with every needle in stderr (no panic).
fn refused(what: &str, run: &Output, needles: &[&str]) {
    let (_, e) = text(run);
    assert_eq!(run.status.code(), Some(1), "{what}: {e}");
    assert!(!e.contains("panicked at"), "{what}: {e}");
    for n in needles {
        assert!(e.contains(n), "{what}: `{n}` not in: {e}");
    }
}

fn succeeds(what: &str, run: &Output) -> String {
    let (o, e) = text(run);
    assert!(run.status.success(), "{what}: {e}");
    o
}

/// A 4-view 32x40 test-layout scene `root/test/scan1` and its GT written as
/// one complete inference run under `root/out/scan1`.
fn scene(root: &Path) -> (PathBuf, PathBuf) {
    let scene = common::test_layout_scene(root, 5, 4, (32, 40), 100, None);
    let out = root.join("out");
    common::gt_as_inference(&scene, &out.join("scan1"));
    (scene, out)
}

/// What a rerun with other settings leaves when it is killed after redoing
/// `redone`: infer.json with the new key (written first), the redone views'
/// markers with it, the others' markers with the old key.
fn killed_rerun(view_dir: &Path, redone: &[usize]) {
    let manifest = view_dir.join("infer.json");
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&manifest).unwrap()).unwrap();
    m["settings_key"] = "other-settings".into();
    std::fs::write(&manifest, m.to_string()).unwrap();
    for &id in redone {
        let marker: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(view_dir.join(marker_file(id))).unwrap())
                .unwrap();
        let files: Vec<(String, u64)> = marker["files"]
            .as_object()
            .unwrap()
            .iter()
            .map(|(k, v)| (k.clone(), v.as_u64().unwrap()))
            .collect();
        write_marker(view_dir, id, "other-settings", &files, 0.0).unwrap();
    }
}

#[test]
fn fuse_and_eval_depth_read_only_the_views_of_the_current_run() {
    let tmp = TempDir::new("one-run-views");
    let (scene, out) = scene(tmp.path());
    let (o, s) = (out.to_str().unwrap(), scene.to_str().unwrap());
    let view_dir = out.join("scan1");
    let fuse = |method: &str| lamvs(&["fuse", o, "--scene", s, "--method", method, "--quiet"]);

    // A picture of a view that is not a reference: refused before any output.
    refused(
        "--render-view 999",
        &lamvs(&[
            "fuse",
            o,
            "--scene",
            s,
            "--method",
            "dypcd",
            "--quiet",
            "--render-view",
            "999",
        ]),
        &[
            "--render-view",
            "view 999 is not a reference view",
            "pair.txt",
        ],
    );
    assert!(!out.join("scan1.ply").exists() && !view_dir.join("mask").exists());

    // One complete run: every view fused and scored, nothing skipped.
    let all = succeeds("fuse", &fuse("dypcd"));
    assert!(!all.contains("skipped"), "{all}");

    // A killed rerun with other settings redid views 0 and 1 only.
    killed_rerun(&view_dir, &[0, 1]);
    let stdout = succeeds("fuse after a killed rerun", &fuse("dypcd"));
    for id in [2, 3] {
        assert!(
            stdout.contains(&format!("skipped reference view {id}: other settings")),
            "{stdout}"
        );
    }
    assert!(
        stdout.contains("source 2 left out: other settings"),
        "{stdout}"
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(view_dir.join("fuse.json")).unwrap())
            .unwrap();
    let fused: Vec<u64> = report["views"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v["id"].as_u64().unwrap())
        .collect();
    assert_eq!(fused, [0, 1]);
    assert_eq!(report["settings_key"], "other-settings");
    assert_eq!(report["skipped"].as_array().unwrap().len(), 2);
    // Every fused view kept only current sources.
    assert!(report["views"]
        .as_array()
        .unwrap()
        .iter()
        .all(|v| v["sources"].as_u64() == Some(1)));
    // dypcd_dtu needs 2 sources: each current reference has 1, so none is usable.
    refused(
        "dypcd_dtu with 1 current source each",
        &fuse("dypcd_dtu"),
        &[
            "no reference view is usable",
            "view 0: 1 of its 3 sources current",
        ],
    );

    let depth = succeeds(
        "eval depth after a killed rerun",
        &lamvs(&["eval", "depth", o, "--scene", s]),
    );
    assert!(depth.contains("skipped view 3: other settings"), "{depth}");
    let scored: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(view_dir.join("eval/depth.json")).unwrap())
            .unwrap();
    assert_eq!(scored["views"].as_array().unwrap().len(), 2);
    assert_eq!(scored["skipped"].as_array().unwrap().len(), 2);

    // No marker at all: nothing is usable, and the reason is named.
    std::fs::remove_dir_all(view_dir.join("done")).unwrap();
    refused(
        "fuse without markers",
        &fuse("dypcd"),
        &[
            "no reference view is usable",
            "view 0: no completion marker",
        ],
    );
    refused(
        "eval depth without markers",
        &lamvs(&["eval", "depth", o, "--scene", s]),
        &["no view is usable", "no completion marker"],
    );
    // Markers without their manifest: a damaged lamvs output, refused.
    std::fs::create_dir(view_dir.join("done")).unwrap();
    std::fs::remove_file(view_dir.join("infer.json")).unwrap();
    refused(
        "fuse with done/ but no infer.json",
        &fuse("dypcd"),
        &["scan1", "no infer.json"],
    );
    // Neither manifest nor markers: depth maps of another tool, read as they are.
    std::fs::remove_dir(view_dir.join("done")).unwrap();
    let foreign = succeeds("fuse of another tool's depth maps", &fuse("dypcd"));
    assert!(!foreign.contains("skipped"), "{foreign}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(view_dir.join("fuse.json")).unwrap())
            .unwrap();
    assert_eq!(report["views"].as_array().unwrap().len(), 4);
    assert!(report["settings_key"].is_null(), "{report}");
}

#[test]
fn eval_depth_refuses_estimates_it_cannot_score() {
    let tmp = TempDir::new("one-run-estimates");
    let (scene, out) = scene(tmp.path());
    let (o, s) = (out.to_str().unwrap(), scene.to_str().unwrap());
    let view_dir = out.join("scan1");
    // Another tool's depth maps (no manifest, no markers): read as they are.
    std::fs::remove_file(view_dir.join("infer.json")).unwrap();
    std::fs::remove_dir_all(view_dir.join("done")).unwrap();
    succeeds("eval depth", &lamvs(&["eval", "depth", o, "--scene", s]));
    let est = view_dir.join("depth_est/00000001.pfm");
    let good = mvs::io::pfm::read_pfm(&est).unwrap();
    let write = |h: usize, w: usize, at: usize, v: f32| {
        let mut data = vec![3.0f32; h * w];
        data[at] = v;
        mvs::io::pfm::write_pfm(&est, &tensor::Tensor::from_vec(&[h, w], data).unwrap()).unwrap();
    };
    for (v, shown) in [(f32::NAN, "NaN"), (f32::INFINITY, "inf"), (-2.0, "-2")] {
        write(32, 40, 2 * 40 + 5, v);
        refused(
            shown,
            &lamvs(&["eval", "depth", o, "--scene", s]),
            &[
                "00000001.pfm",
                &format!("pixel (row 2, column 5) holds {shown}; expected finite depths >= 0"),
            ],
        );
    }
    write(32, 80, 0, 3.0);
    refused(
        "another aspect ratio",
        &lamvs(&["eval", "depth", o, "--scene", s]),
        &[
            "00000001.pfm",
            "a 32 x 80 estimate cannot be scored against the 32 x 40 GT",
        ],
    );
    mvs::io::pfm::write_pfm(&est, &good).unwrap();
    succeeds(
        "eval depth again",
        &lamvs(&["eval", "depth", o, "--scene", s]),
    );
}

#[test]
fn one_run_at_a_time_writes_an_output_folder() {
    let tmp = TempDir::new("one-run-lock");
    let (scene, out) = scene(tmp.path());
    let (o, s) = (out.to_str().unwrap(), scene.to_str().unwrap());
    let fuse = || lamvs(&["fuse", o, "--scene", s, "--method", "dypcd", "--quiet"]);

    // This process holds OUT: fuse and eval depth fail at once, naming it.
    let held = lock_output("--out", &out, "the test", LockMode::Exclusive).unwrap();
    let pid = std::process::id().to_string();
    let t0 = Instant::now();
    refused("fuse while held", &fuse(), &[o, "in use by PID", &pid]);
    refused(
        "eval depth while held",
        &lamvs(&["eval", "depth", o, "--scene", s]),
        &["in use by PID", &pid],
    );
    assert!(!out.join("scan1/fuse.json").exists());
    assert!(t0.elapsed().as_secs() < 10, "a held lock must fail fast");
    drop(held);
    succeeds("fuse once released", &fuse());

    // A holder killed with SIGKILL leaves no lock behind (flock(2) dies with it).
    // One process holds it (the shell locks fd 9, then becomes `sleep`).
    let mut child = Command::new("sh")
        .arg("-c")
        .arg("exec 9>>\"$1\"; flock 9; exec sleep 30")
        .arg("sh")
        .arg(out.join(LOCK_FILE))
        .spawn()
        .unwrap();
    let deadline = Instant::now();
    while lock_output("--out", &out, "probe", LockMode::Exclusive).is_ok() {
        assert!(
            deadline.elapsed().as_secs() < 10,
            "flock never took the lock"
        );
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    refused("fuse while a child holds OUT", &fuse(), &["in use by"]);
    child.kill().unwrap();
    child.wait().unwrap();
    succeeds("fuse after the holder was killed", &fuse());
}

/// A camera looking down +z from the origin, `K` for a `h × w` picture.
fn write_camera(path: &Path, h: usize, w: usize) {
    use nalgebra::{Matrix3, Matrix4};
    let cam = mvs::io::cam::CamFile {
        extrinsic: Matrix4::identity(),
        intrinsic: Matrix3::new(
            w as f64,
            0.0,
            w as f64 / 2.0,
            0.0,
            w as f64,
            h as f64 / 2.0,
            0.0,
            0.0,
            1.0,
        ),
        depth: None,
    };
    mvs::io::cam::write_cam(path, &cam).unwrap();
}

#[test]
fn huge_splats_paint_the_picture_fast_and_grids_and_threads_are_bounded() {
    let tmp = TempDir::new("one-run-bounds");
    let dir = tmp.path();
    // 30k points in front of the camera.
    let n = 30_000;
    let cloud = mvs::io::ply::PointCloud {
        points: (0..n)
            .map(|i| {
                let t = i as f32 / n as f32;
                [0.4 * (t * 40.0).sin(), 0.3 * (t * 31.0).cos(), 2.0 + t]
            })
            .collect(),
        colors: (0..n).map(|i| [(i % 251) as u8, 100, 200]).collect(),
    };
    let ply = dir.join("cloud.ply");
    mvs::io::ply::write_ply(&ply, &cloud, mvs::io::ply::PlyFormat::BinaryLittleEndian).unwrap();
    let cam = dir.join("cam.txt");
    write_camera(&cam, 120, 160);
    let (p, c) = (ply.to_str().unwrap(), cam.to_str().unwrap());
    let png = dir.join("splat.png");
    // Before: 30k points x 6001^2 pixels each (minutes); usize::MAX wrapped to -1
    // and painted nothing while reporting 30000 points in view.
    for splat in ["3000", "100000", &usize::MAX.to_string()] {
        let t0 = Instant::now();
        let args = [
            "render", p, "--cam", c, "--size", "120x160", "--splat", splat, "--out",
        ];
        let stdout = succeeds(
            "render a huge splat",
            &lamvs(&[&args[..], &[png.to_str().unwrap()]].concat()),
        );
        assert!(
            t0.elapsed().as_secs() < 10,
            "splat {splat} took {:?}",
            t0.elapsed()
        );
        assert!(
            stdout.contains("30000 of 30000 points in view, 19200 pixels painted")
                && stdout.contains("clamped to the picture diagonal 200"),
            "{stdout}"
        );
    }
    let (h, w, rgb) = mvs::io::image::read_rgb8(&png).unwrap();
    assert_eq!((h, w), (120, 160));
    assert!(rgb.chunks(3).all(|px| px[2] == 200), "every pixel painted");

    // A picture larger than the memory this process may use is planned and
    // refused before it is allocated (16000^2 pixels: about 5.4 GB).
    refused(
        "render --size 16000x16000",
        &lamvs_env(
            &["render", p, "--cam", c, "--size", "16000x16000"],
            &[("LAMVS_MEMORY_LIMIT_MIB", "1024")],
        ),
        &["--size: rendering 16000 x 16000 needs about 5371 MiB, more than the 1024 MiB"],
    );

    // Grid cells that cannot resolve the cloud are refused, naming the flag.
    for (flag, value) in [("--downsample", "1e-300"), ("--threshold", "1e-300")] {
        refused(
            flag,
            &lamvs(&["eval", "cloud", p, "--gt", p, flag, value]),
            &[&flag[2..], "2^40 cells per axis"],
        );
    }
    // Thread counts: --threads and RAYON_NUM_THREADS, 1..=256.
    let run = dir.join("run");
    let r = run.to_str().unwrap();
    for t in ["0", "100000"] {
        refused(
            "--threads",
            &lamvs(&["train", "--layout", "synth", "--out", r, "--threads", t]),
            &["threads: need 1..=256 compute threads"],
        );
    }
    assert!(!run.exists(), "refused before the run folder is created");
    refused(
        "RAYON_NUM_THREADS",
        &lamvs_env(
            &["render", p, "--cam", c, "--size", "12x16"],
            &[("RAYON_NUM_THREADS", "100000")],
        ),
        &["RAYON_NUM_THREADS: need 1..=256"],
    );
}
