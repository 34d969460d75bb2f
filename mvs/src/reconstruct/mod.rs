//! Photographs to a point cloud in one call: the cameras by COLMAP
//! (structure from motion, CPU SIFT), then lamvs's own import, inference,
//! fusion and a picture, with a report. `lamvs reconstruct PHOTOS --out DIR`
//! is this module.
//!
//! ```text
//! step      does                                              writes under DIR
//! features  colmap feature_extractor (CPU SIFT)               colmap/features.db, colmap/image_list.txt
//! matches   colmap exhaustive_matcher (CPU)                   colmap/database.db
//! mapper    colmap mapper, model_converter (TXT)              colmap/sparse/{k}/, colmap/model/
//! import    the largest model -> MVSNet test layout           scene/  (import::colmap)
//! infer     the test recipe, every view (SPEC §8)             infer/scene/  (crate::infer)
//! fuse      depth filtering and fusion (SPEC §9)              infer/scene.ply, infer/scene/mask/
//! render    reference | cloud, from the middle view's camera  render.png
//! (always)  the report                                        report.json
//! ```
//!
//! COLMAP's output goes to `DIR/colmap.log`. Each step is resumable: it
//! ends by writing its completion marker ([`steps`]), and a rerun skips a
//! step whose marker has the same key (its settings and the step before it)
//! and whose files are intact, so a run killed or failed in any step goes on
//! from there; a changed setting redoes that step and every one after it.
//! COLMAP writes into `*.partial` names that are renamed when it succeeds,
//! so a killed COLMAP never leaves a half database under the final name.
//! Inference additionally resumes view by view (its own per-view markers)
//! when it was interrupted with the same key. The photographs enter the first
//! key by name, size and modification time; COLMAP's version is recorded (in
//! the markers and the report) but is no part of any key, so upgrading COLMAP
//! does not throw away a finished matching (`redo` does).
//!
//! Photographs COLMAP cannot register are named in the report and left out;
//! fewer registered photographs (with a depth range) than the `N'` views
//! inference takes is an error that says so, as is a folder with fewer
//! photographs than that to start with.

pub mod colmap;
pub mod photos;
mod report;
mod sfm;
pub mod steps;

use crate::error::{MvsError, Result};
use crate::fusion::{abs_scales, describe_thresholds, fuse_scene, FusionConfig, FusionPaths};
use crate::import::colmap::{colmap_scene, CameraModel, ColmapImportConfig, ColmapModel};
use crate::import::scene::write_scene;
use crate::infer::{
    load_model, plan_scene, resolve_scene, run_scene, write_manifest, InferSettings, Preset,
    SceneOverrides, SceneSettings, Shard,
};
use colmap::{progress_in_line, Colmap};
use photos::{check_decodes, scan_photos, PhotoScan};
pub use report::{
    FuseDetails, ImportDetails, InferDetails, MapperDetails, ReconstructReport, RenderDetails,
    StepRecord, ViewRange,
};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use sfm::{features, mapper, matches};
use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;
use steps::{list_files, remove_outputs, step_key, Marker};

/// The name of the imported scene folder (`DIR/scene`), hence of the
/// inference output `DIR/infer/scene/` and the cloud `DIR/infer/scene.ply`.
pub const SCENE_NAME: &str = "scene";

/// The steps, in order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Step {
    Features,
    Matches,
    Mapper,
    Import,
    Infer,
    Fuse,
    Render,
}

impl Step {
    pub const ALL: [Step; 7] = [
        Step::Features,
        Step::Matches,
        Step::Mapper,
        Step::Import,
        Step::Infer,
        Step::Fuse,
        Step::Render,
    ];

    /// The name in markers, the report and `--redo`.
    pub fn name(self) -> &'static str {
        match self {
            Step::Features => "features",
            Step::Matches => "matches",
            Step::Mapper => "mapper",
            Step::Import => "import",
            Step::Infer => "infer",
            Step::Fuse => "fuse",
            Step::Render => "render",
        }
    }

    /// What the step does, for progress lines.
    pub fn describe(self) -> &'static str {
        match self {
            Step::Features => "COLMAP feature extraction",
            Step::Matches => "COLMAP matching",
            Step::Mapper => "COLMAP mapper",
            Step::Import => "import to the test layout",
            Step::Infer => "inference",
            Step::Fuse => "fusion",
            Step::Render => "picture",
        }
    }
}

