//! The LAMVSNet network (SPEC §1–6): CasMVSNet with late, view-preserved cost
//! aggregation, a classification loss and winner-take-all depth.
//!
//! Entry points: [`LamvsNet::from_safetensors`] / [`LamvsNet::new`],
//! [`LamvsNet::forward`] with [`Inputs`] and a [`Mode`], [`lamvs_loss`] with
//! [`Targets`], [`Outputs::grads`], [`depth_metrics`].
//!
//! | paper step | file |
//! |---|---|
//! | per-stage cameras, `T = M_src · M_ref⁻¹` (§4.1–4.2) | `camera.rs` |
//! | homography grid + bilinear sampling (§4.3–4.5) | `warp.rs` |
//! | FeatureNet / FPN (§3.2) | `feature.rs` |
//! | pairwise cost, per-view conv, variance baseline (§1.3, §5.1–5.2) | `cost.rs` |
//! | CostRegNet 3-D U-Net (§3.4) | `regnet.rs` |
//! | hypotheses, view adaptation, WTA head (§5.4–5.6) | `cascade.rs` |
//! | the cascade (§1.4) | `lamvsnet.rs` |
//! | loss (§6.1), metrics (§6.2) | `loss.rs`, `metrics.rs` |
//! | wall time per part (`lamvs bench --parts`) | `parts.rs` |
//! | settings, weight files | `config.rs`, `weights.rs` |

pub mod camera;
pub mod cascade;
pub mod config;
pub mod cost;
pub mod feature;
pub mod lamvsnet;
pub mod loss;
pub mod metrics;
pub mod parts;
pub mod regnet;
pub mod warp;
pub mod weights;

pub use config::{Aggregation, LamvsConfig, FEATURE_CHANNELS, STAGE_SCALE};
pub use lamvsnet::{Inputs, Intermediates, LamvsNet, Outputs, StageOutput};
pub use layers::modules::Mode;
pub use loss::{
    classification_loss, lamvs_loss, one_hot_target, stage_losses, weighted_loss, Targets,
    NEAR_ZERO,
};
pub use metrics::{coverage, depth_metrics, depth_metrics_in_units, DepthMetrics};
