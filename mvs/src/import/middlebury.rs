//! Middlebury multi-view camera files `*_par.txt` (Seitz et al., CVPR 2006;
//! the format of vision.middlebury.edu/mview/data):
//!
//! ```text
//! N
//! name k11 k12 k13 k21 k22 k23 k31 k32 k33 r11 r12 r13 r21 r22 r23 r31 r32 r33 t1 t2 t3
//! …                                                        (N lines)
//! ```
//!
//! `K` maps camera coordinates to pixels with the top-left pixel's centre at
//! (0, 0) — the MVSNet convention, so `K` is written unchanged — and
//! `X_cam = R X_world + t`. Views keep the file's order (ids 0 … N−1).
//!
//! **Depth ranges.** With a bounding box (the one the dataset README gives):
//! per view, `[z_min, z_max]` of the box's 8 corners in camera coordinates,
//! widened by `margin · (z_max − z_min)` on each side (default 0.05);
//! with `--depth-range MIN,MAX`: that range for every view. Either way
//! `interval = (depth_max − depth_min) / L` (L = 192) and the 4-value line of
//! [`super::scene::range_line`].
//!
//! **pair.txt.** Without a sparse model there are no observed points, so the
//! view-selection score runs over a geometric proxy: a regular 16³ grid of
//! points in the box (or, with only a depth range, every view's 16 × 12 pixel
//! grid back-projected at 8 depths across its range), a point being seen by
//! a view when it projects inside the image at a depth inside the view's
//! range. There is no occlusion test.

use super::scene::{image_size, image_source, range_line, rank_views, ImportedScene, SceneView};
use crate::error::{MvsError, Result};
use crate::io::cam::CamFile;
use nalgebra::{Matrix3, Matrix4, Vector3};
use std::path::Path;

/// One line of a `*_par.txt` file: an image name and its camera
/// (`K`, and `[R t]` as the world → camera extrinsic; no depth line).
#[derive(Debug, Clone, PartialEq)]
pub struct ParCamera {
    pub name: String,
    pub camera: CamFile,
}

/// Reads a `*_par.txt` file: the count line, then exactly that many camera
/// lines of a name and 21 finite numbers (blank lines ignored).
pub fn read_par(path: &Path) -> Result<Vec<ParCamera>> {
    let text = crate::io::read_text(path)?;
    let lines: Vec<(usize, &str)> = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty())
        .collect();
    let Some(&(n0, first)) = lines.first() else {
        return Err(MvsError::parse(
            path,
            "line 1",
            "expected the number of cameras, the file is empty",
        ));
    };
    let count: usize = first.parse().map_err(|_| {
        MvsError::parse(
            path,
            format!("line {n0}"),
            format!(
                "expected the number of cameras, got `{}`",
                crate::io::cam::shorten(first)
            ),
        )
    })?;
    // Multi-view stereo needs a reference and a source: a file of 0 or 1
    // cameras would import a scene that nothing can run on.
    if count < 2 {
        return Err(MvsError::parse(
            path,
            format!("line {n0}"),
            format!(
                "the file says {count} cameras; expected at least 2 (a reference and a source)"
            ),
        ));
    }
    // The count is bounded by the lines present before anything is allocated.
    if count != lines.len() - 1 {
        return Err(MvsError::parse(
            path,
            format!("line {n0}"),
            format!(
                "the file says {count} cameras but has {} camera lines",
                lines.len() - 1
            ),
        ));
    }
    let mut cameras = Vec::with_capacity(count);
    for &(n, line) in &lines[1..] {
        let t: Vec<&str> = line.split_whitespace().collect();
        if t.len() != 22 {
            return Err(MvsError::parse(
                path,
                format!("line {n}"),
                format!(
                    "expected `name k11..k33 r11..r33 t1 t2 t3` (1 + 21 values), got {} values",
                    t.len()
                ),
            ));
        }
        let mut v = [0.0f64; 21];
        for (k, x) in v.iter_mut().enumerate() {
            *x = crate::io::parse_finite(t[k + 1]).ok_or_else(|| {
                MvsError::parse(
                    path,
                    format!("line {n}"),
                    format!(
                        "expected a finite number as value {}, got `{}`",
                        k + 2,
                        crate::io::cam::shorten(t[k + 1])
                    ),
                )
            })?;
        }
        let k = Matrix3::from_row_slice(&v[0..9]);
        if !(k[(0, 0)] > 0.0 && k[(1, 1)] > 0.0) {
            return Err(MvsError::parse(
                path,
                format!("line {n}"),
                format!("camera {}: K needs positive focal lengths k11, k22", t[0]),
            ));
        }
        let mut extrinsic = Matrix4::identity();
        extrinsic
            .fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&Matrix3::from_row_slice(&v[9..18]));
        extrinsic
            .fixed_view_mut::<3, 1>(0, 3)
            .copy_from(&Vector3::new(v[18], v[19], v[20]));
        cameras.push(ParCamera {
            name: t[0].to_string(),
            camera: CamFile {
                extrinsic,
                intrinsic: k,
                depth: None,
            },
        });
    }
    Ok(cameras)
}

