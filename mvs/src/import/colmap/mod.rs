//! COLMAP sparse models (TEXT and BIN), as `colmap mapper` /
//! `model_converter` write them (COLMAP's `doc/format.rst`; binary layouts of
//! `colmap/scene/reconstruction_io_binary.cc`).
//!
//! ```text
//! cameras.txt   CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]
//! images.txt    IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME      (cam_from_world)
//!               X Y POINT3D_ID …                                  (-1 = no point)
//! points3D.txt  POINT3D_ID X Y Z R G B ERROR (IMAGE_ID POINT2D_IDX)…
//!
//! cameras.bin   u64 n; n × { u32 id, i32 model, u64 width, u64 height, f64 params[k] }
//! images.bin    u64 n; n × { u32 id, f64 q[4], f64 t[3], u32 camera_id, name\0,
//!                            u64 m, m × { f64 x, f64 y, u64 point3D_id (u64::MAX = none) } }
//! points3D.bin  u64 n; n × { u64 id, f64 xyz[3], u8 rgb[3], f64 error,
//!                            u64 len, len × { u32 image_id, u32 point2D_idx } }
//! ```
//!
//! All little-endian. COLMAP 4's `frames.*` and `rigs.*` are tolerated and
//! not read: every registered image's `cam_from_world` is already in
//! `images.*` (COLMAP composes the rig and frame poses when writing it).
//! Every count in a BIN file is bounded by the bytes left before anything is
//! allocated, so truncated or corrupt files are errors, not panics.
//!
//! Camera models read: `SIMPLE_PINHOLE (f, cx, cy)`, `PINHOLE (fx, fy, cx,
//! cy)`, `SIMPLE_RADIAL (f, cx, cy, k)`, `RADIAL (f, cx, cy, k1, k2)`,
//! `OPENCV (fx, fy, cx, cy, k1, k2, p1, p2)`. COLMAP's pixel coordinates put
//! the centre of the top-left pixel at (0.5, 0.5); MVSNet's (and OpenCV's) at
//! (0, 0): see [`Camera::pinhole_k`].

use crate::error::{MvsError, Result};
use nalgebra::{Matrix3, Matrix4, Quaternion, UnitQuaternion, Vector3};
use std::collections::BTreeMap;
use std::path::Path;

mod binary;
mod text;
use binary::{read_cameras_binary, read_images_binary, read_points_binary};
use text::{read_cameras_text, read_images_text, read_points_text};

/// The camera models read (COLMAP model ids 0–4).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CameraModel {
    SimplePinhole,
    Pinhole,
    SimpleRadial,
    Radial,
    Opencv,
}

/// COLMAP's model names by id, for messages about models not read here.
const MODEL_NAMES: [&str; 11] = [
    "SIMPLE_PINHOLE",
    "PINHOLE",
    "SIMPLE_RADIAL",
    "RADIAL",
    "OPENCV",
    "OPENCV_FISHEYE",
    "FULL_OPENCV",
    "FOV",
    "SIMPLE_RADIAL_FISHEYE",
    "RADIAL_FISHEYE",
    "THIN_PRISM_FISHEYE",
];

impl CameraModel {
    fn from_name(name: &str) -> Option<Self> {
        Some(match name {
            "SIMPLE_PINHOLE" => CameraModel::SimplePinhole,
            "PINHOLE" => CameraModel::Pinhole,
            "SIMPLE_RADIAL" => CameraModel::SimpleRadial,
            "RADIAL" => CameraModel::Radial,
            "OPENCV" => CameraModel::Opencv,
            _ => return None,
        })
    }

    fn from_id(id: i32) -> Option<Self> {
        usize::try_from(id)
            .ok()
            .and_then(|i| MODEL_NAMES.get(i))
            .and_then(|n| Self::from_name(n))
    }

