//! Synthetic scenes: determinism, exact and mutually consistent ground
//! truth, sensible view selection, and every loader on the generated
//! layouts. Scenes are 64 × 80 with 12 views (a fraction of a second each).

use crate::common;
use common::TempDir;

use mvs::data::views::training_sources;
use mvs::data::{
    BlendedConfig, BlendedDataset, DtuTrainConfig, DtuTrainDataset, MvsDataset, TestConfig,
    TestDataset,
};
use mvs::io::cam::read_cam;
use mvs::io::image::{read_gray, read_rgb};
use mvs::io::pair::read_pair;
use mvs::io::pfm::read_pfm;
use mvs::synth::geometry::{camera_ray, Shape};
use mvs::synth::{generate, SynthConfig, SynthScene};
use nalgebra::Vector3;
use std::path::Path;
use tensor::Tensor;

const H: usize = 64;
const W: usize = 80;
const VIEWS: usize = 12;

fn config(seed: u64) -> SynthConfig {
    SynthConfig::new(seed, VIEWS, H, W)
}

fn make(name: &str, config: &SynthConfig) -> TempDir {
    let dir = TempDir::new(name);
    let names = generate(config, dir.path(), &|| {}).unwrap();
    assert_eq!(names, vec!["scan1".to_string()]);
    dir
}

fn files(root: &Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push(p.strip_prefix(root).unwrap().to_path_buf());
            }
        }
    }
    out.sort();
    out
}

#[test]
fn generation_is_deterministic_and_seeded() {
    let a = make("det-a", &config(7));
    let b = make("det-b", &config(7));
    let c = make("det-c", &config(8));
    let list = files(a.path());
    assert_eq!(list, files(b.path()));
    // dtu: 12 cams + pair + 84 images + 24 GT + list; test: 12·4 + pair + list + gt_points.ply;
    // blended: 12·3 + pair + list; synth.txt, synth.complete
    assert_eq!(
        list.len(),
        12 + 1 + 84 + 24 + 1 + 48 + 1 + 1 + 1 + 36 + 1 + 1 + 1 + 1
    );
    for f in &list {
        assert_eq!(
            std::fs::read(a.path().join(f)).unwrap(),
            std::fs::read(b.path().join(f)).unwrap(),
            "{}",
            f.display()
        );
    }
    let img = "test/scan1/images/00000000.png";
    assert_ne!(
        std::fs::read(a.path().join(img)).unwrap(),
        std::fs::read(c.path().join(img)).unwrap()
    );
}

