//! Depth filtering and fusion into one point cloud (SPEC §9): the
//! photometric mask from the three confidences, the level-wise reprojection
//! test against every source of `pair.txt`, the fused depth, per-view masks
//! and one binary PLY.
//!
//! Inputs (SPEC §8.4, written by `lamvs infer`) under `OUT/<scene>/`:
//! `depth_est/{id:08}.pfm`, `confidence/{id:08}.pfm`, `_stage2`, `_stage1`
//! (all `H × W`), `cams/{id:08}_cam.txt` (intrinsic at `H × W`; the zeroed
//! depth line is ignored), `images/{id:08}.jpg`. From the input scene folder:
//! `pair.txt` (every listed source is used) and, for dypcd_dtu, the depth lines
//! of `cams/` (the hypothesis interval that scales the absolute thresholds).
//!
//! Only the views of the scene's current infer run are read: the settings
//! key of `OUT/<scene>/infer.json` and each view's completion marker
//! `done/{id:08}.json` ([`crate::infer::outputs::view_state`]). A reference
//! without a current marker is skipped, a source without one is left out of
//! its references' tests; both are reported ([`FusionReport::skipped`],
//! [`FusionReport::dropped_sources`]). A folder with neither `infer.json`
//! nor markers holds depth maps of another tool in the same layout
//! ([`OutputRun::Foreign`]): its views are read as they are.
//!
//! Outputs: `OUT/<scene>/mask/{id:08}_{photo,geo,final}.png` (0 / 255),
//! the cloud `OUT/mvsnet{NNN}_l3.ply` (dypcd_dtu on a folder `scanNNN`) or
//! `OUT/{scene}.ply`, points of all reference views in pair.txt order, each
//! view's pixels row-major (SPEC §9.4).
//!
//! Work is parallel over reference views (rayon); each view's per-pixel loop
//! is allocation-free ([`dypcd::filter_view`]); results are concatenated in
//! pair order, so the output does not depend on the thread count.

pub mod dypcd;
pub mod gt_layout;
pub mod reproject;

use crate::error::{MvsError, Result};
use crate::infer::outputs::{official_files, output_run, view_state, OutputRun, ViewState};
use crate::io::cam::{read_cam, CamFile, DepthStepRule};
use crate::io::image::{read_rgb8, write_gray, GrayImage};
use crate::io::pair::{read_pair, PairFile};
use crate::io::pfm::{read_pfm, read_pfm_header};
use crate::io::ply::{write_ply, PlyFormat, PointCloud};
use dypcd::{filter_view, LevelTests, ViewFilter, ViewMaps, LEVELS, MAX_LEVEL};
use nalgebra::Vector3;
use rayon::prelude::*;
use reproject::{MapRef, PairGeometry};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The hypothesis interval of DTU that dypcd_dtu's millimetre thresholds
/// were tuned for: `2.5 · 1.06` (SPEC §8.2, DTU depth line `425 2.5`).
pub const DTU_INTERVAL: f64 = 2.5 * 1.06;

/// Which filter of SPEC §9.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    /// §9.2: absolute depth thresholds plus the source-confidence term (DTU).
    DypcdDtu,
    /// §9.3: relative depth thresholds (Tanks and Temples).
    Dypcd,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::DypcdDtu => "dypcd_dtu",
            Method::Dypcd => "dypcd",
        }
    }
}

/// Settings of [`fuse_scene`]; [`FusionConfig::new`] gives the official defaults.
#[derive(Debug, Clone, PartialEq)]
pub struct FusionConfig {
    pub method: Method,
    /// Photometric thresholds `(τ1, τ2, τ3)` on the stage-1, stage-2 and final
    /// confidence (strict `>`). Default `(0.1, 0.15, 0.5)`.
    pub conf: [f64; 3],
    /// dypcd: distance bound per level `ℓ · dist_base` px. Default 1/4.
    pub dist_base: f64,
    /// dypcd: relative depth bound per level `ℓ · rel_diff_base`. Default 1/1300.
    pub rel_diff_base: f64,
    /// dypcd_dtu: absolute depth bound per level `abs_diff_base · (ℓ − 1)` in
    /// millimetres at DTU's interval. Default 0.25.
    pub abs_diff_base: f64,
    /// dypcd_dtu: factor on the absolute bounds. `None`: per reference view
    /// `interval' / 2.65` from the scene's camera depth line (1 for DTU).
    pub abs_scale: Option<f64>,
    /// dypcd_dtu: source-confidence bound `û >`. Default 0.15.
    pub src_conf: f64,
    /// dypcd_dtu: distance bound `dist_start + dist_step · κ` px. Defaults 0.65, 0.05.
    pub dist_start: f64,
    pub dist_step: f64,
    /// §8.2 rule for `interval'`: `L` (192) and the interval scale (1.06).
    pub num_depth: usize,
    pub interval_scale: f64,
}

