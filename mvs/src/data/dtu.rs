//! The DTU training layout (MVSNet preprocessing + full-resolution depth;
//! SPEC §7.1, §7.2, §10.6):
//!
//! ```text
//! Cameras/pair.txt                                   shared ranked sources
//! Cameras/train/{vid:08}_cam.txt                     intrinsics at ¼ image size
//! Rectified/{scan}_train/rect_{vid+1:03}_{light}_r5000.png   images (1-based view)
//! Depths_raw/{scan}/depth_map_{vid:04}.pfm           full-res GT depth (0 = invalid)
//! Depths_raw/{scan}/depth_visual_{vid:04}.png        full-res 8-bit mask (> 10 = valid)
//! ```
//!
//! GT preparation, generalised from DTU's 1600 × 1200 → 800 × 600 → 640 × 512:
//! the full-resolution map `Hf × Wf` is nearest-downsampled to
//! `⌊Hf/2⌋ × ⌊Wf/2⌋` (`in[2i, 2j]`), centre-cropped to the image size
//! `H × W` at offsets `⌊(⌊Hf/2⌋ − H)/2⌋`, `⌊(⌊Wf/2⌋ − W)/2⌋`, then taken
//! every 4th / 2nd / 1st pixel per stage. For DTU this is exactly rows 44…555,
//! columns 80…719.

use super::resize::{crop, nearest_every_nth};
use super::sample::{assemble, check_same_size, k_f32, GroundTruth, PreparedView, Sample};
use super::views::{shuffle_sources, training_sources};
use super::MvsDataset;
use crate::check;
use crate::error::{MvsError, Result};
use crate::io::cam::{read_cam, DepthStepRule};
use crate::io::image::{read_gray, read_rgb};
use crate::io::pair::{read_pair, PairFile};
use crate::io::pfm::read_pfm;
use std::path::{Path, PathBuf};
use tensor::Tensor;

/// Settings of the DTU training loader; defaults are the published recipe.
#[derive(Debug, Clone, PartialEq)]
pub struct DtuTrainConfig {
    /// Dataset root (holds `Cameras/`, `Rectified/`, `Depths_raw/`).
    pub root: PathBuf,
    /// Scan names, e.g. `scan2` (see [`super::lists`]).
    pub scans: Vec<String>,
    /// Views per sample `N` including the reference. Default 5.
    pub n_views: usize,
    /// Hypothesis list length `L`. Default 192.
    pub num_depth: usize,
    /// Factor on the camera file's interval. Default 1.06.
    pub interval_scale: f64,
    /// Lighting indices enumerated per reference view. Default 0..=6.
    pub lights: Vec<usize>,
    /// Permute the selected sources per sample (SPEC §5.3). Default true.
    pub shuffle_views: bool,
}

impl DtuTrainConfig {
    /// The published recipe on `root` and `scans`.
    pub fn new(root: impl Into<PathBuf>, scans: Vec<String>) -> Self {
        DtuTrainConfig {
            root: root.into(),
            scans,
            n_views: 5,
            num_depth: 192,
            interval_scale: 1.06,
            lights: (0..7).collect(),
            shuffle_views: true,
        }
    }

    /// Names the first field that is out of range.
    pub fn validate(&self) -> Result<()> {
        check::non_empty("scans", self.scans.len(), "scans")?;
        check::count_in("n_views", self.n_views, 3, check::MAX_VIEWS)?;
        check::count_in("num_depth", self.num_depth, 2, check::MAX_DEPTH_HYPOTHESES)?;
        check::positive("interval_scale", self.interval_scale)?;
        check::non_empty("lights", self.lights.len(), "lighting index")
    }
}

/// One sample's identity: scan, reference, its ranked sources and light.
#[derive(Debug, Clone, PartialEq)]
struct Meta {
    scan: usize,
    ref_id: usize,
    ranked: Vec<usize>,
    light: usize,
}

/// DTU training samples in the reference order: scan → reference view (pair
/// file order) → light.
#[derive(Debug, Clone)]
pub struct DtuTrainDataset {
    config: DtuTrainConfig,
    metas: Vec<Meta>,
}

impl DtuTrainDataset {
    /// Reads `Cameras/pair.txt` and checks that every scan's image and depth
    /// folders exist.
    pub fn open(config: DtuTrainConfig) -> Result<Self> {
        config.validate()?;
        let pair: PairFile = read_pair(&config.root.join("Cameras").join("pair.txt"))?;
        for scan in &config.scans {
            for dir in [
                config.root.join("Rectified").join(format!("{scan}_train")),
                config.root.join("Depths_raw").join(scan),
            ] {
                if !dir.is_dir() {
                    return Err(MvsError::dataset(
                        &dir,
                        format!("missing folder of scan `{scan}`"),
                    ));
                }
            }
        }
        let mut metas = Vec::new();
        for scan in 0..config.scans.len() {
            for entry in &pair.entries {
                for &light in &config.lights {
                    metas.push(Meta {
                        scan,
                        ref_id: entry.ref_id,
                        ranked: entry.source_ids(),
                        light,
                    });
                }
            }
        }
        Ok(DtuTrainDataset { config, metas })
    }

    /// The configuration in use.
    pub fn config(&self) -> &DtuTrainConfig {
        &self.config
    }