    /// COLMAP's name.
    pub fn name(self) -> &'static str {
        MODEL_NAMES[self.id() as usize]
    }

    /// COLMAP's model id.
    pub fn id(self) -> i32 {
        match self {
            CameraModel::SimplePinhole => 0,
            CameraModel::Pinhole => 1,
            CameraModel::SimpleRadial => 2,
            CameraModel::Radial => 3,
            CameraModel::Opencv => 4,
        }
    }

    /// Number of parameters.
    pub fn num_params(self) -> usize {
        match self {
            CameraModel::SimplePinhole => 3,
            CameraModel::Pinhole | CameraModel::SimpleRadial => 4,
            CameraModel::Radial => 5,
            CameraModel::Opencv => 8,
        }
    }
}

fn unsupported_model(name: &str) -> String {
    format!(
        "camera model {name} is not supported (supported: SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, \
         RADIAL, OPENCV; undistort other models with `colmap image_undistorter` first)"
    )
}

/// One camera (intrinsics shared by images).
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    pub id: u32,
    pub model: CameraModel,
    pub width: usize,
    pub height: usize,
    pub params: Vec<f64>,
}

impl Camera {
    /// `(fx, fy, cx, cy)` in COLMAP's pixel convention.
    pub fn focal_center(&self) -> (f64, f64, f64, f64) {
        let p = &self.params;
        match self.model {
            CameraModel::SimplePinhole | CameraModel::SimpleRadial | CameraModel::Radial => {
                (p[0], p[0], p[1], p[2])
            }
            CameraModel::Pinhole | CameraModel::Opencv => (p[0], p[1], p[2], p[3]),
        }
    }

    /// True when the model has no distortion terms (or all are zero).
    pub fn is_pinhole(&self) -> bool {
        let p = &self.params;
        match self.model {
            CameraModel::SimplePinhole | CameraModel::Pinhole => true,
            CameraModel::SimpleRadial => p[3] == 0.0,
            CameraModel::Radial => p[3] == 0.0 && p[4] == 0.0,
            CameraModel::Opencv => p[4..8].iter().all(|&v| v == 0.0),
        }
    }

    /// The pinhole `K` of the undistorted image in the MVSNet convention.
    ///
    /// COLMAP's pixel `(u, v)` has the top-left pixel's centre at `(0.5, 0.5)`
    /// and MVSNet's at `(0, 0)`: `u_mvsnet = u_colmap − 0.5`, so the
    /// principal point moves by −0.5 on both axes and the focal lengths stay:
    /// `K = [fx 0 cx−0.5; 0 fy cy−0.5; 0 0 1]`.
    pub fn pinhole_k(&self) -> Matrix3<f64> {
        let (fx, fy, cx, cy) = self.focal_center();
        Matrix3::new(fx, 0.0, cx - 0.5, 0.0, fy, cy - 0.5, 0.0, 0.0, 1.0)
    }