/// Where the weights come from.
#[derive(Debug, Clone, PartialEq)]
pub enum ModelSource {
    /// The shipped model ([`crate::infer::shipped::SHIPPED_MODEL`]), written
    /// to `DIR/model.safetensors`.
    Shipped,
    /// A safetensors file with the official names.
    File(PathBuf),
}

/// COLMAP's settings. The defaults are COLMAP's except where a small set of
/// photographs needs otherwise (the two inlier counts and the model size).
#[derive(Debug, Clone, PartialEq)]
pub struct SfmConfig {
    /// The camera model COLMAP fits (any model `lamvs import colmap` reads;
    /// the distorted ones are undistorted at import). Default SIMPLE_RADIAL
    /// (COLMAP's default: a focal length, the principal point and one radial
    /// term, right for phone photographs).
    pub camera_model: CameraModel,
    /// One camera shared by every photograph (one phone, no zoom change).
    /// Default true; photographs of different sizes need false.
    pub single_camera: bool,
    /// SIFT runs on the photographs shrunk to this longest side, pixels.
    /// Default 3200 (COLMAP's).
    pub max_image_size: usize,
    /// Most SIFT features per photograph. Default 8192 (COLMAP's).
    pub max_features: usize,
    /// Least 2-D–3-D inliers to register a photograph. Default 15 (COLMAP:
    /// 30, tuned for large collections: on the 16 temple photographs COLMAP
    /// 3.8's defaults register 13, these 16).
    pub abs_pose_min_inliers: usize,
    /// Least inlier matches of the initial pair. Default 50 (COLMAP: 100).
    pub init_min_inliers: usize,
    /// Smallest model COLMAP keeps, in photographs. Default 3 (COLMAP: 10,
    /// which would discard every model of a set of 8 photographs; models
    /// smaller than the `N'` inference needs are refused by lamvs with a
    /// message instead).
    pub min_model_size: usize,
}

impl Default for SfmConfig {
    fn default() -> Self {
        SfmConfig {
            camera_model: CameraModel::SimpleRadial,
            single_camera: true,
            max_image_size: 3200,
            max_features: 8192,
            abs_pose_min_inliers: 15,
            init_min_inliers: 50,
            min_model_size: 3,
        }
    }
}

impl SfmConfig {
    /// Names the first bad field.
    pub fn validate(&self) -> Result<()> {
        crate::check::count_in(
            "max_image_size",
            self.max_image_size,
            100,
            crate::check::MAX_SIDE,
        )?;
        crate::check::count_in("max_features", self.max_features, 100, 1_000_000)?;
        crate::check::count_in("abs_pose_min_inliers", self.abs_pose_min_inliers, 3, 10_000)?;
        crate::check::count_in("init_min_inliers", self.init_min_inliers, 3, 10_000)?;
        crate::check::count_in("min_model_size", self.min_model_size, 2, 100_000)
    }

    fn json(&self) -> Value {
        json!({
            "camera_model": self.camera_model.name(),
            "single_camera": self.single_camera,
            "max_image_size": self.max_image_size,
            "max_features": self.max_features,
        })
    }
}

/// Everything a run needs.
#[derive(Debug, Clone)]
pub struct ReconstructConfig {
    /// The folder of photographs ([`photos`]).
    pub photos: PathBuf,
    /// The run folder (created).
    pub out: PathBuf,
    /// The COLMAP program; `None`: `colmap` on `PATH`.
    pub colmap: Option<PathBuf>,
    pub sfm: SfmConfig,
    /// Depth ranges and view selection of the import. Its `depth.num_depth`
    /// must equal `infer.num_depth` (one `L` for the depth lines and the
    /// hypotheses).
    pub import: ColmapImportConfig,
    pub model: ModelSource,
    /// The network and run settings. `model` and `out` are this run's:
    /// [`ReconstructConfig::new`] sets them (the model file, `DIR/infer`);
    /// the run takes every view (no shard, no `ref_ids`).
    pub infer: InferSettings,
    /// `N'` and the size limit, over the preset's.
    pub scene: SceneOverrides,
    /// Fusion; its `num_depth` and `interval_scale` must equal the inference's.
    pub fusion: FusionConfig,
    /// Splat radius of the picture, pixels.
    pub splat: usize,
    /// Redo this step and every one after it even if complete.
    pub redo: Option<Step>,
}

