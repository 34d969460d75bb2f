//! `lamvs import colmap` on the Middlebury temple's COLMAP model
//! (`tests/fixtures/colmap_temple`, made by its `make_fixture.py` from
//! COLMAP's full TEXT output, see its README; images and GT cams from
//! `tests/fixtures/middlebury_temple`), its BIN twin, and broken models.

use mvs::data::{MvsDataset, TestConfig, TestDataset};
use mvs::eval::align::Similarity;
use mvs::import::colmap::{colmap_scene, Camera, CameraModel, ColmapImportConfig, ColmapModel};
use mvs::import::scene::{write_scene, ImportedScene};
use mvs::io::cam::read_cam;
use mvs::io::pair::read_pair;
use nalgebra::Vector3;
use std::path::{Path, PathBuf};

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures")
}

fn text_model() -> PathBuf {
    fixtures().join("colmap_temple/sparse_txt")
}

fn bin_model() -> PathBuf {
    fixtures().join("colmap_temple/sparse_bin")
}

fn temple() -> PathBuf {
    fixtures().join("middlebury_temple")
}

fn import(sparse: &Path) -> ImportedScene {
    colmap_scene(
        sparse,
        &temple().join("images"),
        &ColmapImportConfig::default(),
    )
    .unwrap()
    .0
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("lamvs_import_colmap_{}_{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Centre errors after the similarity fit equal the ones sfm_report.json
/// gives; K equals the GT K (COLMAP's principal point − 0.5).
#[test]
fn temple_cameras_match_the_ground_truth() {
    let scene = import(&text_model());
    assert_eq!(scene.views.len(), 16);
    assert!(scene.skipped.is_empty());
    let mut ours = Vec::new();
    let mut gt = Vec::new();
    for (id, v) in scene.views.iter().enumerate() {
        assert_eq!(v.name, format!("{id:08}.png"));
        let g = read_cam(&temple().join(format!("cams/{id:08}_cam.txt"))).unwrap();
        assert!(
            (v.intrinsic - g.intrinsic).abs().max() < 1e-9,
            "view {id}: K {} vs GT {}",
            v.intrinsic,
            g.intrinsic
        );
        ours.push(v.center());
        gt.push(g.center());
    }
    let err = Similarity::fit(&ours, &gt).unwrap().residuals(&ours, &gt);
    let mean = err.iter().sum::<f64>() / err.len() as f64;
    let max = err.iter().copied().fold(0.0, f64::max);
    let report: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fixtures().join("colmap_temple/sfm_report.json")).unwrap(),
    )
    .unwrap();
    let a = &report["models"][0]["alignment"];
    let (r_mean, r_max) = (
        a["centre_error_mean"].as_f64().unwrap(),
        a["centre_error_max"].as_f64().unwrap(),
    );
    println!("centre error after similarity fit: mean {mean:.6} max {max:.6} (report {r_mean:.6} / {r_max:.6})");
    assert!((mean - r_mean).abs() < 1e-6, "mean {mean} vs {r_mean}");
    assert!((max - r_max).abs() < 1e-6, "max {max} vs {r_max}");
}