    /// COLMAP's distortion of normalised image coordinates `(x, y)`
    /// (`colmap/sensor/models.h`, `Distortion`): with `r² = x² + y²`,
    ///
    /// * SIMPLE_RADIAL: `(x, y)·(1 + k r²)`
    /// * RADIAL: `(x, y)·(1 + k1 r² + k2 r⁴)`
    /// * OPENCV: `x·(1 + k1 r² + k2 r⁴) + 2 p1 x y + p2 (r² + 2x²)`,
    ///   `y·(1 + k1 r² + k2 r⁴) + 2 p2 x y + p1 (r² + 2y²)`
    ///
    /// and the identity for the pinhole models.
    pub fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        let p = &self.params;
        let r2 = x * x + y * y;
        match self.model {
            CameraModel::SimplePinhole | CameraModel::Pinhole => (x, y),
            CameraModel::SimpleRadial => {
                let s = 1.0 + p[3] * r2;
                (x * s, y * s)
            }
            CameraModel::Radial => {
                let s = 1.0 + p[3] * r2 + p[4] * r2 * r2;
                (x * s, y * s)
            }
            CameraModel::Opencv => {
                let (k1, k2, p1, p2) = (p[4], p[5], p[6], p[7]);
                let s = 1.0 + k1 * r2 + k2 * r2 * r2;
                (
                    x * s + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
                    y * s + 2.0 * p2 * x * y + p1 * (r2 + 2.0 * y * y),
                )
            }
        }
    }

    /// Undistorts an interleaved 8-bit RGB image of this camera to the
    /// pinhole camera [`Camera::pinhole_k`] of the same size.
    ///
    /// For every output pixel centre `(u, v)` (COLMAP convention: `u = j + 0.5`)
    /// the normalised ray `x = (u − cx)/fx`, `y = (v − cy)/fy` is distorted
    /// and mapped back to the source pixel `(fx·x_d + cx, fy·y_d + cy)`, which
    /// is sampled bilinearly between pixel centres (source index `u − 0.5`).
    /// Positions outside the source image are black. The channel values are
    /// rounded to the nearest 8-bit level.
    pub fn undistort_rgb8(&self, rgb: &[u8]) -> Result<Vec<u8>> {
        let (w, h) = (self.width, self.height);
        if rgb.len() != w * h * 3 {
            return Err(MvsError::invalid(
                "rgb",
                format!(
                    "{} bytes for camera {}'s {w} x {h} RGB image",
                    rgb.len(),
                    self.id
                ),
            ));
        }
        let (fx, fy, cx, cy) = self.focal_center();
        let mut out = vec![0u8; w * h * 3];
        for i in 0..h {
            for j in 0..w {
                let (xd, yd) = self.distort((j as f64 + 0.5 - cx) / fx, (i as f64 + 0.5 - cy) / fy);
                let (sx, sy) = (fx * xd + cx - 0.5, fy * yd + cy - 0.5);
                if let Some(px) = bilinear_rgb8(rgb, w, h, sx, sy) {
                    out[(i * w + j) * 3..(i * w + j) * 3 + 3].copy_from_slice(&px);
                }
            }
        }
        Ok(out)
    }
}

/// Bilinear sample of interleaved RGB at array position `(x, y)` (pixel
/// centres at integers); `None` outside `[0, w−1] × [0, h−1]`.
fn bilinear_rgb8(rgb: &[u8], w: usize, h: usize, x: f64, y: f64) -> Option<[u8; 3]> {
    if !(x >= 0.0 && y >= 0.0 && x <= (w - 1) as f64 && y <= (h - 1) as f64) {
        return None;
    }
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (ax, ay) = (x - x0 as f64, y - y0 as f64);
    let at = |yy: usize, xx: usize, c: usize| rgb[(yy * w + xx) * 3 + c] as f64;
    let mut px = [0u8; 3];
    for (c, v) in px.iter_mut().enumerate() {
        let top = at(y0, x0, c) * (1.0 - ax) + at(y0, x1, c) * ax;
        let bottom = at(y1, x0, c) * (1.0 - ax) + at(y1, x1, c) * ax;
        *v = (top * (1.0 - ay) + bottom * ay).round().clamp(0.0, 255.0) as u8;
    }
    Some(px)
}

/// One 2-D keypoint of an image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Point2D {
    pub x: f64,
    pub y: f64,
    /// The 3-D point it observes, if any.
    pub point3d_id: Option<u64>,
}

/// One registered image.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub id: u32,
    /// `cam_from_world` rotation as `(w, x, y, z)`.
    pub qvec: [f64; 4],
    /// `cam_from_world` translation.
    pub tvec: [f64; 3],
    pub camera_id: u32,
    pub name: String,
    pub points2d: Vec<Point2D>,
}