impl FusionConfig {
    /// The official defaults of `method`.
    pub fn new(method: Method) -> FusionConfig {
        FusionConfig {
            method,
            conf: [0.1, 0.15, 0.5],
            dist_base: 0.25,
            rel_diff_base: 1.0 / 1300.0,
            abs_diff_base: 0.25,
            abs_scale: None,
            src_conf: 0.15,
            dist_start: 0.65,
            dist_step: 0.05,
            num_depth: 192,
            interval_scale: 1.06,
        }
    }

    /// Names the first value out of range.
    pub fn validate(&self) -> Result<()> {
        let positive = |field: &'static str, v: f64| {
            if v > 0.0 && v.is_finite() {
                Ok(())
            } else {
                Err(MvsError::invalid(
                    field,
                    format!("expected a positive number, got {v}"),
                ))
            }
        };
        positive("dist_base", self.dist_base)?;
        positive("rel_diff_base", self.rel_diff_base)?;
        positive("abs_diff_base", self.abs_diff_base)?;
        positive("dist_start", self.dist_start)?;
        positive("interval_scale", self.interval_scale)?;
        if let Some(s) = self.abs_scale {
            positive("abs_scale", s)?;
        }
        if !(self.dist_step >= 0.0 && self.dist_step.is_finite()) {
            return Err(MvsError::invalid(
                "dist_step",
                format!("expected a number >= 0, got {}", self.dist_step),
            ));
        }
        if self
            .conf
            .iter()
            .chain([&self.src_conf])
            .any(|c| !c.is_finite())
        {
            return Err(MvsError::invalid(
                "conf",
                format!(
                    "expected finite thresholds, got {:?} / {}",
                    self.conf, self.src_conf
                ),
            ));
        }
        if self.num_depth < 2 {
            return Err(MvsError::invalid(
                "num_depth",
                format!("expected >= 2, got {}", self.num_depth),
            ));
        }
        Ok(())
    }

    /// The level tests of a reference view whose absolute scale is `scale`
    /// (dypcd_dtu; ignored by dypcd).
    pub fn level_tests(&self, scale: f64) -> LevelTests {
        let conf = self.conf.map(|c| c as f32);
        match self.method {
            Method::DypcdDtu => LevelTests {
                dist: std::array::from_fn(|k| self.dist_start + self.dist_step * k as f64),
                depth: std::array::from_fn(|k| {
                    (self.abs_diff_base * (k + 1) as f64 * scale) as f32
                }),
                relative: false,
                src_conf: Some(self.src_conf as f32),
                strictest_average: true,
                conf,
            },
            Method::Dypcd => LevelTests {
                dist: std::array::from_fn(|k| (k + 2) as f64 * self.dist_base),
                depth: std::array::from_fn(|k| ((k + 2) as f64 * self.rel_diff_base) as f32),
                relative: true,
                src_conf: None,
                strictest_average: false,
                conf,
            },
        }
    }
}

/// The name of the fused cloud (SPEC §9.4, §15): dypcd_dtu on a scene folder
/// `scanN` → `mvsnet{N:03}_l3.ply`, otherwise `{scene}.ply`.
pub fn ply_name(scene: &str, method: Method) -> String {
    let scan = scene
        .strip_prefix("scan")
        .filter(|n| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()))
        .and_then(|n| n.parse::<u64>().ok());
    match (method, scan) {
        (Method::DypcdDtu, Some(n)) => format!("mvsnet{n:03}_l3.ply"),
        _ => format!("{scene}.ply"),
    }
}

/// One view's maps as read from `OUT/<scene>` (validated).
struct LoadedView {
    id: usize,
    height: usize,
    width: usize,
    /// Its camera with every value rounded to f32, as the official reader
    /// parses it ([`CamFile::rounded_to_f32`]).
    camera: CamFile,
    depth: Vec<f32>,
    /// Final-stage confidence.
    conf: Vec<f32>,
}

