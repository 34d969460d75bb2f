//! `lamvs infer` on the committed Middlebury temple (shrunk to 96 × 128) and
//! on a tiny synthetic scene, with randomly initialised models: the official
//! files and their content, resuming, `--force`, shards, batches, any `N'`,
//! and a clear error for each kind of bad input.

use crate::common;

use common::TempDir;
use mvs::data::{MvsDataset, TestConfig, TestDataset};
use mvs::infer::{
    infer_scene, load_model, official_files, picture_files, plan_scene, run_scene, InferSettings,
    Preset, SceneSettings, Shard,
};
use mvs::io::cam::read_cam;
use mvs::io::image::read_rgb;
use mvs::io::pfm::read_pfm;
use mvs::model::{Inputs, LamvsConfig, LamvsNet, Mode};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use tensor::ops::layout::narrow;
use tensor::Tensor;

fn temple() -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/middlebury_temple");
    assert!(dir.join("pair.txt").is_file(), "missing {}", dir.display());
    dir
}

/// A randomly initialised model with `N_t = train_views`, saved under `dir`.
fn model(dir: &Path, train_views: usize) -> PathBuf {
    let path = dir.join(format!("model_nt{train_views}.safetensors"));
    LamvsNet::<f32>::new(LamvsConfig::with_train_views(train_views), 3)
        .unwrap()
        .save_safetensors(&path)
        .unwrap();
    path
}

fn ok(run: &Output) -> String {
    let stdout = String::from_utf8_lossy(&run.stdout).into_owned();
    assert!(
        run.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    stdout
}

/// Fails with stderr naming every `needle`; never a panic.
fn fails_with(run: &Output, needles: &[&str]) {
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success(), "expected failure, got success");
    assert!(!stderr.contains("panicked"), "panic: {stderr}");
    for n in needles {
        assert!(stderr.contains(n), "`{n}` not in: {stderr}");
    }
}

/// `--model M --out O --max-size 96x128 --quiet SCENE`.
fn infer_temple(m: &Path, out: &Path, scene: &Path, more: &[&str]) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_lamvs"));
    cmd.args(["infer", "--max-size", "96x128", "--quiet", "--model"]);
    cmd.arg(m).arg("--out").arg(out).arg(scene);
    cmd.args(more);
    cmd.output().unwrap()
}

fn settings(model: &Path, out: &Path) -> InferSettings {
    InferSettings {
        model: model.to_path_buf(),
        preset: Preset::Dtu,
        network: LamvsConfig::default(),
        num_depth: 192,
        interval_scale: 1.06,
        out: out.to_path_buf(),
        batch: 1,
        shard: Shard::default(),
        ref_ids: None,
        force: false,
        pictures: false,
        pad_sources: false,
    }
}

fn small(n_views: usize, h: usize, w: usize) -> SceneSettings {
    SceneSettings {
        n_views,
        max_h: h,
        max_w: w,
        ..Preset::Dtu.scene("")
    }
}

fn mtime(p: &Path) -> std::time::SystemTime {
    std::fs::metadata(p).unwrap().modified().unwrap()
}

/// 2×2 / 4×4 block replication of `[h, w]`.
fn blocks(map: &Tensor, f: usize) -> Tensor {
    let (h, w) = (map.shape()[0], map.shape()[1]);
    Tensor::from_fn(&[h * f, w * f], |i| {
        let (y, x) = (i / (w * f), i % (w * f));
        map.data()[(y / f) * w + x / f]
    })
}

