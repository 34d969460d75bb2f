//! Rich scenes: camera rigs (DTU-like arc, turntable ring, forward path),
//! the "stage" (background surfaces and the boxes objects live in), object
//! populations of many shape kinds, per-scene lights and per-view depth
//! ranges.
//!
//! Seeding: the rig kind, scene scale, cameras, background and lights
//! depend on the master seed only, the objects on `(seed, scene index)` —
//! so the scans of one dataset share cameras and depth ranges, as in DTU.
//!
//! Depth range of view `v`: a grid of rays through every 4th pixel (image
//! borders included) is cast against the stage (background surfaces and
//! the object / occluder boxes, which contain every object by
//! construction); `near` is the smallest entry depth, `far` the largest
//! exit or background depth, widened by 3 %. That range holds the visible
//! depth of every scan (the rims of finite backgrounds — discs, terrain
//! borders — are added point by point, as depth jumps there; terrain bumps
//! between grid rays could in principle poke out by more than 3 %, such
//! pixels are masked out), and
//! `interval = (far − near) / ((L − 1) · interval_scale)` makes the loaders'
//! `L` hypotheses span it exactly (the Middlebury cams likewise carry
//! per-view ranges).

use super::geometry::{camera_ray, HeightField, Ray, Shape};
use super::texture::{PhotoMap, Texture, PHOTOS};
use super::{look_at, rodrigues, CamFile, Light, Material, Object, SynthConfig};
use nalgebra::{Matrix3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;

/// Camera arrangement.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rig {
    /// DTU-like: 1–3 rows of views on an arc in front of the objects.
    Arc,
    /// Turntable: one ring of views all around the object at a latitude
    /// (like the Middlebury temple's 16-view ring).
    Ring,
    /// Forward-moving path through a field of objects (driving / walking).
    Forward,
    /// One of the three per master seed (arc 40 %, ring 35 %, forward 25 %).
    Mixed,
}

/// Which surfaces populate a scene.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ShapeSet {
    /// The original generator: a tilted plane, 2–3 spheres and 2–3 boxes.
    Basic,
    /// Spheres, boxes, capped cylinders and cones, tori, thin poles,
    /// occluders near the cameras, and height-field terrain, plane, disc or
    /// no (black) background, some of them dark and nearly uniform.
    Rich,
}

/// The per-seed stage of a rich scene.
#[derive(Debug, Clone)]
pub struct Stage {
    pub rig: Rig,
    pub cameras: Vec<CamFile>,
    /// Background surfaces (plane / disc / terrain), possibly none.
    pub background: Vec<Object>,
    /// Boxes `(centre, half size)` (axis-aligned) that contain all objects.
    pub object_box: (Vector3<f64>, Vector3<f64>),
    /// Optional box of occluders between cameras and objects.
    pub occluder_box: Option<(Vector3<f64>, Vector3<f64>)>,
    /// Camera distance scale `D` of this seed (scene units).
    pub distance: f64,
    /// Seven lighting conditions.
    pub lights: Vec<Light>,
}

/// A unit vector uniformly distributed on the sphere.
pub(super) fn unit(rng: &mut ChaCha8Rng) -> Vector3<f64> {
    let z: f64 = rng.gen_range(-1.0..1.0);
    let a: f64 = rng.gen_range(0.0..2.0 * PI);
    let r = (1.0 - z * z).sqrt();
    Vector3::new(r * a.cos(), r * a.sin(), z)
}

/// Pinhole intrinsics with focal length `f_rel · W` and a small jitter
/// (also the basic arc's cameras, `f_rel = 2.26`).
pub(super) fn intrinsics(rng: &mut ChaCha8Rng, f_rel: f64, h: usize, w: usize) -> Matrix3<f64> {
    let f = f_rel * w as f64 * rng.gen_range(0.997..1.003);
    Matrix3::new(
        f,
        0.0,
        (w as f64 - 1.0) / 2.0 + rng.gen_range(-0.01..0.01) * w as f64,
        0.0,
        f * rng.gen_range(0.998..1.002),
        (h as f64 - 1.0) / 2.0 + rng.gen_range(-0.01..0.01) * h as f64,
        0.0,
        0.0,
        1.0,
    )
}

fn camera(center: Vector3<f64>, target: Vector3<f64>, k: Matrix3<f64>) -> CamFile {
    let rotation = look_at(center, target, Vector3::new(0.0, 1.0, 0.0));
    CamFile::from_pose(&rotation, &-(rotation * center), k)
}

