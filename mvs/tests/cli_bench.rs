//! `lamvs bench train --parts` on a tiny size: the record splits the train
//! step per part (forward from the model's part timers, backward from the
//! autograd node tags), every part takes time and does work, and the parts
//! add up to no more than the step they came from.

use std::process::Command;

use serde_json::Value;

fn field<'a>(v: &'a Value, path: &[&str]) -> &'a Value {
    path.iter().fold(v, |v, k| &v[*k])
}

fn seconds(v: &Value, path: &[&str]) -> f64 {
    field(v, path)
        .as_f64()
        .unwrap_or_else(|| panic!("{path:?} is a number in {v}"))
}

const PARTS: [&str; 7] = [
    "featurenet",
    "cost_construction_stage1",
    "cost_construction_stage2",
    "cost_construction_stage3",
    "costregnet_stage1",
    "costregnet_stage2",
    "costregnet_stage3",
];

#[test]
fn bench_train_parts_split_the_step() {
    let out = Command::new(env!("CARGO_BIN_EXE_lamvs"))
        .args(["bench", "train", "--size", "32x64", "--views", "3"])
        .args(["--calib-size", "32x64", "--warmup", "0", "--repeats", "1"])
        .arg("--parts")
        .env("RAYON_NUM_THREADS", "2")
        .output()
        .expect("the lamvs binary runs");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let line = String::from_utf8_lossy(&out.stdout);
    let rec: Value = serde_json::from_str(line.trim()).expect("one JSON line");
    let r = &rec["result"];
    let (mut forward, mut backward, mut step) = (0.0, 0.0, 0.0);
    for part in PARTS {
        let f = seconds(r, &["parts_s", part]);
        let b = seconds(r, &["parts_backward_s", part]);
        let s = seconds(r, &["parts_step_s", part]);
        assert!(f > 0.0 && b > 0.0, "{part}: forward {f} s, backward {b} s");
        // Rounded to 0.1 ms each.
        assert!((f + b - s).abs() <= 2e-4, "{part}: {f} + {b} != {s}");
        assert!(seconds(r, &["parts_step_gflop", part]) > 0.0, "{part}");
        assert!(
            seconds(r, &["parts_step_gflops_per_s", part]) > 0.0,
            "{part}"
        );
        forward += f;
        backward += b;
        step += s;
    }
    let slack = 1e-3; // 7 values rounded to 0.1 ms
    assert!(backward <= seconds(r, &["parts_backward_s", "total"]) + slack);
    assert!(backward <= seconds(r, &["parts_s", "backward"]) + slack);
    let forward_total =
        seconds(r, &["parts_step_s", "total"]) - seconds(r, &["parts_s", "backward"]);
    assert!(
        forward <= forward_total + slack,
        "{forward} > {forward_total}"
    );
    assert!(step <= seconds(r, &["parts_step_s", "total"]) + slack);
    assert!(seconds(r, &["parts_step_s", "rest"]) >= 0.0);
    // The stderr table has every part, the rest and the total.
    for row in PARTS.iter().chain(&["rest", "total"]) {
        assert!(stderr.contains(row), "{row} missing from\n{stderr}");
    }
    assert!(stderr.contains("FMA peak"), "{stderr}");
}