#[test]
fn temple_views_get_every_official_file_with_the_network_outputs() {
    let tmp = TempDir::new("infer_files");
    let m = model(tmp.path(), 5);
    let out = tmp.path().join("out");
    let stdout = ok(&infer_temple(&m, &out, &temple(), &["--ref-ids", "0,5,9"]));
    assert!(stdout.contains("3 views inferred"), "{stdout}");
    let scene = out.join("middlebury_temple");

    // The same views through the loader and the network.
    let mut net = LamvsNet::<f32>::from_safetensors(&m, LamvsConfig::default()).unwrap();
    let mut config = TestConfig::new(temple());
    (config.max_h, config.max_w) = (96, 128);
    let ds = TestDataset::open(config).unwrap();
    for id in [0usize, 5, 9] {
        for f in official_files(id).iter().chain(picture_files(id).iter()) {
            assert!(scene.join(f).is_file(), "{f} not written");
        }
        let index = ds.views().iter().position(|v| v.0 == id).unwrap();
        let sample = ds.get(index, 0).unwrap();
        let net_out = net
            .forward(&Inputs::from_sample(&sample).unwrap(), Mode::Eval)
            .unwrap();
        let stage = |t: &Tensor| {
            let sh = &t.shape()[1..];
            t.clone().reshape(&[sh[0], sh[1]]).unwrap()
        };
        let f = official_files(id);
        let read = |i: usize| read_pfm(&scene.join(&f[i])).unwrap();
        // Depth: stage 3 at H × W, stages 2 and 1 at their own size, exact.
        assert_eq!(read(0), stage(&net_out.stages[2].depth));
        assert_eq!(read(1), stage(&net_out.stages[1].depth));
        assert_eq!(read(2), stage(&net_out.stages[0].depth));
        assert_eq!(read(0).shape(), &[96, 128]);
        assert_eq!(read(1).shape(), &[48, 64]);
        assert_eq!(read(2).shape(), &[24, 32]);
        // Confidence: every file at H × W, stages nearest-upsampled.
        assert_eq!(read(3), stage(&net_out.stages[2].confidence));
        assert_eq!(read(4), blocks(&stage(&net_out.stages[1].confidence), 2));
        assert_eq!(read(5), blocks(&stage(&net_out.stages[0].confidence), 4));
        // Camera: the original extrinsic and the stage-3 intrinsic (f32), zero depth line.
        let cam = read_cam(&scene.join(&f[6])).unwrap();
        let (e, k) = sample.reference_camera().unwrap();
        for r in 0..3 {
            for c in 0..3 {
                assert_eq!(cam.intrinsic[(r, c)] as f32, k[(r, c)] as f32);
            }
        }
        for r in 0..4 {
            for c in 0..4 {
                assert_eq!(cam.extrinsic[(r, c)] as f32, e[(r, c)] as f32);
            }
        }
        let original = read_cam(&temple().join(format!("cams/{id:08}_cam.txt"))).unwrap();
        assert!((cam.extrinsic - original.extrinsic).abs().max() < 1e-6);
        // 640 × 480 → 128 × 96: fx ÷ 5 (row 0 × 128/640, row 1 × 96/480).
        assert!((cam.intrinsic[(0, 0)] - original.intrinsic[(0, 0)] / 5.0).abs() < 1e-3);
        let d = cam.depth.unwrap();
        assert_eq!(
            (d.depth_min, d.interval, d.num, d.depth_max),
            (0.0, 0.0, Some(0.0), Some(0.0))
        );
        // The JPEG is the network's reference image within JPEG error.
        let jpg = read_rgb(&scene.join(&f[7])).unwrap();
        let input = narrow(&sample.images, 0, 0, 1).unwrap();
        assert_eq!(jpg.shape(), &[3, 96, 128]);
        let diffs: Vec<f32> = jpg
            .data()
            .iter()
            .zip(input.data())
            .map(|(a, b)| (a - b).abs())
            .collect();
        let mean = diffs.iter().sum::<f32>() / diffs.len() as f32;
        assert!(mean < 0.02, "mean JPEG error {mean}");
    }
    // infer.json records the settings and every reference view.
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(scene.join("infer.json")).unwrap()).unwrap();
    assert_eq!(manifest["views"], 5);
    assert_eq!(manifest["max_size"], serde_json::json!([96, 128]));
    assert_eq!(manifest["network"]["train_views"], 5);
    assert_eq!(manifest["conf"], serde_json::json!([0.1, 0.15, 0.5]));
    assert_eq!(manifest["reference_views"].as_array().unwrap().len(), 16);
    assert_eq!(
        manifest["reference_views"][5]["size"],
        serde_json::json!([96, 128])
    );
    // No other view was written.
    assert!(!scene.join(&official_files(1)[0]).exists());
}

