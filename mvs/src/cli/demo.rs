//! `lamvs demo`: the whole pipeline on a scene lamvs makes itself, so it runs
//! on a fresh machine with nothing downloaded (and no trained model shipped).
//!
//! 1. Ray-cast a synthetic scene with exact ground truth (DTU training and
//!    test layouts, `lamvs synth`).
//! 2. Build LAMVSNet with PyTorch's default initialisation (seeded).
//! 3. Measure depth on held-out test-layout views: untrained.
//! 4. Train with the paper's recipe in miniature (Adam, lr 1e-3 with the
//!    0.2-epoch warm-up, classification loss 0.5/1/2, view shuffle) on the
//!    scene's DTU-layout samples.
//! 5. Measure again, and write depth / confidence / error pictures.

use crate::cli::parse_size;
use std::path::{Path, PathBuf};
use std::time::Instant;

use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use layers::{Adam, AdamConfig, LrSchedule};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tensor::Tensor;

use crate::data::{DtuTrainConfig, DtuTrainDataset, MvsDataset, Sample, TestConfig, TestDataset};
use crate::error::{MvsError, Result};
use crate::io::pfm::write_pfm;
use crate::model::{depth_metrics, Inputs, LamvsConfig, LamvsNet, Mode, Targets};
use crate::synth::{generate, Layouts, SynthConfig};
use crate::train::{train_step, StepOutcome};
use crate::viz::{colour_map, write_map_png, Picture};

/// Arguments of `lamvs demo`.
#[derive(Args, Debug, Clone)]
pub struct DemoArgs {
    /// Output folder: scene/, depth/ (PFM + PNG pictures), model.safetensors.
    #[arg(long, default_value = "lamvs-demo")]
    pub out: PathBuf,
    /// Seed of the scene, the initial weights and the sample order.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Image size HxW (multiples of 32).
    #[arg(long, default_value = "64x96", value_parser = parse_size)]
    pub size: (usize, usize),
    /// Cameras in the synthetic scene (>= 11 gives 10 ranked sources per view).
    #[arg(long, default_value_t = 12)]
    pub views: usize,
    /// Training steps (batch 1, 5 views).
    #[arg(long, default_value_t = 60)]
    pub steps: usize,
    /// Held-out test-layout reference views to evaluate on.
    #[arg(long, default_value_t = 3)]
    pub eval_views: usize,
    /// No progress bars.
    #[arg(long)]
    pub quiet: bool,
}

pub(crate) fn progress(len: u64, quiet: bool, template: &str) -> ProgressBar {
    let bar = if quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(len)
    };
    bar.set_style(
        ProgressStyle::with_template(template)
            .expect("the template is valid")
            .progress_chars("=> "),
    );
    bar
}

/// Final-stage metrics averaged over the evaluation samples.
#[derive(Debug, Clone, Copy, Default)]
struct EvalSummary {
    abs_error: f64,
    thres2: f64,
    thres8: f64,
}

fn evaluate(net: &mut LamvsNet, samples: &[Sample]) -> Result<EvalSummary> {
    let mut sum = EvalSummary::default();
    for sample in samples {
        let out = net.forward(&Inputs::from_sample(sample)?, Mode::Eval)?;
        let targets = Targets::from_sample(sample)?;
        let m = depth_metrics(&out.last().depth, &targets.depth[2], &targets.mask[2])?;
        sum.abs_error += m.abs_error;
        sum.thres2 += m.thres2;
        sum.thres8 += m.thres8;
    }
    let n = samples.len() as f64;
    Ok(EvalSummary {
        abs_error: sum.abs_error / n,
        thres2: sum.thres2 / n,
        thres8: sum.thres8 / n,
    })
}

