//! Rich synthetic scenes: every new shape's ray intersection against a
//! brute-force twin, rigs that see their objects, determinism of `generate`
//! with the rich preset, and the corpus's samples (GT coverage, depth range,
//! reprojection into a source view).

use crate::common;
use common::{TempDir, XorShift};

use mvs::data::MvsDataset;
use mvs::synth::geometry::{camera_ray, HeightField, Ray, Shape};
use mvs::synth::{generate, CorpusConfig, Layouts, Rig, SynthConfig, SynthCorpus, SynthScene};
use nalgebra::{Matrix3, Rotation3, Vector3};

fn uniform(rng: &mut XorShift, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * (rng.next() >> 11) as f64 / (1u64 << 53) as f64
}

fn unit(rng: &mut XorShift) -> Vector3<f64> {
    loop {
        let v = Vector3::new(
            uniform(rng, -1.0, 1.0),
            uniform(rng, -1.0, 1.0),
            uniform(rng, -1.0, 1.0),
        );
        if v.norm() > 0.1 && v.norm() < 1.0 {
            return v.normalize();
        }
    }
}

/// First crossing of `inside` along the ray by marching `steps` steps
/// over `[t0, t1]`, refined by bisection; `None` if never inside.
fn march(ray: &Ray, inside: &dyn Fn(&Vector3<f64>) -> bool, t0: f64, t1: f64) -> Option<f64> {
    let steps = 20_000;
    let at = |t: f64| ray.origin + ray.dir * t;
    let mut prev = t0;
    for s in 1..=steps {
        let t = t0 + (t1 - t0) * s as f64 / steps as f64;
        if inside(&at(t)) {
            let (mut lo, mut hi) = (prev, t);
            for _ in 0..80 {
                let mid = 0.5 * (lo + hi);
                if inside(&at(mid)) {
                    hi = mid;
                } else {
                    lo = mid;
                }
            }
            return Some(hi);
        }
        prev = t;
    }
    None
}

/// Random rays from outside towards the bounding sphere: the analytic hit
/// agrees with the march (hit or miss, and `t`), and the normal points out.
fn check_shape(name: &str, shape: &Shape, inside: &dyn Fn(&Vector3<f64>) -> bool, seed: u64) {
    let (c, r) = shape.bounds().unwrap();
    let mut rng = XorShift(seed);
    let (mut agree, mut hits, total) = (0, 0, 400);
    for _ in 0..total {
        let origin = c + unit(&mut rng) * (3.0 * r);
        let aim = c + unit(&mut rng) * (r * uniform(&mut rng, 0.0, 1.0));
        let ray = Ray {
            origin,
            dir: (aim - origin) * uniform(&mut rng, 0.5, 2.0) / (3.0 * r),
        };
        let dn = ray.dir.norm();
        let span = 4.0 * r / dn;
        let got = shape.intersect(&ray);
        let want = march(&ray, inside, 1e-9, 2.0 * span);
        match (got, want) {
            (Some(h), Some(t)) => {
                let err = (h.t - t).abs() * dn;
                assert!(err < 1e-6 * r, "{name}: t {} vs march {t} ({err})", h.t);
                let p = ray.origin + ray.dir * h.t;
                let eps = 1e-5 * r;
                assert!(
                    (h.normal.norm() - 1.0).abs() < 1e-9,
                    "{name}: normal not unit"
                );
                assert!(
                    !inside(&(p + h.normal * eps)),
                    "{name}: normal points inward"
                );
                agree += 1;
                hits += 1;
            }
            (None, None) => agree += 1,
            _ => {}
        }
    }
    // Grazing rays may cross a sliver thinner than one march step.
    assert!(
        agree * 100 >= total * 98,
        "{name}: {agree} of {total} agree"
    );
    assert!(
        hits > total / 5,
        "{name}: only {hits} hits; the test rays miss"
    );
}