    /// Checks that every file some sample reads exists (images of the
    /// selected views under every light, cameras, depth maps and masks), so
    /// a gap in the data fails before training rather than hours into it.
    /// The error names the first missing file and the sample that needs it.
    pub fn check_files(&self) -> Result<()> {
        let mut seen = std::collections::HashSet::new();
        for (index, meta) in self.metas.iter().enumerate() {
            let scan = &self.config.scans[meta.scan];
            let mut views = vec![meta.ref_id];
            views.extend(training_sources(&meta.ranked, self.config.n_views)?);
            let depth_dir = self.config.root.join("Depths_raw").join(scan);
            let mut paths = vec![
                depth_dir.join(format!("depth_map_{:04}.pfm", meta.ref_id)),
                depth_dir.join(format!("depth_visual_{:04}.png", meta.ref_id)),
            ];
            for &vid in &views {
                paths.push(self.cam_path(vid));
                paths.push(self.image_path(scan, vid, meta.light));
            }
            for path in paths {
                if seen.insert(path.clone()) && !path.is_file() {
                    return Err(MvsError::dataset(
                        &path,
                        format!(
                            "missing file (needed by sample {index}: {scan}, view {}, light {})",
                            meta.ref_id, meta.light
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    fn image_path(&self, scan: &str, vid: usize, light: usize) -> PathBuf {
        self.config
            .root
            .join("Rectified")
            .join(format!("{scan}_train"))
            .join(format!("rect_{:03}_{light}_r5000.png", vid + 1))
    }

    fn cam_path(&self, vid: usize) -> PathBuf {
        self.config
            .root
            .join("Cameras")
            .join("train")
            .join(format!("{vid:08}_cam.txt"))
    }
}

/// Reads the full-resolution depth and `depth_visual` mask and applies the
/// §7.2 pipeline down to the image size `height × width`.
pub fn prepare_dtu_gt(
    depth_path: &Path,
    visual_path: &Path,
    height: usize,
    width: usize,
) -> Result<GroundTruth> {
    let depth = read_pfm(depth_path)?;
    let (hf, wf) = match depth.shape() {
        &[h, w] => (h, w),
        other => {
            return Err(MvsError::dataset(
                depth_path,
                format!("expected a 1-channel depth map, got shape {other:?}"),
            ))
        }
    };
    let visual = read_gray(visual_path)?;
    if (visual.height, visual.width) != (hf, wf) {
        return Err(MvsError::dataset(
            visual_path,
            format!(
                "mask is {} x {}, the depth map {hf} x {wf}",
                visual.height, visual.width
            ),
        ));
    }
    let mask = Tensor::from_vec(
        &[hf, wf],
        visual
            .data
            .iter()
            .map(|&v| if v > 10 { 1.0 } else { 0.0 })
            .collect(),
    )?;
    let (hh, wh) = (hf / 2, wf / 2);
    if hh < height || wh < width {
        return Err(MvsError::dataset(
            depth_path,
            format!("a {hf} x {wf} depth map halves to {hh} x {wh}, smaller than the {height} x {width} images"),
        ));
    }
    let (top, left) = ((hh - height) / 2, (wh - width) / 2);
    let prep = |m: &Tensor| -> Result<Tensor> {
        crop(&nearest_every_nth(m, hh, wh)?, top, left, height, width)
    };
    GroundTruth::from_maps(&prep(&depth)?, &prep(&mask)?, height, width)
}

impl MvsDataset for DtuTrainDataset {
    fn len(&self) -> usize {
        self.metas.len()
    }

    fn get(&self, index: usize, shuffle_seed: u64) -> Result<Sample> {
        let meta = self.metas.get(index).ok_or_else(|| {
            MvsError::invalid(
                "index",
                format!("sample {index} of a dataset of {}", self.metas.len()),
            )
        })?;
        let scan = &self.config.scans[meta.scan];
        let mut sources = training_sources(&meta.ranked, self.config.n_views)?;
        if self.config.shuffle_views {
            shuffle_sources(&mut sources, shuffle_seed, index);
        }
        let mut view_ids = vec![meta.ref_id];
        view_ids.extend(sources);
        let mut views = Vec::with_capacity(view_ids.len());
        let mut depth_values = Vec::new();
        for (i, &vid) in view_ids.iter().enumerate() {
            let cam_path = self.cam_path(vid);
            let cam = read_cam(&cam_path)?;
            if i == 0 {
                depth_values = cam.depth_line(&cam_path)?.hypotheses(
                    DepthStepRule::FirstTwo,
                    self.config.num_depth,
                    self.config.interval_scale,
                )?;
            }
            let image_path = self.image_path(scan, vid, meta.light);
            let image = read_rgb(&image_path)?;
            check_same_size(&views, &image, &image_path)?;
            // Training cameras already refer to ¼ of the image size: stage 1 as read.
            views.push(PreparedView {
                image,
                extrinsic: cam.extrinsic,
                k_stage1: k_f32(&cam.intrinsic),
            });
        }
        let (h, w) = (views[0].image.shape()[1], views[0].image.shape()[2]);
        let depth_dir = self.config.root.join("Depths_raw").join(scan);
        let gt = prepare_dtu_gt(
            &depth_dir.join(format!("depth_map_{:04}.pfm", meta.ref_id)),
            &depth_dir.join(format!("depth_visual_{:04}.png", meta.ref_id)),
            h,
            w,
        )?;
        assemble(
            views,
            depth_values,
            Some(gt),
            view_ids,
            scan.clone(),
            Some(meta.light),
        )
    }
}
