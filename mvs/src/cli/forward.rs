//! `lamvs forward CASE_DIR`: run the network on a golden case, write the
//! outputs, and compare them with the reference outputs the case holds.
//!
//! Exit status: 0 when every comparison is within tolerance (or the case has
//! no reference outputs), 1 when a tolerance is exceeded, 2 when the case
//! cannot be read or run (the message names the file and what was expected).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;

use crate::golden::{
    compare_case, run_case_in, write_outputs, GoldenCase, Precision, Tolerances, CASE_FORMAT,
};

/// Arguments of `lamvs forward`.
#[derive(Args, Debug, Clone)]
#[command(after_long_help = CASE_FORMAT)]
pub struct ForwardArgs {
    /// Golden case folder (layout below, in --help).
    pub case: PathBuf,
    /// Write every output as .npy (+ grads.safetensors, bn_after_train.safetensors
    /// with --train) into this folder, under the golden names.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Also run train mode: BN batch statistics, loss, backward; compare the
    /// train outputs, the loss, every parameter gradient and the BN running
    /// statistics after the pass.
    #[arg(long)]
    pub train: bool,
    /// Depth may differ only where the reference's two largest probabilities
    /// differ by less than this.
    #[arg(long, default_value_t = 1e-5)]
    pub tie_gap: f32,
    /// Max |diff| of the probability volumes.
    #[arg(long, default_value_t = 1e-4)]
    pub prob_tol: f32,
    /// Max |diff| of the confidences.
    #[arg(long, default_value_t = 1e-4)]
    pub confidence_tol: f32,
    /// Max |diff| of the hypotheses (depth units); also how close a depth
    /// must be to count as the same hypothesis.
    #[arg(long, default_value_t = 1e-3)]
    pub hypotheses_tol: f32,
    /// Max relative difference of the per-stage loss bin widths.
    #[arg(long, default_value_t = 1e-5)]
    pub interval_rel_tol: f32,
    /// Max relative difference of the total loss.
    #[arg(long, default_value_t = 1e-5)]
    pub loss_rel_tol: f32,
    /// Max ||g - g_ref|| / ||g_ref|| of every parameter gradient (against
    /// grads.safetensors and, if present, grads_f64.safetensors).
    #[arg(long, default_value_t = 1e-3)]
    pub grad_rel_tol: f32,
    /// Max |diff| of the BN running means/variances after the train pass.
    #[arg(long, default_value_t = 1e-5)]
    pub bn_tol: f32,
    /// Run in float64 (from the same float32 files): tells real errors from
    /// float32 rounding. Outputs are rounded to float32.
    #[arg(long)]
    pub f64: bool,
    /// One table line per gradient and BN buffer (default: one summary line each).
    #[arg(long)]
    pub detail: bool,
}

impl ForwardArgs {
    /// The tolerances given on the command line.
    pub fn tolerances(&self) -> Tolerances {
        Tolerances {
            tie_gap: self.tie_gap,
            prob_abs: self.prob_tol,
            confidence_abs: self.confidence_tol,
            hypotheses_abs: self.hypotheses_tol,
            interval_rel: self.interval_rel_tol,
            loss_rel: self.loss_rel_tol,
            grad_rel: self.grad_rel_tol,
            bn_abs: self.bn_tol,
        }
    }
}

impl ForwardArgs {
    /// Every tolerance must be a finite number in `0..=1e6` (a NaN tolerance
    /// would make every comparison fail).
    pub fn validate(&self) -> crate::Result<()> {
        let t = self.tolerances();
        for (field, v) in [
            ("tie_gap", t.tie_gap),
            ("prob_tol", t.prob_abs),
            ("confidence_tol", t.confidence_abs),
            ("hypotheses_tol", t.hypotheses_abs),
            ("interval_rel_tol", t.interval_rel),
            ("loss_rel_tol", t.loss_rel),
            ("grad_rel_tol", t.grad_rel),
            ("bn_tol", t.bn_abs),
        ] {
            crate::check::number_in(field, v, 0.0, 1e6)?;
        }
        Ok(())
    }
}

/// Runs the subcommand; prints the comparison table and returns the exit status.
pub fn run(args: &ForwardArgs) -> ExitCode {
    match forward(args) {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::from(1),
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(2)
        }
    }
}

/// `Ok(true)` when everything compared is within tolerance.
fn forward(args: &ForwardArgs) -> crate::Result<bool> {
    args.validate()?;
    // The outputs have the golden names of the case's own reference files.
    if let Some(out) = &args.out {
        crate::check::outputs_apart(
            &[crate::check::Place::new("CASE_DIR", &args.case)],
            &[crate::check::Place::new("--out", out)],
        )?;
    }
    let case = GoldenCase::open(&args.case)?;
    let m = case.manifest();
    println!(
        "case {}: {}x{}, N' = {}, N_t = {}, D = {:?}{}{}",
        case.dir().display(),
        m.height,
        m.width,
        m.views,
        m.train_view,
        m.ndepths,
        m.seed.map_or(String::new(), |s| format!(", seed {s}")),
        m.torch_version
            .as_ref()
            .map_or(String::new(), |v| format!(", reference torch {v}"))
    );
    let precision = if args.f64 {
        Precision::F64
    } else {
        Precision::F32
    };
    let run = run_case_in(&case, args.train, precision)?;
    print!("eval forward {:.2} s", run.eval.seconds);
    if let Some(loss) = run.eval.loss {
        print!(", loss {loss:.8}");
    }
    if let Some(t) = &run.train {
        print!(
            "; train forward {:.2} s, backward {:.2} s, loss {:.8}",
            t.pass.seconds,
            t.backward_seconds,
            t.pass.loss.unwrap_or(f32::NAN)
        );
    }
    println!();
    if let Some(dir) = &args.out {
        let written = write_outputs(&run, dir)?;
        println!("wrote {} files to {}", written.len(), dir.display());
    }
    let report = compare_case(&case, &run, &args.tolerances())?;
    if report.rows.is_empty() {
        println!("the case holds no reference outputs: nothing compared");
        return Ok(true);
    }
    print!("{}", report.table(args.detail));
    Ok(report.passed())
}