/// Reprojects every valid pixel of view `i` into view `j` and compares its
/// depth there with view `j`'s stored depth (bilinear in inverse depth, which
/// is exact on planes; curved surfaces are skipped since interpolating across
/// a 3.6-unit pixel of a 30-unit sphere is off by up to ~0.5 %). Returns
/// (points compared, valid pixels of i).
fn check_pair(
    dir: &Path,
    scene: &SynthScene,
    i: usize,
    j: usize,
    cx_error: f64,
) -> (usize, usize, f64) {
    let cam = |v: usize| read_cam(&dir.join(format!("test/scan1/cams/{v:08}_cam.txt"))).unwrap();
    let depth = |v: usize| read_pfm(&dir.join(format!("test/scan1/depth_gt/{v:08}.pfm"))).unwrap();
    let mask =
        |v: usize| read_gray(&dir.join(format!("test/scan1/depth_gt/{v:08}_mask.png"))).unwrap();
    let (ci, mut cj) = (cam(i), cam(j));
    cj.intrinsic[(0, 2)] += cx_error;
    let (di, dj, mi, mj) = (depth(i), depth(j), mask(i), mask(j));
    let ki_inv = ci.intrinsic.try_inverse().unwrap();
    let ri = ci.extrinsic.fixed_view::<3, 3>(0, 0).into_owned();
    let ti = ci.extrinsic.fixed_view::<3, 1>(0, 3).into_owned();
    let rj = cj.extrinsic.fixed_view::<3, 3>(0, 0).into_owned();
    let tj = cj.extrinsic.fixed_view::<3, 1>(0, 3).into_owned();
    let (mut compared, mut valid, mut max_rel) = (0, 0, 0f64);
    for y in 0..H {
        for x in 0..W {
            if mi.data[y * W + x] != 255 {
                continue;
            }
            valid += 1;
            let d = di.data()[y * W + x] as f64;
            let world = ri.transpose() * (ki_inv * Vector3::new(x as f64, y as f64, 1.0) * d - ti);
            let pc = rj * world + tj;
            let q = cj.intrinsic * pc;
            let (u, v, z) = (q.x / q.z, q.y / q.z, pc.z);
            // Visible in j: the first surface along j's ray through the point is the point.
            let sc = &scene.cameras[j];
            let ray = camera_ray(sc, &sc.intrinsic, u, v);
            let hit = scene.cast(&ray);
            let visible = z > 0.0 && hit.is_some_and(|(t, _, _)| t >= z * (1.0 - 1e-5));
            if !visible || u < 0.0 || v < 0.0 || u >= (W - 1) as f64 || v >= (H - 1) as f64 {
                continue;
            }
            let (x0, y0) = (u.floor() as usize, v.floor() as usize);
            let corners = [(x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)];
            let ds: Vec<f64> = corners
                .iter()
                .map(|&(cx, cy)| dj.data()[cy * W + cx] as f64)
                .collect();
            // Only where all 4 pixels see one planar face, where inverse depth is
            // affine in pixel coordinates and the interpolation is exact.
            let faces: Vec<Option<(usize, Vector3<f64>)>> = corners
                .iter()
                .map(|&(cx, cy)| {
                    scene
                        .cast(&camera_ray(sc, &sc.intrinsic, cx as f64, cy as f64))
                        .map(|(_, n, o)| (o, n))
                })
                .collect();
            let planar = match hit.map(|(_, n, o)| (o, n)) {
                Some((o, n)) => {
                    !matches!(scene.objects[o].shape, Shape::Sphere { .. })
                        && faces
                            .iter()
                            .all(|f| f.is_some_and(|(o2, n2)| o2 == o && (n2 - n).norm() < 1e-9))
                }
                None => false,
            };
            if !planar || corners.iter().any(|&(cx, cy)| mj.data[cy * W + cx] != 255) {
                continue;
            }
            let (ax, ay) = (u - x0 as f64, v - y0 as f64);
            let inv = (1.0 - ax) * (1.0 - ay) / ds[0]
                + ax * (1.0 - ay) / ds[1]
                + (1.0 - ax) * ay / ds[2]
                + ax * ay / ds[3];
            max_rel = max_rel.max((1.0 / inv - z).abs() / z);
            compared += 1;
        }
    }
    (compared, valid, max_rel)
}

#[test]
fn gt_depth_is_consistent_across_views() {
    let cfg = config(3);
    let dir = make("consistency", &cfg);
    let scene = SynthScene::build(&cfg, 0).unwrap();
    let pair = read_pair(&dir.path().join("test/scan1/pair.txt")).unwrap();
    for i in [0, 5, 11] {
        let ranked = pair.entries[i].source_ids();
        for &j in &ranked[..3] {
            let (compared, valid, max_rel) = check_pair(dir.path(), &scene, i, j, 0.0);
            assert!(valid > H * W / 2, "view {i}: only {valid} valid pixels");
            assert!(
                compared * 3 > valid,
                "views {i}->{j}: only {compared} of {valid} pixels compared"
            );
            eprintln!("views {i}->{j}: {compared} of {valid} valid pixels compared, max relative difference {max_rel:.2e}");
            assert!(
                max_rel < 1e-5,
                "views {i}->{j}: relative depth disagreement {max_rel}"
            );
            // Control: a camera off by one pixel is caught.
            let (_, _, off) = check_pair(dir.path(), &scene, i, j, 1.0);
            assert!(
                off > 1e-3,
                "views {i}->{j}: a 1-pixel error went unnoticed ({off})"
            );
        }
    }
}