impl Image {
    /// World → camera `[R t; 0 0 0 1]` (`X_cam = R X_world + t`), the MVSNet
    /// extrinsic; `R` from the normalised quaternion.
    pub fn extrinsic(&self) -> Matrix4<f64> {
        let [w, x, y, z] = self.qvec;
        let r = UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)).to_rotation_matrix();
        let mut e = Matrix4::identity();
        e.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
        e.fixed_view_mut::<3, 1>(0, 3).copy_from(&Vector3::new(
            self.tvec[0],
            self.tvec[1],
            self.tvec[2],
        ));
        e
    }
}

/// One 3-D point and its track.
#[derive(Debug, Clone, PartialEq)]
pub struct Point3D {
    pub id: u64,
    pub xyz: [f64; 3],
    pub rgb: [u8; 3],
    pub error: f64,
    /// `(image_id, point2D_idx)` observations.
    pub track: Vec<(u32, u32)>,
}

/// Which files a model came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelFormat {
    Text,
    Binary,
}

/// A sparse model, each part ordered by id.
#[derive(Debug, Clone, PartialEq)]
pub struct ColmapModel {
    pub cameras: BTreeMap<u32, Camera>,
    pub images: BTreeMap<u32, Image>,
    pub points: BTreeMap<u64, Point3D>,
}

impl ColmapModel {
    /// Reads `dir`: the BIN files when all three are present (COLMAP's own
    /// preference), else the TEXT files. Checks that every image's camera and
    /// every track's image and keypoint exist.
    pub fn read(dir: &Path) -> Result<(Self, ModelFormat)> {
        let has = |n: &str| dir.join(n).is_file();
        let (model, format) = if ["cameras.bin", "images.bin", "points3D.bin"]
            .iter()
            .all(|n| has(n))
        {
            (Self::read_binary(dir)?, ModelFormat::Binary)
        } else if ["cameras.txt", "images.txt", "points3D.txt"]
            .iter()
            .all(|n| has(n))
        {
            (Self::read_text(dir)?, ModelFormat::Text)
        } else {
            return Err(MvsError::dataset(
                dir,
                "expected a COLMAP sparse model: cameras, images and points3D as .bin or .txt \
                 (e.g. sparse/0 of a COLMAP project)",
            ));
        };
        model.check(dir)?;
        Ok((model, format))
    }

    /// Reads `cameras.txt`, `images.txt`, `points3D.txt` of `dir`.
    pub fn read_text(dir: &Path) -> Result<Self> {
        Ok(ColmapModel {
            cameras: read_cameras_text(&dir.join("cameras.txt"))?,
            images: read_images_text(&dir.join("images.txt"))?,
            points: read_points_text(&dir.join("points3D.txt"))?,
        })
    }

    /// Reads `cameras.bin`, `images.bin`, `points3D.bin` of `dir`.
    pub fn read_binary(dir: &Path) -> Result<Self> {
        Ok(ColmapModel {
            cameras: read_cameras_binary(&dir.join("cameras.bin"))?,
            images: read_images_binary(&dir.join("images.bin"))?,
            points: read_points_binary(&dir.join("points3D.bin"))?,
        })
    }

    /// Cross-references: image → camera, track → image and keypoint.
    fn check(&self, dir: &Path) -> Result<()> {
        for im in self.images.values() {
            if !self.cameras.contains_key(&im.camera_id) {
                return Err(MvsError::dataset(
                    dir,
                    format!(
                        "image {} ({}) refers to camera {}, which the model does not have",
                        im.id, im.name, im.camera_id
                    ),
                ));
            }
        }
        for p in self.points.values() {
            for &(image_id, idx) in &p.track {
                let Some(im) = self.images.get(&image_id) else {
                    return Err(MvsError::dataset(
                        dir,
                        format!(
                            "point {} is observed by image {image_id}, which the model does not have",
                            p.id
                        ),
                    ));
                };
                if idx as usize >= im.points2d.len() {
                    return Err(MvsError::dataset(
                        dir,
                        format!(
                            "point {} is observed by keypoint {idx} of image {image_id}, which has {}",
                            p.id,
                            im.points2d.len()
                        ),
                    ));
                }
            }
        }
        Ok(())
    }
}

