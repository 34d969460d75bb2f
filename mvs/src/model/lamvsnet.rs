//! [`LamvsNet`]: the whole network — FeatureNet, per-stage cost construction,
//! CostRegNet and depth head, in the three-stage cascade (SPEC §1.4).

use std::path::Path;

use autograd::{NoGradGuard, Var};
use layers::modules::{Mode, ParamVars};
use layers::{Grads, Init, Params};
use tensor::ops::layout::{concat, narrow};
use tensor::{Element, Tensor};

use super::camera::{relative_projections, RelativeProjection};
use super::cascade::{
    base_interval, fit_views, initial_hypotheses, refined_hypotheses, select_most_confident,
    winner_take_all,
};
use super::config::{Aggregation, LamvsConfig, STAGE_SCALE};
use super::cost::{pairwise_cost, variance_cost, CostAggregation, CostPath};
use super::feature::FeatureNet;
use super::parts::{self, Part};
use super::regnet::CostRegNet;
use super::weights;
use crate::error::{MvsError, Result};

/// Network inputs for a batch of `B` samples with `N` views each (SPEC §1.1).
#[derive(Debug, Clone, PartialEq)]
pub struct Inputs<T: Element = f32> {
    /// `[B, N, 3, H, W]`, RGB in `[0, 1]`, view 0 = reference; `H`, `W` multiples of 32.
    pub images: Tensor<T>,
    /// Per stage (coarse → fine) `[B, N, 2, 4, 4]`: extrinsic, stage intrinsic (SPEC §4.1).
    pub proj: [Tensor<T>; 3],
    /// `[B, L]` hypothesis list; only its endpoints (and `L`) are used.
    pub depth_values: Tensor<T>,
}

impl<T: Element> Inputs<T> {
    /// The same inputs in another precision.
    pub fn cast<U: Element>(&self) -> Inputs<U> {
        Inputs {
            images: self.images.cast(),
            proj: [
                self.proj[0].cast(),
                self.proj[1].cast(),
                self.proj[2].cast(),
            ],
            depth_values: self.depth_values.cast(),
        }
    }

    /// `(B, N, H, W)` after checking every shape.
    pub fn dims(&self) -> Result<(usize, usize, usize, usize)> {
        let &[b, n, 3, h, w] = self.images.shape() else {
            return Err(MvsError::invalid(
                "images",
                format!("expected [B, N, 3, H, W], got {:?}", self.images.shape()),
            ));
        };
        if b == 0 || n < 2 {
            return Err(MvsError::invalid(
                "images",
                format!("need B >= 1 and N >= 2 views, got B = {b}, N = {n}"),
            ));
        }
        if h == 0 || w == 0 || h % 32 != 0 || w % 32 != 0 {
            return Err(MvsError::invalid(
                "images",
                format!("H and W must be positive multiples of 32, got {h}×{w}"),
            ));
        }
        for p in &self.proj {
            if p.shape() != [b, n, 2, 4, 4] {
                return Err(MvsError::invalid(
                    "proj",
                    format!(
                        "expected [{b}, {n}, 2, 4, 4] per stage, got {:?}",
                        p.shape()
                    ),
                ));
            }
        }
        if self.depth_values.shape().len() != 2 || self.depth_values.shape()[0] != b {
            return Err(MvsError::invalid(
                "depth_values",
                format!("expected [{b}, L], got {:?}", self.depth_values.shape()),
            ));
        }
        Ok((b, n, h, w))
    }

    /// The inputs restricted to `views` (indices into N, in that order; the
    /// first becomes the reference).
    pub fn select_views(&self, views: &[usize]) -> Result<Self> {
        let (_, n, _, _) = self.dims()?;
        if views.is_empty() || views.iter().any(|&v| v >= n) {
            return Err(MvsError::invalid(
                "views",
                format!("view indices {views:?} out of 0..{n}"),
            ));
        }
        let pick = |t: &Tensor<T>| -> Result<Tensor<T>> {
            let parts: Vec<Tensor<T>> = views
                .iter()
                .map(|&v| narrow(t, 1, v, 1))
                .collect::<tensor::Result<_>>()?;
            Ok(concat(&parts.iter().collect::<Vec<_>>(), 1)?)
        };
        Ok(Inputs {
            images: pick(&self.images)?,
            proj: [
                pick(&self.proj[0])?,
                pick(&self.proj[1])?,
                pick(&self.proj[2])?,
            ],
            depth_values: self.depth_values.clone(),
        })
    }