impl LoadedView {
    fn maps(&self) -> ViewMaps<'_> {
        ViewMaps {
            depth: self.map(&self.depth),
            conf: self.map(&self.conf),
        }
    }

    fn map<'a>(&self, data: &'a [f32]) -> MapRef<'a> {
        MapRef {
            height: self.height,
            width: self.width,
            data,
        }
    }
}

/// Reads a single-channel PFM of `expected` size (if given), checking every
/// value: finite, and `>= 0` for depth maps.
fn read_map(
    path: &Path,
    expected: Option<(usize, usize, &Path)>,
    what: &str,
) -> Result<(usize, usize, Vec<f32>)> {
    let t = read_pfm(path)?;
    let &[h, w] = t.shape() else {
        return Err(MvsError::dataset(
            path,
            format!(
                "expected a 1-channel {what} map (Pf), got shape {:?}",
                t.shape()
            ),
        ));
    };
    if let Some((eh, ew, like)) = expected {
        if (h, w) != (eh, ew) {
            return Err(MvsError::dataset(
                path,
                format!(
                    "expected a {eh} x {ew} {what} map (the size of {}), got {h} x {w}",
                    like.display()
                ),
            ));
        }
    }
    let data = t.into_data();
    let depth = what == "depth";
    if let Some(i) = data
        .iter()
        .position(|v| !v.is_finite() || (depth && *v < 0.0))
    {
        return Err(MvsError::dataset(
            path,
            format!(
                "pixel (row {}, col {}) is {}; expected a finite {what}{}",
                i / w,
                i % w,
                data[i],
                if depth { " >= 0" } else { "" }
            ),
        ));
    }
    Ok((h, w, data))
}

/// File paths of view `id` under `OUT/<scene>` (SPEC §8.4).
pub struct ViewFiles {
    pub depth: PathBuf,
    /// `[stage1, stage2, final]` confidence.
    pub conf: [PathBuf; 3],
    pub cam: PathBuf,
    pub image: PathBuf,
}

impl ViewFiles {
    pub fn new(dir: &Path, id: usize) -> ViewFiles {
        ViewFiles {
            depth: dir.join("depth_est").join(format!("{id:08}.pfm")),
            conf: [
                dir.join("confidence").join(format!("{id:08}_stage1.pfm")),
                dir.join("confidence").join(format!("{id:08}_stage2.pfm")),
                dir.join("confidence").join(format!("{id:08}.pfm")),
            ],
            cam: dir.join("cams").join(format!("{id:08}_cam.txt")),
            image: dir.join("images").join(format!("{id:08}.jpg")),
        }
    }
}

fn load_view(dir: &Path, id: usize) -> Result<LoadedView> {
    let files = ViewFiles::new(dir, id);
    let (height, width, depth) = read_map(&files.depth, None, "depth")?;
    let (_, _, conf) = read_map(
        &files.conf[2],
        Some((height, width, &files.depth)),
        "confidence",
    )?;
    let cam = read_cam(&files.cam)?;
    Ok(LoadedView {
        id,
        height,
        width,
        camera: cam.rounded_to_f32(),
        depth,
        conf,
    })
}

/// Bytes fusion holds per pixel of every map it loads (depth and final
/// confidence, f32), and per pixel of a reference view on top: its two other
/// confidences (f32) and image (RGB8) while it is filtered, and at most one
/// kept point (xyz f32 + RGB8) both in the cloud and in the PLY buffer.
const LOADED_BYTES_PER_PIXEL: u64 = 8;
const REFERENCE_BYTES_PER_PIXEL: u64 = 11 + 2 * 15;

/// Refuses a fusion whose maps would not fit in memory, from their PFM
/// headers alone (sizes checked against the file lengths), before any map
/// is loaded; the error names `OUT`, the folder whose maps drive the need.
fn plan_memory(view_dir: &Path, ids: &[usize], refs: &[usize]) -> Result<()> {
    let mut estimate = Some(0u64);
    let mut pixels = 0u64;
    for &id in ids {
        let header = read_pfm_header(&ViewFiles::new(view_dir, id).depth)?;
        let px = header.width as u64 * header.height as u64;
        pixels = pixels.saturating_add(px);
        let per_pixel = LOADED_BYTES_PER_PIXEL
            + if refs.contains(&id) {
                REFERENCE_BYTES_PER_PIXEL
            } else {
                0
            };
        estimate = estimate.and_then(|e| e.checked_add(px.checked_mul(per_pixel)?));
    }
    crate::check::fits_in_memory(
        "OUT",
        &format!(
            "fusing {} reference views ({} depth maps, {:.1} Mpx) of {}",
            refs.len(),
            ids.len(),
            pixels as f64 / 1e6,
            view_dir.display()
        ),
        estimate,
    )
}