#[test]
fn new_shapes_match_a_brute_force_march() {
    let a = Vector3::new(0.3, -0.8, 0.5).normalize();
    let c = Vector3::new(1.0, 2.0, 30.0);
    let (h, r) = (2.0, 1.5);
    let cyl = Shape::Cylinder {
        center: c,
        axis: a,
        half_height: h,
        radius: r,
    };
    let inside_cyl = move |p: &Vector3<f64>| {
        let q = p - c;
        let y = q.dot(&a);
        y.abs() <= h && (q - a * y).norm() <= r
    };
    check_shape("cylinder", &cyl, &inside_cyl, 1);
    let height = 3.0;
    let cone = Shape::Cone {
        base: c,
        axis: a,
        height,
        radius: r,
    };
    let inside_cone = move |p: &Vector3<f64>| {
        let q = p - c;
        let y = q.dot(&a);
        (0.0..=height).contains(&y) && (q - a * y).norm() <= r * (1.0 - y / height)
    };
    check_shape("cone", &cone, &inside_cone, 2);
    let axes = Rotation3::new(Vector3::new(0.4, 1.1, -0.3)).into_inner();
    let (major, minor) = (2.0, 0.6);
    let torus = Shape::Torus {
        center: c,
        axes,
        major,
        minor,
    };
    let inside_torus = move |p: &Vector3<f64>| {
        let q = axes * (p - c);
        (q.x.hypot(q.y) - major).hypot(q.z) <= minor
    };
    check_shape("torus", &torus, &inside_torus, 3);
    let disc = Shape::Disc {
        center: c,
        normal: a,
        radius: r,
    };
    // A disc has no inside; check it against the plane + radius directly.
    let mut rng = XorShift(4);
    for _ in 0..200 {
        let o = c + unit(&mut rng) * 5.0;
        let ray = Ray {
            origin: o,
            dir: c + unit(&mut rng) * 2.0 - o,
        };
        let t = a.dot(&(c - o)) / a.dot(&ray.dir);
        let hit = t > 0.0 && (o + ray.dir * t - c).norm() <= r;
        let got = disc.intersect(&ray);
        assert_eq!(got.is_some(), hit);
        if let Some(g) = got {
            assert!((g.t - t).abs() < 1e-9);
        }
    }
}

#[test]
fn terrain_dda_matches_all_triangles() {
    let mut rng = XorShift(9);
    let (nx, ny) = (13, 9);
    let heights: Vec<f64> = (0..(nx + 1) * (ny + 1))
        .map(|_| uniform(&mut rng, -0.6, 0.6))
        .collect();
    let axes: Matrix3<f64> = Rotation3::new(Vector3::new(0.3, -0.2, 0.9)).into_inner();
    let origin = Vector3::new(-2.0, 1.0, 20.0);
    let field = HeightField::new(origin, axes, 0.5, nx, ny, heights).unwrap();
    let tris = field.triangles();
    let shape = Shape::Terrain(Box::new(field));
    let (c, r) = shape.bounds().unwrap();
    let mut hits = 0;
    for _ in 0..400 {
        let o = c + unit(&mut rng) * (2.5 * r);
        let ray = Ray {
            origin: o,
            dir: c + unit(&mut rng) * r - o,
        };
        // Brute force in the local frame over every triangle (Möller–Trumbore).
        let (lo, ld) = (axes * (o - origin), axes * ray.dir);
        let mut best = f64::INFINITY;
        for [a, b, cc] in &tris {
            let (e1, e2) = (b - a, cc - a);
            let p = ld.cross(&e2);
            let det = e1.dot(&p);
            if det.abs() < 1e-300 {
                continue;
            }
            let s = lo - a;
            let u = s.dot(&p) / det;
            let q = s.cross(&e1);
            let v = ld.dot(&q) / det;
            let t = e2.dot(&q) / det;
            if (0.0..=1.0).contains(&u) && v >= 0.0 && u + v <= 1.0 && t > 1e-9 {
                best = best.min(t);
            }
        }
        match shape.intersect(&ray) {
            Some(h) => {
                assert!(
                    (h.t - best).abs() < 1e-9 * best,
                    "terrain t {} vs {best}",
                    h.t
                );
                hits += 1;
            }
            None => assert!(best.is_infinite(), "terrain missed a hit at {best}"),
        }
    }
    assert!(hits > 50, "only {hits} rays hit the terrain");
    assert!(HeightField::new(origin, axes, 0.5, 2, 2, vec![0.0; 5]).is_none());
}