    /// View `v`'s images `[B, 3, H, W]`.
    fn view_images(&self, v: usize) -> Result<Tensor<T>> {
        let &[b, _, c, h, w] = self.images.shape() else {
            return Err(MvsError::invalid("images", "expected [B, N, 3, H, W]"));
        };
        Ok(narrow(&self.images, 1, v, 1)?.reshape(&[b, c, h, w])?)
    }
}

/// One stage's results (reference names: `depth`, `photometric_confidence`,
/// `prob_volume`, `depth_values`, `interval`).
#[derive(Debug, Clone)]
pub struct StageOutput<T: Element = f32> {
    /// `[B, h, w]` winner-take-all depth (dataset units).
    pub depth: Tensor<T>,
    /// `[B, h, w]` probability of the winning hypothesis.
    pub confidence: Tensor<T>,
    /// `[Q·B, D, h, w]` softmax over hypotheses (recorded in train mode, for
    /// the loss). `Q = 1` unless more views than `N_t` were given; then the
    /// `Q` passes are stacked pass-major (reference: `(Q, D, h, w)` for `B = 1`).
    pub prob_volume: Var<T>,
    /// `[B, D, h, w]` per-pixel hypothesis depths.
    pub hypotheses: Tensor<T>,
    /// Bin width of the classification target (dataset units).
    pub interval: T,
    /// `Q`, the number of regulariser passes.
    pub passes: usize,
}

/// Debug intermediates per stage (reference `collect`): features of every
/// view `[N·B, C, h, w]` (view-major), the regulariser input `[Q·B, C_in, D, h, w]`
/// and its output logits `[Q·B, 1, D, h, w]`.
#[derive(Debug, Clone, Default)]
pub struct Intermediates<T: Element = f32> {
    pub features: Vec<Tensor<T>>,
    pub cost: Vec<Tensor<T>>,
    pub logits: Vec<Tensor<T>>,
    /// Per stage, every source's own pairwise cost `[(N−1)·B, 1, D, h, w]`
    /// (source-major, before the §5.4 view adaptation), larger = better match:
    /// late aggregation keeps `c_i = g_s(F_0 ⊙ warp(F_i))` (the regulariser's
    /// input channels); the variance baseline has no per-source cost, so it is
    /// defined as `−Σ_c V_var(F_0, F_i)` — [`variance_cost`] of the pair
    /// (reference, source `i`) alone, `((F_0 − F_i)/2)²` per channel, summed
    /// over channels and negated (the analysis in `crate::analyze`).
    pub pairwise: Vec<Tensor<T>>,
}

/// The network's results: three stages, coarse → fine.
#[derive(Debug)]
pub struct Outputs<T: Element = f32> {
    pub stages: Vec<StageOutput<T>>,
    /// Filled by [`LamvsNet::forward_with_intermediates`].
    pub intermediates: Option<Intermediates<T>>,
    vars: ParamVars<T>,
}

impl<T: Element> Outputs<T> {
    /// The final (finest) stage, the network's depth map.
    pub fn last(&self) -> &StageOutput<T> {
        &self.stages[self.stages.len() - 1]
    }

    /// After `loss.backward()` on a train-mode pass: the gradient of every
    /// parameter, by its [`layers::ParamId`] (PyTorch `p.grad`).
    pub fn grads(&self) -> Grads<T> {
        self.vars.grads()
    }

    /// [`Outputs::grads`] moved out of the graph's leaves instead of copied
    /// (a second call returns nothing).
    pub fn take_grads(&self) -> Grads<T> {
        self.vars.take_grads()
    }
}

/// LAMVSNet (or its variance-aggregation baseline) with its parameters.
#[derive(Debug, Clone)]
pub struct LamvsNet<T: Element = f32> {
    config: LamvsConfig,
    params: Params<T>,
    feature: FeatureNet,
    cost_aggregation: Option<CostAggregation>,
    cost_path: CostPath,
    cost_regularization: [CostRegNet; 3],
}

impl<T: Element> LamvsNet<T> {
    /// A network with PyTorch's default initialisation (SPEC §3.6), drawn from `seed`.
    pub fn new(config: LamvsConfig, seed: u64) -> Result<Self> {
        config.validate()?;
        // Registration order = state_dict order = the order of the init draws.
        let mut params = Params::new();
        let mut init = Init::new(seed);
        let feature = FeatureNet::new(&mut params, &mut init)?;
        let cost_aggregation = match config.aggregation {
            Aggregation::Late => Some(CostAggregation::new(&mut params, &mut init)?),
            Aggregation::Variance => None,
        };
        let reg_in = config.regularizer_in_channels();
        let mut regularizer = |s: usize| CostRegNet::new(&mut params, &mut init, s, reg_in[s]);
        let cost_regularization = [regularizer(0)?, regularizer(1)?, regularizer(2)?];
        Ok(LamvsNet {
            config,
            params,
            feature,
            cost_aggregation,
            cost_path: CostPath::Fused,
            cost_regularization,
        })
    }

