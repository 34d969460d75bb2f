//! `lamvs train`: bit-identical resume and determinism on 2 threads, a
//! kill during a checkpoint write, bad input caught before the first step,
//! crops, the 5 → 9 view `conv0` policy, and `lamvs export`.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::TempDir;
use layers::{Array, ArrayData, Checkpoint};
use mvs::data::{DtuTrainConfig, DtuTrainDataset, MvsDataset};
use mvs::synth::{generate, Layouts, SynthConfig};
use mvs::train::{adapt_conv0, last_checkpoint, train, Layout, Recipe, SynthData, TrainConfig};

/// Two 32x64 scans in the DTU layout (8 views: 8 samples per scan and light).
fn dataset(dir: &Path) -> PathBuf {
    let mut synth = SynthConfig::new(3, 8, 32, 64);
    synth.scenes = 2;
    synth.supersample = 1;
    synth.score_points = 200;
    synth.layouts = Layouts {
        dtu: true,
        test: false,
        blended: false,
    };
    generate(&synth, dir, &|| {}).unwrap();
    dir.join("dtu")
}

/// A tiny, fast run: N = 3, D = 16/8/8, B = 2, light 3 only, scan1 for
/// training (4 batches per epoch), 2 samples of scan2 for validation.
fn tiny(data: &Path, out: &Path) -> TrainConfig {
    let mut c = TrainConfig::new(
        data,
        Layout::Dtu,
        Recipe::Dtu,
        vec!["scan1".into()],
        vec!["scan2".into()],
        out,
    );
    c.model.train_views = 3;
    c.model.ndepths = [16, 8, 8];
    c.num_depth = 64;
    c.lights = vec![3];
    c.batch_size = 2;
    c.epochs = 2;
    c.val_samples = 2;
    c.threads = 2;
    c.seed = 7;
    c
}

fn weights(path: &Path) -> Vec<(String, Array)> {
    Checkpoint::<f32>::load(path).unwrap().params.to_arrays()
}

/// The rows of a JSONL log without the wall-clock columns.
fn rows_without_timing(path: &Path) -> Vec<String> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Map<String, serde_json::Value> =
                serde_json::from_str(l).unwrap();
            for k in [
                "seconds",
                "samples_per_s",
                "load_wait_s",
                "load_s",
                "compute_s",
                "update_s",
            ] {
                v.remove(k);
            }
            serde_json::to_string(&v).unwrap()
        })
        .collect()
}

#[test]
fn resume_continues_bit_identically_on_two_threads() {
    let tmp = TempDir::new("train-resume");
    let data = dataset(&tmp.path().join("data"));
    // Straight: 8 steps (2 epochs).
    let straight = tiny(&data, &tmp.path().join("straight"));
    train(&straight).unwrap();
    // Stopped after 3 steps (mid-epoch), resumed from last.ckpt to the end.
    let mut first = tiny(&data, &tmp.path().join("split"));
    first.stop_after = Some(3);
    first.save_every = Some(2);
    let s = train(&first).unwrap();
    assert_eq!(s.steps, 3);
    let mut second = tiny(&data, &tmp.path().join("split"));
    second.resume = Some(last_checkpoint(&second.out));
    let s = train(&second).unwrap();
    assert_eq!((s.steps, s.epoch), (8, 2));

    let a = std::fs::read(last_checkpoint(&straight.out)).unwrap();
    let b = std::fs::read(last_checkpoint(&second.out)).unwrap();
    assert!(
        a == b,
        "weights, Adam state and trainer state must be bit-identical"
    );
    for name in ["train.jsonl", "val.jsonl"] {
        assert_eq!(
            rows_without_timing(&straight.out.join(name)),
            rows_without_timing(&second.out.join(name)),
            "{name}"
        );
    }
    assert!(straight.out.join("curves.png").is_file());
    assert!(second.out.join("checkpoints/step-000002.ckpt").is_file());
    assert!(second.out.join("checkpoints/step-000004.ckpt").is_file());

    // lamvs export writes the weights with the official names.
    let st = tmp.path().join("w.safetensors");
    let run = Command::new(env!("CARGO_BIN_EXE_lamvs"))
        .arg("export")
        .arg(last_checkpoint(&straight.out))
        .arg("--out")
        .arg(&st)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let file = layers::safetensors::read(&st).unwrap();
    assert_eq!(file.tensors, weights(&last_checkpoint(&straight.out)));
    assert!(file.get("feature.conv0.0.conv.weight").is_some());
}