/// The files of a run under `dir`.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    pub dir: PathBuf,
}

impl Layout {
    pub fn new(dir: impl Into<PathBuf>) -> Layout {
        Layout { dir: dir.into() }
    }
    /// COLMAP's captured output.
    pub fn log(&self) -> PathBuf {
        self.dir.join("colmap.log")
    }
    /// The weights written for [`ModelSource::Shipped`].
    pub fn shipped_model(&self) -> PathBuf {
        self.dir.join("model.safetensors")
    }
    /// The imported scene (MVSNet test layout).
    pub fn scene(&self) -> PathBuf {
        self.dir.join(SCENE_NAME)
    }
    /// The inference output root (`infer/scene/` inside).
    pub fn infer(&self) -> PathBuf {
        self.dir.join("infer")
    }
    pub fn render(&self) -> PathBuf {
        self.dir.join("render.png")
    }
    pub fn report(&self) -> PathBuf {
        self.dir.join("report.json")
    }
}

impl ReconstructConfig {
    /// The defaults of every step for `photos` → `out` with `model`: the
    /// dtu preset (`N' = 5`), the import's 1–99 % depth percentiles with
    /// margin 0.1, dypcd_dtu fusion, splat 1.
    pub fn new(photos: impl Into<PathBuf>, out: impl Into<PathBuf>, model: ModelSource) -> Self {
        let out = out.into();
        let layout = Layout::new(&out);
        let model_path = match &model {
            ModelSource::Shipped => layout.shipped_model(),
            ModelSource::File(p) => p.clone(),
        };
        ReconstructConfig {
            photos: photos.into(),
            colmap: None,
            sfm: SfmConfig::default(),
            import: ColmapImportConfig::default(),
            model,
            infer: InferSettings {
                model: model_path,
                preset: Preset::Dtu,
                network: Preset::Dtu.network(),
                num_depth: 192,
                interval_scale: 1.06,
                out: layout.infer(),
                batch: 1,
                shard: Shard::default(),
                ref_ids: None,
                force: false,
                pictures: true,
                // photographs ranked by shared points may leave a view few
                // sources; the reference test loader's padding, as documented
                pad_sources: true,
            },
            scene: SceneOverrides::default(),
            fusion: FusionConfig::new(crate::fusion::Method::DypcdDtu),
            splat: 1,
            redo: None,
            out,
        }
    }

    /// The inference settings of the scene (`N'`, size limit).
    pub fn scene_settings(&self) -> SceneSettings {
        resolve_scene(self.infer.preset, &self.scene, None, SCENE_NAME)
    }

    /// Checks every part and that they agree; names the first bad field.
    pub fn validate(&self) -> Result<()> {
        self.sfm.validate()?;
        self.import.depth.validate()?;
        crate::check::at_least("max_sources", self.import.max_sources, 1)?;
        self.infer.validate()?;
        self.fusion.validate()?;
        let layout = Layout::new(&self.out);
        if self.infer.out != layout.infer() {
            return Err(MvsError::invalid(
                "infer.out",
                format!(
                    "expected the run's {} (ReconstructConfig::new sets it), got {}",
                    layout.infer().display(),
                    self.infer.out.display()
                ),
            ));
        }
        if self.infer.shard != Shard::default() || self.infer.ref_ids.is_some() {
            return Err(MvsError::invalid(
                "infer.shard",
                "a reconstruction infers every view (no shard, no ref_ids)",
            ));
        }
        if self.import.depth.num_depth != self.infer.num_depth
            || self.fusion.num_depth != self.infer.num_depth
            || self.fusion.interval_scale != self.infer.interval_scale
        {
            return Err(MvsError::invalid(
                "num_depth",
                format!(
                    "the import's L ({}), the inference's ({}, scale {}) and fusion's ({}, scale {}) \
                     must agree",
                    self.import.depth.num_depth,
                    self.infer.num_depth,
                    self.infer.interval_scale,
                    self.fusion.num_depth,
                    self.fusion.interval_scale
                ),
            ));
        }
        crate::check::count_in("splat", self.splat, 0, 16)?;
        let scene = self.scene_settings();
        crate::infer::settings::validate_views(scene.n_views)?;
        crate::infer::settings::validate_max_size((scene.max_h, scene.max_w))?;
        Ok(())
    }
}

