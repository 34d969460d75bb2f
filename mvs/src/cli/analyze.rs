//! `lamvs analyze preservation`: the paper's preservation ratio (SPEC §1.3,
//! §12.8) of a late-aggregation model and, optionally, a variance model side
//! by side, on scenes in the MVSNet test layout with `depth_gt/`.
//! Definitions in [`crate::analyze::preservation`].

use std::path::PathBuf;

use clap::{Args, Subcommand};
use serde_json::json;

use crate::analyze::{
    class_picture, preservation_of_dataset, stack_vertically, SampleClasses, StageCounts,
};
use crate::check::{outputs_apart, Place};
use crate::cli::{parse_size, DepthLineArgs};
use crate::data::{TestConfig, TestDataset};
use crate::error::{MvsError, Result};
use crate::infer::load_model;
use crate::infer::settings::{validate_max_size, validate_views};
use crate::io::{path_text, write_atomic};
use crate::model::{Aggregation, LamvsConfig};

/// Arguments of `lamvs analyze`.
#[derive(Args, Debug, Clone)]
pub struct AnalyzeArgs {
    #[command(subcommand)]
    pub what: AnalyzeCommand,
}

#[derive(Subcommand, Debug, Clone)]
pub enum AnalyzeCommand {
    /// Per stage: the share of valid pixels (GT mask, GT inside a hypothesis bin)
    /// whose pairwise cost of some source is informative (its argmax over depth is the
    /// GT bin), and of those the share whose prediction of that stage is still in the
    /// GT bin (the preservation ratio). Late aggregation: c_i = g_s(F_0 ⊙ warp(F_i));
    /// variance model: −Σ_c of the pair's variance ((F_0 − F_i)/2)². Prints a table,
    /// writes OUT/preservation.json and OUT/preservation_{scene}_{id}.png (rows: the
    /// models; columns: stages 1–3; green preserved, red lost, blue correct without an
    /// informative source, grey neither, black invalid).
    Preservation(PreservationArgs),
}