#[test]
fn reruns_skip_complete_views_redo_partial_ones_and_force_redoes_all() {
    let tmp = TempDir::new("infer_resume");
    let m = model(tmp.path(), 5);
    let out = tmp.path().join("out");
    let run = |more: &[&str]| {
        let mut args = vec!["--ref-ids", "2,3", "--no-pictures"];
        args.extend_from_slice(more);
        ok(&infer_temple(&m, &out, &temple(), &args))
    };
    assert!(run(&[]).contains("2 views inferred"));
    let scene = out.join("middlebury_temple");
    let depth2 = scene.join(&official_files(2)[0]);
    let depth3 = scene.join(&official_files(3)[0]);
    let (t2, t3) = (mtime(&depth2), mtime(&depth3));
    let first = std::fs::read(&depth3).unwrap();

    // Complete: nothing recomputed, nothing rewritten.
    let stdout = run(&[]);
    assert!(
        stdout.contains("0 views inferred") && stdout.contains("2 skipped"),
        "{stdout}"
    );
    assert_eq!((mtime(&depth2), mtime(&depth3)), (t2, t3));

    // A view with one file missing (an interrupted run) and one with a
    // truncated file are redone; the other view is not touched.
    std::fs::remove_file(scene.join(&official_files(3)[5])).unwrap();
    let stdout = run(&[]);
    assert!(
        stdout.contains("1 view inferred") && stdout.contains("1 skipped"),
        "{stdout}"
    );
    assert!(scene.join(&official_files(3)[5]).is_file());
    assert_eq!(mtime(&depth2), t2);
    assert_eq!(
        std::fs::read(&depth3).unwrap(),
        first,
        "recomputed bit-identically"
    );
    let cam2 = scene.join(&official_files(2)[6]);
    std::fs::write(&cam2, "extrinsic\n").unwrap();
    assert!(run(&[]).contains("1 view inferred"));
    assert!(read_cam(&cam2).is_ok());

    // --force redoes both; other settings make the old outputs stale.
    let stdout = run(&["--force"]);
    assert!(
        stdout.contains("2 views inferred") && stdout.contains("0 skipped"),
        "{stdout}"
    );
    assert!(mtime(&depth2) > t2);
    let stdout = run(&["--views", "3"]);
    assert!(stdout.contains("2 views inferred"), "{stdout}");
    // No temporary file is left beside the outputs.
    for dir in ["depth_est", "confidence", "cams", "images", "done"] {
        for e in std::fs::read_dir(scene.join(dir)).unwrap() {
            let name = e.unwrap().file_name().to_string_lossy().into_owned();
            assert!(
                name.ends_with(".pfm")
                    || name.ends_with(".txt")
                    || name.ends_with(".jpg")
                    || name.ends_with(".json"),
                "stray file {dir}/{name}"
            );
        }
    }
}

#[test]
fn shards_partition_the_reference_views() {
    let tmp = TempDir::new("infer_shards");
    let m = model(tmp.path(), 5);
    let loaded = load_model(&m, &LamvsConfig::default()).unwrap();
    let mut seen = Vec::new();
    for i in 0..3 {
        let mut s = settings(&m, tmp.path());
        s.shard = Shard { index: i, count: 3 };
        let plan = plan_scene(&temple(), &small(5, 96, 128), &s, &loaded.digest).unwrap();
        let ids: Vec<usize> = plan.selected().map(|v| v.ref_id).collect();
        // Positions k with k % 3 == i (the temple lists views 0..15 in order).
        assert_eq!(ids, (0..16).filter(|k| k % 3 == i).collect::<Vec<_>>());
        seen.extend(ids);
    }
    seen.sort();
    assert_eq!(seen, (0..16).collect::<Vec<_>>());

    // Through the binary: shard 1/4 of views {1, 2, 5} writes 1 and 5 only,
    // and a second shard adds its views beside them.
    let out = tmp.path().join("out");
    let sub = ["--ref-ids", "1,2,5", "--no-pictures"];
    let stdout = ok(&infer_temple(
        &m,
        &out,
        &temple(),
        &[&sub[..], &["--shard", "1/4"]].concat(),
    ));
    assert!(stdout.contains("2 views inferred"), "{stdout}");
    let scene = out.join("middlebury_temple");
    assert!(scene.join(&official_files(1)[0]).is_file());
    assert!(scene.join(&official_files(5)[0]).is_file());
    assert!(!scene.join(&official_files(2)[0]).exists());
    let stdout = ok(&infer_temple(
        &m,
        &out,
        &temple(),
        &[&sub[..], &["--shard", "2/4"]].concat(),
    ));
    assert!(stdout.contains("1 view inferred"), "{stdout}");
    assert!(scene.join(&official_files(2)[0]).is_file());
    fails_with(
        &infer_temple(&m, &out, &temple(), &["--shard", "4/4"]),
        &["--shard", "0 <= i < n"],
    );
}