/// `touch RUN_DIR/STOP` ends a run after the current step with a checkpoint
/// (no `--save-every` needed), and resuming from it finishes bit-identically;
/// a stop file present before the run starts is stale and ignored.
#[test]
fn a_stop_file_checkpoints_and_stops_and_the_resume_is_bit_identical() {
    use mvs::train::stop_file;
    let tmp = TempDir::new("train-stop");
    let data = dataset(&tmp.path().join("data"));
    let straight = tiny(&data, &tmp.path().join("straight"));
    std::fs::create_dir_all(&straight.out).unwrap();
    std::fs::write(stop_file(&straight.out), b"").unwrap();
    let s = train(&straight).unwrap();
    assert_eq!(s.steps, 8, "a stale stop file must not stop the run");
    assert!(!stop_file(&straight.out).exists());

    let first = tiny(&data, &tmp.path().join("stopped"));
    let log = first.out.join("train.jsonl");
    let stop = stop_file(&first.out);
    let toucher = std::thread::spawn(move || {
        // Once two steps are logged, ask the run to stop.
        for _ in 0..60_000 {
            let rows = std::fs::read_to_string(&log).map_or(0, |t| t.lines().count());
            if rows >= 2 {
                std::fs::write(&stop, b"").unwrap();
                return;
            }
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
    });
    let s = train(&first).unwrap();
    toucher.join().unwrap();
    assert!(s.steps >= 2 && s.steps < 8, "stopped at step {}", s.steps);
    assert!(!stop_file(&first.out).exists());
    let mut second = tiny(&data, &first.out);
    second.resume = Some(last_checkpoint(&first.out));
    assert_eq!(train(&second).unwrap().steps, 8);
    assert!(
        std::fs::read(last_checkpoint(&straight.out)).unwrap()
            == std::fs::read(last_checkpoint(&second.out)).unwrap(),
        "stopped at {} and resumed: the end state must be bit-identical",
        s.steps
    );
}

#[test]
fn runs_of_twenty_steps_give_identical_weights_on_two_and_one_threads() {
    let tmp = TempDir::new("train-determinism");
    let data = dataset(&tmp.path().join("data"));
    let mut runs = Vec::new();
    // Two 2-thread runs, and a third on 1 thread: the kernels reduce in a
    // fixed order, so the weights agree across thread counts too.
    for (name, threads) in [("a", 2), ("b", 2), ("c", 1)] {
        let mut c = tiny(&data, &tmp.path().join(name));
        c.threads = threads;
        c.train_list = vec!["scan1".into(), "scan2".into()];
        c.val_list.clear();
        c.epochs = 3;
        c.max_steps = Some(20);
        c.crop = Some((32, 32));
        train(&c).unwrap();
        runs.push(weights(&last_checkpoint(&c.out)));
    }
    for other in &runs[1..] {
        assert_eq!(runs[0].len(), other.len());
        for ((name, a), (_, b)) in runs[0].iter().zip(other) {
            let bits = |x: &Array| {
                let mut bytes = Vec::new();
                x.data.extend_le_bytes(&mut bytes);
                bytes
            };
            assert!(
                bits(a) == bits(b),
                "{name} differs between two identical runs"
            );
        }
    }
}

#[test]
fn killing_the_process_during_a_checkpoint_write_leaves_the_last_one_loadable() {
    let tmp = TempDir::new("train-kill");
    let data = dataset(&tmp.path().join("data"));
    let out = tmp.path().join("run");
    let args = |extra: &[&str]| {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_lamvs"));
        cmd.args(["train", "--layout", "dtu", "--lights", "3", "--views", "3"])
            .args([
                "--ndepths",
                "16,8,8",
                "--num-depth",
                "64",
                "--batch-size",
                "1",
            ])
            .args(["--epochs", "4", "--no-val", "--threads", "2", "--quiet"])
            .args(["--save-every", "1", "--data"])
            .arg(&data)
            .arg("--list")
            .arg(tmp.path().join("list.txt"))
            .arg("--out")
            .arg(&out)
            .args(extra);
        cmd
    };
    std::fs::write(tmp.path().join("list.txt"), "scan1\n").unwrap();
    let ckpts = out.join("checkpoints");
    let mut child = args(&[]).spawn().unwrap();
    // Wait for a first complete checkpoint, then kill as soon as a
    // temporary checkpoint file (a write in progress) shows up.
    let start = std::time::Instant::now();
    let mut hit_a_write = false;
    while start.elapsed().as_secs() < 120 {
        let names: Vec<String> = std::fs::read_dir(&ckpts)
            .map(|d| {
                d.filter_map(|e| e.ok())
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .collect()
            })
            .unwrap_or_default();
        let have_last = names.iter().any(|n| n == "last.ckpt");
        if have_last && names.iter().any(|n| n.ends_with(".tmp")) {
            hit_a_write = true;
            break;
        }
        if child.try_wait().unwrap().is_some() {
            break;
        }
    }
    let _ = child.kill();
    child.wait().unwrap();
    eprintln!("killed during a checkpoint write: {hit_a_write}");
    assert!(hit_a_write, "never saw a checkpoint write in progress");
    let last = last_checkpoint(&out);
    let ckpt = Checkpoint::<f32>::load(&last).expect("the previous checkpoint must load");
    assert!(ckpt.step >= 1);
    // The run resumes from it and finishes.
    let run = args(&["--resume", last.to_str().unwrap(), "--stop-after", "10"])
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert_eq!(Checkpoint::<f32>::load(&last).unwrap().step, 10);
    // The killed writer's temporary file was removed by the resumed run's first
    // checkpoint write into the folder.
    let leftovers: Vec<String> = std::fs::read_dir(out.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "left behind: {leftovers:?}");
}

#[test]
fn bad_input_fails_before_the_first_step() {
    let tmp = TempDir::new("train-bad");
    let data = dataset(&tmp.path().join("data"));
    let expect_err = |c: &TrainConfig, needle: &str| {
        let e = train(c).unwrap_err().to_string();
        assert!(e.contains(needle), "`{e}` should mention `{needle}`");
        assert!(
            !c.out.join("train.jsonl").exists()
                || std::fs::read_to_string(c.out.join("train.jsonl"))
                    .unwrap()
                    .is_empty(),
            "no step may run"
        );
    };
    // A list naming an unknown scan.
    let mut c = tiny(&data, &tmp.path().join("unknown"));
    c.train_list.push("scan9".into());
    expect_err(&c, "scan9");
    // A checkpoint of another configuration.
    let mut ok = tiny(&data, &tmp.path().join("ok"));
    ok.max_steps = Some(1);
    ok.val_list.clear();
    train(&ok).unwrap();
    let mut other = tiny(&data, &tmp.path().join("other"));
    other.val_list.clear();
    other.batch_size = 1;
    other.resume = Some(last_checkpoint(&ok.out));
    expect_err(&other, "batch_size");
    let mut other = tiny(&data, &tmp.path().join("other2"));
    other.model.ndepths = [24, 8, 8];
    other.resume = Some(last_checkpoint(&ok.out));
    expect_err(&other, "another configuration");
    // A run folder that cannot be written (below a regular file).
    let file = tmp.path().join("a-file");
    std::fs::write(&file, "x").unwrap();
    let c = tiny(&data, &file.join("run"));
    expect_err(&c, "a-file");
    // A crop larger than the images.
    let mut c = tiny(&data, &tmp.path().join("crop"));
    c.crop = Some((64, 64));
    expect_err(&c, "crop");
    // A missing depth map (last, it breaks the data folder).
    let victim = data.join("Depths_raw/scan2/depth_map_0005.pfm");
    std::fs::remove_file(&victim).unwrap();
    let c = tiny(&data, &tmp.path().join("missing"));
    expect_err(&c, "depth_map_0005.pfm");
}

#[test]
fn a_crop_keeps_every_pixel_ray_and_its_ground_truth() {
    let tmp = TempDir::new("train-crop");
    let data = dataset(&tmp.path().join("data"));
    let mut c = DtuTrainConfig::new(&data, vec!["scan1".into()]);
    c.n_views = 3;
    c.lights = vec![3];
    let d = DtuTrainDataset::open(c).unwrap();
    let s = d.get(0, 0).unwrap();
    let cut = s.crop(0, 32, 32, 32).unwrap();
    assert_eq!(cut.images.shape(), &[3, 3, 32, 32]);
    // Image pixel (y, x) of the crop is pixel (y, x + 32) of the sample.
    let (sd, cd) = (s.images.data(), cut.images.data());
    assert_eq!(cd[5 * 32 + 7], sd[5 * 64 + 7 + 32]);
    // Stage s GT: window at column offset 32 / 4, 32 / 2, 32.
    let (g, cg) = (s.gt.as_ref().unwrap(), cut.gt.as_ref().unwrap());
    assert_eq!(
        cg.depth[0].data()[3 * 8 + 1],
        g.depth[0].data()[3 * 16 + 1 + 8]
    );
    assert_eq!(
        cg.depth[2].data()[9 * 32 + 4],
        g.depth[2].data()[9 * 64 + 4 + 32]
    );
    // Principal point moved by the offset at each stage's scale.
    for (stage, f) in [(0usize, 4.0f32), (1, 2.0), (2, 1.0)] {
        let (k0, k1) = (
            &s.proj[stage].data()[16..28],
            &cut.proj[stage].data()[16..28],
        );
        assert_eq!(k1[2], k0[2] - 32.0 / f);
        assert_eq!(k1[6], k0[6]);
        assert_eq!(k1[0], k0[0]);
    }
    assert!(s.crop(2, 0, 32, 32).is_err());
    assert!(s.crop(0, 40, 32, 32).is_err());
}

#[test]
fn conv0_of_five_views_tiles_onto_nine() {
    // (O = 2, C_old = 4, k = 1): channel j of the new weight is old j mod 4, × 4/8.
    let old = Array::new(
        &[2, 4, 1],
        ArrayData::F32((0..8).map(|v| v as f32).collect()),
    )
    .unwrap();
    let new = adapt_conv0(&old, &[2, 8, 1]).unwrap();
    let ArrayData::F32(v) = &new.data else {
        panic!("f32")
    };
    assert_eq!(
        v,
        &[0.0, 0.5, 1.0, 1.5, 0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 2.0, 2.5, 3.0, 3.5]
    );
    // The response to equal channels is unchanged: Σ_j W_new = Σ_j W_old.
    assert_eq!(v[..8].iter().sum::<f32>(), 0.0 + 1.0 + 2.0 + 3.0);
    assert!(adapt_conv0(&old, &[3, 8, 1]).is_err());
}

#[test]
fn a_non_finite_loss_stops_the_run_and_saves_the_state() {
    let tmp = TempDir::new("train-nan");
    let data = dataset(&tmp.path().join("data"));
    let mut c = tiny(&data, &tmp.path().join("run"));
    c.val_list.clear();
    // Adam moves every weight by ~lr per step: 1e30 overflows float32 at once.
    c.schedule.base_lr = 1e30;
    c.schedule.warmup_epochs = 0.0;
    c.max_steps = Some(6);
    let e = train(&c).unwrap_err().to_string();
    assert!(e.contains("non-finite"), "{e}");
    let saved: Vec<PathBuf> = std::fs::read_dir(c.out.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "ckpt"))
        .filter(|p| p.to_string_lossy().contains("nonfinite-step-"))
        .collect();
    assert_eq!(saved.len(), 1, "{e}");
    let ckpt = Checkpoint::<f32>::load(&saved[0]).unwrap();
    assert!(e.contains(&format!("step {}", ckpt.step)), "{e}");
    // The re-run under check_finite names the op and tape node.
    assert!(e.contains("first produced by op "), "{e}");
    assert!(e.contains(" at node #"), "{e}");
    let log = std::fs::read_to_string(c.out.join("log.txt")).unwrap();
    assert!(log.contains("stopped: step"), "{log}");
    assert!(log.contains("first produced by op "), "{log}");
    let sidecar: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(saved[0].with_extension("json")).unwrap())
            .unwrap();
    let origin = &sidecar["origin"];
    let op = origin["op"].as_str().unwrap();
    let node = origin["node"].as_u64().unwrap();
    assert!(e.contains(&format!("op {op} at node #{node}")), "{e}");
    assert!(origin["line"]
        .as_str()
        .unwrap()
        .starts_with(&format!("#{node} {op}(")));
    assert!(origin["nan"].as_u64().unwrap() + origin["inf"].as_u64().unwrap() > 0);
    assert_eq!(sidecar["step"].as_u64().unwrap(), ckpt.step);
    // The saved state is the one before the failed step: finite weights and
    // BN statistics (the failed forward's statistics were undone).
    for (name, a) in ckpt.params.to_arrays() {
        if let ArrayData::F32(v) = &a.data {
            assert!(v.iter().all(|x| x.is_finite()), "{name} is not finite");
        }
    }
}

