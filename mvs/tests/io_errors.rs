//! Malformed inputs give errors that name the file, the line or field, and
//! what was expected.

use crate::common;
use common::TempDir;

use mvs::io::cam::{format_cam, parse_cam, read_cam, CamFile, DepthLine};
use mvs::io::pair::parse_pair;
use mvs::io::pfm::parse_pfm;
use mvs::io::ply::parse_ply;
use nalgebra::{Matrix3, Matrix4};
use std::path::Path;

fn good_cam_text() -> String {
    format_cam(&CamFile {
        extrinsic: Matrix4::identity(),
        intrinsic: Matrix3::new(100.0, 0.0, 50.0, 0.0, 100.0, 40.0, 0.0, 0.0, 1.0),
        depth: Some(DepthLine {
            depth_min: 425.0,
            interval: 2.5,
            num: None,
            depth_max: None,
        }),
    })
}

fn replace_line(text: &str, index: usize, new: &str) -> String {
    text.lines()
        .enumerate()
        .map(|(i, l)| {
            if i == index {
                format!("{new}\n")
            } else {
                format!("{l}\n")
            }
        })
        .collect()
}

fn cam_err(text: &str) -> String {
    parse_cam(Path::new("cams/00000003_cam.txt"), text)
        .unwrap_err()
        .to_string()
}

#[test]
fn cam_errors_name_line_and_expectation() {
    let good = good_cam_text();
    assert_eq!(
        cam_err(&replace_line(&good, 8, "0 100")),
        "cams/00000003_cam.txt line 9: expected 3 numbers for intrinsic row 1, got 2"
    );
    assert_eq!(
        cam_err(&replace_line(&good, 2, "0 1 0 zero")),
        "cams/00000003_cam.txt line 3: expected a finite number as value 4 of extrinsic row 1, got `zero`"
    );
    assert_eq!(
        cam_err(&replace_line(&good, 0, "extrinsics")),
        "cams/00000003_cam.txt line 1: expected `extrinsic`, got `extrinsics`"
    );
    assert_eq!(
        cam_err(&replace_line(&good, 6, "")),
        "cams/00000003_cam.txt line 7: expected `intrinsic`, got ``"
    );
    assert_eq!(
        cam_err(
            &good
                .lines()
                .take(7)
                .map(|l| format!("{l}\n"))
                .collect::<String>()
        ),
        "cams/00000003_cam.txt line 8: file ends after 7 lines; a camera file has at least 11"
    );
    // Non-finite depth values are refused, whatever their spelling.
    for bad in ["425 NaN", "inf 2.5", "425 2.5 192 -infinity"] {
        let e = cam_err(&replace_line(&good, 11, bad));
        assert!(
            e.starts_with("cams/00000003_cam.txt line 12: expected a finite number as value"),
            "{e}"
        );
    }
    assert_eq!(
        cam_err(&replace_line(&good, 11, "425")),
        "cams/00000003_cam.txt line 12: expected 2 to 4 numbers `depth_min interval [num [depth_max]]`, got 1"
    );
    assert_eq!(
        cam_err(&replace_line(&good, 11, "1 2 3 4 5")),
        "cams/00000003_cam.txt line 12: expected 2 to 4 numbers `depth_min interval [num [depth_max]]`, got 5"
    );
    // Not a rigid motion: a bottom row other than 0 0 0 1, a scaled or a
    // mirrored R.
    assert_eq!(
        cam_err(&replace_line(&good, 4, "0 0 1 1")),
        "cams/00000003_cam.txt line 5: extrinsic bottom row is `0 0 1 1`; expected `0 0 0 1` ([R t; 0 0 0 1])"
    );
    for (row, needle) in [
        ("2 0 0 0", "det R = 2.000000"),
        ("-1 0 0 0", "det R = -1.000000"),
    ] {
        let e = cam_err(&replace_line(&good, 1, row));
        assert!(
            e.starts_with("cams/00000003_cam.txt lines 2-4: extrinsic R is not a rotation (R = [")
                && e.contains(needle),
            "{e}"
        );
    }
    // K is printed by rows as the file writes it.
    assert!(
        cam_err(&replace_line(&good, 9, "0 0 0")).ends_with("(K = [100 0 50; 0 100 40; 0 0 0])")
    );
}

