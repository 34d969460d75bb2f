//! `lamvs eval tracks` (`mvs::eval::tracks`): depth maps scored at COLMAP
//! feature tracks re-triangulated with the ground-truth cameras.
//!
//! * A synthetic scene with exact data: surface points of `lamvs synth`'s scene
//!   projected with its GT cameras make a fake COLMAP TEXT model; the
//!   "inference" is the exact depth at half resolution. The tracks must
//!   re-triangulate onto the surface points, the median relative error must
//!   vanish, and depth scaled by 1.001 must give a median of 0.1 %.
//! * The Middlebury temple's COLMAP model (`tests/fixtures/colmap_temple/sparse_txt`,
//!   see its README) re-triangulated with the temple's GT cams.
//! * Hostile models: truncated lines, a huge count, foreign image names, a
//!   camera of the wrong size, mismatched masks.

use crate::common;

use common::TempDir;
use mvs::eval::tracks::{
    evaluate_tracks, reprojection_summary, retriangulate, score_tracks, TracksConfig,
};
use mvs::fusion::gt_layout::{write_gt_as_inference, GtLayoutConfig};
use mvs::io::cam::{read_cam, write_cam, CamFile};
use mvs::io::image::{write_gray, GrayImage};
use mvs::io::pfm::write_pfm;
use mvs::synth::geometry::camera_ray;
use mvs::synth::{generate, Layouts, SynthConfig, SynthScene};
use nalgebra::{Matrix3, Vector3, Vector4};
use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use tensor::Tensor;

const VIEWS: usize = 6;
const H: usize = 96;
const W: usize = 128;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures")
}

fn synth_config() -> SynthConfig {
    let mut config = SynthConfig::new(11, VIEWS, H, W);
    config.layouts = Layouts {
        dtu: false,
        test: true,
        blended: false,
    };
    config.supersample = 1;
    config.score_points = 200;
    config.arc_degrees = 30.0;
    config
}

/// A track of the fake model: the exact surface point and its observations
/// `(view, u, v)` in MVSNet pixels (COLMAP's are `+ 0.5`).
struct FakeTrack {
    point: Vector3<f64>,
    obs: Vec<(usize, f64, f64)>,
}

/// `(u, v, z)` of `x` in a camera file.
fn project(cam: &CamFile, x: &Vector3<f64>) -> (f64, f64, f64) {
    let c = cam.extrinsic * Vector4::new(x.x, x.y, x.z, 1.0);
    let q = cam.intrinsic * c.xyz();
    (q.x / q.z, q.y / q.z, c.z)
}

fn half_k(k: &Matrix3<f64>) -> Matrix3<f64> {
    let mut k = *k;
    for c in 0..3 {
        k[(0, c)] *= 0.5;
        k[(1, c)] *= 0.5;
    }
    k
}

/// Nearest pixel of `(u, v)` in an `h × w` map.
fn pixel(u: f64, v: f64, h: usize, w: usize) -> Option<usize> {
    let (x, y) = ((u + 0.5).floor(), (v + 0.5).floor());
    (x >= 0.0 && y >= 0.0 && x < w as f64 && y < h as f64).then(|| y as usize * w + x as usize)
}

/// Surface points on a pixel grid of every view, observed by every view
/// that sees them (≥ 2), with no two observations in one half-resolution
/// pixel of a view (so a pixel's depth can be one point's exact depth).
fn fake_tracks(scene: &SynthScene, cams: &[CamFile]) -> Vec<FakeTrack> {
    let mut taken: Vec<BTreeSet<usize>> = vec![BTreeSet::new(); VIEWS];
    let mut tracks = Vec::new();
    for v0 in 0..VIEWS {
        let cam = &scene.cameras[v0];
        for y in (3..H - 3).step_by(7) {
            for x in (3..W - 3).step_by(7) {
                // Off the pixel centres, so nothing is exact by accident.
                let ray = camera_ray(cam, &cam.intrinsic, x as f64 + 0.31, y as f64 - 0.17);
                let Some((t, _, _)) = scene.cast(&ray) else {
                    continue;
                };
                let p = ray.origin + ray.dir * t;
                let mut obs = Vec::new();
                let mut pixels = Vec::new();
                for (v, c) in cams.iter().enumerate() {
                    if !scene.visible(v, &p) {
                        continue;
                    }
                    let (u, vv, _) = project(c, &p);
                    let half = CamFile {
                        intrinsic: half_k(&c.intrinsic),
                        ..*c
                    };
                    let (hu, hv, _) = project(&half, &p);
                    let Some(i) = pixel(hu, hv, H / 2, W / 2) else {
                        continue;
                    };
                    obs.push((v, u, vv));
                    pixels.push((v, i));
                }
                if obs.len() < 2 || pixels.iter().any(|(v, i)| taken[*v].contains(i)) {
                    continue;
                }
                for (v, i) in pixels {
                    taken[v].insert(i);
                }
                tracks.push(FakeTrack { point: p, obs });
            }
        }
    }
    tracks
}

