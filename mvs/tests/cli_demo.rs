//! `lamvs demo` end to end on a tiny run: it must write the scene, the
//! pictures and loadable weights, and refuse bad arguments with a message.

use std::path::PathBuf;
use std::process::Command;

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("lamvs_cli_demo_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

#[test]
fn a_short_demo_writes_scene_pictures_and_weights() {
    let out = scratch("short");
    let run = Command::new(env!("CARGO_BIN_EXE_lamvs"))
        .args([
            "demo",
            "--quiet",
            "--steps",
            "2",
            "--eval-views",
            "1",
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
    for step in [
        "1. scene",
        "2. LAMVSNet: 926312",
        "3. untrained",
        "4. trained 2 steps",
        "5. trained",
    ] {
        assert!(stdout.contains(step), "missing `{step}` in:\n{stdout}");
    }
    assert!(out.join("scene/test/scan1/pair.txt").is_file());
    for file in [
        "00000011_panel.png",
        "00000011.pfm",
        "00000011_depth.png",
        "00000011_error.png",
    ] {
        assert!(out.join("depth").join(file).is_file(), "{file} not written");
    }
    let depth = mvs::io::pfm::read_pfm(&out.join("depth/00000011.pfm")).unwrap();
    assert_eq!(depth.shape(), &[64, 96]);
    assert!(depth.all_finite());
    // The weights carry the official names and load strictly.
    mvs::model::LamvsNet::<f32>::from_safetensors(
        out.join("model.safetensors"),
        mvs::model::LamvsConfig::default(),
    )
    .unwrap();
    std::fs::remove_dir_all(&out).unwrap();
}

#[test]
fn bad_demo_arguments_are_named() {
    let out = scratch("bad");
    let run = Command::new(env!("CARGO_BIN_EXE_lamvs"))
        .args(["demo", "--quiet", "--eval-views", "0", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(!run.status.success());
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(stderr.contains("eval_views"), "{stderr}");
    let run = Command::new(env!("CARGO_BIN_EXE_lamvs"))
        .args(["demo", "--size", "64by96"])
        .output()
        .unwrap();
    assert!(!run.status.success());
    assert!(String::from_utf8_lossy(&run.stderr).contains("expected HxW"));
}