/// The best record of `run` and the lowest final-stage >2-interval share in its val log.
fn best_and_lowest(run: &Path) -> (serde_json::Value, f64) {
    let best: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("checkpoints/best.json")).unwrap())
            .unwrap();
    let lowest = std::fs::read_to_string(run.join("val.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            v["thres2_iv"].as_f64().unwrap()
        })
        .fold(f64::INFINITY, f64::min);
    (best, lowest)
}

/// `--val-every K` validates every K steps besides the epoch ends, keeps the
/// best validation as `best.ckpt` + `best.json`, and does not touch the
/// training: the final checkpoint is byte-identical to a run without it.
#[test]
fn validation_every_k_steps_keeps_the_best_and_leaves_training_unchanged() {
    let tmp = TempDir::new("train-val-every");
    let data = dataset(&tmp.path().join("data"));
    let plain = tiny(&data, &tmp.path().join("plain"));
    train(&plain).unwrap();
    let mut often = tiny(&data, &tmp.path().join("often"));
    often.val_every = Some(1);
    train(&often).unwrap();
    assert!(
        std::fs::read(last_checkpoint(&plain.out)).unwrap()
            == std::fs::read(last_checkpoint(&often.out)).unwrap(),
        "validation must not change the weights, Adam or trainer state"
    );
    let steps: Vec<u64> = std::fs::read_to_string(often.out.join("val.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["step"]
                .as_u64()
                .unwrap()
        })
        .collect();
    // Before the first step, then after each of the 8 steps (4 and 8 are epoch ends).
    assert_eq!(steps, (0..=8).collect::<Vec<_>>());
    let (best, lowest) = best_and_lowest(&often.out);
    assert_eq!(best["thres2_iv"].as_f64().unwrap(), lowest);
    let ckpt = Checkpoint::<f32>::load(often.out.join("checkpoints/best.ckpt")).unwrap();
    assert_eq!(ckpt.step, best["step"].as_u64().unwrap());

    // Resumed with another K, the record carries over and only a better one replaces it.
    let mut first = tiny(&data, &tmp.path().join("split"));
    first.val_every = Some(1);
    first.stop_after = Some(5);
    train(&first).unwrap();
    let mut second = tiny(&data, &tmp.path().join("split"));
    second.val_every = Some(3);
    second.resume = Some(last_checkpoint(&second.out));
    train(&second).unwrap();
    let (best, lowest) = best_and_lowest(&second.out);
    assert_eq!(best["thres2_iv"].as_f64().unwrap(), lowest);
    assert!(
        std::fs::read(last_checkpoint(&plain.out)).unwrap()
            == std::fs::read(last_checkpoint(&second.out)).unwrap()
    );
}

