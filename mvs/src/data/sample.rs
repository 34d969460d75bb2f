//! The network-ready [`Sample`] and how loaders assemble it.

use super::resize::nearest_every_nth;
use crate::error::{MvsError, Result};
use nalgebra::{Matrix3, Matrix4};
use std::path::Path;
use tensor::Tensor;

/// Ground truth of the reference view, per stage (coarse → fine):
/// stage `s` is `[H / 4, H / 2, H][s] × [W / 4, W / 2, W][s]`.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundTruth {
    /// Depth in dataset units; 0 where unknown.
    pub depth: [Tensor; 3],
    /// 1.0 = supervised pixel, 0.0 = not.
    pub mask: [Tensor; 3],
}

impl GroundTruth {
    /// Stage maps from `[H, W]` depth and mask maps at the network input
    /// size, by the nearest "every n-th" rule (SPEC §7.2 step 3):
    /// stage 1 = `in[4i, 4j]`, stage 2 = `in[2i, 2j]`, stage 3 = as is.
    /// Maps of another size are resampled by the same rule to
    /// `(⌊H/4⌋, ⌊W/4⌋)`, `(⌊H/2⌋, ⌊W/2⌋)`, `(H, W)`.
    pub fn from_maps(depth: &Tensor, mask: &Tensor, height: usize, width: usize) -> Result<Self> {
        if depth.shape() != mask.shape() {
            return Err(MvsError::invalid(
                "mask",
                format!(
                    "depth map {:?} and mask {:?} differ in shape",
                    depth.shape(),
                    mask.shape()
                ),
            ));
        }
        let sizes = stage_sizes(height, width);
        let stage = |map: &Tensor, s: usize| nearest_every_nth(map, sizes[s].0, sizes[s].1);
        Ok(GroundTruth {
            depth: [stage(depth, 0)?, stage(depth, 1)?, stage(depth, 2)?],
            mask: [stage(mask, 0)?, stage(mask, 1)?, stage(mask, 2)?],
        })
    }
}

/// `(h_s, w_s)` of the three stages for network input `H × W`.
pub fn stage_sizes(height: usize, width: usize) -> [(usize, usize); 3] {
    [
        (height / 4, width / 4),
        (height / 2, width / 2),
        (height, width),
    ]
}

/// One multi-view sample, reference view first.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// `[N, 3, H, W]`, RGB in `[0, 1]`.
    pub images: Tensor,
    /// Per stage (coarse → fine) `[N, 2, 4, 4]` (SPEC §4.1): `[v, 0]` = the
    /// extrinsic, `[v, 1, 0..3, 0..3]` = the stage intrinsic, zeros elsewhere.
    pub proj: [Tensor; 3],
    /// `[L]` depth hypothesis list (only its endpoints drive the network).
    pub depth_values: Tensor,
    /// Reference-view ground truth, when the layout has it.
    pub gt: Option<GroundTruth>,
    /// View ids, reference first, in the order of `images` / `proj`.
    pub view_ids: Vec<usize>,
    /// Scan / scene name.
    pub scene: String,
    /// DTU lighting index, for layouts that have one.
    pub light: Option<usize>,
}

impl Sample {
    /// Network input height and width.
    pub fn size(&self) -> (usize, usize) {
        let s = self.images.shape();
        (s[2], s[3])
    }

    /// The reference view's extrinsic and stage-3 intrinsic (the camera
    /// written next to the depth map at test time, SPEC §8.4).
    pub fn reference_camera(&self) -> Result<(Matrix4<f64>, Matrix3<f64>)> {
        let proj = &self.proj[2];
        if proj.rank() != 4 || proj.shape()[0] == 0 || proj.shape()[1..] != [2, 4, 4] {
            return Err(MvsError::invalid(
                "proj",
                format!("expected [N >= 1, 2, 4, 4], got {:?}", proj.shape()),
            ));
        }
        let p = &proj.data()[..32];
        let e = Matrix4::from_fn(|r, c| p[r * 4 + c] as f64);
        let k = Matrix3::from_fn(|r, c| p[16 + r * 4 + c] as f64);
        Ok((e, k))
    }

