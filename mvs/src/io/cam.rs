//! MVSNet camera text files (SPEC §10.1, §8.2).
//!
//! ```text
//! line 0   extrinsic
//! 1-4      4 x 4 world-to-camera [R t; 0 0 0 1]   (X_cam = R X_world + t)
//! 5        (empty)
//! 6        intrinsic
//! 7-9      3 x 3 K = [fx s cx; 0 fy cy; 0 0 1]
//! 10       (empty)
//! 11       depth_min interval [num [depth_max]]
//! ```

use super::{parse_finite, read_text, write_atomic};
use crate::error::{MvsError, Result};
use nalgebra::{Matrix3, Matrix4};
use std::fmt::Write as _;
use std::path::Path;

/// The depth line (line 11) of a camera file: 2, 3 or 4 numbers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthLine {
    pub depth_min: f64,
    pub interval: f64,
    /// Third value: the number of intervals the stored range was built with.
    pub num: Option<f64>,
    /// Fourth value: the far depth. Read but never used (SPEC §8.2).
    pub depth_max: Option<f64>,
}

/// How a loader turns a [`DepthLine`] into the step of its hypothesis list.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DepthStepRule {
    /// DTU training and BlendedMVS loaders: only `depth_min interval` are read;
    /// `step = interval · scale`.
    FirstTwo,
    /// Test loader (SPEC §8.2): with 3 or more values
    /// `step = (⌊num⌋ · interval / L) · scale`, else `interval · scale`.
    Rescaled,
}

/// The largest `num` (third value) of a depth line: the count of intervals
/// the stored range was built with; real cameras carry 128 to 1024.
pub const MAX_DEPTH_LINE_NUM: f64 = 1_000_000.0;

impl DepthLine {
    /// A depth range a loader can use: `depth_min > 0` and `interval > 0`
    /// (depths lie in front of the camera and increase), `num` if present a
    /// count in `1 ..= MAX_DEPTH_LINE_NUM`, `depth_max` if present beyond
    /// `depth_min`. The all-zero line cameras written by `lamvs infer` carry
    /// is refused here: those are outputs, not a scene's cameras.
    pub fn check(&self, path: &Path) -> Result<()> {
        let bad = |why: String| {
            Err(MvsError::parse(
                path,
                "line 12",
                format!(
                    "the depth line `{:?} {:?}{}{}` is not a depth range: {why}",
                    self.depth_min,
                    self.interval,
                    self.num.map(|n| format!(" {n:?}")).unwrap_or_default(),
                    self.depth_max
                        .map(|m| format!(" {m:?}"))
                        .unwrap_or_default()
                ),
            ))
        };
        if self.depth_min <= 0.0 {
            return bad("need depth_min > 0 (depths in front of the camera)".into());
        }
        if self.interval <= 0.0 {
            return bad("need interval > 0 (increasing hypotheses)".into());
        }
        if let Some(num) = self.num {
            if !(1.0..=MAX_DEPTH_LINE_NUM).contains(&num.floor()) {
                return bad(format!(
                    "need num (the third value, a count of intervals) in 1..={MAX_DEPTH_LINE_NUM}"
                ));
            }
        }
        if let Some(max) = self.depth_max {
            if max <= self.depth_min {
                return bad("need depth_max (the fourth value) > depth_min".into());
            }
        }
        Ok(())
    }

    /// The hypothesis step (interval) of the list [`DepthLine::hypotheses`]
    /// builds: `(⌊num⌋ · interval / L) · scale` for [`DepthStepRule::Rescaled`]
    /// with a third value, else `interval · scale` (SPEC §8.2). Not validated.
    pub fn step(&self, rule: DepthStepRule, num_depth: usize, interval_scale: f64) -> f64 {
        match (rule, self.num) {
            (DepthStepRule::Rescaled, Some(num)) => {
                num.floor() * self.interval / num_depth as f64 * interval_scale
            }
            _ => self.interval * interval_scale,
        }
    }

