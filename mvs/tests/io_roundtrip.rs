//! Every file format written and read back, plus hand-made files that pin
//! the byte-level conventions (PFM row order and endianness, PLY records).

use crate::common;
use common::TempDir;

use mvs::io::cam::{
    arange_f32, format_cam, parse_cam, read_cam, write_cam, CamFile, DepthLine, DepthStepRule,
};
use mvs::io::image::{read_gray, read_rgb, write_gray, write_rgb, GrayImage};
use mvs::io::pair::{read_pair, write_pair, PairEntry, PairFile};
use mvs::io::pfm::{encode_pfm, parse_pfm, read_pfm, write_pfm, Endian};
use mvs::io::ply::{encode_ply, parse_ply, read_ply, write_ply, PlyFormat, PointCloud};
use nalgebra::{Matrix3, Matrix4};
use std::path::Path;
use tensor::Tensor;

fn camera(depth: Option<DepthLine>) -> CamFile {
    CamFile {
        extrinsic: Matrix4::new(
            0.970263, 0.00747983, 0.241939, -191.02, -0.0147429, 0.999493, 0.0282234, 3.28832,
            -0.241605, -0.030951, 0.969881, 22.5401, 0.0, 0.0, 0.0, 1.0,
        ),
        intrinsic: Matrix3::new(
            361.54125, 0.0, 82.900625, 0.0, 360.3975, 66.383875, 0.0, 0.0, 1.0,
        ),
        depth,
    }
}

#[test]
fn cam_round_trips_all_depth_line_variants() {
    let dir = TempDir::new("cam");
    let lines = [
        Some(DepthLine {
            depth_min: 425.0,
            interval: 2.5,
            num: None,
            depth_max: None,
        }),
        Some(DepthLine {
            depth_min: 0.510972792,
            interval: 0.000618309235,
            num: Some(192.0),
            depth_max: None,
        }),
        Some(DepthLine {
            depth_min: 0.510972792,
            interval: 0.000618309235,
            num: Some(192.0),
            depth_max: Some(0.629688165),
        }),
    ];
    for (i, line) in lines.into_iter().enumerate() {
        let path = dir.path().join(format!("{i:08}_cam.txt"));
        let cam = camera(line);
        write_cam(&path, &cam).unwrap();
        assert_eq!(read_cam(&path).unwrap(), cam, "variant {i}");
    }
    // `None` is written as the test-time convention `0.0 0.0 0.0 0.0` (SPEC §10.1).
    let text = format_cam(&camera(None));
    assert_eq!(text.lines().nth(11), Some("0.0 0.0 0.0 0.0 "));
    assert_eq!(
        text.lines().nth(1),
        Some("0.970263 0.00747983 0.241939 -191.02 ")
    );
    let back = parse_cam(Path::new("x"), &text).unwrap();
    assert_eq!(back.extrinsic, camera(None).extrinsic);
    assert_eq!(back.depth.unwrap().num, Some(0.0));
}

#[test]
fn cam_without_depth_line_and_with_crlf_reads() {
    let text = format_cam(&camera(None)).replace('\n', "\r\n");
    let cut: String = text.lines().take(10).map(|l| format!("{l}\n")).collect();
    let cam = parse_cam(Path::new("x"), &cut).unwrap();
    assert_eq!(cam.depth, None);
    assert_eq!(cam.intrinsic[(0, 0)], 361.54125);
}

#[test]
fn depth_lines_give_exactly_l_hypotheses() {
    // DTU: 425 + 2.5·1.06·j, numpy float32 arange semantics.
    let dtu = DepthLine {
        depth_min: 425.0,
        interval: 2.5,
        num: None,
        depth_max: None,
    };
    let dv = dtu.hypotheses(DepthStepRule::FirstTwo, 192, 1.06).unwrap();
    assert_eq!(dv.len(), 192);
    assert_eq!(dv[0], 425.0);
    assert_eq!(dv[1], 427.65f32);
    let delta = 427.65f32 - 425.0f32;
    assert_eq!(dv[191], 425.0f32 + 191.0 * delta);
    // float32 δ = 2.649994, so the list ends at 931.1488 as SPEC §5.6 states (not 931.15).
    assert!((dv[191] - 931.1488).abs() < 1e-4, "{}", dv[191]);
    // 3+ values under the test rule: step = ⌊num⌋ · interval / L · 1.06; depth_max ignored.
    let t = DepthLine {
        depth_min: 0.5,
        interval: 0.001,
        num: Some(96.7),
        depth_max: Some(123.0),
    };
    let dv = t.hypotheses(DepthStepRule::Rescaled, 192, 1.06).unwrap();
    assert_eq!(dv, arange_f32(0.5, 96.0 * 0.001 / 192.0 * 1.06, 192));
    // ... but the DTU training / BlendedMVS rule reads only the first two numbers.
    let dv = t.hypotheses(DepthStepRule::FirstTwo, 128, 1.06).unwrap();
    assert_eq!(dv, arange_f32(0.5, 0.001 * 1.06, 128));
    // A zero interval (cameras written at test time) cannot give a list.
    let zero = DepthLine {
        depth_min: 0.0,
        interval: 0.0,
        num: Some(0.0),
        depth_max: Some(0.0),
    };
    assert!(zero.hypotheses(DepthStepRule::Rescaled, 192, 1.06).is_err());
}

