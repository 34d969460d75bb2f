//! The files `lamvs infer` writes per reference view (SPEC §8.4), under
//! `out/<scene>/` (`{id}` = 8-digit zero-padded view id):
//!
//! | file | content | size |
//! |---|---|---|
//! | `depth_est/{id}.pfm` | stage-3 depth | `H × W` |
//! | `depth_est/{id}_stage2.pfm`, `_stage1.pfm` | stage-2 / stage-1 depth | `H/2 × W/2`, `H/4 × W/4` |
//! | `confidence/{id}.pfm` | stage-3 confidence (max probability) | `H × W` |
//! | `confidence/{id}_stage2.pfm`, `_stage1.pfm` | stage confidences, nearest-upsampled (2×2 / 4×4 blocks) | `H × W` |
//! | `cams/{id}_cam.txt` | original extrinsic, stage-3 intrinsic, depth line `0.0 0.0 0.0 0.0` | – |
//! | `images/{id}.jpg` | the network's reference image, `clip(v·255)` truncated, JPEG quality 95 | `H × W` |
//! | `pictures/{id}_{depth,confidence}{,_stage2,_stage1}.png` | colour maps of the six maps (not official) | as the map |
//! | `done/{id}.json` | completion marker, written last | – |
//!
//! Every file is written atomically (temporary name, then rename), so an
//! interrupted run leaves no truncated file under a final name. The marker
//! lists every file with its byte size and the settings key; a view counts
//! as complete when its marker has the current key and every listed file
//! exists with that size.
//!
//! Readers of these files (`lamvs fuse`, `lamvs eval depth`) take only the
//! views of the scene's current run: [`current_key`] (the key in
//! `infer.json`, written before any view of a run) and [`view_state`] per
//! view, so a killed rerun with other settings is never read as a mix of
//! old and new views.

use std::path::Path;

use nalgebra::{Matrix3, Matrix4};
use serde_json::json;
use tensor::ops::interpolate::upsample_nearest2x;
use tensor::ops::layout::narrow;
use tensor::Tensor;

use super::plan::PlannedView;
use crate::data::Sample;
use crate::error::{MvsError, Result};
use crate::io::cam::{write_cam, CamFile};
use crate::io::image::write_rgb;
use crate::io::pfm::write_pfm;
use crate::io::{read_text, write_atomic};
use crate::model::Outputs;
use crate::viz::write_map_png;

/// Folder of the completion markers.
pub const MARKER_DIR: &str = "done";

/// Everything infer writes under `out/<scene>/`: the folders of the table
/// above and the manifest (what [`crate::check::outputs_apart`] compares
/// with the inputs).
pub const WRITTEN: &[&str] = &[
    "depth_est",
    "confidence",
    "cams",
    "images",
    "pictures",
    MARKER_DIR,
    "infer.json",
];

/// The official files of view `id`, relative to the scene's output folder,
/// in the order of the table above.
pub fn official_files(id: usize) -> [String; 8] {
    [
        format!("depth_est/{id:08}.pfm"),
        format!("depth_est/{id:08}_stage2.pfm"),
        format!("depth_est/{id:08}_stage1.pfm"),
        format!("confidence/{id:08}.pfm"),
        format!("confidence/{id:08}_stage2.pfm"),
        format!("confidence/{id:08}_stage1.pfm"),
        format!("cams/{id:08}_cam.txt"),
        format!("images/{id:08}.jpg"),
    ]
}

/// The colour pictures of view `id` (same order as the maps above).
pub fn picture_files(id: usize) -> [String; 6] {
    [
        format!("pictures/{id:08}_depth.png"),
        format!("pictures/{id:08}_depth_stage2.png"),
        format!("pictures/{id:08}_depth_stage1.png"),
        format!("pictures/{id:08}_confidence.png"),
        format!("pictures/{id:08}_confidence_stage2.png"),
        format!("pictures/{id:08}_confidence_stage1.png"),
    ]
}

/// The marker of view `id`, relative to the scene's output folder.
pub fn marker_file(id: usize) -> String {
    format!("{MARKER_DIR}/{id:08}.json")
}

