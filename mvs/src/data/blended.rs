//! BlendedMVS low-res (768 × 576; SPEC §7.3, §10.6), per scene:
//!
//! ```text
//! {scene}/blended_images/{id:08}.jpg   (.png accepted)
//! {scene}/cams/{id:08}_cam.txt         intrinsics at image size; only depth_min, interval read
//! {scene}/cams/pair.txt
//! {scene}/rendered_depth_maps/{id:08}.pfm
//! ```
//!
//! Native size (no resize, no crop); stage-1 intrinsic = `K` rows 0–1 × ¼;
//! GT mask = `depth ≥ depth_min` of the reference camera; sources by the
//! training rule (§5.3), shuffled per sample. Samples: every reference view
//! whose pair entry lists at least `N − 1` sources. Training-split
//! augmentation (colour jitter + motion blur, [`super::augment`]) per view,
//! seeded from `(shuffle_seed, index, view slot)`.

use super::augment::Augmentation;
use super::sample::{assemble, check_same_size, k_f32, scale_k, GroundTruth, PreparedView, Sample};
use super::views::mix;
use super::views::{shuffle_sources, training_sources};
use super::MvsDataset;
use crate::check;
use crate::error::{MvsError, Result};
use crate::io::cam::{read_cam, DepthStepRule};
use crate::io::image::{read_rgb, read_rgb8};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tensor::Tensor;

/// Separates the augmentation random stream from the view shuffle's.
const AUGMENT_STREAM: u64 = 0xA116_u64 << 48;
use crate::io::pair::read_pair;
use crate::io::pfm::read_pfm;
use std::path::PathBuf;

/// Settings of the BlendedMVS loader; defaults are the fine-tuning recipe.
#[derive(Debug, Clone, PartialEq)]
pub struct BlendedConfig {
    /// Dataset root holding one folder per scene.
    pub root: PathBuf,
    /// Scene folder names.
    pub scenes: Vec<String>,
    /// Views per sample `N`. Default 9.
    pub n_views: usize,
    /// Hypothesis list length `L`. Default 128.
    pub num_depth: usize,
    /// Factor on the interval. Default 1.06.
    pub interval_scale: f64,
    /// Permute the selected sources per sample. Default true.
    pub shuffle_views: bool,
    /// Colour jitter + motion blur per view (SPEC §7.3). Default true (the
    /// training split); set false for validation.
    pub augment: bool,
}

impl BlendedConfig {
    /// The fine-tuning recipe on `root` and `scenes`.
    pub fn new(root: impl Into<PathBuf>, scenes: Vec<String>) -> Self {
        BlendedConfig {
            root: root.into(),
            scenes,
            n_views: 9,
            num_depth: 128,
            interval_scale: 1.06,
            shuffle_views: true,
            augment: true,
        }
    }

    /// Names the first field that is out of range.
    pub fn validate(&self) -> Result<()> {
        check::non_empty("scenes", self.scenes.len(), "scenes")?;
        check::count_in("n_views", self.n_views, 3, check::MAX_VIEWS)?;
        check::count_in("num_depth", self.num_depth, 2, check::MAX_DEPTH_HYPOTHESES)?;
        check::positive("interval_scale", self.interval_scale)
    }
}

/// BlendedMVS samples in scene → pair-file order.
#[derive(Debug, Clone)]
pub struct BlendedDataset {
    config: BlendedConfig,
    /// `(scene index, reference, ranked sources)`.
    metas: Vec<(usize, usize, Vec<usize>)>,
}

impl BlendedDataset {
    /// Reads every scene's `cams/pair.txt`.
    pub fn open(config: BlendedConfig) -> Result<Self> {
        config.validate()?;
        let mut metas = Vec::new();
        for (s, scene) in config.scenes.iter().enumerate() {
            let pair = read_pair(&config.root.join(scene).join("cams").join("pair.txt"))?;
            for e in &pair.entries {
                if e.sources.len() + 1 >= config.n_views {
                    metas.push((s, e.ref_id, e.source_ids()));
                }
            }
        }
        Ok(BlendedDataset { config, metas })
    }