/// `--fork` starts a new run from another run's checkpoint: with the same data
/// it continues bit-identically (weights, Adam, schedule, data order and the
/// copied logs); it refuses settings other than the data's and a folder that
/// already holds a run; with other data it trains on that data from the
/// parent's step.
#[test]
fn a_fork_continues_the_parent_and_may_change_only_the_data() {
    let tmp = TempDir::new("train-fork");
    let data = dataset(&tmp.path().join("data"));
    let mut straight = tiny(&data, &tmp.path().join("straight"));
    straight.save_every = Some(1);
    train(&straight).unwrap();
    let parent = straight.out.join("checkpoints/step-000003.ckpt");

    let mut same = tiny(&data, &tmp.path().join("same"));
    same.fork = Some(parent.clone());
    let s = train(&same).unwrap();
    assert_eq!(s.steps, 8);
    assert!(
        std::fs::read(last_checkpoint(&straight.out)).unwrap()
            == std::fs::read(last_checkpoint(&same.out)).unwrap(),
        "a fork with the parent's settings is the parent's run"
    );
    for name in ["train.jsonl", "val.jsonl"] {
        assert_eq!(
            rows_without_timing(&straight.out.join(name)),
            rows_without_timing(&same.out.join(name)),
            "{name}"
        );
    }
    let log = std::fs::read_to_string(same.out.join("log.txt")).unwrap();
    assert!(
        log.contains("fork of") && log.contains("at step 3"),
        "{log}"
    );

    // Into a folder that holds a run: refused.
    let err = train(&same).unwrap_err().to_string();
    assert!(err.contains("already holds a run"), "{err}");
    // Another network: refused, naming the setting.
    let mut other_net = tiny(&data, &tmp.path().join("other-net"));
    other_net.fork = Some(parent.clone());
    other_net.model.ndepths = [8, 8, 8];
    let err = train(&other_net).unwrap_err().to_string();
    assert!(err.contains("model"), "{err}");
    // Other data (a crop and another light): trains from step 3 on it.
    let mut other_data = tiny(&data, &tmp.path().join("other-data"));
    other_data.fork = Some(parent);
    other_data.crop = Some((32, 32));
    other_data.lights = vec![2];
    let s = train(&other_data).unwrap();
    assert_eq!(s.steps, 8);
    let log = std::fs::read_to_string(other_data.out.join("log.txt")).unwrap();
    assert!(log.contains("crop: null -> \"32x32\""), "{log}");
    assert!(
        std::fs::read(last_checkpoint(&straight.out)).unwrap()
            != std::fs::read(last_checkpoint(&other_data.out)).unwrap()
    );
}

