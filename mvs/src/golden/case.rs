//! Reading a golden case: `manifest.json`, the weights, the inputs, the
//! ground truth and whatever reference outputs the case holds. Every file is
//! checked against the shape and dtype the manifest implies, and a bad file
//! is an error that names it and says what was expected.

use std::path::{Path, PathBuf};

use layers::safetensors::{self, SafeTensors};
use layers::{Array, ArrayData};
use serde_json::Value as Json;
use tensor::Tensor;

use crate::error::{MvsError, Result};
use crate::model::{Inputs, LamvsConfig, LamvsNet, Targets, STAGE_SCALE};

/// The `format` field every golden manifest carries.
pub const GOLDEN_FORMAT: &str = "lamvsnet-golden-v1";

/// File-name stage keys, coarse → fine (0-based stage `s` ↔ `STAGES[s]`).
pub const STAGES: [&str; 3] = ["stage1", "stage2", "stage3"];

/// The two passes a case may hold reference outputs for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pass {
    /// `model.eval()` under `no_grad`: BN running statistics.
    Eval,
    /// `model.train()`: BN batch statistics, loss, backward.
    Train,
}

impl Pass {
    /// The file-name prefix, `"eval"` or `"train"`.
    pub fn tag(self) -> &'static str {
        match self {
            Pass::Eval => "eval",
            Pass::Train => "train",
        }
    }
}

/// The settings of a case (`manifest.json`).
#[derive(Debug, Clone, PartialEq)]
pub struct Manifest {
    /// Seed of the scene and the weights (informational).
    pub seed: Option<u64>,
    /// Network input size `H × W` in pixels (multiples of 32).
    pub height: usize,
    pub width: usize,
    /// `N'`: views in the case, reference first.
    pub views: usize,
    /// `N_t`: views the weights were built for.
    pub train_view: usize,
    /// Hypotheses per stage.
    pub ndepths: [usize; 3],
    /// Interval ratios per stage.
    pub depth_interval_ratio: [f32; 3],
    /// Loss weights per stage.
    pub dlossw: [f32; 3],
    /// The reference's torch version (informational).
    pub torch_version: Option<String>,
}

fn manifest_err(path: &Path, field: &str, expected: &str) -> MvsError {
    MvsError::parse(path, format!("field `{field}`"), expected.to_string())
}

fn field<'a>(path: &Path, root: &'a Json, name: &str, expected: &str) -> Result<&'a Json> {
    root.get(name).ok_or_else(|| {
        MvsError::parse(
            path,
            format!("field `{name}`"),
            format!("missing; expected {expected}"),
        )
    })
}

fn count(path: &Path, root: &Json, name: &str, expected: &str) -> Result<usize> {
    field(path, root, name, expected)?
        .as_u64()
        .and_then(|v| usize::try_from(v).ok())
        .ok_or_else(|| manifest_err(path, name, &format!("expected {expected}")))
}

fn triple<T>(
    path: &Path,
    root: &Json,
    name: &str,
    expected: &str,
    convert: impl Fn(&Json) -> Option<T>,
) -> Result<[T; 3]> {
    let bad = || manifest_err(path, name, &format!("expected {expected}"));
    let list = field(path, root, name, expected)?
        .as_array()
        .ok_or_else(bad)?;
    if list.len() != 3 {
        return Err(bad());
    }
    let values: Vec<T> = list
        .iter()
        .map(&convert)
        .collect::<Option<_>>()
        .ok_or_else(bad)?;
    values.try_into().map_err(|_| bad())
}

