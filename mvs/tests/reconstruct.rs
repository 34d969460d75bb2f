//! `lamvs reconstruct`: photographs to a cloud with COLMAP for the cameras.
//!
//! * With the real COLMAP (ignored by default while issue 29 is blocked, see
//!   the test; skipped with a message where COLMAP is not on `PATH`): the temple's 16 photographs alone, no cameras given;
//!   the cloud, moved into the GT frame by `lamvs eval cams --fit rays
//!   --sim3-out`, scores like the run through the GT cameras on the same views
//!   at the same size and settings.
//! * With a fake `colmap` (a shell script in a temp dir that plays COLMAP's
//!   subcommands and writes a prepared sparse model made from
//!   tests/fixtures/colmap_temple): resuming after a failure and after a kill,
//!   a changed setting redoing exactly the steps after it, photographs COLMAP
//!   does not register named and left out, too few photographs, and hostile
//!   inputs. These run everywhere.

use crate::common;

use common::{png_claiming, TempDir};
use mvs::io::cam::{read_cam, write_cam, DepthLine};
use mvs::io::pair::{read_pair, write_pair, PairEntry, PairFile};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures")
}

fn temple() -> PathBuf {
    fixtures().join("middlebury_temple")
}

fn lamvs() -> Command {
    Command::new(env!("CARGO_BIN_EXE_lamvs"))
}

fn text(out: &Output) -> (String, String) {
    (
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn ok(out: &Output) -> String {
    let (stdout, stderr) = text(out);
    assert!(out.status.success(), "failed:\n{stdout}\n{stderr}");
    stdout
}

/// Fails with stderr naming every needle; never a panic.
fn fails_with(out: &Output, needles: &[&str]) -> String {
    let (stdout, stderr) = text(out);
    assert!(!out.status.success(), "expected a failure:\n{stdout}");
    assert!(!stderr.contains("panicked"), "panic: {stderr}");
    for n in needles {
        assert!(stderr.contains(n), "`{n}` not in: {stderr}");
    }
    stderr
}

/// The 16 temple photographs (or those of `keep`) copied into `dir`.
fn photos(dir: &Path, keep: Option<&[usize]>) -> PathBuf {
    let out = dir.join("photos");
    std::fs::create_dir_all(&out).unwrap();
    for i in 0..16 {
        if keep.is_some_and(|k| !k.contains(&i)) {
            continue;
        }
        let name = format!("{i:08}.png");
        std::fs::copy(temple().join("images").join(&name), out.join(&name)).unwrap();
    }
    out
}

fn json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

// ---------------------------------------------------------------- fake COLMAP

/// A `colmap` that answers `-h` like COLMAP 3.8 and, per subcommand, does
/// what the real one leaves behind: a database file, the prepared model
/// `$FAKE_COLMAP_MODEL` copied to `OUTPUT/0`, a converted copy. It appends
/// each subcommand to `$FAKE_COLMAP_CALLS`, fails the one named by
/// `$FAKE_COLMAP_FAIL` (after printing a few lines), and in the mapper sleeps
/// `$FAKE_COLMAP_SLEEP` seconds after writing its own PID and the sleep's to
/// `$FAKE_COLMAP_PID`.
const FAKE_COLMAP: &str = r#"#!/bin/sh
sub="$1"
if [ "$sub" = "-h" ] || [ -z "$sub" ]; then
  echo "COLMAP 3.8 -- Structure-from-Motion and Multi-View Stereo (fake for tests)"
  exit 0
fi
shift
if [ "$1" = "-h" ]; then
  echo "COLMAP 3.8 (fake)"
  echo "  --log_to_stderr arg (=0)"
  case "$sub" in
    feature_extractor) echo "  --database_path arg"; echo "  --image_path arg"; echo "  --image_list_path arg"
      echo "  --ImageReader.camera_model arg (=SIMPLE_RADIAL)"; echo "  --ImageReader.single_camera arg (=0)"
      echo "  --SiftExtraction.use_gpu arg (=1)"; echo "  --SiftExtraction.max_image_size arg (=3200)"
      echo "  --SiftExtraction.max_num_features arg (=8192)" ;;
    exhaustive_matcher) echo "  --database_path arg"; echo "  --SiftMatching.use_gpu arg (=1)" ;;
    mapper) echo "  --database_path arg"; echo "  --image_path arg"; echo "  --output_path arg"
      echo "  --Mapper.abs_pose_min_num_inliers arg (=30)"; echo "  --Mapper.init_min_num_inliers arg (=100)"
      echo "  --Mapper.min_model_size arg (=10)" ;;
    model_converter) echo "  --input_path arg"; echo "  --output_path arg"; echo "  --output_type arg" ;;
  esac
  exit 0