/// What a run reports while it works. Called from worker threads too.
pub trait Progress: Sync {
    /// `step` begins; `total` units (0: not known yet) of `unit`.
    fn begin(&self, step: Step, total: u64, unit: &str);
    /// Units of the current step done so far (and the total if it changed).
    fn position(&self, done: u64, total: u64);
    /// `step` ended after `seconds`, or was skipped as complete (`seconds`
    /// is then the time it took when it ran).
    fn end(&self, step: Step, seconds: f64, skipped: bool);
    /// A line for the user.
    fn note(&self, text: &str);
}

/// No progress output.
pub struct Silent;

impl Progress for Silent {
    fn begin(&self, _: Step, _: u64, _: &str) {}
    fn position(&self, _: u64, _: u64) {}
    fn end(&self, _: Step, _: f64, _: bool) {}
    fn note(&self, _: &str) {}
}

/// "too few photographs" for `what` (a count and what it counts).
fn too_few(dir: &Path, what: String, n_views: usize) -> MvsError {
    MvsError::dataset(
        dir,
        format!(
            "{what}; inference needs at least N' = {n_views} views (--views) that COLMAP \
             registers: take more photographs with more overlap, 20-60 all around the object \
             (docs/data.md, \"Your own photos\")"
        ),
    )
}

fn write_json(path: &Path, value: &Value) -> Result<()> {
    let text = serde_json::to_string_pretty(value)
        .map_err(|e| MvsError::invalid("json", e.to_string()))?;
    crate::io::write_atomic(path, format!("{text}\n").as_bytes())
}

fn rename(from: &Path, to: &Path) -> Result<()> {
    std::fs::rename(from, to).map_err(|e| MvsError::io(from, "renaming into place", e))
}

fn details<T: for<'de> Deserialize<'de>>(m: &Marker) -> Option<T> {
    serde_json::from_value(m.details.clone()).ok()
}

fn to_value<T: Serialize>(v: &T) -> Result<Value> {
    serde_json::to_value(v).map_err(|e| MvsError::invalid("details", e.to_string()))
}

/// One run's state between steps.
struct Run<'a> {
    config: &'a ReconstructConfig,
    layout: Layout,
    progress: &'a dyn Progress,
    scan: PhotoScan,
    /// Absolute, for COLMAP (which runs with its own paths).
    photos_abs: PathBuf,
    colmap: Option<Colmap>,
    upstream: String,
    /// The key of the step running.
    key: String,
    records: Vec<StepRecord>,
}

impl Run<'_> {
    fn colmap(&mut self) -> Result<&Colmap> {
        if self.colmap.is_none() {
            let program = colmap::locate(self.config.colmap.as_deref())?;
            let probed = Colmap::probe(
                &program,
                &[
                    "feature_extractor",
                    "exhaustive_matcher",
                    "mapper",
                    "model_converter",
                ],
            )?;
            self.progress
                .note(&format!("using {} ({})", probed.version, program.display()));
            self.colmap = Some(probed);
        }
        self.colmap
            .as_ref()
            .ok_or_else(|| MvsError::tool("colmap", "not located"))
    }

    /// Runs `step` unless complete: `settings` are its own, `body` does the
    /// work and returns the files (relative) and details. A complete marker
    /// whose details do not read as `T` (another lamvs version) is redone.
    fn step<T: for<'de> Deserialize<'de>>(
        &mut self,
        step: Step,
        settings: Value,
        body: impl FnOnce(&mut Self) -> Result<(Vec<(String, u64)>, Value)>,
    ) -> Result<T> {
        let key = step_key(&settings, &self.upstream);
        let redo = self.config.redo.is_some_and(|r| r <= step);
        if !redo {
            let complete = Marker::complete(&self.layout.dir, step.name(), &key)
                .and_then(|m| details::<T>(&m).map(|d| (m, d)));
            if let Some((m, d)) = complete {
                self.progress.end(step, m.seconds, true);
                self.records.push(StepRecord {
                    step,
                    ran: false,
                    seconds: m.seconds,
                });
                self.upstream = m.output_id;
                return Ok(d);
            }
        }
        let t0 = Instant::now();
        // The old marker goes first: a step killed half-way is never complete.
        let marker = format!("steps/{}.json", step.name());
        remove_outputs(&self.layout.dir, &[marker.as_str()])?;
        self.key = key.clone();
        let (files, details_json) = body(self)?;
        let seconds = t0.elapsed().as_secs_f64();
        let m = Marker::completed(step.name(), key, settings, files, seconds, details_json);
        let d = details::<T>(&m).ok_or_else(|| {
            MvsError::invalid(
                "details",
                format!("step {} wrote unreadable details", step.name()),
            )
        })?;
        m.write(&self.layout.dir)?;
        self.progress.end(step, seconds, false);
        self.records.push(StepRecord {
            step,
            ran: true,
            seconds,
        });
        self.upstream = m.output_id;
        Ok(d)
    }

    fn log(&self) -> PathBuf {
        self.layout.log()
    }

    /// Runs `colmap sub args`, turning its counters into progress with
    /// `total` units (0: the counter's own total).
    fn run_colmap(&mut self, sub: &str, args: Vec<OsString>, total: u64) -> Result<()> {
        let log = self.log();
        let progress = self.progress;
        let colmap = self.colmap()?.clone();
        colmap.run(sub, &args, &log, &|line| {
            if let Some((done, n)) = progress_in_line(line) {
                progress.position(done, if n > 0 { n } else { total });
            }
        })
    }
}