/// The pixel-centre shift: sparse points projected with the imported
/// cameras land on COLMAP's keypoints minus 0.5 px.
#[test]
fn imported_cameras_reproject_onto_keypoints_minus_half_a_pixel() {
    let (model, _) = ColmapModel::read(&text_model()).unwrap();
    let scene = import(&text_model());
    let mut by_name = std::collections::HashMap::new();
    for v in &scene.views {
        by_name.insert(v.name.clone(), v);
    }
    let (mut sum, mut sum_abs, mut n) = (Vector3::zeros(), 0.0, 0.0);
    for p in model.points.values() {
        let x = Vector3::new(p.xyz[0], p.xyz[1], p.xyz[2]);
        for &(image_id, idx) in &p.track {
            let im = &model.images[&image_id];
            let v = by_name[&im.name];
            let xc =
                v.extrinsic.fixed_view::<3, 3>(0, 0) * x + v.extrinsic.fixed_view::<3, 1>(0, 3);
            let q = v.intrinsic * xc;
            let kp = im.points2d[idx as usize];
            let d = Vector3::new(q[0] / q[2] - (kp.x - 0.5), q[1] / q[2] - (kp.y - 0.5), 0.0);
            sum += d;
            sum_abs += d.norm();
            n += 1.0;
        }
    }
    let (bias, mean) = (sum / n, sum_abs / n);
    println!(
        "reprojection: mean {mean:.3} px, bias ({:.3}, {:.3}) px over {n} observations",
        bias[0], bias[1]
    );
    assert!(mean < 0.3, "mean reprojection error {mean}");
    assert!(
        bias.norm() < 0.05,
        "bias {bias} (a 0.5 px convention error shows here)"
    );
}

#[test]
fn temple_pair_agrees_with_the_ground_truth_pair() {
    let scene = import(&text_model());
    let gt = read_pair(&temple().join("pair.txt")).unwrap();
    let top3 = |ids: Vec<usize>| {
        let mut t: Vec<usize> = ids.into_iter().take(3).collect();
        t.sort();
        t
    };
    let mut agree = 0;
    for (ours, theirs) in scene.pair.entries.iter().zip(&gt.entries) {
        assert_eq!(ours.ref_id, theirs.ref_id);
        assert!(!ours.source_ids().contains(&ours.ref_id));
        agree += (top3(ours.source_ids()) == top3(theirs.source_ids())) as usize;
    }
    println!("top-3 source sets equal to GT pair.txt for {agree} of 16 views");
    assert!(agree * 10 >= 16 * 8, "{agree} of 16");
}

/// In GT units the imported ranges cover most of the GT ranges and are
/// comparably fine. The GT ranges are the depths of the bounding box's
/// corners, whose far ones are hidden behind the object, so full coverage is
/// not expected (measured offline against the scene's visual hull: 98.2–100 %
/// of its camera-facing surface points lie inside each imported range as the
/// loader extends it).
#[test]
fn temple_depth_ranges_cover_the_object() {
    let scene = import(&text_model());
    let scale = std::fs::read_to_string(fixtures().join("colmap_temple/sim3_colmap_to_gt.txt"))
        .unwrap()
        .lines()
        .nth(1)
        .unwrap()
        .trim()
        .parse::<f64>()
        .unwrap();
    for (id, v) in scene.views.iter().enumerate() {
        let g = read_cam(&temple().join(format!("cams/{id:08}_cam.txt")))
            .unwrap()
            .depth
            .unwrap();
        let (lo, hi) = (
            v.depth.depth_min * scale,
            v.depth.depth_max.unwrap() * scale,
        );
        let (glo, ghi) = (g.depth_min, g.depth_max.unwrap());
        let covered = (hi.min(ghi) - lo.max(glo)) / (ghi - glo);
        assert!(
            covered > 0.7,
            "view {id}: [{lo:.4}, {hi:.4}] covers {covered:.2} of GT [{glo:.4}, {ghi:.4}]"
        );
        let width = (hi - lo) / (ghi - glo);
        assert!(
            (0.8..1.5).contains(&width),
            "view {id}: range {} vs GT {}",
            hi - lo,
            ghi - glo
        );
        assert_eq!(v.depth.num, Some(192.0));
        assert!(
            (v.depth.depth_min + 192.0 * v.depth.interval - v.depth.depth_max.unwrap()).abs()
                < 1e-9
        );
    }
}