#[test]
fn pair_file_ranks_geometric_neighbours() {
    let dir = make("pair", &config(4));
    let pair = read_pair(&dir.path().join("test/scan1/pair.txt")).unwrap();
    assert_eq!(
        pair,
        read_pair(&dir.path().join("dtu/Cameras/pair.txt")).unwrap()
    );
    assert_eq!(pair.entries.len(), VIEWS);
    let centers: Vec<Vector3<f64>> = (0..VIEWS)
        .map(|v| {
            read_cam(&dir.path().join(format!("test/scan1/cams/{v:08}_cam.txt")))
                .unwrap()
                .center()
        })
        .collect();
    for (i, e) in pair.entries.iter().enumerate() {
        assert_eq!(e.ref_id, i);
        assert_eq!(e.sources.len(), 10);
        assert!(e.sources.iter().all(|&(j, _)| j != i && j < VIEWS));
        assert!(
            e.sources.windows(2).all(|w| w[0].1 >= w[1].1),
            "scores must descend: {:?}",
            e.sources
        );
        assert!(e.sources[0].1 > 0.0);
        // The best source is among the 3 cameras closest to the reference.
        let mut by_distance: Vec<usize> = (0..VIEWS).filter(|&j| j != i).collect();
        by_distance.sort_by(|&a, &b| {
            (centers[a] - centers[i])
                .norm()
                .total_cmp(&(centers[b] - centers[i]).norm())
        });
        assert!(
            by_distance[..3].contains(&e.sources[0].0),
            "view {i}: best {:?}, nearest {:?}",
            e.sources[0],
            &by_distance[..3]
        );
    }
}

