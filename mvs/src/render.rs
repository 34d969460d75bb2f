//! A picture of a point cloud from a camera: z-buffered square splats.
//!
//! Each point is projected with `K [R t]` (pixel centres at integers; the
//! point lands in pixel `(⌊u + ½⌋, ⌊v + ½⌋)`), and paints its colour into the
//! `(2r + 1)²` square around that pixel wherever it is nearer than what the
//! pixel already holds (strictly: of equal depths the first point wins, so
//! the picture does not depend on anything but the point order). Points
//! behind the camera or outside the picture are skipped; uncovered pixels
//! keep the background. The radius is clamped to the picture's diagonal
//! ([`max_splat`]) and the work is O(points + pixels) whatever the radius
//! ([`render_cloud`]).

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

/// What [`render_cloud`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RenderStats {
    /// Points whose pixel lies in the picture (in front of the camera).
    pub landed: usize,
    /// Pixels painted (not background).
    pub painted: usize,
    /// The splat radius used: the one asked for, clamped to
    /// [`max_splat`] of the picture.
    pub splat: usize,
}

/// What [`render_cloud`] holds per pixel at its peak, in bytes.
pub const RENDER_BYTES_PER_PIXEL: u64 = 16 + 3 + 3;

/// The largest useful splat radius of an `h × w` picture: its diagonal
/// (rounded up); a larger square covers nothing more.
pub fn max_splat(h: usize, w: usize) -> usize {
    (h as f64).hypot(w as f64).ceil() as usize
}

/// A pixel's winner: the depth and index of the point painted there
/// (`usize::MAX`: none). Ordered by depth, then by index, so the nearest
/// point wins and of equal depths the first one.
type Winner = (f64, usize);

const NOBODY: Winner = (f64::INFINITY, usize::MAX);

fn wins(a: Winner, b: Winner) -> bool {
    a.0 < b.0 || (a.0 == b.0 && a.1 <= b.1)
}

/// `out[i]` = the winner of `src[i − r ..= i + r]` (clipped to the line):
/// a monotone queue, so O(n) whatever `r`.
fn window_winner(
    src: &[Winner],
    r: usize,
    out: &mut [Winner],
    queue: &mut std::collections::VecDeque<usize>,
) {
    let n = src.len();
    queue.clear();
    let mut next = 0;
    for (i, slot) in out.iter_mut().enumerate().take(n) {
        let hi = i.saturating_add(r).min(n - 1);
        while next <= hi {
            while queue.back().is_some_and(|&b| wins(src[next], src[b])) {
                queue.pop_back();
            }
            queue.push_back(next);
            next += 1;
        }
        let lo = i.saturating_sub(r);
        while queue.front().is_some_and(|&f| f < lo) {
            queue.pop_front();
        }
        *slot = queue.front().map_or(NOBODY, |&f| src[f]);
    }
}