fn os(s: impl Into<OsString>) -> OsString {
    s.into()
}

/// Import: the model to `scene/` (test layout), skipping views without a
/// depth range.
fn import(run: &mut Run, mapper: &MapperDetails) -> Result<(Vec<(String, u64)>, Value)> {
    let dir = run.layout.dir.clone();
    remove_outputs(&dir, &[SCENE_NAME])?;
    let (scene, report) = colmap_scene(
        &dir.join(&mapper.model_dir),
        &run.scan.dir,
        &run.config.import,
    )?;
    let n_views = run.config.scene_settings().n_views;
    if scene.views.len() < n_views {
        return Err(too_few(
            &run.scan.dir,
            format!(
                "COLMAP registered {} of {} photographs and {} of them have a depth range",
                mapper.registered.len(),
                run.scan.photos.len(),
                scene.views.len()
            ),
            n_views,
        ));
    }
    run.progress
        .begin(Step::Import, scene.views.len() as u64, "views");
    let done = AtomicU64::new(0);
    let progress = run.progress;
    write_scene(&run.layout.scene(), &scene, &|| {
        progress.position(done.fetch_add(1, Ordering::Relaxed) + 1, 0)
    })?;
    let details = ImportDetails {
        views: scene.views.len(),
        skipped: scene.skipped.clone(),
        undistorted: report.undistorted,
        depth_ranges: scene
            .views
            .iter()
            .enumerate()
            .map(|(id, v)| ViewRange {
                id,
                name: v.name.clone(),
                depth_min: v.depth.depth_min,
                depth_max: v.depth.depth_max.unwrap_or(
                    v.depth.depth_min + v.depth.interval * run.config.import.depth.num_depth as f64,
                ),
            })
            .collect(),
    };
    Ok((list_files(&dir, &[SCENE_NAME])?, to_value(&details)?))
}

