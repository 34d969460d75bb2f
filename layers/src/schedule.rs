//! The learning-rate schedule of SPEC §7.1 / §7.3: a linear warm-up from
//! `lr/3` over the first 0.2 epochs, then a step decay ×0.5 at milestone
//! epochs (or the implementation's unused cosine alternative, §7.1).
//!
//! At the fractional epoch `t = e + b/L_e` (epoch `e`, 0-based batch `b`,
//! `L_e` batches per epoch):
//!
//! ```text
//! f(t) = s·(1 − t/T_w) + t/T_w              if t < T_w   (s = 1/3, T_w = 0.2)
//! f(t) = γ^|{m ∈ milestones : m ≤ t}|       otherwise   (Decay::Steps, γ = 0.5)
//! f(t) = f_min + ½(1 − f_min)(1 + cos(π·min(1, (t − T_w)/(T − T_w))))
//!                                           otherwise   (Decay::Cosine, f_min = 0.5³)
//! lr(t) = base_lr · f(t)
//! ```
//!
//! The time unit need not be an epoch: with `L_e` = the run's total step
//! count the same formulas take `t` as the fraction of the run.
//!
//! The factor is re-evaluated after every optimiser step, and the value set
//! after step `(e, b)` is used by the next step; the very first step uses
//! `f(0)`. So global step `k = e·L_e + b` runs at `lr((k − 1)/L_e)` for
//! `k ≥ 1` and at `lr(0)` for `k = 0` ([`LrSchedule::lr_for_step`]).
//!
//! PyTorch equivalent: a `torch.optim.lr_scheduler.LambdaLR` with lambda `f`
//! stepped after every batch with the fractional epoch.

use crate::error::{LayersError, Result};

/// What follows the warm-up.
#[derive(Debug, Clone, PartialEq)]
pub enum Decay {
    /// ×`gamma` at each milestone (epochs; a milestone `m` applies from `t = m` on).
    Steps { milestones: Vec<f64>, gamma: f64 },
    /// Cosine from 1 down to `min_factor` at `t = end` (epochs), constant after.
    Cosine { end: f64, min_factor: f64 },
}

/// Warm-up then decay, every field in epochs or as a factor.
#[derive(Debug, Clone, PartialEq)]
pub struct LrSchedule {
    /// Learning rate after warm-up and before the first milestone.
    pub base_lr: f64,
    /// Length of the linear warm-up, in (fractional) epochs; 0 disables it.
    pub warmup_epochs: f64,
    /// Factor at `t = 0` (the warm-up starts at `base_lr · warmup_start`).
    pub warmup_start: f64,
    /// The decay after the warm-up.
    pub decay: Decay,
}

impl LrSchedule {
    /// SPEC §7.1 (DTU): 1e-3, warm-up 0.2 epochs from 1/3, ×0.5 at 10, 12, 14.
    pub fn dtu() -> Self {
        LrSchedule {
            base_lr: 1e-3,
            warmup_epochs: 0.2,
            warmup_start: 1.0 / 3.0,
            decay: Decay::Steps {
                milestones: vec![10.0, 12.0, 14.0],
                gamma: 0.5,
            },
        }
    }