#[test]
fn depth_lines_must_be_depth_ranges() {
    let good = good_cam_text();
    let path = Path::new("cams/00000003_cam.txt");
    let line = |text: &str| {
        let cam = parse_cam(path, &replace_line(&good, 11, text)).unwrap();
        cam.depth_line(path).map_err(|e| e.to_string())
    };
    assert!(line("425 2.5").is_ok());
    assert!(line("425 2.5 192 905").is_ok());
    for (text, needle) in [
        ("-425 2.5", "need depth_min > 0"),
        ("0 0 0 0", "need depth_min > 0"),
        ("425 -2.5", "need interval > 0"),
        (
            "425 2.5 0.5",
            "need num (the third value, a count of intervals) in 1..=1000000",
        ),
        ("425 2.5 1e12", "in 1..=1000000"),
        (
            "425 2.5 192 400",
            "need depth_max (the fourth value) > depth_min",
        ),
    ] {
        let e = line(text).unwrap_err();
        assert!(
            e.starts_with("cams/00000003_cam.txt line 12: the depth line `")
                && e.contains("is not a depth range")
                && e.contains(needle),
            "{text}: {e}"
        );
    }
}

#[test]
fn missing_files_name_the_path() {
    let dir = TempDir::new("errors-missing");
    let path = dir.path().join("cams").join("00000009_cam.txt");
    let e = read_cam(&path).unwrap_err().to_string();
    assert!(
        e.starts_with(&format!("{}: error reading:", path.display())),
        "{e}"
    );
}

#[test]
fn pair_errors_name_line_and_expectation() {
    let p = Path::new("pair.txt");
    let e = |t: &str| parse_pair(p, t).unwrap_err().to_string();
    assert_eq!(
        e("2\n0\n1 1 5.0\n1\n2 0 5.0\n"),
        "pair.txt line 5: expected 5 tokens (M = 2 id/score pairs after M), got 3"
    );
    assert_eq!(
        e("1\nzero\n1 1 5.0\n"),
        "pair.txt line 2: expected a non-negative integer (reference view id), got `zero`"
    );
    assert_eq!(
        e("1\n0\n1 1 nan\n"),
        "pair.txt line 3: expected a finite score for source 1, got `nan`"
    );
    assert_eq!(
        e("5\n0\n1 1 5.0\n"),
        "pair.txt line 1: header says 5 views, which need 11 lines, but the file has 3"
    );
    assert_eq!(
        e("1\n0\n1 1 5.0\n7\n"),
        "pair.txt line 4: expected the end of the file after 1 view blocks"
    );
    assert_eq!(
        e(""),
        "pair.txt line 1: file ends after 0 lines; expected the number of views"
    );
    assert_eq!(
        e("1\n4\n2 1 5.0 4 3.0\n"),
        "pair.txt line 3: source 2 is the reference view 4 itself; expected distinct views other than the reference"
    );
    assert_eq!(
        e("1\n0\n3 1 5.0 2 4.0 1 3.0\n"),
        "pair.txt line 3: source 3 repeats view 1; expected distinct views other than the reference"
    );
}

#[test]
fn pfm_errors_name_the_field() {
    let p = Path::new("d.pfm");
    let e = |b: &[u8]| parse_pfm(p, b).unwrap_err().to_string();
    assert_eq!(
        e(b"P6\n1 1\n-1\n"),
        "d.pfm header line 1: expected `Pf` (1 channel) or `PF` (3 channels), got `P6`"
    );
    assert_eq!(
        e(b"Pf\n2\n-1\n"),
        "d.pfm header line 2: expected two positive integers `W H`, got `2`"
    );
    assert_eq!(
        e(b"Pf\n1 1\n0\n\0\0\0\0"),
        "d.pfm header line 3: expected a non-zero scale (negative = little-endian), got `0`"
    );
    assert_eq!(
        e(b"Pf\n2 1\n-1\n\0\0\0\0"),
        "d.pfm pixel data: expected 8 bytes (2 x 1 x 1 float32), got 4"
    );
}

#[test]
fn ply_errors_name_the_field() {
    let p = Path::new("c.ply");
    let e = |b: &[u8]| parse_ply(p, b).unwrap_err().to_string();
    assert_eq!(
        e(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n"),
        "c.ply header: expected vertex properties x, y and z"
    );
    assert_eq!(
        e(b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n4 5\n"),
        "c.ply body line 2: expected 3 numbers, got 2"
    );
    assert_eq!(
        e(b"ply\nformat ascii 2.0\n"),
        "c.ply header line 2: expected a PLY header keyword, got `format ascii 2.0`"
    );
}
