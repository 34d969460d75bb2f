//! [`LamvsConfig`]: every setting of the network, with unit, default and check.

use crate::error::{MvsError, Result};

/// How the per-view information is merged into the cost volume (SPEC §1.3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Aggregation {
    /// LAMVSNet: per-source pairwise cost `F_0 ⊙ F_i`, reduced to one channel
    /// by `cost_aggregation.prob.{s}`, the `N_t − 1` channels stacked
    /// ("view-preserved"); the U-Net's `conv0` takes `N_t − 1` channels.
    Late,
    /// CasMVSNet-style early aggregation (ablation baseline): the per-channel
    /// variance over all `N` views; `conv0` takes `C_s` channels, no
    /// per-view convolutions, any number of views.
    Variance,
}

/// Network settings. Defaults are the DTU model (SPEC §1.2).
#[derive(Debug, Clone, PartialEq)]
pub struct LamvsConfig {
    /// `N_t`: number of views (reference included) the model is built and
    /// trained for; fixes `conv0`'s input channels (`N_t − 1`) under
    /// [`Aggregation::Late`]. Count, ≥ 2. Default 5 (DTU; 9 for BlendedMVS).
    pub train_views: usize,
    /// `D_s`: depth hypotheses per stage, coarse → fine. Counts, each ≥ 8 and
    /// divisible by 8 (three stride-2 levels of the 3-D U-Net). Default
    /// `[48, 32, 8]` (`[96, 64, 16]` for Tanks and Temples).
    pub ndepths: [usize; 3],
    /// `r_s`: hypothesis spacing of stage `s ≥ 2` in units of the base
    /// interval `Δ = (dv_last − dv_first)/L` (unitless, > 0). Stage 1's ratio
    /// is carried but, as in the reference, unused (§5.6). Default `[4, 1, 0.5]`.
    pub interval_ratios: [f32; 3],
    /// Cost aggregation. Default [`Aggregation::Late`].
    pub aggregation: Aggregation,
    /// Stage weights of the total loss (unitless, finite, ≥ 0). Default `[0.5, 1, 2]`.
    pub stage_loss_weights: [f32; 3],
}

impl Default for LamvsConfig {
    fn default() -> Self {
        LamvsConfig {
            train_views: 5,
            ndepths: [48, 32, 8],
            interval_ratios: [4.0, 1.0, 0.5],
            aggregation: Aggregation::Late,
            stage_loss_weights: [0.5, 1.0, 2.0],
        }
    }
}

impl LamvsConfig {
    /// The DTU model with `N_t = train_views`.
    pub fn with_train_views(train_views: usize) -> Self {
        LamvsConfig {
            train_views,
            ..Self::default()
        }
    }

    /// The network of the BlendedMVS recipe and the Tanks and Temples test
    /// preset (SPEC §7.3, §8.3): `N_t = 9`, `D = (96, 64, 16)`, ratios
    /// `(2, 0.5, 0.25)`; the DTU network is [`LamvsConfig::default`].
    pub fn blended() -> Self {
        LamvsConfig {
            train_views: 9,
            ndepths: [96, 64, 16],
            interval_ratios: [2.0, 0.5, 0.25],
            ..Self::default()
        }
    }

    /// The variance-aggregation baseline (otherwise the defaults).
    pub fn variance_baseline() -> Self {
        LamvsConfig {
            aggregation: Aggregation::Variance,
            ..Self::default()
        }
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<()> {
        if !(2..=crate::check::MAX_TRAIN_VIEWS).contains(&self.train_views) {
            return Err(MvsError::invalid(
                "train_views",
                format!(
                    "N_t must be 2..={} (one reference, at least one source), got {}",
                    crate::check::MAX_TRAIN_VIEWS,
                    self.train_views
                ),
            ));
        }
        for (s, &d) in self.ndepths.iter().enumerate() {
            if d < 8 || d % 8 != 0 || d > crate::check::MAX_DEPTH_HYPOTHESES {
                return Err(MvsError::invalid(
                    "ndepths",
                    format!(
                        "stage {} has {d} hypotheses; each must be a multiple of 8 in 8..={}",
                        s + 1,
                        crate::check::MAX_DEPTH_HYPOTHESES
                    ),
                ));
            }
        }
        for (s, &r) in self.interval_ratios.iter().enumerate() {
            if !(r.is_finite() && r > 0.0) {
                return Err(MvsError::invalid(
                    "interval_ratios",
                    format!("stage {} ratio {r} must be finite and > 0", s + 1),
                ));
            }
        }
        for (s, &w) in self.stage_loss_weights.iter().enumerate() {
            if !(w.is_finite() && w >= 0.0) {
                return Err(MvsError::invalid(
                    "stage_loss_weights",
                    format!("stage {} weight {w} must be finite and >= 0", s + 1),
                ));
            }
        }
        Ok(())
    }

    /// Input channels of each stage's CostRegNet `conv0`.
    pub fn regularizer_in_channels(&self) -> [usize; 3] {
        match self.aggregation {
            Aggregation::Late => [self.train_views - 1; 3],
            Aggregation::Variance => FEATURE_CHANNELS,
        }
    }
}

/// `C_s`: FeatureNet output channels per stage (base 8: 32, 16, 8).
pub const FEATURE_CHANNELS: [usize; 3] = [32, 16, 8];

/// Resolution divisor per stage: stage `s` works at `H / 4, H / 2, H`.
pub const STAGE_SCALE: [usize; 3] = [4, 2, 1];
