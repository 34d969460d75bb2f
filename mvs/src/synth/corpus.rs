//! An in-memory training corpus: synthetic samples rendered on the fly.
//!
//! Scene `s` (`0 ≤ s < scenes`) is [`SynthScene::build`] of the template
//! [`SynthConfig`] with seed `first_seed + s` — the same scene `lamvs synth
//! --seed first_seed+s` writes as `scan1` with the template's options (for
//! the default template: `--preset rich --supersample 1 --score-points 500`). Sample `index = s · V + r`
//! (`V` cameras per scene) has reference view `r`; its sources are the
//! SPEC §5.3 training rule applied to the scene's view-selection ranking
//! (the `pair.txt` of that scene, computed once per scene on first use and
//! kept: `V × 10` ids), shuffled per `(shuffle_seed, index)` like the DTU
//! loader. Its lighting index is drawn from `lights` by a hash of
//! `(seed, r)`, so it is fixed per sample.
//!
//! `get` renders just the sample's `N` colour images and the reference's
//! depth map, quantised to 8 bits exactly as the writers do, so a sample
//! equals what [`crate::data::DtuTrainDataset`] reads back from the written
//! scene (to float rounding of the text camera files).
//!
//! Rendering is most of a sample's cost (0.2–0.5 s at 256 × 320, as much as a
//! training step), and a sample's pixels are a pure function of
//! `(scene, view, lighting)`: its views, its lighting and its sources are the
//! same every epoch. So the corpus keeps what it rendered, up to
//! [`CorpusConfig::cache_bytes`] (the 8-bit images and the reference's depth
//! and mask), and later epochs only assemble. A cached sample is
//! bit-identical to a rendered one; once the budget is full, further
//! samples are rendered every time.

use super::score::view_selection;
use super::write::image_noise_seed;
use super::{SynthConfig, SynthScene};
use crate::data::sample::{assemble, k_f32, GroundTruth, PreparedView};
use crate::data::views::{mix, shuffle_sources, training_sources};
use crate::data::{MvsDataset, Sample};
use crate::error::{MvsError, Result};
use crate::io::cam::{DepthLine, DepthStepRule};
use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};
use tensor::Tensor;

/// Settings of the in-memory corpus.
#[derive(Debug, Clone, PartialEq)]
pub struct CorpusConfig {
    /// Seed of scene 0; scene `s` uses `first_seed + s` (wrapping).
    pub first_seed: u64,
    /// Number of scenes. Samples = `scenes × synth.views`.
    pub scenes: usize,
    /// Views per sample `N` (reference + `N − 1` sources). Default 5.
    pub views: usize,
    /// Hypothesis list length `L`. Default 192.
    pub num_depth: usize,
    /// Factor on the camera interval, as the DTU loader. Default 1.06.
    pub interval_scale: f64,
    /// Lighting indices (0 … 6 of the scene's `lights`) a sample may use. Default all 7.
    pub lights: Vec<usize>,
    /// Permute the selected sources per sample (SPEC §5.3). Default true.
    pub shuffle_views: bool,
    /// The scene template: image size, cameras per scene (`synth.views`,
    /// default 16), geometry, rendering. Its `seed` and `scenes` are
    /// ignored (replaced per scene); its `num_depth` / `interval_scale`
    /// are kept equal to the fields above.
    pub synth: SynthConfig,
    /// Memory for rendered pixels kept between epochs, bytes (0: render
    /// every time). Speed only: samples are identical either way. A view
    /// costs `3·H·W` bytes, a reference's depth and mask `8·H·W`. Default 0.
    pub cache_bytes: usize,
}

impl CorpusConfig {
    /// `scenes` scenes from seed `first_seed` with `height × width` images
    /// and `views` views per sample; 16 cameras per scene and the rich
    /// preset ([`SynthConfig::rich`]: mixed rigs, rich shapes, photographs,
    /// highlights, per-view photometry and depth ranges) rendered with one
    /// ray per pixel (4× cheaper; the per-view blur softens the edges) and
    /// 500 view-selection points per view.
    /// [`CorpusConfig::basic`] is the original generator instead.
    pub fn new(first_seed: u64, scenes: usize, height: usize, width: usize, views: usize) -> Self {
        let mut synth = SynthConfig::rich(first_seed, 16, height, width);
        synth.supersample = 1;
        // The ranking is computed once per scene; 500 points per view rank
        // the neighbours as well as 2000 at a quarter of the cost.
        synth.score_points = 500;
        Self::with_template(first_seed, scenes, views, synth)
    }

    /// As [`CorpusConfig::new`] on the original generator's scenes (basic
    /// shapes, DTU-like arc, fixed depth range 425 … 931, 2 × 2 rays per pixel).
    pub fn basic(
        first_seed: u64,
        scenes: usize,
        height: usize,
        width: usize,
        views: usize,
    ) -> Self {
        let synth = SynthConfig::new(first_seed, 16, height, width);
        Self::with_template(first_seed, scenes, views, synth)
    }