    /// A network whose weights are strictly loaded from a safetensors file
    /// with the official state_dict names (missing, unexpected or mis-shaped
    /// tensors are errors that list them).
    pub fn from_safetensors(path: impl AsRef<Path>, config: LamvsConfig) -> Result<Self> {
        let mut net = Self::new(config, 0)?;
        weights::load_weights(&mut net.params, path)?;
        Ok(net)
    }

    /// Writes every parameter and buffer under its official name.
    pub fn save_safetensors(&self, path: impl AsRef<Path>) -> Result<()> {
        weights::save_weights(&self.params, path)
    }

    pub fn config(&self) -> &LamvsConfig {
        &self.config
    }

    /// Parameters and buffers, state_dict names and order.
    pub fn params(&self) -> &Params<T> {
        &self.params
    }

    /// Mutable parameters (optimiser steps, strict loads).
    pub fn params_mut(&mut self) -> &mut Params<T> {
        &mut self.params
    }

    /// The feature extractor (its parameter ids index [`Self::params`]).
    pub fn feature(&self) -> &FeatureNet {
        &self.feature
    }

    /// The late-aggregation convolutions `g_s`; `None` for the variance baseline.
    pub fn cost_aggregation(&self) -> Option<&CostAggregation> {
        self.cost_aggregation.as_ref()
    }

    /// Stage `s`'s (0-based) cost regulariser.
    pub fn cost_regularization(&self, s: usize) -> &CostRegNet {
        &self.cost_regularization[s]
    }

    /// How the late-aggregation pairwise costs are built: the fused kernel
    /// (the default) or the composed naive twin (the oracle in tests and
    /// benchmarks). Ignored by the variance baseline.
    pub fn set_cost_path(&mut self, path: CostPath) {
        self.cost_path = path;
    }

    /// Trainable scalars (926,312 for the DTU model).
    pub fn num_parameters(&self) -> usize {
        self.params.num_trainable()
    }

    /// The forward pass.
    /// * [`Mode::Eval`]: no graph is recorded (inference), BN uses running
    ///   statistics, each source's pairwise cost is reduced to one channel
    ///   before the next source is warped.
    /// * [`Mode::Train`]: trainable parameters are leaves and the graph is
    ///   recorded (call `backward` on [`lamvs_loss`](super::lamvs_loss), then
    ///   [`Outputs::grads`]); BN uses batch statistics and its running
    ///   statistics in `self.params()` are updated (once per call, i.e. `N`
    ///   times for FeatureNet).
    pub fn forward(&mut self, inputs: &Inputs<T>, mode: Mode) -> Result<Outputs<T>> {
        self.run(inputs, mode, false)
    }

    /// [`forward`](Self::forward) that also keeps the debug intermediates.
    pub fn forward_with_intermediates(
        &mut self,
        inputs: &Inputs<T>,
        mode: Mode,
    ) -> Result<Outputs<T>> {
        self.run(inputs, mode, true)
    }

    fn run(&mut self, inputs: &Inputs<T>, mode: Mode, collect: bool) -> Result<Outputs<T>> {
        let mut vars = match mode {
            Mode::Train => ParamVars::leaves(&self.params),
            Mode::Eval => ParamVars::constants(&self.params),
        };
        let _no_grad = (mode == Mode::Eval).then(NoGradGuard::new);
        let mut intermediates = collect.then(Intermediates::default);
        let stages = self.cascade(&mut vars, inputs, mode, intermediates.as_mut())?;
        if mode == Mode::Train {
            vars.store_buffers(&mut self.params)?;
        }
        Ok(Outputs {
            stages,
            intermediates,
            vars,
        })
    }

