//! The parsers never panic: every truncation of a valid file, every
//! single-byte corruption of a small one, and seeded random bytes either
//! parse or return an error.

use crate::common;
use common::XorShift;

use mvs::io::cam::{format_cam, parse_cam, CamFile, DepthLine};
use mvs::io::pair::{format_pair, parse_pair, PairEntry, PairFile};
use mvs::io::pfm::{encode_pfm, parse_pfm, Endian};
use mvs::io::ply::{encode_ply, parse_ply, PlyFormat, PointCloud};
use nalgebra::{Matrix3, Matrix4};
use std::path::Path;
use tensor::Tensor;

fn valid_files() -> Vec<(&'static str, Vec<u8>)> {
    let cam = CamFile {
        extrinsic: Matrix4::new(
            1.0, 0.0, 0.0, 1.5, 0.0, 1.0, 0.0, -2.0, 0.0, 0.0, 1.0, 650.0, 0.0, 0.0, 0.0, 1.0,
        ),
        intrinsic: Matrix3::new(361.5, 0.0, 80.0, 0.0, 361.5, 64.0, 0.0, 0.0, 1.0),
        depth: Some(DepthLine {
            depth_min: 425.0,
            interval: 2.5,
            num: Some(192.0),
            depth_max: Some(905.0),
        }),
    };
    let pair = PairFile {
        entries: (0..3)
            .map(|i| PairEntry {
                ref_id: i,
                sources: vec![((i + 1) % 3, 10.5), ((i + 2) % 3, 1.25)],
            })
            .collect(),
    };
    let image = Tensor::from_fn(&[3, 4, 3], |i| i as f32);
    let cloud = PointCloud {
        points: vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]],
        colors: vec![[1, 2, 3], [4, 5, 6]],
    };
    vec![
        ("cam", format_cam(&cam).into_bytes()),
        ("pair", format_pair(&pair).into_bytes()),
        ("pfm", encode_pfm(&image, Endian::Little).unwrap()),
        (
            "pfm",
            encode_pfm(&image.reshape(&[4, 9]).unwrap(), Endian::Big).unwrap(),
        ),
        (
            "ply",
            encode_ply(&cloud, PlyFormat::BinaryLittleEndian).unwrap(),
        ),
        ("ply", encode_ply(&cloud, PlyFormat::Ascii).unwrap()),
    ]
}

/// Parses `bytes` as `kind`; returns whether it parsed (a panic fails the test).
fn parse(kind: &str, bytes: &[u8]) -> bool {
    let path = Path::new("fuzz");
    match kind {
        "cam" => parse_cam(path, &String::from_utf8_lossy(bytes)).is_ok(),
        "pair" => parse_pair(path, &String::from_utf8_lossy(bytes)).is_ok(),
        "pfm" => parse_pfm(path, bytes).is_ok(),
        "ply" => parse_ply(path, bytes).is_ok(),
        _ => unreachable!(),
    }
}

#[test]
fn every_truncation_is_handled() {
    for (kind, bytes) in valid_files() {
        assert!(
            parse(kind, &bytes),
            "the untruncated {kind} file must parse"
        );
        let mut accepted = 0;
        for len in 0..bytes.len() {
            accepted += usize::from(parse(kind, &bytes[..len]));
        }
        // Binary formats must reject every strict prefix (their sizes are in the header).
        if kind == "pfm" || kind == "ply" && bytes.starts_with(b"ply\nformat binary") {
            assert_eq!(accepted, 0, "{kind}: a truncated binary file was accepted");
        }
    }
}

#[test]
fn single_byte_corruptions_are_handled() {
    let mut rng = XorShift(0x5EED_1234_ABCD_0001);
    for (kind, bytes) in valid_files() {
        for pos in 0..bytes.len() {
            for _ in 0..4 {
                let mut b = bytes.clone();
                b[pos] = rng.next() as u8;
                parse(kind, &b);
            }
        }
    }
}

#[test]
fn image_truncations_and_corruptions_are_handled() {
    let dir = common::TempDir::new("fuzz-img");
    let img = Tensor::from_fn(&[3, 6, 5], |i| (i % 7) as f32 / 7.0);
    for name in ["a.png", "a.jpg"] {
        let path = dir.path().join(name);
        mvs::io::image::write_rgb(&path, &img).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert!(mvs::io::image::parse_rgb(&path, &bytes).is_ok());
        for len in 0..bytes.len() {
            let _ = mvs::io::image::parse_rgb(&path, &bytes[..len]);
        }
        let mut rng = XorShift(0xBAD_1A6E);
        for _ in 0..500 {
            let mut b = bytes.clone();
            let pos = rng.below(b.len());
            b[pos] = rng.next() as u8;
            let _ = mvs::io::image::parse_rgb(&path, &b);
        }
    }
}

#[test]
fn random_bytes_are_handled() {
    let mut rng = XorShift(0x0DDB_A11C_0FFE_E000);
    for kind in ["cam", "pair", "pfm", "ply"] {
        for _ in 0..3000 {
            let len = rng.below(300);
            let mut bytes = rng.bytes(len);
            // Give some inputs a plausible start so the parsers get past the magic.
            match (kind, rng.below(3)) {
                ("pfm", 0) => bytes
                    .splice(0..0, b"Pf\n3 2\n-1\n".iter().copied())
                    .for_each(drop),
                ("ply", 0) => bytes
                    .splice(
                        0..0,
                        b"ply\nformat binary_little_endian 1.0\nelement vertex 4000000000\n"
                            .iter()
                            .copied(),
                    )
                    .for_each(drop),
                ("pair", 0) => bytes
                    .splice(0..0, b"999999999999\n0\n".iter().copied())
                    .for_each(drop),
                ("cam", 0) => bytes
                    .splice(0..0, b"extrinsic\n1 0 0 0\n".iter().copied())
                    .for_each(drop),
                _ => {}
            }
            parse(kind, &bytes);
        }
    }
}
