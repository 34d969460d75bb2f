//! Dataset loaders producing network-ready [`Sample`]s.
//!
//! * [`dtu::DtuTrainDataset`]: the DTU training layout (SPEC §7.1, §7.2, §10.6).
//! * [`test_layout::TestDataset`]: the generic MVSNet test layout (DTU test,
//!   Tanks and Temples, Middlebury; SPEC §8).
//! * [`blended::BlendedDataset`]: BlendedMVS low-res (SPEC §7.3, §10.6).
//! * [`lists`]: split lists (one scan / scene name per line).

pub mod augment;
pub mod batch;
pub mod blended;
pub mod dtu;
pub mod lists;
pub mod resize;
pub mod sample;
pub mod test_layout;
pub mod views;

pub use blended::{BlendedConfig, BlendedDataset};
pub use dtu::{DtuTrainConfig, DtuTrainDataset};
pub use sample::{GroundTruth, Sample};
pub use test_layout::{TestConfig, TestDataset};

use crate::error::Result;

/// A finite, indexable set of samples.
pub trait MvsDataset {
    /// Number of samples.
    fn len(&self) -> usize;

    /// `true` if there are no samples.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Loads sample `index` (`0 ≤ index < len()`). `shuffle_seed` drives
    /// the per-sample view shuffle of the training loaders (SPEC §5.3): the
    /// permutation is a pure function of `(shuffle_seed, index)`, so pass a
    /// fresh seed per epoch (e.g. `base_seed + epoch`) for a fresh shuffle.
    /// Loaders without shuffling ignore it.
    fn get(&self, index: usize, shuffle_seed: u64) -> Result<Sample>;
}