    fn cascade(
        &self,
        vars: &mut ParamVars<T>,
        inputs: &Inputs<T>,
        mode: Mode,
        mut collect: Option<&mut Intermediates<T>>,
    ) -> Result<Vec<StageOutput<T>>> {
        let (b, n, height, width) = inputs.dims()?;
        // 1. Features: FeatureNet once per view (BN statistics per view).
        let mut features: Vec<[Var<T>; 3]> = Vec::with_capacity(n);
        for v in 0..n {
            let _step = autograd::scope_with(|| format!("features view {v}"));
            let image = Var::constant(inputs.view_images(v)?); // [B, 3, H, W]
            let _t = parts::time(Part::FeatureNet);
            features.push(self.feature.forward(vars, &image, mode)?); // 3 × [B, C_s, h_s, w_s]
        }
        // 2. Base interval Δ from batch element 0.
        let delta = base_interval(&inputs.depth_values)?;
        let mut stages: Vec<StageOutput<T>> = Vec::with_capacity(3);
        for s in 0..3 {
            let _step = autograd::scope_with(|| format!("stage {}", s + 1));
            let (h, w) = (height / STAGE_SCALE[s], width / STAGE_SCALE[s]);
            let ndepth = self.config.ndepths[s];
            // 3. Hypotheses: stage 1 over the whole list, later stages around
            //    the previous (detached) depth.
            let (hyp, interval) = match stages.last() {
                None => initial_hypotheses(&inputs.depth_values, ndepth, h, w)?, // [B, D, h, w]
                Some(prev) => {
                    let iv = T::of(self.config.interval_ratios[s] as f64) * delta;
                    refined_hypotheses(&prev.depth, ndepth, iv, h, w)? // [B, D, h, w]
                }
            };
            autograd::probe("hypotheses", &hyp); // [B, D, h, w]
                                                 // 4. Cost volume(s) for the regulariser.
            let poses = source_poses(&relative_projections(&inputs.proj[s])?, b, n);
            let ref_feat = &features[0][s]; // [B, C, h, w]
            let timer = parts::time(Part::CostConstruction(s));
            let volumes = match &self.cost_aggregation {
                Some(agg) => {
                    let mut costs = Vec::with_capacity(n - 1);
                    for v in 1..n {
                        let _step = autograd::scope_with(|| format!("pairwise cost source {v}"));
                        let c = pairwise_cost(
                            agg.conv(s),
                            vars,
                            ref_feat,
                            &features[v][s],
                            &poses[v - 1],
                            &hyp,
                            self.cost_path,
                        )?;
                        costs.push(c); // [B, 1, D, h, w]
                    }
                    if let Some(col) = collect.as_deref_mut() {
                        let vals: Vec<&Tensor<T>> = costs.iter().map(|c| c.value()).collect();
                        col.pairwise.push(concat(&vals, 0)?); // [(N−1)·B, 1, D, h, w]
                    }
                    fit_views(&costs, self.config.train_views - 1)? // Q × [B, N_t − 1, D, h, w]
                }
                None => {
                    let srcs: Vec<Var<T>> = features[1..].iter().map(|f| f[s].clone()).collect();
                    if let Some(col) = collect.as_deref_mut() {
                        col.pairwise
                            .push(pairwise_variance(ref_feat, &srcs, &poses, &hyp)?);
                        // [(N−1)·B, 1, D, h, w]
                    }
                    vec![variance_cost(ref_feat, &srcs, &poses, &hyp)?] // [B, C, D, h, w]
                }
            };
            drop(timer);
            // 5. Regularise, softmax over D, winner-take-all.
            let out = self.regularize(
                vars,
                s,
                &volumes,
                &hyp,
                interval,
                mode,
                collect.as_deref_mut(),
            )?;
            if let Some(c) = collect.as_deref_mut() {
                let per_view: Vec<&Tensor<T>> = features.iter().map(|f| f[s].value()).collect();
                c.features.push(concat(&per_view, 0)?); // [N·B, C, h, w]
            }
            stages.push(out);
        }
        Ok(stages)
    }

