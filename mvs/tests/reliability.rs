//! Issue 24's reliability rules, end to end on a tiny synthetic scene:
//! paths that are not UTF-8 reach every JSON report without a panic; no
//! command writes over its own input; `lamvs train` does not take over a
//! folder holding another run, and refuses bad settings before it creates
//! its run folder.

use crate::common;

use common::TempDir;
use std::ffi::OsStr;
use std::os::unix::ffi::OsStrExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn lamvs<S: AsRef<OsStr>>(args: &[S]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_lamvs"))
        .args(args)
        .env("LAMVS_MEMORY_LIMIT_MIB", "16384")
        .output()
        .unwrap()
}

fn stderr(run: &Output) -> String {
    String::from_utf8_lossy(&run.stderr).into_owned()
}

/// Exit 0 or 1 (success or a reported error), never a panic (101).
fn no_panic(what: &str, run: &Output) {
    let e = stderr(run);
    assert!(
        matches!(run.status.code(), Some(0 | 1)) && !e.contains("panicked at"),
        "{what}: status {:?}\n{e}",
        run.status
    );
}

fn succeeds(what: &str, run: &Output) {
    no_panic(what, run);
    assert!(run.status.success(), "{what}: {}", stderr(run));
}

/// Refused with exit 1 and a message holding every needle.
fn refused(what: &str, run: &Output, needles: &[&str]) {
    no_panic(what, run);
    let e = stderr(run);
    assert!(!run.status.success(), "{what}: must be refused");
    for n in needles {
        assert!(e.contains(n), "{what}: `{n}` not in: {e}");
    }
}

