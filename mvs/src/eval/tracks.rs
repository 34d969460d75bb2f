//! Depth maps checked at COLMAP feature tracks re-triangulated with the
//! ground-truth cameras (`lamvs eval tracks`): a sparse depth reference for
//! real scenes that have cameras but no GT depth (the Middlebury temple).
//!
//! 1. **Images to views.** A model image is matched to a scene view by its file
//!    name: `00000003.png` (any extension, any folder prefix) is view 3, which
//!    must be a reference view of the scene's `pair.txt` with its
//!    `cams/00000003_cam.txt`. Other images are reported and skipped with their
//!    observations; a COLMAP camera whose size differs from the view's image is
//!    an error (its keypoints would not be in that image's pixels).
//! 2. **Pixel convention.** COLMAP puts the centre of the top-left pixel at
//!    `(0.5, 0.5)`, the MVSNet cams at `(0, 0)`: keypoint `(u, v)` becomes
//!    `x = (u − 0.5, v − 0.5)`. COLMAP's own poses and intrinsics are not used:
//!    the keypoints are measurements in the scene's images, the cameras are
//!    the scene's `P_i = K_i [R_i | t_i]`.
//! 3. **Triangulation** (f64). World coordinates are first centred and scaled,
//!    `Y = (X − c) / s` with `c` the mean camera centre of the track and `s`
//!    the mean distance of the centres to it (`s = 1` if they coincide), so
//!    that `P_i` acts on `Y` as `K_i [R_i | (R_i c + t_i) / s]`. The linear
//!    DLT stacks, per observation with normalised ray `n = K_i⁻¹ [x, y, 1]ᵀ`
//!    and `M_i = [R_i | (R_i c + t_i)/s]` (rows `m1, m2, m3`), the two rows
//!    `n_x m3 − m1`, `n_y m3 − m2` (each scaled to unit length) into `A`, and
//!    takes `Ỹ` = the eigenvector of `AᵀA` with the smallest eigenvalue,
//!    `Y = Ỹ_{1:3} / Ỹ_4`. Gauss–Newton then minimises the reprojection error
//!    `E(Y) = Σ_i ‖π_i(Y) − x_i‖²` (pixels, `π_i(Y) = (q_1/q_3, q_2/q_3)` with
//!    `q = K_i M_i [Y; 1]`): with `J_i = ∂π_i/∂Y`, row `k` of which is
//!    `((K_i R_i)_k − π_{i,k} (K_i R_i)_3) / q_3`, the step `δ` solves
//!    `(Σ JᵢᵀJᵢ) δ = −Σ Jᵢᵀ rᵢ`; it is taken only if `E` decreases and every
//!    `q_3` stays positive, for at most `iterations` steps.
//! 4. **Kept tracks**: observed in ≥ 2 distinct scene views; two observing
//!    rays at the point meet at ≥ `min_angle_deg` (else the depth along the
//!    rays is unconstrained: the temple's views 0 and 10 share one pose);
//!    depth `z_i > 0` in every observing camera; mean reprojection error
//!    `(1/n) Σ_i ‖π_i(X) − x_i‖ ≤ max_reproj` px. Every dropped track is
//!    counted under its first failing rule.
//! 5. **Scoring** an inference folder (`lamvs infer`'s `depth_est/{id}.pfm`
//!    and the cams it used, `K` at the inference resolution): every
//!    observation of a kept track in an inferred view projects the
//!    re-triangulated `X` with that view's inference camera, `(u, v, z)`; the
//!    predicted depth `d` is read at the **nearest pixel** `(⌊u + ½⌋, ⌊v + ½⌋)`
//!    (no interpolation, so on a slanted surface a sub-pixel offset alone gives
//!    an error of up to half a pixel's depth change), and the relative error
//!    is `|d − z| / z`. Observations outside the map or at a non-positive or
//!    non-finite depth are counted, not scored. Where `lamvs fuse` wrote
//!    `mask/{id}_final.png` (> 127 = kept) the pixel's mask is looked up too:
//!    *coverage* = observations whose pixel the mask keeps / all observations
//!    of that view (those outside the map count as not kept).
//! 6. **Reference uncertainty.** The re-triangulated depth is itself noisy.
//!    With `σ²` the pooled keypoint variance of the kept tracks,
//!    `σ² = Σ ‖rᵢ‖² / (N_res − 3 N_tracks)` over the `N_res = 2 Σ n` residuals,
//!    `Cov(X) = σ² s² (ΣJᵢᵀJᵢ)⁻¹` at the optimum, and an observation's
//!    `σ_z = sqrt(r₃ᵀ Cov(X) r₃)` (`r₃` the third row of its `R`); the median
//!    `σ_z / z` says how far below it a relative error cannot be resolved.