    /// SPEC §7.3 (BlendedMVS fine-tuning): 1e-4, same warm-up, ×0.5 at 6 and 8.
    pub fn blended_mvs() -> Self {
        LrSchedule {
            base_lr: 1e-4,
            decay: Decay::Steps {
                milestones: vec![6.0, 8.0],
                gamma: 0.5,
            },
            ..Self::dtu()
        }
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<()> {
        let bad = |message: String| {
            Err(LayersError::InvalidArgument {
                op: "LrSchedule::validate",
                message,
            })
        };
        if !(self.base_lr.is_finite() && self.base_lr >= 0.0) {
            return bad(format!(
                "base_lr = {} must be finite and >= 0",
                self.base_lr
            ));
        }
        if !(self.warmup_epochs.is_finite() && self.warmup_epochs >= 0.0) {
            return bad(format!(
                "warmup_epochs = {} must be finite and >= 0",
                self.warmup_epochs
            ));
        }
        if !(self.warmup_start.is_finite() && self.warmup_start >= 0.0) {
            return bad(format!(
                "warmup_start = {} must be finite and >= 0",
                self.warmup_start
            ));
        }
        match &self.decay {
            Decay::Steps { milestones, gamma } => {
                if !(gamma.is_finite() && *gamma > 0.0) {
                    return bad(format!("gamma = {gamma} must be finite and > 0"));
                }
                if let Some(m) = milestones.iter().find(|m| !m.is_finite()) {
                    return bad(format!("milestone {m} must be finite"));
                }
            }
            Decay::Cosine { end, min_factor } => {
                if !(end.is_finite() && *end > self.warmup_epochs) {
                    return bad(format!(
                        "cosine end = {end} must be finite and after the warm-up ({})",
                        self.warmup_epochs
                    ));
                }
                if !(min_factor.is_finite() && *min_factor >= 0.0) {
                    return bad(format!(
                        "cosine min_factor = {min_factor} must be finite and >= 0"
                    ));
                }
            }
        }
        Ok(())
    }

    /// The factor `f(t)` at fractional epoch `t`.
    pub fn factor(&self, t: f64) -> f64 {
        if t < self.warmup_epochs {
            let alpha = t / self.warmup_epochs;
            self.warmup_start * (1.0 - alpha) + alpha
        } else {
            match &self.decay {
                Decay::Steps { milestones, gamma } => {
                    let passed = milestones.iter().filter(|&&m| m <= t).count();
                    gamma.powi(passed as i32)
                }
                Decay::Cosine { end, min_factor } => {
                    let progress = ((t - self.warmup_epochs) / (end - self.warmup_epochs)).min(1.0);
                    min_factor
                        + 0.5 * (1.0 - min_factor) * (1.0 + (std::f64::consts::PI * progress).cos())
                }
            }
        }
    }

    /// The learning rate at fractional epoch `t`: `base_lr · f(t)`.
    pub fn lr_at(&self, t: f64) -> f64 {
        self.base_lr * self.factor(t)
    }

    /// The learning rate used by global optimiser step `step` (0-based,
    /// `step = epoch · batches_per_epoch + batch`): the value set after the
    /// previous step, `lr((step − 1)/L_e)`, and `lr(0)` for the first.
    pub fn lr_for_step(&self, step: u64, batches_per_epoch: u64) -> Result<f64> {
        if batches_per_epoch == 0 {
            return Err(LayersError::InvalidArgument {
                op: "LrSchedule::lr_for_step",
                message: "batches_per_epoch must be at least 1".into(),
            });
        }
        let previous = step.saturating_sub(1);
        Ok(self.lr_at(previous as f64 / batches_per_epoch as f64))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-15 * b.abs().max(1e-30)
    }

    #[test]
    fn dtu_factors_at_the_corners() {
        let s = LrSchedule::dtu();
        s.validate().unwrap();
        let cases = [
            (0.0, 1.0 / 3.0),
            (0.05, 0.5),       // 1/3·0.75 + 0.25
            (0.1, 2.0 / 3.0),  // 1/3·0.5 + 0.5
            (0.15, 5.0 / 6.0), // 1/3·0.25 + 0.75
            (0.2, 1.0),
            (9.999, 1.0),
            (10.0, 0.5),
            (11.5, 0.5),
            (12.0, 0.25),
            (14.0, 0.125),
            (15.99, 0.125),
        ];
        for (t, f) in cases {
            assert!(close(s.factor(t), f), "f({t}) = {} != {f}", s.factor(t));
            assert!(close(s.lr_at(t), 1e-3 * f));
        }
    }

    #[test]
    fn steps_use_the_value_set_after_the_previous_step() {
        // SPEC §7.1: L_e = 1693; steps 0 and 1 both run at f(0).
        let s = LrSchedule::dtu();
        let l = 1693;
        assert!(close(s.lr_for_step(0, l).unwrap(), 1e-3 / 3.0));
        assert!(close(s.lr_for_step(1, l).unwrap(), 1e-3 / 3.0));
        // Step 2 runs at t = 1/1693: 1/3 + (2/3)·(1/1693)/0.2.
        let t = 1.0 / 1693.0;
        let expected = 1e-3 * (1.0 / 3.0 * (1.0 - t / 0.2) + t / 0.2);
        assert!(close(s.lr_for_step(2, l).unwrap(), expected));
        // Step 339 runs at t = 338/1693 < 0.2, step 340 at 339/1693 >= 0.2.
        assert!(s.lr_for_step(339, l).unwrap() < 1e-3);
        assert!(close(s.lr_for_step(340, l).unwrap(), 1e-3));
        // The first step of epoch 10 still runs at 1e-3; the next one halves.
        assert!(close(s.lr_for_step(10 * 1693, l).unwrap(), 1e-3));
        assert!(close(s.lr_for_step(10 * 1693 + 1, l).unwrap(), 5e-4));
        assert!(close(s.lr_for_step(14 * 1693 + 1, l).unwrap(), 1.25e-4));
        assert!(s.lr_for_step(0, 0).is_err());
    }

    #[test]
    fn blended_mvs_milestones() {
        let s = LrSchedule::blended_mvs();
        assert!(close(s.lr_at(0.0), 1e-4 / 3.0));
        assert!(close(s.lr_at(5.9), 1e-4));
        assert!(close(s.lr_at(6.0), 5e-5));
        assert!(close(s.lr_at(8.0), 2.5e-5));
        let bad = LrSchedule {
            decay: Decay::Steps {
                milestones: vec![],
                gamma: 0.0,
            },
            ..LrSchedule::dtu()
        };
        assert!(bad.validate().unwrap_err().to_string().contains("gamma"));
    }

    #[test]
    fn cosine_runs_from_one_to_the_floor() {
        let s = LrSchedule {
            decay: Decay::Cosine {
                end: 16.0,
                min_factor: 0.125,
            },
            ..LrSchedule::dtu()
        };
        s.validate().unwrap();
        assert!(close(s.factor(0.0), 1.0 / 3.0));
        assert!(close(s.factor(0.2), 1.0));
        assert!(close(s.factor(8.1), 0.5625)); // halfway: (1 + 0.125) / 2
        assert!(close(s.factor(16.0), 0.125));
        assert!(close(s.factor(20.0), 0.125));
        let bad = LrSchedule {
            decay: Decay::Cosine {
                end: 0.1,
                min_factor: 0.1,
            },
            ..LrSchedule::dtu()
        };
        assert!(bad
            .validate()
            .unwrap_err()
            .to_string()
            .contains("cosine end"));
    }
}
