//! The real Middlebury temple scene (MVSNet test layout: 16 views of
//! 640 × 480 PNG, metre units, 4-value depth lines) through the test-layout
//! loader. The images, cameras and pair file are committed under
//! `tests/fixtures/middlebury_temple` (provenance, citation and how each
//! file was made in its README).

use mvs::data::{MvsDataset, TestConfig, TestDataset};
use mvs::io::cam::read_cam;
use std::path::PathBuf;

/// The committed copy of the scene. Missing data is a failure, not a skip.
fn temple() -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/middlebury_temple");
    assert!(
        dir.join("pair.txt").is_file(),
        "the Middlebury temple scene is missing: expected {}",
        dir.display()
    );
    dir
}

#[test]
fn temple_loads_at_native_size() {
    let ds = TestDataset::open(TestConfig::new(temple())).unwrap();
    assert_eq!(ds.len(), 16);
    assert_eq!(ds.scene(), "middlebury_temple");
    for index in [0, 7, 15] {
        let s = ds.get(index, 0).unwrap();
        let (ref_id, sources) = &ds.views()[index];
        assert_eq!(s.view_ids[0], *ref_id);
        assert_eq!(&s.view_ids[1..], &sources[..]);
        // 640 × 480 is already a multiple of 32 inside 1152 × 864: no resize.
        assert_eq!(s.images.shape(), &[5, 3, 480, 640]);
        assert!(s.images.data().iter().all(|v| (0.0..=1.0).contains(v)));
        assert!(s.images.data().iter().any(|&v| v > 0.5));
        for (stage, p) in s.proj.iter().enumerate() {
            assert_eq!(p.shape(), &[5, 2, 4, 4]);
            let factor = [0.25f32, 0.5, 1.0][stage];
            for (v, &id) in s.view_ids.iter().enumerate() {
                let cam =
                    read_cam(&temple().join("cams").join(format!("{id:08}_cam.txt"))).unwrap();
                let pv = &p.data()[v * 32..(v + 1) * 32];
                for r in 0..4 {
                    for c in 0..4 {
                        assert_eq!(pv[r * 4 + c], cam.extrinsic[(r, c)] as f32);
                        let k = if r < 3 && c < 3 {
                            cam.intrinsic[(r, c)] as f32 * if r < 2 { factor } else { 1.0 }
                        } else {
                            0.0
                        };
                        assert_eq!(pv[16 + r * 4 + c], k, "stage {stage} view {id} K[{r}][{c}]");
                    }
                }
            }
        }
        // Depth line `min interval 192 max`: step = (192 · interval / 192) · 1.06, max ignored.
        let cam = read_cam(&temple().join("cams").join(format!("{ref_id:08}_cam.txt"))).unwrap();
        let line = cam.depth.unwrap();
        let dv = s.depth_values.data();
        assert_eq!(dv.len(), 192);
        assert_eq!(dv[0], line.depth_min as f32);
        let last = line.depth_min + 191.0 * line.interval * 1.06;
        assert!(
            (dv[191] as f64 - last).abs() < 1e-5,
            "{} vs {last}",
            dv[191]
        );
        assert!(
            dv[0] > 0.47 && dv[0] < 0.52 && dv[191] > 0.6 && dv[191] < 0.7,
            "metre units"
        );
        assert!(s.gt.is_none());
    }
    // View 0's ranked sources in pair.txt are 9 1 8 10 …: the top 4 in order.
    assert_eq!(ds.get(0, 0).unwrap().view_ids, vec![0, 9, 1, 8, 10]);
}

#[test]
fn temple_resizes_within_limits() {
    let mut config = TestConfig::new(temple());
    config.max_h = 256;
    config.max_w = 320;
    config.n_views = 3;
    let ds = TestDataset::open(config).unwrap();
    let s = ds.get(3, 0).unwrap();
    // a = 256/480, a·640 > 320 → a = 0.5: 240 × 320 floored to 224 × 320.
    assert_eq!(s.images.shape(), &[3, 3, 224, 320]);
    let cam = read_cam(&temple().join("cams").join("00000003_cam.txt")).unwrap();
    let k1 = &s.proj[0].data()[16..32];
    assert_eq!(
        k1[0],
        cam.intrinsic[(0, 0)] as f32 * 0.25 * (320.0f64 / 640.0) as f32
    );
    assert_eq!(
        k1[4 + 1],
        cam.intrinsic[(1, 1)] as f32 * 0.25 * (224.0f64 / 480.0) as f32
    );
    assert_eq!(
        k1[4 + 2],
        cam.intrinsic[(1, 2)] as f32 * 0.25 * (224.0f64 / 480.0) as f32
    );
}