    /// The hypothesis list `dv_j = depth_min + j · step`, `j = 0 … L−1`, built
    /// exactly as `np.arange(depth_min, depth_min + (L − 0.5)·step, step,
    /// dtype=np.float32)` does (see [`arange_f32`]), but always with exactly
    /// `num_depth` values (SPEC §13.10).
    pub fn hypotheses(
        &self,
        rule: DepthStepRule,
        num_depth: usize,
        interval_scale: f64,
    ) -> Result<Vec<f32>> {
        crate::check::count_in(
            "num_depth",
            num_depth,
            2,
            crate::check::MAX_DEPTH_HYPOTHESES,
        )?;
        let step = self.step(rule, num_depth, interval_scale);
        if !(step > 0.0 && step.is_finite() && self.depth_min.is_finite()) {
            return Err(MvsError::invalid(
                "depth line",
                format!(
                    "depth_min {} and step {step} do not give an increasing hypothesis list \
                     (interval {}, num {:?}, scale {interval_scale})",
                    self.depth_min, self.interval, self.num
                ),
            ));
        }
        // A finite step can still give f32 values that overflow (`1e308 1e308`,
        // `425 2.5 1e300`) or collapse onto each other (`425 1e-300`).
        let values = arange_f32(self.depth_min, step, num_depth);
        crate::check::increasing_finite(
            "depth line",
            &values,
            &format!(
                "the hypotheses of depth_min {:?} interval {:?} (num {:?}, scale {interval_scale})",
                self.depth_min, self.interval, self.num
            ),
        )?;
        Ok(values)
    }
}

/// NumPy's float32 `arange(start, stop, step)` fill rule, for `len` values:
/// `v_0 = f32(start)`, `v_1 = f32(start + step)` (sum in f64), `δ = v_1 − v_0`
/// in f32, then `v_i = v_0 + f32(i)·δ` in f32 for `i ≥ 2`. Reproducing it keeps
/// the hypotheses bit-identical to the reference loaders.
pub fn arange_f32(start: f64, step: f64, len: usize) -> Vec<f32> {
    let v0 = start as f32;
    let v1 = (start + step) as f32;
    let delta = v1 - v0;
    (0..len)
        .map(|i| match i {
            0 => v0,
            1 => v1,
            _ => v0 + i as f32 * delta,
        })
        .collect()
}

/// One camera file.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CamFile {
    /// World → camera, `[R t; 0 0 0 1]`.
    pub extrinsic: Matrix4<f64>,
    /// `K` at the resolution the file refers to (SPEC §4.1 table).
    pub intrinsic: Matrix3<f64>,
    /// Line 11, if present. Files written at test time carry `0.0 0.0 0.0 0.0`.
    pub depth: Option<DepthLine>,
}

impl CamFile {
    /// The camera `x_cam = R x_world + t`, pixel `≃ K x_cam`, without a depth line.
    pub fn from_pose(
        rotation: &Matrix3<f64>,
        translation: &nalgebra::Vector3<f64>,
        intrinsic: Matrix3<f64>,
    ) -> CamFile {
        let mut extrinsic = Matrix4::identity();
        extrinsic.fixed_view_mut::<3, 3>(0, 0).copy_from(rotation);
        extrinsic
            .fixed_view_mut::<3, 1>(0, 3)
            .copy_from(translation);
        CamFile {
            extrinsic,
            intrinsic,
            depth: None,
        }
    }

    /// Every value rounded to f32 (and back), as the official fusion reader's
    /// `np.fromstring(…, float32)` parses a camera file (SPEC §9.1).
    pub fn rounded_to_f32(&self) -> CamFile {
        CamFile {
            extrinsic: self.extrinsic.map(|v| v as f32 as f64),
            intrinsic: self.intrinsic.map(|v| v as f32 as f64),
            depth: self.depth,
        }
    }

    /// `R` of the extrinsic.
    pub fn rotation(&self) -> Matrix3<f64> {
        self.extrinsic.fixed_view::<3, 3>(0, 0).into_owned()
    }

