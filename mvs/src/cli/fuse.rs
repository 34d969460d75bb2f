//! `lamvs fuse OUT --scene SCENE --method dypcd_dtu|dypcd`: depth filtering
//! and fusion (SPEC §9) of the per-view files `lamvs infer` wrote under
//! `OUT/<scene>/`, into masks, one PLY and a picture of the cloud.

use crate::check::{outputs_apart, places_in, Place};
use crate::cli::progress_bar as progress;
use crate::cli::DepthLineArgs;
use crate::error::{MvsError, Result};
use crate::fusion::{
    abs_scales, describe_thresholds, fuse_scene, ply_name, AbsScale, FusionConfig, FusionPaths,
    Method,
};
use crate::infer::outputs::settings_key;
use crate::io::lock::{lock_output, LockMode};
use crate::io::{path_text, path_text_opt};
use crate::render::render_from_view;
use clap::{Args, ValueEnum};
use serde_json::json;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum MethodArg {
    /// SPEC §9.2 (DTU, the paper's "FL" filter): absolute depth thresholds
    /// 0.25·(l−1) mm and the source-confidence term.
    #[value(name = "dypcd_dtu")]
    DypcdDtu,
    /// SPEC §9.3 (Tanks and Temples): relative depth thresholds l/1300.
    Dypcd,
}

/// Parses a positive number or a fraction `a/b` (e.g. `1/1300`).
pub fn parse_fraction(text: &str) -> std::result::Result<f64, String> {
    let value = match text.split_once('/') {
        Some((a, b)) => {
            let a: f64 = a
                .trim()
                .parse()
                .map_err(|_| format!("bad numerator in `{text}`"))?;
            let b: f64 = b
                .trim()
                .parse()
                .map_err(|_| format!("bad denominator in `{text}`"))?;
            a / b
        }
        None => text
            .trim()
            .parse()
            .map_err(|_| format!("expected a number, got `{text}`"))?,
    };
    if value > 0.0 && value.is_finite() {
        Ok(value)
    } else {
        Err(format!("expected a positive number, got `{text}`"))
    }
}

/// The filter options of `lamvs fuse`, shared with `lamvs reconstruct`
/// (flattened into both).
#[derive(Args, Debug, Clone)]
pub struct FilterOptions {
    /// Filter.
    #[arg(long, value_enum, default_value = "dypcd_dtu")]
    pub method: MethodArg,
    /// Photometric thresholds on the stage-1, stage-2 and final confidence (strict >).
    #[arg(long, num_args = 3, value_names = ["STAGE1", "STAGE2", "FINAL"], default_values_t = [0.1, 0.15, 0.5])]
    pub conf: Vec<f64>,
    /// dypcd: reprojection distance bound per level l is l * DIST_BASE pixels.
    #[arg(long, default_value = "0.25", value_parser = parse_fraction)]
    pub dist_base: f64,
    /// dypcd: relative depth bound per level l is l * REL_DIFF_BASE (a number or a/b).
    #[arg(long, default_value = "1/1300", value_parser = parse_fraction)]
    pub rel_diff_base: f64,
    /// dypcd_dtu: absolute depth bound per level l is ABS_DIFF_BASE * (l - 1) * s,
    /// in millimetres at DTU's interval 2.65 mm.
    #[arg(long, default_value = "0.25", value_parser = parse_fraction)]
    pub abs_diff_base: f64,
    /// dypcd_dtu: the scale s of the absolute bounds [default: per reference view
    /// interval' / 2.65, interval' from the scene's cams depth line (SPEC §8.2), so 1 on
    /// DTU; 2.4e-4 .. 3.5e-4 on the Middlebury temple, which is in metres].
    #[arg(long, value_parser = parse_fraction)]
    pub abs_scale: Option<f64>,
    /// dypcd_dtu: source-confidence bound (strict >).
    #[arg(long, default_value_t = 0.15)]
    pub src_conf: f64,
}

impl FilterOptions {
    /// The library configuration of these options, with the §8.2 interval
    /// rule's `L` and scale (those of the inference), validated.
    pub fn config(&self, num_depth: usize, interval_scale: f64) -> Result<FusionConfig> {
        let method = match self.method {
            MethodArg::DypcdDtu => Method::DypcdDtu,
            MethodArg::Dypcd => Method::Dypcd,
        };
        let mut c = FusionConfig::new(method);
        c.conf = match self.conf.as_slice() {
            &[a, b, f] => [a, b, f],
            other => {
                return Err(MvsError::invalid(
                    "--conf",
                    format!("expected 3 values, got {}", other.len()),
                ))
            }
        };
        c.dist_base = self.dist_base;
        c.rel_diff_base = self.rel_diff_base;
        c.abs_diff_base = self.abs_diff_base;
        c.abs_scale = self.abs_scale;
        c.src_conf = self.src_conf;
        c.num_depth = num_depth;
        c.interval_scale = interval_scale;
        c.validate()?;
        Ok(c)
    }
}

