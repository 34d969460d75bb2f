//! Synthetic scenes with exact ground truth, written in the DTU training,
//! test and BlendedMVS layouts (`lamvs synth`).
//!
//! A scene is a tilted background plane with spheres and oriented boxes in
//! front of it, all carrying a multi-scale solid texture ([`texture`]), seen
//! by `N` pinhole cameras on a DTU-like arc (2–3 rows of views at distance
//! `D` ≈ 650 units looking at the origin, focal length 2.26·W). Everything
//! is ray cast analytically in f64 ([`geometry`]): depth is exact, colours
//! are averaged over `s × s` sub-pixel rays and lit by 7 light settings
//! (Lambertian, one directional light each plus ambient).
//!
//! Rich scenes ([`stage`], `--preset rich`): other rigs (turntable ring,
//! forward path), many shape kinds (cylinders, cones, tori, thin poles,
//! occluders, height-field terrain), photographs as textures, Blinn–Phong
//! highlights under key + fill lights, per-view camera responses
//! ([`photometric`]) and per-view depth ranges. [`corpus`] renders
//! training samples of either kind in memory.
//!
//! Determinism: cameras depend only on `seed`; scene `k`'s objects on
//! `(seed, k)`, so every scan of a DTU-layout dataset shares the cameras and
//! `pair.txt`, as in DTU. Rendering is a pure function per pixel, so the
//! output does not depend on the number of threads.

pub mod corpus;
pub mod geometry;
pub mod gt_cloud;
pub mod photometric;
pub mod score;
pub mod stage;
pub mod studio;
pub mod texture;
pub mod write;

use crate::check;
use crate::error::{MvsError, Result};
use crate::io::cam::CamFile;
use geometry::{camera_ray, Ray, Shape};
use nalgebra::{Matrix3, Vector3};
use photometric::Response;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
pub use stage::{Rig, ShapeSet};
use texture::Texture;

pub use corpus::{CorpusConfig, SynthCorpus};
pub use write::{generate, is_complete, total_steps};

/// Image encoding of the test layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageFormat {
    Png,
    Jpg,
}

impl ImageFormat {
    /// File extension without the dot.
    pub fn extension(self) -> &'static str {
        match self {
            ImageFormat::Png => "png",
            ImageFormat::Jpg => "jpg",
        }
    }
}

/// Which dataset layouts to write.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layouts {
    pub dtu: bool,
    pub test: bool,
    pub blended: bool,
}

/// Everything that defines a synthetic dataset.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthConfig {
    /// Master seed.
    pub seed: u64,
    /// Number of cameras `N`. Default 16 (≥ 11 gives the 10 ranked sources of DTU).
    pub views: usize,
    /// Image height and width in pixels. Default 128 × 160.
    pub height: usize,
    pub width: usize,
    /// Number of scenes (`scan1 … scanK`, same cameras, different objects). Default 1.
    pub scenes: usize,
    /// Camera distance to the look-at point, scene units. Default 650.
    pub distance: f64,
    /// Total azimuth span of the camera arc in degrees. Default 40.
    pub arc_degrees: f64,
    /// `depth_min` of the camera files. Default `425 · D / 650`.
    pub depth_min: f64,
    /// Depth interval of the camera files (DTU: 2.5). Default `2.5 · D / 650`.
    pub depth_interval: f64,
    /// Number of intervals written into the test-layout depth line. Default 192.
    pub num_depth: usize,
    /// Factor the loaders apply to the interval; sets the valid depth range
    /// `[depth_min, depth_min + (num_depth − 1) · interval · scale]`. Default 1.06.
    pub interval_scale: f64,
    /// Sub-pixel rays per axis for colours (`s × s` per pixel). Default 2.
    pub supersample: usize,
    /// Gaussian image noise, standard deviation in 8-bit levels. Default 0.
    pub noise: f64,
    pub layouts: Layouts,
    /// Test-layout image format. Default PNG (lossless).
    pub test_image_format: ImageFormat,
    /// 3-D points sampled per view for the pair.txt scores. Default 2000.
    pub score_points: usize,
    /// Camera rig. Default [`Rig::Arc`].
    pub rig: Rig,
    /// Shape set. Default [`ShapeSet::Basic`] (the original scenes; with
    /// the arc rig, fixed depth range and no variation below, the output
    /// is exactly the original generator's).
    pub shapes: ShapeSet,
    /// Rich shape set: objects per scene are drawn from `⌈m/2⌉ ..= m`. Default 12.
    pub max_objects: usize,
    /// Share of rich-scene surfaces textured with a photograph. Default 0.
    pub photo_textures: f64,
    /// Largest Blinn–Phong specular strength of rich-scene objects. Default 0.
    pub specular: f64,
    /// Amplitude of per-view exposure / white balance / gamma / blur
    /// differences ([`photometric`]). Default 0 (none).
    pub photometric: f64,
    /// Camera distance varies per master seed by a factor in
    /// `[1/r, r]` (log-uniform) for rich stages. Default 1.
    pub scale_range: f64,
    /// Per-view depth ranges from the stage ([`stage::depth_ranges`])
    /// instead of `depth_min` / `depth_interval`. Default false.
    pub auto_depth: bool,
    /// Share of master seeds that give a studio scene instead ([`studio`]:
    /// one weakly textured, shaded object on a dark or uniform ground, a
    /// ring of cameras; per-view depth ranges always). Default 0.
    pub studio: f64,
}