/// Writes `cameras.txt`, `images.txt`, `points3D.txt` for `tracks` (images
/// named `{v:08}.png`, identity poses: the evaluation must not use them),
/// plus images `extra` that observe nothing.
fn write_model(dir: &Path, tracks: &[FakeTrack], cam_size: (usize, usize), extra: &[&str]) {
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(
        dir.join("cameras.txt"),
        format!(
            "# Camera list\n1 PINHOLE {} {} 290.0 290.0 64.5 48.5\n",
            cam_size.0, cam_size.1
        ),
    )
    .unwrap();
    let mut keypoints: Vec<Vec<(f64, f64, usize)>> = vec![Vec::new(); VIEWS];
    let mut points = String::from("# 3D point list\n");
    for (pid, t) in tracks.iter().enumerate() {
        let _ = write!(
            points,
            "{} {:?} {:?} {:?} 128 128 128 0.1",
            pid + 1,
            t.point.x,
            t.point.y,
            t.point.z
        );
        for &(v, u, vv) in &t.obs {
            let _ = write!(points, " {} {}", v + 1, keypoints[v].len());
            // COLMAP's pixel convention: +0.5.
            keypoints[v].push((u + 0.5, vv + 0.5, pid + 1));
        }
        points.push('\n');
    }
    let mut images = String::from("# Image list\n");
    for (v, kps) in keypoints.iter().enumerate() {
        let _ = writeln!(images, "{} 1 0 0 0 0 0 0 1 {v:08}.png", v + 1);
        let line: Vec<String> = kps
            .iter()
            .map(|(u, vv, p)| format!("{u:?} {vv:?} {p}"))
            .collect();
        let _ = writeln!(images, "{}", line.join(" "));
    }
    for (k, name) in extra.iter().enumerate() {
        let _ = writeln!(images, "{} 1 0 0 0 0 0 0 1 {name}", 100 + k);
        let _ = writeln!(images, "10.5 10.5 -1");
    }
    std::fs::write(dir.join("images.txt"), images).unwrap();
    std::fs::write(dir.join("points3D.txt"), points).unwrap();
}

struct Synth {
    _tmp: TempDir,
    scene: PathBuf,
    model: PathBuf,
    out: PathBuf,
    synth: SynthScene,
    cams: Vec<CamFile>,
    tracks: Vec<FakeTrack>,
}

fn synth(name: &str) -> Synth {
    let tmp = TempDir::new(&format!("eval-tracks-{name}"));
    let config = synth_config();
    generate(&config, &tmp.path().join("data"), &|| {}).unwrap();
    let scene = tmp.path().join("data/test/scan1");
    let synth = SynthScene::build(&config, 0).unwrap();
    let cams: Vec<CamFile> = (0..VIEWS)
        .map(|v| read_cam(&scene.join(format!("cams/{v:08}_cam.txt"))).unwrap())
        .collect();
    let tracks = fake_tracks(&synth, &cams);
    let model = tmp.path().join("sparse");
    write_model(&model, &tracks, (W, H), &[]);
    let out = tmp.path().join("infer");
    Synth {
        scene,
        model,
        out,
        synth,
        cams,
        tracks,
        _tmp: tmp,
    }
}