/// Block replication of a `[h, w]` map by `factor ∈ {1, 2, 4}` (nearest
/// upsampling, SPEC §8.4 / §13.2).
fn upsample_nearest(map: &Tensor, factor: usize) -> Result<Tensor> {
    let &[h, w] = map.shape() else {
        return Err(MvsError::invalid(
            "map",
            format!("expected [h, w], got {:?}", map.shape()),
        ));
    };
    let mut x = map.clone().reshape(&[1, 1, h, w])?; // [1, 1, h, w]
    let mut f = factor;
    while f > 1 {
        x = upsample_nearest2x(&x)?; // [1, 1, 2h, 2w]
        f /= 2;
    }
    let s = x.shape().to_vec();
    Ok(x.reshape(&[s[2], s[3]])?) // [h·factor, w·factor]
}

/// `v` as the f64 nearest to its shortest f32 decimal, so the camera file
/// prints `0.021875982` (the float32 value the network used, as the
/// reference writes it) instead of the f32's full binary expansion.
fn short_f32(v: f64) -> f64 {
    let f = v as f32;
    format!("{f:?}").parse::<f64>().unwrap_or(f as f64)
}

/// Writes every file of batch element `b` of `out` (the view `view`, its
/// input `sample`) under `dir`, then returns `(relative path, bytes)` of
/// each, for the marker.
pub fn write_view(
    dir: &Path,
    view: &PlannedView,
    sample: &Sample,
    out: &Outputs,
    b: usize,
    pictures: bool,
) -> Result<Vec<(String, u64)>> {
    let id = view.ref_id;
    let (h, w) = sample.size();
    let stage = |s: usize, t: &Tensor| -> Result<Tensor> {
        let &[_, sh, sw] = t.shape() else {
            return Err(MvsError::invalid(
                "outputs",
                format!("stage {} map must be [B, h, w], got {:?}", s + 1, t.shape()),
            ));
        };
        Ok(narrow(t, 0, b, 1)?.reshape(&[sh, sw])?) // [h_s, w_s]
    };
    let depth: Vec<Tensor> = (0..3)
        .map(|s| stage(s, &out.stages[s].depth))
        .collect::<Result<_>>()?; // [H/4, W/4], [H/2, W/2], [H, W]
    let conf: Vec<Tensor> = (0..3)
        .map(|s| stage(s, &out.stages[s].confidence))
        .collect::<Result<_>>()?;
    let conf_full = [
        upsample_nearest(&conf[0], 4)?, // [H, W]
        upsample_nearest(&conf[1], 2)?, // [H, W]
        conf[2].clone(),                // [H, W]
    ];
    for c in &conf_full {
        if c.shape() != [h, w] {
            return Err(MvsError::invalid(
                "outputs",
                format!("confidence {:?} for a {h} x {w} input", c.shape()),
            ));
        }
    }
    let names = official_files(id);
    let path = |rel: &str| dir.join(rel);
    // Final first, then stage 2, stage 1 (the order of `official_files`).
    write_pfm(&path(&names[0]), &depth[2])?;
    write_pfm(&path(&names[1]), &depth[1])?;
    write_pfm(&path(&names[2]), &depth[0])?;
    write_pfm(&path(&names[3]), &conf_full[2])?;
    write_pfm(&path(&names[4]), &conf_full[1])?;
    write_pfm(&path(&names[5]), &conf_full[0])?;
    let (extrinsic, intrinsic) = sample.reference_camera()?;
    let cam = CamFile {
        extrinsic: Matrix4::from_fn(|r, c| short_f32(extrinsic[(r, c)])),
        intrinsic: Matrix3::from_fn(|r, c| short_f32(intrinsic[(r, c)])),
        depth: None,
    };
    write_cam(&path(&names[6]), &cam)?;
    let reference = narrow(&sample.images, 0, 0, 1)?.reshape(&[3, h, w])?; // [3, H, W]
    write_rgb(&path(&names[7]), &reference)?;
    let mut written: Vec<String> = names.to_vec();
    if pictures {
        let pics = picture_files(id);
        let (lo, hi) = view.depth_range;
        let (lo, hi) = if lo < hi { (lo, hi) } else { (lo, lo + 1.0) };
        write_map_png(&path(&pics[0]), &depth[2], lo, hi, None)?;
        write_map_png(&path(&pics[1]), &depth[1], lo, hi, None)?;
        write_map_png(&path(&pics[2]), &depth[0], lo, hi, None)?;
        write_map_png(&path(&pics[3]), &conf_full[2], 0.0, 1.0, None)?;
        write_map_png(&path(&pics[4]), &conf_full[1], 0.0, 1.0, None)?;
        write_map_png(&path(&pics[5]), &conf_full[0], 0.0, 1.0, None)?;
        written.extend(pics);
    }
    written
        .into_iter()
        .map(|rel| {
            let p = path(&rel);
            let len = std::fs::metadata(&p)
                .map_err(|e| MvsError::io(&p, "reading the size of", e))?
                .len();
            Ok((rel, len))
        })
        .collect()
}