    /// `t` of the extrinsic.
    pub fn translation(&self) -> nalgebra::Vector3<f64> {
        self.extrinsic.fixed_view::<3, 1>(0, 3).into_owned()
    }

    /// The camera centre in world coordinates, `−Rᵀ t`.
    pub fn center(&self) -> nalgebra::Vector3<f64> {
        -(self.rotation().transpose() * self.translation())
    }

    /// `(u, v, z)`: pixel position (MVSNet convention, pixel centres at
    /// integers) and depth of world point `x`, `q = K (R x + t)`; `None` when
    /// `z ≤ 0` or not finite.
    pub fn project(&self, x: &nalgebra::Vector3<f64>) -> Option<(f64, f64, f64)> {
        let (u, v, z) = self.project_any(x);
        (z > 0.0 && z.is_finite()).then_some((u, v, z))
    }

    /// [`CamFile::project`] at any depth: for `z ≤ 0` the pixel is the
    /// mirrored one, for `z = 0` not finite; the caller checks `z`.
    pub fn project_any(&self, x: &nalgebra::Vector3<f64>) -> (f64, f64, f64) {
        let c = self.rotation() * x + self.translation();
        let q = self.intrinsic * c;
        (q.x / q.z, q.y / q.z, c.z)
    }

    /// The depth line, checked as a depth range ([`DepthLine::check`]), or
    /// an error naming `path` if the file has none or it is not a range.
    pub fn depth_line(&self, path: &Path) -> Result<DepthLine> {
        let line = self.depth.ok_or_else(|| {
            MvsError::parse(
                path,
                "line 12",
                "expected a depth line `depth_min interval [num [depth_max]]`",
            )
        })?;
        line.check(path)?;
        Ok(line)
    }
}

/// Reads a camera file. Checks the `extrinsic` / `intrinsic` keywords, the
/// blank separator lines, the count of numbers on every row and that every
/// number is finite.
pub fn read_cam(path: &Path) -> Result<CamFile> {
    let text = read_text(path)?;
    parse_cam(path, &text)
}

/// [`read_cam`] on text already in memory (`path` is only used in errors).
pub fn parse_cam(path: &Path, text: &str) -> Result<CamFile> {
    let lines: Vec<&str> = text.lines().collect();
    let line = |i: usize| -> Result<&str> {
        lines.get(i).map(|l| l.trim()).ok_or_else(|| {
            MvsError::parse(
                path,
                format!("line {}", i + 1),
                format!(
                    "file ends after {} lines; a camera file has at least 11",
                    lines.len()
                ),
            )
        })
    };
    let keyword = |i: usize, word: &str| -> Result<()> {
        let found = line(i)?;
        if found != word {
            return Err(MvsError::parse(
                path,
                format!("line {}", i + 1),
                format!("expected `{word}`, got `{}`", shorten(found)),
            ));
        }
        Ok(())
    };
    let blank = |i: usize, after: &str| -> Result<()> {
        let found = line(i)?;
        if !found.is_empty() {
            return Err(MvsError::parse(
                path,
                format!("line {}", i + 1),
                format!(
                    "expected an empty line after the {after}, got `{}`",
                    shorten(found)
                ),
            ));
        }
        Ok(())
    };
    let row = |i: usize, n: usize, what: &str| -> Result<Vec<f64>> {
        let values = numbers(path, i, line(i)?, what)?;
        if values.len() != n {
            return Err(MvsError::parse(
                path,
                format!("line {}", i + 1),
                format!("expected {n} numbers for {what}, got {}", values.len()),
            ));
        }
        Ok(values)
    };

    keyword(0, "extrinsic")?;
    let mut extrinsic = Matrix4::zeros();
    for r in 0..4 {
        let v = row(1 + r, 4, &format!("extrinsic row {r}"))?;
        for c in 0..4 {
            extrinsic[(r, c)] = v[c];
        }
    }
    check_extrinsic(path, &extrinsic)?;
    blank(5, "extrinsic")?;
    keyword(6, "intrinsic")?;
    let mut intrinsic = Matrix3::zeros();
    for r in 0..3 {
        let v = row(7 + r, 3, &format!("intrinsic row {r}"))?;
        for c in 0..3 {
            intrinsic[(r, c)] = v[c];
        }
    }
    check_intrinsic(path, &intrinsic)?;
    let depth = match lines.get(11).map(|l| l.trim()) {
        None => None,
        Some(l) if l.is_empty() && lines.iter().skip(12).all(|l| l.trim().is_empty()) => None,
        Some(l) => {
            blank(10, "intrinsic")?;
            let v = numbers(path, 11, l, "the depth line")?;
            if !(2..=4).contains(&v.len()) {
                return Err(MvsError::parse(
                    path,
                    "line 12",
                    format!(
                        "expected 2 to 4 numbers `depth_min interval [num [depth_max]]`, got {}",
                        v.len()
                    ),
                ));
            }
            Some(DepthLine {
                depth_min: v[0],
                interval: v[1],
                num: v.get(2).copied(),
                depth_max: v.get(3).copied(),
            })
        }
    };
    Ok(CamFile {
        extrinsic,
        intrinsic,
        depth,
    })
}