#[test]
fn dtu_loader_reproduces_exact_depth_and_follows_the_recipe() {
    let dir = make("dtu", &config(5));
    let root = dir.path().join("dtu");
    let ds = DtuTrainDataset::open(DtuTrainConfig::new(&root, vec!["scan1".into()])).unwrap();
    assert_eq!(ds.len(), VIEWS * 7);
    let pair = read_pair(&root.join("Cameras/pair.txt")).unwrap();
    for index in [0, 8, 40, 83] {
        let s = ds.get(index, 99).unwrap();
        let (ref_id, light) = (pair.entries[index / 7].ref_id, index % 7);
        assert_eq!(
            (s.view_ids[0], s.light, s.scene.as_str()),
            (ref_id, Some(light), "scan1")
        );
        // Sources: ranks 0, 1, 8, 9 in some order.
        let mut got = s.view_ids[1..].to_vec();
        let mut want = training_sources(&pair.entries[index / 7].source_ids(), 5).unwrap();
        got.sort();
        want.sort();
        assert_eq!(got, want);
        assert_eq!(s.images.shape(), &[5, 3, H, W]);
        let img = read_rgb(&root.join(format!(
            "Rectified/scan1_train/rect_{:03}_{light}_r5000.png",
            ref_id + 1
        )))
        .unwrap();
        assert_eq!(&s.images.data()[..3 * H * W], img.data());
        // Stage intrinsics: as read, × 2, × 4; stage 3 equals the full-size K of the test layout.
        let cam = read_cam(&root.join(format!("Cameras/train/{ref_id:08}_cam.txt"))).unwrap();
        let full = read_cam(
            &dir.path()
                .join(format!("test/scan1/cams/{ref_id:08}_cam.txt")),
        )
        .unwrap();
        for (stage, f) in [1f32, 2.0, 4.0].into_iter().enumerate() {
            let k = &s.proj[stage].data()[16..32];
            assert_eq!(k[0], cam.intrinsic[(0, 0)] as f32 * f);
            assert_eq!(k[6], cam.intrinsic[(1, 2)] as f32 * f);
            assert_eq!(k[10], 1.0);
            assert_eq!(k[15], 0.0);
        }
        let k3 = &s.proj[2].data()[16..32];
        assert!((k3[2] - full.intrinsic[(0, 2)] as f32).abs() < 1e-4);
        // Hypotheses: 425 + 2.65 j (float32 arange), L = 192.
        assert_eq!(s.depth_values.shape(), &[192]);
        assert_eq!(s.depth_values.data()[0], 425.0);
        assert_eq!(s.depth_values.data()[1], 427.65);
        // GT: halve, crop, every n-th — must give back the image-resolution depth exactly.
        let gt = s.gt.as_ref().unwrap();
        let shapes: Vec<&[usize]> = gt.depth.iter().map(|t| t.shape()).collect();
        assert_eq!(shapes, vec![&[H / 4, W / 4][..], &[H / 2, W / 2], &[H, W]]);
        let exact = read_pfm(
            &dir.path()
                .join(format!("test/scan1/depth_gt/{ref_id:08}.pfm")),
        )
        .unwrap();
        let exact_mask = read_gray(
            &dir.path()
                .join(format!("test/scan1/depth_gt/{ref_id:08}_mask.png")),
        )
        .unwrap();
        let mut max_rel = 0f32;
        for p in 0..H * W {
            let (a, b) = (gt.depth[2].data()[p], exact.data()[p]);
            assert_eq!(a > 0.0, b > 0.0, "pixel {p}: hit in one rendering only");
            if b > 0.0 {
                max_rel = max_rel.max((a - b).abs() / b);
            }
            assert_eq!(
                gt.mask[2].data()[p],
                if exact_mask.data[p] == 255 { 1.0 } else { 0.0 },
                "mask pixel {p}"
            );
        }
        assert!(
            max_rel < 1e-6,
            "DTU-pipeline depth differs from the exact depth by {max_rel}"
        );
        for y in 0..H / 4 {
            for x in 0..W / 4 {
                assert_eq!(
                    gt.depth[0].data()[y * (W / 4) + x],
                    gt.depth[2].data()[4 * y * W + 4 * x]
                );
                assert_eq!(
                    gt.mask[1].data()[y * (W / 2) + x],
                    gt.mask[2].data()[2 * y * W + 2 * x]
                );
            }
        }
        let valid = gt.mask[2].data().iter().filter(|&&m| m == 1.0).count();
        assert!(valid > H * W / 2, "only {valid} valid pixels");
    }
    // The shuffle is a function of (seed, index): fresh seeds give other orders.
    let orders: std::collections::HashSet<Vec<usize>> = (0..12)
        .map(|seed| ds.get(3, seed).unwrap().view_ids)
        .collect();
    assert!(orders.len() > 4, "{orders:?}");
    assert_eq!(
        ds.get(3, 5).unwrap().view_ids,
        ds.get(3, 5).unwrap().view_ids
    );
    // Light 0 is brighter than light 6 (the brightness falls with the index).
    let mean = |t: &Tensor| t.data().iter().sum::<f32>() / t.numel() as f32;
    assert!(mean(&ds.get(0, 0).unwrap().images) > mean(&ds.get(6, 0).unwrap().images) + 0.05);
}