impl SynthConfig {
    /// Defaults (see each field) for `height × width` images.
    pub fn new(seed: u64, views: usize, height: usize, width: usize) -> Self {
        SynthConfig {
            seed,
            views,
            height,
            width,
            scenes: 1,
            distance: 650.0,
            arc_degrees: 40.0,
            depth_min: 425.0,
            depth_interval: 2.5,
            num_depth: 192,
            interval_scale: 1.06,
            supersample: 2,
            noise: 0.0,
            layouts: Layouts {
                dtu: true,
                test: true,
                blended: true,
            },
            test_image_format: ImageFormat::Png,
            score_points: 2000,
            rig: Rig::Arc,
            shapes: ShapeSet::Basic,
            max_objects: 12,
            photo_textures: 0.0,
            specular: 0.0,
            photometric: 0.0,
            scale_range: 1.0,
            auto_depth: false,
            studio: 0.0,
        }
    }

    /// The rich corpus preset: mixed rigs, the rich shape set, 35 %
    /// photographs, specular highlights up to 0.6, photometric amplitude 1,
    /// scale range 3, per-view depth ranges, 1 level of sensor noise.
    pub fn rich(seed: u64, views: usize, height: usize, width: usize) -> Self {
        let mut c = SynthConfig::new(seed, views, height, width);
        c.rig = Rig::Mixed;
        c.shapes = ShapeSet::Rich;
        c.photo_textures = 0.35;
        c.specular = 0.6;
        c.photometric = 1.0;
        c.scale_range = 3.0;
        c.auto_depth = true;
        c.noise = 1.0;
        c
    }

    /// `true` if this configuration is the original generator (basic
    /// shapes on the arc rig, fixed depth range).
    fn is_basic(&self) -> bool {
        self.shapes == ShapeSet::Basic && self.rig == Rig::Arc && !self.auto_depth
    }

    /// The far end of the valid depth range.
    pub fn depth_max(&self) -> f64 {
        self.depth_min + (self.num_depth as f64 - 1.0) * self.depth_interval * self.interval_scale
    }