/// Writes depth, confidence and |error| of one sample as PFM + PNG.
fn write_pictures(net: &mut LamvsNet, sample: &Sample, dir: &Path) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).map_err(|e| MvsError::io(dir, "creating the folder", e))?;
    let out = net.forward(&Inputs::from_sample(sample)?, Mode::Eval)?;
    let gt = sample
        .gt
        .as_ref()
        .ok_or_else(|| MvsError::invalid("sample", "the demo scene has ground truth"))?;
    let (h, w) = sample.size();
    let depth = out.last().depth.clone().reshape(&[h, w])?; // [H, W]
    let confidence = out.last().confidence.clone().reshape(&[h, w])?; // [H, W]
    let gt_depth = &gt.depth[2]; // [H, W]
    let mask = &gt.mask[2]; // [H, W]
    let error = Tensor::from_fn(&[h, w], |i| (depth.data()[i] - gt_depth.data()[i]).abs());
    let (lo, hi) = masked_range(gt_depth, mask);
    let id = sample.view_ids[0];
    let files = vec![
        dir.join(format!("{id:08}_panel.png")),
        dir.join(format!("{id:08}.pfm")),
        dir.join(format!("{id:08}_depth.png")),
        dir.join(format!("{id:08}_gt.png")),
        dir.join(format!("{id:08}_confidence.png")),
        dir.join(format!("{id:08}_error.png")),
    ];
    // Error pictures saturate at 8 depth units (the coarsest threshold of §6.2).
    let reference = Tensor::from_vec(&[3, h, w], sample.images.data()[..3 * h * w].to_vec())?; // [3, H, W]
    let panel = Picture::side_by_side(
        &[
            Picture::from_image(&reference)?,
            colour_map(gt_depth, lo, hi, Some(mask))?,
            colour_map(&depth, lo, hi, None)?,
            colour_map(&error, 0.0, 8.0, Some(mask))?,
            colour_map(&confidence, 0.0, 1.0, None)?,
        ],
        4,
    )?;
    panel.write_png(&files[0])?;
    write_pfm(&files[1], &depth)?;
    write_map_png(&files[2], &depth, lo, hi, None)?;
    write_map_png(&files[3], gt_depth, lo, hi, Some(mask))?;
    write_map_png(&files[4], &confidence, 0.0, 1.0, None)?;
    write_map_png(&files[5], &error, 0.0, 8.0, Some(mask))?;
    Ok(files)
}

/// Smallest and largest value where `mask > 0.5` (a unit range if empty).
fn masked_range(map: &Tensor, mask: &Tensor) -> (f32, f32) {
    let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
    for (&v, &m) in map.data().iter().zip(mask.data()) {
        if m > 0.5 {
            lo = lo.min(v);
            hi = hi.max(v);
        }
    }
    if lo < hi {
        (lo, hi)
    } else {
        (0.0, 1.0)
    }
}