/// Inference on every view of `scene/`; resumes view by view after an
/// interruption with the same key.
fn infer(run: &mut Run) -> Result<(Vec<(String, u64)>, Value)> {
    let dir = run.layout.dir.clone();
    let key = run.key.clone();
    let started = dir.join("steps/infer.started");
    let resume = std::fs::read_to_string(&started).is_ok_and(|k| k.trim() == key)
        && run.config.redo.is_none_or(|r| r > Step::Infer);
    let view_dir = format!("infer/{SCENE_NAME}");
    if !resume {
        remove_outputs(&dir, &[view_dir.as_str()])?;
        crate::io::write_atomic(&started, format!("{key}\n").as_bytes())?;
    }
    let settings = &run.config.infer;
    let scene = run.config.scene_settings();
    let mut model = load_model(&settings.model, &settings.network)?;
    let plan = plan_scene(&run.layout.scene(), &scene, settings, &model.digest)?;
    if let Some(&(h, w)) = plan
        .views
        .iter()
        .map(|v| &v.size)
        .max_by_key(|(h, w)| h * w)
    {
        crate::check::fits_in_memory(
            "max_size",
            &format!("inference at {h}x{w}, {} views", scene.n_views),
            crate::check::network_bytes(
                &settings.network,
                settings.batch,
                scene.n_views,
                h,
                w,
                false,
            ),
        )?;
    }
    write_manifest(&plan, settings, &model)?;
    let total = plan.views.len() as u64;
    run.progress.begin(Step::Infer, total, "views");
    let complete = plan.views.iter().filter(|v| v.complete).count() as u64;
    run.progress.position(complete, total);
    let progress = run.progress;
    let mut done = complete;
    let summary = run_scene(&mut model.net, &plan, settings, &mut |_| {
        done += 1;
        progress.position(done, total);
    })?;
    let mut sizes: Vec<(usize, usize)> = plan.views.iter().map(|v| v.size).collect();
    sizes.sort();
    sizes.dedup();
    let details = InferDetails {
        views: plan.views.len(),
        inferred: summary.inferred,
        sizes,
        n_views: scene.n_views,
        model_fnv1a64: model.digest.clone(),
    };
    let mut outputs = vec![
        format!("{view_dir}/depth_est"),
        format!("{view_dir}/confidence"),
        format!("{view_dir}/cams"),
        format!("{view_dir}/images"),
        format!("{view_dir}/done"),
        format!("{view_dir}/infer.json"),
    ];
    if settings.pictures {
        outputs.push(format!("{view_dir}/pictures"));
    }
    let outputs: Vec<&str> = outputs.iter().map(String::as_str).collect();
    Ok((list_files(&dir, &outputs)?, to_value(&details)?))
}

/// Fusion into `infer/scene.ply`.
fn fuse(run: &mut Run) -> Result<(Vec<(String, u64)>, Value)> {
    let dir = run.layout.dir.clone();
    let config = &run.config.fusion;
    let paths = FusionPaths::new(run.layout.infer(), run.layout.scene());
    let ply_rel = format!(
        "infer/{}",
        crate::fusion::ply_name(SCENE_NAME, config.method)
    );
    let mask_rel = format!("infer/{SCENE_NAME}/mask");
    remove_outputs(&dir, &[ply_rel.as_str(), mask_rel.as_str()])?;
    let pair = crate::io::pair::read_pair(&paths.pair)?;
    let refs: Vec<usize> = pair
        .entries
        .iter()
        .filter(|e| !e.sources.is_empty())
        .map(|e| e.ref_id)
        .collect();
    let scales = match config.method {
        crate::fusion::Method::DypcdDtu => abs_scales(config, &paths.scene_dir, &refs)?,
        crate::fusion::Method::Dypcd => crate::fusion::AbsScale {
            per_view: Default::default(),
            overridden: false,
        },
    };
    run.progress.begin(Step::Fuse, refs.len() as u64, "views");
    let done = AtomicU64::new(0);
    let progress = run.progress;
    let report = fuse_scene(&paths, config, &|| {
        progress.position(done.fetch_add(1, Ordering::Relaxed) + 1, 0)
    })?;
    for line in report.skipped_lines() {
        run.progress.note(&line);
    }
    if report.cloud.points.is_empty() {
        run.progress.note(
            "fusion kept no point: no pixel passed the confidence and reprojection tests \
             (see infer/scene/mask/ and the confidence pictures in infer/scene/pictures/)",
        );
    }
    let details = FuseDetails {
        points: report.cloud.points.len(),
        ply: ply_rel.clone(),
        refs: report.refs.clone(),
        pixels: report.views.iter().map(|v| v.pixels).sum(),
        photometric: report.views.iter().map(|v| v.photo).sum(),
        geometric: report.views.iter().map(|v| v.geo).sum(),
        thresholds: describe_thresholds(config, &scales),
    };
    Ok((
        list_files(&dir, &[ply_rel.as_str(), mask_rel.as_str()])?,
        to_value(&details)?,
    ))
}