#[test]
fn known_depths_and_normals() {
    let z = Vector3::new(0.0, 0.0, 1.0);
    let ray = Ray {
        origin: Vector3::zeros(),
        dir: z,
    };
    let cyl = Shape::Cylinder {
        center: Vector3::new(0.0, 0.0, 10.0),
        axis: z,
        half_height: 2.0,
        radius: 1.0,
    };
    let h = cyl.intersect(&ray).unwrap();
    assert!((h.t - 8.0).abs() < 1e-12 && (h.normal + z).norm() < 1e-12);
    let cone = Shape::Cone {
        base: Vector3::new(0.0, 0.0, 10.0),
        axis: -z,
        height: 4.0,
        radius: 2.0,
    };
    // Along the axis towards the apex at z = 6.
    assert!((cone.intersect(&ray).unwrap().t - 6.0).abs() < 1e-9);
    let torus = Shape::Torus {
        center: Vector3::new(0.0, 0.0, 10.0),
        axes: Matrix3::identity(),
        major: 3.0,
        minor: 1.0,
    };
    assert!(torus.intersect(&ray).is_none(), "through the hole");
    let side = Ray {
        origin: Vector3::new(-10.0, 0.0, 10.0),
        dir: Vector3::new(1.0, 0.0, 0.0),
    };
    let h = torus.intersect(&side).unwrap();
    assert!(
        (h.t - 6.0).abs() < 1e-9,
        "torus outer rim at x = -4: t {}",
        h.t
    );
    assert!((h.normal - Vector3::new(-1.0, 0.0, 0.0)).norm() < 1e-9);
}

fn rich(seed: u64, rig: Rig, h: usize, w: usize) -> SynthConfig {
    let mut c = SynthConfig::rich(seed, 10, h, w);
    c.rig = rig;
    c.supersample = 1;
    c.score_points = 200;
    c
}

#[test]
fn every_rig_sees_its_objects() {
    for rig in [Rig::Arc, Rig::Ring, Rig::Forward] {
        for seed in 0..4 {
            let c = rich(seed, rig, 32, 40);
            let scene = SynthScene::build(&c, 0).unwrap();
            let background = scene
                .objects
                .iter()
                .take_while(|o| {
                    matches!(
                        o.shape,
                        Shape::Plane { .. } | Shape::Disc { .. } | Shape::Terrain(_)
                    )
                })
                .count();
            for v in 0..scene.cameras.len() {
                let cam = &scene.cameras[v];
                let depth = scene.render_depth(v, &cam.intrinsic, 32, 40).unwrap();
                let valid = depth
                    .iter()
                    .filter(|&&d| d > 0.0 && scene.in_view_range(v, d))
                    .count();
                let hit = depth.iter().filter(|&&d| d > 0.0).count();
                // Every surface depth is inside the view's range.
                assert_eq!(
                    valid, hit,
                    "{rig:?} seed {seed} view {v}: depth outside its range"
                );
                assert!(
                    hit * 4 >= depth.len(),
                    "{rig:?} seed {seed} view {v}: {hit} surface pixels"
                );
                // Some pixel sees a (non-background) object.
                let objects = (0..32 * 40)
                    .filter(|&i| {
                        let ray = camera_ray(cam, &cam.intrinsic, (i % 40) as f64, (i / 40) as f64);
                        scene.cast(&ray).is_some_and(|(_, _, o)| o >= background)
                    })
                    .count();
                assert!(
                    objects * 20 >= depth.len(),
                    "{rig:?} seed {seed} view {v}: objects on {objects} pixels"
                );
            }
        }
    }
}