/// A camera file's `K` must be at its image's resolution: a principal
/// point outside the `h × w` picture means a `K` for another size (or
/// another image). Checked by every loader that pairs cameras with images
/// of the MVSNet test layout, and by `lamvs infer`'s plan before any work.
pub fn check_image_size(
    cam_path: &Path,
    k: &Matrix3<f64>,
    image_path: &Path,
    h: usize,
    w: usize,
) -> Result<()> {
    let (cx, cy) = (k[(0, 2)], k[(1, 2)]);
    if (0.0..=w as f64).contains(&cx) && (0.0..=h as f64).contains(&cy) {
        return Ok(());
    }
    Err(MvsError::parse(
        cam_path,
        "lines 8-9",
        format!(
            "the principal point (cx, cy) = ({cx}, {cy}) lies outside the {h} x {w} image {}; \
             expected K at that image's resolution",
            crate::io::path_text(image_path)
        ),
    ))
}

/// How far `RᵀR` may be from `I` (largest entry) and `det R` from 1: files
/// print 6 to 17 significant digits, so a real rotation is within ~1e-6.
pub const ROTATION_TOLERANCE: f64 = 1e-3;

/// `[R t; 0 0 0 1]` must be a rigid motion: the bottom row exactly
/// `0 0 0 1` and `R` a proper rotation within [`ROTATION_TOLERANCE`]
/// (a scaled, sheared or mirrored `R` would place every point wrongly).
fn check_extrinsic(path: &Path, e: &Matrix4<f64>) -> Result<()> {
    let rows = |m: &[f64], n: usize| -> String {
        let r: Vec<String> = m
            .chunks(n)
            .map(|row| {
                let v: Vec<String> = row.iter().map(|x| format!("{x}")).collect();
                v.join(" ")
            })
            .collect();
        r.join("; ")
    };
    let bottom = [e[(3, 0)], e[(3, 1)], e[(3, 2)], e[(3, 3)]];
    if bottom != [0.0, 0.0, 0.0, 1.0] {
        return Err(MvsError::parse(
            path,
            "line 5",
            format!(
                "extrinsic bottom row is `{}`; expected `0 0 0 1` ([R t; 0 0 0 1])",
                rows(&bottom, 4)
            ),
        ));
    }
    let r = e.fixed_view::<3, 3>(0, 0).into_owned();
    let off = (r.transpose() * r - Matrix3::identity()).abs().max();
    let det = r.determinant();
    if off > ROTATION_TOLERANCE || (det - 1.0).abs() > ROTATION_TOLERANCE {
        let flat: Vec<f64> = (0..9).map(|i| r[(i / 3, i % 3)]).collect();
        return Err(MvsError::parse(
            path,
            "lines 2-4",
            format!(
                "extrinsic R is not a rotation (R = [{}]: |RᵀR − I| up to {off:.3e}, det R = \
                 {det:.6}); expected an orthonormal R with det +1 within {ROTATION_TOLERANCE}",
                rows(&flat, 3)
            ),
        ));
    }
    Ok(())
}