use crate::error::{MvsError, Result};
use crate::import::colmap::{ColmapModel, ModelFormat};
use crate::io::cam::{read_cam, CamFile};
use crate::io::image::read_gray;
use crate::io::pair::read_pair;
use crate::io::pfm::read_pfm;
use nalgebra::{Matrix3, Matrix4, RowVector3, RowVector4, SymmetricEigen, Vector3};
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Settings of the re-triangulation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TracksConfig {
    /// Largest mean reprojection error under the GT cameras of a kept track,
    /// pixels (`--max-reproj`). Default 1.0.
    pub max_reproj: f64,
    /// Smallest angle, degrees, that some pair of the track's observing rays
    /// must make at the point (`--min-angle`). Default 1.5 (COLMAP's
    /// `filter_min_tri_angle`).
    pub min_angle_deg: f64,
    /// Gauss–Newton steps after the DLT, 0..=100. Default 10.
    pub iterations: usize,
}

impl Default for TracksConfig {
    fn default() -> Self {
        TracksConfig {
            max_reproj: 1.0,
            min_angle_deg: 1.5,
            iterations: 10,
        }
    }
}

impl TracksConfig {
    /// Names the first field out of range.
    pub fn validate(&self) -> Result<()> {
        crate::check::positive("max_reproj", self.max_reproj)?;
        crate::check::number_in("min_angle_deg", self.min_angle_deg, 0.0, 90.0)?;
        crate::check::count_in("iterations", self.iterations, 0, 100)?;
        Ok(())
    }
}

/// One keypoint of a track in a scene view, MVSNet pixel convention.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    pub view: usize,
    pub x: f64,
    pub y: f64,
}

/// What [`triangulate`] found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Triangulated {
    pub point: Vector3<f64>,
    /// `Σ ‖π_i(X) − x_i‖²`, px².
    pub reproj_sq_sum: f64,
    /// `(1/n) Σ ‖π_i(X) − x_i‖`, px.
    pub reproj_mean: f64,
    /// `s² (Σ JᵢᵀJᵢ)⁻¹` at the optimum (world units² per px²); `Cov(X)` is
    /// `σ²` times this.
    pub normal_inverse: Matrix3<f64>,
}

/// Why [`triangulate`] found no point.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TriangulationFailure {
    /// Fewer than 2 observations, a singular `K`, the DLT point at infinity,
    /// a singular normal matrix or a non-finite result.
    Degenerate,
    /// The DLT point is behind (or at) an observing camera, where the
    /// projection has no derivative to start Gauss–Newton from.
    BehindCamera,
}