#[test]
fn rich_generation_is_deterministic_and_seeded() {
    let mut c = rich(5, Rig::Mixed, 32, 40);
    c.layouts = Layouts {
        dtu: false,
        test: true,
        blended: false,
    };
    let run = |c: &SynthConfig, name: &str| {
        let dir = TempDir::new(name);
        generate(c, dir.path(), &|| {}).unwrap();
        let img = std::fs::read(dir.path().join("test/scan1/images/00000003.png")).unwrap();
        let cam = std::fs::read(dir.path().join("test/scan1/cams/00000003_cam.txt")).unwrap();
        let pair = std::fs::read(dir.path().join("test/scan1/pair.txt")).unwrap();
        (img, cam, pair)
    };
    let a = run(&c, "rich-a");
    assert_eq!(a, run(&c, "rich-b"));
    c.seed = 6;
    let b = run(&c, "rich-c");
    assert_ne!(a.0, b.0);
    assert_ne!(a.1, b.1);
}

#[test]
fn corpus_samples_have_supervision_inside_their_range() {
    let mut cc = CorpusConfig::new(100, 6, 32, 40, 5);
    cc.synth.views = 10;
    cc.synth.score_points = 200;
    let corpus = SynthCorpus::new(cc.clone()).unwrap();
    let mut coverage = 0.0;
    for s in 0..6 {
        let index = s * 10 + s % 10;
        let sample = corpus.get(index, 3).unwrap();
        let gt = sample.gt.as_ref().unwrap();
        let dv = sample.depth_values.data();
        let (lo, hi) = (dv[0], dv[dv.len() - 1]);
        let (d, m) = (gt.depth[2].data(), gt.mask[2].data());
        let valid = m.iter().filter(|&&x| x > 0.5).count();
        coverage += valid as f64 / m.len() as f64;
        for (&di, &mi) in d.iter().zip(m) {
            if mi > 0.5 {
                assert!(
                    di >= lo * (1.0 - 1e-6) && di <= hi * (1.0 + 1e-6),
                    "GT {di} outside {lo}..{hi}"
                );
            }
        }
        // Reproject valid reference pixels into the first source: the
        // source's own ray to the point meets a surface no nearer than it.
        let scene = SynthScene::build(&cc.scene_config(s), 0).unwrap();
        let (r, src) = (sample.view_ids[0], sample.view_ids[1]);
        let (cr, cs) = (&scene.cameras[r], &scene.cameras[src]);
        let (mut seen, mut consistent) = (0, 0);
        for (i, (&di, &mi)) in d.iter().zip(m).enumerate() {
            if mi < 0.5 {
                continue;
            }
            let ray = camera_ray(cr, &cr.intrinsic, (i % 40) as f64, (i / 40) as f64);
            let p = ray.origin + ray.dir * di as f64;
            let (u, v, z) = cs.project_any(&p);
            if z <= 0.0 || u < 0.0 || v < 0.0 || u > 39.0 || v > 31.0 {
                continue;
            }
            seen += 1;
            let t = scene
                .cast(&camera_ray(cs, &cs.intrinsic, u, v))
                .map_or(f64::INFINITY, |h| h.0);
            if t >= z * (1.0 - 1e-4) {
                consistent += 1;
            } else {
                // Occluded in the source: the occluder lies strictly in front.
                assert!(t < z, "depth {t} vs {z}");
            }
            // The reference point itself lies on a surface: f32 rounding only.
            let back = scene.cast(&ray).map(|h| h.0).unwrap();
            assert!((back - di as f64).abs() < 1e-5 * back);
        }
        assert!(
            seen > 0 && consistent * 3 > seen,
            "scene {s}: {consistent} of {seen} reproject"
        );
    }
    assert!(coverage / 6.0 > 0.4, "mean GT coverage {}", coverage / 6.0);
}
