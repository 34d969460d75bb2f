//! `lamvs fuse`, `lamvs eval depth|cloud|silhouette` and `lamvs render` end
//! to end on a tiny synthetic scene whose "prediction" is its exact GT: every
//! command must succeed, write its files and print its table; bad arguments
//! and a missing scene are errors with a message.

use crate::common;

use common::TempDir;
use serde_json::Value;
use std::path::Path;
use std::process::Command;

fn lamvs(args: &[&str]) -> (bool, String, String) {
    let run = Command::new(env!("CARGO_BIN_EXE_lamvs"))
        .args(args)
        .output()
        .unwrap();
    (
        run.status.success(),
        String::from_utf8_lossy(&run.stdout).into_owned(),
        String::from_utf8_lossy(&run.stderr).into_owned(),
    )
}

fn json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn fuse_eval_and_render_on_an_exact_scene() {
    let tmp = TempDir::new("cli-fuse");
    let scene = common::test_layout_scene(tmp.path(), 1, 6, (32, 48), 100, Some(15.0));
    let out = tmp.path().join("out");
    common::gt_as_inference(&scene, &out.join("scan1"));
    let (s, o) = (scene.to_str().unwrap(), out.to_str().unwrap());

    let (ok, stdout, stderr) = lamvs(&["fuse", o, "--scene", s, "--quiet"]);
    assert!(ok, "{stdout}\n{stderr}");
    assert!(
        stdout.contains("s = 1 for all 6 views: 0.25 0.5"),
        "{stdout}"
    );
    let ply = out.join("mvsnet001_l3.ply");
    assert!(ply.is_file() && out.join("scan1/mask/00000000_final.png").is_file());
    assert!(out.join("scan1/render/00000000.png").is_file());
    let summary = json(&out.join("scan1/fuse.json"));
    assert!(summary["points"].as_u64().unwrap() > 1000);

    let (ok, stdout, stderr) = lamvs(&["eval", "depth", o, "--scene", s]);
    assert!(ok, "{stdout}\n{stderr}");
    let depth = json(&out.join("scan1/eval/depth.json"));
    assert_eq!(
        depth["scene_mean"]["units"]["abs_error"].as_f64(),
        Some(0.0)
    );
    assert!(out.join("scan1/eval/00000003_error.png").is_file());

    let gt = scene.join("gt_points.ply");
    let (ok, stdout, stderr) = lamvs(&[
        "eval",
        "cloud",
        ply.to_str().unwrap(),
        "--gt",
        gt.to_str().unwrap(),
    ]);
    assert!(ok, "{stdout}\n{stderr}");
    assert!(
        stdout.contains("accuracy") && stdout.contains("F-score"),
        "{stdout}"
    );
    let cloud = json(&ply.with_extension("eval.json"));
    assert!(cloud["accuracy"]["mean"].as_f64().unwrap() < 0.65);

    // Silhouettes = the GT validity masks: the exact cloud lies inside them.
    let masks = tmp.path().join("masks");
    std::fs::create_dir_all(&masks).unwrap();
    for v in 0..6 {
        std::fs::copy(
            scene.join(format!("depth_gt/{v:08}_mask.png")),
            masks.join(format!("{v:08}.png")),
        )
        .unwrap();
    }
    let (ok, stdout, stderr) = lamvs(&[
        "eval",
        "silhouette",
        ply.to_str().unwrap(),
        "--scene",
        s,
        "--masks",
        masks.to_str().unwrap(),
    ]);
    assert!(ok, "{stdout}\n{stderr}");
    let sil = json(&ply.with_extension("silhouette.json"));
    assert!(sil["views"]
        .as_array()
        .unwrap()
        .iter()
        .all(|v| v["inside"].as_f64().unwrap() > 0.5));

    let png = tmp.path().join("view2.png");
    let cam = scene.join("cams/00000002_cam.txt");
    let (ok, stdout, stderr) = lamvs(&[
        "render",
        ply.to_str().unwrap(),
        "--cam",
        cam.to_str().unwrap(),
        "--out",
        png.to_str().unwrap(),
    ]);
    assert!(ok, "{stdout}\n{stderr}");
    assert!(stdout.contains("32x48") && png.is_file(), "{stdout}");

    // Bad arguments and inputs: a message and a failing status, no panic.
    let (ok, _, stderr) = lamvs(&["fuse", o, "--scene", s, "--conf", "0.1", "x", "0.5"]);
    assert!(!ok && stderr.contains("--conf"), "{stderr}");
    let (ok, _, stderr) = lamvs(&["fuse", o, "--scene", "/nonexistent/scan9"]);
    assert!(
        !ok && stderr.contains("pair.txt") && !stderr.contains("panicked"),
        "{stderr}"
    );
    let (ok, _, stderr) = lamvs(&[
        "render",
        ply.to_str().unwrap(),
        "--cam",
        "/nonexistent_cam.txt",
    ]);
    assert!(!ok && stderr.contains("nonexistent_cam.txt"), "{stderr}");
}