/// A texture for a surface seen at about `pixel` scene units per pixel:
/// a photograph with probability `photo_share`, else procedural; `dark`
/// gives a nearly uniform, almost black surface (like the temple's backdrop).
pub fn pick_texture(rng: &mut ChaCha8Rng, pixel: f64, photo_share: f64, dark: bool) -> Texture {
    let tint = [
        rng.gen_range(0.5..1.0),
        rng.gen_range(0.5..1.0),
        rng.gen_range(0.5..1.0),
    ];
    let mut t = Texture::procedural(rng.gen(), rng.gen_range(2.0..4.0) * pixel, 5, tint);
    if dark {
        let v = rng.gen_range(0.03..0.12);
        t.tint = [v, v * rng.gen_range(0.9..1.1), v * rng.gen_range(0.9..1.1)];
        t.contrast = rng.gen_range(0.05..0.3);
    } else if rng.gen_bool(photo_share.clamp(0.0, 1.0)) {
        t.photo = Some(PhotoMap {
            photo: rng.gen_range(0..PHOTOS.len()),
            texel: rng.gen_range(0.6..2.5) * pixel,
            offset: Vector3::new(rng.gen(), rng.gen(), rng.gen()) * 1000.0 * pixel,
        });
    }
    t
}

fn material(rng: &mut ChaCha8Rng, specular: f64) -> Material {
    if specular > 0.0 && rng.gen_bool(0.6) {
        Material {
            specular: rng.gen_range(0.2..1.0) * specular,
            shininess: rng.gen_range(12.0..90.0),
        }
    } else {
        Material::MATTE
    }
}

/// Height-field terrain over a `size × size` square centred at `centre`
/// with local up axis `up`; heights are smooth random bumps of amplitude
/// `amp` (a sum of a few Gaussians) on a 48 × 48 grid.
fn terrain(
    rng: &mut ChaCha8Rng,
    centre: Vector3<f64>,
    up: Vector3<f64>,
    size: f64,
    amp: f64,
) -> Shape {
    let n = 48;
    let cell = size / n as f64;
    let up = up.normalize();
    let helper = if up.x.abs() < 0.9 {
        Vector3::new(1.0, 0.0, 0.0)
    } else {
        Vector3::new(0.0, 1.0, 0.0)
    };
    let ex = helper.cross(&up).normalize();
    let ey = up.cross(&ex);
    let axes = Matrix3::from_rows(&[ex.transpose(), ey.transpose(), up.transpose()]);
    let bumps: Vec<(f64, f64, f64, f64)> = (0..rng.gen_range(4..9))
        .map(|_| {
            (
                rng.gen_range(0.0..size),
                rng.gen_range(0.0..size),
                rng.gen_range(0.08..0.3) * size,
                rng.gen_range(-1.0..1.0) * amp,
            )
        })
        .collect();
    let mut heights = Vec::with_capacity((n + 1) * (n + 1));
    for j in 0..=n {
        for i in 0..=n {
            let (x, y) = (i as f64 * cell, j as f64 * cell);
            let h: f64 = bumps
                .iter()
                .map(|&(bx, by, s, a)| {
                    a * (-((x - bx).powi(2) + (y - by).powi(2)) / (2.0 * s * s)).exp()
                })
                .sum();
            heights.push(h);
        }
    }
    let origin = centre - axes.transpose() * Vector3::new(size / 2.0, size / 2.0, 0.0);
    match HeightField::new(origin, axes, cell, n, n, heights) {
        Some(field) => Shape::Terrain(Box::new(field)),
        // Unreachable for these finite heights; a flat disc is the fallback.
        None => Shape::Disc {
            center: centre,
            normal: up,
            radius: size / 2.0,
        },
    }
}