/// The "inference" at half resolution: the exact depth rendered with the
/// halved `K`, and in the pixel of each observation that point's exact
/// depth, times `factor`; the cams with the halved `K`; final masks keeping
/// the left half of each map if `masks`. Returns the expected coverage.
fn write_inference(s: &Synth, factor: f64, masks: bool) -> f64 {
    let view_dir = s.out.join("scan1");
    let (h, w) = (H / 2, W / 2);
    let (mut kept, mut all) = (0, 0);
    for v in 0..VIEWS {
        let k = half_k(&s.cams[v].intrinsic);
        let mut depth = s.synth.render_depth(v, &k, h, w).unwrap();
        let half = CamFile {
            intrinsic: k,
            extrinsic: s.cams[v].extrinsic,
            depth: None,
        };
        for t in &s.tracks {
            if t.obs.iter().any(|o| o.0 == v) {
                let (u, vv, z) = project(&half, &t.point);
                let i = pixel(u, vv, h, w).unwrap();
                depth[i] = z;
                all += 1;
                kept += usize::from(i % w < w / 2);
            }
        }
        let depth: Vec<f32> = depth.iter().map(|&d| (d * factor) as f32).collect();
        write_pfm(
            &view_dir.join(format!("depth_est/{v:08}.pfm")),
            &Tensor::from_vec(&[h, w], depth).unwrap(),
        )
        .unwrap();
        write_cam(&view_dir.join(format!("cams/{v:08}_cam.txt")), &half).unwrap();
        let mask = view_dir.join(format!("mask/{v:08}_final.png"));
        if masks {
            let data = (0..h * w)
                .map(|i| if i % w < w / 2 { 255 } else { 0 })
                .collect();
            write_gray(
                &mask,
                &GrayImage {
                    height: h,
                    width: w,
                    data,
                },
            )
            .unwrap();
        } else {
            let _ = std::fs::remove_file(&mask);
        }
    }
    kept as f64 / all as f64
}

#[test]
fn synthetic_tracks_retriangulate_exactly_and_score_exact_depth_as_zero() {
    let s = synth("exact");
    let n_obs: usize = s.tracks.iter().map(|t| t.obs.len()).sum();
    assert!(s.tracks.len() > 150, "{} tracks", s.tracks.len());
    let set = retriangulate(&s.model, &s.scene, &TracksConfig::default()).unwrap();
    assert_eq!(set.tracks_read, s.tracks.len());
    assert_eq!(set.matched.len(), VIEWS);
    assert!(set.skipped.is_empty());
    assert_eq!(set.observations_read, n_obs);
    assert_eq!(set.observations_skipped, 0);
    // Every track comes back, on the exact surface point (the 0.5 px shift
    // done right: a wrong shift moves the point by ~1e-3 of the depth).
    assert_eq!(set.kept.len(), s.tracks.len(), "{:?}", set.dropped);
    for (t, fake) in set.kept.iter().zip(&s.tracks) {
        let rel = (t.point - fake.point).norm() / fake.point.norm().max(1.0);
        assert!(rel < 1e-9, "track {}: {} vs {}", t.id, t.point, fake.point);
        assert!(t.reproj_mean < 1e-6, "track {}: {} px", t.id, t.reproj_mean);
    }
    let (mean, _) = reprojection_summary(&set).unwrap();
    assert!(mean < 1e-6);

    // Exact depth: median ~0 (f32 storage only); all within 0.1 %.
    let coverage = write_inference(&s, 1.0, true);
    let view_dir = s.out.join("scan1");
    let scores = score_tracks(&set, &view_dir).unwrap();
    assert_eq!(scores.views.len(), VIEWS);
    assert_eq!(scores.observations, n_obs);
    assert_eq!(scores.views_with_mask, VIEWS);
    let raw = scores.raw.unwrap();
    assert_eq!(raw.count, n_obs);
    assert!(raw.median < 1e-6, "median {}", raw.median);
    assert!(raw.p90 < 1e-6, "p90 {}", raw.p90);
    assert_eq!(raw.within_0p1, 1.0);
    let cov = scores.coverage.unwrap();
    assert!((cov - coverage).abs() < 1e-12, "{cov} vs {coverage}");
    assert!(cov > 0.2 && cov < 0.8, "{cov}");
    let masked = scores.masked.unwrap();
    assert_eq!(masked.count as f64, (coverage * n_obs as f64).round());
    assert!(masked.median < 1e-6);
    for v in &scores.views {
        assert_eq!(v.outside + v.no_depth, 0, "view {}", v.id);
    }
    // Exact re-triangulation leaves no reference uncertainty to speak of.
    assert!(scores.reference_sigma_median.unwrap() < 1e-8);

    // Depth × 1.001: the median relative error is 0.1 %.
    write_inference(&s, 1.001, true);
    let scores = score_tracks(&set, &view_dir).unwrap();
    let (raw, masked) = (scores.raw.unwrap(), scores.masked.unwrap());
    assert!((raw.median - 1e-3).abs() < 1e-6, "median {}", raw.median);
    assert!(
        (masked.median - 1e-3).abs() < 1e-6,
        "median {}",
        masked.median
    );
    assert_eq!(raw.within_1, 1.0);
    // × 1.002: none within 0.1 %, all within 1 %.
    write_inference(&s, 1.002, true);
    let raw = score_tracks(&set, &view_dir).unwrap().raw.unwrap();
    assert!((raw.median - 2e-3).abs() < 1e-6, "median {}", raw.median);
    assert_eq!((raw.within_0p1, raw.within_1), (0.0, 1.0));

    // Without final masks: raw figures only.
    write_inference(&s, 1.0, false);
    let scores = score_tracks(&set, &view_dir).unwrap();
    assert_eq!(scores.views_with_mask, 0);
    assert!(scores.masked.is_none() && scores.coverage.is_none());
    assert!(scores.raw.unwrap().median < 1e-6);
    assert!(scores
        .views
        .iter()
        .all(|v| !v.has_mask && v.coverage.is_none()));

    // The JSON carries the same numbers.
    let report = evaluate_tracks(&view_dir, &s.scene, &s.model, &TracksConfig::default()).unwrap();
    let json = report.json();
    assert_eq!(json["tracks"]["kept"], s.tracks.len());
    assert!(json["masked"].is_null() && json["coverage"].is_null());
    assert_eq!(json["views"].as_array().unwrap().len(), VIEWS);
}