/// Where the inputs are and where the outputs go.
#[derive(Debug, Clone, PartialEq)]
pub struct FusionPaths {
    /// The output root: inputs in `out/<scene>/`, the PLY in `out/`.
    pub out: PathBuf,
    /// The input scene folder (`pair.txt`, `cams/` with depth lines).
    pub scene_dir: PathBuf,
    /// The pair file; default `scene_dir/pair.txt`.
    pub pair: PathBuf,
    /// Scene name (the scene folder's name).
    pub scene: String,
}

impl FusionPaths {
    pub fn new(out: impl Into<PathBuf>, scene_dir: impl Into<PathBuf>) -> FusionPaths {
        let scene_dir = scene_dir.into();
        let scene = scene_dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        FusionPaths {
            out: out.into(),
            pair: scene_dir.join("pair.txt"),
            scene_dir,
            scene,
        }
    }

    /// `out/<scene>`.
    pub fn view_dir(&self) -> PathBuf {
        self.out.join(&self.scene)
    }
}

/// The absolute-threshold scale of every reference view and how it was found.
#[derive(Debug, Clone, PartialEq)]
pub struct AbsScale {
    /// Per reference id.
    pub per_view: BTreeMap<usize, f64>,
    /// `true` if given by the caller (`FusionConfig::abs_scale`).
    pub overridden: bool,
}

/// dypcd_dtu's scale `interval' / 2.65` of every reference in `refs`, from
/// the depth lines of `scene_dir/cams/` (§8.2 rule), unless overridden.
pub fn abs_scales(config: &FusionConfig, scene_dir: &Path, refs: &[usize]) -> Result<AbsScale> {
    let mut per_view = BTreeMap::new();
    if let Some(s) = config.abs_scale {
        for &r in refs {
            per_view.insert(r, s);
        }
        return Ok(AbsScale {
            per_view,
            overridden: true,
        });
    }
    for &r in refs {
        let path = scene_dir.join("cams").join(format!("{r:08}_cam.txt"));
        let line = read_cam(&path)?.depth_line(&path)?;
        let step = line.step(
            DepthStepRule::Rescaled,
            config.num_depth,
            config.interval_scale,
        );
        if !(step > 0.0 && step.is_finite()) {
            return Err(MvsError::parse(
                &path,
                "line 12",
                format!(
                    "expected a positive depth interval, got interval {} (num {:?}) -> step {step}",
                    line.interval, line.num
                ),
            ));
        }
        per_view.insert(r, step / DTU_INTERVAL);
    }
    Ok(AbsScale {
        per_view,
        overridden: false,
    })
}

/// Per reference view: id, points kept, and the three mask counts.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewReport {
    pub id: usize,
    pub sources: usize,
    pub pixels: usize,
    pub photo: usize,
    pub geo: usize,
    pub points: usize,
    /// dypcd_dtu scale used (1 for dypcd).
    pub abs_scale: f64,
}

/// What [`fuse_scene`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct FusionReport {
    pub views: Vec<ViewReport>,
    pub ply: PathBuf,
    pub cloud: PointCloud,
    /// Reference views in pair order that were fused.
    pub refs: Vec<usize>,
    /// Reference views of pair.txt not fused, and why (in pair order).
    pub skipped: Vec<SkippedView>,
    /// Sources left out of a fused reference's tests, and why.
    pub dropped_sources: Vec<DroppedSource>,
    /// Whose views were read: the infer run's settings key, or another
    /// tool's files.
    pub run: OutputRun,
}

impl FusionReport {
    /// What fusion left out and why, one line per view.
    pub fn skipped_lines(&self) -> Vec<String> {
        let mut lines: Vec<String> = self
            .skipped
            .iter()
            .map(|v| format!("skipped reference view {}: {}", v.id, v.reason))
            .collect();
        lines.extend(self.dropped_sources.iter().map(|d| {
            format!(
                "view {}: source {} left out: {}",
                d.reference, d.source, d.reason
            )
        }));
        lines
    }
}