/// `X` from the observations `(camera, pixel)` (module docs, step 3):
/// DLT then at most `iterations` Gauss–Newton steps, in f64.
pub fn triangulate(
    obs: &[(CamFile, [f64; 2])],
    iterations: usize,
) -> std::result::Result<Triangulated, TriangulationFailure> {
    use TriangulationFailure::{BehindCamera, Degenerate};
    if obs.len() < 2 {
        return Err(Degenerate);
    }
    // Normalisation X = c + s Y.
    let centers: Vec<Vector3<f64>> = obs.iter().map(|(cam, _)| cam.center()).collect();
    let c = centers.iter().sum::<Vector3<f64>>() / centers.len() as f64;
    let s = centers.iter().map(|p| (p - c).norm()).sum::<f64>() / centers.len() as f64;
    let s = if s > 0.0 && s.is_finite() { s } else { 1.0 };
    // Per observation: K, R, t' = (R c + t) / s and K⁻¹.
    struct Normalised {
        k: Matrix3<f64>,
        r: Matrix3<f64>,
        t: Vector3<f64>,
        kr: Matrix3<f64>,
        x: [f64; 2],
    }
    let mut cams = Vec::with_capacity(obs.len());
    let mut ata = Matrix4::<f64>::zeros();
    for (cam, x) in obs {
        let r = cam.rotation();
        let t = (r * c + cam.translation()) / s;
        let k_inv = cam.intrinsic.try_inverse().ok_or(Degenerate)?;
        let n = k_inv * Vector3::new(x[0], x[1], 1.0);
        let n = n / n.z;
        let m = |i: usize| RowVector4::new(r[(i, 0)], r[(i, 1)], r[(i, 2)], t[i]);
        for row in [m(2) * n.x - m(0), m(2) * n.y - m(1)] {
            let norm = row.norm();
            if norm > 0.0 {
                let row = row / norm;
                ata += row.transpose() * row;
            }
        }
        cams.push(Normalised {
            k: cam.intrinsic,
            r,
            t,
            kr: cam.intrinsic * r,
            x: *x,
        });
    }
    // 1. DLT: the null vector of A.
    let eig = SymmetricEigen::new(ata);
    let mut best = 0;
    for i in 1..4 {
        if eig.eigenvalues[i] < eig.eigenvalues[best] {
            best = i;
        }
    }
    let h = eig.eigenvectors.column(best);
    // At infinity, or NaN from a broken system.
    if !h.iter().all(|v| v.is_finite()) || h[3].abs() <= 1e-12 * h.norm() {
        return Err(Degenerate);
    }
    let mut y = Vector3::new(h[0], h[1], h[2]) / h[3];

    // Residuals and the Gauss–Newton system at Y; None if a depth is ≤ 0.
    let system = |y: &Vector3<f64>| -> Option<(f64, Matrix3<f64>, Vector3<f64>)> {
        let (mut cost, mut jtj, mut jtr) = (0.0, Matrix3::zeros(), Vector3::zeros());
        for cm in &cams {
            let q = cm.k * (cm.r * y + cm.t);
            if !(q.z > 0.0 && q.z.is_finite()) {
                return None;
            }
            let (u, v) = (q.x / q.z, q.y / q.z);
            let r = [u - cm.x[0], v - cm.x[1]];
            cost += r[0] * r[0] + r[1] * r[1];
            let row =
                |k: usize, p: f64| -> RowVector3<f64> { (cm.kr.row(k) - cm.kr.row(2) * p) / q.z };
            for (j, res) in [(row(0, u), r[0]), (row(1, v), r[1])] {
                jtj += j.transpose() * j;
                jtr += j.transpose() * res;
            }
        }
        Some((cost, jtj, jtr))
    };
    let (mut cost, mut jtj, mut jtr) = system(&y).ok_or(BehindCamera)?;
    // 2. Gauss–Newton.
    for _ in 0..iterations {
        let Some(delta) = jtj.cholesky().map(|ch| ch.solve(&(-jtr))) else {
            break;
        };
        if !delta.iter().all(|d| d.is_finite()) {
            break;
        }
        let next = y + delta;
        match system(&next) {
            Some((c2, j2, r2)) if c2 < cost => {
                y = next;
                (cost, jtj, jtr) = (c2, j2, r2);
                if delta.norm() <= 1e-15 * (1.0 + y.norm()) {
                    break;
                }
            }
            _ => break,
        }
    }
    let normal_inverse = jtj.try_inverse().ok_or(Degenerate)? * (s * s);
    let point = c + y * s;
    if !point.iter().all(|v| v.is_finite()) {
        return Err(Degenerate);
    }
    let mut sum = 0.0;
    for (cam, x) in obs {
        let (u, v, _) = cam.project(&point).ok_or(BehindCamera)?;
        sum += ((u - x[0]).powi(2) + (v - x[1]).powi(2)).sqrt();
    }
    Ok(Triangulated {
        point,
        reproj_sq_sum: cost,
        reproj_mean: sum / obs.len() as f64,
        normal_inverse,
    })
}

/// A kept track.
#[derive(Debug, Clone, PartialEq)]
pub struct Track {
    /// COLMAP's POINT3D_ID.
    pub id: u64,
    /// Re-triangulated with the GT cameras (world frame of the scene's cams).
    pub point: Vector3<f64>,
    pub observations: Vec<Observation>,
    /// Mean reprojection error under the GT cameras, px.
    pub reproj_mean: f64,
    /// See [`Triangulated::normal_inverse`].
    pub normal_inverse: Matrix3<f64>,
}

/// Tracks not kept, by the first rule they fail (module docs, step 4), in
/// the order the rules are checked: views, triangulation (degenerate or a
/// DLT point behind a camera), angle, depth, reprojection.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DroppedTracks {
    /// Fewer than 2 distinct scene views observe it.
    pub few_views: usize,
    /// No two observing rays meet at `min_angle_deg` or more.
    pub small_angle: usize,
    /// The triangulation is degenerate (point at infinity, singular system).
    pub degenerate: usize,
    /// Behind (or at) some observing GT camera.
    pub behind_camera: usize,
    /// Mean reprojection error above `max_reproj`.
    pub reprojection: usize,
}