/// The picture: reference | cloud, from the middle reference view.
fn render(run: &mut Run, fuse: &FuseDetails) -> Result<(Vec<(String, u64)>, Value)> {
    run.progress.begin(Step::Render, 1, "picture");
    let dir = run.layout.dir.clone();
    remove_outputs(&dir, &["render.png"])?;
    let view = fuse
        .refs
        .get(fuse.refs.len() / 2)
        .copied()
        .ok_or_else(|| MvsError::dataset(&run.layout.scene(), "no reference view was fused"))?;
    let cloud = crate::io::ply::read_ply(&dir.join(&fuse.ply))?;
    let view_dir = run.layout.infer().join(SCENE_NAME);
    let (picture, drawn) =
        crate::render::render_from_view(&cloud, &view_dir, view, run.config.splat)?;
    let landed = drawn.landed;
    let reference = crate::render::reference_picture(&view_dir, view)?;
    crate::viz::Picture::side_by_side(&[reference, picture], 4)?.write_png(&run.layout.render())?;
    run.progress.position(1, 1);
    let names = crate::io::read_text(&run.layout.scene().join("views.txt"))?;
    let view_name = names
        .lines()
        .filter_map(|l| l.split_once(' '))
        .find(|(id, _)| id.parse::<usize>().ok() == Some(view))
        .map(|(_, n)| n.to_string())
        .unwrap_or_default();
    let details = RenderDetails {
        view,
        view_name,
        points_in_view: landed,
        png: "render.png".into(),
    };
    Ok((list_files(&dir, &["render.png"])?, to_value(&details)?))
}

/// The model file, writing the shipped one when it is not there yet.
fn model_file(config: &ReconstructConfig) -> Result<()> {
    if config.model == ModelSource::Shipped {
        let path = &config.infer.model;
        let same = std::fs::read(path).is_ok_and(|b| b == crate::infer::shipped::SHIPPED_MODEL);
        if !same {
            crate::io::write_atomic(path, crate::infer::shipped::SHIPPED_MODEL)?;
        }
    }
    Ok(())
}