/// A reference view [`fuse_scene`] did not fuse.
#[derive(Debug, Clone, PartialEq)]
pub struct SkippedView {
    pub id: usize,
    pub reason: String,
}

/// A source of a fused reference that was left out of its tests.
#[derive(Debug, Clone, PartialEq)]
pub struct DroppedSource {
    pub reference: usize,
    pub source: usize,
    pub reason: String,
}

/// The files fusion reads of a reference view and of a source view
/// (relative to `OUT/<scene>`, as the markers list them).
fn needed_files(id: usize, reference: bool) -> Vec<String> {
    let f = official_files(id);
    // depth, confidence final, stage2, stage1, cam, image
    let picks: &[usize] = if reference {
        &[0, 3, 4, 5, 6, 7]
    } else {
        &[0, 3, 6]
    };
    picks.iter().map(|&i| f[i].clone()).collect()
}

/// The plan restricted to the views of `run`
/// ([`view_state`]): a reference that is not current is skipped; a source
/// that is not current is dropped from its reference's tests, and a
/// reference left with fewer sources than `method` needs is skipped.
#[allow(clippy::type_complexity)]
fn current_plan(
    view_dir: &Path,
    run: &OutputRun,
    plan: Vec<(usize, Vec<usize>)>,
    method: Method,
) -> (
    Vec<(usize, Vec<usize>)>,
    Vec<SkippedView>,
    Vec<DroppedSource>,
) {
    let min = if method == Method::DypcdDtu { 2 } else { 1 };
    let mut states: BTreeMap<(usize, bool), ViewState> = BTreeMap::new();
    let mut state = |id: usize, reference: bool| {
        states
            .entry((id, reference))
            .or_insert_with(|| view_state(view_dir, id, run, &needed_files(id, reference)))
            .clone()
    };
    let (mut kept, mut skipped, mut dropped) = (Vec::new(), Vec::new(), Vec::new());
    for (r, sources) in plan {
        let s = state(r, true);
        if s != ViewState::Current {
            skipped.push(SkippedView {
                id: r,
                reason: s.reason(),
            });
            continue;
        }
        let total = sources.len();
        let mut usable = Vec::with_capacity(total);
        let mut lost = Vec::new();
        for src in sources {
            match state(src, false) {
                ViewState::Current => usable.push(src),
                other => lost.push(DroppedSource {
                    reference: r,
                    source: src,
                    reason: other.reason(),
                }),
            }
        }
        if usable.len() < min {
            skipped.push(SkippedView {
                id: r,
                reason: format!(
                    "{} of its {total} sources current ({} needs {min})",
                    usable.len(),
                    method.name()
                ),
            });
            continue;
        }
        dropped.extend(lost);
        kept.push((r, usable));
    }
    (kept, skipped, dropped)
}

/// The reference views with sources, and their source lists; checks
/// `1 ≤ S ≤ 10` (dypcd_dtu: `2 ≤ S`).
fn plan(pair: &PairFile, pair_path: &Path, method: Method) -> Result<Vec<(usize, Vec<usize>)>> {
    let mut plan = Vec::new();
    for e in &pair.entries {
        let sources = e.source_ids();
        if sources.is_empty() {
            continue;
        }
        let min = if method == Method::DypcdDtu { 2 } else { 1 };
        if sources.len() < min || sources.len() > MAX_LEVEL {
            return Err(MvsError::dataset(
                pair_path,
                format!(
                    "reference view {} lists {} sources; {} supports {min} to {MAX_LEVEL} \
                     (its levels are defined for l = 2 .. 10, SPEC §9.2)",
                    e.ref_id,
                    sources.len(),
                    method.name()
                ),
            ));
        }
        if let Some(s) = sources.iter().find(|&&s| s == e.ref_id) {
            return Err(MvsError::dataset(
                pair_path,
                format!("reference view {} lists itself ({s}) as a source", e.ref_id),
            ));
        }
        plan.push((e.ref_id, sources));
    }
    Ok(plan)
}

/// The mask PNG paths of reference `id`: `[photo, geo, final]`.
pub fn mask_paths(view_dir: &Path, id: usize) -> [PathBuf; 3] {
    ["photo", "geo", "final"].map(|k| view_dir.join("mask").join(format!("{id:08}_{k}.png")))
}

fn write_mask(path: &Path, h: usize, w: usize, m: &[bool]) -> Result<()> {
    write_gray(
        path,
        &GrayImage {
            height: h,
            width: w,
            data: m.iter().map(|&b| if b { 255 } else { 0 }).collect(),
        },
    )
}