    /// A corpus on the scene template `synth` (its seed is replaced per scene).
    pub fn with_template(first_seed: u64, scenes: usize, views: usize, synth: SynthConfig) -> Self {
        CorpusConfig {
            first_seed,
            scenes,
            views,
            num_depth: synth.num_depth,
            interval_scale: synth.interval_scale,
            lights: (0..7).collect(),
            shuffle_views: true,
            synth,
            cache_bytes: 0,
        }
    }

    /// The generator configuration of scene `scene`.
    pub fn scene_config(&self, scene: usize) -> SynthConfig {
        let mut c = self.synth.clone();
        c.seed = self.first_seed.wrapping_add(scene as u64);
        c.scenes = 1;
        c.num_depth = self.num_depth;
        c.interval_scale = self.interval_scale;
        c
    }

    /// Names the first field that is out of range.
    pub fn validate(&self) -> Result<()> {
        if self.scenes == 0 || self.scenes > 100_000_000 {
            return Err(MvsError::invalid(
                "scenes",
                format!("need 1..=100000000 scenes, got {}", self.scenes),
            ));
        }
        if self.views < 3 {
            return Err(MvsError::invalid(
                "views",
                format!(
                    "the training view rule needs >= 3 views, got {}",
                    self.views
                ),
            ));
        }
        if self.views > self.synth.views {
            return Err(MvsError::invalid(
                "views",
                format!(
                    "{} views per sample but only {} cameras per scene",
                    self.views, self.synth.views
                ),
            ));
        }
        if self.lights.is_empty() {
            return Err(MvsError::invalid("lights", "no lighting index given"));
        }
        if let Some(&l) = self.lights.iter().find(|&&l| l >= 7) {
            return Err(MvsError::invalid(
                "lights",
                format!("lighting index {l}, need 0..=6"),
            ));
        }
        self.scene_config(0).validate()
    }
}

/// The synthetic training corpus ([`MvsDataset`]); `Send + Sync`.
#[derive(Debug)]
pub struct SynthCorpus {
    config: CorpusConfig,
    /// Per scene, once computed: for every reference view its ranked sources.
    rankings: Vec<OnceLock<Vec<Vec<usize>>>>,
    /// Rendered pixels, up to `config.cache_bytes`.
    cache: Mutex<RenderCache>,
}

/// What [`SynthCorpus`] keeps of its renders: 8-bit images by
/// `(scene, view, lighting)`, the reference depth and mask by `(scene, view)`.
#[derive(Debug, Default)]
struct RenderCache {
    bytes: usize,
    images: HashMap<(usize, usize, usize), Arc<Vec<u8>>>,
    depths: HashMap<(usize, usize), Arc<DepthAndMask>>,
}

/// A reference view's GT depth (scene units, 0 where no surface) and which
/// pixels lie in its valid depth range.
#[derive(Debug)]
struct DepthAndMask {
    depth: Vec<f32>,
    mask: Vec<f32>,
}

impl DepthAndMask {
    fn bytes(&self) -> usize {
        4 * (self.depth.len() + self.mask.len())
    }
}

impl SynthCorpus {
    /// Checks the configuration; scenes are built lazily.
    pub fn new(config: CorpusConfig) -> Result<Self> {
        config.validate()?;
        let rankings = (0..config.scenes).map(|_| OnceLock::new()).collect();
        Ok(SynthCorpus {
            config,
            rankings,
            cache: Mutex::default(),
        })
    }

    /// Bytes of rendered pixels held now (at most `config.cache_bytes`).
    pub fn cached_bytes(&self) -> usize {
        self.lock_cache().bytes
    }

    fn lock_cache(&self) -> std::sync::MutexGuard<'_, RenderCache> {
        // A panic elsewhere cannot leave the maps half-updated (each insert
        // is one call), so a poisoned lock is still sound to use.
        self.cache.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The cached value of `key` in the map `pick` selects, or `render`'s,
    /// kept if it fits the budget. Renders outside the lock, so the budget
    /// check may let two threads render the same key; both results are equal.
    fn cached<K, V>(
        &self,
        key: K,
        pick: fn(&mut RenderCache) -> &mut HashMap<K, Arc<V>>,
        size: fn(&V) -> usize,
        render: impl FnOnce() -> Result<V>,
    ) -> Result<Arc<V>>
    where
        K: std::hash::Hash + Eq,
    {
        if let Some(v) = pick(&mut self.lock_cache()).get(&key) {
            return Ok(Arc::clone(v));
        }
        let value = Arc::new(render()?);
        let mut cache = self.lock_cache();
        let bytes = size(&value);
        if cache.bytes + bytes <= self.config.cache_bytes {
            cache.bytes += bytes;
            pick(&mut cache).insert(key, Arc::clone(&value));
        }
        Ok(value)
    }

    /// The configuration in use.
    pub fn config(&self) -> &CorpusConfig {
        &self.config
    }

    /// Cameras (= reference views) per scene.
    pub fn views_per_scene(&self) -> usize {
        self.config.synth.views
    }

