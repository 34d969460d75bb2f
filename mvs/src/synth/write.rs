//! Writes a synthetic dataset in the three layouts.
//!
//! ```text
//! OUT/synth.txt                                       the parameters used
//! OUT/synth.complete                                  completion marker (written last)
//! OUT/dtu/Cameras/pair.txt                            scores of scan1 (shared, like DTU)
//! OUT/dtu/Cameras/train/{v:08}_cam.txt                K at ¼ image size, `depth_min interval`
//! OUT/dtu/Rectified/scanK_train/rect_{v+1:03}_{l}_r5000.png   H × W, lights l = 0…6
//! OUT/dtu/Depths_raw/scanK/depth_map_{v:04}.pfm       Hf × Wf exact depth (0 = no surface)
//! OUT/dtu/Depths_raw/scanK/depth_visual_{v:04}.png    Hf × Wf, 255 = valid depth in range
//! OUT/dtu/scans.txt                                   scan1 … scanK
//! OUT/test/scanK/{images/{v:08}.png|jpg, cams/{v:08}_cam.txt, pair.txt}
//! OUT/test/scanK/depth_gt/{v:08}.pfm, {v:08}_mask.png H × W exact depth and mask
//! OUT/test/scanK/gt_points.ply                       GT surface samples (gt_cloud.rs)
//! OUT/blended/scanK/{blended_images/{v:08}.jpg, cams/{v:08}_cam.txt, cams/pair.txt,
//!                    rendered_depth_maps/{v:08}.pfm}   depth 0 where invalid
//! ```
//!
//! DTU full-resolution geometry: DTU's GT is 1600 × 1200 and the loader
//! halves it (`in[2i, 2j]`) and centre-crops 640 × 512. For `H × W` images
//! the GT is rendered at `Hf × Wf = 2 (H + 2 m_y) × 2 (W + 2 m_x)` with
//! `m_y = round(44 H / 512)`, `m_x = round(80 W / 640)` and intrinsics
//! [`SynthScene::dtu_full_intrinsic`], so the unmodified DTU pipeline returns
//! exactly the depth of the image pixels' own rays (512 × 640 → 1200 × 1600,
//! as in DTU; 64 × 80 → 152 × 200).
//!
//! Depth lines: DTU layout `depth_min interval` (2 values, like DTU);
//! test and BlendedMVS layouts `depth_min interval num depth_max` with
//! `depth_max = depth_min + num · interval`. Valid (masked-in) pixels are those
//! with a surface at depth in `[depth_min, depth_min + (num − 1) · interval · 1.06]`,
//! the span of the loaders' hypothesis list.

use super::score::view_selection;
use super::{SynthConfig, SynthScene, TEST_LIGHT};
use crate::data::lists::write_list;
use crate::error::{MvsError, Result};
use crate::io::cam::{write_cam, CamFile, DepthLine};
use crate::io::image::{write_gray, write_rgb8, GrayImage};
use crate::io::pair::write_pair;
use crate::io::pfm::write_pfm;
use crate::io::{record_writes, write_atomic};
use nalgebra::Matrix3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::Path;
use tensor::Tensor;

/// Number of `on_step` calls [`generate`] makes: one per view and one per
/// scene's view-selection scoring.
pub fn total_steps(config: &SynthConfig) -> u64 {
    (config.scenes * (config.views + 1)) as u64
}

/// 8-bit RGB of a `[0, 1]` image, with optional Gaussian noise (σ in
/// levels, Box–Muller on ChaCha8 seeded per image), rounded to nearest.
pub(crate) fn quantise(rgb: &[f64], noise: f64, seed: u64) -> Vec<u8> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rgb.iter()
        .map(|&v| {
            let n = if noise > 0.0 {
                let (u1, u2): (f64, f64) = (rng.gen_range(f64::EPSILON..1.0), rng.gen());
                noise * (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
            } else {
                0.0
            };
            (v * 255.0 + n).round().clamp(0.0, 255.0) as u8
        })
        .collect()
}

/// The noise seed of image (scene `k`, view `v`, light `l`) of a dataset with master `seed`.
pub(crate) fn image_noise_seed(seed: u64, k: usize, v: usize, l: usize) -> u64 {
    seed ^ ((k as u64) << 40) ^ ((v as u64) << 8) ^ l as u64
}

fn depth_tensor(depth: &[f64], height: usize, width: usize) -> Result<Tensor> {
    Ok(Tensor::from_vec(
        &[height, width],
        depth.iter().map(|&d| d as f32).collect(),
    )?)
}