/// Points of one view: `X_world = E_r⁻¹ [D* K_r⁻¹ [x, y, 1]; 1]` (f64,
/// stored f32) where `keep`, row-major; colour `⌊(b / 255) · 255⌋` in f32 (SPEC §9.4).
fn view_points(
    view: &LoadedView,
    cam_path: &Path,
    filter: &ViewFilter,
    rgb: &[u8],
    cloud: &mut PointCloud,
) -> Result<()> {
    let singular = || MvsError::dataset(cam_path, "singular intrinsic or extrinsic matrix");
    let k_inv = view.camera.intrinsic.try_inverse().ok_or_else(singular)?;
    let e_inv = view.camera.extrinsic.try_inverse().ok_or_else(singular)?;
    for y in 0..view.height {
        for x in 0..view.width {
            let i = y * view.width + x;
            if !filter.keep[i] {
                continue;
            }
            let cam = k_inv * Vector3::new(x as f64, y as f64, 1.0) * filter.fused[i];
            let world = e_inv * cam.push(1.0);
            cloud
                .points
                .push([world.x as f32, world.y as f32, world.z as f32]);
            let c = &rgb[3 * i..3 * i + 3];
            cloud
                .colors
                .push([0, 1, 2].map(|k| (c[k] as f32 / 255.0 * 255.0) as u8));
        }
    }
    Ok(())
}

