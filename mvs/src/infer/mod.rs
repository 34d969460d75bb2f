//! The test recipe over whole scenes (SPEC §8): for every reference view of
//! `pair.txt`, the network in eval mode on `[ref] + top (N' − 1) sources`,
//! and the official per-view files (SPEC §8.4, [`outputs`]) that fusion reads.
//!
//! The steps, as `lamvs infer` runs them:
//!
//! 1. [`load_model`]: strict weight load, with the model's `N_t` checked
//!    against the settings first (SPEC §13.5).
//! 2. [`plan_scene`] per scene: validates every file the run will read before
//!    any forward pass, sizes every view (SPEC §8.1), applies the shard and
//!    finds views already complete ([`outputs::is_complete`]).
//! 3. [`write_manifest`]: `out/<scene>/infer.json` with the settings used
//!    (also proves the folder is writable before the work starts).
//! 4. [`run_scene`]: forward passes of up to `batch` reference views of equal
//!    size and depth step, each view's files written atomically and its
//!    completion marker last.
//!
//! [`infer_scene`] does all four for one scene.

pub mod outputs;
pub mod plan;
pub mod settings;
pub mod shipped;

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde_json::json;

use crate::data::MvsDataset;
use crate::error::{MvsError, Result};
use crate::io::{read_bytes, write_atomic};
use crate::model::{Aggregation, Inputs, LamvsConfig, LamvsNet, Mode};
pub use outputs::{official_files, picture_files};
pub use plan::{batches, fnv1a64, plan_scene, PlannedView, ScenePlan};
pub use settings::{
    read_scene_settings, resolve_scene, InferSettings, Preset, SceneOverrides, SceneSettings,
    SceneSettingsFile, Shard,
};

/// The tensor whose input channels are `N_t − 1` (SPEC §3.4, §13.5).
const CONV0: &str = "cost_regularization.0.conv0.conv.weight";

/// A loaded model and the fingerprint of its file.
pub struct LoadedModel {
    pub net: LamvsNet,
    /// FNV-1a 64 of the weight file's bytes, hex.
    pub digest: String,
    pub bytes: u64,
}

/// Loads `path` strictly into a network of `config`. A file made for
/// another `N_t` is an error naming the file, the tensor and both shapes.
pub fn load_model(path: &Path, config: &LamvsConfig) -> Result<LoadedModel> {
    config.validate()?;
    let bytes = read_bytes(path)?;
    // The N_t check first; a file that does not parse falls through to the
    // strict load below, whose error names the file.
    if let (Aggregation::Late, Ok(file)) = (config.aggregation, layers::safetensors::parse(&bytes))
    {
        if let Some(a) = file.get(CONV0) {
            let want = config.train_views - 1;
            if a.shape.len() == 5 && a.shape[1] != want {
                let found = a.shape[1] + 1;
                return Err(MvsError::dataset(
                    path,
                    format!(
                        "tensor {CONV0} has shape {:?}, a model of N_t = {found} views; the settings \
                         expect N_t = {} (shape [{}, {want}, 3, 3, 3]); pass --train-views {found}",
                        a.shape, config.train_views, a.shape[0]
                    ),
                ));
            }
        }
    }
    let net = LamvsNet::from_safetensors(path, config.clone())?;
    Ok(LoadedModel {
        net,
        digest: format!("{:016x}", fnv1a64(&bytes)),
        bytes: bytes.len() as u64,
    })
}

/// A float32 setting as the shortest decimal (for JSON).
fn f32_json(v: f32) -> f64 {
    format!("{v:?}").parse::<f64>().unwrap_or(v as f64)
}

/// Writes `out/<scene>/infer.json`: the settings the outputs depend on and
/// every reference view with its sources and sizes. Its content depends only
/// on the scene and the settings (not on the shard, batch or `--ref-ids`),
/// so every shard of a job array writes the same file.
pub fn write_manifest(
    plan: &ScenePlan,
    settings: &InferSettings,
    model: &LoadedModel,
) -> Result<()> {
    let n = &settings.network;
    let s = &plan.settings;
    let model_path = std::fs::canonicalize(&settings.model).unwrap_or(settings.model.clone());
    let scene_dir = std::fs::canonicalize(&plan.dir).unwrap_or(plan.dir.clone());
    let views: Vec<serde_json::Value> = plan
        .views
        .iter()
        .map(|v| {
            json!({
                "id": v.ref_id,
                "sources": v.sources,
                "image_size": [v.image_size.0, v.image_size.1],
                "size": [v.size.0, v.size.1],
                "depth_range": [f32_json(v.depth_range.0), f32_json(v.depth_range.1)],
            })
        })
        .collect();
    let manifest = json!({
        "format": "lamvs infer 1",
        "lamvs_version": env!("CARGO_PKG_VERSION"),
        "scene": plan.name,
        "scene_dir": crate::io::path_text(&scene_dir),
        "model": {
            "path": crate::io::path_text(&model_path),
            "bytes": model.bytes,
            "fnv1a64": model.digest,
        },
        "preset": settings.preset.name(),
        "network": {
            "train_views": n.train_views,
            "ndepths": n.ndepths,
            "interval_ratios": n.interval_ratios.map(f32_json),
        },
        "num_depth": settings.num_depth,
        "interval_scale": settings.interval_scale,
        "views": s.n_views,
        "max_size": [s.max_h, s.max_w],
        "conf": s.conf.map(f32_json),
        "settings_origin": s.origin,
        "settings_key": plan.key,
        "pictures": settings.pictures,
        "files": {
            "depth": "depth_est/{id:08}.pfm",
            "depth_stage2": "depth_est/{id:08}_stage2.pfm",
            "depth_stage1": "depth_est/{id:08}_stage1.pfm",
            "confidence": "confidence/{id:08}.pfm",
            "confidence_stage2": "confidence/{id:08}_stage2.pfm",
            "confidence_stage1": "confidence/{id:08}_stage1.pfm",
            "cam": "cams/{id:08}_cam.txt",
            "image": "images/{id:08}.jpg",
            "pictures": "pictures/{id:08}_{depth,confidence}{,_stage2,_stage1}.png",
            "marker": "done/{id:08}.json",
        },
        "reference_views": views,
    });
    let text = serde_json::to_string_pretty(&manifest)
        .map_err(|e| MvsError::invalid("manifest", e.to_string()))?;
    write_atomic(&plan.out_dir.join("infer.json"), text.as_bytes())
}

