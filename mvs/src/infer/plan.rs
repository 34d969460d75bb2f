//! Everything checked before the first forward pass: every view `pair.txt`
//! names has a camera and an image, every reference camera has a depth
//! line, every image gives a network input of at least 32 pixels; then per
//! reference view its network size, depth step and whether its outputs are
//! already complete (so a resumed run skips it).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use super::outputs::is_complete;
use super::settings::{InferSettings, SceneSettings};
use crate::data::test_layout::{find_image, network_size};
use crate::data::{MvsDataset, TestConfig, TestDataset};
use crate::error::{MvsError, Result};
use crate::io::cam::{read_cam, DepthStepRule};
use crate::io::pair::read_pair;

/// One reference view of a scene, as it will be run.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannedView {
    /// Position among the scene's reference views with sources, in
    /// `pair.txt` order (the dataset index; what `--shard` splits).
    pub position: usize,
    pub ref_id: usize,
    /// The `N' − 1` sources fed to the network (top ranked, padded by
    /// repeating the first).
    pub sources: Vec<usize>,
    /// The reference image's size on disk, `(h, w)`.
    pub image_size: (usize, usize),
    /// The network input `(H, W)` (SPEC §8.1).
    pub size: (usize, usize),
    /// First and last hypothesis `dv_0`, `dv_{L−1}` (SPEC §8.2).
    pub depth_range: (f32, f32),
    /// `Δ = (dv_{L−1} − dv_0)/L` as the network computes it in f32. The
    /// network takes `Δ` from batch element 0 (SPEC §13.11), so only views
    /// with bit-equal `Δ` (and equal size) share a forward pass.
    pub delta: f32,
    /// Taken by this run (shard and `--ref-ids`).
    pub selected: bool,
    /// All outputs present and complete from a run with the same settings.
    pub complete: bool,
}

/// A validated scene, ready to run.
#[derive(Debug, Clone)]
pub struct ScenePlan {
    /// The scene folder's name (the output sub-folder).
    pub name: String,
    pub dir: PathBuf,
    /// `out/name`.
    pub out_dir: PathBuf,
    pub settings: SceneSettings,
    /// Every reference view with at least one source, in `pair.txt` order.
    pub views: Vec<PlannedView>,
    /// Fingerprint of everything the outputs depend on (model file, network,
    /// `N'`, size limits, `L`, scale, pictures); markers carry it.
    pub key: String,
    pub(crate) dataset: TestDataset,
}

impl ScenePlan {
    /// Views this run takes.
    pub fn selected(&self) -> impl Iterator<Item = &PlannedView> {
        self.views.iter().filter(|v| v.selected)
    }

    /// Views this run will compute: selected, and incomplete unless `force`.
    pub fn todo(&self, force: bool) -> Vec<&PlannedView> {
        self.selected().filter(|v| force || !v.complete).collect()
    }
}

/// The scene folder's name (the output sub-folder and the key of
/// per-scene settings); `.` and `..` are resolved first.
pub fn scene_name(dir: &Path) -> Result<String> {
    let named = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .filter(|n| n != "." && n != "..");
    match named {
        Some(n) => Ok(n),
        None => {
            let canonical = std::fs::canonicalize(dir)
                .map_err(|e| MvsError::io(dir, "resolving the scene folder", e))?;
            canonical
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .ok_or_else(|| MvsError::dataset(dir, "a scene folder needs a name"))
        }
    }
}