fn mask_image(
    scene: &SynthScene,
    view: usize,
    depth: &[f64],
    height: usize,
    width: usize,
) -> GrayImage {
    GrayImage {
        height,
        width,
        data: depth
            .iter()
            .map(|&d| {
                if d > 0.0 && scene.in_view_range(view, d) {
                    255
                } else {
                    0
                }
            })
            .collect(),
    }
}

fn scale_rows(k: &Matrix3<f64>, a: f64) -> Matrix3<f64> {
    let mut out = *k;
    for c in 0..3 {
        out[(0, c)] *= a;
        out[(1, c)] *= a;
    }
    out
}

/// Generates `config.scenes` scenes under `out`, calling `on_step` after
/// each view (see [`total_steps`]). Returns the scene names.
///
/// A completion marker `OUT/synth.complete` (JSON: the scene names and every
/// file written, relative to `OUT`) is removed first and written last, so a
/// folder without it is a half-written set ([`is_complete`]). Before writing,
/// the files a previous complete run listed are removed, so an overwrite
/// with fewer views or scenes leaves no old file mixed with the new ones.
pub fn generate(
    config: &SynthConfig,
    out: &Path,
    on_step: &(dyn Fn() + Sync),
) -> Result<Vec<String>> {
    config.validate()?;
    remove_previous_set(out)?;
    let (names, written) = record_writes(|| write_layouts(config, out, on_step));
    let names = names?;
    let files: Vec<String> = written
        .iter()
        .filter_map(|p| p.strip_prefix(out).ok())
        .map(crate::io::path_text)
        .collect();
    let marker = serde_json::json!({ "scenes": names, "files": files });
    write_atomic(
        &out.join(COMPLETE_MARKER),
        format!("{marker:#}\n").as_bytes(),
    )?;
    Ok(names)
}

/// The completion marker of a synthetic dataset folder.
pub const COMPLETE_MARKER: &str = "synth.complete";

/// `true` when `out` holds a synthetic dataset whose generation finished
/// (its [`COMPLETE_MARKER`] exists); a folder with `synth.txt` but no marker
/// was interrupted and is redone by the next [`generate`].
pub fn is_complete(out: &Path) -> bool {
    out.join(COMPLETE_MARKER).is_file()
}

/// Removes the marker and the files the previous complete run listed in it
/// (only relative paths inside `out`; a missing file is fine).
fn remove_previous_set(out: &Path) -> Result<()> {
    let marker = out.join(COMPLETE_MARKER);
    if !marker.is_file() {
        return Ok(());
    }
    let text = crate::io::read_text(&marker)?;
    let json: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| MvsError::parse(&marker, "json", format!("not a synth marker: {e}")))?;
    std::fs::remove_file(&marker).map_err(|e| MvsError::io(&marker, "removing", e))?;
    let files = json["files"].as_array().map(Vec::as_slice).unwrap_or(&[]);
    for rel in files.iter().filter_map(|f| f.as_str()).map(Path::new) {
        let inside = rel
            .components()
            .all(|c| matches!(c, std::path::Component::Normal(_)));
        if inside {
            let _ = std::fs::remove_file(out.join(rel));
        }
    }
    Ok(())
}