/// One finished reference view, for progress reports.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewReport {
    pub scene: String,
    pub ref_id: usize,
    /// Wall time of its forward pass (shared equally by a batch), loading
    /// and writing included.
    pub seconds: f64,
    /// Views in its forward pass.
    pub batch: usize,
}

/// What a scene's run did.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneSummary {
    pub scene: String,
    pub out_dir: PathBuf,
    /// Views computed now.
    pub inferred: usize,
    /// Views of this run skipped because their outputs were complete.
    pub skipped: usize,
    /// Forward passes run.
    pub passes: usize,
    pub seconds: f64,
}

/// Runs the planned views of one scene (see the module steps). Views are
/// taken in `pair.txt` order; `on_view` is called after each view's files
/// and marker are written.
pub fn run_scene(
    net: &mut LamvsNet,
    plan: &ScenePlan,
    settings: &InferSettings,
    on_view: &mut dyn FnMut(&ViewReport),
) -> Result<SceneSummary> {
    let start = Instant::now();
    let todo = plan.todo(settings.force);
    let skipped = plan.selected().count() - todo.len();
    let groups = batches(&todo, settings.batch);
    for group in &groups {
        let t0 = Instant::now();
        for v in group {
            outputs::remove_marker(&plan.out_dir, v.ref_id)?;
        }
        let samples = group
            .iter()
            .map(|v| plan.dataset.get(v.position, 0))
            .collect::<Result<Vec<_>>>()?;
        for (v, s) in group.iter().zip(&samples) {
            if s.view_ids[0] != v.ref_id || s.size() != v.size {
                return Err(MvsError::dataset(
                    &plan.dir,
                    format!(
                        "view {} loaded as view {} at {:?}, planned at {:?}",
                        v.ref_id,
                        s.view_ids[0],
                        s.size(),
                        v.size
                    ),
                ));
            }
        }
        let inputs = Inputs::from_samples(&samples)?; // [B, N', 3, H, W]
        let out = net.forward(&inputs, Mode::Eval)?;
        drop(inputs);
        let mut written = Vec::with_capacity(group.len());
        for (b, (v, sample)) in group.iter().zip(&samples).enumerate() {
            written.push(outputs::write_view(
                &plan.out_dir,
                v,
                sample,
                &out,
                b,
                settings.pictures,
            )?);
        }
        drop(out);
        let seconds = t0.elapsed().as_secs_f64() / group.len() as f64;
        for (v, files) in group.iter().zip(&written) {
            outputs::write_marker(&plan.out_dir, v.ref_id, &plan.key, files, seconds)?;
        }
        for v in group {
            on_view(&ViewReport {
                scene: plan.name.clone(),
                ref_id: v.ref_id,
                seconds,
                batch: group.len(),
            });
        }
    }
    Ok(SceneSummary {
        scene: plan.name.clone(),
        out_dir: plan.out_dir.clone(),
        inferred: todo.len(),
        skipped,
        passes: groups.len(),
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// Loads the model, validates and plans `scene_dir` with `scene`, writes its
/// manifest and runs it: the whole recipe for one scene (the library entry
/// point; `lamvs infer` runs the same steps over many scenes with one model).
pub fn infer_scene(
    settings: &InferSettings,
    scene_dir: &Path,
    scene: &SceneSettings,
    on_view: &mut dyn FnMut(&ViewReport),
) -> Result<SceneSummary> {
    settings.validate()?;
    let mut model = load_model(&settings.model, &settings.network)?;
    let plan = plan_scene(scene_dir, scene, settings, &model.digest)?;
    write_manifest(&plan, settings, &model)?;
    run_scene(&mut model.net, &plan, settings, on_view)
}
