//! `lamvs audit`: record every op of one run (statistics, hashes, paper
//! steps), optionally beside its float64 twin, dump tensors, draw what the
//! cascade holds at one pixel, or compare two traces.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use clap::Args;

use crate::audit::{
    compare_traces, precision_plot, precision_table, record_run, record_with_f64, AuditRun,
    AuditSpec, DumpSpec, Trace,
};
use crate::check::{outputs_apart, places_in, Place};
use crate::cli::demo::SHIPPED_MODEL;
use crate::data::{MvsDataset, Sample, TestConfig, TestDataset};
use crate::error::{MvsError, Result};
use crate::golden::GoldenCase;
use crate::infer::Preset;
use crate::io::write_atomic;
use crate::model::{Inputs, LamvsNet, Targets};

/// `lamvs audit` options.
#[derive(Debug, Clone, Args)]
pub struct AuditArgs {
    /// A golden case folder (manifest.json, weights, inputs; see `lamvs forward
    /// --help`) or a scene in the MVSNet test layout (pair.txt, cams/, images/)
    /// with --view. Not used with --compare.
    pub input: Option<PathBuf>,
    /// Output folder: trace.jsonl, trace.txt (and with --f64 trace_f64.jsonl,
    /// precision.md, precision.png; --dump dump/*.npy; --pictures pictures/).
    #[arg(long, default_value = "lamvs-audit")]
    pub out: PathBuf,
    /// Scene input: the reference view id (as in pair.txt).
    #[arg(long)]
    pub view: Option<usize>,
    /// Scene input: views per sample N' including the reference.
    #[arg(long, default_value_t = 5)]
    pub views: usize,
    /// Scene input: largest network input HxW in pixels (images are resized
    /// per SPEC §8.1 and floored to multiples of 32).
    #[arg(long, default_value = "288x384", value_parser = crate::cli::parse_size)]
    pub max_size: (usize, usize),
    /// Weights (safetensors, official names). Default: the case's
    /// weights.safetensors, or for a scene the embedded models/lamvsnet_synth.safetensors.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Record train mode (BN batch statistics) with the loss and backward:
    /// every node's output gradient follows the forward records. Needs ground truth.
    #[arg(long)]
    pub backward: bool,
    /// Write the tensors whose `fwd|bwd/STEP/OP` name matches this glob (`*`
    /// = any text) as .npy into OUT/dump/, e.g. '*stage 3*softmax*'.
    #[arg(long)]
    pub dump: Option<String>,
    /// Run the same inputs in float64 beside float32 and record per op the
    /// relative error ‖x32 − x64‖ / ‖x64‖ (table and plot).
    #[arg(long)]
    pub f64: bool,
    /// Write pictures of what each step holds at --pixel of the reference
    /// view into OUT/pictures/ (scene or case input).
    #[arg(long)]
    pub pictures: bool,
    /// The pixel for --pictures as ROW,COL in network-input (stage-3)
    /// pixels. Default: the image centre.
    #[arg(long, value_parser = parse_pixel)]
    pub pixel: Option<(usize, usize)>,
    /// Compare two traces (A then B = the reference side) instead of running:
    /// prints the first op (or module output, against a module-granularity
    /// trace such as the PyTorch hook's) whose statistics differ. Exit 0:
    /// they agree; 1: they differ; 2: an unreadable trace.
    #[arg(long, num_args = 2, value_names = ["A", "B"])]
    pub compare: Option<Vec<PathBuf>>,
    /// --compare tolerance: statistics (min, max, mean, std, rms) must agree
    /// to tol × max(|min|, |max|) of B; 0 demands equal content hashes.
    #[arg(long, default_value_t = 1e-4)]
    pub tol: f64,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

/// `ROW,COL`.
pub fn parse_pixel(text: &str) -> std::result::Result<(usize, usize), String> {
    let (r, c) = text
        .split_once(',')
        .ok_or_else(|| format!("expected ROW,COL (e.g. 64,80), got `{text}`"))?;
    let p = |s: &str| {
        s.trim()
            .parse::<usize>()
            .map_err(|_| format!("expected ROW,COL with integers, got `{text}`"))
    };
    Ok((p(r)?, p(c)?))
}

/// What a run works on.
pub struct Loaded {
    pub net: LamvsNet,
    pub inputs: Inputs,
    pub targets: Option<Targets>,
    /// The scene sample (for the GT depth and view ids in the pictures).
    pub sample: Option<Sample>,
    pub what: String,
}

/// Loads a golden case or one view of a test-layout scene.
pub fn load(args: &AuditArgs, input: &Path) -> Result<Loaded> {
    if input.join("manifest.json").is_file() {
        let case = GoldenCase::open(input)?;
        let config = case.manifest().config();
        let weights = args
            .model
            .clone()
            .unwrap_or_else(|| case.path("weights.safetensors"));
        let net = LamvsNet::from_safetensors(&weights, config)?;
        return Ok(Loaded {
            net,
            inputs: case.inputs()?,
            targets: case.targets()?,
            sample: None,
            what: format!("golden case {}", input.display()),
        });
    }
    if !input.join("pair.txt").is_file() {
        return Err(MvsError::dataset(
            input,
            "neither a golden case (manifest.json) nor a scene in the test layout (pair.txt)",
        ));
    }
    let Some(view) = args.view else {
        return Err(MvsError::invalid(
            "view",
            "a scene input needs --view ID (a reference view of pair.txt)",
        ));
    };
    let mut config = TestConfig::new(input);
    config.n_views = args.views;
    (config.max_h, config.max_w) = args.max_size;
    let dataset = TestDataset::open(config)?;
    let Some(position) = dataset.views().iter().position(|(r, _)| *r == view) else {
        let ids: Vec<usize> = dataset.views().iter().map(|(r, _)| *r).collect();
        return Err(MvsError::invalid(
            "view",
            format!("view {view} is not a reference view of the scene (it has {ids:?})"),
        ));
    };
    let sample = dataset.get(position, 0)?;
    let network = Preset::Dtu.network();
    let net = match &args.model {
        Some(path) => crate::infer::load_model(path, &network)?.net,
        None => {
            std::fs::create_dir_all(&args.out)
                .map_err(|e| MvsError::io(&args.out, "creating the output folder", e))?;
            let path = args.out.join("model.safetensors");
            write_atomic(&path, SHIPPED_MODEL)?;
            crate::infer::load_model(&path, &network)?.net
        }
    };
    let targets = match &sample.gt {
        Some(_) => Some(Targets::from_sample(&sample)?),
        None => None,
    };
    Ok(Loaded {
        net,
        inputs: Inputs::from_sample(&sample)?,
        targets,
        what: format!(
            "scene {} view {view} ({} views {:?}, {}x{})",
            input.display(),
            sample.view_ids.len(),
            sample.view_ids,
            sample.size().0,
            sample.size().1
        ),
        sample: Some(sample),
    })
}

/// Runs `lamvs audit`.
pub fn run(args: &AuditArgs) -> ExitCode {
    match run_inner(args) {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::from(1),
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(2)
        }
    }
}