    /// `(scene, reference view)` of sample `index`.
    pub fn locate(&self, index: usize) -> Result<(usize, usize)> {
        if index >= self.len() {
            return Err(MvsError::invalid(
                "index",
                format!("sample {index} of a corpus of {}", self.len()),
            ));
        }
        let v = self.views_per_scene();
        Ok((index / v, index % v))
    }

    /// The lighting index of reference view `ref_id` of a scene with seed `seed`.
    fn light(&self, seed: u64, ref_id: usize) -> usize {
        let l = &self.config.lights;
        l[(mix(seed ^ 0x11_6117, ref_id as u64) % l.len() as u64) as usize]
    }
}

impl MvsDataset for SynthCorpus {
    fn len(&self) -> usize {
        self.config.scenes * self.views_per_scene()
    }

    fn get(&self, index: usize, shuffle_seed: u64) -> Result<Sample> {
        let (s, ref_id) = self.locate(index)?;
        let config = self.config.scene_config(s);
        let scene = SynthScene::build(&config, 0)?;
        let ranking = self.rankings[s].get_or_init(|| {
            view_selection(&scene, config.score_points)
                .entries
                .iter()
                .map(|e| e.source_ids())
                .collect()
        });
        let ranked = ranking
            .get(ref_id)
            .ok_or_else(|| MvsError::invalid("index", format!("no ranking for view {ref_id}")))?;
        let mut sources = training_sources(ranked, self.config.views)?;
        if self.config.shuffle_views {
            shuffle_sources(&mut sources, shuffle_seed, index);
        }
        let mut view_ids = vec![ref_id];
        view_ids.extend(sources);

        let light = self.light(config.seed, ref_id);
        let light_params = [scene.lights[light]];
        let (h, w) = (scene.height, scene.width);
        let mut views = Vec::with_capacity(view_ids.len());
        for &vid in &view_ids {
            let cam = scene.camera(vid)?;
            let rgb8 = self.cached(
                (s, vid, light),
                |c| &mut c.images,
                |v| v.len(),
                || {
                    let colour = scene.render_colour(vid, &light_params)?;
                    let seed = image_noise_seed(config.seed, 0, vid, light);
                    Ok(scene.responses[vid].apply(&colour[0], h, w, config.noise, seed))
                },
            )?;
            // Interleaved HWC bytes → planar CHW in [0, 1], as `read_rgb`.
            let mut data = vec![0f32; 3 * h * w];
            for (i, px) in rgb8.chunks_exact(3).enumerate() {
                for c in 0..3 {
                    data[c * h * w + i] = px[c] as f32 / 255.0;
                }
            }
            // The DTU layout's cameras refer to ¼ of the image size (stage 1).
            let mut k1 = cam.intrinsic;
            for c in 0..3 {
                k1[(0, c)] *= 0.25;
                k1[(1, c)] *= 0.25;
            }
            views.push(PreparedView {
                image: Tensor::from_vec(&[3, h, w], data)?,
                extrinsic: cam.extrinsic,
                k_stage1: k_f32(&k1),
            });
        }
        let (depth_min, interval) = scene.depth_lines[ref_id];
        let depth_values = DepthLine {
            depth_min,
            interval,
            num: None,
            depth_max: None,
        }
        .hypotheses(
            DepthStepRule::FirstTwo,
            self.config.num_depth,
            self.config.interval_scale,
        )?;

        // GT at the image pixels' own rays (what the DTU full-resolution
        // pipeline reproduces), masked to the valid depth range.
        let rendered = self.cached(
            (s, ref_id),
            |c| &mut c.depths,
            DepthAndMask::bytes,
            || {
                let cam = scene.camera(ref_id)?;
                let depth = scene.render_depth(ref_id, &cam.intrinsic, h, w)?;
                let in_range = |d: f64| d > 0.0 && scene.in_view_range(ref_id, d);
                Ok(DepthAndMask {
                    mask: depth
                        .iter()
                        .map(|&d| f32::from(u8::from(in_range(d))))
                        .collect(),
                    depth: depth.iter().map(|&d| d as f32).collect(),
                })
            },
        )?;
        let depth = Tensor::from_vec(&[h, w], rendered.depth.clone())?;
        let mask = Tensor::from_vec(&[h, w], rendered.mask.clone())?;
        let gt = GroundTruth::from_maps(&depth, &mask, h, w)?;
        assemble(
            views,
            depth_values,
            Some(gt),
            view_ids,
            format!("synth{}", config.seed),
            Some(light),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn corpus_is_send_and_sync() {
        fn check<T: Send + Sync>() {}
        check::<SynthCorpus>();
    }

    #[test]
    fn bad_configs_name_the_field() {
        let mut c = CorpusConfig::new(0, 2, 64, 80, 5);
        c.views = 2;
        assert!(SynthCorpus::new(c.clone()).is_err());
        c.views = 17;
        assert!(SynthCorpus::new(c.clone()).is_err());
        c.views = 5;
        c.lights = vec![7];
        assert!(SynthCorpus::new(c).is_err());
        let corpus = SynthCorpus::new(CorpusConfig::new(0, 2, 64, 80, 5)).unwrap();
        assert_eq!(corpus.len(), 32);
        assert!(corpus.get(32, 0).is_err());
    }
}