/// The scene's plain GT depth at full resolution (pixel-centre depths, as
/// `lamvs fuse`'s GT layout writes it): the nearest-pixel lookup alone
/// leaves a small error, from the sub-pixel offset on slanted surfaces.
#[test]
fn synthetic_gt_depth_maps_score_near_zero_at_the_nearest_pixel() {
    let s = synth("gt");
    write_gt_as_inference(
        &s.scene,
        &s.out.join("scan1"),
        GtLayoutConfig {
            noise_sigma: 0.0,
            seed: 0,
        },
    )
    .unwrap();
    let report = evaluate_tracks(
        &s.out.join("scan1"),
        &s.scene,
        &s.model,
        &TracksConfig::default(),
    )
    .unwrap();
    let raw = report.scores.raw.unwrap();
    println!(
        "GT depth at the nearest pixel: median {:.3e}, p90 {:.3e}, <= 0.1 % {:.3}",
        raw.median, raw.p90, raw.within_0p1
    );
    assert!(raw.median < 1e-3, "median {}", raw.median);
    assert!(raw.within_1 > 0.95, "{}", raw.within_1);
}

fn temple_report() -> serde_json::Value {
    let text = std::fs::read_to_string(fixtures().join("colmap_temple/sfm_report.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

/// The temple's COLMAP tracks re-triangulated with the temple's GT cams:
/// below 1 px for most, mean / median as `sfm_report.json` says.
#[test]
fn temple_tracks_retriangulate_below_a_pixel_with_the_gt_cams() {
    let set = retriangulate(
        &fixtures().join("colmap_temple/sparse_txt"),
        &fixtures().join("middlebury_temple"),
        &TracksConfig::default(),
    )
    .unwrap();
    let report = temple_report();
    let model = &report["models"][0];
    assert_eq!(set.tracks_read as u64, model["points3D"].as_u64().unwrap());
    assert_eq!(
        set.observations_read as u64,
        model["observations"].as_u64().unwrap()
    );
    assert_eq!(set.images, 16);
    assert_eq!(set.matched.len(), 16);
    for (image, view) in &set.matched {
        assert!(*image >= 1 && *view < 16);
    }
    assert!(set.skipped.is_empty());
    let d = set.dropped;
    println!(
        "temple: {} kept of {}; dropped {:?}; {:?}; sigma {:.3} px",
        set.kept.len(),
        set.tracks_read,
        d,
        reprojection_summary(&set),
        set.sigma_px
    );
    assert!(
        set.kept.len() as f64 > 0.9 * set.tracks_read as f64,
        "{} of {}",
        set.kept.len(),
        set.tracks_read
    );
    let (mean, median) = reprojection_summary(&set).unwrap();
    assert!(mean < 0.35 && median < 0.25, "{mean} {median}");

    // Without the 1 px and angle filters: the report's numbers for all tracks.
    let all = retriangulate(
        &fixtures().join("colmap_temple/sparse_txt"),
        &fixtures().join("middlebury_temple"),
        &TracksConfig {
            max_reproj: 1e9,
            min_angle_deg: 0.0,
            ..TracksConfig::default()
        },
    )
    .unwrap();
    let (mean, median) = reprojection_summary(&all).unwrap();
    let r = &model["gt_triangulation_reprojection_px"];
    println!(
        "temple, every track: {} kept, {:?}; mean {mean:.4} median {median:.4} px (report {} / {})",
        all.kept.len(),
        all.dropped,
        r["mean"],
        r["median"]
    );
    // 0.2951 / 0.1918 px here against 0.2948 / 0.1841 px in the report (whose
    // generator triangulated with its own solver).
    assert!((mean - r["mean"].as_f64().unwrap()).abs() < 0.005, "{mean}");
    assert!(
        (median - r["median"].as_f64().unwrap()).abs() < 0.015,
        "{median}"
    );
}

// ------------------------------------------------------------ hostile inputs

fn err<T: std::fmt::Debug>(r: mvs::Result<T>) -> String {
    r.unwrap_err().to_string()
}

/// Edits one file of a copy of the synthetic model.
fn edited(s: &Synth, file: &str, edit: impl Fn(String) -> String) -> PathBuf {
    let dir = s
        .model
        .with_file_name(format!("edited_{}", file.replace('.', "_")));
    std::fs::create_dir_all(&dir).unwrap();
    for f in ["cameras.txt", "images.txt", "points3D.txt"] {
        let text = std::fs::read_to_string(s.model.join(f)).unwrap();
        let text = if f == file { edit(text) } else { text };
        std::fs::write(dir.join(f), text).unwrap();
    }
    dir
}

#[test]
fn truncated_lines_are_errors_naming_file_and_line() {
    let s = synth("truncated");
    let config = TracksConfig::default();
    // A point line cut after its coordinates.
    let m = edited(&s, "points3D.txt", |t| {
        let mut lines: Vec<String> = t.lines().map(str::to_string).collect();
        lines[3] = lines[3]
            .split_whitespace()
            .take(4)
            .collect::<Vec<_>>()
            .join(" ");
        lines.join("\n")
    });
    let e = err(retriangulate(&m, &s.scene, &config));
    assert!(e.contains("points3D.txt line 4"), "{e}");
    // A track with half a pair.
    let m = edited(&s, "points3D.txt", |t| t.replacen("\n", " 3\n", 2));
    let e = err(retriangulate(&m, &s.scene, &config));
    assert!(
        e.contains("points3D.txt line 2") && e.contains("pairs"),
        "{e}"
    );
    // The last image without its keypoint line.
    let m = edited(&s, "images.txt", |t| {
        let mut lines: Vec<&str> = t.lines().collect();
        lines.pop();
        lines.join("\n")
    });
    let e = err(retriangulate(&m, &s.scene, &config));
    assert!(
        e.contains("images.txt line") && e.contains("POINTS2D"),
        "{e}"
    );
    // A keypoint triple cut short.
    let m = edited(&s, "images.txt", |t| {
        let mut lines: Vec<String> = t.lines().map(str::to_string).collect();
        lines[2].push_str(" 1.5");
        lines.join("\n")
    });
    let e = err(retriangulate(&m, &s.scene, &config));
    assert!(
        e.contains("images.txt line 3") && e.contains("triples"),
        "{e}"
    );
}

#[test]
fn huge_counts_and_indices_are_errors_not_allocations() {
    let s = synth("huge");
    let config = TracksConfig::default();
    // A header claiming 2^64 − 1 points is a comment: ignored.
    let m = edited(&s, "points3D.txt", |t| {
        format!("# Number of points: 18446744073709551615, mean track length: 1e300\n{t}")
    });
    assert_eq!(
        retriangulate(&m, &s.scene, &config).unwrap().tracks_read,
        s.tracks.len()
    );
    // A keypoint index far beyond the image's keypoints.
    let m = edited(&s, "points3D.txt", |t| {
        let mut lines: Vec<String> = t.lines().map(str::to_string).collect();
        let mut tok: Vec<String> = lines[1].split_whitespace().map(str::to_string).collect();
        tok[9] = "4294967295".into();
        lines[1] = tok.join(" ");
        lines.join("\n")
    });
    let e = err(retriangulate(&m, &s.scene, &config));
    assert!(e.contains("keypoint 4294967295"), "{e}");
    // An IMAGE_ID beyond u32.
    let m = edited(&s, "points3D.txt", |t| {
        let mut lines: Vec<String> = t.lines().map(str::to_string).collect();
        let mut tok: Vec<String> = lines[1].split_whitespace().map(str::to_string).collect();
        tok[8] = "99999999999".into();
        lines[1] = tok.join(" ");
        lines.join("\n")
    });
    let e = err(retriangulate(&m, &s.scene, &config));
    assert!(
        e.contains("points3D.txt line 2") && e.contains("IMAGE_ID"),
        "{e}"
    );
    // The BIN twin of the temple with a point count of 2^62: refused before allocating.
    let dir = s.model.with_file_name("bin");
    std::fs::create_dir_all(&dir).unwrap();
    for f in ["cameras.bin", "images.bin", "points3D.bin"] {
        std::fs::copy(
            fixtures().join("colmap_temple/sparse_bin").join(f),
            dir.join(f),
        )
        .unwrap();
    }
    let mut bytes = std::fs::read(dir.join("points3D.bin")).unwrap();
    bytes[..8].copy_from_slice(&(1u64 << 62).to_le_bytes());
    std::fs::write(dir.join("points3D.bin"), bytes).unwrap();
    let e = err(retriangulate(
        &dir,
        &fixtures().join("middlebury_temple"),
        &config,
    ));
    assert!(
        e.contains("points3D.bin") && e.contains("truncated or corrupt"),
        "{e}"
    );
}

#[test]
fn images_not_in_the_scene_are_skipped_and_reported() {
    let s = synth("foreign");
    // Two foreign images, and view 2's keypoints renamed to a view the scene lacks.
    let m = s.model.with_file_name("foreign");
    write_model(&m, &s.tracks, (W, H), &["00000099.png", "holiday.jpg"]);
    let images = std::fs::read_to_string(m.join("images.txt")).unwrap();
    std::fs::write(
        m.join("images.txt"),
        images.replace(" 00000002.png", " 00000042.png"),
    )
    .unwrap();
    let set = retriangulate(&m, &s.scene, &TracksConfig::default()).unwrap();
    assert_eq!(set.images, VIEWS + 2);
    assert_eq!(set.matched.len(), VIEWS - 1);
    let names: BTreeMap<&str, &str> = set
        .skipped
        .iter()
        .map(|i| (i.name.as_str(), i.reason.as_str()))
        .collect();
    assert_eq!(names.len(), 3, "{names:?}");
    assert!(names["00000042.png"].contains("view 42 is not"));
    assert!(names["00000099.png"].contains("view 99 is not"));
    assert!(names["holiday.jpg"].contains("file name"));
    let in_view2: usize = s
        .tracks
        .iter()
        .map(|t| t.obs.iter().filter(|o| o.0 == 2).count())
        .sum();
    assert_eq!(set.observations_skipped, in_view2);
    // Tracks left with one view are dropped as such, the rest kept.
    let one_left = s
        .tracks
        .iter()
        .filter(|t| t.obs.iter().filter(|o| o.0 != 2).count() < 2)
        .count();
    assert_eq!(set.dropped.few_views, one_left);
    assert_eq!(set.kept.len() + one_left, s.tracks.len());
    assert!(set
        .kept
        .iter()
        .all(|t| t.observations.iter().all(|o| o.view != 2)));
}

#[test]
fn outlier_tracks_and_bad_settings() {
    let s = synth("outliers");
    // One keypoint of a track of 3 or more views moved by (8, 8) px (with 2
    // views a shift along the epipolar line would only move the point):
    // dropped by the reprojection rule at 1 px, kept at 100 px.
    let k = s.tracks.iter().position(|t| t.obs.len() >= 3).unwrap();
    let m = edited(&s, "images.txt", |t| {
        let (v, u, vv) = s.tracks[k].obs[0];
        let (old, new) = (
            format!("{:?} {:?} {}", u + 0.5, vv + 0.5, k + 1),
            format!("{:?} {:?} {}", u + 8.5, vv + 8.5, k + 1),
        );
        assert!(t.contains(&old), "view {v}");
        t.replacen(&old, &new, 1)
    });
    let set = retriangulate(&m, &s.scene, &TracksConfig::default()).unwrap();
    assert_eq!(set.dropped.reprojection, 1, "{:?}", set.dropped);
    assert_eq!(set.kept.len(), s.tracks.len() - 1);
    let loose = TracksConfig {
        max_reproj: 100.0,
        ..TracksConfig::default()
    };
    assert_eq!(
        retriangulate(&m, &s.scene, &loose).unwrap().kept.len(),
        s.tracks.len()
    );
    for (bad, field) in [
        (
            TracksConfig {
                max_reproj: 0.0,
                ..TracksConfig::default()
            },
            "max_reproj",
        ),
        (
            TracksConfig {
                max_reproj: f64::NAN,
                ..TracksConfig::default()
            },
            "max_reproj",
        ),
        (
            TracksConfig {
                min_angle_deg: -1.0,
                ..TracksConfig::default()
            },
            "min_angle_deg",
        ),
    ] {
        let e = err(retriangulate(&s.model, &s.scene, &bad));
        assert!(e.starts_with(field), "{e}");
    }
}

#[test]
fn wrong_sizes_and_missing_inference_are_errors_naming_the_file() {
    let s = synth("sizes");
    let config = TracksConfig::default();
    // A COLMAP camera of another size than the scene's images.
    let m = s.model.with_file_name("small");
    write_model(&m, &s.tracks, (W / 2, H / 2), &[]);
    let e = err(retriangulate(&m, &s.scene, &config));
    assert!(
        e.contains("00000000.png") && e.contains("is 128 x 96") && e.contains("64 x 48"),
        "{e}"
    );
    // No inference at all.
    let set = retriangulate(&s.model, &s.scene, &config).unwrap();
    let e = err(score_tracks(&set, &s.out.join("scan1")));
    assert!(
        e.contains("no view with kept tracks has a depth map"),
        "{e}"
    );
    // A final mask of the wrong size.
    write_inference(&s, 1.0, true);
    let mask = s.out.join("scan1/mask/00000003_final.png");
    write_gray(
        &mask,
        &GrayImage {
            height: 5,
            width: 7,
            data: vec![255; 35],
        },
    )
    .unwrap();
    let e = err(score_tracks(&set, &s.out.join("scan1")));
    assert!(
        e.contains("00000003_final.png") && e.contains("7 x 5"),
        "{e}"
    );
    // A depth map that is not 1-channel.
    std::fs::remove_file(&mask).unwrap();
    write_pfm(
        &s.out.join("scan1/depth_est/00000001.pfm"),
        &Tensor::from_vec(&[2, 2, 3], vec![1.0; 12]).unwrap(),
    )
    .unwrap();
    let e = err(score_tracks(&set, &s.out.join("scan1")));
    assert!(e.contains("00000001.pfm"), "{e}");
}
