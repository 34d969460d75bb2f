//! `lamvs demo` end to end at a tiny size: it must write the model, the
//! pictures and the summary, its summary numbers must be the ones the eval
//! library computes from the files it wrote, and bad arguments are refused
//! with a message naming them.

use std::path::{Path, PathBuf};
use std::process::Command;

use mvs::eval::depth_scene::depth_scene;
use serde_json::Value;

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("lamvs_cli_demo_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn finite(v: &Value, what: &str) -> f64 {
    let x = v
        .as_f64()
        .unwrap_or_else(|| panic!("{what} is not a number: {v}"));
    assert!(x.is_finite(), "{what} = {x}");
    x
}

#[test]
fn a_small_demo_writes_pictures_and_a_summary_from_its_own_outputs() {
    let out = scratch("small");
    let run = Command::new(env!("CARGO_BIN_EXE_lamvs"))
        .args([
            "demo",
            "--quiet",
            "--size",
            "64x96",
            "--views",
            "6",
            "--temple-size",
            "96x128",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    for line in [
        "(embedded)",
        "1. synthetic scene, seed 7",
        "2. synthetic",
        "3. temple",
        "| synthetic | 6 | 64x96 |",
        "| temple | 16 | 96x128 |",
    ] {
        assert!(stdout.contains(line), "missing `{line}` in:\n{stdout}");
    }
    for file in [
        "model.safetensors",
        "synthetic_panel.png",
        "synthetic_render.png",
        "temple_panel.png",
        "temple_render.png",
        "summary.md",
        "summary.json",
        "infer/scan1/depth_est/00000000.pfm",
        "infer/middlebury_temple/depth_est/00000015.pfm",
        "scene/test/scan1/gt_points.ply",
    ] {
        assert!(out.join(file).is_file(), "{file} not written");
    }
    // The model written is the embedded one and loads strictly.
    assert_eq!(
        std::fs::read(out.join("model.safetensors")).unwrap(),
        mvs::cli::demo::SHIPPED_MODEL
    );
    // Panel: 5 pictures of 64 x 96 with 4-pixel gaps.
    let (h, w, _) = mvs::io::image::read_rgb8(&out.join("synthetic_panel.png")).unwrap();
    assert_eq!((h, w), (64, 5 * 96 + 4 * 4));
    let (h, w, _) = mvs::io::image::read_rgb8(&out.join("temple_render.png")).unwrap();
    assert_eq!((h, w), (96, 2 * 128 + 4));

    let summary: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    let scenes = summary["scenes"].as_array().unwrap();
    assert_eq!(scenes.len(), 2);
    let synth = &scenes[0];
    assert_eq!(synth["views"], 6);
    // The depth scores are those of the eval library on the demo's files.
    let scene_dir = out.join("scene/test/scan1");
    let mvs::eval::depth_scene::DepthSceneEval { views, mean, .. } = depth_scene(
        &out.join("infer"),
        &scene_dir,
        &scene_dir.join("depth_gt"),
        192,
        1.06,
    )
    .unwrap();
    assert_eq!(views.len(), 6);
    let d = &synth["depth"];
    // (JSON keeps ~17 digits; equal up to parsing.)
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-12 * b.abs().max(1.0);
    assert!(close(
        finite(&d["units"]["abs_error"], "abs"),
        mean.units.abs_error
    ));
    assert!(close(
        finite(&d["intervals"]["thres2"], ">2"),
        mean.intervals.thres2
    ));
    assert!(finite(&d["interval"], "interval") > 2.6);
    let points = synth["points"].as_u64().unwrap();
    let ply = mvs::io::ply::read_ply(Path::new(synth["ply"].as_str().unwrap())).unwrap();
    assert_eq!(ply.points.len() as u64, points);
    if points > 0 {
        let c = &synth["cloud"];
        assert!(finite(&c["accuracy"]["mean"], "accuracy") >= 0.0);
        assert!(finite(&c["completeness"]["mean"], "completeness") >= 0.0);
    } else {
        assert!(synth["cloud"].is_null());
    }
    let temple = &scenes[1];
    assert_eq!(temple["views"], 16);
    assert!(temple["depth"].is_null());
    if temple["points"].as_u64().unwrap() > 0 {
        let p = finite(&temple["silhouette"]["precision"], "precision");
        let c = finite(&temple["silhouette"]["completeness"], "completeness");
        assert!((0.0..=1.0).contains(&p) && (0.0..=1.0).contains(&c));
    }
    let md = std::fs::read_to_string(out.join("summary.md")).unwrap();
    assert!(stdout.contains(&md));
    std::fs::remove_dir_all(&out).unwrap();
}

#[test]
fn bad_demo_arguments_are_named() {
    let out = scratch("bad");
    let run = |args: &[&str]| {
        let r = Command::new(env!("CARGO_BIN_EXE_lamvs"))
            .arg("demo")
            .args(args)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        assert!(!r.status.success(), "{args:?} should fail");
        String::from_utf8_lossy(&r.stderr).into_owned()
    };
    assert!(run(&["--seed", "1003"]).contains("training and validation scenes"));
    assert!(run(&["--size", "64by96"]).contains("expected HxW"));
    assert!(run(&["--size", "60x96"]).contains("multiples of 32"));
    assert!(run(&["--temple", "/nonexistent/temple"]).contains("--no-temple"));
    assert!(!out.exists(), "a refused run wrote {}", out.display());
}
