//! The generic MVSNet test layout (DTU test, Tanks and Temples, Middlebury;
//! SPEC §8, §10.6), per scene:
//!
//! ```text
//! pair.txt
//! cams/{id:08}_cam.txt                 intrinsics at the image's own resolution
//! images/{id:08}.jpg|.png              (images_post/ preferred when present)
//! depth_gt/{id:08}.pfm                 optional GT depth at image resolution (0 = unknown)
//! depth_gt/{id:08}_mask.png            optional GT mask (> 10 = valid; default depth > 0)
//! ```
//!
//! Every view is resized to a multiple of 32 within `max_h × max_w`
//! (SPEC §8.1) with its intrinsics: `K` rows 0–1 ÷ 4 (stage 1), then × the
//! per-axis resize factors; sources whose size differs are then brought to
//! the reference's size. Sources: the top `N' − 1` of `pair.txt`, padded by
//! repeating the first; reference views without sources are skipped.

use super::resize::bilinear_half_pixel;
use super::sample::{assemble, k_f32, scale_k, GroundTruth, PreparedView, Sample};
use super::views::test_sources;
use super::MvsDataset;
use crate::check;
use crate::error::{MvsError, Result};
use crate::io::cam::{read_cam, DepthStepRule};
use crate::io::image::{read_gray, read_rgb};
use crate::io::pair::read_pair;
use crate::io::pfm::read_pfm;
use std::path::{Path, PathBuf};
use tensor::Tensor;

/// Settings of the test loader; defaults are the DTU evaluation recipe.
#[derive(Debug, Clone, PartialEq)]
pub struct TestConfig {
    /// The scene folder (holds `pair.txt`, `cams/`, `images/`).
    pub scene_dir: PathBuf,
    /// Views per sample `N'` including the reference. Default 5.
    pub n_views: usize,
    /// Largest network input height / width (pixels). Defaults 864 / 1152.
    pub max_h: usize,
    pub max_w: usize,
    /// Hypothesis list length `L`. Default 192.
    pub num_depth: usize,
    /// Factor on the (rescaled) interval. Default 1.06.
    pub interval_scale: f64,
    /// Bring every view to the size of the first sample's reference view
    /// instead of each sample's own reference (the reference's `fix_res`).
    /// Default false.
    pub fix_size_to_first: bool,
}

impl TestConfig {
    /// The DTU evaluation recipe on `scene_dir`.
    pub fn new(scene_dir: impl Into<PathBuf>) -> Self {
        TestConfig {
            scene_dir: scene_dir.into(),
            n_views: 5,
            max_h: 864,
            max_w: 1152,
            num_depth: 192,
            interval_scale: 1.06,
            fix_size_to_first: false,
        }
    }

    /// Names the first field that is out of range.
    pub fn validate(&self) -> Result<()> {
        check::count_in("n_views", self.n_views, 2, check::MAX_VIEWS)?;
        check::count_in("max_h", self.max_h, 32, check::MAX_SIDE)?;
        check::count_in("max_w", self.max_w, 32, check::MAX_SIDE)?;
        check::count_in("num_depth", self.num_depth, 2, check::MAX_DEPTH_HYPOTHESES)?;
        check::positive("interval_scale", self.interval_scale)
    }
}

/// The network input size of an `h × w` image (SPEC §8.1, with the
/// reference's float arithmetic): shrink by `a = max_h / h` (or `max_w / w`
/// if that is still too wide) when too large, then floor to multiples of 32.
pub fn network_size(h: usize, w: usize, max_h: usize, max_w: usize) -> (usize, usize) {
    let (hf, wf) = (h as f64, w as f64);
    let floor32 = |v: f64| ((v / 32.0).floor() * 32.0) as usize;
    if h > max_h || w > max_w {
        let mut a = max_h as f64 / hf;
        if a * wf > max_w as f64 {
            a = max_w as f64 / wf;
        }
        (floor32(a * hf), floor32(a * wf))
    } else {
        (floor32(hf), floor32(wf))
    }
}