impl DroppedTracks {
    pub fn total(&self) -> usize {
        self.few_views + self.small_angle + self.degenerate + self.behind_camera + self.reprojection
    }

    pub fn json(&self) -> Value {
        json!({
            "fewer_than_2_views": self.few_views,
            "small_angle": self.small_angle,
            "degenerate": self.degenerate,
            "behind_camera": self.behind_camera,
            "reprojection": self.reprojection,
        })
    }
}

/// A model image that is not a scene view.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SkippedImage {
    pub name: String,
    pub reason: String,
}

/// The re-triangulated model.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackSet {
    pub format: ModelFormat,
    /// Images in the model.
    pub images: usize,
    /// COLMAP IMAGE_ID → scene view id.
    pub matched: BTreeMap<u32, usize>,
    pub skipped: Vec<SkippedImage>,
    /// Tracks (3-D points) in the model.
    pub tracks_read: usize,
    /// Observations of all tracks, and those in skipped images (not used).
    pub observations_read: usize,
    pub observations_skipped: usize,
    pub kept: Vec<Track>,
    pub dropped: DroppedTracks,
    pub config: TracksConfig,
    /// Pooled keypoint σ of the kept tracks (module docs, step 6), px;
    /// NaN without residual degrees of freedom.
    pub sigma_px: f64,
}

/// File stem of the last path component of `name` as a view id, if it is
/// all ASCII digits.
fn view_id_of(name: &str) -> Option<usize> {
    let file = name.rsplit(['/', '\\']).next()?;
    let stem = file.split_once('.').map_or(file, |(s, _)| s);
    if stem.is_empty() || !stem.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    stem.parse().ok()
}

/// The GT cameras of the reference views of `scene/pair.txt`.
pub fn scene_cameras(scene: &Path) -> Result<BTreeMap<usize, CamFile>> {
    let mut cams = BTreeMap::new();
    for id in read_pair(&scene.join("pair.txt"))?.reference_ids() {
        let cam = read_cam(&scene.join("cams").join(format!("{id:08}_cam.txt")))?;
        cams.insert(id, cam);
    }
    Ok(cams)
}

/// Reads the COLMAP model in `colmap` (TEXT, or BIN when all three `.bin`
/// files are there: [`ColmapModel::read`]) and re-triangulates its tracks
/// with the GT cameras of `scene` (module docs, steps 1–4).
pub fn retriangulate(colmap: &Path, scene: &Path, config: &TracksConfig) -> Result<TrackSet> {
    config.validate()?;
    let cams = scene_cameras(scene)?;
    let (model, format) = ColmapModel::read(colmap)?;
    retriangulate_model(&model, format, colmap, scene, &cams, config)
}