fn run_inner(args: &AuditArgs) -> Result<bool> {
    if let Some(paths) = &args.compare {
        let (a, b) = (Trace::read_jsonl(&paths[0])?, Trace::read_jsonl(&paths[1])?);
        if !(args.tol >= 0.0 && args.tol.is_finite()) {
            return Err(MvsError::invalid(
                "tol",
                format!("need >= 0, got {}", args.tol),
            ));
        }
        let cmp = compare_traces(&a, &b, args.tol);
        println!(
            "A = {} ({}: {})",
            paths[0].display(),
            a.header.source,
            a.header.what
        );
        println!(
            "B = {} ({}: {})",
            paths[1].display(),
            b.header.source,
            b.header.what
        );
        print!("{cmp}");
        return Ok(cmp.agrees());
    }
    let Some(input) = &args.input else {
        return Err(MvsError::invalid(
            "input",
            "give a golden case or a scene (with --view), or --compare A.jsonl B.jsonl",
        ));
    };
    let mut inputs = vec![Place::new("INPUT", input)];
    inputs.extend(args.model.as_ref().map(|p| Place::new("--model", p)));
    let written = [
        "trace.jsonl",
        "trace.txt",
        "trace_f64.jsonl",
        "precision.md",
        "precision.png",
        "dump",
        "pictures",
    ];
    outputs_apart(&inputs, &places_in("--out", &args.out, &written))?;
    let start = Instant::now();
    let bar = crate::cli::progress_bar(
        2 + args.pictures as u64,
        args.quiet,
        "{msg} [{bar:30}] {pos}/{len} {elapsed} elapsed, eta {eta}",
    );
    bar.set_message("load");
    let mut loaded = load(args, input)?;
    std::fs::create_dir_all(&args.out)
        .map_err(|e| MvsError::io(&args.out, "creating the output folder", e))?;
    bar.inc(1);
    // Pictures first: a --backward pass updates the BN running statistics.
    let mut pictures = Vec::new();
    if args.pictures {
        bar.set_message("pictures");
        pictures = crate::audit::pictures::write_pictures(
            &mut loaded.net,
            &loaded.inputs,
            loaded.sample.as_ref(),
            args.pixel,
            &args.out.join("pictures"),
        )?;
        bar.inc(1);
    }
    bar.set_message(if args.f64 {
        "record f32 + f64"
    } else {
        "record"
    });
    let spec = AuditSpec {
        backward: args.backward,
        dump: args.dump.as_ref().map(|p| DumpSpec {
            pattern: p.clone(),
            dir: args.out.join("dump"),
        }),
        what: loaded.what.clone(),
    };
    let targets = loaded.targets.as_ref();
    let (run, trace64): (AuditRun<f32>, Option<Trace>) = if args.f64 {
        let (run, t64) = record_with_f64(&mut loaded.net, &loaded.inputs, targets, &spec)?;
        (run, Some(t64))
    } else {
        (
            record_run(&mut loaded.net, &loaded.inputs, targets, &spec)?,
            None,
        )
    };
    bar.inc(1);
    let mut written = vec![args.out.join("trace.jsonl"), args.out.join("trace.txt")];
    run.trace.write_jsonl(&written[0])?;
    write_atomic(&written[1], run.trace.to_table().as_bytes())?;
    if let Some(t64) = &trace64 {
        let path = args.out.join("trace_f64.jsonl");
        t64.write_jsonl(&path)?;
        written.push(path);
        let path = args.out.join("precision.md");
        write_atomic(&path, precision_table(&run.trace).as_bytes())?;
        written.push(path);
        let path = args.out.join("precision.png");
        precision_plot(&run.trace).write_png(&path)?;
        written.push(path);
    }
    written.extend(pictures);
    bar.finish_and_clear();
    let forward = run
        .trace
        .records
        .iter()
        .filter(|r| r.pass == "forward")
        .count();
    let non_finite = run
        .trace
        .records
        .iter()
        .find(|r| r.stats.nan + r.stats.inf > 0);
    println!(
        "{}: {} records ({forward} forward, {} backward), trace {} bytes, in {:.1} s",
        loaded.what,
        run.trace.records.len(),
        run.trace.records.len() - forward,
        std::fs::metadata(&written[0]).map_or(0, |m| m.len()),
        start.elapsed().as_secs_f64()
    );
    if let Some(r) = non_finite {
        println!(
            "first non-finite output: #{} {} at {} ({} NaN, {} inf)",
            r.id, r.op, r.step, r.stats.nan, r.stats.inf
        );
    }
    if !run.dumped.is_empty() {
        println!(
            "dumped {} tensors into {}",
            run.dumped.len(),
            args.out.join("dump").display()
        );
    }
    let names: Vec<String> = written.iter().map(|p| p.display().to_string()).collect();
    println!("wrote {}", names.join(", "));
    Ok(true)
}
