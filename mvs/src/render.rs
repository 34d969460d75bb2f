//! A picture of a point cloud from a camera: z-buffered square splats.
//!
//! Each point is projected with `K [R t]` (pixel centres at integers; the
//! point lands in pixel `(⌊u + ½⌋, ⌊v + ½⌋)`), and paints its colour into the
//! `(2r + 1)²` square around that pixel wherever it is nearer than what the
//! pixel already holds (strictly: of equal depths the first point wins, so
//! the picture does not depend on anything but the point order). Points
//! behind the camera are skipped; uncovered pixels keep the background.

use crate::error::{MvsError, Result};
use crate::eval::silhouette::project_pixel;
use crate::io::cam::read_cam;
use crate::io::ply::PointCloud;
use crate::viz::Picture;
use nalgebra::{Matrix3, Matrix4};
use std::path::Path;

/// Settings of [`render_cloud`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderConfig {
    pub height: usize,
    pub width: usize,
    /// Splat radius `r` in pixels (0 = one pixel per point).
    pub splat: usize,
    pub background: [u8; 3],
}

/// The cloud seen from camera `(k, e)` (module docs), and how many points
/// landed in the image.
pub fn render_cloud(
    cloud: &PointCloud,
    k: &Matrix3<f64>,
    e: &Matrix4<f64>,
    config: RenderConfig,
) -> Result<(Picture, usize)> {
    let (h, w) = (config.height, config.width);
    if h == 0 || w == 0 || h.saturating_mul(w) > 1 << 28 {
        return Err(MvsError::invalid(
            "size",
            format!("cannot render {h} x {w}"),
        ));
    }
    if !cloud.colors.is_empty() && cloud.colors.len() != cloud.points.len() {
        return Err(MvsError::invalid(
            "cloud",
            format!(
                "{} colours for {} points",
                cloud.colors.len(),
                cloud.points.len()
            ),
        ));
    }
    let mut zbuf = vec![f64::INFINITY; h * w];
    let mut rgb: Vec<u8> = config
        .background
        .iter()
        .copied()
        .cycle()
        .take(h * w * 3)
        .collect();
    let r = config.splat as isize;
    let mut landed = 0;
    for (i, &p) in cloud.points.iter().enumerate() {
        let Some((x, y, z)) = project_pixel(k, e, h, w, p) else {
            continue;
        };
        landed += 1;
        let colour = cloud.colors.get(i).copied().unwrap_or([255, 255, 255]);
        for dy in -r..=r {
            for dx in -r..=r {
                let (xx, yy) = (x as isize + dx, y as isize + dy);
                if xx < 0 || yy < 0 || xx as usize >= w || yy as usize >= h {
                    continue;
                }
                let j = yy as usize * w + xx as usize;
                if z < zbuf[j] {
                    zbuf[j] = z;
                    rgb[3 * j..3 * j + 3].copy_from_slice(&colour);
                }
            }
        }
    }
    Ok((
        Picture {
            height: h,
            width: w,
            rgb,
        },
        landed,
    ))
}

/// The size of the image of the view whose camera is `cam_path`
/// (`…/cams/{id}_cam.txt` → `…/images/{id}.{jpg,png,jpeg}`), as in the test
/// layout and the output of `lamvs infer`.
pub fn image_size_beside(cam_path: &Path) -> Result<(usize, usize)> {
    let stem = cam_path
        .file_name()
        .and_then(|n| n.to_str())
        .and_then(|n| n.strip_suffix("_cam.txt"));
    let dir = cam_path.parent().and_then(|p| p.parent());
    if let (Some(stem), Some(dir)) = (stem, dir) {
        for ext in ["jpg", "png", "jpeg"] {
            let p = dir.join("images").join(format!("{stem}.{ext}"));
            if p.is_file() {
                let (h, w, _) = crate::io::image::read_rgb8(&p)?;
                return Ok((h, w));
            }
        }
    }
    Err(MvsError::dataset(
        cam_path,
        "no image beside the camera (expected ../images/{id}.jpg or .png); pass --size HxW",
    ))
}

/// `cloud` seen from reference view `id`'s camera as `lamvs infer` wrote it
/// under `view_dir` (`cams/{id}_cam.txt`, K at the network size; the picture
/// has the size of `images/{id}.jpg`), black background, splat radius
/// `splat` px; and how many points landed in the picture.
pub fn render_from_view(
    cloud: &PointCloud,
    view_dir: &Path,
    id: usize,
    splat: usize,
) -> Result<(Picture, usize)> {
    let cam_path = crate::fusion::ViewFiles::new(view_dir, id).cam;
    let cam = read_cam(&cam_path)?;
    let (height, width) = image_size_beside(&cam_path)?;
    render_cloud(
        cloud,
        &cam.intrinsic,
        &cam.extrinsic,
        RenderConfig {
            height,
            width,
            splat,
            background: [0, 0, 0],
        },
    )
}

/// The reference image `lamvs infer` wrote for view `id` under `view_dir`
/// (`images/{id}.jpg`, the network's input size).
pub fn reference_picture(view_dir: &Path, id: usize) -> Result<Picture> {
    let (height, width, rgb) =
        crate::io::image::read_rgb8(&crate::fusion::ViewFiles::new(view_dir, id).image)?;
    Ok(Picture { height, width, rgb })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn known_point_lands_at_known_pixel_and_nearer_wins() {
        let k = Matrix3::new(100.0, 0.0, 10.0, 0.0, 100.0, 8.0, 0.0, 0.0, 1.0);
        let e = Matrix4::identity();
        // (0.05, -0.02, 1) → u = 15, v = 6. A farther red point behind a nearer green one.
        let cloud = PointCloud {
            points: vec![[0.10, -0.04, 2.0], [0.05, -0.02, 1.0], [0.0, 0.0, -1.0]],
            colors: vec![[255, 0, 0], [0, 255, 0], [0, 0, 255]],
        };
        let config = RenderConfig {
            height: 16,
            width: 20,
            splat: 0,
            background: [9, 9, 9],
        };
        let (pic, landed) = render_cloud(&cloud, &k, &e, config).unwrap();
        assert_eq!(landed, 2);
        let px = |x: usize, y: usize| &pic.rgb[3 * (y * 20 + x)..3 * (y * 20 + x) + 3];
        assert_eq!(px(15, 6), &[0, 255, 0]);
        assert_eq!(px(14, 6), &[9, 9, 9]);
        // Reversed order: the nearer point still wins.
        let rev = PointCloud {
            points: cloud.points.iter().rev().copied().collect(),
            colors: cloud.colors.iter().rev().copied().collect(),
        };
        let (pic2, _) = render_cloud(&rev, &k, &e, RenderConfig { splat: 1, ..config }).unwrap();
        let px2 = |x: usize, y: usize| pic2.rgb[3 * (y * 20 + x) + 1];
        assert_eq!(px2(15, 6), 255);
        assert_eq!(px2(14, 5), 255);
        assert_eq!(px2(13, 6), 9);
    }
}