#[test]
fn pair_round_trips() {
    let dir = TempDir::new("pair");
    let pair = PairFile {
        entries: vec![
            PairEntry {
                ref_id: 0,
                sources: vec![(10, 1537.84), (1, 1529.46), (8, 1.19242e-3)],
            },
            PairEntry {
                ref_id: 1,
                sources: vec![],
            },
            PairEntry {
                ref_id: 10,
                sources: vec![(0, 2.5)],
            },
        ],
    };
    let path = dir.path().join("pair.txt");
    write_pair(&path, &pair).unwrap();
    assert_eq!(read_pair(&path).unwrap(), pair);
    assert_eq!(pair.entries[0].source_ids(), vec![10, 1, 8]);
    assert_eq!(
        std::fs::read_to_string(&path).unwrap().lines().nth(2),
        Some("3 10 1537.84 1 1529.46 8 0.00119242")
    );
}

fn ramp(shape: &[usize]) -> Tensor {
    Tensor::from_fn(shape, |i| i as f32 * 0.5 - 3.25)
}

#[test]
fn pfm_round_trips_both_endians_and_channel_counts() {
    let dir = TempDir::new("pfm");
    for shape in [vec![3usize, 4], vec![2, 5, 3], vec![1, 1]] {
        let t = ramp(&shape);
        let path = dir.path().join("d.pfm");
        write_pfm(&path, &t).unwrap();
        assert_eq!(read_pfm(&path).unwrap(), t, "{shape:?}");
        for endian in [Endian::Little, Endian::Big] {
            let bytes = encode_pfm(&t, endian).unwrap();
            assert_eq!(parse_pfm(&path, &bytes).unwrap(), t, "{shape:?} {endian:?}");
        }
    }
    assert!(write_pfm(&dir.path().join("bad.pfm"), &ramp(&[2, 2, 2])).is_err());
}

#[test]
fn pfm_rows_are_stored_bottom_to_top() {
    // A hand-made 2 x 2 big-endian file: stored rows (bottom first) [1 2], [3 4].
    let mut bytes = b"Pf\n2 2\n1.0\n".to_vec();
    for v in [1f32, 2.0, 3.0, 4.0] {
        bytes.extend_from_slice(&v.to_be_bytes());
    }
    let t = parse_pfm(Path::new("x.pfm"), &bytes).unwrap();
    assert_eq!(t.shape(), &[2, 2]);
    assert_eq!(t.data(), &[3.0, 4.0, 1.0, 2.0]);
    // The written header is exactly the SPEC's.
    let out = encode_pfm(&t, Endian::Little).unwrap();
    assert!(out.starts_with(b"Pf\n2 2\n-1.000000\n"));
    assert_eq!(&out[out.len() - 16..out.len() - 12], &1f32.to_le_bytes());
    let big = encode_pfm(&t, Endian::Big).unwrap();
    assert_eq!(&big[big.len() - 16..], &bytes[bytes.len() - 16..]);
}

fn cloud() -> PointCloud {
    PointCloud {
        points: vec![[0.0, -1.5, 2.25], [1e-7, 3.4e6, -0.0], [7.0, 8.0, 9.5]],
        colors: vec![[0, 128, 255], [1, 2, 3], [250, 251, 252]],
    }
}