#[derive(Args, Debug, Clone)]
pub struct PreservationArgs {
    /// Late-aggregation (LAMVSNet) weights, safetensors.
    #[arg(long)]
    pub model: PathBuf,
    /// Variance-baseline weights (`lamvs train --variance-baseline`), analysed side by side.
    #[arg(long)]
    pub variance_model: Option<PathBuf>,
    /// Scene folders in the MVSNet test layout with depth_gt/ (e.g. `lamvs synth --layouts test`).
    #[arg(long, required = true, num_args = 1..)]
    pub data: Vec<PathBuf>,
    /// Output folder (created).
    #[arg(long)]
    pub out: PathBuf,
    /// Test views N' per sample, reference included (top-ranked sources, SPEC §5.3).
    #[arg(long, default_value_t = 5)]
    pub views: usize,
    /// N_t, the views the models were trained with.
    #[arg(long, default_value_t = 5)]
    pub train_views: usize,
    /// Largest network input HxW in pixels (SPEC 8.1).
    #[arg(long, value_parser = parse_size, default_value = "864x1152")]
    pub max_size: (usize, usize),
    #[command(flatten)]
    pub depth_line: DepthLineArgs,
    /// Reference view id of the picture (in the first scene) [default: its first reference view].
    #[arg(long)]
    pub view: Option<usize>,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

/// Runs `lamvs analyze`.
pub fn run(args: &AnalyzeArgs) -> Result<()> {
    match &args.what {
        AnalyzeCommand::Preservation(a) => run_preservation(a),
    }
}

fn pct(v: f64) -> String {
    if v.is_finite() {
        format!("{:.1}", 100.0 * v)
    } else {
        "–".into()
    }
}

fn stage_json(c: &StageCounts) -> serde_json::Value {
    let num = |v: f64| if v.is_finite() { json!(v) } else { json!(null) };
    json!({
        "counts": c,
        "informative_share": num(c.informative_share()),
        "preservation_ratio": num(c.preservation_ratio()),
        "accuracy": num(c.accuracy()),
        "uninformative_accuracy": num(c.uninformative_accuracy()),
    })
}

/// Runs `lamvs analyze preservation`.
pub fn run_preservation(args: &PreservationArgs) -> Result<()> {
    let views = validate_views(args.views)?;
    let (max_h, max_w) = validate_max_size(args.max_size)?;
    let mut models = vec![("late", args.model.clone(), Aggregation::Late)];
    if let Some(v) = &args.variance_model {
        models.push(("variance", v.clone(), Aggregation::Variance));
    }
    // The pictures are named preservation_{scene}_{id}.png beside the JSON
    // file: OUT may be anything but an input or a folder holding one.
    let mut inputs: Vec<Place> = models.iter().map(|m| Place::new("--model", &m.1)).collect();
    inputs.extend(args.data.iter().map(|d| Place::new("--data", d)));
    outputs_apart(&inputs, &[Place::new("--out", &args.out)])?;
    let mut datasets = Vec::with_capacity(args.data.len());
    for dir in &args.data {
        let config = TestConfig {
            n_views: views,
            max_h,
            max_w,
            num_depth: args.depth_line.num_depth,
            interval_scale: args.depth_line.interval_scale,
            ..TestConfig::new(dir)
        };
        datasets.push(TestDataset::open(config)?);
    }
    let first_scene = args
        .data
        .first()
        .and_then(|d| d.file_name())
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let samples: usize = datasets.iter().map(crate::data::MvsDataset::len).sum();
    if samples == 0 {
        return Err(MvsError::invalid(
            "data",
            "the scenes have no reference view with sources",
        ));
    }
    std::fs::create_dir_all(&args.out)
        .map_err(|e| MvsError::io(&args.out, "create the output folder", e))?;
    let bar = crate::cli::progress_bar(
        (samples * models.len()) as u64,
        args.quiet,
        "{msg} [{bar:30}] {pos}/{len} {elapsed} elapsed, eta {eta}",
    );
    let mut rows = Vec::new();
    let mut pictures: Vec<(&str, SampleClasses)> = Vec::new();
    for (name, path, aggregation) in &models {
        bar.set_message(format!("{name} model"));
        let config = LamvsConfig {
            train_views: args.train_views,
            aggregation: *aggregation,
            ..LamvsConfig::default()
        };
        let mut net = load_model(path, &config)?.net;
        let mut total = [StageCounts::default(); 3];
        let picked = std::cell::Cell::new(false);
        for (d, dataset) in datasets.iter().enumerate() {
            let keep = |_: &str, id: usize| {
                let hit = d == 0 && !picked.get() && args.view.is_none_or(|v| v == id);
                picked.set(picked.get() || hit);
                hit
            };
            let (counts, kept) = preservation_of_dataset(&mut net, dataset, &keep, &|| bar.inc(1))?;
            for (t, c) in total.iter_mut().zip(&counts) {
                t.add(c);
            }
            pictures.extend(kept.into_iter().map(|k| (*name, k)));
        }
        if !picked.get() {
            return Err(MvsError::invalid(
                "view",
                format!("{first_scene} has no reference view {:?}", args.view),
            ));
        }
        rows.push((*name, path.clone(), total));
    }
    bar.finish_and_clear();

    println!("| model | stage | valid px | informative % | preserved % (of informative) | in GT bin % (all valid) | in GT bin % (uninformative) |");
    println!("|---|---|---|---|---|---|---|");
    for (name, _, total) in &rows {
        for (s, c) in total.iter().enumerate() {
            println!(
                "| {name} | {} | {} | {} | {} | {} | {} |",
                s + 1,
                c.valid,
                pct(c.informative_share()),
                pct(c.preservation_ratio()),
                pct(c.accuracy()),
                pct(c.uninformative_accuracy())
            );
        }
    }
    let rendered: Vec<_> = pictures
        .iter()
        .map(|(_, k)| class_picture(k))
        .collect::<Result<_>>()?;
    let (scene, id) = pictures
        .first()
        .map(|(_, k)| (k.scene.clone(), k.ref_id))
        .unwrap_or_default();
    let png = args.out.join(format!("preservation_{scene}_{id:08}.png"));
    stack_vertically(&rendered, 4)?.write_png(&png)?;
    let report = json!({
        "definition": "valid: GT mask > 0.5 and GT inside a hypothesis bin (d_k - I/2 <= g < d_k + I/2); informative: some source's pairwise cost has its argmax over D in the GT bin (late: c_i = g_s(F_0 * warp(F_i)); variance: -sum_c ((F_0 - F_i)/2)^2); preserved: informative and the stage's WTA depth in the GT bin",
        "views": views,
        "train_views": args.train_views,
        "max_size": [max_h, max_w],
        "scenes": args.data.iter().map(|d| path_text(d)).collect::<Vec<_>>(),
        "samples": samples,
        "picture": path_text(&png),
        "picture_rows": pictures.iter().map(|(n, _)| *n).collect::<Vec<_>>(),
        "models": rows.iter().map(|(name, path, total)| json!({
            "name": name,
            "weights": path_text(path),
            "stages": total.iter().map(stage_json).collect::<Vec<_>>(),
        })).collect::<Vec<_>>(),
    });
    let json_path = args.out.join("preservation.json");
    let text = serde_json::to_string_pretty(&report)
        .map_err(|e| MvsError::invalid("json", e.to_string()))?;
    write_atomic(&json_path, text.as_bytes())?;
    println!(
        "{} samples; wrote {} and {} (rows: {})",
        samples,
        json_path.display(),
        png.display(),
        pictures
            .iter()
            .map(|(n, _)| *n)
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(())
}