/// [`retriangulate`] on a model already read from `colmap` (used in messages)
/// with the cameras `cams` of the views of `scene`.
pub fn retriangulate_model(
    model: &ColmapModel,
    format: ModelFormat,
    colmap: &Path,
    scene: &Path,
    cams: &BTreeMap<usize, CamFile>,
    config: &TracksConfig,
) -> Result<TrackSet> {
    config.validate()?;
    // 1. Images to views.
    let mut matched = BTreeMap::new();
    let mut skipped = Vec::new();
    let mut claimed: BTreeMap<usize, &str> = BTreeMap::new();
    for im in model.images.values() {
        let found = match view_id_of(&im.name) {
            None => Err("the file name is not `{view id}.{extension}`".to_string()),
            Some(id) if !cams.contains_key(&id) => Err(format!(
                "view {id} is not a reference view of the scene's pair.txt"
            )),
            Some(id) => match claimed.get(&id) {
                Some(other) => Err(format!("view {id} is already matched to image {other}")),
                None => Ok(id),
            },
        };
        let id = match found {
            Ok(id) => id,
            Err(reason) => {
                skipped.push(SkippedImage {
                    name: im.name.clone(),
                    reason,
                });
                continue;
            }
        };
        // The keypoints must be in the pixels of the view's image.
        if let Ok(path) = crate::data::test_layout::find_image(scene, id) {
            let (w, h) = crate::import::scene::image_size(&path)?;
            if let Some(cam) = model.cameras.get(&im.camera_id) {
                if (cam.width, cam.height) != (w, h) {
                    return Err(MvsError::dataset(
                        &path,
                        format!(
                            "the image is {w} x {h}, but COLMAP camera {} of image {} ({}) in {} is {} x {}: \
                             its keypoints are not in this image's pixels",
                            cam.id,
                            im.id,
                            im.name,
                            colmap.display(),
                            cam.width,
                            cam.height
                        ),
                    ));
                }
            }
        }
        claimed.insert(id, &im.name);
        matched.insert(im.id, id);
    }

    // 2.–4. Tracks.
    let cos_min = config.min_angle_deg.to_radians().cos();
    let mut kept = Vec::new();
    let mut dropped = DroppedTracks::default();
    let (mut observations_read, mut observations_skipped) = (0, 0);
    let (mut sq_sum, mut residuals) = (0.0, 0usize);
    for p in model.points.values() {
        observations_read += p.track.len();
        let mut obs = Vec::with_capacity(p.track.len());
        for &(image_id, idx) in &p.track {
            let Some(&view) = matched.get(&image_id) else {
                observations_skipped += 1;
                continue;
            };
            let kp = model
                .images
                .get(&image_id)
                .and_then(|im| im.points2d.get(idx as usize))
                .ok_or_else(|| {
                    MvsError::dataset(
                        colmap,
                        format!("point {} refers to keypoint {idx} of image {image_id}, which the model does not have", p.id),
                    )
                })?;
            obs.push(Observation {
                view,
                x: kp.x - 0.5,
                y: kp.y - 0.5,
            });
        }
        let mut views: Vec<usize> = obs.iter().map(|o| o.view).collect();
        views.sort_unstable();
        views.dedup();
        if views.len() < 2 {
            dropped.few_views += 1;
            continue;
        }
        let with_cams: Vec<(CamFile, [f64; 2])> = obs
            .iter()
            .filter_map(|o| cams.get(&o.view).map(|c| (*c, [o.x, o.y])))
            .collect();
        let t = match triangulate(&with_cams, config.iterations) {
            Ok(t) => t,
            Err(TriangulationFailure::Degenerate) => {
                dropped.degenerate += 1;
                continue;
            }
            Err(TriangulationFailure::BehindCamera) => {
                dropped.behind_camera += 1;
                continue;
            }
        };
        // Angle between rays from distinct views.
        let dirs: Vec<Vector3<f64>> = views
            .iter()
            .filter_map(|v| cams.get(v))
            .map(|c| (t.point - c.center()).normalize())
            .collect();
        let wide = dirs
            .iter()
            .enumerate()
            .any(|(i, a)| dirs[i + 1..].iter().any(|b| a.dot(b) <= cos_min));
        if !wide {
            dropped.small_angle += 1;
            continue;
        }
        if with_cams.iter().any(|(c, _)| c.project(&t.point).is_none()) {
            dropped.behind_camera += 1;
            continue;
        }
        if t.reproj_mean.is_nan() || t.reproj_mean > config.max_reproj {
            dropped.reprojection += 1;
            continue;
        }
        sq_sum += t.reproj_sq_sum;
        residuals += 2 * obs.len();
        kept.push(Track {
            id: p.id,
            point: t.point,
            observations: obs,
            reproj_mean: t.reproj_mean,
            normal_inverse: t.normal_inverse,
        });
    }
    let dof = residuals.saturating_sub(3 * kept.len());
    Ok(TrackSet {
        format,
        images: model.images.len(),
        matched,
        skipped,
        tracks_read: model.points.len(),
        observations_read,
        observations_skipped,
        kept,
        dropped,
        config: *config,
        sigma_px: if dof > 0 {
            (sq_sum / dof as f64).sqrt()
        } else {
            f64::NAN
        },
    })
}

/// Order statistics of a set of relative errors.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ErrorStats {
    pub count: usize,
    pub median: f64,
    pub p90: f64,
    /// Share with error ≤ 0.001 (0.1 %).
    pub within_0p1: f64,
    /// Share with error ≤ 0.01 (1 %).
    pub within_1: f64,
}

impl ErrorStats {
    /// `None` for an empty set; the median and p90 interpolate like NumPy.
    pub fn of(errors: &[f64]) -> Option<ErrorStats> {
        if errors.is_empty() {
            return None;
        }
        let mut e = errors.to_vec();
        e.sort_by(f64::total_cmp);
        let share = |t: f64| e.iter().filter(|&&v| v <= t).count() as f64 / e.len() as f64;
        Some(ErrorStats {
            count: e.len(),
            median: crate::import::scene::percentile(&e, 50.0),
            p90: crate::import::scene::percentile(&e, 90.0),
            within_0p1: share(1e-3),
            within_1: share(1e-2),
        })
    }