#[test]
fn test_layout_loader_resizes_synthetic_scene() {
    let dir = make("test-layout", &config(6));
    let scene_dir = dir.path().join("test/scan1");
    let ds = TestDataset::open(TestConfig::new(&scene_dir)).unwrap();
    assert_eq!(ds.len(), VIEWS);
    let s = ds.get(2, 0).unwrap();
    let pair = read_pair(&scene_dir.join("pair.txt")).unwrap();
    assert_eq!(s.view_ids[0], 2);
    assert_eq!(&s.view_ids[1..], &pair.entries[2].source_ids()[..4]);
    // 64 × 80 floors to 64 × 64: x stretched by 0.8, y unchanged.
    assert_eq!(s.images.shape(), &[5, 3, 64, 64]);
    let cam = read_cam(&scene_dir.join("cams/00000002_cam.txt")).unwrap();
    let k1 = &s.proj[0].data()[16..32];
    assert_eq!(k1[0], cam.intrinsic[(0, 0)] as f32 * 0.25 * 0.8);
    assert_eq!(k1[2], cam.intrinsic[(0, 2)] as f32 * 0.25 * 0.8);
    assert_eq!(k1[5], cam.intrinsic[(1, 1)] as f32 * 0.25);
    // 4-value depth line 425 2.5 192 905 → 425 + 2.65 j.
    assert_eq!(s.depth_values.data()[1], 427.65);
    let gt = s.gt.as_ref().unwrap();
    assert_eq!(gt.depth[0].shape(), &[16, 16]);
    assert_eq!(gt.mask[2].shape(), &[64, 64]);
    assert!(gt.mask[2].data().iter().all(|&m| m == 0.0 || m == 1.0));
    // The same scene at 64 × 96 needs no resize.
    let mut cfg = config(6);
    cfg.width = 96;
    cfg.layouts.dtu = false;
    cfg.layouts.blended = false;
    let dir96 = make("test-layout-96", &cfg);
    let s = TestDataset::open(TestConfig::new(dir96.path().join("test/scan1")))
        .unwrap()
        .get(0, 0)
        .unwrap();
    assert_eq!(s.images.shape(), &[5, 3, 64, 96]);
    let img = read_rgb(&dir96.path().join("test/scan1/images/00000000.png")).unwrap();
    assert_eq!(&s.images.data()[..3 * 64 * 96], img.data());
    let exact = read_pfm(&dir96.path().join("test/scan1/depth_gt/00000000.pfm")).unwrap();
    assert_eq!(s.gt.unwrap().depth[2], exact);
}

#[test]
fn blended_loader_on_synthetic_scene() {
    let dir = make("blended", &config(9));
    let root = dir.path().join("blended");
    let mut config = BlendedConfig::new(&root, vec!["scan1".into()]);
    config.augment = false;
    let ds = BlendedDataset::open(config.clone()).unwrap();
    assert_eq!(ds.len(), VIEWS);
    let s = ds.get(4, 1).unwrap();
    // Augmented: same views and geometry, other pixels, a pure function of the seed.
    config.augment = true;
    let aug = BlendedDataset::open(config).unwrap();
    let (a1, a2, a3) = (
        aug.get(4, 1).unwrap(),
        aug.get(4, 1).unwrap(),
        aug.get(4, 2).unwrap(),
    );
    assert_eq!(a1, a2);
    assert_eq!(
        (&a1.view_ids, &a1.proj, &a1.gt),
        (&s.view_ids, &s.proj, &s.gt)
    );
    assert_ne!(a1.images, s.images);
    assert_ne!(a1.images, a3.images);
    assert!(a1.images.data().iter().all(|v| (0.0..=1.0).contains(v)));
    assert_eq!(s.images.shape(), &[9, 3, H, W]);
    assert_eq!(s.depth_values.shape(), &[128]);
    let cam = read_cam(&root.join(format!("scan1/cams/{:08}_cam.txt", s.view_ids[0]))).unwrap();
    assert_eq!(s.proj[0].data()[16], cam.intrinsic[(0, 0)] as f32 * 0.25);
    assert_eq!(s.proj[2].data()[16], cam.intrinsic[(0, 0)] as f32);
    let gt = s.gt.as_ref().unwrap();
    let depth = read_pfm(&root.join(format!(
        "scan1/rendered_depth_maps/{:08}.pfm",
        s.view_ids[0]
    )))
    .unwrap();
    assert_eq!(gt.depth[2], depth);
    for (d, m) in depth.data().iter().zip(gt.mask[2].data()) {
        assert_eq!(*m, if *d >= 425.0 { 1.0 } else { 0.0 });
    }
    // 9 views: the first 4 and last 4 of 10 ranked sources.
    let pair = read_pair(&root.join("scan1/cams/pair.txt")).unwrap();
    let ranked = pair.entries[4].source_ids();
    let mut got = s.view_ids[1..].to_vec();
    got.sort();
    let mut want = [&ranked[..4], &ranked[6..]].concat();
    want.sort();
    assert_eq!(got, want);
}