/// Where the depth ranges come from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MiddleburyDepth {
    /// An axis-aligned box (world units) and the widening fraction per side.
    BBox {
        min: [f64; 3],
        max: [f64; 3],
        margin: f64,
    },
    /// One `[depth_min, depth_max]` for every view.
    Range(f64, f64),
}

/// Settings of a Middlebury import.
#[derive(Debug, Clone, PartialEq)]
pub struct MiddleburyConfig {
    pub depth: MiddleburyDepth,
    /// `L`, intervals of the depth line. Default 192.
    pub num_depth: usize,
    /// Sources per view in `pair.txt`. Default 10.
    pub max_sources: usize,
}

/// The scene of the cameras in `par` with images from `images`.
pub fn middlebury_scene(
    par: &Path,
    images: &Path,
    config: &MiddleburyConfig,
) -> Result<ImportedScene> {
    if config.num_depth < 2 {
        return Err(MvsError::invalid("num_depth", "need at least 2 intervals"));
    }
    if config.max_sources == 0 {
        return Err(MvsError::invalid(
            "max_sources",
            "need at least 1 source per view",
        ));
    }
    match config.depth {
        MiddleburyDepth::BBox { min, max, margin } => {
            if !((0..3).all(|a| min[a] < max[a]) && margin >= 0.0 && margin.is_finite()) {
                return Err(MvsError::invalid(
                    "bbox",
                    format!("need min < max on every axis and a margin >= 0, got {min:?} {max:?} margin {margin}"),
                ));
            }
        }
        MiddleburyDepth::Range(lo, hi) => {
            if !(lo > 0.0 && hi > lo && hi.is_finite()) {
                return Err(MvsError::invalid(
                    "depth_range",
                    format!("need 0 < MIN < MAX, got {lo}, {hi}"),
                ));
            }
        }
    }
    let cameras = read_par(par)?;
    let mut views = Vec::with_capacity(cameras.len());
    let mut sizes = Vec::with_capacity(cameras.len());
    let mut missing = Vec::new();
    for cam in &cameras {
        let path = images.join(&cam.name);
        if !path.is_file() {
            missing.push(cam.name.clone());
            continue;
        }
        sizes.push(image_size(&path)?);
        let (r, t) = (cam.camera.rotation(), cam.camera.translation());
        let depth = match config.depth {
            MiddleburyDepth::BBox { min, max, margin } => {
                let z: Vec<f64> = (0..8)
                    .map(|c| {
                        let x = Vector3::new(
                            if c & 1 == 0 { min[0] } else { max[0] },
                            if c & 2 == 0 { min[1] } else { max[1] },
                            if c & 4 == 0 { min[2] } else { max[2] },
                        );
                        (r * x + t)[2]
                    })
                    .collect();
                let lo = z.iter().copied().fold(f64::INFINITY, f64::min);
                let hi = z.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                let pad = margin * (hi - lo);
                if lo - pad <= 0.0 {
                    return Err(MvsError::invalid(
                        "bbox",
                        format!(
                            "camera {} is inside or too close to the box (nearest corner depth {lo})",
                            cam.name
                        ),
                    ));
                }
                range_line(lo - pad, hi + pad, config.num_depth)
            }
            MiddleburyDepth::Range(lo, hi) => range_line(lo, hi, config.num_depth),
        };
        views.push(SceneView {
            name: cam.name.clone(),
            image: image_source(path, None),
            extrinsic: cam.camera.extrinsic,
            intrinsic: cam.camera.intrinsic,
            depth,
        });
    }
    if !missing.is_empty() {
        let shown: Vec<&str> = missing.iter().take(5).map(String::as_str).collect();
        return Err(MvsError::dataset(
            images,
            format!(
                "{} of the {} images of {} are not in this folder: {}{}",
                missing.len(),
                cameras.len(),
                par.display(),
                shown.join(", "),
                if missing.len() > 5 { ", …" } else { "" }
            ),
        ));
    }

    // The proxy points of the pair score, and who sees them.
    let mut proxy: Vec<Vector3<f64>> = Vec::new();
    const GRID: usize = 16;
    match config.depth {
        MiddleburyDepth::BBox { min, max, .. } => {
            let at =
                |a: usize, i: usize| min[a] + (max[a] - min[a]) * (i as f64 + 0.5) / GRID as f64;
            for i in 0..GRID {
                for j in 0..GRID {
                    for k in 0..GRID {
                        proxy.push(Vector3::new(at(0, i), at(1, j), at(2, k)));
                    }
                }
            }
        }
        MiddleburyDepth::Range(lo, hi) => {
            for (v, &(w, h)) in views.iter().zip(&sizes) {
                let k_inv = v.intrinsic.try_inverse().ok_or_else(|| {
                    MvsError::invalid("par", format!("camera {}: K is singular", v.name))
                })?;
                let r_t = v.extrinsic.fixed_view::<3, 3>(0, 0).transpose();
                let c = v.center();
                for gy in 0..12 {
                    for gx in 0..GRID {
                        let px = Vector3::new(
                            (gx as f64 + 0.5) * w as f64 / GRID as f64,
                            (gy as f64 + 0.5) * h as f64 / 12.0,
                            1.0,
                        );
                        let ray = r_t * (k_inv * px);
                        for d in 0..8 {
                            let z = lo + (hi - lo) * (d as f64 + 0.5) / 8.0;
                            proxy.push(c + ray * z);
                        }
                    }
                }
            }
        }
    }
    let points: Vec<(Vector3<f64>, Vec<usize>)> = proxy
        .into_iter()
        .map(|x| {
            let seen = views
                .iter()
                .zip(&sizes)
                .enumerate()
                .filter(|(_, (v, &(w, h)))| {
                    let xc = v.extrinsic.fixed_view::<3, 3>(0, 0) * x
                        + v.extrinsic.fixed_view::<3, 1>(0, 3);
                    let d = v.depth;
                    if !(xc[2] >= d.depth_min && xc[2] <= d.depth_max.unwrap_or(f64::INFINITY)) {
                        return false;
                    }
                    let p = v.intrinsic * xc;
                    let (u, vv) = (p[0] / p[2], p[1] / p[2]);
                    u >= -0.5 && vv >= -0.5 && u <= w as f64 - 0.5 && vv <= h as f64 - 0.5
                })
                .map(|(i, _)| i)
                .collect();
            (x, seen)
        })
        .collect();
    let centers: Vec<Vector3<f64>> = views.iter().map(|v| v.center()).collect();
    let pair = rank_views(&centers, &points, config.max_sources);
    Ok(ImportedScene {
        views,
        pair,
        skipped: Vec::new(),
    })
}