/// Runs (or resumes) a reconstruction (module docs) and writes its report.
pub fn reconstruct(
    config: &ReconstructConfig,
    progress: &dyn Progress,
) -> Result<ReconstructReport> {
    let start = Instant::now();
    config.validate()?;
    let layout = Layout::new(&config.out);
    // DIR may hold the photographs in a folder of its own, but nothing the
    // run writes may be (or hold) them or the model: DIR itself as the
    // photo folder would also make render.png a photograph of the next run.
    let mut inputs = vec![crate::check::Place::new("PHOTOS", &config.photos)];
    if let ModelSource::File(p) = &config.model {
        inputs.push(crate::check::Place::new("--model", p));
    }
    let mut outputs = crate::check::places_in(
        "--out",
        &layout.dir,
        &[
            "colmap",
            "colmap.log",
            SCENE_NAME,
            "infer",
            "steps",
            "render.png",
            "report.json",
        ],
    );
    if config.model == ModelSource::Shipped {
        outputs.push(crate::check::Place::new("--out", layout.shipped_model()));
    }
    crate::check::outputs_apart(&inputs, &outputs)?;
    std::fs::create_dir_all(&layout.dir).map_err(|e| MvsError::io(&layout.dir, "creating", e))?;
    // One run at a time writes DIR (its steps' markers describe one run).
    let _lock = crate::io::lock::lock_output(
        "out",
        &layout.dir,
        "lamvs reconstruct",
        crate::io::lock::LockMode::Exclusive,
    )?;

    // 0. The photographs, and what can be refused before COLMAP runs.
    let scan = scan_photos(&config.photos)?;
    for (name, why) in &scan.ignored {
        progress.note(&format!("ignored {name}: {why}"));
    }
    let scene = config.scene_settings();
    if scan.photos.len() < scene.n_views {
        return Err(too_few(
            &scan.dir,
            format!("{} photographs", scan.photos.len()),
            scene.n_views,
        ));
    }
    let sizes = scan.sizes();
    if config.sfm.single_camera && sizes.len() > 1 {
        let listed: Vec<String> = sizes
            .iter()
            .take(4)
            .map(|((w, h), name)| format!("{w}x{h} ({name})"))
            .collect();
        return Err(MvsError::dataset(
            &scan.dir,
            format!(
                "the photographs have {} sizes: {}; one camera model (the default) needs one \
                 size: pass --multiple-cameras, or resize them all alike",
                sizes.len(),
                listed.join(", ")
            ),
        ));
    }
    if let Some(p) = scan.largest() {
        let (h, w) =
            crate::data::test_layout::network_size(p.height, p.width, scene.max_h, scene.max_w);
        crate::check::fits_in_memory(
            "max_size",
            &format!("inference at {h}x{w} ({}), {} views", p.name, scene.n_views),
            crate::check::network_bytes(
                &config.infer.network,
                config.infer.batch,
                scene.n_views,
                h,
                w,
                false,
            ),
        )?;
    }
    model_file(config)?;
    let photos_abs = std::fs::canonicalize(&config.photos)
        .map_err(|e| MvsError::io(&config.photos, "resolving", e))?;
    let mut run = Run {
        config,
        layout: layout.clone(),
        progress,
        scan,
        photos_abs,
        colmap: None,
        upstream: String::new(),
        key: String::new(),
        records: Vec::new(),
    };

    // 1.–3. COLMAP.
    let sfm = &config.sfm;
    let fingerprint = run.scan.fingerprint();
    run.step::<Value>(
        Step::Features,
        json!({"photos": fingerprint, "sfm": sfm.json()}),
        features,
    )?;
    run.step::<Value>(Step::Matches, json!({}), matches)?;
    let mapper_details: MapperDetails = run.step(
        Step::Mapper,
        json!({
            "abs_pose_min_inliers": sfm.abs_pose_min_inliers,
            "init_min_inliers": sfm.init_min_inliers,
            "min_model_size": sfm.min_model_size,
        }),
        mapper,
    )?;
    if !mapper_details.not_registered.is_empty() {
        progress.note(&format!(
            "COLMAP did not register {} of {} photographs (left out): {}",
            mapper_details.not_registered.len(),
            run.scan.photos.len(),
            mapper_details.not_registered.join(", ")
        ));
    }
    if mapper_details.registered.len() < scene.n_views {
        return Err(too_few(
            &run.scan.dir,
            format!(
                "COLMAP registered {} of {} photographs",
                mapper_details.registered.len(),
                run.scan.photos.len()
            ),
            scene.n_views,
        ));
    }

    // 4. Import.
    let i = &config.import;
    let import_details: ImportDetails = run.step(
        Step::Import,
        json!({
            "depth_percentiles": [i.depth.percentiles.0, i.depth.percentiles.1],
            "depth_margin": i.depth.margin,
            "num_depth": i.depth.num_depth,
            "max_sources": i.max_sources,
        }),
        |run| import(run, &mapper_details),
    )?;
    for (name, why) in &import_details.skipped {
        progress.note(&format!("left out {name}: {why}"));
    }

    // 5. Inference.
    let s = &config.infer;
    let model_digest = format!(
        "{:016x}",
        crate::infer::fnv1a64(&crate::io::read_bytes(&s.model)?)
    );
    let infer_details: InferDetails = run.step(
        Step::Infer,
        json!({
            "model_fnv1a64": model_digest,
            "preset": s.preset.name(),
            "aggregation": format!("{:?}", s.network.aggregation),
            "train_views": s.network.train_views,
            "ndepths": s.network.ndepths,
            "interval_ratios": s.network.interval_ratios,
            "num_depth": s.num_depth,
            "interval_scale": s.interval_scale,
            "views": scene.n_views,
            "max_size": [scene.max_h, scene.max_w],
            "pictures": s.pictures,
        }),
        infer,
    )?;

    // 6. Fusion.
    let f = &config.fusion;
    let fuse_details: FuseDetails = run.step(
        Step::Fuse,
        json!({
            "method": f.method.name(),
            "conf": f.conf,
            "dist_base": f.dist_base,
            "rel_diff_base": f.rel_diff_base,
            "abs_diff_base": f.abs_diff_base,
            "abs_scale": f.abs_scale,
            "src_conf": f.src_conf,
            "dist_start": f.dist_start,
            "dist_step": f.dist_step,
            "num_depth": f.num_depth,
            "interval_scale": f.interval_scale,
        }),
        fuse,
    )?;

    // 7. The picture.
    let render_details: RenderDetails =
        run.step(Step::Render, json!({"splat": config.splat}), |run| {
            render(run, &fuse_details)
        })?;

    let report = ReconstructReport {
        photos: config.photos.clone(),
        images_found: run.scan.photos.iter().map(|p| p.name.clone()).collect(),
        ignored: run.scan.ignored.clone(),
        mapper: mapper_details,
        import: import_details,
        infer: infer_details,
        fuse: fuse_details,
        render: render_details,
        steps: run.records,
        seconds: start.elapsed().as_secs_f64(),
        out: config.out.clone(),
    };
    write_json(&layout.report(), &report.json())?;
    Ok(report)
}