impl Manifest {
    /// Parses the text of `path` (`manifest.json`).
    pub fn parse(path: &Path, text: &str) -> Result<Self> {
        let root: Json = serde_json::from_str(text).map_err(|e| {
            MvsError::parse(
                path,
                format!("line {}", e.line()),
                format!("not valid JSON: {e}"),
            )
        })?;
        if !root.is_object() {
            return Err(MvsError::parse(path, "top level", "expected a JSON object"));
        }
        let format = field(
            path,
            &root,
            "format",
            &format!("the string \"{GOLDEN_FORMAT}\""),
        )?;
        if format.as_str() != Some(GOLDEN_FORMAT) {
            return Err(manifest_err(
                path,
                "format",
                &format!("expected \"{GOLDEN_FORMAT}\", found {format}"),
            ));
        }
        let hw_expected = "[H, W], multiples of 32 in 32..=16384";
        let [height, width] = {
            let bad = || manifest_err(path, "image_hw", &format!("expected {hw_expected}"));
            let list = field(path, &root, "image_hw", hw_expected)?
                .as_array()
                .ok_or_else(bad)?;
            let dims: Vec<usize> = list
                .iter()
                .map(|v| v.as_u64().and_then(|v| usize::try_from(v).ok()))
                .collect::<Option<_>>()
                .ok_or_else(bad)?;
            let dims: [usize; 2] = dims.try_into().map_err(|_| bad())?;
            if dims
                .iter()
                .any(|&d| d == 0 || d % 32 != 0 || d > crate::check::MAX_SIDE)
            {
                return Err(bad());
            }
            dims
        };
        let views = count(
            path,
            &root,
            "views",
            "an integer N' >= 2 (views, reference first)",
        )?;
        let train_view = count(
            path,
            &root,
            "train_view",
            "an integer N_t >= 2 (views the weights were built for)",
        )?;
        let max_views = crate::check::MAX_VIEWS;
        if !(2..=max_views).contains(&views) {
            return Err(manifest_err(
                path,
                "views",
                &format!("expected an integer N' in 2..={max_views}, found {views}"),
            ));
        }
        let max_train = crate::check::MAX_TRAIN_VIEWS;
        if !(2..=max_train).contains(&train_view) {
            return Err(manifest_err(
                path,
                "train_view",
                &format!("expected an integer N_t in 2..={max_train}, found {train_view}"),
            ));
        }
        let batch = count(path, &root, "batch", "the integer 1")?;
        if batch != 1 {
            return Err(manifest_err(
                path,
                "batch",
                &format!("expected 1, found {batch}"),
            ));
        }
        let ndepths = triple(
            path,
            &root,
            "ndepths",
            "three hypothesis counts, e.g. [48, 32, 8]",
            |v| v.as_u64().and_then(|v| usize::try_from(v).ok()),
        )?;
        let depth_interval_ratio = triple(
            path,
            &root,
            "depth_interval_ratio",
            "three numbers, e.g. [4.0, 1.0, 0.5]",
            |v| v.as_f64().map(|v| v as f32),
        )?;
        let dlossw = triple(
            path,
            &root,
            "dlossw",
            "three numbers, e.g. [0.5, 1.0, 2.0]",
            |v| v.as_f64().map(|v| v as f32),
        )?;
        let manifest = Manifest {
            seed: root.get("seed").and_then(Json::as_u64),
            height,
            width,
            views,
            train_view,
            ndepths,
            depth_interval_ratio,
            dlossw,
            torch_version: root
                .get("torch_version")
                .and_then(Json::as_str)
                .map(str::to_string),
        };
        manifest
            .config()
            .validate()
            .map_err(|e| MvsError::parse(path, "settings", e.to_string()))?;
        Ok(manifest)
    }

    /// The network settings the case was made with.
    pub fn config(&self) -> LamvsConfig {
        LamvsConfig {
            train_views: self.train_view,
            ndepths: self.ndepths,
            interval_ratios: self.depth_interval_ratio,
            stage_loss_weights: self.dlossw,
            ..LamvsConfig::default()
        }
    }

    /// `Q`: regulariser passes per stage (`N' − N_t + 1` when `N' > N_t`, else 1).
    pub fn passes(&self) -> usize {
        if self.views > self.train_view {
            self.views - self.train_view + 1
        } else {
            1
        }
    }