#[test]
fn ply_round_trips_every_format() {
    let dir = TempDir::new("ply");
    for format in [
        PlyFormat::BinaryLittleEndian,
        PlyFormat::Ascii,
        PlyFormat::BinaryBigEndian,
    ] {
        let path = dir.path().join("c.ply");
        write_ply(&path, &cloud(), format).unwrap();
        assert_eq!(read_ply(&path).unwrap(), cloud(), "{format:?}");
    }
    // SPEC §10.5: the exact header and 15-byte records.
    let bytes = encode_ply(&cloud(), PlyFormat::BinaryLittleEndian).unwrap();
    let header = "ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n\
                  property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n";
    assert!(bytes.starts_with(header.as_bytes()));
    assert_eq!(bytes.len(), header.len() + 3 * 15);
    assert_eq!(&bytes[header.len() + 12..header.len() + 15], &[0, 128, 255]);
}

#[test]
fn ply_reader_skips_extra_properties_and_elements() {
    let mut bytes = b"ply\nformat binary_little_endian 1.0\ncomment made by hand\nelement camera 1\nproperty double f\n\
        element vertex 2\nproperty double x\nproperty double y\nproperty double z\nproperty float nx\n\
        element face 0\nproperty list uchar int vertex_indices\nend_header\n"
        .to_vec();
    bytes.extend_from_slice(&9.0f64.to_le_bytes());
    for p in [[1.0f64, 2.0, 3.0], [4.0, 5.0, 6.0]] {
        for v in p {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        bytes.extend_from_slice(&0.5f32.to_le_bytes());
    }
    let c = parse_ply(Path::new("x.ply"), &bytes).unwrap();
    assert_eq!(c.points, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
    assert!(c.colors.is_empty());
}

#[test]
fn png_round_trips_exactly_and_jpeg_closely() {
    let dir = TempDir::new("img");
    let (h, w) = (5, 7);
    let img = Tensor::from_fn(&[3, h, w], |i| ((i * 37) % 256) as f32 / 255.0);
    let png = dir.path().join("a.png");
    write_rgb(&png, &img).unwrap();
    assert_eq!(read_rgb(&png).unwrap(), img);
    let jpg = dir.path().join("a.jpg");
    let smooth = Tensor::from_fn(&[3, 16, 16], |i| 0.3 + 0.4 * ((i % 16) as f32 / 16.0));
    write_rgb(&jpg, &smooth).unwrap();
    let back = read_rgb(&jpg).unwrap();
    assert_eq!(back.shape(), &[3, 16, 16]);
    let max_err = back
        .data()
        .iter()
        .zip(smooth.data())
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    assert!(max_err < 0.05, "jpeg error {max_err}");
    let gray = GrayImage {
        height: 2,
        width: 3,
        data: vec![0, 255, 10, 11, 200, 1],
    };
    let g = dir.path().join("m.png");
    write_gray(&g, &gray).unwrap();
    assert_eq!(read_gray(&g).unwrap(), gray);
    // Unknown extensions are refused, not guessed.
    assert!(write_rgb(&dir.path().join("a.bmp"), &img).is_err());
}

#[test]
fn atomic_writes_leave_no_temporary_files() {
    let dir = TempDir::new("atomic");
    let path = dir.path().join("sub").join("x.txt");
    mvs::io::write_atomic(&path, b"one").unwrap();
    mvs::io::write_atomic(&path, b"two").unwrap();
    assert_eq!(std::fs::read(&path).unwrap(), b"two");
    let names: Vec<_> = std::fs::read_dir(path.parent().unwrap())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names.len(), 1, "{names:?}");
    // A target that is a directory fails cleanly and removes its temporary file.
    let blocker = dir.path().join("blocker");
    std::fs::create_dir(&blocker).unwrap();
    let err = mvs::io::write_atomic(&blocker, b"x")
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("blocker") && err.contains("renaming into place"),
        "{err}"
    );
    let mut names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    names.sort();
    assert_eq!(names, vec!["blocker", "sub"]);
}

#[test]
fn list_files_round_trip_and_reject_two_names_per_line() {
    let dir = TempDir::new("list");
    let path = dir.path().join("train.txt");
    let names = mvs::data::lists::dtu_val();
    mvs::data::lists::write_list(&path, &names).unwrap();
    assert_eq!(mvs::data::lists::read_list(&path).unwrap(), names);
    std::fs::write(&path, "scan1\n\n  scan2  \nscan3 scan4\n").unwrap();
    let e = mvs::data::lists::read_list(&path).unwrap_err().to_string();
    assert!(
        e.ends_with("train.txt line 4: expected one name per line, got `scan3 scan4`"),
        "{e}"
    );
}