/// Validates `dir` (MVSNet test layout) and plans its views. `model_digest`
/// identifies the weights (part of the settings key). Errors name the file
/// and what was expected.
pub fn plan_scene(
    dir: &Path,
    scene: &SceneSettings,
    settings: &InferSettings,
    model_digest: &str,
) -> Result<ScenePlan> {
    if !dir.is_dir() {
        return Err(MvsError::dataset(
            dir,
            "not a folder; expected a scene in the MVSNet test layout (pair.txt, cams/, images/)",
        ));
    }
    let name = scene_name(dir)?;
    let pair_path = dir.join("pair.txt");
    let pair = read_pair(&pair_path)?;

    // 1. Every view pair.txt names: a camera that parses and an image.
    let mut cams = BTreeMap::new();
    let mut seen_refs = BTreeSet::new();
    for (i, entry) in pair.entries.iter().enumerate() {
        // Entry i sits on lines 2 + 2i (reference) and 3 + 2i (sources).
        let (ref_line, src_line) = (2 + 2 * i, 3 + 2 * i);
        if !seen_refs.insert(entry.ref_id) {
            return Err(MvsError::parse(
                &pair_path,
                format!("line {ref_line}"),
                format!(
                    "reference view {} is listed twice; expected one entry per view",
                    entry.ref_id
                ),
            ));
        }
        let named = std::iter::once((entry.ref_id, ref_line, "reference view".to_string())).chain(
            entry
                .sources
                .iter()
                .map(|&(id, _)| (id, src_line, format!("a source of view {}", entry.ref_id))),
        );
        for (id, line, role) in named {
            if cams.contains_key(&id) {
                continue;
            }
            let cam_path = dir.join("cams").join(format!("{id:08}_cam.txt"));
            if !cam_path.is_file() {
                return Err(MvsError::parse(
                    &pair_path,
                    format!("line {line}"),
                    format!(
                        "names view {id} ({role}), but {} does not exist; expected a camera file for every view pair.txt names",
                        cam_path.display()
                    ),
                ));
            }
            let cam = read_cam(&cam_path)?;
            let image_path = find_image(dir, id).map_err(|_| {
                MvsError::parse(
                    &pair_path,
                    format!("line {line}"),
                    format!(
                        "names view {id} ({role}), but there is no image {}/{id:08}.jpg (or .png, .jpeg, or in images_post/); expected an image for every view pair.txt names",
                        dir.join("images").display()
                    ),
                )
            })?;
            let (w, h) = image::image_dimensions(&image_path).map_err(|e| MvsError::Image {
                path: image_path.clone(),
                message: format!("cannot read the image size: {e}"),
            })?;
            let (h, w) = (h as usize, w as usize);
            crate::io::cam::check_image_size(&cam_path, &cam.intrinsic, &image_path, h, w)?;
            crate::io::image::check_complete(&image_path)?;
            let (nh, nw) = network_size(h, w, scene.max_h, scene.max_w);
            if nh == 0 || nw == 0 {
                return Err(MvsError::dataset(
                    &image_path,
                    format!(
                        "a {h} x {w} image gives a {nh} x {nw} network input within {} x {}; expected at least 32 pixels per side",
                        scene.max_h, scene.max_w
                    ),
                ));
            }
            cams.insert(id, (cam_path, cam, (h, w)));
        }
    }

    // 2. Enough sources for N' views, or padding asked for by name.
    if !settings.pad_sources {
        let want = scene.n_views.saturating_sub(1);
        let short: Vec<(usize, usize, usize)> = pair
            .entries
            .iter()
            .enumerate()
            .filter(|(_, e)| !e.sources.is_empty() && e.sources.len() < want)
            .map(|(i, e)| (3 + 2 * i, e.ref_id, e.sources.len()))
            .collect();
        if let Some(&(line, ref_id, n)) = short.first() {
            let others = match short.len() {
                1 => String::new(),
                k => {
                    let ids: Vec<String> = short[1..]
                        .iter()
                        .take(10)
                        .map(|s| s.1.to_string())
                        .collect();
                    let more = if k > 11 { ", …" } else { "" };
                    format!(" (so do {} more views: {}{more})", k - 1, ids.join(", "))
                }
            };
            let fewest = short.iter().map(|s| s.2).min().unwrap_or(n);
            return Err(MvsError::parse(
                &pair_path,
                format!("line {line}"),
                format!(
                    "view {ref_id} lists {n} source(s), fewer than the {want} that N' = {} views \
                     take{others}; expected at least {want}: lower --views to {}, or pass \
                     --pad-sources to repeat such a view's first source (the reference test \
                     loader's rule)",
                    scene.n_views,
                    fewest + 1
                ),
            ));
        }
    }

    // 3. The loader (resizing, source padding) and the reference views.
    let mut config = TestConfig::new(dir);
    config.n_views = scene.n_views;
    config.max_h = scene.max_h;
    config.max_w = scene.max_w;
    config.num_depth = settings.num_depth;
    config.interval_scale = settings.interval_scale;
    let dataset = TestDataset::open(config)?;
    let out_dir = settings.out.join(&name);
    let key = settings_key(scene, settings, model_digest);
    let wanted: Option<BTreeSet<usize>> = settings
        .ref_ids
        .as_ref()
        .map(|ids| ids.iter().copied().collect());
    let mut views = Vec::with_capacity(dataset.len());
    for (position, (ref_id, sources)) in dataset.views().iter().enumerate() {
        let (cam_path, cam, image_size) = cams
            .get(ref_id)
            .ok_or_else(|| MvsError::dataset(&pair_path, format!("view {ref_id} has no camera")))?;
        let depth = cam.depth_line(cam_path)?;
        let dv = depth
            .hypotheses(
                DepthStepRule::Rescaled,
                settings.num_depth,
                settings.interval_scale,
            )
            .map_err(|e| MvsError::parse(cam_path, "line 12", e.to_string()))?;
        let (first, last) = (dv[0], dv[dv.len() - 1]);
        let delta = (last - first) / dv.len() as f32;
        let image_size = *image_size;
        let size = network_size(image_size.0, image_size.1, scene.max_h, scene.max_w);
        let selected =
            settings.shard.takes(position) && wanted.as_ref().is_none_or(|w| w.contains(ref_id));
        let complete = selected && is_complete(&out_dir, *ref_id, &key);
        views.push(PlannedView {
            position,
            ref_id: *ref_id,
            sources: sources.clone(),
            image_size,
            size,
            depth_range: (first, last),
            delta,
            selected,
            complete,
        });
    }
    if let Some(wanted) = &wanted {
        let known: BTreeSet<usize> = views.iter().map(|v| v.ref_id).collect();
        if let Some(missing) = wanted.iter().find(|id| !known.contains(id)) {
            return Err(MvsError::parse(
                &pair_path,
                "reference views",
                format!(
                    "--ref-ids names view {missing}, which is not a reference view with sources here"
                ),
            ));
        }
    }
    Ok(ScenePlan {
        name,
        dir: dir.to_path_buf(),
        out_dir,
        settings: scene.clone(),
        views,
        key,
        dataset,
    })
}