/// Writes the completion marker of view `id` (after all its files).
pub fn write_marker(
    dir: &Path,
    id: usize,
    key: &str,
    files: &[(String, u64)],
    seconds: f64,
) -> Result<()> {
    let listed: serde_json::Map<String, serde_json::Value> = files
        .iter()
        .map(|(rel, len)| (rel.clone(), json!(len)))
        .collect();
    let marker = json!({
        "view": id,
        "settings_key": key,
        "files": listed,
        "seconds": (seconds * 1000.0).round() / 1000.0,
    });
    let text = serde_json::to_string_pretty(&marker)
        .map_err(|e| MvsError::invalid("marker", e.to_string()))?;
    write_atomic(&dir.join(marker_file(id)), text.as_bytes())
}

/// Removes the marker of view `id` before its files are rewritten, so an
/// interrupted redo is not mistaken for a complete view.
pub fn remove_marker(dir: &Path, id: usize) -> Result<()> {
    let p = dir.join(marker_file(id));
    match std::fs::remove_file(&p) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(MvsError::io(&p, "removing", e)),
    }
}

/// Whether view `id` under `dir` is complete for settings `key`: its marker
/// parses, carries `key`, lists every official file, and every listed file
/// exists with the listed size. Anything else (no marker, a missing or
/// resized file, other settings) means the view is redone.
pub fn is_complete(dir: &Path, id: usize, key: &str) -> bool {
    let Ok(text) = read_text(&dir.join(marker_file(id))) else {
        return false;
    };
    let Ok(marker) = serde_json::from_str::<serde_json::Value>(&text) else {
        return false;
    };
    if marker.get("settings_key").and_then(|k| k.as_str()) != Some(key) {
        return false;
    }
    let Some(files) = marker.get("files").and_then(|f| f.as_object()) else {
        return false;
    };
    if official_files(id).iter().any(|f| !files.contains_key(f)) {
        return false;
    }
    files.iter().all(|(rel, len)| {
        let size = std::fs::metadata(dir.join(rel)).map(|m| m.len()).ok();
        size.is_some() && size == len.as_u64()
    })
}

/// Why a view's files are not (or are) those of the scene's current infer
/// run, for readers of infer's output (`fuse`, `eval depth`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ViewState {
    /// Its marker carries the run's settings key and every file the reader
    /// needs is listed there, present with the listed size.
    Current,
    /// No marker (never inferred, or a redo was interrupted).
    NoMarker,
    /// A marker written with other settings (a rerun with other settings
    /// has not redone this view yet): the key found.
    OtherSettings(String),
    /// The marker is current but a needed file is missing, resized or not
    /// listed: that file (relative).
    Incomplete(String),
}

impl ViewState {
    /// Why the view is skipped, for messages and reports.
    pub fn reason(&self) -> String {
        match self {
            ViewState::Current => "current".into(),
            ViewState::NoMarker => "no completion marker".into(),
            ViewState::OtherSettings(k) => {
                format!("other settings (marker key {k}, not the key of infer.json)")
            }
            ViewState::Incomplete(f) => format!("{f} missing or not the size its marker lists"),
        }
    }
}

/// Whose files a reader of an output folder takes (`fuse`, `eval depth`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum OutputRun {
    /// The infer run that last wrote the folder: the settings key of its
    /// `infer.json`, which every view's marker must carry.
    Infer(String),
    /// Depth maps in the same layout written by another tool: no
    /// `infer.json` and no `done/` markers, so every view's files are read
    /// as they are (a view with a missing file is skipped).
    Foreign,
}

