//! Helpers for the model tests: golden-case loading and comparison reports.
//!
//! Golden cases are written by `reference/export_case.py` (PyTorch
//! reference `reference/lamvs_ref.py`, torch version and flags in each case's
//! `manifest.json`), e.g. `python3 reference/export_case.py --out DIR/s0_64x96_v5
//! --seed 0 --size 64x96 --views 5 --intermediates` (then `LAMVS_GOLDEN=DIR`).
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use mvs::model::{Inputs, Targets};
use tensor::Tensor;

/// Where the golden cases live: `LAMVS_GOLDEN` if set, else the repository's
/// `tests/fixtures/golden` (which also holds the float64 reference gradients
/// `grads_f64.safetensors`).
pub fn golden_root() -> PathBuf {
    match std::env::var_os("LAMVS_GOLDEN") {
        Some(dir) => PathBuf::from(dir),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/golden"),
    }
}

/// A golden case directory.
pub struct Case {
    pub dir: PathBuf,
}

impl Case {
    pub fn open(name: &str) -> Case {
        let dir = golden_root().join(name);
        assert!(
            dir.join("manifest.json").is_file(),
            "golden case {} is missing",
            dir.display()
        );
        Case { dir }
    }

    pub fn has(&self, name: &str) -> bool {
        self.dir.join(format!("{name}.npy")).is_file()
    }

    pub fn npy(&self, name: &str) -> Tensor {
        layers::npy::read_tensor::<f32>(self.dir.join(format!("{name}.npy")))
            .unwrap_or_else(|e| panic!("reading {name}: {e}"))
    }

    pub fn path(&self, file: &str) -> PathBuf {
        self.dir.join(file)
    }

    /// The network inputs as a batch of one.
    pub fn inputs(&self) -> Inputs {
        let batch = |t: Tensor| {
            let mut shape = vec![1];
            shape.extend_from_slice(t.shape());
            t.reshape(&shape).unwrap()
        };
        Inputs {
            images: batch(self.npy("imgs")),
            proj: [
                batch(self.npy("proj_stage1")),
                batch(self.npy("proj_stage2")),
                batch(self.npy("proj_stage3")),
            ],
            depth_values: batch(self.npy("depth_values")),
        }
    }

    pub fn targets(&self) -> Targets {
        Targets {
            depth: [
                self.npy("depth_gt_stage1"),
                self.npy("depth_gt_stage2"),
                self.npy("depth_gt_stage3"),
            ],
            mask: [
                self.npy("mask_stage1"),
                self.npy("mask_stage2"),
                self.npy("mask_stage3"),
            ],
        }
    }
}

/// Max |a − b|, with the first mismatching pairs (above `tol`) printed.
pub fn max_abs_diff(label: &str, a: &Tensor, b: &Tensor, tol: f32) -> f32 {
    assert_eq!(a.shape(), b.shape(), "{label}: shapes differ");
    let mut worst = 0f32;
    let mut shown = 0;
    for (i, (x, y)) in a.data().iter().zip(b.data()).enumerate() {
        let d = (x - y).abs();
        if d.is_nan() || d > tol {
            if shown < 5 {
                eprintln!("  {label}[{i}]: rust {x:.8e} reference {y:.8e}");
            }
            shown += 1;
        }
        worst = if d.is_nan() {
            f32::INFINITY
        } else {
            worst.max(d)
        };
    }
    eprintln!("{label}: max |diff| {worst:.3e} ({shown} above {tol:.0e})");
    worst
}

/// ‖a − b‖ / ‖b‖ (f64 accumulation).
pub fn rel_norm_diff(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.shape(), b.shape());
    let (mut num, mut den) = (0f64, 0f64);
    for (x, y) in a.data().iter().zip(b.data()) {
        num += (*x as f64 - *y as f64).powi(2);
        den += (*y as f64).powi(2);
    }
    (num / den.max(1e-300)).sqrt()
}

pub fn exists(path: &Path) -> bool {
    path.exists()
}