/// FNV-1a, 64 bit (one copy, in `layers`: it also checks checkpoints).
pub use layers::fnv1a64;

/// The settings the outputs depend on, as one fingerprint.
fn settings_key(scene: &SceneSettings, settings: &InferSettings, model_digest: &str) -> String {
    let n = &settings.network;
    let canonical = format!(
        "model {model_digest}; N_t {}; D {:?}; ratios {:?}; aggregation {:?}; N' {}; max {}x{}; L {}; scale {:?}; pictures {}",
        n.train_views,
        n.ndepths,
        n.interval_ratios,
        n.aggregation,
        scene.n_views,
        scene.max_h,
        scene.max_w,
        settings.num_depth,
        settings.interval_scale,
        settings.pictures
    );
    format!("{:016x}", fnv1a64(canonical.as_bytes()))
}

/// Groups views into forward passes of at most `batch`: consecutive views
/// (in the given order) of equal network size and bit-equal `Δ`; a view of
/// another size or step closes the current pass.
pub fn batches<'a>(views: &[&'a PlannedView], batch: usize) -> Vec<Vec<&'a PlannedView>> {
    let mut out: Vec<Vec<&PlannedView>> = Vec::new();
    for &v in views {
        match out.last_mut() {
            Some(cur)
                if cur.len() < batch.max(1)
                    && cur[0].size == v.size
                    && cur[0].delta.to_bits() == v.delta.to_bits() =>
            {
                cur.push(v)
            }
            _ => out.push(vec![v]),
        }
    }
    out
}