/// The stage of master seed `config.seed` for the resolved `rig`.
pub fn build_stage(config: &SynthConfig, rig: Rig) -> Stage {
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed ^ 0x57A6_E000_0000_0001);
    let (h, w, n) = (config.height, config.width, config.views);
    let scale = if config.scale_range > 1.0 {
        config.scale_range.powf(rng.gen_range(-1.0..1.0))
    } else {
        1.0
    };
    let d = config.distance * scale;
    let f_rel = rng.gen_range(1.6..2.6);
    let pixel = d / (f_rel * w as f64);
    let photo = config.photo_textures;
    let mut cameras = Vec::with_capacity(n);
    let mut background = Vec::new();
    let (object_box, occluder_box);
    let dark_bg = rng.gen_bool(0.3);
    match rig {
        Rig::Arc | Rig::Mixed => {
            let arc = rng.gen_range(25.0..60.0f64);
            let rows = if n <= 5 {
                1
            } else if n <= 16 {
                2
            } else {
                3
            };
            for r in 0..rows {
                let count = n / rows + usize::from(r < n % rows);
                let elevation = (r as f64 - (rows as f64 - 1.0) / 2.0) * 10.0;
                for c in 0..count {
                    let c = if r % 2 == 1 { count - 1 - c } else { c };
                    let az = if count > 1 {
                        -arc / 2.0 + arc * c as f64 / (count - 1) as f64
                    } else {
                        0.0
                    };
                    let (az, el) = (
                        (az + rng.gen_range(-1.0..1.0)).to_radians(),
                        (elevation - 8.0 + rng.gen_range(-1.0..1.0)).to_radians(),
                    );
                    let center = Vector3::new(az.sin() * el.cos(), el.sin(), -az.cos() * el.cos())
                        * (d * rng.gen_range(0.97..1.03));
                    let target = Vector3::new(rng.gen(), rng.gen(), rng.gen()) * (0.03 * d);
                    cameras.push(camera(center, target, intrinsics(&mut rng, f_rel, h, w)));
                }
            }
            // Objects within ±(0.2, 0.15, 0.2)·D of the look-at point; background 0.3·D behind.
            object_box = (Vector3::zeros(), Vector3::new(0.2, 0.15, 0.2) * d);
            occluder_box = rng.gen_bool(0.5).then(|| {
                (
                    Vector3::new(0.0, 0.0, -0.45 * d),
                    Vector3::new(0.22, 0.15, 0.06) * d,
                )
            });
            let z = rng.gen_range(0.25..0.35) * d;
            let texture = pick_texture(&mut rng, pixel * 1.3, photo, dark_bg);
            let shape = if rng.gen_bool(0.3) {
                terrain(
                    &mut rng,
                    Vector3::new(0.0, 0.0, z),
                    Vector3::new(0.0, 0.0, -1.0),
                    2.5 * d,
                    0.06 * d,
                )
            } else {
                let normal = Vector3::new(rng.gen_range(-0.2..0.2), rng.gen_range(-0.2..0.2), -1.0)
                    .normalize();
                Shape::Plane {
                    point: Vector3::new(0.0, 0.0, z),
                    normal,
                }
            };
            background.push(Object {
                shape,
                texture,
                material: Material::MATTE,
            });
        }
        Rig::Ring => {
            let latitude = rng.gen_range(15.0..55.0f64);
            let phase = rng.gen_range(0.0..360.0);
            let r_obj = d / rng.gen_range(3.0..5.0);
            for i in 0..n {
                let az =
                    (phase + 360.0 * i as f64 / n as f64 + rng.gen_range(-2.0..2.0)).to_radians();
                let el = (latitude + rng.gen_range(-2.0..2.0)).to_radians();
                // y is down, so the ring above the object has negative y.
                let center = Vector3::new(az.sin() * el.cos(), -el.sin(), -az.cos() * el.cos())
                    * (d * rng.gen_range(0.97..1.03));
                let target = Vector3::new(rng.gen(), rng.gen(), rng.gen()) * (0.03 * r_obj);
                cameras.push(camera(center, target, intrinsics(&mut rng, f_rel, h, w)));
            }
            object_box = (Vector3::zeros(), Vector3::new(1.0, 1.0, 1.0) * r_obj);
            occluder_box = None;
            // A ground disc under the object (or none: a black void, like a
            // dark studio); the void is unsupervised, the dark disc is not.
            if rng.gen_bool(0.7) {
                let texture = pick_texture(&mut rng, pixel, photo, dark_bg);
                let shape = if rng.gen_bool(0.3) {
                    let size = rng.gen_range(2.5..4.0) * r_obj;
                    terrain(
                        &mut rng,
                        Vector3::new(0.0, r_obj, 0.0),
                        Vector3::new(0.0, -1.0, 0.0),
                        size,
                        0.1 * r_obj,
                    )
                } else {
                    Shape::Disc {
                        center: Vector3::new(0.0, r_obj, 0.0),
                        normal: Vector3::new(0.0, -1.0, 0.0),
                        radius: rng.gen_range(1.3..2.2) * r_obj,
                    }
                };
                background.push(Object {
                    shape,
                    texture,
                    material: Material::MATTE,
                });
            }
        }
        Rig::Forward => {
            let height = rng.gen_range(0.15..0.3) * d;
            let path = rng.gen_range(0.25..0.5) * d;
            let yaw0 = rng.gen_range(-8.0..8.0f64);
            for i in 0..n {
                let s = i as f64 / (n.max(2) - 1) as f64;
                let center = Vector3::new(
                    rng.gen_range(-0.02..0.02) * d + (s * PI).sin() * 0.03 * d,
                    rng.gen_range(-0.01..0.01) * d,
                    -d + s * path,
                );
                let yaw = (yaw0 + rng.gen_range(-4.0..4.0)).to_radians();
                let pitch = rng.gen_range(-3.0..6.0f64).to_radians();
                let dir = Vector3::new(
                    yaw.sin() * pitch.cos(),
                    pitch.sin(),
                    yaw.cos() * pitch.cos(),
                );
                cameras.push(camera(
                    center,
                    center + dir,
                    intrinsics(&mut rng, f_rel, h, w),
                ));
            }
            let front = -d + path + 0.15 * d;
            let back = rng.gen_range(0.4..0.9) * d;
            object_box = (
                Vector3::new(0.0, 0.0, (front + back) / 2.0),
                Vector3::new(0.55 * d, height, (back - front) / 2.0),
            );
            occluder_box = None;
            let dark_ground = dark_bg && rng.gen_bool(0.5);
            let ground = pick_texture(&mut rng, pixel * 0.6, photo, dark_ground);
            let shape = if rng.gen_bool(0.4) {
                terrain(
                    &mut rng,
                    Vector3::new(0.0, height, (front + back) / 2.0),
                    Vector3::new(0.0, -1.0, 0.0),
                    2.2 * d,
                    0.04 * d,
                )
            } else {
                Shape::Disc {
                    center: Vector3::new(0.0, height, 0.0),
                    normal: Vector3::new(0.0, -1.0, 0.0),
                    radius: 2.0 * d,
                }
            };
            background.push(Object {
                shape,
                texture: ground,
                material: Material::MATTE,
            });
            let wall = pick_texture(&mut rng, pixel * 1.5, photo, dark_bg);
            background.push(Object {
                shape: Shape::Plane {
                    point: Vector3::new(0.0, 0.0, back + 0.1 * d),
                    normal: Vector3::new(rng.gen_range(-0.2..0.2), 0.0, -1.0).normalize(),
                },
                texture: wall,
                material: Material::MATTE,
            });
        }
    }
    // Lights: a key light from the cameras' side and a fill light.
    let toward_cameras = -(cameras
        .iter()
        .map(|c| c.rotation().row(2).transpose())
        .sum::<Vector3<f64>>())
    .normalize();
    let lights = (0..7)
        .map(|l| {
            let a = (-50.0 + 100.0 * l as f64 / 6.0 + rng.gen_range(-10.0..10.0)).to_radians();
            let side = Matrix3::from_rows(&[
                Vector3::new(a.cos(), 0.0, a.sin()).transpose(),
                Vector3::new(0.0, 1.0, 0.0).transpose(),
                Vector3::new(-a.sin(), 0.0, a.cos()).transpose(),
            ]);
            let up = Vector3::new(0.0, -rng.gen_range(0.2..0.8), 0.0);
            Light {
                direction: (side * toward_cameras + up).normalize(),
                ambient: rng.gen_range(0.15..0.4),
                diffuse: rng.gen_range(0.5..0.85),
                fill_direction: unit(&mut rng),
                fill: rng.gen_range(0.0..0.3),
            }
        })
        .collect();
    Stage {
        rig,
        cameras,
        background,
        object_box,
        occluder_box,
        distance: d,
        lights,
    }
}