/// Writes every layout's files (see the module doc); the scene names.
fn write_layouts(
    config: &SynthConfig,
    out: &Path,
    on_step: &(dyn Fn() + Sync),
) -> Result<Vec<String>> {
    let names: Vec<String> = (1..=config.scenes).map(|k| format!("scan{k}")).collect();
    let (dtu, test, blended) = (out.join("dtu"), out.join("test"), out.join("blended"));

    for (k, name) in names.iter().enumerate() {
        let scene = SynthScene::build(config, k)?;
        let pair = view_selection(&scene, config.score_points);
        on_step();
        if config.layouts.dtu && k == 0 {
            write_pair(&dtu.join("Cameras").join("pair.txt"), &pair)?;
        }
        if config.layouts.test {
            write_pair(&test.join(name).join("pair.txt"), &pair)?;
        }
        if config.layouts.blended {
            write_pair(&blended.join(name).join("cams").join("pair.txt"), &pair)?;
        }
        let lights_used: Vec<usize> = if config.layouts.dtu {
            (0..7).collect()
        } else {
            vec![TEST_LIGHT]
        };
        let light_params: Vec<_> = lights_used.iter().map(|&l| scene.lights[l]).collect();
        let (h, w) = (scene.height, scene.width);
        for v in 0..scene.cameras.len() {
            let cam = &scene.cameras[v];
            let (depth_min, interval) = scene.depth_lines[v];
            let long_line = DepthLine {
                depth_min,
                interval,
                num: Some(config.num_depth as f64),
                depth_max: Some(depth_min + config.num_depth as f64 * interval),
            };
            let short_line = DepthLine {
                depth_min,
                interval,
                num: None,
                depth_max: None,
            };
            let colours = scene.render_colour(v, &light_params)?;
            let image = |l: usize| -> Vec<u8> {
                let i = lights_used
                    .iter()
                    .position(|&x| x == l)
                    .expect("the light was rendered");
                let seed = image_noise_seed(config.seed, k, v, l);
                scene.responses[v].apply(&colours[i], h, w, config.noise, seed)
            };
            let depth = scene.render_depth(v, &cam.intrinsic, h, w)?;
            if config.layouts.dtu {
                for &l in &lights_used {
                    let path = dtu
                        .join("Rectified")
                        .join(format!("{name}_train"))
                        .join(format!("rect_{:03}_{l}_r5000.png", v + 1));
                    write_rgb8(&path, h, w, &image(l))?;
                }
                if k == 0 {
                    let cam_file = CamFile {
                        extrinsic: cam.extrinsic,
                        intrinsic: scale_rows(&cam.intrinsic, 0.25),
                        depth: Some(short_line),
                    };
                    write_cam(
                        &dtu.join("Cameras")
                            .join("train")
                            .join(format!("{v:08}_cam.txt")),
                        &cam_file,
                    )?;
                }
                let (hf, wf, _, _) = scene.dtu_full_geometry();
                let full = scene.render_depth(v, &scene.dtu_full_intrinsic(v)?, hf, wf)?;
                let dir = dtu.join("Depths_raw").join(name);
                write_pfm(
                    &dir.join(format!("depth_map_{v:04}.pfm")),
                    &depth_tensor(&full, hf, wf)?,
                )?;
                write_gray(
                    &dir.join(format!("depth_visual_{v:04}.png")),
                    &mask_image(&scene, v, &full, hf, wf),
                )?;
            }
            let cam_file = CamFile {
                extrinsic: cam.extrinsic,
                intrinsic: cam.intrinsic,
                depth: Some(long_line),
            };
            if config.layouts.test {
                let dir = test.join(name);
                let ext = config.test_image_format.extension();
                write_rgb8(
                    &dir.join("images").join(format!("{v:08}.{ext}")),
                    h,
                    w,
                    &image(TEST_LIGHT),
                )?;
                write_cam(&dir.join("cams").join(format!("{v:08}_cam.txt")), &cam_file)?;
                write_pfm(
                    &dir.join("depth_gt").join(format!("{v:08}.pfm")),
                    &depth_tensor(&depth, h, w)?,
                )?;
                write_gray(
                    &dir.join("depth_gt").join(format!("{v:08}_mask.png")),
                    &mask_image(&scene, v, &depth, h, w),
                )?;
            }
            if config.layouts.blended {
                let dir = blended.join(name);
                write_rgb8(
                    &dir.join("blended_images").join(format!("{v:08}.jpg")),
                    h,
                    w,
                    &image(TEST_LIGHT),
                )?;
                write_cam(&dir.join("cams").join(format!("{v:08}_cam.txt")), &cam_file)?;
                let valid: Vec<f64> = depth
                    .iter()
                    .map(|&d| {
                        if d > 0.0 && scene.in_view_range(v, d) {
                            d
                        } else {
                            0.0
                        }
                    })
                    .collect();
                write_pfm(
                    &dir.join("rendered_depth_maps").join(format!("{v:08}.pfm")),
                    &depth_tensor(&valid, h, w)?,
                )?;
            }
            on_step();
        }
        if config.layouts.test {
            super::gt_cloud::write_gt_points(
                &scene,
                config,
                &test.join(name).join("gt_points.ply"),
            )?;
        }
    }
    if config.layouts.dtu {
        write_list(&dtu.join("scans.txt"), &names)?;
    }
    if config.layouts.test {
        write_list(&test.join("scenes.txt"), &names)?;
    }
    if config.layouts.blended {
        write_list(&blended.join("scenes.txt"), &names)?;
    }
    write_atomic(&out.join("synth.txt"), format!("{config:#?}\n").as_bytes())?;
    Ok(names)
}
