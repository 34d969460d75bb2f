//! `lamvs import middlebury` on the temple's original `templeSR_par.txt`
//! (`tests/fixtures/middlebury_par`): the result must be the committed
//! MVSNet-layout temple (`tests/fixtures/middlebury_temple`, made from the
//! same file by an independent Python converter).

use mvs::import::middlebury::{middlebury_scene, read_par, MiddleburyConfig, MiddleburyDepth};
use mvs::import::scene::write_scene;
use mvs::io::cam::read_cam;
use mvs::io::pair::read_pair;
use std::path::PathBuf;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures")
}

/// The README's bounding box.
const BBOX_MIN: [f64; 3] = [-0.073568, 0.021728, -0.012445];
const BBOX_MAX: [f64; 3] = [0.028855, 0.181892, 0.062736];

/// The 16 images under their original names in a temporary folder.
fn images(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("lamvs_mb_{}_{tag}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    for k in 0..16 {
        std::fs::copy(
            fixtures().join(format!("middlebury_temple/images/{k:08}.png")),
            d.join(format!("templeSR{:04}.png", k + 1)),
        )
        .unwrap();
    }
    d
}

fn config(depth: MiddleburyDepth) -> MiddleburyConfig {
    MiddleburyConfig {
        depth,
        num_depth: 192,
        max_sources: 10,
    }
}

#[test]
fn temple_par_file_gives_the_committed_cameras() {
    let par = fixtures().join("middlebury_par/templeSR_par.txt");
    let imgs = images("cams");
    let scene = middlebury_scene(
        &par,
        &imgs,
        &config(MiddleburyDepth::BBox {
            min: BBOX_MIN,
            max: BBOX_MAX,
            margin: 0.05,
        }),
    )
    .unwrap();
    assert_eq!(scene.views.len(), 16);
    let out = imgs.join("scene");
    write_scene(&out, &scene, &|| ()).unwrap();
    for k in 0..16 {
        let ours = read_cam(&out.join(format!("cams/{k:08}_cam.txt"))).unwrap();
        let gt =
            read_cam(&fixtures().join(format!("middlebury_temple/cams/{k:08}_cam.txt"))).unwrap();
        assert!(
            (ours.extrinsic - gt.extrinsic).abs().max() < 1e-11,
            "view {k} extrinsic"
        );
        assert_eq!(ours.intrinsic, gt.intrinsic, "view {k} K");
        let (a, b) = (ours.depth.unwrap(), gt.depth.unwrap());
        // The committed cams print 9 significant digits.
        assert!(
            (a.depth_min - b.depth_min).abs() < 1e-8,
            "view {k}: {a:?} vs {b:?}"
        );
        assert!(
            (a.depth_max.unwrap() - b.depth_max.unwrap()).abs() < 1e-8,
            "view {k}"
        );
        assert!((a.interval - b.interval).abs() < 1e-11, "view {k}");
        assert_eq!(a.num, Some(192.0));
        assert_eq!(
            std::fs::read(out.join(format!("images/{k:08}.png"))).unwrap(),
            std::fs::read(fixtures().join(format!("middlebury_temple/images/{k:08}.png"))).unwrap()
        );
    }
    // The box-grid proxy ranks sources much like the visual-hull pair file.
    let gt = read_pair(&fixtures().join("middlebury_temple/pair.txt")).unwrap();
    let agree = scene
        .pair
        .entries
        .iter()
        .zip(&gt.entries)
        .filter(|(a, b)| b.source_ids()[..3].contains(&a.source_ids()[0]))
        .count();
    println!("best source among the GT top 3 for {agree} of 16 views");
    assert!(agree >= 14, "{agree}");
    std::fs::remove_dir_all(&imgs).ok();
}

#[test]
fn depth_range_option_and_bad_files() {
    let par = fixtures().join("middlebury_par/templeSR_par.txt");
    let imgs = images("range");
    let scene = middlebury_scene(&par, &imgs, &config(MiddleburyDepth::Range(0.45, 0.7))).unwrap();
    for v in &scene.views {
        assert_eq!(v.depth.depth_min, 0.45);
        assert_eq!(v.depth.depth_max, Some(0.7));
    }
    assert!(scene.pair.entries.iter().all(|e| !e.sources.is_empty()));

    let bad = imgs.join("bad_par.txt");
    let text = std::fs::read_to_string(&par).unwrap();
    std::fs::write(&bad, text.replacen("16", "17", 1)).unwrap();
    let e = read_par(&bad).unwrap_err().to_string();
    assert!(e.contains("says 17 cameras but has 16"), "{e}");
    std::fs::write(&bad, text.replacen("1520.400000 ", "", 1)).unwrap();
    let e = read_par(&bad).unwrap_err().to_string();
    assert!(e.contains("line 2") && e.contains("got 21 values"), "{e}");
    std::fs::write(&bad, text.replacen("1520.400000", "nan", 1)).unwrap();
    assert!(read_par(&bad).unwrap_err().to_string().contains("finite"));
    // A file of 0 cameras (it imported an empty scene, exit 0).
    std::fs::write(&bad, "0\n").unwrap();
    let e = read_par(&bad).unwrap_err().to_string();
    assert!(e.contains("says 0 cameras; expected at least 2"), "{e}");
    std::fs::remove_file(imgs.join("templeSR0004.png")).unwrap();
    let e = middlebury_scene(&par, &imgs, &config(MiddleburyDepth::Range(0.45, 0.7)))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("1 of the 16 images") && e.contains("templeSR0004.png"),
        "{e}"
    );
    std::fs::remove_dir_all(&imgs).ok();
}