impl OutputRun {
    /// The run, for messages.
    pub fn describe(&self) -> String {
        match self {
            OutputRun::Infer(key) => format!("settings key {key} of infer.json"),
            OutputRun::Foreign => "no infer.json: files read as they are".into(),
        }
    }
}

/// The run's settings key for JSON reports: the key, or `null` for
/// another tool's files.
pub fn settings_key(run: &OutputRun) -> serde_json::Value {
    match run {
        OutputRun::Infer(key) => json!(key),
        OutputRun::Foreign => serde_json::Value::Null,
    }
}

/// The run whose views readers of `dir` take: the settings key of its
/// `infer.json`, or [`OutputRun::Foreign`] for a folder with neither a
/// manifest nor markers. Markers without a manifest (a damaged lamvs
/// output) or a manifest without a key are errors naming the file.
pub fn output_run(dir: &Path) -> Result<OutputRun> {
    let path = dir.join("infer.json");
    if !path.is_file() {
        if dir.join(MARKER_DIR).exists() {
            return Err(MvsError::dataset(
                dir,
                "has completion markers (done/) but no infer.json: the manifest names the \
                 settings whose views are read; rerun lamvs infer into this --out",
            ));
        }
        return Ok(OutputRun::Foreign);
    }
    let text = read_text(&path)?;
    let value: serde_json::Value = serde_json::from_str(&text).map_err(|e| {
        MvsError::parse(
            &path,
            format!("line {} column {}", e.line(), e.column()),
            format!("expected the JSON manifest of lamvs infer: {e}"),
        )
    })?;
    value
        .get("settings_key")
        .and_then(|k| k.as_str())
        .map(|k| OutputRun::Infer(k.to_string()))
        .ok_or_else(|| {
            MvsError::parse(
                &path,
                "field `settings_key`",
                "expected a string (the settings key every view's marker carries)",
            )
        })
}

/// The state of view `id` under `dir` for a reader of files `needed`
/// (relative to `dir`) and the folder's `run`.
pub fn view_state(dir: &Path, id: usize, run: &OutputRun, needed: &[String]) -> ViewState {
    let key = match run {
        OutputRun::Infer(key) => key,
        OutputRun::Foreign => {
            return match needed.iter().find(|rel| !dir.join(rel).is_file()) {
                Some(rel) => ViewState::Incomplete(rel.clone()),
                None => ViewState::Current,
            }
        }
    };
    let Ok(text) = read_text(&dir.join(marker_file(id))) else {
        return ViewState::NoMarker;
    };
    let Ok(marker) = serde_json::from_str::<serde_json::Value>(&text) else {
        return ViewState::NoMarker;
    };
    match marker.get("settings_key").and_then(|k| k.as_str()) {
        Some(k) if k == key => {}
        Some(k) => return ViewState::OtherSettings(k.to_string()),
        None => return ViewState::NoMarker,
    }
    let files = marker.get("files").and_then(|f| f.as_object());
    for rel in needed {
        let listed = files.and_then(|f| f.get(rel)).and_then(|l| l.as_u64());
        let size = std::fs::metadata(dir.join(rel)).map(|m| m.len()).ok();
        if listed.is_none() || size != listed {
            return ViewState::Incomplete(rel.clone());
        }
    }
    ViewState::Current
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_upsampling_replicates_blocks() {
        let m = Tensor::from_vec(&[1, 2], vec![1.0, 2.0]).unwrap();
        let u = upsample_nearest(&m, 4).unwrap();
        assert_eq!(u.shape(), &[4, 8]);
        for y in 0..4 {
            assert_eq!(
                &u.data()[8 * y..8 * y + 8],
                &[1., 1., 1., 1., 2., 2., 2., 2.]
            );
        }
        assert_eq!(upsample_nearest(&m, 1).unwrap(), m);
    }

    #[test]
    fn cameras_print_the_float32_values_shortly() {
        let v = 0.021875982213f64;
        assert_eq!(format!("{:?}", short_f32(v)), "0.021875983");
        assert_eq!(short_f32(v) as f32, v as f32);
        assert_eq!(short_f32(1520.4), 1520.4);
    }
}