    /// Checks that every file some sample reads exists (images, cameras and
    /// the reference depth maps), naming the first missing one.
    pub fn check_files(&self) -> Result<()> {
        let mut seen = std::collections::HashSet::new();
        for (index, (s, ref_id, ranked)) in self.metas.iter().enumerate() {
            let scene = &self.config.scenes[*s];
            let dir = self.config.root.join(scene);
            let mut views = vec![*ref_id];
            views.extend(training_sources(ranked, self.config.n_views)?);
            let mut paths = vec![dir
                .join("rendered_depth_maps")
                .join(format!("{ref_id:08}.pfm"))];
            for &id in &views {
                paths.push(dir.join("cams").join(format!("{id:08}_cam.txt")));
                let jpg = dir.join("blended_images").join(format!("{id:08}.jpg"));
                paths.push(if jpg.is_file() {
                    jpg
                } else {
                    dir.join("blended_images").join(format!("{id:08}.png"))
                });
            }
            for path in paths {
                if seen.insert(path.clone()) && !path.is_file() {
                    return Err(MvsError::dataset(
                        &path,
                        format!("missing file (needed by sample {index}: {scene}, view {ref_id})"),
                    ));
                }
            }
        }
        Ok(())
    }
}

impl MvsDataset for BlendedDataset {
    fn len(&self) -> usize {
        self.metas.len()
    }

    fn get(&self, index: usize, shuffle_seed: u64) -> Result<Sample> {
        let (s, ref_id, ranked) = self.metas.get(index).ok_or_else(|| {
            MvsError::invalid(
                "index",
                format!("sample {index} of a dataset of {}", self.metas.len()),
            )
        })?;
        let scene = &self.config.scenes[*s];
        let dir = self.config.root.join(scene);
        let mut sources = training_sources(ranked, self.config.n_views)?;
        if self.config.shuffle_views {
            shuffle_sources(&mut sources, shuffle_seed, index);
        }
        let mut view_ids = vec![*ref_id];
        view_ids.extend(sources);
        let mut views: Vec<PreparedView> = Vec::with_capacity(view_ids.len());
        let mut depth_values = Vec::new();
        let mut depth_min = 0.0;
        for (i, &id) in view_ids.iter().enumerate() {
            let cam_path = dir.join("cams").join(format!("{id:08}_cam.txt"));
            let cam = read_cam(&cam_path)?;
            if i == 0 {
                let line = cam.depth_line(&cam_path)?;
                depth_min = line.depth_min;
                depth_values = line.hypotheses(
                    DepthStepRule::FirstTwo,
                    self.config.num_depth,
                    self.config.interval_scale,
                )?;
            }
            let jpg = dir.join("blended_images").join(format!("{id:08}.jpg"));
            let image_path = if jpg.is_file() {
                jpg
            } else {
                dir.join("blended_images").join(format!("{id:08}.png"))
            };
            let image = if self.config.augment {
                let (h, w, mut rgb) = read_rgb8(&image_path)?;
                let stream = (index as u64) << 8 | i as u64;
                let mut rng = ChaCha8Rng::seed_from_u64(mix(shuffle_seed ^ AUGMENT_STREAM, stream));
                let planar = Augmentation::draw(&mut rng).apply(&mut rgb, h, w)?;
                Tensor::from_vec(&[3, h, w], planar)?
            } else {
                read_rgb(&image_path)?
            };
            check_same_size(&views, &image, &image_path)?;
            views.push(PreparedView {
                image,
                extrinsic: cam.extrinsic,
                k_stage1: scale_k(k_f32(&cam.intrinsic), 0.25, 0.25),
            });
        }
        let (h, w) = (views[0].image.shape()[1], views[0].image.shape()[2]);
        let depth_path = dir
            .join("rendered_depth_maps")
            .join(format!("{ref_id:08}.pfm"));
        let depth = read_pfm(&depth_path)?;
        if depth.shape() != [h, w] {
            return Err(MvsError::dataset(
                &depth_path,
                format!("depth map is {:?}, the images {h} x {w}", depth.shape()),
            ));
        }
        let mask = depth.map(|d| if d as f64 >= depth_min { 1.0 } else { 0.0 });
        let gt = GroundTruth::from_maps(&depth, &mask, h, w)?;
        assemble(views, depth_values, Some(gt), view_ids, scene.clone(), None)
    }
}