/// The image of view `id`: `images_post/` first, then `images/`; `.jpg`,
/// `.png`, `.jpeg` in that order.
pub fn find_image(scene_dir: &Path, id: usize) -> Result<PathBuf> {
    let mut tried = Vec::new();
    for dir in ["images_post", "images"] {
        for ext in ["jpg", "png", "jpeg"] {
            let p = scene_dir.join(dir).join(format!("{id:08}.{ext}"));
            if p.is_file() {
                return Ok(p);
            }
            tried.push(format!("{dir}/{id:08}.{ext}"));
        }
    }
    Err(MvsError::dataset(
        scene_dir,
        format!("no image for view {id} (tried {})", tried.join(", ")),
    ))
}

/// Test-layout samples, one per reference view of `pair.txt` with at least
/// one source, in pair-file order.
#[derive(Debug, Clone)]
pub struct TestDataset {
    config: TestConfig,
    scene: String,
    /// `(reference, sources)` with sources already padded to `N' − 1`.
    metas: Vec<(usize, Vec<usize>)>,
    fixed_size: Option<(usize, usize)>,
}

impl TestDataset {
    /// Reads `pair.txt`; the scene name is the folder name.
    pub fn open(config: TestConfig) -> Result<Self> {
        config.validate()?;
        let pair = read_pair(&config.scene_dir.join("pair.txt"))?;
        let metas: Vec<(usize, Vec<usize>)> = pair
            .entries
            .iter()
            .filter_map(|e| test_sources(&e.source_ids(), config.n_views).map(|s| (e.ref_id, s)))
            .collect();
        let scene = config
            .scene_dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let fixed_size = match (config.fix_size_to_first, metas.first()) {
            (true, Some(&(ref_id, _))) => {
                let img = read_rgb(&find_image(&config.scene_dir, ref_id)?)?;
                Some(network_size(
                    img.shape()[1],
                    img.shape()[2],
                    config.max_h,
                    config.max_w,
                ))
            }
            _ => None,
        };
        Ok(TestDataset {
            config,
            scene,
            metas,
            fixed_size,
        })
    }

    /// The scene name (folder name).
    pub fn scene(&self) -> &str {
        &self.scene
    }

    /// `(reference, sources)` of every sample.
    pub fn views(&self) -> &[(usize, Vec<usize>)] {
        &self.metas
    }

    /// Loads one view: image resized per §8.1, stage-1 intrinsic.
    fn prepare_view(
        &self,
        id: usize,
        target: Option<(usize, usize)>,
    ) -> Result<(PreparedView, Option<crate::io::cam::DepthLine>)> {
        let cam_path = self
            .config
            .scene_dir
            .join("cams")
            .join(format!("{id:08}_cam.txt"));
        let cam = read_cam(&cam_path)?;
        let image_path = find_image(&self.config.scene_dir, id)?;
        let image = read_rgb(&image_path)?;
        let (h, w) = (image.shape()[1], image.shape()[2]);
        crate::io::cam::check_image_size(&cam_path, &cam.intrinsic, &image_path, h, w)?;
        let (new_h, new_w) = network_size(h, w, self.config.max_h, self.config.max_w);
        if new_h == 0 || new_w == 0 {
            return Err(MvsError::dataset(
                &cam_path,
                format!("view {id}: a {h} x {w} image is smaller than 32 pixels"),
            ));
        }
        // Stage 1 = ÷4, then the per-axis resize factors (f32, as in the reference).
        let k = scale_k(k_f32(&cam.intrinsic), 0.25, 0.25);
        let mut k = scale_k(
            k,
            (new_w as f64 / w as f64) as f32,
            (new_h as f64 / h as f64) as f32,
        );
        let mut image = bilinear_half_pixel(&image, new_h, new_w)?;
        if let Some((th, tw)) = target {
            if (th, tw) != (new_h, new_w) {
                k = scale_k(
                    k,
                    (tw as f64 / new_w as f64) as f32,
                    (th as f64 / new_h as f64) as f32,
                );
                image = bilinear_half_pixel(&image, th, tw)?;
            }
        }
        Ok((
            PreparedView {
                image,
                extrinsic: cam.extrinsic,
                k_stage1: k,
            },
            cam.depth,
        ))
    }