/// Runs the demo.
pub fn run(args: &DemoArgs) -> Result<()> {
    let (height, width) = args.size;
    if args.eval_views == 0 || args.eval_views >= args.views {
        return Err(MvsError::invalid(
            "eval_views",
            format!(
                "need 1 ..= views - 1 = {}, got {}",
                args.views - 1,
                args.eval_views
            ),
        ));
    }
    let start = Instant::now();

    // 1. The scene.
    let scene_dir = args.out.join("scene");
    let mut synth = SynthConfig::new(args.seed, args.views, height, width);
    synth.layouts = Layouts {
        dtu: true,
        test: true,
        blended: false,
    };
    synth.validate()?;
    let bar = progress(
        crate::synth::total_steps(&synth),
        args.quiet,
        "scene  [{bar:30}] {pos}/{len} views {elapsed}",
    );
    generate(&synth, &scene_dir, &|| bar.inc(1))?;
    bar.finish_and_clear();
    println!(
        "1. scene: {} views at {height}x{width}, exact depth {:.0}..{:.0}, written to {}",
        args.views,
        synth.depth_min,
        synth.depth_max(),
        scene_dir.display()
    );

    // Held-out evaluation: the last `eval_views` reference views of the test
    // layout; training uses the others' DTU-layout samples.
    let mut test = TestConfig::new(scene_dir.join("test").join("scan1"));
    test.max_h = height;
    test.max_w = width;
    let test = TestDataset::open(test)?;
    let eval_ids: Vec<usize> = (args.views - args.eval_views..args.views).collect();
    let eval_samples: Vec<Sample> = (0..test.len())
        .filter(|&i| eval_ids.contains(&test.views()[i].0))
        .map(|i| test.get(i, 0))
        .collect::<Result<_>>()?;
    let mut train_config = DtuTrainConfig::new(scene_dir.join("dtu"), vec!["scan1".into()]);
    train_config.lights = vec![3];
    let train = DtuTrainDataset::open(train_config)?;
    let train_indices: Vec<usize> = (0..train.len())
        .filter(|&i| {
            train
                .get(i, 0)
                .map(|s| !eval_ids.contains(&s.view_ids[0]))
                .unwrap_or(false)
        })
        .collect();

    // 2. The network.
    let mut net = LamvsNet::<f32>::new(LamvsConfig::default(), args.seed)?;
    println!(
        "2. LAMVSNet: {} trainable parameters, PyTorch default init (seed {})",
        net.num_parameters(),
        args.seed
    );

    // 3. Untrained.
    let before = evaluate(&mut net, &eval_samples)?;
    println!(
        "3. untrained, {} held-out views: abs depth error {:.2}, >2 {:.1} %, >8 {:.1} %",
        eval_samples.len(),
        before.abs_error,
        100.0 * before.thres2,
        100.0 * before.thres8
    );

    // 4. Train.
    let mut adam = Adam::new(AdamConfig::default())?;
    let schedule = LrSchedule::dtu();
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
    let bar = progress(
        args.steps as u64,
        args.quiet,
        "train  [{bar:30}] {pos}/{len} steps, loss {msg} {elapsed}",
    );
    let steps_per_epoch = train_indices.len().max(1);
    let mut losses = Vec::with_capacity(args.steps);
    let mut stage1_losses = Vec::with_capacity(args.steps);
    for step in 0..args.steps {
        let index = train_indices[rng.gen_range(0..train_indices.len())];
        let sample = train.get(index, args.seed.wrapping_add(step as u64))?;
        let lr = schedule.lr_for_step(step as u64, steps_per_epoch as u64)?;
        let inputs = Inputs::from_sample(&sample)?;
        let targets = Targets::from_sample(&sample)?;
        // The trainer's step (one copy of it): forward, loss, backward, Adam.
        let figures = match train_step(&mut net, &mut adam, lr, &inputs, &targets)? {
            StepOutcome::Done(f, _) => f,
            StepOutcome::NonFinite(_, bad) => {
                return Err(MvsError::invalid(
                    "demo",
                    format!("step {step}: non-finite {}", bad.what),
                ))
            }
        };
        let value = figures.loss as f32;
        // Stage 1 searches the whole depth range, so its loss always sees the
        // GT bin; later stages only once stage 1 lands near it (their loss
        // rises while the network learns), so stage 1 is the one to watch.
        let stage1 = figures.stage_loss[0] as f32;
        losses.push(value);
        stage1_losses.push(stage1);
        bar.set_message(format!("{value:.3} (stage 1 {stage1:.3})"));
        bar.inc(1);
    }
    bar.finish_and_clear();
    let window = (args.steps / 5).max(1);
    let mean = |xs: &[f32]| xs.iter().map(|&x| x as f64).sum::<f64>() / xs.len().max(1) as f64;
    if !losses.is_empty() {
        let first = |xs: &[f32]| mean(&xs[..window.min(xs.len())]);
        let last = |xs: &[f32]| mean(&xs[xs.len().saturating_sub(window)..]);
        println!(
            "4. trained {} steps (Adam, lr 1e-3 with warm-up), mean of the first -> last {window} steps:\n   \
             stage-1 loss {:.3} -> {:.3}; total loss {:.3} -> {:.3} (stages 2-3 count once stage 1 finds the GT)",
            args.steps,
            first(&stage1_losses),
            last(&stage1_losses),
            first(&losses),
            last(&losses),
        );
    }

    // 5. Trained.
    let after = evaluate(&mut net, &eval_samples)?;
    println!(
        "5. trained, same views: abs depth error {:.2}, >2 {:.1} %, >8 {:.1} %",
        after.abs_error,
        100.0 * after.thres2,
        100.0 * after.thres8
    );
    let pictures = write_pictures(&mut net, &eval_samples[0], &args.out.join("depth"))?;
    let weights = args.out.join("model.safetensors");
    net.save_safetensors(&weights)?;
    println!(
        "   wrote {} (reference | GT | depth | error | confidence), the depth PFM and maps beside it,\n   \
         and {} in {:.1} s",
        pictures[0].display(),
        weights.display(),
        start.elapsed().as_secs_f64()
    );
    Ok(())
}