/// A synthetic 64 × 96 test-layout scene (every view has the same depth
/// line, so batches of two really share a forward pass).
fn synth_scene(dir: &Path, views: usize) -> PathBuf {
    let mut config = mvs::synth::SynthConfig::new(5, views, 64, 96);
    config.layouts = mvs::synth::Layouts {
        dtu: false,
        test: true,
        blended: false,
    };
    config.score_points = 200;
    mvs::synth::generate(&config, dir, &|| {}).unwrap();
    dir.join("test/scan1")
}

#[test]
fn batches_and_any_number_of_views_give_the_same_maps() {
    let tmp = TempDir::new("infer_batch");
    let m = model(tmp.path(), 5);
    let scene = synth_scene(&tmp.path().join("synth"), 6);
    // N' = 7 takes 6 sources; each view lists 5: an error naming the entry,
    // unless padding is asked for.
    let strict = settings(&m, &tmp.path().join("strict"));
    let err = infer_scene(&strict, &scene, &small(7, 64, 96), &mut |_| {})
        .unwrap_err()
        .to_string();
    assert!(
        err.contains(
            "pair.txt line 3: view 0 lists 5 source(s), fewer than the 6 that N' = 7 views take \
             (so do 5 more views: 1, 2, 3, 4, 5); expected at least 6: lower --views to 6, or \
             pass --pad-sources"
        ),
        "{err}"
    );
    assert!(
        !tmp.path().join("strict/scan1").exists(),
        "wrote before refusing"
    );
    // N' < N_t, = N_t and > N_t (three regulariser passes), each with B = 1 and B = 2.
    for n_views in [3usize, 5, 7] {
        let mut maps = Vec::new();
        for batch in [1usize, 2] {
            let out = tmp.path().join(format!("out_v{n_views}_b{batch}"));
            let mut s = settings(&m, &out);
            s.batch = batch;
            s.pad_sources = true;
            s.ref_ids = Some(vec![0, 1, 2, 3]);
            let mut reported = Vec::new();
            let summary = infer_scene(&s, &scene, &small(n_views, 64, 96), &mut |r| {
                reported.push(r.ref_id)
            })
            .unwrap();
            assert_eq!(summary.inferred, 4);
            assert_eq!(summary.passes, if batch == 1 { 4 } else { 2 });
            assert_eq!(reported, vec![0, 1, 2, 3]);
            let files: Vec<Tensor> = (0..4)
                .flat_map(|id| {
                    let dir = out.join("scan1");
                    official_files(id)[..6]
                        .iter()
                        .map(|f| read_pfm(&dir.join(f)).unwrap())
                        .collect::<Vec<_>>()
                })
                .collect();
            assert!(files.iter().all(|t| t.all_finite()));
            maps.push(files);
        }
        for (a, b) in maps[0].iter().zip(&maps[1]) {
            assert_eq!(a.shape(), b.shape());
            // Equal up to float rounding: a pixel may pick a neighbouring
            // hypothesis at a near-tie, nothing more.
            let far = a
                .data()
                .iter()
                .zip(b.data())
                .filter(|(x, y)| (*x - *y).abs() > 1e-4 * x.abs().max(1.0))
                .count();
            assert!(
                far * 100 <= a.numel(),
                "N' = {n_views}: {far} of {} differ",
                a.numel()
            );
        }
    }
}

#[test]
fn temple_views_of_different_depth_steps_never_share_a_pass() {
    let tmp = TempDir::new("infer_steps");
    let m = model(tmp.path(), 5);
    let mut s = settings(&m, tmp.path());
    s.batch = 4;
    s.ref_ids = Some(vec![0, 1, 2]);
    let mut loaded = load_model(&m, &LamvsConfig::default()).unwrap();
    let plan = plan_scene(&temple(), &small(2, 96, 128), &s, &loaded.digest).unwrap();
    // Each temple camera has its own depth line, so Δ differs: one view per pass.
    let summary = run_scene(&mut loaded.net, &plan, &s, &mut |_| {}).unwrap();
    assert_eq!((summary.inferred, summary.passes), (3, 3));
}