/// The synthetic corpus's render cache is speed only: three epochs of one
/// scene (the second and third assembled from cached pixels) write the same
/// checkpoint and the same logs as with the cache off.
#[test]
fn the_render_cache_leaves_a_synthetic_run_unchanged() {
    let tmp = TempDir::new("train-render-cache");
    let run = |name: &str, cache_mib: usize| {
        let mut c = tiny(Path::new(""), &tmp.path().join(name));
        c.layout = Layout::Synth;
        c.train_list.clear();
        c.val_list.clear();
        c.lights = vec![0, 1, 2, 3, 4, 5, 6];
        c.synth = SynthData {
            first_seed: 5,
            scenes: 1,
            val_scenes: 0,
            size: (32, 64),
            cameras: 5,
            studio: 0.0,
        };
        c.epochs = 3;
        c.render_cache_mib = cache_mib;
        train(&c).unwrap();
        c.out
    };
    let (rendered, cached) = (run("rendered", 0), run("cached", 64));
    assert!(
        std::fs::read(last_checkpoint(&rendered)).unwrap()
            == std::fs::read(last_checkpoint(&cached)).unwrap()
    );
    assert_eq!(
        rows_without_timing(&rendered.join("train.jsonl")),
        rows_without_timing(&cached.join("train.jsonl"))
    );
}