    /// Names the first field that is out of range. Bounds: 2..=[`MAX_SYNTH_VIEWS`]
    /// views, 8..=8192 pixels a side, 1..=10000 scenes, distance in
    /// 1e-3..=1e7 units, 2..=[`check::MAX_DEPTH_HYPOTHESES`] hypotheses whose
    /// f32 list `depth_min + j · interval · scale` is finite and strictly
    /// increasing, 1..=[`MAX_SCORE_POINTS`] score points.
    pub fn validate(&self) -> Result<()> {
        check::count_in("views", self.views, 2, MAX_SYNTH_VIEWS)?;
        check::count_in("height", self.height, 8, 8192)?;
        check::count_in("width", self.width, 8, 8192)?;
        check::count_in("scenes", self.scenes, 1, 10_000)?;
        check::number_in("distance", self.distance, 1e-3, 1e7)?;
        check::number_in("arc", self.arc_degrees, 0.0, 170.0)?;
        check::positive("depth_min", self.depth_min)?;
        check::positive("depth_interval", self.depth_interval)?;
        check::count_in("num_depth", self.num_depth, 2, check::MAX_DEPTH_HYPOTHESES)?;
        check::positive("interval_scale", self.interval_scale)?;
        check::count_in("supersample", self.supersample, 1, 8)?;
        check::number_in("noise", self.noise, 0.0, 255.0)?;
        if !(self.layouts.dtu || self.layouts.test || self.layouts.blended) {
            return Err(MvsError::invalid("layouts", "no layout selected"));
        }
        check::count_in("max_objects", self.max_objects, 1, 200)?;
        check::number_in("photo_textures", self.photo_textures, 0.0, 1.0)?;
        check::number_in("specular", self.specular, 0.0, 4.0)?;
        check::number_in("photometric", self.photometric, 0.0, 4.0)?;
        check::number_in("scale_range", self.scale_range, 1.0, 100.0)?;
        check::number_in("studio", self.studio, 0.0, 1.0)?;
        check::count_in("score_points", self.score_points, 1, MAX_SCORE_POINTS)?;
        if !self.auto_depth {
            let step = self.depth_interval * self.interval_scale;
            check::increasing_finite(
                "depth_min",
                &crate::io::cam::arange_f32(self.depth_min, step, self.num_depth),
                &format!(
                    "the hypotheses from depth_min {:?} and interval {:?}",
                    self.depth_min, self.depth_interval
                ),
            )?;
        }
        Ok(())
    }
}

/// Most cameras [`SynthConfig::validate`] accepts.
pub const MAX_SYNTH_VIEWS: usize = 1000;
/// Most surface points per view for the pair scores.
pub const MAX_SCORE_POINTS: usize = 1_000_000;

/// A lighting condition: a key and a fill directional light plus an
/// ambient term. A point `p` with unit normal `n` (facing the viewer),
/// albedo `ρ`, material `(k_s, s)` seen along unit `v` (towards the
/// camera) gets, for each light `i` of strength `L_i` and direction `l_i`
/// (half vector `h_i = (l_i + v)/|l_i + v|`, Blinn–Phong):
/// `c = ρ (ambient + Σ L_i max(0, n·l_i)) + Σ_{n·l_i > 0} L_i k_s max(0, n·h_i)^s`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Light {
    /// Unit vector towards the key light.
    pub direction: Vector3<f64>,
    pub ambient: f64,
    /// Key light strength.
    pub diffuse: f64,
    /// Unit vector towards the fill light.
    pub fill_direction: Vector3<f64>,
    /// Fill light strength (0 in the original lights).
    pub fill: f64,
}

/// Surface reflectance beside the albedo: Blinn–Phong specular strength
/// and exponent.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Material {
    pub specular: f64,
    pub shininess: f64,
}

impl Material {
    /// Purely Lambertian.
    pub const MATTE: Material = Material {
        specular: 0.0,
        shininess: 1.0,
    };
}

/// The 7 lighting conditions of the DTU layout (index 0 … 6): the light
/// swings from left to right while the overall brightness falls.
pub fn lights() -> [Light; 7] {
    std::array::from_fn(|l| {
        let a = (-45.0 + 15.0 * l as f64).to_radians();
        Light {
            direction: Vector3::new(a.sin(), -0.5, -a.cos()).normalize(),
            ambient: 0.45 - 0.03 * l as f64,
            diffuse: 0.75 - 0.06 * l as f64,
            fill_direction: Vector3::new(0.0, -1.0, 0.0),
            fill: 0.0,
        }
    })
}

/// The lighting index used for the test and BlendedMVS layouts.
pub const TEST_LIGHT: usize = 3;

/// A textured surface.
#[derive(Debug, Clone, PartialEq)]
pub struct Object {
    pub shape: Shape,
    pub texture: Texture,
    pub material: Material,
}