/// Filters and fuses one scene (module docs), calling `on_view` after each
/// reference view. Writes the masks and the PLY; returns the cloud too.
pub fn fuse_scene(
    paths: &FusionPaths,
    config: &FusionConfig,
    on_view: &(dyn Fn() + Sync),
) -> Result<FusionReport> {
    config.validate()?;
    let view_dir = paths.view_dir();
    if !view_dir.is_dir() {
        return Err(MvsError::dataset(
            &view_dir,
            "not a folder; expected the per-view outputs of lamvs infer \
             (depth_est/, confidence/, cams/, images/, SPEC §8.4)",
        ));
    }
    let pair = read_pair(&paths.pair)?;
    let plan = plan(&pair, &paths.pair, config.method)?;
    if plan.is_empty() {
        return Err(MvsError::dataset(
            &paths.pair,
            "no reference view with sources; nothing to fuse",
        ));
    }
    // Only the views of the scene's current infer run are read: a view
    // whose marker is missing or carries other settings (a killed rerun
    // with other settings) is skipped as a reference and as a source.
    let run = output_run(&view_dir)?;
    let (plan, skipped, dropped_sources) = current_plan(&view_dir, &run, plan, config.method);
    if plan.is_empty() {
        let list: Vec<String> = skipped
            .iter()
            .map(|s| format!("view {}: {}", s.id, s.reason))
            .collect();
        return Err(MvsError::dataset(
            &view_dir,
            format!(
                "no reference view is usable ({}): {}",
                run.describe(),
                list.join("; ")
            ),
        ));
    }
    let mut ids: Vec<usize> = plan
        .iter()
        .flat_map(|(r, s)| std::iter::once(*r).chain(s.iter().copied()))
        .collect();
    ids.sort_unstable();
    ids.dedup();
    // Every view fused must have its files before any work starts (the
    // markers list them; this names the file if one went missing since).
    for (r, sources) in &plan {
        for &id in std::iter::once(r).chain(sources) {
            let files = ViewFiles::new(&view_dir, id);
            let needed: Vec<&PathBuf> = if id == *r {
                vec![
                    &files.depth,
                    &files.conf[0],
                    &files.conf[1],
                    &files.conf[2],
                    &files.cam,
                    &files.image,
                ]
            } else {
                vec![&files.depth, &files.conf[2], &files.cam]
            };
            if let Some(missing) = needed.into_iter().find(|p| !p.is_file()) {
                return Err(MvsError::dataset(
                    &paths.pair,
                    format!(
                        "view {id} ({} of reference {r}) has no {} (expected the files \
                         lamvs infer writes, SPEC §8.4)",
                        if id == *r {
                            "listed as reference"
                        } else {
                            "a source"
                        },
                        missing.display()
                    ),
                ));
            }
        }
    }
    let refs: Vec<usize> = plan.iter().map(|(r, _)| *r).collect();
    plan_memory(&view_dir, &ids, &refs)?;
    let scales = match config.method {
        Method::DypcdDtu => abs_scales(config, &paths.scene_dir, &refs)?,
        Method::Dypcd => AbsScale {
            per_view: refs.iter().map(|&r| (r, 1.0)).collect(),
            overridden: false,
        },
    };
    // Fail on an unwritable output folder before the work.
    let mask_dir = view_dir.join("mask");
    std::fs::create_dir_all(&mask_dir)
        .map_err(|e| MvsError::io(&mask_dir, "creating the mask folder", e))?;
    let probe = mask_dir.join(".lamvs_write_probe");
    std::fs::write(&probe, b"")
        .map_err(|e| MvsError::io(&mask_dir, "writing into the mask folder", e))?;
    let _ = std::fs::remove_file(&probe);

    let loaded: Vec<LoadedView> = ids
        .par_iter()
        .map(|&id| load_view(&view_dir, id))
        .collect::<Result<_>>()?;
    let index: BTreeMap<usize, usize> = loaded.iter().enumerate().map(|(i, v)| (v.id, i)).collect();

    let per_view: Vec<(ViewReport, PointCloud)> = plan
        .par_iter()
        .map(|(r, sources)| -> Result<(ViewReport, PointCloud)> {
            let view = &loaded[index[r]];
            let files = ViewFiles::new(&view_dir, *r);
            let like = Some((view.height, view.width, files.depth.as_path()));
            let (_, _, c1) = read_map(&files.conf[0], like, "confidence")?;
            let (_, _, c2) = read_map(&files.conf[1], like, "confidence")?;
            let (ih, iw, rgb) = read_rgb8(&files.image)?;
            if (ih, iw) != (view.height, view.width) {
                return Err(MvsError::dataset(
                    &files.image,
                    format!(
                        "expected a {} x {} image (the size of {}), got {ih} x {iw}",
                        view.height,
                        view.width,
                        files.depth.display()
                    ),
                ));
            }
            let mut src = Vec::with_capacity(sources.len());
            for s in sources {
                let sv = &loaded[index[s]];
                let g = PairGeometry::new(&view.camera, &sv.camera).ok_or_else(|| {
                    MvsError::dataset(
                        &files.cam,
                        format!("views {r} and {s}: singular camera matrix"),
                    )
                })?;
                src.push((sv.maps(), g));
            }
            let scale = scales.per_view[r];
            let tests = config.level_tests(scale);
            let filter = filter_view(
                view.map(&view.depth),
                [view.map(&c1), view.map(&c2), view.map(&view.conf)],
                &src,
                &tests,
            );
            let [p_photo, p_geo, p_final] = mask_paths(&view_dir, *r);
            write_mask(&p_photo, view.height, view.width, &filter.photo)?;
            write_mask(&p_geo, view.height, view.width, &filter.geo)?;
            write_mask(&p_final, view.height, view.width, &filter.keep)?;
            let mut cloud = PointCloud::default();
            view_points(view, &files.cam, &filter, &rgb, &mut cloud)?;
            on_view();
            Ok((
                ViewReport {
                    id: *r,
                    sources: sources.len(),
                    pixels: view.height * view.width,
                    photo: filter.photo.iter().filter(|&&b| b).count(),
                    geo: filter.geo.iter().filter(|&&b| b).count(),
                    points: cloud.points.len(),
                    abs_scale: scale,
                },
                cloud,
            ))
        })
        .collect::<Result<_>>()?;
    let total: usize = per_view.iter().map(|(_, c)| c.points.len()).sum();
    let mut cloud = PointCloud {
        points: Vec::with_capacity(total),
        colors: Vec::with_capacity(total),
    };
    let mut views = Vec::with_capacity(per_view.len());
    for (report, part) in per_view {
        cloud.points.extend_from_slice(&part.points);
        cloud.colors.extend_from_slice(&part.colors);
        views.push(report);
    }
    let ply = paths.out.join(ply_name(&paths.scene, config.method));
    write_ply(&ply, &cloud, PlyFormat::BinaryLittleEndian)?;
    Ok(FusionReport {
        views,
        ply,
        cloud,
        refs,
        skipped,
        dropped_sources,
        run,
    })
}