/// A writable copy of the temple scene.
fn temple_copy(dir: &Path) -> PathBuf {
    let scene = dir.join("temple");
    for sub in ["cams", "images"] {
        std::fs::create_dir_all(scene.join(sub)).unwrap();
        for e in std::fs::read_dir(temple().join(sub)).unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), scene.join(sub).join(e.file_name())).unwrap();
        }
    }
    std::fs::copy(temple().join("pair.txt"), scene.join("pair.txt")).unwrap();
    scene
}

#[test]
fn bad_inputs_are_errors_naming_the_file_before_any_work() {
    let tmp = TempDir::new("infer_bad");
    let m = model(tmp.path(), 5);
    let out = tmp.path().join("out");

    // A pair entry naming a view without camera or image.
    let scene = temple_copy(tmp.path());
    let pair = std::fs::read_to_string(scene.join("pair.txt")).unwrap();
    std::fs::write(
        scene.join("pair.txt"),
        pair.replacen("\n10 9 ", "\n10 17 ", 1),
    )
    .unwrap();
    fails_with(
        &infer_temple(&m, &out, &scene, &[]),
        &[
            "pair.txt line 3",
            "view 17",
            "00000017_cam.txt does not exist",
        ],
    );
    std::fs::write(scene.join("pair.txt"), &pair).unwrap();
    std::fs::remove_file(scene.join("images/00000009.png")).unwrap();
    fails_with(
        &infer_temple(&m, &out, &scene, &[]),
        &["pair.txt line 3", "view 9", "no image"],
    );
    std::fs::copy(
        temple().join("images/00000009.png"),
        scene.join("images/00000009.png"),
    )
    .unwrap();

    // A reference camera without its depth line.
    let cam = scene.join("cams/00000003_cam.txt");
    let text = std::fs::read_to_string(&cam).unwrap();
    let cut: Vec<&str> = text.lines().take(11).collect();
    std::fs::write(&cam, cut.join("\n")).unwrap();
    fails_with(
        &infer_temple(&m, &out, &scene, &[]),
        &["00000003_cam.txt line 12", "depth line"],
    );
    // A K for another resolution (its principal point outside the picture)
    // and a mirrored R.
    std::fs::write(&cam, text.replacen("1520.4 0 302.32", "1520.4 0 3023.2", 1)).unwrap();
    fails_with(
        &infer_temple(&m, &out, &scene, &[]),
        &[
            "00000003_cam.txt lines 8-9",
            "principal point (cx, cy) = (3023.2, 246.87) lies outside the 480 x 640 image",
        ],
    );
    let mirrored = text.replacen(
        "-0.130296052741 0.991198039748 -0.0234389555995",
        "0.130296052741 -0.991198039748 0.0234389555995",
        1,
    );
    std::fs::write(&cam, mirrored).unwrap();
    fails_with(
        &infer_temple(&m, &out, &scene, &[]),
        &["00000003_cam.txt lines 2-4", "not a rotation", "det R = -1"],
    );
    std::fs::write(&cam, &text).unwrap();

    // A JPEG cut short (the decoder would fill its missing rows with grey).
    let png = scene.join("images/00000009.png");
    let jpg = scene.join("images/00000009.jpg");
    let (h, w, rgb) = mvs::io::image::read_rgb8(&png).unwrap();
    mvs::io::image::write_rgb8(&jpg, h, w, &rgb).unwrap();
    let bytes = std::fs::read(&jpg).unwrap();
    std::fs::write(&jpg, &bytes[..bytes.len() * 2 / 3]).unwrap();
    std::fs::remove_file(&png).unwrap();
    fails_with(
        &infer_temple(&m, &out, &scene, &[]),
        &["00000009.jpg", "truncated JPEG"],
    );
    std::fs::remove_file(&jpg).unwrap();
    std::fs::copy(temple().join("images/00000009.png"), &png).unwrap();

    // A view paired with itself.
    std::fs::write(
        scene.join("pair.txt"),
        pair.replacen("\n10 9 ", "\n10 0 ", 1),
    )
    .unwrap();
    fails_with(
        &infer_temple(&m, &out, &scene, &[]),
        &["pair.txt line 3", "source 1 is the reference view 0 itself"],
    );
    std::fs::write(scene.join("pair.txt"), &pair).unwrap();

    // A model of another N_t.
    let m9 = model(tmp.path(), 9);
    fails_with(
        &infer_temple(&m9, &out, &scene, &[]),
        &[
            "model_nt9.safetensors",
            "cost_regularization.0.conv0.conv.weight",
            "[8, 8, 3, 3, 3]",
            "N_t = 9",
            "--train-views 9",
        ],
    );
    // ... and with the Tanks and Temples preset (N_t = 9, D = 96/64/16, N' = 11) it runs.
    ok(&infer_temple(
        &m9,
        &out,
        &scene,
        &["--preset", "tanks", "--ref-ids", "0", "--no-pictures"],
    ));
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("temple/infer.json")).unwrap())
            .unwrap();
    assert_eq!(manifest["preset"], "tanks");
    assert_eq!(manifest["views"], 11);
    assert_eq!(
        manifest["network"]["ndepths"],
        serde_json::json!([96, 64, 16])
    );
    assert_eq!(
        manifest["network"]["interval_ratios"],
        serde_json::json!([2.0, 0.5, 0.25])
    );
    assert_eq!(
        manifest["reference_views"][0]["sources"]
            .as_array()
            .unwrap()
            .len(),
        10
    );
    std::fs::remove_dir_all(&out).unwrap();

    // An output folder that cannot be created (a file is in the way).
    let blocker = tmp.path().join("blocker");
    std::fs::write(&blocker, "x").unwrap();
    fails_with(
        &infer_temple(&m, &blocker.join("out"), &scene, &[]),
        &["blocker"],
    );

    // A scene-settings file with an unknown field, and one with a bad size.
    let bad = tmp.path().join("scenes.json");
    std::fs::write(&bad, r#"{"temple": {"max-size": "64x64"}}"#).unwrap();
    let flag = ["--scene-settings", bad.to_str().unwrap()];
    fails_with(
        &infer_temple(&m, &out, &scene, &flag),
        &[
            "scenes.json",
            "scene `temple` field `max-size`",
            "unknown field",
        ],
    );
    std::fs::write(&bad, r#"{"temple": {"max_size": "16x64"}}"#).unwrap();
    fails_with(
        &infer_temple(&m, &out, &scene, &flag),
        &["scenes.json", "32"],
    );

    // A missing scene folder and a missing model.
    fails_with(
        &infer_temple(&m, &out, &tmp.path().join("nowhere"), &[]),
        &["nowhere", "not a folder"],
    );
    fails_with(
        &infer_temple(&tmp.path().join("none.safetensors"), &out, &scene, &[]),
        &["none.safetensors"],
    );
    // Nothing was computed by any failing run.
    assert!(!out.join("temple/depth_est").exists());
}

#[test]
fn scene_settings_files_override_per_scene() {
    let tmp = TempDir::new("infer_scene_settings");
    let m = model(tmp.path(), 5);
    let out = tmp.path().join("out");
    let file = tmp.path().join("scenes.json");
    std::fs::write(
        &file,
        r#"{"middlebury_temple": {"max_size": "64x96", "views": 3, "conf": [0.0, 0.3, 0.2]},
            "other": {"views": 9}}"#,
    )
    .unwrap();
    let stdout = ok(&infer_temple(
        &m,
        &out,
        &temple(),
        &[
            "--scene-settings",
            file.to_str().unwrap(),
            "--ref-ids",
            "4",
            "--no-pictures",
        ],
    ));
    assert!(stdout.contains("N' = 3, input 64x64"), "{stdout}");
    let scene = out.join("middlebury_temple");
    assert_eq!(
        read_pfm(&scene.join(&official_files(4)[0]))
            .unwrap()
            .shape(),
        &[64, 64]
    );
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(scene.join("infer.json")).unwrap()).unwrap();
    assert_eq!(manifest["views"], 3);
    assert_eq!(manifest["conf"], serde_json::json!([0.0, 0.3, 0.2]));
    assert!(manifest["settings_origin"]
        .as_str()
        .unwrap()
        .contains("scenes.json"));
}