    /// Optional GT of view `id` resampled to `height × width`.
    fn ground_truth(&self, id: usize, height: usize, width: usize) -> Result<Option<GroundTruth>> {
        let dir = self.config.scene_dir.join("depth_gt");
        let depth_path = dir.join(format!("{id:08}.pfm"));
        if !depth_path.is_file() {
            return Ok(None);
        }
        let depth = read_pfm(&depth_path)?;
        if depth.rank() != 2 {
            return Err(MvsError::dataset(
                &depth_path,
                format!(
                    "expected a 1-channel depth map, got shape {:?}",
                    depth.shape()
                ),
            ));
        }
        let mask_path = dir.join(format!("{id:08}_mask.png"));
        let mask = if mask_path.is_file() {
            let g = read_gray(&mask_path)?;
            if [g.height, g.width] != depth.shape() {
                return Err(MvsError::dataset(
                    &mask_path,
                    format!(
                        "mask is {} x {}, the depth map {:?}",
                        g.height,
                        g.width,
                        depth.shape()
                    ),
                ));
            }
            Tensor::from_vec(
                depth.shape(),
                g.data
                    .iter()
                    .map(|&v| if v > 10 { 1.0 } else { 0.0 })
                    .collect(),
            )?
        } else {
            depth.map(|d| if d > 0.0 { 1.0 } else { 0.0 })
        };
        Ok(Some(GroundTruth::from_maps(&depth, &mask, height, width)?))
    }
}

impl MvsDataset for TestDataset {
    fn len(&self) -> usize {
        self.metas.len()
    }

    fn get(&self, index: usize, _shuffle_seed: u64) -> Result<Sample> {
        let (ref_id, sources) = self.metas.get(index).ok_or_else(|| {
            MvsError::invalid(
                "index",
                format!("sample {index} of a dataset of {}", self.metas.len()),
            )
        })?;
        let (reference, depth) = self.prepare_view(*ref_id, self.fixed_size)?;
        let cam_path = self
            .config
            .scene_dir
            .join("cams")
            .join(format!("{ref_id:08}_cam.txt"));
        let depth = depth.ok_or_else(|| {
            MvsError::parse(
                &cam_path,
                "line 12",
                "expected a depth line `depth_min interval [num [depth_max]]`",
            )
        })?;
        let depth_values = depth.hypotheses(
            DepthStepRule::Rescaled,
            self.config.num_depth,
            self.config.interval_scale,
        )?;
        let target = (reference.image.shape()[1], reference.image.shape()[2]);
        let mut views = vec![reference];
        for &id in sources {
            views.push(self.prepare_view(id, Some(target))?.0);
        }
        let mut view_ids = vec![*ref_id];
        view_ids.extend(sources.iter().copied());
        let gt = self.ground_truth(*ref_id, target.0, target.1)?;
        assemble(views, depth_values, gt, view_ids, self.scene.clone(), None)
    }
}

#[cfg(test)]
mod tests {
    use super::network_size;

    #[test]
    fn network_sizes_match_spec_examples() {
        // SPEC §8.1: DTU 1600 × 1200 → 1152 × 864; T&T 1920 × 1080 within 2048 × 1080 → 1920 × 1056;
        // Panther (limits 1216 × 896) → 1216 × 672; small images are only floored.
        assert_eq!(network_size(1200, 1600, 864, 1152), (864, 1152));
        assert_eq!(network_size(1080, 1920, 1080, 2048), (1056, 1920));
        assert_eq!(network_size(1080, 1920, 896, 1216), (672, 1216));
        assert_eq!(network_size(480, 640, 864, 1152), (480, 640));
        assert_eq!(network_size(64, 80, 864, 1152), (64, 64));
        assert_eq!(network_size(20, 80, 864, 1152), (0, 64));
    }
}
