//! Studio scenes: turntable photographs of one object, as real captures
//! like the Middlebury temple look — a single sculpture of plain, weakly
//! textured material (plaster, clay, stone) whose appearance comes mostly
//! from shading, standing on a dark or uniform ground or in a black void,
//! seen from one ring of cameras all around it.
//!
//! The rich corpus lacks exactly this: its objects carry strong procedural
//! or photographic texture and its backgrounds are mostly textured, so a
//! model trained on it meets little of the low-texture, shading-driven
//! matching and the unsupervised dark surround that real turntable scans
//! are made of. [`SynthConfig::studio`] mixes a share of these scenes into
//! any staged corpus (`lamvs synth --studio`, `lamvs train --synth-studio`).
//!
//! Geometry (y points down, the ground plane is `y = g`): a plinth (box or
//! drum) on the ground, a body stacked on it — a ring of columns under a
//! roof slab or cone (temple-like), a bust of a sphere on a drum, a stack of
//! 2–4 blocks, or a torus / cone / cuboid figure — all inside the object box
//! `[−R, R]³`. Every part shares one material; its texture contrast is
//! 0.04–0.3 of the default and its colour variation at most a quarter.
//!
//! Seeding: as every staged scene — the decision "studio or not", the
//! cameras, ground and lights depend on the master seed alone, the
//! sculpture on `(seed, scene index)`.

use super::geometry::Shape;
use super::stage::{intrinsics, pick_texture, Rig, Stage};
use super::texture::Texture;
use super::{look_at, CamFile, Light, Material, Object, SynthConfig};
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;

/// `true` if master seed `config.seed` gives a studio scene: a draw of
/// probability [`SynthConfig::studio`] from an RNG of its own, so a share of
/// 0 leaves every other scene exactly as before.
pub fn chosen(config: &SynthConfig) -> bool {
    if config.studio <= 0.0 {
        return false;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed ^ 0x57D1_0000_0000_0003);
    rng.gen_bool(config.studio.clamp(0.0, 1.0))
}

/// The stage of a studio scene: the camera ring, the ground (or none), the
/// object box and seven lights.
pub fn build_stage(config: &SynthConfig) -> Stage {
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed ^ 0x57D1_0000_0000_0004);
    let (h, w, n) = (config.height, config.width, config.views);
    let scale = if config.scale_range > 1.0 {
        config.scale_range.powf(rng.gen_range(-1.0..1.0))
    } else {
        1.0
    };
    let d = config.distance * scale;
    let f_rel = rng.gen_range(1.8..2.6);
    // The object fills about 40-80 % of the image width.
    let r_obj = d / rng.gen_range(5.0..9.0);
    let latitude = rng.gen_range(10.0..50.0f64);
    let phase = rng.gen_range(0.0..360.0);
    let cameras = (0..n)
        .map(|i| {
            let az = (phase + 360.0 * i as f64 / n as f64 + rng.gen_range(-2.0..2.0)).to_radians();
            let el = (latitude + rng.gen_range(-3.0..3.0)).to_radians();
            // y is down: the ring above the object has negative y.
            let center = Vector3::new(az.sin() * el.cos(), -el.sin(), -az.cos() * el.cos())
                * (d * rng.gen_range(0.97..1.03));
            let target = Vector3::new(rng.gen(), rng.gen(), rng.gen()) * (0.05 * r_obj);
            let rotation = look_at(center, target, Vector3::new(0.0, 1.0, 0.0));
            CamFile::from_pose(
                &rotation,
                &-(rotation * center),
                intrinsics(&mut rng, f_rel, h, w),
            )
        })
        .collect::<Vec<_>>();
    let pixel = d / (f_rel * w as f64);
    let ground = 0.9 * r_obj;
    let mut background = Vec::new();
    match rng.gen_range(0..20) {
        // A black void (unsupervised, as the temple's dark surround).
        0..=8 => {}
        // A dark, nearly uniform ground disc.
        9..=15 => {
            let texture = pick_texture(&mut rng, pixel, 0.0, true);
            background.push(ground_disc(&mut rng, ground, r_obj, texture));
        }
        // A uniform grey ground disc.
        _ => {
            let v = rng.gen_range(0.25..0.6);
            let mut t = Texture::procedural(rng.gen(), rng.gen_range(2.0..4.0) * pixel, 5, [v; 3]);
            t.contrast = rng.gen_range(0.03..0.12);
            t.chroma = 0.02;
            background.push(ground_disc(&mut rng, ground, r_obj, t));
        }
    }
    // Lights: a strong key from above at an azimuth that swings with the
    // light index, low ambient, a weak fill: the object reads by its shading.
    let key_azimuth = rng.gen_range(0.0..360.0f64);
    let lights = (0..7)
        .map(|l| {
            let a = (key_azimuth + 40.0 * l as f64 + rng.gen_range(-10.0..10.0)).to_radians();
            let e = rng.gen_range(25.0..65.0f64).to_radians();
            Light {
                direction: Vector3::new(a.sin() * e.cos(), -e.sin(), a.cos() * e.cos()),
                ambient: rng.gen_range(0.08..0.25),
                diffuse: rng.gen_range(0.65..1.0),
                fill_direction: super::stage::unit(&mut rng),
                fill: rng.gen_range(0.0..0.25),
            }
        })
        .collect();
    Stage {
        rig: Rig::Ring,
        cameras,
        background,
        object_box: (Vector3::zeros(), Vector3::new(1.0, 1.0, 1.0) * r_obj),
        occluder_box: None,
        distance: d,
        lights,
    }
}

