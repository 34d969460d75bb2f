//! Training data: the datasets of a run, the per-epoch sample order, random
//! crops, and the loader thread that assembles batches ahead of the step.
//!
//! Every choice is a pure function of `(seed, epoch, slot)`:
//! * order: epoch `e` visits `perm_e(0 … n−1)`, a Fisher–Yates permutation
//!   with ChaCha8 seeded from `mix(seed ^ ORDER, e)` (the DTU recipe
//!   reshuffles every epoch); the incomplete last batch is dropped;
//! * view shuffle: the loaders' `shuffle_seed = mix(seed ^ VIEWS, e)`;
//! * crop: slot `k` of epoch `e` draws its window offset from ChaCha8
//!   seeded from `mix(mix(seed ^ CROP, e), k)`, uniformly over the offsets
//!   that are multiples of 4.

use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Instant;

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::config::{Layout, TrainConfig};
use crate::data::views::mix;
use crate::data::{
    BlendedConfig, BlendedDataset, DtuTrainConfig, DtuTrainDataset, MvsDataset, Sample,
};
use crate::error::{MvsError, Result};
use crate::model::{Inputs, Targets};
use crate::synth::SynthCorpus;

const ORDER: u64 = 0x6f72_6465_7200_0001;
const VIEWS: u64 = 0x7669_6577_7300_0002;
const CROP: u64 = 0x6372_6f70_0000_0003;
const VAL: u64 = 0x7661_6c00_0000_0004;

/// A dataset the loader thread can share.
pub type SharedDataset = Arc<dyn MvsDataset + Send + Sync>;

/// Opens the training (`training = true`) or validation dataset of `config`
/// and checks that every file it will read exists.
pub fn open_dataset(config: &TrainConfig, training: bool) -> Result<SharedDataset> {
    let list = if training {
        &config.train_list
    } else {
        &config.val_list
    };
    let n_views = config.model.train_views;
    match config.layout {
        Layout::Dtu => {
            let mut c = DtuTrainConfig::new(&config.data, list.clone());
            c.n_views = n_views;
            c.num_depth = config.num_depth;
            c.interval_scale = config.interval_scale;
            c.lights = config.lights.clone();
            c.shuffle_views = config.shuffle_views;
            let d = DtuTrainDataset::open(c)?;
            d.check_files()?;
            Ok(Arc::new(d))
        }
        Layout::Blended => {
            let mut c = BlendedConfig::new(&config.data, list.clone());
            c.n_views = n_views;
            c.num_depth = config.num_depth;
            c.interval_scale = config.interval_scale;
            c.shuffle_views = config.shuffle_views;
            c.augment = training && config.augment;
            let d = BlendedDataset::open(c)?;
            d.check_files()?;
            Ok(Arc::new(d))
        }
        Layout::Synth => {
            let c = config.synth.corpus_config(
                training,
                n_views,
                config.num_depth,
                &config.lights,
                config.shuffle_views,
                config.render_cache_mib,
            );
            Ok(Arc::new(SynthCorpus::new(c)?))
        }
    }
}

/// `true` if the run validates (a validation list, or held-out synthetic scenes).
pub fn has_validation(config: &TrainConfig) -> bool {
    match config.layout {
        Layout::Synth => config.synth.val_scenes > 0,
        _ => !config.val_list.is_empty(),
    }
}

/// The sample order of epoch `epoch`: a permutation of `0 … n−1`.
pub fn epoch_order(seed: u64, epoch: u64, n: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..n).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(mix(seed ^ ORDER, epoch));
    order.shuffle(&mut rng);
    order
}

/// The loaders' view-shuffle seed in epoch `epoch`.
pub fn view_seed(seed: u64, epoch: u64) -> u64 {
    mix(seed ^ VIEWS, epoch)
}

/// The view-shuffle seed of validation: fixed, so every validation pass
/// sees the same samples with the same views and the curves compare.
pub fn val_view_seed(seed: u64) -> u64 {
    mix(seed ^ VAL, 0)
}

