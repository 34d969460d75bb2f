//! `curves.png`: the run's loss and metric curves, drawn with
//! [`crate::viz::plot`] (the legend is by colour, see below).
//!
//! Four panels, x = optimiser step:
//! 1. training loss per stage (moving average), log y;
//! 2. validation loss per stage and total, log y;
//! 3. validation abs error per stage in intervals Δ, log y;
//! 4. validation >2 Δ and >8 Δ error rates and the stage coverages, 0 … 1.
//!
//! Colours: stage 1 blue, stage 2 green, stage 3 red, total black;
//! >2 Δ orange, >8 Δ purple; coverages in light stage colours.

use std::path::Path;

use serde_json::{Map, Value};

use super::log::read_rows;
use crate::error::Result;
use crate::viz::plot::{panel, Canvas, Series, BLACK, BLUE, GREEN, LIGHT, ORANGE, PURPLE, RED};
use crate::viz::Picture;

fn column(rows: &[Map<String, Value>], key: &str) -> Vec<(f64, f64)> {
    rows.iter()
        .filter_map(|r| Some((r.get("step")?.as_f64()?, r.get(key)?.as_f64()?)))
        .collect()
}

/// Moving average over a window of `⌈n/50⌉` points (at least 1).
fn smooth(points: &[(f64, f64)]) -> Vec<(f64, f64)> {
    let k = points.len().div_ceil(50).max(1);
    let mut out = Vec::with_capacity(points.len());
    let mut sum = 0.0;
    for i in 0..points.len() {
        sum += points[i].1;
        if i >= k {
            sum -= points[i - k].1;
        }
        out.push((points[i].0, sum / (i + 1).min(k) as f64));
    }
    out
}

/// The four panels as a picture, from the run's `train.jsonl` / `val.jsonl`.
pub fn draw_curves(train: &[Map<String, Value>], val: &[Map<String, Value>]) -> Picture {
    let (w, h) = (480i64, 300i64);
    let mut c = Canvas::new(2 * h as usize, 2 * w as usize);
    let stage = [BLUE, GREEN, RED];
    let per_stage = |rows: &[Map<String, Value>], key: &str, smooth_it: bool| -> Vec<Series> {
        (0..3)
            .map(|s| {
                let p = column(rows, &format!("{key}{}", s + 1));
                Series {
                    colour: stage[s],
                    points: if smooth_it { smooth(&p) } else { p },
                }
            })
            .collect()
    };
    panel(
        &mut c,
        0,
        0,
        w,
        h,
        &per_stage(train, "loss", true),
        true,
        None,
    );
    let mut val_loss = per_stage(val, "loss", false);
    val_loss.push(Series {
        colour: BLACK,
        points: column(val, "loss"),
    });
    panel(&mut c, w, 0, w, h, &val_loss, true, None);
    panel(
        &mut c,
        0,
        h,
        w,
        h,
        &per_stage(val, "abs_iv", false),
        true,
        None,
    );
    let mut rates: Vec<Series> = (0..3)
        .map(|s| Series {
            colour: LIGHT[s],
            points: column(val, &format!("coverage{}", s + 1)),
        })
        .collect();
    rates.push(Series {
        colour: ORANGE,
        points: column(val, "thres2_iv"),
    });
    rates.push(Series {
        colour: PURPLE,
        points: column(val, "thres8_iv"),
    });
    panel(&mut c, w, h, w, h, &rates, false, Some((0.0, 1.0)));
    c.pic
}

/// Redraws `{out}/curves.png` from the run's logs.
pub fn write_curves(out: &Path) -> Result<()> {
    let train = read_rows(&out.join("train.jsonl"))?;
    let val = read_rows(&out.join("val.jsonl"))?;
    draw_curves(&train, &val).write_png(&out.join("curves.png"))
}