    /// `(h_s, w_s)` of 0-based stage `s`.
    pub fn stage_size(&self, s: usize) -> (usize, usize) {
        (self.height / STAGE_SCALE[s], self.width / STAGE_SCALE[s])
    }
}

/// The reference outputs of one stage that the case holds (absent files are `None`).
#[derive(Debug, Clone, Default)]
pub struct ReferenceStage {
    /// `[1, h, w]`.
    pub depth: Option<Tensor>,
    /// `[1, h, w]`.
    pub confidence: Option<Tensor>,
    /// `[Q, D, h, w]`.
    pub prob_volume: Option<Tensor>,
    /// `[1, D, h, w]`.
    pub hypotheses: Option<Tensor>,
}

/// The reference outputs of one pass.
#[derive(Debug, Clone, Default)]
pub struct Reference {
    pub stages: [ReferenceStage; 3],
    /// `[3]` per-stage loss bin widths.
    pub intervals: Option<Tensor>,
    /// The total loss.
    pub loss: Option<f32>,
}

impl Reference {
    /// `true` if the case holds no output of this pass at all.
    pub fn is_empty(&self) -> bool {
        self.intervals.is_none()
            && self.loss.is_none()
            && self.stages.iter().all(|s| {
                s.depth.is_none()
                    && s.confidence.is_none()
                    && s.prob_volume.is_none()
                    && s.hypotheses.is_none()
            })
    }
}

/// A golden case folder (format: `lamvs forward --help`).
#[derive(Debug, Clone)]
pub struct GoldenCase {
    dir: PathBuf,
    manifest: Manifest,
}