/// `K = [fx s cx; 0 fy cy; 0 0 1]` must be a camera: `fx, fy > 0`, the last
/// row `0 0 1` up to scale (`k22 > 0`), and invertible with a finite
/// inverse (an all-zero or singular `K` would make every ray NaN).
fn check_intrinsic(path: &Path, k: &Matrix3<f64>) -> Result<()> {
    let bad = |why: &str| {
        Err(MvsError::parse(
            path,
            "lines 8-10",
            format!(
                "intrinsic K is not a pinhole camera: {why} (K = [{}])",
                (0..3)
                    .map(|r| format!("{} {} {}", k[(r, 0)], k[(r, 1)], k[(r, 2)]))
                    .collect::<Vec<_>>()
                    .join("; ")
            ),
        ))
    };
    if !(k[(0, 0)] > 0.0 && k[(1, 1)] > 0.0 && k[(2, 2)] > 0.0) {
        return bad("need fx > 0, fy > 0 and K[2][2] > 0");
    }
    if k[(2, 0)] != 0.0 || k[(2, 1)] != 0.0 || k[(1, 0)] != 0.0 {
        return bad("need the lower triangle 0 (K = [fx s cx; 0 fy cy; 0 0 1])");
    }
    match k.try_inverse() {
        Some(inv) if inv.iter().all(|v| v.is_finite()) => Ok(()),
        _ => bad("it is singular"),
    }
}

/// The finite numbers of line `i`, or an error naming the first bad token.
fn numbers(path: &Path, i: usize, text: &str, what: &str) -> Result<Vec<f64>> {
    text.split_whitespace()
        .enumerate()
        .map(|(k, token)| {
            parse_finite(token).ok_or_else(|| {
                MvsError::parse(
                    path,
                    format!("line {}", i + 1),
                    format!(
                        "expected a finite number as value {} of {what}, got `{}`",
                        k + 1,
                        shorten(token)
                    ),
                )
            })
        })
        .collect()
}

/// At most 40 characters of `s`, for error messages.
pub(crate) fn shorten(s: &str) -> String {
    if s.chars().count() <= 40 {
        s.to_string()
    } else {
        format!("{}…", s.chars().take(40).collect::<String>())
    }
}

/// Writes a camera file in the layout above (SPEC §10.1): each number in
/// its shortest round-trip decimal form followed by one space, one matrix row
/// per line. `depth: None` writes `0.0 0.0 0.0 0.0`, the convention of
/// cameras written at test time (the 4th row of the intrinsic slot).
pub fn write_cam(path: &Path, cam: &CamFile) -> Result<()> {
    write_atomic(path, format_cam(cam).as_bytes())
}

/// The text [`write_cam`] writes.
pub fn format_cam(cam: &CamFile) -> String {
    let mut s = String::from("extrinsic\n");
    for r in 0..4 {
        for c in 0..4 {
            let _ = write!(s, "{:?} ", cam.extrinsic[(r, c)]);
        }
        s.push('\n');
    }
    s.push_str("\nintrinsic\n");
    for r in 0..3 {
        for c in 0..3 {
            let _ = write!(s, "{:?} ", cam.intrinsic[(r, c)]);
        }
        s.push('\n');
    }
    s.push('\n');
    match cam.depth {
        None => s.push_str("0.0 0.0 0.0 0.0 "),
        Some(d) => {
            let _ = write!(s, "{:?} {:?} ", d.depth_min, d.interval);
            if let Some(n) = d.num {
                let _ = write!(s, "{n:?} ");
                if let Some(m) = d.depth_max {
                    let _ = write!(s, "{m:?} ");
                }
            }
        }
    }
    s.push('\n');
    s
}