fi
echo "$sub" >> "$FAKE_COLMAP_CALLS"
db=""; list=""; out=""; in=""
while [ $# -gt 0 ]; do
  case "$1" in
    --database_path) db="$2" ;;
    --image_list_path) list="$2" ;;
    --output_path) out="$2" ;;
    --input_path) in="$2" ;;
  esac
  shift 2
done
if [ "$sub" = "$FAKE_COLMAP_FAIL" ]; then
  echo "fake $sub: starting"
  echo "fake $sub: out of luck" >&2
  exit 3
fi
case "$sub" in
  feature_extractor)
    n=$(wc -l < "$list"); i=0
    while read -r name; do i=$((i+1)); echo "Processed file [$i/$n]"; echo "  Name: $name"; done < "$list"
    { echo "fake features"; cat "$list"; } > "$db" ;;
  exhaustive_matcher) echo "Matching block [1/1, 1/1] in 0.1s"; echo "fake matches" >> "$db" ;;
  mapper)
    if [ -n "$FAKE_COLMAP_SLEEP" ]; then
      sleep "$FAKE_COLMAP_SLEEP" &
      echo "$$ $!" > "$FAKE_COLMAP_PID.partial" && mv "$FAKE_COLMAP_PID.partial" "$FAKE_COLMAP_PID"
      wait $!
    fi
    mkdir -p "$out/0" && cp "$FAKE_COLMAP_MODEL"/* "$out/0/"
    echo "Registering image #1 (3)" ;;
  model_converter) cp "$in"/* "$out/" ;;
esac
exit 0
"#;

/// A folder with the fake `colmap` in it.
fn fake_colmap(dir: &Path) -> PathBuf {
    use std::os::unix::fs::PermissionsExt;
    let bin = dir.join("bin");
    std::fs::create_dir_all(&bin).unwrap();
    let path = bin.join("colmap");
    std::fs::write(&path, FAKE_COLMAP).unwrap();
    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o755)).unwrap();
    bin
}

/// The committed COLMAP model of the temple (TEXT) restricted to the
/// images whose names are not in `drop`: their entries go, and so do the
/// track elements that name them (points left with fewer than 2 go too).
fn model_without(dir: &Path, drop: &[&str]) -> PathBuf {
    let src = fixtures().join("colmap_temple/sparse_txt");
    let out = dir.join(format!("model_minus_{}", drop.len()));
    std::fs::create_dir_all(&out).unwrap();
    std::fs::copy(src.join("cameras.txt"), out.join("cameras.txt")).unwrap();
    let images = std::fs::read_to_string(src.join("images.txt")).unwrap();
    let mut kept = String::new();
    let mut dropped_ids = Vec::new();
    let mut lines = images.lines().filter(|l| !l.starts_with('#'));
    while let Some(header) = lines.next() {
        let points = lines.next().unwrap_or("");
        let fields: Vec<&str> = header.split_whitespace().collect();
        if drop.contains(&fields[9]) {
            dropped_ids.push(fields[0].to_string());
        } else {
            kept.push_str(&format!("{header}\n{points}\n"));
        }
    }
    assert_eq!(dropped_ids.len(), drop.len());
    std::fs::write(out.join("images.txt"), kept).unwrap();
    let points = std::fs::read_to_string(src.join("points3D.txt")).unwrap();
    let mut kept = String::new();
    for line in points.lines().filter(|l| !l.starts_with('#')) {
        let f: Vec<&str> = line.split_whitespace().collect();
        let track: Vec<&[&str]> = f[8..]
            .chunks(2)
            .filter(|c| !dropped_ids.iter().any(|d| d == c[0]))
            .collect();
        if track.len() >= 2 {
            let track: Vec<String> = track.iter().map(|c| c.join(" ")).collect();
            kept.push_str(&format!("{} {}\n", f[..8].join(" "), track.join(" ")));
        }
    }
    std::fs::write(out.join("points3D.txt"), kept).unwrap();
    out
}

/// `lamvs reconstruct PHOTOS --out OUT` with the fake COLMAP of `bin` on
/// PATH and its model `model` (callers add [`SMALL`] or their own `--max-size`:
/// without one, inference runs at the full 480x640).
fn fake_run(bin: &Path, model: &Path, calls: &Path, photos: &Path, out: &Path) -> Command {
    let mut cmd = lamvs();
    let path = format!(
        "{}:{}",
        bin.display(),
        std::env::var("PATH").unwrap_or_default()
    );
    cmd.env("PATH", path)
        .env("FAKE_COLMAP_MODEL", model)
        .env("FAKE_COLMAP_CALLS", calls)
        .env_remove("FAKE_COLMAP_FAIL")
        .env_remove("FAKE_COLMAP_SLEEP")
        .env_remove("FAKE_COLMAP_PID")
        .arg("reconstruct")
        .arg(photos)
        .arg("--out")
        .arg(out)
        .args(["--no-pictures", "--quiet"]);
    cmd
}

/// The network input limit that keeps inference quick.
const SMALL: [&str; 2] = ["--max-size", "96x128"];

fn calls(path: &Path) -> Vec<String> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .map(str::to_owned)
        .collect()
}

/// The lines `lamvs reconstruct` prints per step, as (step, ran now).
fn step_lines(stdout: &str) -> Vec<(String, bool)> {
    stdout
        .lines()
        .filter_map(|l| {
            let (step, rest) = l.split_once(' ')?;
            let ran = rest.trim_start().starts_with("done in");
            let skipped = rest
                .trim_start()
                .starts_with("complete from an earlier run");
            (ran || skipped).then(|| (step.to_string(), ran))
        })
        .collect()
}

fn ran(stdout: &str) -> Vec<String> {
    step_lines(stdout)
        .into_iter()
        .filter(|s| s.1)
        .map(|s| s.0)
        .collect()
}

const ALL: [&str; 7] = [
    "features", "matches", "mapper", "import", "infer", "fuse", "render",
];

#[test]
fn fails_then_resumes_and_a_changed_setting_redoes_the_steps_after_it() {
    let tmp = TempDir::new("reconstruct-resume");
    let bin = fake_colmap(tmp.path());
    let model = model_without(tmp.path(), &[]);
    let photos = photos(tmp.path(), None);
    std::fs::write(photos.join("notes.txt"), "shot on a cloudy day").unwrap();
    let out = tmp.path().join("run");
    let log = tmp.path().join("calls.txt");
    let run = |extra: &[&str], fail: Option<&str>| {
        let mut cmd = fake_run(&bin, &model, &log, &photos, &out);
        if let Some(f) = fail {
            cmd.env("FAKE_COLMAP_FAIL", f);
        }
        if !extra.contains(&"--max-size") {
            cmd.args(SMALL);
        }
        cmd.args(extra).output().unwrap()
    };

    // 1. The mapper fails: the error quotes its output and names the log.
    let first = run(&[], Some("mapper"));
    fails_with(
        &first,
        &[
            "colmap mapper: failed",
            "fake mapper: out of luck",
            "colmap.log",
        ],
    );
    assert_eq!(
        calls(&log),
        ["feature_extractor", "exhaustive_matcher", "mapper"]
    );
    assert!(out.join("steps/features.json").is_file());
    assert!(out.join("steps/matches.json").is_file());
    assert!(!out.join("steps/mapper.json").exists());
    assert!(!out.join("colmap/sparse").exists());
    let colmap_log = std::fs::read_to_string(out.join("colmap.log")).unwrap();
    assert!(
        colmap_log.contains("Processed file [16/16]"),
        "{colmap_log}"
    );
    assert!(colmap_log.contains("fake mapper: out of luck"));

    // 2. The rerun goes on from the mapper; the note file is ignored by name.
    let second = ok(&run(&[], None));
    assert_eq!(
        ran(&second),
        ["mapper", "import", "infer", "fuse", "render"],
        "{second}"
    );
    assert!(
        second.contains("ignored notes.txt: not a photograph"),
        "{second}"
    );
    assert_eq!(
        calls(&log)[3..],
        ["mapper", "model_converter"],
        "{:?}",
        calls(&log)
    );
    let report = json(&out.join("report.json"));
    assert_eq!(report["images_found"], 16);
    assert_eq!(report["images_registered"], 16);
    assert_eq!(report["not_registered"].as_array().unwrap().len(), 0);
    assert_eq!(report["ignored_files"][0]["name"], "notes.txt");
    assert_eq!(report["views"], 16);
    // The committed model's mean point error (sfm_report.json: 0.2106 px).
    let e = report["mean_reprojection_error_px"].as_f64().unwrap();
    assert!((e - 0.2106).abs() < 5e-4, "{e}");
    let (lo, hi) = (
        report["depth_range"][0].as_f64().unwrap(),
        report["depth_range"][1].as_f64().unwrap(),
    );
    assert!(lo > 0.0 && hi > lo, "{report}");
    assert_eq!(report["steps"].as_array().unwrap().len(), 7);
    assert!(out.join("render.png").is_file());
    assert!(out.join("infer/scene.ply").is_file());
    assert_eq!(
        report["points_fused"].as_u64().unwrap() as usize,
        mvs::io::ply::read_ply(&out.join("infer/scene.ply"))
            .unwrap()
            .points
            .len()
    );

    // 3. Nothing changed: every step is complete, COLMAP is not called.
    let n_calls = calls(&log).len();
    let depth = out.join("infer/scene/depth_est/00000003.pfm");
    let stamp = std::fs::metadata(&depth).unwrap().modified().unwrap();
    let third = ok(&run(&[], None));
    assert_eq!(ran(&third), Vec::<String>::new(), "{third}");
    assert_eq!(step_lines(&third).len(), 7);
    assert_eq!(calls(&log).len(), n_calls);

    // 4. A fusion setting: fusion and the picture only.
    let fourth = ok(&run(&["--conf", "0.1", "0.15", "0.3"], None));
    assert_eq!(ran(&fourth), ["fuse", "render"], "{fourth}");
    assert_eq!(
        std::fs::metadata(&depth).unwrap().modified().unwrap(),
        stamp
    );

    // 5. The network input size: inference and after; the import stays.
    let fifth = ok(&run(
        &["--conf", "0.1", "0.15", "0.3", "--max-size", "64x96"],
        None,
    ));
    assert_eq!(ran(&fifth), ["infer", "fuse", "render"], "{fifth}");
    let json5 = json(&out.join("report.json"));
    assert_eq!(json5["network_input_sizes"][0], serde_json::json!([64, 64]));

    // 6. A SIFT setting: everything from the features on.
    let sixth = ok(&run(&["--max-features", "4000"], None));
    assert_eq!(ran(&sixth), ALL, "{sixth}");
    assert_eq!(
        calls(&log)[n_calls..],
        [
            "feature_extractor",
            "exhaustive_matcher",
            "mapper",
            "model_converter"
        ]
    );
    let features = json(&out.join("steps/features.json"));
    assert_eq!(features["settings"]["sfm"]["max_features"], 4000);

    // 7. A missing output file: that step again (and the ones after it, whose
    //    input it is), nothing before.
    std::fs::remove_file(out.join("scene/cams/00000005_cam.txt")).unwrap();
    let seventh = ok(&run(&["--max-features", "4000"], None));
    assert_eq!(
        ran(&seventh),
        ["import", "infer", "fuse", "render"],
        "{seventh}"
    );

    // 8. --redo STEP redoes it and after.
    let eighth = ok(&run(&["--max-features", "4000", "--redo", "fuse"], None));
    assert_eq!(ran(&eighth), ["fuse", "render"], "{eighth}");
}

#[test]
fn a_kill_in_the_mapper_or_in_inference_resumes_from_there() {
    let tmp = TempDir::new("reconstruct-kill");
    let bin = fake_colmap(tmp.path());
    let model = model_without(tmp.path(), &[]);
    let photos = photos(tmp.path(), None);
    let out = tmp.path().join("run");
    let log = tmp.path().join("calls.txt");
    let pid_file = tmp.path().join("mapper.pid");

    // Killed while COLMAP's mapper runs (lamvs and the mapper both, as a
    // terminal's Ctrl-C would): the features and matches stay done.
    let mut child = fake_run(&bin, &model, &log, &photos, &out)
        .args(SMALL)
        .env("FAKE_COLMAP_SLEEP", "30")
        .env("FAKE_COLMAP_PID", &pid_file)
        .spawn()
        .unwrap();
    let start = Instant::now();
    while !pid_file.is_file() {
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "the mapper never started"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let pids = std::fs::read_to_string(&pid_file).unwrap();
    assert_eq!(pids.split_whitespace().count(), 2, "{pids}");
    Command::new("kill")
        .arg("-9")
        .args(pids.split_whitespace())
        .status()
        .unwrap();
    assert!(!out.join("steps/mapper.json").exists());
    assert!(out.join("colmap/sparse.partial").is_dir());
    let again = ok(&fake_run(&bin, &model, &log, &photos, &out)
        .args(SMALL)
        .output()
        .unwrap());
    assert_eq!(ran(&again)[0], "mapper", "{again}");
    assert_eq!(
        calls(&log),
        [
            "feature_extractor",
            "exhaustive_matcher",
            "mapper",
            "mapper",
            "model_converter"
        ]
    );
    assert!(!out.join("colmap/sparse.partial").exists());

    // Killed during inference (in a fresh folder, at a size where a view
    // takes a while): the views finished before the kill are kept, the rest
    // are computed.
    let out = tmp.path().join("run2");
    let size = ["--max-size", "224x320"];
    let done = out.join("infer/scene/done");
    let markers = || -> Vec<PathBuf> {
        std::fs::read_dir(&done)
            .map(|d| {
                d.map(|e| e.unwrap().path())
                    .filter(|p| {
                        let n = p.file_name().unwrap().to_string_lossy();
                        n.ends_with(".json") && !n.starts_with('.')
                    })
                    .collect()
            })
            .unwrap_or_default()
    };
    let mut child = fake_run(&bin, &model, &log, &photos, &out)
        .args(size)
        .spawn()
        .unwrap();
    let start = Instant::now();
    while markers().len() < 2 {
        assert!(
            start.elapsed() < Duration::from_secs(300),
            "inference never started"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(!out.join("steps/infer.json").exists(), "killed too late");
    let kept: Vec<(PathBuf, std::time::SystemTime)> = markers()
        .into_iter()
        .map(|p| {
            let t = std::fs::metadata(&p).unwrap().modified().unwrap();
            (p, t)
        })
        .collect();
    assert!(
        kept.len() >= 2 && kept.len() < 16,
        "{} views done",
        kept.len()
    );
    let resumed = ok(&fake_run(&bin, &model, &log, &photos, &out)
        .args(size)
        .output()
        .unwrap());
    assert_eq!(ran(&resumed), ["infer", "fuse", "render"], "{resumed}");
    for (p, t) in &kept {
        assert_eq!(
            std::fs::metadata(p).unwrap().modified().unwrap(),
            *t,
            "{} was recomputed",
            p.display()
        );
    }
    let infer = json(&out.join("steps/infer.json"));
    let inferred = infer["details"]["inferred"].as_u64().unwrap() as usize;
    assert_eq!(inferred, 16 - kept.len());
    assert_eq!(markers().len(), 16);
}

#[test]
fn photographs_colmap_does_not_register_are_named_and_left_out() {
    let tmp = TempDir::new("reconstruct-unregistered");
    let bin = fake_colmap(tmp.path());
    let model = model_without(tmp.path(), &["00000003.png", "00000012.png"]);
    let photos = photos(tmp.path(), None);
    let out = tmp.path().join("run");
    let log = tmp.path().join("calls.txt");
    let stdout = ok(&fake_run(&bin, &model, &log, &photos, &out)
        .args(SMALL)
        .output()
        .unwrap());
    assert!(
        stdout.contains(
            "did not register 2 of 16 photographs (left out): 00000003.png, 00000012.png"
        ),
        "{stdout}"
    );
    assert!(stdout.contains("14 of 16 registered"), "{stdout}");
    let report = json(&out.join("report.json"));
    assert_eq!(report["images_registered"], 14);
    assert_eq!(
        report["not_registered"],
        serde_json::json!(["00000003.png", "00000012.png"])
    );
    assert_eq!(report["views"], 14);
    let names = std::fs::read_to_string(out.join("scene/views.txt")).unwrap();
    assert!(!names.contains("00000003.png") && names.contains("00000004.png"));
}

#[test]
fn too_few_photographs_fail_with_a_message_that_says_so() {
    let tmp = TempDir::new("reconstruct-few");
    let bin = fake_colmap(tmp.path());
    let log = tmp.path().join("calls.txt");

    // Three photographs: refused before COLMAP runs.
    let few = photos(&tmp.path().join("few"), Some(&[0, 1, 2]));
    let model = model_without(tmp.path(), &[]);
    let out = fake_run(&bin, &model, &log, &few, &tmp.path().join("run-few"))
        .args(SMALL)
        .output()
        .unwrap();
    fails_with(
        &out,
        &[
            "3 photographs",
            "inference needs at least N' = 5 views",
            "Your own photos",
        ],
    );
    assert!(calls(&log).is_empty());
    // Settings are checked before anything runs too.
    let out = fake_run(&bin, &model, &log, &few, &tmp.path().join("run-few"))
        .args(["--max-features", "1"])
        .output()
        .unwrap();
    fails_with(&out, &["max_features: need 100..=1000000, got 1"]);
    assert!(calls(&log).is_empty());

    // Sixteen photographs of which COLMAP registers three.
    let drop: Vec<String> = (3..16).map(|i| format!("{i:08}.png")).collect();
    let drop: Vec<&str> = drop.iter().map(String::as_str).collect();
    let three = model_without(tmp.path(), &drop);
    let all = photos(tmp.path(), None);
    let out = fake_run(&bin, &three, &log, &all, &tmp.path().join("run-three"))
        .args(SMALL)
        .output()
        .unwrap();
    fails_with(
        &out,
        &[
            "COLMAP registered 3 of 16 photographs",
            "inference needs at least N' = 5 views",
        ],
    );
    // The mapper's work is kept: with N' = 3 the same folder goes on from the import.
    let more = fake_run(&bin, &three, &log, &all, &tmp.path().join("run-three"))
        .args(SMALL)
        .args(["--views", "3"])
        .output()
        .unwrap();
    let stdout = ok(&more);
    assert_eq!(
        ran(&stdout),
        ["import", "infer", "fuse", "render"],
        "{stdout}"
    );
}

#[test]
fn hostile_inputs_and_a_missing_colmap_give_clean_errors() {
    let tmp = TempDir::new("reconstruct-hostile");
    let bin = fake_colmap(tmp.path());
    let model = model_without(tmp.path(), &[]);
    let log = tmp.path().join("calls.txt");
    let out = tmp.path().join("run");
    let go = |photos: &Path| {
        fake_run(&bin, &model, &log, photos, &out)
            .args(SMALL)
            .output()
            .unwrap()
    };

    let missing = tmp.path().join("nowhere");
    fails_with(&go(&missing), &["nowhere", "not a folder"]);

    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    fails_with(&go(&empty), &["the folder is empty"]);

    let others = tmp.path().join("others");
    std::fs::create_dir_all(others.join("sub")).unwrap();
    std::fs::write(others.join("a.txt"), "x").unwrap();
    std::fs::write(others.join("IMG_0001.HEIC"), "x").unwrap();
    fails_with(
        &go(&others),
        &[
            "no photographs (.jpg, .jpeg, .png)",
            "IMG_0001.HEIC (HEIC/HEIF is not read",
        ],
    );

    // Garbage under a photograph's name: named, with what to do.
    let garbage = photos(&tmp.path().join("garbage"), None);
    std::fs::write(garbage.join("00000007.png"), b"not a png at all").unwrap();
    fails_with(
        &go(&garbage),
        &["00000007.png", "cannot read the image header"],
    );

    // A header that is fine and data that is not: found before COLMAP runs.
    let truncated = photos(&tmp.path().join("truncated"), None);
    let bytes = std::fs::read(truncated.join("00000004.png")).unwrap();
    std::fs::write(truncated.join("00000004.png"), &bytes[..bytes.len() / 2]).unwrap();
    fails_with(
        &go(&truncated),
        &["00000004.png", "fix the file or move it out"],
    );
    assert!(calls(&log).is_empty(), "{:?}", calls(&log));

    // A tiny file that claims 20000 x 20000 pixels.
    let huge = photos(&tmp.path().join("huge"), None);
    std::fs::write(huge.join("00000009.png"), png_claiming(20000, 20000)).unwrap();
    fails_with(
        &go(&huge),
        &[
            "00000009.png",
            "20000 x 20000",
            "larger than lamvs reads",
            "resize",
        ],
    );

    // Photographs of two sizes with one camera model.
    let mixed = photos(&tmp.path().join("mixed"), None);
    let img = image::open(mixed.join("00000002.png")).unwrap();
    img.resize_exact(320, 240, image::imageops::FilterType::Triangle)
        .save(mixed.join("00000002.png"))
        .unwrap();
    fails_with(&go(&mixed), &["2 sizes", "--multiple-cameras"]);

    // No COLMAP on PATH, or a --colmap that is not a program.
    let good = photos(&tmp.path().join("good"), None);
    let no_colmap = lamvs()
        .env("PATH", tmp.path().join("empty"))
        .arg("reconstruct")
        .arg(&good)
        .arg("--out")
        .arg(&out)
        .arg("--quiet")
        .output()
        .unwrap();
    fails_with(
        &no_colmap,
        &["colmap: not found on PATH", "scripts/install_colmap.sh"],
    );
    let bad = lamvs()
        .arg("reconstruct")
        .arg(&good)
        .arg("--out")
        .arg(&out)
        .arg("--colmap")
        .arg(tmp.path().join("bin/missing-colmap"))
        .arg("--quiet")
        .output()
        .unwrap();
    fails_with(
        &bad,
        &[
            "missing-colmap is not an executable program",
            "install_colmap.sh",
        ],
    );
}

// ---------------------------------------------------------------- real COLMAP

/// The GT scene restricted to the views of the reconstruction, renumbered
/// as it numbers them (`views.txt`: id → photograph name `{gt_id:08}.png`),
/// with its own sources kept where both runs have the view. With
/// `depth_scale = Some(s)` every camera takes the depth line of the
/// reconstruction's camera of the same id times `s` (the imported ranges
/// moved to GT units), so that only the cameras differ.
fn gt_subset(recon_scene: &Path, out: &Path, depth_scale: Option<f64>) {
    let names = std::fs::read_to_string(recon_scene.join("views.txt")).unwrap();
    let gt_ids: Vec<usize> = names
        .lines()
        .filter(|l| !l.starts_with('#'))
        .map(|l| {
            let name = l.split_whitespace().nth(1).unwrap();
            name.trim_end_matches(".png").parse().unwrap()
        })
        .collect();
    for sub in ["images", "cams", "masks"] {
        std::fs::create_dir_all(out.join(sub)).unwrap();
    }
    for (new, &old) in gt_ids.iter().enumerate() {
        for sub in ["images", "masks"] {
            std::fs::copy(
                temple().join(sub).join(format!("{old:08}.png")),
                out.join(sub).join(format!("{new:08}.png")),
            )
            .unwrap();
        }
        let mut cam = read_cam(&temple().join(format!("cams/{old:08}_cam.txt"))).unwrap();
        if let Some(s) = depth_scale {
            let ours = read_cam(&recon_scene.join(format!("cams/{new:08}_cam.txt"))).unwrap();
            let d = ours.depth.unwrap();
            cam.depth = Some(DepthLine {
                depth_min: d.depth_min * s,
                interval: d.interval * s,
                num: d.num,
                depth_max: d.depth_max.map(|m| m * s),
            });
        }
        write_cam(&out.join(format!("cams/{new:08}_cam.txt")), &cam).unwrap();
    }
    let pair = read_pair(&temple().join("pair.txt")).unwrap();
    let renumber = |old: usize| gt_ids.iter().position(|&g| g == old);
    let entries = gt_ids
        .iter()
        .enumerate()
        .map(|(new, &old)| {
            let e = pair.entries.iter().find(|e| e.ref_id == old).unwrap();
            PairEntry {
                ref_id: new,
                sources: e
                    .sources
                    .iter()
                    .filter_map(|&(s, score)| renumber(s).map(|n| (n, score)))
                    .collect(),
            }
        })
        .collect();
    write_pair(&out.join("pair.txt"), &PairFile { entries }).unwrap();
}

fn silhouette(ply: &Path, scene: &Path, sim3: Option<&Path>, json_out: &Path) -> (f64, f64) {
    let mut cmd = lamvs();
    cmd.args(["eval", "silhouette"])
        .arg(ply)
        .arg("--scene")
        .arg(scene);
    if let Some(s) = sim3 {
        cmd.arg("--sim3").arg(s);
    }
    ok(&cmd.arg("--json").arg(json_out).output().unwrap());
    let v = json(json_out);
    (
        v["precision"].as_f64().unwrap(),
        v["completeness"].as_f64().unwrap(),
    )
}

/// The acceptance run: `lamvs reconstruct` on the 16 temple photographs with
/// the real COLMAP, no cameras given. The temple's photographs are already
/// undistorted pinhole images (the Middlebury calibration is K [R t]), so
/// COLMAP is told the camera model SIMPLE_PINHOLE, not its parameters. Its
/// cloud, moved into the GT frame by `eval cams --fit rays`, scores within
/// 0.03 of the GT cameras' cloud on silhouette precision and completeness,
/// on the same views at the same size (240x320 limit), N' = 5, dypcd_dtu, the
/// same depth ranges (the imported ones moved to GT units, so that only the
/// cameras differ), and on precision also against the GT cameras with the
/// GT's own box-made depth ranges (which change the completeness by
/// themselves, printed).
///
/// Ignored by default: issue 29's acceptance, which this test states, is
/// blocked. With the step-5000 model the precision gap was 0.037–0.039
/// (COLMAP's cameras disagree with the GT by about 1 px after the best
/// similarity), over the 0.03 bar. Run it where COLMAP is installed with
/// `cargo test --release -p mvs --test it temple_photographs -- --ignored`.
#[test]
#[ignore = "issue 29 is blocked: the precision gap was 0.037-0.039 > 0.03 with the step-5000 model"]
fn temple_photographs_through_colmap_score_like_the_gt_cameras() {
    let Some(colmap) = mvs::reconstruct::colmap::find_program(Path::new("colmap")) else {
        println!("skipped: colmap not on PATH (scripts/install_colmap.sh installs it)");
        return;
    };
    let tmp = TempDir::new("reconstruct-temple");
    let photos = photos(tmp.path(), None);
    let run = tmp.path().join("run");
    let size = ["--max-size", "240x320"];
    let stdout = ok(&lamvs()
        .arg("reconstruct")
        .arg(&photos)
        .arg("--out")
        .arg(&run)
        .arg("--colmap")
        .arg(&colmap)
        .args(size)
        .args([
            "--camera-model",
            "SIMPLE_PINHOLE",
            "--no-pictures",
            "--quiet",
        ])
        .output()
        .unwrap());
    println!("{stdout}");
    let report = json(&run.join("report.json"));
    let registered = report["images_registered"].as_u64().unwrap();
    assert!(registered >= 14, "COLMAP registered {registered} of 16");
    assert!(run.join("render.png").is_file());
    let err = report["mean_reprojection_error_px"].as_f64().unwrap();
    assert!(err > 0.0 && err < 1.0, "{err}");

    let scene = run.join("scene");
    let gt = tmp.path().join("gt");
    gt_subset(&scene, &gt, None);
    let sim3 = tmp.path().join("sim3.txt");
    let cams = ok(&lamvs()
        .args(["eval", "cams"])
        .arg(&scene)
        .arg("--gt")
        .arg(&gt)
        .args(["--fit", "rays", "--sim3-out"])
        .arg(&sim3)
        .arg("--json")
        .arg(tmp.path().join("cams.json"))
        .output()
        .unwrap());
    println!(
        "{}",
        cams.lines()
            .filter(|l| l.contains("views"))
            .collect::<Vec<_>>()
            .join("\n")
    );
    let scale = mvs::eval::align::Similarity::read(&sim3).unwrap().scale;
    let gt_crange = tmp.path().join("gt_crange");
    gt_subset(&scene, &gt_crange, Some(scale));

    let inf = tmp.path().join("inf");
    ok(&lamvs()
        .arg("infer")
        .arg(&gt)
        .arg(&gt_crange)
        .arg("--model")
        .arg(run.join("model.safetensors"))
        .arg("--out")
        .arg(&inf)
        .args(size)
        .args(["--no-pictures", "--quiet"])
        .output()
        .unwrap());
    for s in [&gt, &gt_crange] {
        ok(&lamvs()
            .arg("fuse")
            .arg(&inf)
            .arg("--scene")
            .arg(s)
            .args(["--quiet", "--no-render"])
            .output()
            .unwrap());
    }
    let ours = silhouette(
        &run.join("infer/scene.ply"),
        &gt,
        Some(&sim3),
        &tmp.path().join("ours.json"),
    );
    let same_ranges = silhouette(
        &inf.join("gt_crange.ply"),
        &gt,
        None,
        &tmp.path().join("c.json"),
    );
    let gt_ranges = silhouette(&inf.join("gt.ply"), &gt, None, &tmp.path().join("g.json"));
    println!(
        "silhouette precision / completeness: COLMAP cameras (moved by the rays fit) {:.4} / {:.4}; \
         GT cameras, same depth ranges {:.4} / {:.4}; GT cameras, GT depth ranges {:.4} / {:.4}",
        ours.0, ours.1, same_ranges.0, same_ranges.1, gt_ranges.0, gt_ranges.1
    );
    assert!(
        (ours.0 - same_ranges.0).abs() <= 0.03,
        "precision {ours:?} vs {same_ranges:?}"
    );
    assert!(
        (ours.1 - same_ranges.1).abs() <= 0.03,
        "completeness {ours:?} vs {same_ranges:?}"
    );
    assert!(
        (ours.0 - gt_ranges.0).abs() <= 0.03,
        "precision {ours:?} vs {gt_ranges:?}"
    );
}