fn ground_disc(rng: &mut ChaCha8Rng, ground: f64, r_obj: f64, texture: Texture) -> Object {
    Object {
        shape: Shape::Disc {
            center: Vector3::new(0.0, ground, 0.0),
            normal: Vector3::new(0.0, -1.0, 0.0),
            radius: rng.gen_range(1.4..2.4) * r_obj,
        },
        texture,
        material: Material::MATTE,
    }
}

/// Up (y is down).
const UP: Vector3<f64> = Vector3::new(0.0, -1.0, 0.0);

/// An upright cylinder from height `bottom` (a y value) up by `height`.
fn column(x: f64, z: f64, bottom: f64, height: f64, radius: f64) -> Shape {
    Shape::Cylinder {
        center: Vector3::new(x, bottom - height / 2.0, z),
        axis: UP,
        half_height: height / 2.0,
        radius,
    }
}

/// An axis-aligned (then turned about the vertical by `yaw`) box from height
/// `bottom` up by `2 · half.y`.
fn block(x: f64, z: f64, bottom: f64, half: Vector3<f64>, yaw: f64) -> Shape {
    Shape::Cuboid {
        center: Vector3::new(x, bottom - half.y, z),
        axes: super::rodrigues(UP * yaw),
        half,
    }
}

/// The sculpture of scene `index` on `stage` (see the module docs).
pub fn populate(config: &SynthConfig, stage: &Stage, index: usize) -> Vec<Object> {
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed ^ (0x57D1_0B1E_0000_0000 + index as u64));
    let r = stage.object_box.1.x;
    let ground = 0.9 * r;
    let mut parts = Vec::new();
    // Plinth.
    let plinth = rng.gen_range(0.06..0.2) * r;
    let width = rng.gen_range(0.55..0.85) * r;
    let yaw = rng.gen_range(0.0..PI);
    if rng.gen_bool(0.5) {
        parts.push(block(
            0.0,
            0.0,
            ground,
            Vector3::new(width, plinth / 2.0, width * rng.gen_range(0.6..1.0)),
            yaw,
        ));
    } else {
        parts.push(column(0.0, 0.0, ground, plinth, width));
    }
    let floor = ground - plinth;
    // The room above the plinth: up to y = -0.9 R.
    let room = floor + 0.9 * r;
    match rng.gen_range(0..4) {
        0 => {
            // Temple: a ring of columns under a slab or a cone.
            let count = rng.gen_range(4..=10);
            let ring = rng.gen_range(0.5..0.85) * width;
            let height = rng.gen_range(0.45..0.75) * room;
            let radius = rng.gen_range(0.05..0.12) * r;
            let phase = rng.gen_range(0.0..2.0 * PI);
            for i in 0..count {
                let a = phase + 2.0 * PI * i as f64 / count as f64;
                parts.push(column(
                    ring * a.cos(),
                    ring * a.sin(),
                    floor,
                    height,
                    radius,
                ));
            }
            let top = floor - height;
            if rng.gen_bool(0.5) {
                let slab = rng.gen_range(0.06..0.15) * r;
                parts.push(column(0.0, 0.0, top, slab, ring + 2.0 * radius));
                let cone_h = (room - height - slab).max(0.0) * rng.gen_range(0.3..0.9);
                if cone_h > 0.05 * r {
                    parts.push(Shape::Cone {
                        base: Vector3::new(0.0, top - slab, 0.0),
                        axis: UP,
                        height: cone_h,
                        radius: ring + radius,
                    });
                }
            } else {
                let slab = Vector3::new(
                    ring + 2.0 * radius,
                    rng.gen_range(0.04..0.08) * r,
                    ring + 2.0 * radius,
                );
                parts.push(block(0.0, 0.0, top, slab, yaw));
            }
        }
        1 => {
            // Bust: a sphere on a drum.
            let drum = rng.gen_range(0.2..0.4) * room;
            let drum_r = rng.gen_range(0.2..0.45) * width;
            parts.push(column(0.0, 0.0, floor, drum, drum_r));
            let ball = ((room - drum) / 2.0).min(width) * rng.gen_range(0.6..1.0);
            parts.push(Shape::Sphere {
                center: Vector3::new(0.0, floor - drum - ball, 0.0),
                radius: ball,
            });
        }
        2 => {
            // A stack of blocks, each smaller and turned.
            let mut bottom = floor;
            let mut size = width * rng.gen_range(0.6..0.9);
            for _ in 0..rng.gen_range(2..=4) {
                let half_h = (rng.gen_range(0.1..0.25) * room).min((bottom + 0.9 * r) / 2.0);
                if half_h <= 0.02 * r {
                    break;
                }
                let half = Vector3::new(size, half_h, size * rng.gen_range(0.5..1.0));
                parts.push(block(
                    rng.gen_range(-0.1..0.1) * r,
                    rng.gen_range(-0.1..0.1) * r,
                    bottom,
                    half,
                    rng.gen_range(0.0..PI),
                ));
                bottom -= 2.0 * half_h;
                size *= rng.gen_range(0.55..0.85);
            }
        }
        _ => {
            // A figure: an upright cone, a standing torus or a tall block.
            let height = rng.gen_range(0.5..0.95) * room;
            match rng.gen_range(0..3) {
                0 => parts.push(Shape::Cone {
                    base: Vector3::new(0.0, floor, 0.0),
                    axis: UP,
                    height,
                    radius: rng.gen_range(0.4..0.9) * width,
                }),
                1 => {
                    let major = (height / 2.0).min(width) * rng.gen_range(0.65..0.8);
                    let minor = rng.gen_range(0.2..0.35) * major;
                    parts.push(Shape::Torus {
                        center: Vector3::new(0.0, floor - major - minor, 0.0),
                        // The torus' symmetry axis horizontal: it stands on its rim.
                        axes: super::rodrigues(Vector3::new(PI / 2.0, 0.0, 0.0))
                            * super::rodrigues(Vector3::new(0.0, 0.0, rng.gen_range(0.0..PI))),
                        major,
                        minor,
                    });
                }
                _ => parts.push(block(
                    0.0,
                    0.0,
                    floor,
                    Vector3::new(0.35 * width, height / 2.0, 0.25 * width),
                    rng.gen_range(0.0..PI),
                )),
            }
        }
    }
    // One plain material for the whole sculpture.
    let cam = &stage.cameras[0];
    let pixel = stage.distance / cam.intrinsic[(0, 0)];
    let v = rng.gen_range(0.5..0.95);
    let tint = [v, v * rng.gen_range(0.9..1.05), v * rng.gen_range(0.8..1.0)];
    let mut texture = Texture::procedural(rng.gen(), rng.gen_range(1.5..4.0) * pixel, 5, tint);
    texture.contrast = rng.gen_range(0.04..0.3);
    texture.chroma = rng.gen_range(0.0..0.05);
    let material = if config.specular > 0.0 && rng.gen_bool(0.4) {
        Material {
            specular: rng.gen_range(0.05..0.5) * config.specular,
            shininess: rng.gen_range(8.0..60.0),
        }
    } else {
        Material::MATTE
    };
    parts
        .into_iter()
        .map(|shape| Object {
            shape,
            texture: texture.clone(),
            material,
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::SynthScene;

    fn studio_config(seed: u64) -> SynthConfig {
        let mut c = SynthConfig::rich(seed, 12, 64, 80);
        c.studio = 1.0;
        c
    }

    #[test]
    fn share_zero_never_chooses_and_one_always_does() {
        for seed in 0..50 {
            let mut c = SynthConfig::rich(seed, 12, 64, 80);
            assert!(!chosen(&c));
            c.studio = 1.0;
            assert!(chosen(&c));
        }
        let picked = (0..400)
            .filter(|&seed| {
                let mut c = SynthConfig::rich(seed, 12, 64, 80);
                c.studio = 0.3;
                chosen(&c)
            })
            .count();
        assert!((80..160).contains(&picked), "{picked} of 400 at share 0.3");
    }

    #[test]
    fn sculptures_stay_in_the_object_box_and_are_seen_by_every_view() {
        for seed in 0..24 {
            let c = studio_config(seed);
            let stage = build_stage(&c);
            let r = stage.object_box.1.x;
            for o in populate(&c, &stage, 0) {
                let (centre, radius) = o.shape.bounds().expect("bounded parts");
                // Bounding spheres are loose for cylinders and cones: allow their slack.
                assert!(
                    centre.norm() <= 1.8 * r && radius <= 2.0 * r,
                    "seed {seed}: part at {centre:?} r {radius} in a box of {r}"
                );
            }
            let scene = SynthScene::build(&c, 0).expect("scene");
            for v in 0..c.views {
                let k = scene.cameras[v].intrinsic;
                let depth = scene.render_depth(v, &k, c.height, c.width).expect("depth");
                let hit = depth.iter().filter(|&&d| d > 0.0).count();
                assert!(
                    hit > depth.len() / 20,
                    "seed {seed} view {v}: only {hit} of {} pixels hit something",
                    depth.len()
                );
                // Every hit lies inside the view's depth range.
                let inside = depth
                    .iter()
                    .filter(|&&d| d > 0.0 && scene.in_view_range(v, d))
                    .count();
                assert!(inside as f64 >= 0.99 * hit as f64, "seed {seed} view {v}");
            }
        }
    }

    #[test]
    fn the_object_is_weakly_textured() {
        let c = studio_config(3);
        let stage = build_stage(&c);
        for o in populate(&c, &stage, 0) {
            assert!(o.texture.contrast <= 0.3 && o.texture.chroma <= 0.05);
            assert!(o.texture.photo.is_none());
        }
    }
}