/// The rig of master seed `seed` (resolves [`Rig::Mixed`]).
pub fn resolve_rig(rig: Rig, seed: u64) -> Rig {
    if rig != Rig::Mixed {
        return rig;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x4216_0000_0000_0002);
    match rng.gen_range(0..20) {
        0..=7 => Rig::Arc,
        8..=14 => Rig::Ring,
        _ => Rig::Forward,
    }
}

/// Objects of scene `index`: `max_objects / 2 ..= max_objects` shapes of
/// every kind inside the object box (each fully inside, by its bounding
/// sphere), plus up to 6 occluders in the occluder box.
pub fn populate(config: &SynthConfig, stage: &Stage, index: usize) -> Vec<Object> {
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed ^ (0x0B1E_C700_0000_0000 + index as u64));
    let (centre, half) = stage.object_box;
    let cam_centre: Vector3<f64> = stage
        .cameras
        .iter()
        .map(|c| c.center())
        .sum::<Vector3<f64>>()
        / stage.cameras.len() as f64;
    let k = &stage.cameras[0].intrinsic;
    let pixel_at = |p: &Vector3<f64>| (p - cam_centre).norm() / k[(0, 0)];
    let mut objects = Vec::new();
    let span = half.min();
    let lo = config.max_objects.div_ceil(2).max(1);
    let count = rng.gen_range(lo..=config.max_objects.max(lo));
    // The first object is large (a main subject, like the temple).
    for i in 0..count {
        let size = if i == 0 {
            rng.gen_range(0.45..0.8) * span
        } else {
            rng.gen_range(0.12..0.45) * span
        };
        let kind = rng.gen_range(0..12);
        let axis = unit(&mut rng);
        let upright = Vector3::new(0.0, -1.0, 0.0);
        let mut shape = match kind {
            0 | 1 => Shape::Sphere {
                center: Vector3::zeros(),
                radius: size,
            },
            2 | 3 => Shape::Cuboid {
                center: Vector3::zeros(),
                axes: rodrigues(axis * rng.gen_range(0.0..PI)),
                half: Vector3::new(
                    rng.gen_range(0.3..1.0),
                    rng.gen_range(0.3..1.0),
                    rng.gen_range(0.3..1.0),
                ) * (size * 0.7),
            },
            4 | 5 => Shape::Cylinder {
                center: Vector3::zeros(),
                axis: if rng.gen_bool(0.5) { upright } else { axis },
                half_height: rng.gen_range(0.4..1.0) * size,
                radius: rng.gen_range(0.25..0.7) * size,
            },
            6 | 7 => {
                let a = if rng.gen_bool(0.5) { upright } else { axis };
                let height = rng.gen_range(0.8..1.8) * size;
                Shape::Cone {
                    base: -a * (height / 2.0),
                    axis: a,
                    height,
                    radius: rng.gen_range(0.35..0.8) * size,
                }
            }
            8 | 9 => {
                let major = rng.gen_range(0.6..0.85) * size;
                Shape::Torus {
                    center: Vector3::zeros(),
                    axes: rodrigues(axis * rng.gen_range(0.0..PI)),
                    major,
                    minor: rng.gen_range(0.15..0.35) * major,
                }
            }
            _ => {
                // A thin pole: 1–4 pixels wide, long.
                let px = pixel_at(&centre);
                Shape::Cylinder {
                    center: Vector3::zeros(),
                    axis: if rng.gen_bool(0.6) {
                        (upright + unit(&mut rng) * 0.2).normalize()
                    } else {
                        axis
                    },
                    half_height: rng.gen_range(0.6..1.0) * span,
                    radius: rng.gen_range(0.5..2.0) * px,
                }
            }
        };
        let Some((_, r)) = shape.bounds() else {
            continue;
        };
        // Place it fully inside the object box (shrunk by its bound).
        let room = half.map(|h| (h - r).max(0.0));
        let at = centre
            + Vector3::new(
                rng.gen_range(-1.0..=1.0) * room.x,
                rng.gen_range(-1.0..=1.0) * room.y,
                rng.gen_range(-1.0..=1.0) * room.z,
            );
        translate(&mut shape, at);
        let px = pixel_at(&at);
        let dark = rng.gen_bool(0.08);
        objects.push(Object {
            shape,
            texture: pick_texture(&mut rng, px, config.photo_textures, dark),
            material: material(&mut rng, config.specular),
        });
    }
    if let Some((oc, oh)) = stage.occluder_box {
        for _ in 0..rng.gen_range(1..=6) {
            let at = oc
                + Vector3::new(
                    rng.gen_range(-1.0..=1.0) * oh.x,
                    rng.gen_range(-1.0..=1.0) * oh.y,
                    rng.gen_range(-1.0..=1.0) * oh.z,
                );
            let px = pixel_at(&at);
            let r = rng.gen_range(0.3..1.0) * oh.z;
            let shape = if rng.gen_bool(0.5) {
                Shape::Sphere {
                    center: at,
                    radius: r,
                }
            } else {
                Shape::Cylinder {
                    center: at,
                    axis: (Vector3::new(0.0, 1.0, 0.0) + unit(&mut rng) * 0.3).normalize(),
                    half_height: oh.y,
                    radius: r * rng.gen_range(0.1..0.5),
                }
            };
            objects.push(Object {
                shape,
                texture: pick_texture(&mut rng, px, config.photo_textures, false),
                material: material(&mut rng, config.specular),
            });
        }
    }
    objects
}

