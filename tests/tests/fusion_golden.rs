//! `lamvs fuse` against a NumPy transcription of the official dypcd_dtu and
//! dypcd filters (`tests/fixtures/fusion/gen_fusion_goldens.py`, which wrote
//! the hand-made inputs and the expected outputs; nothing here runs Python).
//!
//! Per case (method × pair file): the photo / geo / final masks written as
//! PNG must equal the transcription's except at pixels it flags as threshold
//! ties; every point both keep must agree within 1e-5 relative
//! (`|a − b| ≤ 1e-5 · max(1, |b|)`), its colour within 2 levels (two JPEG
//! decoders), and the point counts must match up to the tie pixels.

use layers::npy;
use layers::ArrayData;
use mvs::fusion::{fuse_scene, mask_paths, FusionConfig, FusionPaths, Method};
use mvs::io::image::read_gray;
use serde_json::Value;
use std::path::{Path, PathBuf};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/fusion")
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), target).unwrap();
        }
    }
}

fn load(path: &Path) -> (Vec<usize>, ArrayData) {
    let a = npy::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    (a.shape, a.data)
}

fn bools(path: &Path) -> (Vec<usize>, Vec<bool>) {
    match load(path) {
        (s, ArrayData::Bool(v)) => (s, v),
        _ => panic!("{}: expected bool", path.display()),
    }
}

fn run_case(case: &str, meta: &Value) {
    let method = match meta["method"].as_str().unwrap() {
        "dypcd_dtu" => Method::DypcdDtu,
        _ => Method::Dypcd,
    };
    let tmp =
        std::env::temp_dir().join(format!("lamvs-fusion-golden-{case}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    copy_dir(&fixtures().join("out/hand"), &tmp.join("hand"));
    let mut paths = FusionPaths::new(&tmp, fixtures().join("scene/hand"));
    paths.pair = fixtures()
        .join("scene/hand")
        .join(meta["pair"].as_str().unwrap());
    let report = fuse_scene(&paths, &FusionConfig::new(method), &|| {}).unwrap();
    let dir = fixtures().join("expected").join(case);
    let (shape, masks) = bools(&dir.join("masks.npy"));
    let (_, ties) = bools(&dir.join("ties.npy"));
    let (v, h, w) = (shape[0], shape[2], shape[3]);
    let refs: Vec<usize> = meta["refs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r.as_u64().unwrap() as usize)
        .collect();
    assert_eq!(report.refs, refs, "{case}: reference order");
    assert_eq!(v, refs.len());
    let ArrayData::F32(points) = load(&dir.join("points.npy")).1 else {
        panic!("points.npy: expected f32")
    };
    let ArrayData::I32(colors) = load(&dir.join("colors.npy")).1 else {
        panic!("colors.npy: expected i32")
    };
    let (mut rust_i, mut np_i) = (0usize, 0usize);
    let (mut tie_diffs, mut compared, mut worst) = (0usize, 0usize, 0.0f64);
    for (vi, &id) in refs.iter().enumerate() {
        let written: Vec<Vec<bool>> = mask_paths(&paths.view_dir(), id)
            .iter()
            .map(|p| {
                read_gray(p)
                    .unwrap()
                    .data
                    .iter()
                    .map(|&b| b == 255)
                    .collect()
            })
            .collect();
        for p in 0..h * w {
            let tie = ties[vi * h * w + p];
            let expected: Vec<bool> = (0..3).map(|m| masks[((vi * 3) + m) * h * w + p]).collect();
            let got: Vec<bool> = (0..3).map(|m| written[m][p]).collect();
            if got != expected {
                assert!(
                    tie,
                    "{case}: view {id} pixel (row {}, col {}): masks {got:?}, NumPy {expected:?} (not a tie)",
                    p / w,
                    p % w
                );
                tie_diffs += 1;
            }
            match (got[2], expected[2]) {
                (true, true) => {
                    let a = report.cloud.points[rust_i];
                    for k in 0..3 {
                        let b = points[3 * np_i + k] as f64;
                        let d = (a[k] as f64 - b).abs();
                        worst = worst.max(d / b.abs().max(1.0));
                        assert!(
                            d <= 1e-5 * b.abs().max(1.0),
                            "{case}: view {id} pixel {p}: point {a:?} vs NumPy {:?}",
                            &points[3 * np_i..3 * np_i + 3]
                        );
                        let c = report.cloud.colors[rust_i][k] as i32;
                        assert!(
                            (c - colors[3 * np_i + k]).abs() <= 2,
                            "{case}: colour {c} vs {}",
                            colors[3 * np_i + k]
                        );
                    }
                    compared += 1;
                    rust_i += 1;
                    np_i += 1;
                }
                (true, false) => rust_i += 1,
                (false, true) => np_i += 1,
                (false, false) => {}
            }
        }
    }
    assert_eq!(rust_i, report.cloud.points.len());
    assert_eq!(np_i * 3, points.len());
    assert!(compared > 1000, "{case}: only {compared} points compared");
    println!(
        "{case}: {compared} points equal (worst rel {worst:.2e}), {tie_diffs} mask pixels differ at ties, {} ties flagged",
        meta["ties"]
    );
    let _ = std::fs::remove_dir_all(&tmp);
}

#[test]
fn fusion_equals_the_numpy_transcription() {
    let text = std::fs::read_to_string(fixtures().join("manifest.json")).unwrap();
    let manifest: Value = serde_json::from_str(&text).unwrap();
    let cases = manifest["cases"].as_object().unwrap();
    assert_eq!(cases.len(), 4);
    for (case, meta) in cases {
        run_case(case, meta);
    }
}