#[test]
fn bin_and_text_twins_import_identically() {
    let (text, f1) = ColmapModel::read(&text_model()).unwrap();
    let (bin, f2) = ColmapModel::read(&bin_model()).unwrap();
    assert_ne!(f1, f2);
    assert_eq!(text, bin);
    let (a, b) = (import(&text_model()), import(&bin_model()));
    assert_eq!(a, b);
    let (da, db) = (tmp("twin_a"), tmp("twin_b"));
    write_scene(&da, &a, &|| ()).unwrap();
    write_scene(&db, &b, &|| ()).unwrap();
    for id in 0..16 {
        for f in [
            format!("cams/{id:08}_cam.txt"),
            format!("images/{id:08}.png"),
        ] {
            assert_eq!(
                std::fs::read(da.join(&f)).unwrap(),
                std::fs::read(db.join(&f)).unwrap(),
                "{f}"
            );
        }
    }
    assert_eq!(
        std::fs::read(da.join("pair.txt")).unwrap(),
        std::fs::read(db.join("pair.txt")).unwrap()
    );
    // Pinhole images are copied bit for bit; the written scene reads back.
    assert_eq!(
        std::fs::read(da.join("images/00000003.png")).unwrap(),
        std::fs::read(temple().join("images/00000003.png")).unwrap()
    );
    let cam = read_cam(&da.join("cams/00000003_cam.txt")).unwrap();
    assert_eq!(cam.intrinsic, a.views[3].intrinsic);
    assert_eq!(read_pair(&da.join("pair.txt")).unwrap(), a.pair);
    // The test-layout loader reads the written scene.
    let ds = TestDataset::open(TestConfig::new(&da)).unwrap();
    assert_eq!(ds.len(), 16);
    let sample = ds.get(3, 0).unwrap();
    assert_eq!(sample.view_ids[0], 3);
    assert_eq!(sample.depth_values.shape(), &[192]);
    std::fs::remove_dir_all(&da).ok();
    std::fs::remove_dir_all(&db).ok();
}