    pub fn json(&self) -> Value {
        json!({
            "count": self.count, "median": self.median, "p90": self.p90,
            "within_0.1%": self.within_0p1, "within_1%": self.within_1,
        })
    }
}

fn stats_json(s: &Option<ErrorStats>) -> Value {
    s.as_ref().map_or(Value::Null, ErrorStats::json)
}

/// One inferred view.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewTracks {
    pub id: usize,
    /// Observations of kept tracks in this view.
    pub observations: usize,
    /// Of those: projected outside the depth map, at a depth ≤ 0 or not finite.
    pub outside: usize,
    pub no_depth: usize,
    /// Whether `mask/{id}_final.png` exists.
    pub has_mask: bool,
    /// Every scored observation (raw depth).
    pub raw: Option<ErrorStats>,
    /// Scored observations whose pixel the final mask keeps.
    pub masked: Option<ErrorStats>,
    /// Observations whose pixel the final mask keeps / [`Self::observations`].
    pub coverage: Option<f64>,
}

/// The scores of an inference folder.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackScores {
    pub views: Vec<ViewTracks>,
    /// Scene views that observe kept tracks but have no `depth_est` map, and
    /// how many observations they hold.
    pub not_inferred: Vec<(usize, usize)>,
    /// Views with a final mask.
    pub views_with_mask: usize,
    /// Over all inferred views.
    pub observations: usize,
    pub raw: Option<ErrorStats>,
    /// Over the views with a mask.
    pub masked: Option<ErrorStats>,
    pub coverage: Option<f64>,
    /// Median over scored observations of the reference's own `σ_z / z`
    /// (module docs, step 6).
    pub reference_sigma_median: Option<f64>,
}

/// Scores the depth maps under `view_dir` (`OUT/<scene>` of `lamvs infer`)
/// at the kept tracks of `tracks` (module docs, step 5).
pub fn score_tracks(tracks: &TrackSet, view_dir: &Path) -> Result<TrackScores> {
    // Observations per view: (track index, observation index).
    let mut per_view: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    for (k, t) in tracks.kept.iter().enumerate() {
        for o in &t.observations {
            per_view.entry(o.view).or_default().push(k);
        }
    }
    let mut views = Vec::new();
    let mut not_inferred = Vec::new();
    let (mut all_raw, mut all_masked, mut sigmas) = (Vec::new(), Vec::new(), Vec::new());
    let (mut mask_obs, mut mask_kept, mut views_with_mask, mut observations) = (0, 0, 0, 0);
    for (&id, list) in &per_view {
        let depth_path = view_dir.join("depth_est").join(format!("{id:08}.pfm"));
        if !depth_path.is_file() {
            not_inferred.push((id, list.len()));
            continue;
        }
        let depth = read_pfm(&depth_path)?;
        let &[h, w] = depth.shape() else {
            return Err(MvsError::dataset(
                &depth_path,
                format!(
                    "expected a 1-channel depth map, got shape {:?}",
                    depth.shape()
                ),
            ));
        };
        let cam_path = view_dir.join("cams").join(format!("{id:08}_cam.txt"));
        let cam = read_cam(&cam_path)?;
        let mask_path: PathBuf = crate::fusion::mask_paths(view_dir, id)[2].clone();
        let mask = if mask_path.is_file() {
            let m = read_gray(&mask_path)?;
            if (m.height, m.width) != (h, w) {
                return Err(MvsError::dataset(
                    &mask_path,
                    format!(
                        "the mask is {} x {}, the depth map {} is {w} x {h}",
                        m.width,
                        m.height,
                        depth_path.display()
                    ),
                ));
            }
            Some(m.data)
        } else {
            None
        };
        let r3 = cam.extrinsic.fixed_view::<1, 3>(2, 0).into_owned();
        let (mut raw, mut masked) = (Vec::new(), Vec::new());
        let (mut outside, mut no_depth, mut kept_px) = (0, 0, 0);
        for &k in list {
            let t = &tracks.kept[k];
            let Some((u, v, z)) = cam.project(&t.point) else {
                outside += 1;
                continue;
            };
            let (px, py) = ((u + 0.5).floor(), (v + 0.5).floor());
            if !(px >= 0.0 && py >= 0.0 && px < w as f64 && py < h as f64) {
                outside += 1;
                continue;
            }
            let i = py as usize * w + px as usize;
            let keep = mask.as_ref().is_some_and(|m| m[i] > 127);
            kept_px += usize::from(keep);
            let d = depth.data()[i] as f64;
            if !(d > 0.0 && d.is_finite()) {
                no_depth += 1;
                continue;
            }
            let err = (d - z).abs() / z;
            raw.push(err);
            if keep {
                masked.push(err);
            }
            let var = (r3 * t.normal_inverse * r3.transpose())[0];
            sigmas.push(tracks.sigma_px * var.max(0.0).sqrt() / z);
        }
        observations += list.len();
        all_raw.extend_from_slice(&raw);
        if mask.is_some() {
            views_with_mask += 1;
            mask_obs += list.len();
            mask_kept += kept_px;
            all_masked.extend_from_slice(&masked);
        }
        views.push(ViewTracks {
            id,
            observations: list.len(),
            outside,
            no_depth,
            has_mask: mask.is_some(),
            raw: ErrorStats::of(&raw),
            masked: mask.as_ref().and_then(|_| ErrorStats::of(&masked)),
            coverage: mask.as_ref().map(|_| kept_px as f64 / list.len() as f64),
        });
    }
    if views.is_empty() {
        return Err(MvsError::dataset(
            view_dir,
            format!(
                "no view with kept tracks has a depth map depth_est/{{id}}.pfm here ({} kept tracks in views {:?})",
                tracks.kept.len(),
                per_view.keys().collect::<Vec<_>>()
            ),
        ));
    }
    sigmas.retain(|s| s.is_finite());
    sigmas.sort_by(f64::total_cmp);
    Ok(TrackScores {
        views,
        not_inferred,
        views_with_mask,
        observations,
        raw: ErrorStats::of(&all_raw),
        masked: (views_with_mask > 0)
            .then(|| ErrorStats::of(&all_masked))
            .flatten(),
        coverage: (mask_obs > 0).then(|| mask_kept as f64 / mask_obs as f64),
        reference_sigma_median: (!sigmas.is_empty())
            .then(|| crate::import::scene::percentile(&sigmas, 50.0)),
    })
}