/// A scene: cameras, objects, valid depth range and image size.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthScene {
    pub cameras: Vec<CamFile>,
    pub objects: Vec<Object>,
    pub height: usize,
    pub width: usize,
    /// The union of the views' valid depth ranges.
    pub depth_min: f64,
    pub depth_max: f64,
    /// Per view: `(depth_min, depth_interval)` of its camera file; depths
    /// outside `[depth_min, depth_min + (L − 1) · interval · scale]` are masked out.
    pub depth_lines: Vec<(f64, f64)>,
    /// Per view: the far end of that range.
    pub view_depth_max: Vec<f64>,
    /// The seven lighting conditions (index 0 … 6).
    pub lights: Vec<Light>,
    /// Per view camera response ([`photometric`]).
    pub responses: Vec<Response>,
    /// Bounding spheres of `objects` (`None` = unbounded), for early-outs.
    bounds: Vec<Option<(Vector3<f64>, f64)>>,
    supersample: usize,
}

/// Rotation from an axis-angle vector (Rodrigues).
pub(crate) fn rodrigues(w: Vector3<f64>) -> Matrix3<f64> {
    nalgebra::Rotation3::new(w).into_inner()
}

/// Rows = camera x, y, z axes of a camera at `center` looking at `target`
/// with image y roughly along `down` (x right, y down, z forward).
pub(crate) fn look_at(
    center: Vector3<f64>,
    target: Vector3<f64>,
    down: Vector3<f64>,
) -> Matrix3<f64> {
    let z = (target - center).normalize();
    let x = down.cross(&z).normalize();
    let y = z.cross(&x);
    Matrix3::from_rows(&[x.transpose(), y.transpose(), z.transpose()])
}

impl SynthScene {
    /// Builds scene `index` (0-based) of `config`.
    pub fn build(config: &SynthConfig, index: usize) -> Result<SynthScene> {
        config.validate()?;
        if studio::chosen(config) {
            return Ok(Self::build_studio(config, index));
        }
        if !config.is_basic() {
            return Self::build_staged(config, index);
        }
        let d = config.distance;
        let unit = d / 650.0;
        let (h, w) = (config.height, config.width);

        // 1. Cameras (from the master seed only): rows of views on an arc,
        //    serpentine order so neighbouring ids are neighbouring views.
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
        let n = config.views;
        let rows = if n <= 5 {
            1
        } else if n <= 16 {
            2
        } else {
            3
        };
        let mut cameras = Vec::with_capacity(n);
        for r in 0..rows {
            let count = n / rows + usize::from(r < n % rows);
            let elevation = (r as f64 - (rows as f64 - 1.0) / 2.0) * 10.0;
            for c in 0..count {
                let c = if r % 2 == 1 { count - 1 - c } else { c };
                let azimuth = if count > 1 {
                    -config.arc_degrees / 2.0 + config.arc_degrees * c as f64 / (count - 1) as f64
                } else {
                    0.0
                };
                let (az, el) = (
                    (azimuth + rng.gen_range(-1.0..1.0)).to_radians(),
                    (elevation + rng.gen_range(-1.0..1.0)).to_radians(),
                );
                let dist = d * rng.gen_range(0.97..1.03);
                let center =
                    Vector3::new(az.sin() * el.cos(), el.sin(), -az.cos() * el.cos()) * dist;
                let target = Vector3::new(
                    rng.gen_range(-1.0..1.0),
                    rng.gen_range(-1.0..1.0),
                    rng.gen_range(-1.0..1.0),
                ) * (0.02 * d);
                let rotation = look_at(center, target, Vector3::new(0.0, 1.0, 0.0));
                let k = stage::intrinsics(&mut rng, 2.26, h, w);
                cameras.push(CamFile::from_pose(&rotation, &-(rotation * center), k));
            }
        }

        // 2. Objects (from seed and scene index).
        let mut rng =
            ChaCha8Rng::seed_from_u64(config.seed ^ (0xA5A5_5A5A_0000_0000 + index as u64));
        let pixel = d / (2.26 * w as f64); // scene units per pixel at the look-at depth
        let texture = |rng: &mut ChaCha8Rng| {
            Texture::procedural(
                rng.gen(),
                3.0 * pixel,
                5,
                [
                    rng.gen_range(0.5..1.0),
                    rng.gen_range(0.5..1.0),
                    rng.gen_range(0.5..1.0),
                ],
            )
        };
        let mut objects = Vec::new();
        let normal =
            Vector3::new(rng.gen_range(-0.15..0.15), rng.gen_range(-0.15..0.15), -1.0).normalize();
        objects.push(Object {
            shape: Shape::Plane {
                point: Vector3::new(0.0, 0.0, rng.gen_range(150.0..170.0) * unit),
                normal,
            },
            texture: texture(&mut rng),
            material: Material::MATTE,
        });
        let centre = |rng: &mut ChaCha8Rng| {
            Vector3::new(
                rng.gen_range(-75.0..75.0),
                rng.gen_range(-55.0..55.0),
                rng.gen_range(-90.0..60.0),
            ) * unit
        };
        for _ in 0..rng.gen_range(2..=3) {
            let c = centre(&mut rng);
            let shape = Shape::Sphere {
                center: c,
                radius: rng.gen_range(22.0..45.0) * unit,
            };
            objects.push(Object {
                shape,
                texture: texture(&mut rng),
                material: Material::MATTE,
            });
        }
        for _ in 0..rng.gen_range(2..=3) {
            let c = centre(&mut rng);
            let axis = Vector3::new(
                rng.gen_range(-1.0..1.0),
                rng.gen_range(-1.0..1.0),
                rng.gen_range(-1.0..1.0),
            );
            let axes = rodrigues(axis.normalize() * rng.gen_range(0.0..std::f64::consts::PI));
            let half = Vector3::new(
                rng.gen_range(15.0..40.0),
                rng.gen_range(15.0..40.0),
                rng.gen_range(15.0..40.0),
            ) * unit;
            objects.push(Object {
                shape: Shape::Cuboid {
                    center: c,
                    axes,
                    half,
                },
                texture: texture(&mut rng),
                material: Material::MATTE,
            });
        }
        let n = cameras.len();
        Ok(SynthScene::assemble(
            config,
            cameras,
            objects,
            vec![(config.depth_min, config.depth_interval); n],
            lights().to_vec(),
        ))
    }

