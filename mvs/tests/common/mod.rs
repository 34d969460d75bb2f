//! Helpers shared by the `mvs` integration tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

/// A fresh, empty folder under the system temp dir, removed on drop.
pub struct TempDir(pub PathBuf);

impl TempDir {
    pub fn new(name: &str) -> TempDir {
        let dir = std::env::temp_dir().join(format!("lamvs-mvs-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        TempDir(dir)
    }

    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Deterministic xorshift bytes for fuzzing.
pub struct XorShift(pub u64);

impl XorShift {
    pub fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }

    pub fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }

    pub fn bytes(&mut self, len: usize) -> Vec<u8> {
        (0..len).map(|_| self.next() as u8).collect()
    }
}

/// CRC-32 (IEEE) of PNG chunks.
pub fn crc32(bytes: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in bytes {
        c ^= u32::from(b);
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xEDB8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    !c
}

/// A tiny PNG whose header claims `w × h` grey pixels.
pub fn png_claiming(w: u32, h: u32) -> Vec<u8> {
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    let chunk = |png: &mut Vec<u8>, kind: &[u8], data: &[u8]| {
        png.extend((data.len() as u32).to_be_bytes());
        let mut body = kind.to_vec();
        body.extend_from_slice(data);
        png.extend_from_slice(&body);
        png.extend(crc32(&body).to_be_bytes());
    };
    let mut ihdr = Vec::new();
    ihdr.extend(w.to_be_bytes());
    ihdr.extend(h.to_be_bytes());
    ihdr.extend([8, 0, 0, 0, 0]);
    chunk(&mut png, b"IHDR", &ihdr);
    // A deflate stream of a few zero rows (truncated image data).
    chunk(
        &mut png,
        b"IDAT",
        &[0x78, 0x9c, 0x63, 0x00, 0x00, 0x00, 0x01, 0x00, 0x01],
    );
    chunk(&mut png, b"IEND", &[]);
    png
}

/// A synthetic scene in the MVSNet test layout only, under `root/test/scan1`
/// (seed, `views` cameras of `h × w`, no supersampling, `score_points` for
/// pair.txt, the rig's arc if given). Returns the scene folder.
pub fn test_layout_scene(
    root: &Path,
    seed: u64,
    views: usize,
    (h, w): (usize, usize),
    score_points: usize,
    arc_degrees: Option<f64>,
) -> PathBuf {
    use mvs::synth::{generate, Layouts, SynthConfig};
    let mut config = SynthConfig::new(seed, views, h, w);
    config.layouts = Layouts {
        dtu: false,
        test: true,
        blended: false,
    };
    config.supersample = 1;
    config.score_points = score_points;
    if let Some(arc) = arc_degrees {
        config.arc_degrees = arc;
    }
    generate(&config, root, &|| {}).unwrap();
    root.join("test/scan1")
}

/// The scene's exact GT written as one complete inference run under
/// `out_view_dir` (no noise).
pub fn gt_as_inference(scene: &Path, out_view_dir: &Path) {
    use mvs::fusion::gt_layout::{write_gt_as_inference, GtLayoutConfig};
    let gt = GtLayoutConfig {
        noise_sigma: 0.0,
        seed: 0,
    };
    write_gt_as_inference(scene, out_view_dir, gt).unwrap();
}