    #[allow(clippy::too_many_arguments)]
    fn regularize(
        &self,
        vars: &mut ParamVars<T>,
        s: usize,
        volumes: &[Var<T>],
        hyp: &Tensor<T>,
        interval: T,
        mode: Mode,
        collect: Option<&mut Intermediates<T>>,
    ) -> Result<StageOutput<T>> {
        let reg = &self.cost_regularization[s];
        let regnet = |vars: &mut ParamVars<T>, x: &Var<T>| {
            let _t = parts::time(Part::CostRegNet(s));
            reg.forward(vars, x, mode)
        };
        let &[b, d, h, w] = hyp.shape() else {
            return Err(MvsError::invalid("hypotheses", "expected [B, D, h, w]"));
        };
        let q = volumes.len();
        let (logits, prob, depth, confidence) = if q == 1 {
            // Softmax as exp(log_softmax), like the reference's single-pass head.
            let logits = regnet(vars, &volumes[0])?; // [B, 1, D, h, w]
            let _step = autograd::scope("softmax");
            let prob = logits.reshape(&[b, d, h, w])?.log_softmax(1)?.exp()?; // [B, D, h, w]
            let (depth, conf) = winner_take_all(prob.value(), hyp)?; // [B, h, w] each
            (logits, prob, depth, conf)
        } else {
            // N' > N_t: Q passes, per pixel the most confident one. Training
            // stacks them in the batch (BN statistics over all passes, as the
            // reference); inference runs them one after another (same values,
            // BN uses running statistics; any batch size).
            let (logits, prob) = if mode == Mode::Train {
                let refs: Vec<&Var<T>> = volumes.iter().collect();
                let stacked = Var::concat(&refs, 0)?; // [Q·B, N_t − 1, D, h, w]
                let logits = regnet(vars, &stacked)?; // [Q·B, 1, D, h, w]
                let _step = autograd::scope("softmax");
                let prob = logits.reshape(&[q * b, d, h, w])?.softmax(1)?; // [Q·B, D, h, w]
                (logits, prob)
            } else {
                let mut all_logits = Vec::with_capacity(q);
                let mut all_probs = Vec::with_capacity(q);
                for vol in volumes {
                    let logits = regnet(vars, vol)?; // [B, 1, D, h, w]
                    let _step = autograd::scope("softmax");
                    all_probs.push(logits.reshape(&[b, d, h, w])?.softmax(1)?); // [B, D, h, w]
                    all_logits.push(logits);
                }
                let cat = |xs: &[Var<T>]| Var::concat(&xs.iter().collect::<Vec<_>>(), 0);
                (cat(&all_logits)?, cat(&all_probs)?) // [Q·B, 1, D, h, w], [Q·B, D, h, w]
            };
            let per_pass = (0..q)
                .map(|i| winner_take_all(&narrow(prob.value(), 0, i * b, b)?, hyp))
                .collect::<Result<Vec<_>>>()?; // Q × ([B, h, w], [B, h, w])
            let (depth, conf) = select_most_confident(&per_pass)?;
            (logits, prob, depth, conf)
        };
        let _step = autograd::scope("regression");
        autograd::probe("wta_depth", &depth); // [B, h, w]
        autograd::probe("confidence", &confidence); // [B, h, w]
        if let Some(c) = collect {
            let vols: Vec<&Tensor<T>> = volumes.iter().map(|v| v.value()).collect();
            c.cost.push(concat(&vols, 0)?); // [Q·B, C_in, D, h, w]
            c.logits.push(logits.value().clone()); // [Q·B, 1, D, h, w]
        }
        Ok(StageOutput {
            depth,
            confidence,
            prob_volume: prob,
            hypotheses: hyp.clone(),
            interval,
            passes: q,
        })
    }
}

/// `poses[i][b]`: reference → source `i + 1` of batch element `b`.
fn source_poses(
    per_batch: &[Vec<RelativeProjection>],
    b: usize,
    n: usize,
) -> Vec<Vec<RelativeProjection>> {
    (0..n - 1)
        .map(|i| (0..b).map(|bi| per_batch[bi][i]).collect())
        .collect()
}

/// The variance baseline's per-source pairwise cost (see
/// [`Intermediates::pairwise`]): `−Σ_c variance_cost(F_0, [F_i])`, source-major
/// `[(N−1)·B, 1, D, h, w]`. The model's own [`variance_cost`] on each pair.
fn pairwise_variance<T: Element>(
    ref_feat: &Var<T>,
    srcs: &[Var<T>],
    poses: &[Vec<RelativeProjection>],
    hyp: &Tensor<T>,
) -> Result<Tensor<T>> {
    let mut per_source = Vec::with_capacity(srcs.len());
    for (src, pose) in srcs.iter().zip(poses) {
        let pair = variance_cost(
            ref_feat,
            std::slice::from_ref(src),
            std::slice::from_ref(pose),
            hyp,
        )?; // [B, C, D, h, w]
        let summed = tensor::ops::reduce::sum(pair.value(), &[1], true)?; // [B, 1, D, h, w]
        per_source.push(summed.map(|v| -v)); // [B, 1, D, h, w]
    }
    Ok(concat(&per_source.iter().collect::<Vec<_>>(), 0)?) // [(N−1)·B, 1, D, h, w]
}