// ---------------------------------------------------------------- both formats

/// A camera record read from either format, checked: 1 to 2^20 pixels a
/// side, finite parameters and positive focal lengths; errors at `location`.
fn camera_from_parts(
    path: &Path,
    location: String,
    id: u32,
    model: CameraModel,
    width: u64,
    height: u64,
    params: Vec<f64>,
) -> Result<Camera> {
    let (w, h) = (width as usize, height as usize);
    if w == 0 || h == 0 || width > 1 << 20 || height > 1 << 20 {
        return Err(MvsError::parse(
            path,
            location,
            format!(
                "camera {id}: image size {width} x {height} (expected 1 to 2^20 pixels a side)"
            ),
        ));
    }
    let camera = Camera {
        id,
        model,
        width: w,
        height: h,
        params,
    };
    let (fx, fy, _, _) = camera.focal_center();
    if !(fx > 0.0 && fy > 0.0) || camera.params.iter().any(|v| !v.is_finite()) {
        return Err(MvsError::parse(
            path,
            location,
            format!(
                "camera {id}: parameters {:?} need finite values and positive focal lengths",
                camera.params
            ),
        ));
    }
    Ok(camera)
}

/// Adds record `id` of a model file; a second record with the same id is
/// an error at `location` naming the `kind` (camera, image, point).
fn insert_once<K: Ord + Copy + std::fmt::Display, V>(
    map: &mut BTreeMap<K, V>,
    id: K,
    value: V,
    path: &Path,
    location: String,
    kind: &str,
) -> Result<()> {
    if map.insert(id, value).is_some() {
        return Err(MvsError::parse(
            path,
            location,
            format!("{kind} {id} appears twice"),
        ));
    }
    Ok(())
}

// ---------------------------------------------------------------- to a scene

/// Settings of a COLMAP import.
#[derive(Debug, Clone, PartialEq)]
pub struct ColmapImportConfig {
    /// The depth range rule (percentiles, margin, number of intervals).
    pub depth: super::scene::DepthRule,
    /// Sources per view in `pair.txt` (≥ 1). Default 10.
    pub max_sources: usize,
}

impl Default for ColmapImportConfig {
    fn default() -> Self {
        ColmapImportConfig {
            depth: super::scene::DepthRule::default(),
            max_sources: 10,
        }
    }
}

/// What an import found besides the scene.
#[derive(Debug, Clone, PartialEq)]
pub struct ColmapImportReport {
    pub format: ModelFormat,
    pub images: usize,
    pub points: usize,
    /// Points observed by fewer than 2 distinct images: ignored.
    pub points_ignored: usize,
    /// Images that need undistortion (a distorted camera model).
    pub undistorted: usize,
}