/// Every truncation of a BIN file is an error naming the file, never a panic.
#[test]
fn truncated_bin_files_are_errors() {
    for name in ["cameras.bin", "images.bin", "points3D.bin"] {
        let bytes = std::fs::read(bin_model().join(name)).unwrap();
        let dir = tmp(&format!("trunc_{name}"));
        for other in ["cameras.bin", "images.bin", "points3D.bin"] {
            std::fs::copy(bin_model().join(other), dir.join(other)).unwrap();
        }
        let step = (bytes.len() / 300).max(1);
        for len in (0..bytes.len()).step_by(step).chain([bytes.len() - 1]) {
            std::fs::write(dir.join(name), &bytes[..len]).unwrap();
            let e = ColmapModel::read(&dir).unwrap_err().to_string();
            assert!(e.contains(name), "{name} cut to {len}: {e}");
        }
        // A huge count in the header is refused before allocating.
        let mut big = bytes.clone();
        big[..8].copy_from_slice(&u64::MAX.to_le_bytes());
        std::fs::write(dir.join(name), &big).unwrap();
        let e = ColmapModel::read(&dir).unwrap_err().to_string();
        assert!(e.contains("truncated or corrupt"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}

/// Copies the text model to a temporary folder, editing each file's text.
fn edited_model(name: &str, edit: impl Fn(&str, String) -> String) -> PathBuf {
    let dir = tmp(name);
    for f in ["cameras.txt", "images.txt", "points3D.txt"] {
        let text = std::fs::read_to_string(text_model().join(f)).unwrap();
        std::fs::write(dir.join(f), edit(f, text)).unwrap();
    }
    dir
}

#[test]
fn unknown_camera_models_are_named() {
    let dir = edited_model("fisheye", |f, t| {
        if f == "cameras.txt" {
            t.replace(
                "PINHOLE 640 480 1520.4000000000001 1525.9000000000001",
                "OPENCV_FISHEYE 640 480 1520.4 1525.9",
            )
        } else {
            t
        }
    });
    let e = ColmapModel::read(&dir).unwrap_err().to_string();
    assert!(
        e.contains("cameras.txt line 4") && e.contains("OPENCV_FISHEYE is not supported"),
        "{e}"
    );
    // BIN: model id 5 (OPENCV_FISHEYE).
    let bdir = tmp("fisheye_bin");
    for f in ["cameras.bin", "images.bin", "points3D.bin"] {
        std::fs::copy(bin_model().join(f), bdir.join(f)).unwrap();
    }
    let mut cams = std::fs::read(bin_model().join("cameras.bin")).unwrap();
    cams[12..16].copy_from_slice(&5i32.to_le_bytes());
    std::fs::write(bdir.join("cameras.bin"), cams).unwrap();
    let e = ColmapModel::read(&bdir).unwrap_err().to_string();
    assert!(e.contains("OPENCV_FISHEYE is not supported"), "{e}");
    // Wrong parameter count.
    let dir2 = edited_model("params", |f, t| {
        if f == "cameras.txt" {
            t.replace(" 247.37", "")
        } else {
            t
        }
    });
    let e = ColmapModel::read(&dir2).unwrap_err().to_string();
    assert!(e.contains("PINHOLE has 4 parameters"), "{e}");
    for d in [dir, bdir, dir2] {
        std::fs::remove_dir_all(d).ok();
    }
}

#[test]
fn images_missing_from_the_folder_are_listed() {
    let images = tmp("some_images");
    for id in [0, 1, 2, 5] {
        let f = format!("{id:08}.png");
        std::fs::copy(temple().join("images").join(&f), images.join(&f)).unwrap();
    }
    let e = colmap_scene(&text_model(), &images, &ColmapImportConfig::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("12 of the model's 16 images are not in this folder: 00000003.png"),
        "{e}"
    );
    std::fs::remove_dir_all(&images).ok();
}

/// An image whose observations are removed has no depth range and is skipped
/// by name; points left with one view are ignored; the rest is renumbered.
#[test]
fn images_without_points_are_skipped_and_weak_points_ignored() {
    // Image id 11 is 00000010.png.
    let dir = edited_model("no_points", |f, t| {
        if f != "points3D.txt" {
            return t;
        }
        t.lines()
            .map(|l| {
                if l.starts_with('#') {
                    return l.to_string();
                }
                let tok: Vec<&str> = l.split_whitespace().collect();
                let mut keep: Vec<&str> = tok[..8].to_vec();
                for pair in tok[8..].chunks(2) {
                    if pair[0] != "11" {
                        keep.extend_from_slice(pair);
                    }
                }
                keep.join(" ")
            })
            // A point seen by one image, and one listed twice by the same image.
            .chain([
                "99001 0 0 3 1 2 3 0.5 1 0".to_string(),
                "99002 0 0 3 1 2 3 0.5 2 0 2 0".to_string(),
            ])
            .collect::<Vec<_>>()
            .join("\n")
    });
    let (scene, report) = colmap_scene(
        &dir,
        &temple().join("images"),
        &ColmapImportConfig::default(),
    )
    .unwrap();
    assert_eq!(scene.views.len(), 15);
    assert_eq!(scene.skipped.len(), 1);
    assert_eq!(scene.skipped[0].0, "00000010.png");
    assert!(
        scene.skipped[0].1.contains("no depth range"),
        "{}",
        scene.skipped[0].1
    );
    assert_eq!(report.points_ignored, 2);
    assert_eq!(scene.views[10].name, "00000011.png");
    assert_eq!(scene.pair.entries.len(), 15);
    assert!(scene
        .pair
        .entries
        .iter()
        .all(|e| e.sources.iter().all(|&(s, _)| s < 15)));
    // A track naming an image the model lacks is an error naming the point.
    let dir2 = edited_model("bad_track", |f, t| {
        if f != "points3D.txt" {
            return t;
        }
        let mut lines: Vec<String> = t.lines().map(str::to_string).collect();
        let first = lines.iter().position(|l| !l.starts_with('#')).unwrap();
        let mut tok: Vec<&str> = lines[first].split_whitespace().collect();
        tok[8] = "99";
        lines[first] = tok.join(" ");
        lines.join("\n")
    });
    let e = ColmapModel::read(&dir2)
        .expect_err("a track naming image 99 must fail")
        .to_string();
    assert!(e.contains("point 1 is observed by image 99"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
    std::fs::remove_dir_all(&dir2).ok();
}

fn camera(model: CameraModel, params: Vec<f64>) -> Camera {
    Camera {
        id: 1,
        model,
        width: 96,
        height: 64,
        params,
    }
}

/// A bright blob drawn where the *distorted* camera sees a 3-D point lands,
/// after undistortion, where the pinhole K (MVSNet convention) projects it.
#[test]
fn undistortion_moves_features_to_the_pinhole_projection() {
    for cam in [
        camera(CameraModel::SimpleRadial, vec![80.0, 48.3, 31.6, -0.25]),
        camera(CameraModel::Radial, vec![80.0, 48.3, 31.6, -0.2, 0.05]),
        camera(
            CameraModel::Opencv,
            vec![80.0, 84.0, 47.1, 32.4, -0.2, 0.04, 0.003, -0.002],
        ),
    ] {
        assert!(!cam.is_pinhole());
        let (fx, fy, cx, cy) = cam.focal_center();
        // A point off-centre, where distortion shifts it by a few pixels.
        let (x, y) = (0.38, -0.22);
        let (xd, yd) = cam.distort(x, y);
        let (u, v) = (fx * xd + cx, fy * yd + cy); // COLMAP pixel coordinates
        let (w, h) = (cam.width, cam.height);
        let mut rgb = vec![0u8; w * h * 3];
        for i in 0..h {
            for j in 0..w {
                // Pixel (i, j) has COLMAP centre (j + 0.5, i + 0.5).
                let d2 = (j as f64 + 0.5 - u).powi(2) + (i as f64 + 0.5 - v).powi(2);
                let val = (255.0 * (-d2 / (2.0 * 1.5f64.powi(2))).exp()).round() as u8;
                rgb[(i * w + j) * 3..(i * w + j) * 3 + 3].fill(val);
            }
        }
        let out = cam.undistort_rgb8(&rgb).unwrap();
        let (mut sx, mut sy, mut s) = (0.0, 0.0, 0.0);
        for i in 0..h {
            for j in 0..w {
                let val = out[(i * w + j) * 3] as f64;
                if val > 20.0 {
                    sx += val * j as f64;
                    sy += val * i as f64;
                    s += val;
                }
            }
        }
        let k = cam.pinhole_k();
        let q = k * Vector3::new(x, y, 1.0);
        let (pu, pv) = (q[0], q[1]); // MVSNet pixel coordinates (array indices)
        let (bu, bv) = (sx / s, sy / s);
        assert!(
            (bu - pu).abs() < 0.15 && (bv - pv).abs() < 0.15,
            "{:?}: blob at ({bu:.3}, {bv:.3}), pinhole projection ({pu:.3}, {pv:.3}), distorted at ({u:.2}, {v:.2})",
            cam.model
        );
        // And the distortion moved it by more than the tolerance.
        assert!(((u - 0.5) - pu).abs() + ((v - 0.5) - pv).abs() > 1.0);
    }
    // A pinhole camera's undistortion is the identity.
    let pin = camera(CameraModel::Pinhole, vec![80.0, 84.0, 47.1, 32.4]);
    let rgb: Vec<u8> = (0..96 * 64 * 3).map(|i| (i * 7 % 251) as u8).collect();
    assert_eq!(pin.undistort_rgb8(&rgb).unwrap(), rgb);
}

/// `camera_alignment` (what `lamvs eval cams` prints) on the written
/// imported scene gives sfm_report.json's centre errors, and its similarity
/// agrees with the committed sim3_colmap_to_gt.txt; a cloud in the GT frame
/// moved into COLMAP's frame and back through the written similarity file
/// scores as the original on the silhouettes (`eval silhouette --sim3`).
#[test]
fn camera_alignment_of_the_imported_scene_moves_clouds_into_the_gt_frame() {
    use mvs::eval::align::camera_alignment;
    use mvs::eval::silhouette::silhouette_scores;
    let dir = tmp("align");
    write_scene(&dir, &import(&bin_model()), &|| ()).unwrap();
    let fit = camera_alignment(&dir, &temple()).unwrap();
    let n = fit.views.len() as f64;
    let mean = fit.views.iter().map(|v| v.1).sum::<f64>() / n;
    let report: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fixtures().join("colmap_temple/sfm_report.json")).unwrap(),
    )
    .unwrap();
    let r_mean = report["models"][0]["alignment"]["centre_error_mean"]
        .as_f64()
        .unwrap();
    assert!((mean - r_mean).abs() < 1e-6, "mean {mean} vs {r_mean}");
    assert!(
        fit.views.iter().all(|v| v.2 < 1.0),
        "axis errors {:?}",
        fit.views
    );
    let committed =
        Similarity::read(&fixtures().join("colmap_temple/sim3_colmap_to_gt.txt")).unwrap();
    assert!((fit.similarity.scale / committed.scale - 1.0).abs() < 1e-3);
    assert!((fit.similarity.rotation - committed.rotation).abs().max() < 1e-3);

    // Points on the temple in the GT frame: the GT cameras' rays through the
    // silhouette's centre of mass, at the mid depth of each view's range.
    let views =
        mvs::eval::silhouette::silhouette_views(&temple(), &temple().join("masks")).unwrap();
    let mut gt_points = Vec::new();
    for v in &views {
        let (mut sx, mut sy, mut count) = (0.0, 0.0, 0.0);
        for (i, &inside) in v.inside.iter().enumerate() {
            if inside {
                sx += (i % v.width) as f64;
                sy += (i / v.width) as f64;
                count += 1.0;
            }
        }
        let cam = read_cam(&temple().join(format!("cams/{:08}_cam.txt", v.id))).unwrap();
        let line = cam.depth_line(Path::new("cam")).unwrap();
        for step in 0..9 {
            let depth = line.depth_min + (0.3 + 0.05 * step as f64) * (192.0 * line.interval);
            let ray =
                cam.intrinsic.try_inverse().unwrap() * Vector3::new(sx / count, sy / count, 1.0);
            let x_cam = ray * (depth / ray.z);
            let r = cam.extrinsic.fixed_view::<3, 3>(0, 0).into_owned();
            let t = cam.extrinsic.fixed_view::<3, 1>(0, 3).into_owned();
            let x = r.transpose() * (x_cam - t);
            gt_points.push([x.x as f32, x.y as f32, x.z as f32]);
        }
    }
    let direct = silhouette_scores(&gt_points, &views, 1).unwrap();
    let path = dir.join("sim3.txt");
    fit.similarity.write(&path, "test").unwrap();
    let sim = Similarity::read(&path).unwrap();
    let inverse = Similarity {
        scale: 1.0 / sim.scale,
        rotation: sim.rotation.transpose(),
        translation: -(sim.rotation.transpose() * sim.translation) / sim.scale,
    };
    let round_trip: Vec<[f32; 3]> = gt_points
        .iter()
        .map(|&p| sim.apply_f32(inverse.apply_f32(p)))
        .collect();
    let moved = silhouette_scores(&round_trip, &views, 1).unwrap();
    assert!(direct.precision > 0.0 && direct.completeness > 0.0);
    assert!((direct.precision - moved.precision).abs() < 0.01);
    assert!((direct.completeness - moved.completeness).abs() < 0.01);
}