impl GoldenCase {
    /// Opens `dir` and checks its `manifest.json`.
    pub fn open(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref().to_path_buf();
        if !dir.is_dir() {
            return Err(MvsError::dataset(
                &dir,
                "not a directory (expected a golden case folder)",
            ));
        }
        let path = dir.join("manifest.json");
        if !path.is_file() {
            return Err(MvsError::dataset(
                &path,
                format!(
                    "missing file (every golden case has a manifest, format \"{GOLDEN_FORMAT}\")"
                ),
            ));
        }
        let text = std::fs::read_to_string(&path).map_err(|e| MvsError::io(&path, "reading", e))?;
        let manifest = Manifest::parse(&path, &text)?;
        Ok(GoldenCase { dir, manifest })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// The path of `file` inside the case.
    pub fn path(&self, file: &str) -> PathBuf {
        self.dir.join(file)
    }

    /// `true` if the case holds `file`.
    pub fn has(&self, file: &str) -> bool {
        self.path(file).is_file()
    }

    /// Reads the float32 array `file` and checks its shape; `what` says what
    /// the array is, for the error message.
    pub fn read_f32(&self, file: &str, shape: &[usize], what: &str) -> Result<Tensor> {
        let path = self.path(file);
        if !path.is_file() {
            return Err(MvsError::dataset(
                &path,
                format!("missing file (expected {what}: float32 {shape:?})"),
            ));
        }
        let array = layers::npy::read(&path)?;
        let values = match array.data {
            ArrayData::F32(v) => v,
            _ => {
                return Err(MvsError::parse(
                    &path,
                    "header",
                    format!(
                        "expected {what}: float32 ('<f4') {shape:?}; found {} {:?}",
                        array.dtype(),
                        array.shape
                    ),
                ))
            }
        };
        if array.shape != shape {
            return Err(MvsError::parse(
                &path,
                "header",
                format!(
                    "expected {what}: float32 {shape:?}; found float32 {:?}",
                    array.shape
                ),
            ));
        }
        Ok(Tensor::from_vec(shape, values)?)
    }

    /// [`read_f32`](Self::read_f32) if the file exists.
    pub fn read_optional(&self, file: &str, shape: &[usize], what: &str) -> Result<Option<Tensor>> {
        if self.has(file) {
            self.read_f32(file, shape, what).map(Some)
        } else {
            Ok(None)
        }
    }

    /// A scalar (`()` or `(1,)`) float32 array, if present.
    fn read_scalar(&self, file: &str, what: &str) -> Result<Option<f32>> {
        let path = self.path(file);
        if !path.is_file() {
            return Ok(None);
        }
        let array = layers::npy::read(&path)?;
        match (&array.data, array.shape.as_slice()) {
            (ArrayData::F32(v), [] | [1]) => Ok(Some(v[0])),
            _ => Err(MvsError::parse(
                &path,
                "header",
                format!(
                    "expected {what} as a float32 scalar (shape () or (1,)), found {} {:?}",
                    array.dtype(),
                    array.shape
                ),
            )),
        }
    }

    /// The network inputs as a batch of one: `imgs.npy` `[N, 3, H, W]`,
    /// `proj_stage{1,2,3}.npy` `[N, 2, 4, 4]`, `depth_values.npy` `[L]`.
    pub fn inputs(&self) -> Result<Inputs> {
        let m = &self.manifest;
        let n = m.views;
        let batch = |t: Tensor| -> Result<Tensor> {
            let mut shape = vec![1];
            shape.extend_from_slice(t.shape());
            Ok(t.reshape(&shape)?)
        };
        let images = self.read_f32(
            "imgs.npy",
            &[n, 3, m.height, m.width],
            "(N, 3, H, W) RGB images in [0, 1], view 0 = reference",
        )?;
        let mut proj = Vec::with_capacity(3);
        for key in STAGES {
            proj.push(batch(self.read_f32(
                &format!("proj_{key}.npy"),
                &[n, 2, 4, 4],
                "(N, 2, 4, 4) per-view [extrinsic, stage intrinsic]",
            )?)?);
        }
        let depth_values = self.read_depth_values()?;
        // invariant: the list was built with one entry per stage.
        let [p1, p2, p3]: [Tensor; 3] = proj.try_into().expect("three stages");
        Ok(Inputs {
            images: batch(images)?,
            proj: [p1, p2, p3],
            depth_values: batch(depth_values)?,
        })
    }

    fn read_depth_values(&self) -> Result<Tensor> {
        let path = self.path("depth_values.npy");
        if !path.is_file() {
            return Err(MvsError::dataset(
                &path,
                "missing file (expected the (L,) float32 initial hypothesis list, L >= 2)",
            ));
        }
        let array = layers::npy::read(&path)?;
        match (&array.data, array.shape.as_slice()) {
            (ArrayData::F32(v), &[l]) if l >= 2 => Ok(Tensor::from_vec(&[l], v.clone())?),
            _ => Err(MvsError::parse(
                &path,
                "header",
                format!(
                    "expected the (L,) float32 initial hypothesis list with L >= 2, found {} {:?}",
                    array.dtype(),
                    array.shape
                ),
            )),
        }
    }

    /// The ground truth (`depth_gt_stage{k}.npy`, `mask_stage{k}.npy`, each
    /// `[1, h_k, w_k]`), or `None` if the case has none of these files.
    pub fn targets(&self) -> Result<Option<Targets>> {
        let files: Vec<String> = STAGES
            .iter()
            .flat_map(|k| [format!("depth_gt_{k}.npy"), format!("mask_{k}.npy")])
            .collect();
        if files.iter().all(|f| !self.has(f)) {
            return Ok(None);
        }
        let mut depth = Vec::with_capacity(3);
        let mut mask = Vec::with_capacity(3);
        for (s, key) in STAGES.iter().enumerate() {
            let (h, w) = self.manifest.stage_size(s);
            depth.push(self.read_f32(
                &format!("depth_gt_{key}.npy"),
                &[1, h, w],
                "(1, h, w) ground-truth depth of the reference view",
            )?);
            mask.push(self.read_f32(
                &format!("mask_{key}.npy"),
                &[1, h, w],
                "(1, h, w) supervision mask (> 0.5 = supervised)",
            )?);
        }
        // invariant: the list was built with one entry per stage.
        let three = |v: Vec<Tensor>| -> [Tensor; 3] { v.try_into().expect("three stages") };
        Ok(Some(Targets {
            depth: three(depth),
            mask: three(mask),
        }))
    }

    /// The network with the case's weights, strictly loaded
    /// (`weights.safetensors`, official state_dict names).
    pub fn load_net(&self) -> Result<LamvsNet> {
        let path = self.path("weights.safetensors");
        if !path.is_file() {
            return Err(MvsError::dataset(
                &path,
                "missing file (expected the model weights, safetensors with the official state_dict names)",
            ));
        }
        LamvsNet::from_safetensors(&path, self.manifest.config())
    }

    /// The reference outputs of `pass` that the case holds.
    pub fn reference(&self, pass: Pass) -> Result<Reference> {
        let m = &self.manifest;
        let tag = pass.tag();
        let q = match pass {
            Pass::Eval => m.passes(),
            Pass::Train => 1,
        };
        let mut reference = Reference::default();
        for (s, key) in STAGES.iter().enumerate() {
            let (h, w) = m.stage_size(s);
            let d = m.ndepths[s];
            let name = |what: &str| format!("{tag}_{key}_{what}.npy");
            reference.stages[s] = ReferenceStage {
                depth: self.read_optional(&name("depth"), &[1, h, w], "the WTA depth")?,
                confidence: self.read_optional(
                    &name("confidence"),
                    &[1, h, w],
                    "the confidence",
                )?,
                prob_volume: self.read_optional(
                    &name("prob_volume"),
                    &[q, d, h, w],
                    "the probability volume (Q, D, h, w)",
                )?,
                hypotheses: self.read_optional(
                    &name("hypotheses"),
                    &[1, d, h, w],
                    "the hypotheses",
                )?,
            };
        }
        reference.intervals = self.read_optional(
            &format!("{tag}_intervals.npy"),
            &[3],
            "the per-stage loss bin widths",
        )?;
        reference.loss = self.read_scalar(&format!("{tag}_loss.npy"), "the total loss")?;
        Ok(reference)
    }

    /// `grads.safetensors` (float32 gradient per parameter), if present.
    pub fn reference_grads(&self) -> Result<Option<SafeTensors>> {
        self.read_safetensors("grads.safetensors", "float32 gradients")
    }

    /// `grads_f64.safetensors`: the reference's gradients computed in float64
    /// (stored as float32), if present (`tests/fixtures/golden/add_f64_grads.py`).
    pub fn reference_grads_f64(&self) -> Result<Option<SafeTensors>> {
        self.read_safetensors("grads_f64.safetensors", "float32 gradients")
    }

    /// `bn_after_train.safetensors` (BN buffers after the train pass), if present.
    pub fn reference_bn(&self) -> Result<Option<SafeTensors>> {
        self.read_safetensors("bn_after_train.safetensors", "BN buffers")
    }

    fn read_safetensors(&self, file: &str, what: &str) -> Result<Option<SafeTensors>> {
        let path = self.path(file);
        if !path.is_file() {
            return Ok(None);
        }
        let st = safetensors::read(&path)?;
        for (name, array) in &st.tensors {
            let ok = if name.ends_with("num_batches_tracked") {
                array.is_int()
            } else {
                matches!(array.data, ArrayData::F32(_))
            };
            if !ok {
                return Err(MvsError::parse(
                    &path,
                    format!("tensor {name}"),
                    format!(
                        "expected {what} (float32; int64 for num_batches_tracked), found {}",
                        array.dtype()
                    ),
                ));
            }
        }
        Ok(Some(st))
    }
}

/// An [`Array`]'s float32 values (`None` for other dtypes).
pub(crate) fn f32_values(array: &Array) -> Option<&[f32]> {
    match &array.data {
        ArrayData::F32(v) => Some(v),
        _ => None,
    }
}