/// Everything `lamvs eval tracks` reports.
#[derive(Debug, Clone, PartialEq)]
pub struct TracksReport {
    pub tracks: TrackSet,
    pub scores: TrackScores,
}

/// Re-triangulates the model in `colmap` with the GT cameras of `scene` and
/// scores the depth maps of `view_dir` (`OUT/<scene>` of `lamvs infer`) at
/// its kept tracks.
pub fn evaluate_tracks(
    view_dir: &Path,
    scene: &Path,
    colmap: &Path,
    config: &TracksConfig,
) -> Result<TracksReport> {
    let tracks = retriangulate(colmap, scene, config)?;
    let scores = score_tracks(&tracks, view_dir)?;
    Ok(TracksReport { tracks, scores })
}

/// Mean and median of the kept tracks' mean reprojection errors, px.
pub fn reprojection_summary(tracks: &TrackSet) -> Option<(f64, f64)> {
    if tracks.kept.is_empty() {
        return None;
    }
    let mut e: Vec<f64> = tracks.kept.iter().map(|t| t.reproj_mean).collect();
    e.sort_by(f64::total_cmp);
    let mean = e.iter().sum::<f64>() / e.len() as f64;
    Some((mean, crate::import::scene::percentile(&e, 50.0)))
}

impl TracksReport {
    pub fn json(&self) -> Value {
        let t = &self.tracks;
        let s = &self.scores;
        let reproj = reprojection_summary(t);
        json!({
            "model": {
                "format": match t.format { ModelFormat::Text => "text", ModelFormat::Binary => "binary" },
                "images": t.images,
                "images_matched": t.matched.len(),
                "images_skipped": t.skipped.iter().map(|i| json!({"name": i.name, "reason": i.reason})).collect::<Vec<_>>(),
                "observations": t.observations_read,
                "observations_in_skipped_images": t.observations_skipped,
            },
            "config": {
                "max_reproj_px": t.config.max_reproj,
                "min_angle_deg": t.config.min_angle_deg,
                "gauss_newton_iterations": t.config.iterations,
            },
            "tracks": {
                "read": t.tracks_read,
                "kept": t.kept.len(),
                "dropped": t.dropped.json(),
                "reproj_mean_px": reproj.map(|r| r.0),
                "reproj_median_px": reproj.map(|r| r.1),
                "keypoint_sigma_px": if t.sigma_px.is_finite() { json!(t.sigma_px) } else { Value::Null },
            },
            "observations_in_inferred_views": s.observations,
            "not_inferred": s.not_inferred.iter().map(|(id, n)| json!({"id": id, "observations": n})).collect::<Vec<_>>(),
            "views_with_final_mask": s.views_with_mask,
            "raw": stats_json(&s.raw),
            "masked": stats_json(&s.masked),
            "coverage": s.coverage,
            "reference_sigma_z_rel_median": s.reference_sigma_median,
            "views": s.views.iter().map(|v| json!({
                "id": v.id, "observations": v.observations, "outside": v.outside,
                "no_depth": v.no_depth, "has_mask": v.has_mask,
                "raw": stats_json(&v.raw), "masked": stats_json(&v.masked), "coverage": v.coverage,
            })).collect::<Vec<_>>(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera(center: Vector3<f64>, target: Vector3<f64>) -> CamFile {
        let z = (target - center).normalize();
        let x = Vector3::new(0.0, 1.0, 0.0).cross(&z).normalize();
        let y = z.cross(&x);
        let r = Matrix3::from_rows(&[x.transpose(), y.transpose(), z.transpose()]);
        let t = -(r * center);
        let mut e = Matrix4::identity();
        e.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        e.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
        CamFile {
            intrinsic: Matrix3::new(500.0, 0.0, 320.0, 0.0, 510.0, 240.0, 0.0, 0.0, 1.0),
            extrinsic: e,
            depth: None,
        }
    }

    #[test]
    fn exact_observations_triangulate_exactly_and_noise_is_refined() {
        let target = Vector3::new(0.1, -0.2, 0.3);
        let cams: Vec<CamFile> = (0..4)
            .map(|i| {
                let a = i as f64 * 0.3;
                camera(
                    Vector3::new(3.0 * a.sin(), 0.2 * i as f64, -3.0 * a.cos()),
                    target,
                )
            })
            .collect();
        let x = Vector3::new(0.15, -0.1, 0.25);
        let obs: Vec<(CamFile, [f64; 2])> = cams
            .iter()
            .map(|c| {
                let (u, v, _) = c.project(&x).unwrap();
                (*c, [u, v])
            })
            .collect();
        let t = triangulate(&obs, 0).unwrap();
        assert!((t.point - x).norm() < 1e-10, "{}", t.point);
        assert!(t.reproj_mean < 1e-8);
        // Half-pixel noise: GN lowers the DLT's error.
        let noisy: Vec<(CamFile, [f64; 2])> = obs
            .iter()
            .enumerate()
            .map(|(i, (c, p))| {
                (
                    *c,
                    [p[0] + 0.5 * (i as f64 - 1.5), p[1] - 0.4 * (i % 2) as f64],
                )
            })
            .collect();
        let dlt = triangulate(&noisy, 0).unwrap();
        let gn = triangulate(&noisy, 10).unwrap();
        assert!(gn.reproj_sq_sum <= dlt.reproj_sq_sum);
        assert!((gn.point - x).norm() < 0.05, "{}", (gn.point - x).norm());
        // The optimum: the gradient vanishes, so a second run does not move it.
        let again = triangulate(&noisy, 20).unwrap();
        assert!((again.point - gn.point).norm() < 1e-9);
    }

    #[test]
    fn coincident_cameras_are_degenerate_or_narrow() {
        let c = camera(Vector3::new(0.0, 0.0, -3.0), Vector3::zeros());
        let x = Vector3::new(0.1, 0.1, 0.0);
        let (u, v, _) = c.project(&x).unwrap();
        // Same ray twice: the DLT has a 2-D null space or GN a singular system.
        let t = triangulate(&[(c, [u, v]), (c, [u, v])], 10);
        if let Ok(t) = t {
            // If something came out, its depth along the ray is arbitrary.
            assert!(t.reproj_mean < 1e-6);
        }
    }

    #[test]
    fn view_ids_from_names() {
        assert_eq!(view_id_of("00000003.png"), Some(3));
        assert_eq!(view_id_of("images/00000012.jpg"), Some(12));
        assert_eq!(view_id_of("7"), Some(7));
        assert_eq!(view_id_of("templeSR0001.png"), None);
        assert_eq!(view_id_of(""), None);
        assert_eq!(view_id_of("-1.png"), None);
        assert_eq!(view_id_of("99999999999999999999999.png"), None);
    }

    #[test]
    fn stats_of_known_errors() {
        let s = ErrorStats::of(&[0.0005, 0.001, 0.005, 0.02]).unwrap();
        assert_eq!(s.count, 4);
        assert!((s.median - 0.003).abs() < 1e-15);
        assert_eq!(s.within_0p1, 0.5);
        assert_eq!(s.within_1, 0.75);
        assert!(ErrorStats::of(&[]).is_none());
    }
}