    /// A scene on a [`stage`]: any rig, basic or rich shapes, fixed or
    /// per-view depth ranges.
    fn build_staged(config: &SynthConfig, index: usize) -> Result<SynthScene> {
        let rig = stage::resolve_rig(config.rig, config.seed);
        let st = stage::build_stage(config, rig);
        let mut objects = st.background.clone();
        let mut rich = config.clone();
        if config.shapes == ShapeSet::Basic {
            // Spheres and boxes only, as the basic set, on this stage.
            rich.max_objects = 6;
        }
        let mut extra = stage::populate(&rich, &st, index);
        if config.shapes == ShapeSet::Basic {
            extra.retain(|o| matches!(o.shape, Shape::Sphere { .. } | Shape::Cuboid { .. }));
        }
        objects.extend(extra);
        let lines = if config.auto_depth {
            let steps = (config.num_depth as f64 - 1.0) * config.interval_scale;
            stage::depth_ranges(&st, config.height, config.width)
                .into_iter()
                .map(|(near, far)| (near, (far - near) / steps))
                .collect()
        } else {
            vec![(config.depth_min, config.depth_interval); st.cameras.len()]
        };
        Ok(SynthScene::assemble(
            config, st.cameras, objects, lines, st.lights,
        ))
    }

    /// A [`studio`] scene: its ring, ground and lights, the sculpture of
    /// scene `index`, per-view depth ranges from the stage.
    fn build_studio(config: &SynthConfig, index: usize) -> SynthScene {
        let st = studio::build_stage(config);
        let mut objects = st.background.clone();
        objects.extend(studio::populate(config, &st, index));
        let steps = (config.num_depth as f64 - 1.0) * config.interval_scale;
        let lines = stage::depth_ranges(&st, config.height, config.width)
            .into_iter()
            .map(|(near, far)| (near, (far - near) / steps))
            .collect();
        SynthScene::assemble(config, st.cameras, objects, lines, st.lights)
    }

    fn assemble(
        config: &SynthConfig,
        cameras: Vec<CamFile>,
        objects: Vec<Object>,
        depth_lines: Vec<(f64, f64)>,
        lights: Vec<Light>,
    ) -> SynthScene {
        // The same expression as `SynthConfig::depth_max`, bit for bit.
        let view_depth_max: Vec<f64> = depth_lines
            .iter()
            .map(|&(m, i)| m + (config.num_depth as f64 - 1.0) * i * config.interval_scale)
            .collect();
        let responses = (0..cameras.len())
            .map(|v| Response::draw(config.seed, v, config.photometric))
            .collect();
        let bounds = objects.iter().map(|o| o.shape.bounds()).collect();
        SynthScene {
            depth_min: depth_lines
                .iter()
                .map(|l| l.0)
                .fold(f64::INFINITY, f64::min),
            depth_max: view_depth_max.iter().copied().fold(0.0, f64::max),
            cameras,
            objects,
            height: config.height,
            width: config.width,
            depth_lines,
            view_depth_max,
            lights,
            responses,
            bounds,
            supersample: config.supersample,
        }
    }