#[test]
fn loaders_report_missing_data() {
    let dir = make("missing", &config(10));
    let e = DtuTrainDataset::open(DtuTrainConfig::new(
        dir.path().join("dtu"),
        vec!["scan7".into()],
    ))
    .unwrap_err()
    .to_string();
    assert!(
        e.ends_with("Rectified/scan7_train: missing folder of scan `scan7`"),
        "{e}"
    );
    let scene = dir.path().join("test/scan1");
    std::fs::remove_file(scene.join("images/00000003.png")).unwrap();
    let ds = TestDataset::open(TestConfig::new(&scene)).unwrap();
    let e = ds.get(3, 0).unwrap_err().to_string();
    assert!(
        e.contains("no image for view 3 (tried images_post/00000003.jpg,"),
        "{e}"
    );
    assert!(ds
        .get(VIEWS, 0)
        .unwrap_err()
        .to_string()
        .contains("sample 12 of a dataset of 12"));
    std::fs::write(scene.join("cams/00000004_cam.txt"), "extrinsic\n1 0 0\n").unwrap();
    let e = ds.get(4, 0).unwrap_err().to_string();
    assert!(
        e.ends_with("cams/00000004_cam.txt line 2: expected 4 numbers for extrinsic row 0, got 3"),
        "{e}"
    );
}

#[test]
fn cli_documents_and_runs_synth() {
    let exe = env!("CARGO_BIN_EXE_lamvs");
    let help = std::process::Command::new(exe)
        .args(["synth", "--help"])
        .output()
        .unwrap();
    assert!(help.status.success());
    let text = String::from_utf8(help.stdout).unwrap();
    for option in [
        "--out",
        "--seed",
        "--views",
        "--size",
        "--scenes",
        "--distance",
        "--arc",
        "--depth-min",
        "--depth-interval",
        "--num-depth",
        "--supersample",
        "--noise",
        "--layouts",
        "--image-format",
        "--score-points",
        "--quiet",
    ] {
        assert!(text.contains(option), "--help lacks {option}");
    }
    let dir = TempDir::new("cli");
    let out = std::process::Command::new(exe)
        .args([
            "synth",
            "--quiet",
            "--views",
            "6",
            "--size",
            "32x48",
            "--layouts",
            "test",
            "--image-format",
            "jpg",
            "--out",
        ])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(dir.path().join("test/scan1/images/00000005.jpg").is_file());
    assert!(!dir.path().join("dtu").exists());
    let bad = std::process::Command::new(exe)
        .args(["synth", "--size", "64by80", "--out", "x"])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("expected HxW"));
}

#[test]
fn several_scenes_share_cameras_in_the_dtu_layout() {
    let mut cfg = config(11);
    cfg.scenes = 2;
    cfg.layouts.test = false;
    cfg.layouts.blended = false;
    let dir = TempDir::new("two-scenes");
    assert_eq!(
        generate(&cfg, dir.path(), &|| {}).unwrap(),
        vec!["scan1".to_string(), "scan2".to_string()]
    );
    let root = dir.path().join("dtu");
    let scans = mvs::data::lists::read_list(&root.join("scans.txt")).unwrap();
    let mut dtu = DtuTrainConfig::new(&root, scans);
    dtu.shuffle_views = false;
    let ds = DtuTrainDataset::open(dtu).unwrap();
    assert_eq!(ds.len(), 2 * VIEWS * 7);
    let (a, b) = (ds.get(0, 0).unwrap(), ds.get(VIEWS * 7, 0).unwrap());
    assert_eq!((a.scene.as_str(), b.scene.as_str()), ("scan1", "scan2"));
    assert_eq!(
        (&a.view_ids, &a.proj),
        (&b.view_ids, &b.proj),
        "cameras and pair file are shared"
    );
    assert_ne!(a.images, b.images, "the objects differ");
    assert_ne!(a.gt, b.gt);
    // The camera count is the same for both scans: exactly one Cameras/train folder.
    assert_eq!(
        std::fs::read_dir(root.join("Cameras/train"))
            .unwrap()
            .count(),
        VIEWS
    );
}