/// Human-readable lines on the thresholds used (the dypcd_dtu scaling rule).
pub fn describe_thresholds(config: &FusionConfig, scales: &AbsScale) -> Vec<String> {
    let fmt = |v: &[f64]| {
        v.iter()
            .map(|x| {
                format!("{x:.6}")
                    .trim_end_matches('0')
                    .trim_end_matches('.')
                    .to_string()
            })
            .collect::<Vec<_>>()
            .join(" ")
    };
    let mut lines = vec![format!(
        "photometric: stage1 conf > {}, stage2 conf > {}, final conf > {}",
        config.conf[0], config.conf[1], config.conf[2]
    )];
    match config.method {
        Method::Dypcd => {
            let d: Vec<f64> = (2..=MAX_LEVEL)
                .map(|l| l as f64 * config.dist_base)
                .collect();
            let r: Vec<f64> = (2..=MAX_LEVEL)
                .map(|l| l as f64 * config.rel_diff_base)
                .collect();
            lines.push(format!(
                "dypcd levels l = 2..10: dist < l*{} px = {}; rel depth diff < l*{:.6} = {}",
                config.dist_base,
                fmt(&d),
                config.rel_diff_base,
                fmt(&r)
            ));
        }
        Method::DypcdDtu => {
            let d: Vec<f64> = (0..LEVELS)
                .map(|k| config.dist_start + config.dist_step * k as f64)
                .collect();
            lines.push(format!(
                "dypcd_dtu levels l = 2..10: dist < {} px; source conf > {}",
                fmt(&d),
                config.src_conf
            ));
            let values: Vec<f64> = scales.per_view.values().copied().collect();
            let (lo, hi) = values
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
                    (a.min(v), b.max(v))
                });
            let rule = if scales.overridden {
                "given by --abs-scale".to_string()
            } else {
                format!(
                    "s = interval' / {DTU_INTERVAL:.2} (DTU's interval in mm), interval' from \
                     the scene's cams depth lines (SPEC §8.2: L = {}, x{})",
                    config.num_depth, config.interval_scale
                )
            };
            lines.push(format!(
                "absolute depth diff < {} * (l - 1) * s  [{rule}]",
                config.abs_diff_base
            ));
            let at = |s: f64| -> Vec<f64> {
                (0..LEVELS)
                    .map(|k| config.abs_diff_base * (k + 1) as f64 * s)
                    .collect()
            };
            if lo == hi {
                lines.push(format!(
                    "  s = {lo} for all {} views: {}",
                    values.len(),
                    fmt(&at(lo))
                ));
            } else {
                lines.push(format!(
                    "  s = {lo:.6} .. {hi:.6} over {} views: {} .. {}",
                    values.len(),
                    fmt(&at(lo)),
                    fmt(&at(hi))
                ));
            }
        }
    }
    lines
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ply_names_follow_the_official_rule() {
        assert_eq!(ply_name("scan1", Method::DypcdDtu), "mvsnet001_l3.ply");
        assert_eq!(ply_name("scan118", Method::DypcdDtu), "mvsnet118_l3.ply");
        assert_eq!(ply_name("scan1", Method::Dypcd), "scan1.ply");
        assert_eq!(ply_name("Family", Method::DypcdDtu), "Family.ply");
        assert_eq!(ply_name("scanx", Method::DypcdDtu), "scanx.ply");
    }

    #[test]
    fn dtu_interval_gives_scale_one() {
        let line = crate::io::cam::DepthLine {
            depth_min: 425.0,
            interval: 2.5,
            num: Some(192.0),
            depth_max: Some(905.0),
        };
        assert_eq!(
            line.step(DepthStepRule::Rescaled, 192, 1.06) / DTU_INTERVAL,
            1.0
        );
        let two = crate::io::cam::DepthLine {
            num: None,
            depth_max: None,
            ..line
        };
        assert_eq!(
            two.step(DepthStepRule::Rescaled, 192, 1.06) / DTU_INTERVAL,
            1.0
        );
    }

    #[test]
    fn level_tables_match_the_spec() {
        let t = FusionConfig::new(Method::DypcdDtu).level_tests(1.0);
        assert!((t.dist[0] - 0.65).abs() < 1e-12 && (t.dist[8] - 1.05).abs() < 1e-12);
        assert_eq!(t.depth[0], 0.25);
        assert_eq!(t.depth[8], 2.25);
        let t = FusionConfig::new(Method::Dypcd).level_tests(7.0);
        assert_eq!(t.dist[0], 0.5);
        assert_eq!(t.dist[8], 2.5);
        assert_eq!(t.depth[0], (2.0f64 / 1300.0) as f32);
    }
}