/// Turns the model in `sparse` with images in `images` into a scene: views in
/// image-name order, extrinsics from the poses, `K` from [`Camera::pinhole_k`],
/// depth lines by the depth rule over the points each image observes, pair
/// scores over the points two views share. Images missing from the folder, or
/// whose size differs from their camera's, are an error listing them; an image
/// without a depth range is skipped and named.
pub fn colmap_scene(
    sparse: &Path,
    images: &Path,
    config: &ColmapImportConfig,
) -> Result<(super::scene::ImportedScene, ColmapImportReport)> {
    use super::scene::{image_size, image_source, rank_views, ImportedScene, SceneView};
    config.depth.validate()?;
    if config.max_sources == 0 {
        return Err(MvsError::invalid(
            "max_sources",
            "need at least 1 source per view",
        ));
    }
    let (model, format) = ColmapModel::read(sparse)?;
    let mut order: Vec<&Image> = model.images.values().collect();
    order.sort_by(|a, b| a.name.cmp(&b.name).then(a.id.cmp(&b.id)));
    let position: BTreeMap<u32, usize> =
        order.iter().enumerate().map(|(k, im)| (im.id, k)).collect();

    // Image files: all present, sizes as their cameras say.
    let mut missing = Vec::new();
    for im in &order {
        let p = images.join(&im.name);
        if !p.is_file() {
            missing.push(im.name.clone());
            continue;
        }
        let cam = &model.cameras[&im.camera_id];
        let (w, h) = image_size(&p)?;
        if (w, h) != (cam.width, cam.height) {
            return Err(MvsError::dataset(
                &p,
                format!(
                    "the image is {w} x {h}, its camera {} says {} x {}",
                    cam.id, cam.width, cam.height
                ),
            ));
        }
    }
    if !missing.is_empty() {
        let shown: Vec<&str> = missing.iter().take(5).map(String::as_str).collect();
        return Err(MvsError::dataset(
            images,
            format!(
                "{} of the model's {} images are not in this folder: {}{}",
                missing.len(),
                order.len(),
                shown.join(", "),
                if missing.len() > 5 { ", …" } else { "" }
            ),
        ));
    }

    // Per image: depths of the points it observes; per point: its images.
    let extrinsics: Vec<Matrix4<f64>> = order.iter().map(|im| im.extrinsic()).collect();
    let mut depths: Vec<Vec<f64>> = vec![Vec::new(); order.len()];
    let mut observed: Vec<(Vector3<f64>, Vec<usize>)> = Vec::with_capacity(model.points.len());
    let mut points_ignored = 0;
    for p in model.points.values() {
        let mut views: Vec<usize> = p.track.iter().map(|(id, _)| position[id]).collect();
        views.sort_unstable();
        views.dedup();
        if views.len() < 2 {
            points_ignored += 1;
            continue;
        }
        let x = Vector3::new(p.xyz[0], p.xyz[1], p.xyz[2]);
        for &v in &views {
            let e = &extrinsics[v];
            let z = (e.fixed_view::<1, 3>(2, 0) * x)[0] + e[(2, 3)];
            depths[v].push(z);
        }
        observed.push((x, views));
    }

    // Views with a depth range, renumbered 0 … n−1 in name order.
    let mut views = Vec::new();
    let mut skipped = Vec::new();
    let mut new_id = vec![usize::MAX; order.len()];
    let mut undistorted = 0;
    for (k, im) in order.iter().enumerate() {
        let Some(depth) = config.depth.depth_line(&depths[k]) else {
            let n = depths[k].len();
            skipped.push((
                im.name.clone(),
                if n == 0 {
                    "it observes no 3-D point seen by 2 or more images, so it has no depth range"
                        .to_string()
                } else {
                    format!("none of the {n} points it observes is in front of the camera")
                },
            ));
            continue;
        };
        let cam = &model.cameras[&im.camera_id];
        let undistort = (!cam.is_pinhole()).then(|| cam.clone());
        undistorted += undistort.is_some() as usize;
        new_id[k] = views.len();
        views.push(SceneView {
            name: im.name.clone(),
            image: image_source(images.join(&im.name), undistort),
            extrinsic: extrinsics[k],
            intrinsic: cam.pinhole_k(),
            depth,
        });
    }
    let shared: Vec<(Vector3<f64>, Vec<usize>)> = observed
        .into_iter()
        .map(|(x, vs)| {
            (
                x,
                vs.into_iter()
                    .filter(|&v| new_id[v] != usize::MAX)
                    .map(|v| new_id[v])
                    .collect(),
            )
        })
        .collect();
    let centers: Vec<Vector3<f64>> = views.iter().map(|v| v.center()).collect();
    let pair = rank_views(&centers, &shared, config.max_sources);
    let report = ColmapImportReport {
        format,
        images: order.len(),
        points: model.points.len(),
        points_ignored,
        undistorted,
    };
    Ok((
        ImportedScene {
            views,
            pair,
            skipped,
        },
        report,
    ))
}