/// Arguments of `lamvs fuse`.
#[derive(Args, Debug, Clone)]
pub struct FuseArgs {
    /// Output root of `lamvs infer`: reads OUT/<scene>/{depth_est,confidence,cams,images}/
    /// of the views whose completion marker OUT/<scene>/done/{id}.json carries the
    /// settings key of OUT/<scene>/infer.json (others are skipped and listed; depth maps
    /// of another tool in this layout, with neither infer.json nor done/, are read as
    /// they are), and
    /// writes OUT/<scene>/mask/{id}_{photo,geo,final}.png, OUT/<scene>/render/{id}.png,
    /// OUT/<scene>/fuse.json and the cloud OUT/mvsnet{NNN}_l3.ply (dypcd_dtu on a
    /// scene folder scanNNN) or OUT/<scene>.ply.
    pub out: PathBuf,
    /// The input scene folder (MVSNet test layout): its name is <scene>; pair.txt
    /// (every listed source is used) and cams/ depth lines (dypcd_dtu's interval) come
    /// from here.
    #[arg(long)]
    pub scene: PathBuf,
    #[command(flatten)]
    pub filter: FilterOptions,
    /// Pair file [default: SCENE/pair.txt].
    #[arg(long)]
    pub pair: Option<PathBuf>,
    #[command(flatten)]
    pub depth_line: DepthLineArgs,
    /// Reference view whose camera the picture of the cloud is taken from [default:
    /// the first reference of pair.txt].
    #[arg(long)]
    pub render_view: Option<usize>,
    /// Splat radius of the picture, pixels (a (2r+1)^2 square per point; clamped to the
    /// picture's diagonal; the time is the same for any radius).
    #[arg(long, default_value_t = 1)]
    pub splat: usize,
    /// Do not write the picture.
    #[arg(long)]
    pub no_render: bool,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

impl FuseArgs {
    /// The library configuration these arguments describe.
    pub fn config(&self) -> Result<FusionConfig> {
        self.filter
            .config(self.depth_line.num_depth, self.depth_line.interval_scale)
    }
}

/// `", splat clamped to R"` when the radius asked for was larger than the
/// picture's diagonal (`fuse`, `render`).
pub fn splat_note(asked: usize, used: usize) -> String {
    if asked > used {
        format!(", splat {asked} clamped to the picture diagonal {used}")
    } else {
        String::new()
    }
}

/// Runs `lamvs fuse`.
pub fn run(args: &FuseArgs) -> Result<()> {
    let config = args.config()?;
    let mut paths = FusionPaths::new(&args.out, &args.scene);
    if let Some(p) = &args.pair {
        paths.pair = p.clone();
    }
    // Fuse reads infer's maps under OUT/<scene>/ and writes beside them: only
    // a written file that is a read one is refused (e.g. --scene OUT/<scene>
    // keeps working, its cams/ are only read).
    let view_dir = paths.view_dir();
    let mut inputs = places_in(
        "OUT",
        &view_dir,
        &["depth_est", "confidence", "cams", "images"],
    );
    inputs.push(Place::new("--scene", paths.scene_dir.join("cams")));
    inputs.push(Place::new("--pair", &paths.pair));
    let mut outputs = places_in("OUT", &view_dir, &["mask", "fuse.json"]);
    outputs.push(Place::new(
        "OUT",
        paths.out.join(ply_name(&paths.scene, config.method)),
    ));
    if !args.no_render {
        outputs.push(Place::new("OUT", view_dir.join("render")));
    }
    outputs_apart(&inputs, &outputs)?;
    // One run at a time writes OUT (infer, fuse, eval depth, ...); a missing
    // OUT is fusion's error below, not created here.
    let _lock = match args.out.is_dir() {
        true => Some(lock_output(
            "OUT",
            &args.out,
            "lamvs fuse",
            LockMode::Exclusive,
        )?),
        false => None,
    };
    let pair = crate::io::pair::read_pair(&paths.pair)?;
    let refs: Vec<usize> = pair
        .entries
        .iter()
        .filter(|e| !e.sources.is_empty())
        .map(|e| e.ref_id)
        .collect();
    // The picture's view is checked before anything is written (it used to
    // fail after the PLY).
    if let (Some(id), false) = (args.render_view, args.no_render) {
        if !refs.contains(&id) {
            let shown: Vec<String> = refs.iter().take(20).map(|r| r.to_string()).collect();
            return Err(MvsError::invalid(
                "--render-view",
                format!(
                    "view {id} is not a reference view of {} (reference views: {}{})",
                    paths.pair.display(),
                    shown.join(", "),
                    if refs.len() > 20 { ", …" } else { "" }
                ),
            ));
        }
    }
    let scales = match config.method {
        Method::DypcdDtu => abs_scales(&config, &paths.scene_dir, &refs)?,
        Method::Dypcd => AbsScale {
            per_view: Default::default(),
            overridden: false,
        },
    };
    println!(
        "fuse {} ({}) with {}: {} reference views",
        paths.view_dir().display(),
        paths.pair.display(),
        config.method.name(),
        refs.len()
    );
    for line in describe_thresholds(&config, &scales) {
        println!("  {line}");
    }
    let bar = progress(
        refs.len() as u64,
        args.quiet,
        "{msg} [{bar:40}] {pos}/{len} views, {elapsed} elapsed, eta {eta}",
    );
    bar.set_message("fuse");
    let start = Instant::now();
    let report = fuse_scene(&paths, &config, &|| bar.inc(1))?;
    bar.finish_and_clear();
    let seconds = start.elapsed().as_secs_f64();
    for line in report.skipped_lines() {
        println!("{line}");
    }
    let pixels: usize = report.views.iter().map(|v| v.pixels).sum();
    let photo: usize = report.views.iter().map(|v| v.photo).sum();
    let geo: usize = report.views.iter().map(|v| v.geo).sum();
    println!(
        "{} views, {} pixels: photometric {:.1} %, geometric {:.1} %, kept {} points ({:.1} %) in {:.2} s",
        report.views.len(),
        pixels,
        100.0 * photo as f64 / pixels as f64,
        100.0 * geo as f64 / pixels as f64,
        report.cloud.points.len(),
        100.0 * report.cloud.points.len() as f64 / pixels as f64,
        seconds
    );
    println!("wrote {}", report.ply.display());
    println!(
        "wrote {}/mask/{{id}}_{{photo,geo,final}}.png",
        paths.view_dir().display()
    );
    let mut render_path = None;
    if !args.no_render {
        let id = args.render_view.unwrap_or(report.refs[0]);
        let (picture, drawn) = render_from_view(&report.cloud, &paths.view_dir(), id, args.splat)?;
        let path = paths.view_dir().join("render").join(format!("{id:08}.png"));
        picture.write_png(&path)?;
        println!(
            "wrote {} (the cloud from view {id}'s camera, {} points in view, {} pixels painted{})",
            path.display(),
            drawn.landed,
            drawn.painted,
            splat_note(args.splat, drawn.splat)
        );
        render_path = Some(path);
    }
    let summary = json!({
        "method": config.method.name(),
        "scene": paths.scene,
        "pair": path_text(&paths.pair),
        "conf": config.conf,
        "dist_base": config.dist_base,
        "rel_diff_base": config.rel_diff_base,
        "abs_diff_base": config.abs_diff_base,
        "src_conf": config.src_conf,
        "abs_scale_overridden": scales.overridden,
        "thresholds": describe_thresholds(&config, &scales),
        "ply": path_text(&report.ply),
        "render": path_text_opt(render_path.as_deref()),
        "points": report.cloud.points.len(),
        "seconds": seconds,
        "settings_key": settings_key(&report.run),
        "skipped": report.skipped.iter().map(|v| json!({"id": v.id, "reason": v.reason}))
            .collect::<Vec<_>>(),
        "dropped_sources": report.dropped_sources.iter().map(|d| json!({
            "reference": d.reference, "source": d.source, "reason": d.reason,
        })).collect::<Vec<_>>(),
        "views": report.views.iter().map(|v| json!({
            "id": v.id, "sources": v.sources, "pixels": v.pixels, "photo": v.photo,
            "geo": v.geo, "points": v.points, "abs_scale": v.abs_scale,
        })).collect::<Vec<_>>(),
    });
    let json_path = paths.view_dir().join("fuse.json");
    crate::io::write_atomic(
        &json_path,
        format!(
            "{}\n",
            serde_json::to_string_pretty(&summary).unwrap_or_default()
        )
        .as_bytes(),
    )?;
    println!("wrote {}", json_path.display());
    Ok(())
}