    /// `true` if `depth` lies in view `view`'s valid range.
    pub fn in_view_range(&self, view: usize, depth: f64) -> bool {
        match (self.depth_lines.get(view), self.view_depth_max.get(view)) {
            (Some(&(lo, _)), Some(&hi)) => depth >= lo && depth <= hi,
            _ => false,
        }
    }

    /// The nearest hit of `ray` over all objects: `(t, unit normal, object)`.
    pub fn cast(&self, ray: &Ray) -> Option<(f64, Vector3<f64>, usize)> {
        let mut best: Option<(f64, Vector3<f64>, usize)> = None;
        for (i, o) in self.objects.iter().enumerate() {
            // Early-out: the ray misses the bounding sphere or enters it
            // beyond the nearest hit so far.
            if let Some(Some((c, r))) = self.bounds.get(i) {
                match geometry::sphere_span(ray, c, *r) {
                    None => continue,
                    Some((t0, t1)) => {
                        if t1 <= 0.0 || best.is_some_and(|(t, _, _)| t0 > t) {
                            continue;
                        }
                    }
                }
            }
            if let Some(hit) = o.shape.intersect(ray) {
                let nearer = match best {
                    Some((t, _, _)) => hit.t < t,
                    None => true,
                };
                if nearer {
                    best = Some((hit.t, hit.normal, i));
                }
            }
        }
        best
    }

    /// `true` if `depth` lies in the valid range.
    pub fn in_range(&self, depth: f64) -> bool {
        depth >= self.depth_min && depth <= self.depth_max
    }

    /// Camera `view`, or an error naming the number of cameras.
    pub fn camera(&self, view: usize) -> Result<&CamFile> {
        self.cameras.get(view).ok_or_else(|| {
            MvsError::invalid(
                "view",
                format!("view {view} of a scene with {} cameras", self.cameras.len()),
            )
        })
    }

    /// Depth map (`height · width`, row-major, 0 = no surface) of camera
    /// `view` rendered with intrinsics `k` at `height × width` — the image
    /// size, or a larger grid for DTU's full-resolution ground truth.
    pub fn render_depth(
        &self,
        view: usize,
        k: &Matrix3<f64>,
        height: usize,
        width: usize,
    ) -> Result<Vec<f64>> {
        let cam = self.camera(view)?;
        if height == 0 || width == 0 {
            return Err(MvsError::invalid(
                "size",
                format!("cannot render {height} x {width}"),
            ));
        }
        let mut depth = vec![0.0; height * width];
        depth
            .par_chunks_mut(width)
            .enumerate()
            .for_each(|(y, row)| {
                for (x, out) in row.iter_mut().enumerate() {
                    *out = self
                        .cast(&camera_ray(cam, k, x as f64, y as f64))
                        .map_or(0.0, |(t, _, _)| t);
                }
            });
        Ok(depth)
    }