/// Moves a shape built around the origin to `at`.
fn translate(shape: &mut Shape, at: Vector3<f64>) {
    match shape {
        Shape::Sphere { center, .. }
        | Shape::Cuboid { center, .. }
        | Shape::Cylinder { center, .. }
        | Shape::Torus { center, .. }
        | Shape::Disc { center, .. } => *center += at,
        Shape::Cone { base, .. } => *base += at,
        Shape::Plane { point, .. } => *point += at,
        Shape::Terrain(field) => field.origin += at,
    }
}

/// Entry and exit parameters of `ray` in the axis-aligned box `(c, half)`.
fn box_span(ray: &Ray, c: &Vector3<f64>, half: &Vector3<f64>) -> Option<(f64, f64)> {
    let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
    for k in 0..3 {
        let o = ray.origin[k] - c[k];
        if ray.dir[k].abs() < 1e-300 {
            if o.abs() > half[k] {
                return None;
            }
            continue;
        }
        let (a, b) = ((-half[k] - o) / ray.dir[k], (half[k] - o) / ray.dir[k]);
        t0 = t0.max(a.min(b));
        t1 = t1.min(a.max(b));
    }
    (t0 <= t1 && t1 > 0.0).then_some((t0, t1))
}

/// Per-view `(near, far)` depth ranges of the stage (see the module docs).
pub fn depth_ranges(stage: &Stage, height: usize, width: usize) -> Vec<(f64, f64)> {
    let floor = 0.02 * stage.distance;
    stage
        .cameras
        .iter()
        .map(|cam| {
            let (mut near, mut far) = (f64::INFINITY, 0.0f64);
            let (gh, gw) = (height.div_ceil(4) + 1, width.div_ceil(4) + 1);
            for gy in 0..gh {
                for gx in 0..gw {
                    // Every 4th pixel, both image borders included.
                    let u = (gx as f64 / (gw - 1) as f64) * (width as f64 - 1.0);
                    let v = (gy as f64 / (gh - 1) as f64) * (height as f64 - 1.0);
                    let ray = camera_ray(cam, &cam.intrinsic, u, v);
                    let bg = stage
                        .background
                        .iter()
                        .filter_map(|o| o.shape.intersect(&ray))
                        .map(|h| h.t)
                        .fold(f64::INFINITY, f64::min);
                    if bg.is_finite() {
                        near = near.min(bg);
                        far = far.max(bg);
                    }
                    for b in std::iter::once(stage.object_box).chain(stage.occluder_box) {
                        if let Some((t0, t1)) = box_span(&ray, &b.0, &b.1) {
                            near = near.min(t0.max(floor));
                            far = far.max(t1.min(bg));
                        }
                    }
                }
            }
            // Rims of finite backgrounds: where the depth jumps, between grid rays.
            for o in &stage.background {
                let rim: Vec<Vector3<f64>> = match &o.shape {
                    Shape::Disc {
                        center,
                        normal,
                        radius,
                    } => {
                        let helper = if normal.x.abs() < 0.9 {
                            Vector3::new(1.0, 0.0, 0.0)
                        } else {
                            Vector3::new(0.0, 1.0, 0.0)
                        };
                        let e1 = normal.cross(&helper).normalize() * *radius;
                        let e2 = normal.cross(&e1);
                        (0..256)
                            .map(|i| {
                                let a = 2.0 * PI * i as f64 / 256.0;
                                center + e1 * a.cos() + e2 * a.sin()
                            })
                            .collect()
                    }
                    Shape::Terrain(field) => field.border_points(),
                    _ => Vec::new(),
                };
                for p in rim {
                    let (u, v, z) = cam.project_any(&p);
                    let inside = u >= -0.5
                        && v >= -0.5
                        && u <= width as f64 - 0.5
                        && v <= height as f64 - 0.5;
                    if z > 0.0 && inside {
                        near = near.min(z);
                        far = far.max(z);
                    }
                }
            }
            if !near.is_finite() || far <= near {
                // Nothing of the stage in view: a nominal range around D.
                (0.5 * stage.distance, 1.5 * stage.distance)
            } else {
                ((near * 0.97).max(floor), far * 1.03)
            }
        })
        .collect()
}