    /// The `height × width` window at (`top`, `left`) of every view, with the
    /// cameras and ground truth that go with it: stage `s` (scale
    /// `f = 4, 2, 1`) keeps GT pixels `[top/f + i, left/f + j]` and its
    /// intrinsic's principal point moves by `(−left/f, −top/f)`, so every
    /// pixel keeps its ray. `top`, `left` must be multiples of 4 (the stage-1
    /// GT grid), `height`, `width` positive multiples of 32.
    pub fn crop(&self, top: usize, left: usize, height: usize, width: usize) -> Result<Sample> {
        let &[n, c, h, w] = self.images.shape() else {
            return Err(MvsError::invalid(
                "images",
                format!("expected [N, 3, H, W], got {:?}", self.images.shape()),
            ));
        };
        if [top, left].iter().any(|&o| o % 4 != 0) {
            return Err(MvsError::invalid(
                "crop",
                format!("offsets must be multiples of 4, got top {top}, left {left}"),
            ));
        }
        if [height, width].iter().any(|&d| d == 0 || d % 32 != 0) {
            return Err(MvsError::invalid(
                "crop",
                format!("size must be positive multiples of 32, got {height}x{width}"),
            ));
        }
        if top + height > h || left + width > w {
            return Err(MvsError::invalid(
                "crop",
                format!("a {height}x{width} window at ({top}, {left}) exceeds the {h}x{w} images"),
            ));
        }
        let src = self.images.data();
        let mut images = Vec::with_capacity(n * c * height * width);
        for plane in 0..n * c {
            for y in top..top + height {
                let row = (plane * h + y) * w;
                images.extend_from_slice(&src[row + left..row + left + width]);
            }
        }
        let mut proj = self.proj.clone();
        for (s, p) in proj.iter_mut().enumerate() {
            let f = super::super::model::STAGE_SCALE[s] as f32;
            let pn = p.shape()[0];
            let data = p.data_mut();
            for v in 0..pn {
                // K sits at [v, 1, 0..3, 0..3]: c_x at (0, 2), c_y at (1, 2).
                data[v * 32 + 16 + 2] -= left as f32 / f;
                data[v * 32 + 16 + 4 + 2] -= top as f32 / f;
            }
        }
        let gt = match &self.gt {
            None => None,
            Some(gt) => {
                let sizes = stage_sizes(height, width);
                let window = |m: &Tensor, s: usize| {
                    let f = super::super::model::STAGE_SCALE[s];
                    super::resize::crop(m, top / f, left / f, sizes[s].0, sizes[s].1)
                };
                Some(GroundTruth {
                    depth: [
                        window(&gt.depth[0], 0)?,
                        window(&gt.depth[1], 1)?,
                        window(&gt.depth[2], 2)?,
                    ],
                    mask: [
                        window(&gt.mask[0], 0)?,
                        window(&gt.mask[1], 1)?,
                        window(&gt.mask[2], 2)?,
                    ],
                })
            }
        };
        Ok(Sample {
            images: Tensor::from_vec(&[n, c, height, width], images)?,
            proj,
            depth_values: self.depth_values.clone(),
            gt,
            view_ids: self.view_ids.clone(),
            scene: self.scene.clone(),
            light: self.light,
        })
    }
}

/// Every source image must have the reference's shape (the first view
/// prepared); the error names the image file and both shapes.
pub(crate) fn check_same_size(views: &[PreparedView], image: &Tensor, path: &Path) -> Result<()> {
    match views.first() {
        Some(first) if first.image.shape() != image.shape() => Err(MvsError::dataset(
            path,
            format!(
                "image is {:?}, the reference image {:?}",
                image.shape(),
                first.image.shape()
            ),
        )),
        _ => Ok(()),
    }
}

/// One view as a loader prepared it.
pub(crate) struct PreparedView {
    /// `[3, H, W]`.
    pub image: Tensor,
    pub extrinsic: Matrix4<f64>,
    /// Stage-1 intrinsic in f32, exactly as the reference computes it in
    /// float32 NumPy; stages 2 and 3 multiply rows 0–1 by 2 and 4 (exact).
    pub k_stage1: [[f32; 3]; 3],
}

/// `K` cast to f32 (the reference reads camera files as float32).
pub(crate) fn k_f32(k: &Matrix3<f64>) -> [[f32; 3]; 3] {
    let mut out = [[0f32; 3]; 3];
    for (r, row) in out.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = k[(r, c)] as f32;
        }
    }
    out
}

/// Multiplies rows 0–1 of `k` by `(sx, sy)` in f32.
pub(crate) fn scale_k(mut k: [[f32; 3]; 3], sx: f32, sy: f32) -> [[f32; 3]; 3] {
    for v in &mut k[0] {
        *v *= sx;
    }
    for v in &mut k[1] {
        *v *= sy;
    }
    k
}

/// Stacks the views into a [`Sample`]. All images must share one size.
pub(crate) fn assemble(
    views: Vec<PreparedView>,
    depth_values: Vec<f32>,
    gt: Option<GroundTruth>,
    view_ids: Vec<usize>,
    scene: String,
    light: Option<usize>,
) -> Result<Sample> {
    let n = views.len();
    let (h, w) = match views.first().map(|v| v.image.shape()) {
        Some(&[3, h, w]) => (h, w),
        _ => {
            return Err(MvsError::invalid(
                "views",
                "a sample needs at least one [3, H, W] view",
            ))
        }
    };
    let mut images = Vec::with_capacity(n * 3 * h * w);
    let mut proj: [Vec<f32>; 3] = Default::default();
    for (i, v) in views.iter().enumerate() {
        if v.image.shape() != [3, h, w] {
            return Err(MvsError::invalid(
                "views",
                format!(
                    "view {} has image shape {:?}, the reference {:?}",
                    view_ids.get(i).copied().unwrap_or(i),
                    v.image.shape(),
                    [3, h, w]
                ),
            ));
        }
        images.extend_from_slice(v.image.data());
        for (s, factor) in [1f32, 2.0, 4.0].into_iter().enumerate() {
            let k = scale_k(v.k_stage1, factor, factor);
            let p = &mut proj[s];
            for r in 0..4 {
                for c in 0..4 {
                    p.push(v.extrinsic[(r, c)] as f32);
                }
            }
            // P[1] = [K 0; 0 0 0 0]: the stage intrinsic, zeros elsewhere.
            for row in k {
                p.extend_from_slice(&[row[0], row[1], row[2], 0.0]);
            }
            p.extend_from_slice(&[0.0; 4]);
        }
    }
    let [p1, p2, p3] = proj;
    let l = depth_values.len();
    Ok(Sample {
        images: Tensor::from_vec(&[n, 3, h, w], images)?,
        proj: [
            Tensor::from_vec(&[n, 2, 4, 4], p1)?,
            Tensor::from_vec(&[n, 2, 4, 4], p2)?,
            Tensor::from_vec(&[n, 2, 4, 4], p3)?,
        ],
        depth_values: Tensor::from_vec(&[l], depth_values)?,
        gt,
        view_ids,
        scene,
        light,
    })
}