/// The cloud seen from camera `(k, e)` (module docs), and what was drawn.
///
/// Painting each point's square directly costs `(2r + 1)²` per point (a
/// `--splat 3000` on 30k points ran for minutes). The same picture comes
/// from two passes: the nearest point of every pixel (`r = 0`), then the
/// winner over each pixel's `(2r + 1)²` window, which is separable (rows,
/// then columns) and O(pixels) per pass whatever `r`: a pixel's winner is
/// the nearest of the points whose square covers it, i.e. of the points
/// landing in the window around it.
pub fn render_cloud(
    cloud: &PointCloud,
    k: &Matrix3<f64>,
    e: &Matrix4<f64>,
    config: RenderConfig,
) -> Result<(Picture, RenderStats)> {
    let (h, w) = (config.height, config.width);
    if h == 0 || w == 0 || h.saturating_mul(w) > 1 << 28 {
        return Err(MvsError::invalid(
            "size",
            format!("cannot render {h} x {w}"),
        ));
    }
    // The winner per pixel (16 bytes), the RGB picture and its PNG encoding
    // (3 each): planned before anything is allocated.
    let pixels = (h as u64).saturating_mul(w as u64);
    crate::check::fits_in_memory(
        "--size",
        &format!("rendering {h} x {w}"),
        pixels.checked_mul(RENDER_BYTES_PER_PIXEL),
    )?;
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
    let r = config.splat.min(max_splat(h, w));
    // 1. The nearest point of every pixel (strictly nearer replaces).
    let mut best = vec![NOBODY; h * w];
    let mut landed = 0;
    for (i, &p) in cloud.points.iter().enumerate() {
        let Some((x, y, z)) = project_pixel(k, e, h, w, p) else {
            continue;
        };
        landed += 1;
        let j = y * w + x;
        if z < best[j].0 {
            best[j] = (z, i);
        }
    }
    // 2. The winner over each pixel's window: rows, then columns.
    if r > 0 {
        let mut queue = std::collections::VecDeque::new();
        let mut line = vec![NOBODY; w.max(h)];
        let mut col = vec![NOBODY; h];
        for row in best.chunks_mut(w) {
            window_winner(row, r, &mut line[..w], &mut queue);
            row.copy_from_slice(&line[..w]);
        }
        for x in 0..w {
            for y in 0..h {
                col[y] = best[y * w + x];
            }
            window_winner(&col, r, &mut line[..h], &mut queue);
            for y in 0..h {
                best[y * w + x] = line[y];
            }
        }
    }
    let mut rgb = Vec::with_capacity(h * w * 3);
    let mut painted = 0;
    for &(_, i) in &best {
        let colour = if i == usize::MAX {
            config.background
        } else {
            painted += 1;
            cloud.colors.get(i).copied().unwrap_or([255, 255, 255])
        };
        rgb.extend_from_slice(&colour);
    }
    Ok((
        Picture {
            height: h,
            width: w,
            rgb,
        },
        RenderStats {
            landed,
            painted,
            splat: r,
        },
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
/// `splat` px; and what was drawn.
pub fn render_from_view(
    cloud: &PointCloud,
    view_dir: &Path,
    id: usize,
    splat: usize,
) -> Result<(Picture, RenderStats)> {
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
        let (pic, stats) = render_cloud(&cloud, &k, &e, config).unwrap();
        // Both in-picture points land on pixel (15, 6): one pixel painted.
        assert_eq!((stats.landed, stats.painted, stats.splat), (2, 1, 0));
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

    /// The naive painter: every point's clipped square, strictly nearer wins.
    fn naive(cloud: &PointCloud, k: &Matrix3<f64>, e: &Matrix4<f64>, c: RenderConfig) -> Vec<u8> {
        let (h, w, r) = (c.height, c.width, c.splat as i64);
        let mut z_buf = vec![f64::INFINITY; h * w];
        let mut rgb: Vec<u8> = c
            .background
            .iter()
            .copied()
            .cycle()
            .take(h * w * 3)
            .collect();
        for (i, &p) in cloud.points.iter().enumerate() {
            let Some((x, y, z)) = project_pixel(k, e, h, w, p) else {
                continue;
            };
            for yy in (y as i64 - r).max(0)..=(y as i64 + r).min(h as i64 - 1) {
                for xx in (x as i64 - r).max(0)..=(x as i64 + r).min(w as i64 - 1) {
                    let j = yy as usize * w + xx as usize;
                    if z < z_buf[j] {
                        z_buf[j] = z;
                        rgb[3 * j..3 * j + 3].copy_from_slice(&cloud.colors[i]);
                    }
                }
            }
        }
        rgb
    }

    #[test]
    fn window_passes_match_the_naive_painter_and_huge_splats_paint() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let k = Matrix3::new(40.0, 0.0, 11.0, 0.0, 40.0, 6.5, 0.0, 0.0, 1.0);
        let e = Matrix4::identity();
        let n = 60;
        let cloud = PointCloud {
            // Depths from a few values, so equal depths (first wins) occur.
            points: (0..n)
                .map(|_| {
                    let z = [1.0f32, 2.0, 3.0][rng.gen_range(0..3)];
                    [
                        rng.gen_range(-0.4..0.4) * z,
                        rng.gen_range(-0.3..0.3) * z,
                        z,
                    ]
                })
                .collect(),
            colors: (0..n)
                .map(|i| [i as u8, 3 * i as u8, 255 - i as u8])
                .collect(),
        };
        for splat in [0, 1, 2, 3, 7, 30] {
            let c = RenderConfig {
                height: 13,
                width: 23,
                splat,
                background: [1, 2, 3],
            };
            let (pic, stats) = render_cloud(&cloud, &k, &e, c).unwrap();
            assert_eq!(pic.rgb, naive(&cloud, &k, &e, c), "splat {splat}");
            assert_eq!(stats.splat, splat.min(max_splat(13, 23)));
        }
        // A radius that wrapped before (usize::MAX as isize = -1) paints everything.
        let c = RenderConfig {
            height: 13,
            width: 23,
            splat: usize::MAX,
            background: [1, 2, 3],
        };
        let (_, stats) = render_cloud(&cloud, &k, &e, c).unwrap();
        assert_eq!((stats.painted, stats.splat), (13 * 23, 27));
    }
}
