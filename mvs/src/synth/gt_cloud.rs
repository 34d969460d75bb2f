//! The ground-truth point cloud of a synthetic scene, so a fused cloud can
//! be scored end to end (`lamvs eval cloud … --gt test/scanK/gt_points.ply`).
//!
//! Rule: every valid GT pixel (a surface hit with depth in the valid range,
//! the test layout's mask) of every view, back-projected along its pixel-centre
//! ray (`X = C + d · R^T K^{-1} [x, y, 1]`, exact f64), visited view by view and
//! row-major; a point is kept only if no earlier point fell in its voxel of
//! edge `interval · interval_scale / 4` (a quarter hypothesis interval, 0.66
//! on the DTU-like default), so overlapping views do not stack duplicates.

use super::geometry::camera_ray;
use super::{SynthConfig, SynthScene};
use crate::error::Result;
use crate::eval::grid::voxel_key;
use crate::io::ply::{write_ply, PlyFormat, PointCloud};
use std::collections::HashSet;
use std::path::Path;

/// The GT surface samples of `scene` (module docs), without colours.
pub fn gt_points(scene: &SynthScene, config: &SynthConfig) -> Result<PointCloud> {
    let voxel = config.depth_interval * config.interval_scale / 4.0;
    let (h, w) = (scene.height, scene.width);
    let mut seen = HashSet::new();
    let mut cloud = PointCloud::default();
    for (v, cam) in scene.cameras.iter().enumerate() {
        let depth = scene.render_depth(v, &cam.intrinsic, h, w)?;
        for y in 0..h {
            for x in 0..w {
                let d = depth[y * w + x];
                if !(d > 0.0 && scene.in_range(d)) {
                    continue;
                }
                let ray = camera_ray(cam, &cam.intrinsic, x as f64, y as f64);
                let p = ray.origin + ray.dir * d;
                let p = [p.x as f32, p.y as f32, p.z as f32];
                if seen.insert(voxel_key(p, voxel)) {
                    cloud.points.push(p);
                }
            }
        }
    }
    Ok(cloud)
}

/// Writes [`gt_points`] as a binary PLY at `path`.
pub fn write_gt_points(scene: &SynthScene, config: &SynthConfig, path: &Path) -> Result<()> {
    write_ply(
        path,
        &gt_points(scene, config)?,
        PlyFormat::BinaryLittleEndian,
    )
}