    /// The colour images of camera `view` under every light in `lights`:
    /// interleaved RGB in `[0, 1]`, `height · width · 3` values each; the mean
    /// over `s × s` sub-pixel rays at offsets `(i + ½)/s − ½`.
    pub fn render_colour(&self, view: usize, lights: &[Light]) -> Result<Vec<Vec<f64>>> {
        let cam = self.camera(view)?;
        let (h, w, s) = (self.height, self.width, self.supersample);
        let mut out = vec![vec![0.0; h * w * 3]; lights.len()];
        let rows: Vec<Vec<Vec<f64>>> = (0..h)
            .into_par_iter()
            .map(|y| {
                let mut row = vec![vec![0.0; w * 3]; lights.len()];
                for x in 0..w {
                    for sy in 0..s {
                        for sx in 0..s {
                            let u = x as f64 + (sx as f64 + 0.5) / s as f64 - 0.5;
                            let v = y as f64 + (sy as f64 + 0.5) / s as f64 - 0.5;
                            let ray = camera_ray(cam, &cam.intrinsic, u, v);
                            let Some((t, n, obj)) = self.cast(&ray) else {
                                continue;
                            };
                            let p = ray.origin + ray.dir * t;
                            // Shade the side facing the viewer.
                            let n = if n.dot(&ray.dir) > 0.0 { -n } else { n };
                            let object = &self.objects[obj];
                            let albedo = object.texture.albedo_at(&p, &n);
                            let m = object.material;
                            let view_dir = -ray.dir.normalize();
                            for (l, light) in lights.iter().enumerate() {
                                let mut shade = light.ambient;
                                let mut highlight = 0.0;
                                for (dir, strength) in [
                                    (light.direction, light.diffuse),
                                    (light.fill_direction, light.fill),
                                ] {
                                    let lambert = n.dot(&dir);
                                    if strength <= 0.0 || lambert <= 0.0 {
                                        continue;
                                    }
                                    shade += strength * lambert;
                                    if m.specular > 0.0 {
                                        let half = (dir + view_dir).normalize();
                                        highlight += strength
                                            * m.specular
                                            * n.dot(&half).max(0.0).powf(m.shininess);
                                    }
                                }
                                for c in 0..3 {
                                    row[l][3 * x + c] +=
                                        (albedo[c] * shade + highlight) / (s * s) as f64;
                                }
                            }
                        }
                    }
                }
                row
            })
            .collect();
        for (y, row) in rows.into_iter().enumerate() {
            for (l, values) in row.into_iter().enumerate() {
                out[l][y * w * 3..(y + 1) * w * 3].copy_from_slice(&values);
            }
        }
        Ok(out)
    }

    /// `true` if world point `p` (on a surface) is seen by camera `view`:
    /// it projects inside the image, lies in front of the camera, and the
    /// first surface along the ray to it is `p` itself (relative 1e-7).
    /// A view that does not exist sees nothing.
    pub fn visible(&self, view: usize, p: &Vector3<f64>) -> bool {
        let Some(cam) = self.cameras.get(view) else {
            return false;
        };
        let (u, v, z) = cam.project_any(p);
        if z <= 0.0
            || u < -0.5
            || v < -0.5
            || u > self.width as f64 - 0.5
            || v > self.height as f64 - 0.5
        {
            return false;
        }
        let ray = camera_ray(cam, &cam.intrinsic, u, v);
        self.cast(&ray)
            .is_some_and(|(t, _, _)| t >= z * (1.0 - 1e-7))
    }

    /// The full-resolution GT geometry of the DTU layout for `H × W` images
    /// (see [`write`]): `(Hf, Wf, row margin, column margin)`, with
    /// `Hf = 2 (H + 2 m_y)`, `Wf = 2 (W + 2 m_x)`, margins DTU's 44 / 80
    /// pixels scaled to the image size (exact for 512 × 640 → 1200 × 1600).
    pub fn dtu_full_geometry(&self) -> (usize, usize, usize, usize) {
        let my = (self.height * 44 + 256) / 512;
        let mx = (self.width * 80 + 320) / 640;
        (
            2 * (self.height + 2 * my),
            2 * (self.width + 2 * mx),
            my,
            mx,
        )
    }

    /// Intrinsics of the full-resolution GT grid of camera `view`: the
    /// loader's `out[i, j] = in[2i, 2j]` then crop at `(m_y, m_x)` maps image
    /// pixel `(x, y)` to full pixel `(2 (x + m_x), 2 (y + m_y))`, so
    /// `K_full` rows 0–1 are `2 · K` with the centre shifted by the margin.
    pub fn dtu_full_intrinsic(&self, view: usize) -> Result<Matrix3<f64>> {
        let (_, _, my, mx) = self.dtu_full_geometry();
        let k = &self.camera(view)?.intrinsic;
        let mut full = *k;
        for c in 0..3 {
            full[(0, c)] = 2.0 * k[(0, c)];
            full[(1, c)] = 2.0 * k[(1, c)];
        }
        full[(0, 2)] = 2.0 * (k[(0, 2)] + mx as f64);
        full[(1, 2)] = 2.0 * (k[(1, 2)] + my as f64);
        Ok(full)
    }
}