/// Cuts the `crop` window out of `sample`: at a random offset (multiple of
/// 4) drawn from `rng_seed`, or centred (rounded down to a multiple of 4)
/// when `rng_seed` is `None`. `None` crop returns the sample as is.
pub fn crop_sample(
    sample: Sample,
    crop: Option<(usize, usize)>,
    rng_seed: Option<u64>,
) -> Result<Sample> {
    let Some((ch, cw)) = crop else {
        return Ok(sample);
    };
    let (h, w) = sample.size();
    if ch > h || cw > w {
        return Err(MvsError::invalid(
            "crop",
            format!(
                "a {ch}x{cw} crop does not fit the {h}x{w} images of {} view {}",
                sample.scene,
                sample.view_ids.first().copied().unwrap_or(0)
            ),
        ));
    }
    let (ny, nx) = ((h - ch) / 4, (w - cw) / 4);
    let (top, left) = match rng_seed {
        Some(seed) => {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            (4 * rng.gen_range(0..=ny), 4 * rng.gen_range(0..=nx))
        }
        None => (4 * (ny / 2), 4 * (nx / 2)),
    };
    sample.crop(top, left, ch, cw)
}

/// One training sample: dataset index `order[k]` of epoch `epoch`, cropped.
pub fn training_sample(
    dataset: &dyn MvsDataset,
    config: &TrainConfig,
    epoch: u64,
    order: &[usize],
    slot: usize,
) -> Result<Sample> {
    let sample = dataset.get(order[slot], view_seed(config.seed, epoch))?;
    let crop_seed = mix(mix(config.seed ^ CROP, epoch), slot as u64);
    crop_sample(sample, config.crop, Some(crop_seed))
}

/// A batch ready for the step.
pub struct Batch {
    pub epoch: u64,
    /// 0-based batch index within the epoch.
    pub batch: u64,
    pub inputs: Inputs,
    pub targets: Targets,
    /// Seconds the loader thread spent reading and assembling it.
    pub load_seconds: f64,
}

/// Batches of `B` samples from `(epoch, batch)` on, assembled on a thread
/// of their own up to `ahead` batches before the step asks for them. The
/// sequence is fixed by the seed, so the thread cannot change the results.
pub struct Loader {
    rx: Option<Receiver<Result<Batch>>>,
    handle: Option<JoinHandle<()>>,
}

impl Loader {
    /// Starts the thread at `(epoch, batch)`; it stops after `count` batches.
    pub fn start(
        dataset: SharedDataset,
        config: &TrainConfig,
        batches_per_epoch: u64,
        start: (u64, u64),
        count: u64,
        ahead: usize,
    ) -> Result<Loader> {
        let (tx, rx) = sync_channel(ahead.max(1));
        let config = config.clone();
        let handle = std::thread::Builder::new()
            .name("lamvs-loader".into())
            .spawn(move || {
                let (mut epoch, mut batch) = start;
                let b = config.batch_size;
                let mut order = epoch_order(config.seed, epoch, dataset.len());
                for _ in 0..count {
                    if batch == batches_per_epoch {
                        epoch += 1;
                        batch = 0;
                        order = epoch_order(config.seed, epoch, dataset.len());
                    }
                    let t0 = Instant::now();
                    let result = (|| {
                        let samples = (0..b)
                            .map(|i| {
                                let slot = batch as usize * b + i;
                                training_sample(dataset.as_ref(), &config, epoch, &order, slot)
                            })
                            .collect::<Result<Vec<_>>>()?;
                        Ok(Batch {
                            epoch,
                            batch,
                            inputs: Inputs::from_samples(&samples)?,
                            targets: Targets::from_samples(&samples)?,
                            load_seconds: t0.elapsed().as_secs_f64(),
                        })
                    })();
                    let failed = result.is_err();
                    if tx.send(result).is_err() || failed {
                        return;
                    }
                    batch += 1;
                }
            })
            .map_err(|e| {
                MvsError::io(std::path::Path::new("."), "starting the loader thread", e)
            })?;
        Ok(Loader {
            rx: Some(rx),
            handle: Some(handle),
        })
    }

    /// The next batch (`None` after the last).
    pub fn recv(&mut self) -> Option<Result<Batch>> {
        self.rx.as_ref()?.recv().ok()
    }
}

impl Drop for Loader {
    fn drop(&mut self) {
        // Closing the channel makes the thread's next send fail; it exits.
        self.rx.take();
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// The fixed validation set: at most `max` sample indices (0 = all) evenly
/// spread over the dataset. Each is loaded with the view shuffle of
/// [`val_view_seed`] and centre-cropped ([`validation_sample`]).
pub fn validation_indices(n: usize, max: usize) -> Vec<usize> {
    let take = if max == 0 { n } else { max.min(n) };
    (0..take).map(|i| i * n / take).collect()
}

/// Validation sample `index`.
pub fn validation_sample(
    dataset: &dyn MvsDataset,
    config: &TrainConfig,
    index: usize,
) -> Result<Sample> {
    let s = dataset.get(index, val_view_seed(config.seed))?;
    crop_sample(s, config.crop, None)
}