fn valid_json(path: &Path) -> serde_json::Value {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_slice(&bytes).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// A 6-view 32x48 test-layout scene `root/test/scan1`, its GT written as an
/// inference output under `root/out/scan1`, and silhouettes (the GT masks)
/// in `root/masks`. Returns (scene, out, masks).
fn tiny_scene(root: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let scene = common::test_layout_scene(root, 1, 6, (32, 48), 100, Some(15.0));
    let out = root.join("out");
    common::gt_as_inference(&scene, &out.join("scan1"));
    let masks = root.join("masks");
    std::fs::create_dir_all(&masks).unwrap();
    for v in 0..6 {
        std::fs::copy(
            scene.join(format!("depth_gt/{v:08}_mask.png")),
            masks.join(format!("{v:08}.png")),
        )
        .unwrap();
    }
    (scene, out, masks)
}

/// The shipped weights as a file.
fn model_file(dir: &Path) -> PathBuf {
    let path = dir.join("model.safetensors");
    std::fs::write(&path, mvs::infer::shipped::SHIPPED_MODEL).unwrap();
    path
}

#[test]
fn paths_that_are_not_utf8_reach_every_report_without_a_panic() {
    let tmp = TempDir::new("rel-utf8");
    let root = tmp.path().join(OsStr::from_bytes(b"bad\xff dir"));
    let (scene, out, masks) = tiny_scene(&root);
    let ply = out.join("mvsnet001_l3.ply");
    let gt = scene.join("gt_points.ply");

    let run = lamvs(&[
        OsStr::new("fuse"),
        out.as_os_str(),
        OsStr::new("--scene"),
        scene.as_os_str(),
        OsStr::new("--quiet"),
    ]);
    succeeds("fuse", &run);
    let fuse = valid_json(&out.join("scan1/fuse.json"));
    assert!(
        fuse["ply"].as_str().unwrap().contains("bad\u{fffd} dir"),
        "{fuse}"
    );

    succeeds(
        "eval depth",
        &lamvs(&[
            OsStr::new("eval"),
            OsStr::new("depth"),
            out.as_os_str(),
            OsStr::new("--scene"),
            scene.as_os_str(),
        ]),
    );
    valid_json(&out.join("scan1/eval/depth.json"));

    succeeds(
        "eval cloud",
        &lamvs(&[
            OsStr::new("eval"),
            OsStr::new("cloud"),
            ply.as_os_str(),
            OsStr::new("--gt"),
            gt.as_os_str(),
        ]),
    );
    valid_json(&ply.with_extension("eval.json"));

    succeeds(
        "eval silhouette",
        &lamvs(&[
            OsStr::new("eval"),
            OsStr::new("silhouette"),
            ply.as_os_str(),
            OsStr::new("--scene"),
            scene.as_os_str(),
            OsStr::new("--masks"),
            masks.as_os_str(),
        ]),
    );
    valid_json(&ply.with_extension("silhouette.json"));

    let sim3 = root.join("sim3.txt");
    succeeds(
        "eval cams",
        &lamvs(&[
            OsStr::new("eval"),
            OsStr::new("cams"),
            scene.as_os_str(),
            OsStr::new("--gt"),
            scene.as_os_str(),
            OsStr::new("--sim3-out"),
            sim3.as_os_str(),
        ]),
    );
    valid_json(&scene.join("cams_eval.json"));

    // The similarity file goes back into eval cloud (its path in the JSON too).
    succeeds(
        "eval cloud --sim3",
        &lamvs(&[
            OsStr::new("eval"),
            OsStr::new("cloud"),
            ply.as_os_str(),
            OsStr::new("--gt"),
            gt.as_os_str(),
            OsStr::new("--sim3"),
            sim3.as_os_str(),
        ]),
    );
    valid_json(&ply.with_extension("eval.json"));

    // One view through the network: infer.json and the completion marker.
    let model = model_file(&root);
    let infer_out = root.join("infer");
    succeeds(
        "infer",
        &lamvs(&[
            OsStr::new("infer"),
            scene.as_os_str(),
            OsStr::new("--model"),
            model.as_os_str(),
            OsStr::new("--out"),
            infer_out.as_os_str(),
            OsStr::new("--ref-ids"),
            OsStr::new("0"),
            OsStr::new("--no-pictures"),
            OsStr::new("--quiet"),
        ]),
    );
    valid_json(&infer_out.join("scan1/infer.json"));
    valid_json(&infer_out.join("scan1/done/00000000.json"));
}

#[test]
fn no_command_writes_over_its_own_input() {
    let tmp = TempDir::new("rel-apart");
    let (scene, out, _) = tiny_scene(tmp.path());
    let ply = scene.join("gt_points.ply");
    let ply_bytes = std::fs::read(&ply).unwrap();
    let cam = scene.join("cams/00000000_cam.txt");
    let cam_bytes = std::fs::read(&cam).unwrap();
    let model = model_file(tmp.path());
    let s = scene.to_str().unwrap();

    // infer --out at the scene's parent would rewrite the scene's own cams/.
    let parent = scene.parent().unwrap();
    let run = lamvs(&[
        "infer",
        s,
        "--model",
        model.to_str().unwrap(),
        "--out",
        parent.to_str().unwrap(),
        "--quiet",
    ]);
    refused(
        "infer --out PARENT",
        &run,
        &[
            "--out",
            &format!("{s}/cams"),
            "(SCENE)",
            "write over its own input",
        ],
    );
    assert!(!scene.join("infer.json").exists() && !scene.join("depth_est").exists());

    // eval cloud --json onto the input PLY (spelled differently).
    let other = format!("{}/../scan1/gt_points.ply", s);
    let run = lamvs(&[
        "eval",
        "cloud",
        ply.to_str().unwrap(),
        "--gt",
        ply.to_str().unwrap(),
        "--json",
        &other,
    ]);
    refused(
        "eval cloud --json PLY",
        &run,
        &["--json", &other, "(PLY)", "resolve"],
    );

    // render --out onto the cloud; export and import torch onto their input.
    let run = lamvs(&[
        "render",
        ply.to_str().unwrap(),
        "--cam",
        cam.to_str().unwrap(),
        "--out",
        ply.to_str().unwrap(),
    ]);
    refused("render --out PLY", &run, &["--out", "(PLY)"]);
    let m = model.to_str().unwrap();
    refused(
        "export --out CKPT",
        &lamvs(&["export", m, "--out", m]),
        &["--out", "(CHECKPOINT)"],
    );
    refused(
        "import torch --out CKPT",
        &lamvs(&["import", "torch", m, "--out", m]),
        &["(CKPT)"],
    );

    // eval cams / depth: a report inside an input folder or onto an input file.
    let run = lamvs(&[
        "eval",
        "cams",
        s,
        "--gt",
        s,
        "--json",
        &format!("{s}/cams/eval.json"),
    ]);
    refused(
        "eval cams --json SCENE/cams/",
        &run,
        &["--json", "lies inside", "(SCENE)"],
    );
    let run = lamvs(&[
        "eval",
        "depth",
        out.to_str().unwrap(),
        "--scene",
        s,
        "--json",
        &format!("{s}/pair.txt"),
    ]);
    refused(
        "eval depth --json SCENE/pair.txt",
        &run,
        &["--json", "(--scene)"],
    );

    // fuse writing a mask folder that holds an input (--scene inside the
    // infer folder's mask/) is refused; the designed `fuse OUT` is not.
    let run = lamvs(&[
        "fuse",
        out.to_str().unwrap(),
        "--scene",
        s,
        "--pair",
        &format!("{}/scan1/mask/pair.txt", out.display()),
    ]);
    refused(
        "fuse --pair OUT/scan1/mask/",
        &run,
        &["holds the input", "(--pair)"],
    );

    assert_eq!(std::fs::read(&ply).unwrap(), ply_bytes);
    assert_eq!(std::fs::read(&cam).unwrap(), cam_bytes);
}

/// `lamvs train` on the synthetic corpus at its smallest: 1 scene of 3
/// cameras at `size` (32x64), N = 3, D = 16/8/8, one step, no validation.
fn tiny_train(out: &Path, size: &str, more: &[&str]) -> Output {
    let mut args = vec![
        "train",
        "--layout",
        "synth",
        "--synth-scenes",
        "1",
        "--synth-cameras",
        "3",
        "--synth-size",
        size,
        "--views",
        "3",
        "--ndepths",
        "16,8,8",
        "--num-depth",
        "32",
        "--batch-size",
        "1",
        "--max-steps",
        "1",
        "--no-val",
        "--threads",
        "1",
        "--quiet",
        "--out",
    ];
    let out = out.to_str().unwrap();
    args.push(out);
    args.extend_from_slice(more);
    lamvs(&args)
}

#[test]
fn train_refuses_another_runs_folder_and_bad_settings_before_writing() {
    let tmp = TempDir::new("rel-train");
    let out = tmp.path().join("run");

    // Bad settings: refused before the run folder exists.
    refused(
        "train --synth-size 40x40",
        &tiny_train(&out, "40x40", &[]),
        &["synth_size", "multiples of 32"],
    );
    assert!(!out.exists(), "the run folder was created before refusing");

    succeeds("train", &tiny_train(&out, "32x64", &[]));
    let settings = std::fs::read(out.join("settings.json")).unwrap();
    std::fs::write(out.join("notes.txt"), b"mine").unwrap();
    std::fs::write(out.join("checkpoints/step-000099.ckpt"), b"old").unwrap();

    // A second run into the folder: refused, nothing changed.
    let run = tiny_train(&out, "32x64", &["--seed", "5"]);
    refused(
        "train again",
        &run,
        &["already holds a run", "--resume", "--fork", "--force"],
    );
    assert_eq!(std::fs::read(out.join("settings.json")).unwrap(), settings);
    // --force with a bad setting still deletes nothing.
    refused(
        "train --force, bad size",
        &tiny_train(&out, "40x40", &["--force"]),
        &["synth_size"],
    );
    assert!(out.join("checkpoints/step-000099.ckpt").is_file());

    // --force clears the old run's files (only those) and starts afresh.
    succeeds(
        "train --force",
        &tiny_train(&out, "32x64", &["--force", "--seed", "5"]),
    );
    assert!(!out.join("checkpoints/step-000099.ckpt").exists());
    assert!(out.join("checkpoints/last.ckpt").is_file());
    assert_eq!(std::fs::read(out.join("notes.txt")).unwrap(), b"mine");
    assert_ne!(std::fs::read(out.join("settings.json")).unwrap(), settings);
    let resume = out.join("checkpoints/last.ckpt");
    // (clap refuses the pair: exit 2, a usage error.)
    let run = tiny_train(
        &out,
        "32x64",
        &["--force", "--resume", resume.to_str().unwrap()],
    );
    assert!(
        !run.status.success() && stderr(&run).contains("--force"),
        "{}",
        stderr(&run)
    );
}
