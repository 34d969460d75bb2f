//! COLMAP's TEXT model files (`cameras.txt`, `images.txt`, `points3D.txt`):
//! one record per line, `#` comments; every error names the file and line.

use super::*;

/// The data lines of a COLMAP text file with their 1-based numbers
/// (comments `#` and blank lines dropped, except where `keep_blank`).
fn text_lines(path: &Path) -> Result<Vec<(usize, String)>> {
    let text = crate::io::read_text(path)?;
    Ok(text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim().to_string()))
        .collect())
}

fn token<T: std::str::FromStr>(
    path: &Path,
    line: usize,
    tokens: &[&str],
    k: usize,
    what: &str,
) -> Result<T> {
    let t = tokens.get(k).ok_or_else(|| {
        MvsError::parse(
            path,
            format!("line {line}"),
            format!(
                "expected {what} as value {}, the line has {}",
                k + 1,
                tokens.len()
            ),
        )
    })?;
    t.parse::<T>().map_err(|_| {
        MvsError::parse(
            path,
            format!("line {line}"),
            format!(
                "expected {what} as value {}, got `{}`",
                k + 1,
                crate::io::cam::shorten(t)
            ),
        )
    })
}

fn finite(path: &Path, line: usize, tokens: &[&str], k: usize, what: &str) -> Result<f64> {
    let v: f64 = token(path, line, tokens, k, what)?;
    if !v.is_finite() {
        return Err(MvsError::parse(
            path,
            format!("line {line}"),
            format!("{what} (value {}) must be finite, got {v}", k + 1),
        ));
    }
    Ok(v)
}

pub(super) fn read_cameras_text(path: &Path) -> Result<BTreeMap<u32, Camera>> {
    let mut cameras = BTreeMap::new();
    for (n, line) in text_lines(path)? {
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let t: Vec<&str> = line.split_whitespace().collect();
        let id: u32 = token(path, n, &t, 0, "CAMERA_ID")?;
        let name = t.get(1).copied().unwrap_or("");
        let model = CameraModel::from_name(name)
            .ok_or_else(|| MvsError::parse(path, format!("line {n}"), unsupported_model(name)))?;
        let width: u64 = token(path, n, &t, 2, "WIDTH")?;
        let height: u64 = token(path, n, &t, 3, "HEIGHT")?;
        if t.len() != 4 + model.num_params() {
            return Err(MvsError::parse(
                path,
                format!("line {n}"),
                format!(
                    "{} has {} parameters; the line has {}",
                    model.name(),
                    model.num_params(),
                    t.len().saturating_sub(4)
                ),
            ));
        }
        let params = (4..t.len())
            .map(|k| finite(path, n, &t, k, "a camera parameter"))
            .collect::<Result<Vec<_>>>()?;
        let cam = camera_from_parts(path, format!("line {n}"), id, model, width, height, params)?;
        insert_once(&mut cameras, id, cam, path, format!("line {n}"), "camera")?;
    }
    Ok(cameras)
}

pub(super) fn read_images_text(path: &Path) -> Result<BTreeMap<u32, Image>> {
    let lines = text_lines(path)?;
    let mut images = BTreeMap::new();
    let mut k = 0;
    while k < lines.len() {
        let (n, line) = &lines[k];
        k += 1;
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let t: Vec<&str> = line.split_whitespace().collect();
        let id: u32 = token(path, *n, &t, 0, "IMAGE_ID")?;
        let mut q = [0.0; 4];
        for (i, v) in q.iter_mut().enumerate() {
            *v = finite(path, *n, &t, 1 + i, "a quaternion component")?;
        }
        let mut tv = [0.0; 3];
        for (i, v) in tv.iter_mut().enumerate() {
            *v = finite(path, *n, &t, 5 + i, "a translation component")?;
        }
        let camera_id: u32 = token(path, *n, &t, 8, "CAMERA_ID")?;
        if t.len() < 10 {
            return Err(MvsError::parse(
                path,
                format!("line {n}"),
                "expected NAME as value 10",
            ));
        }
        // Names may contain spaces: everything after CAMERA_ID.
        let name = line
            .splitn(10, char::is_whitespace)
            .nth(9)
            .unwrap_or("")
            .trim()
            .to_string();
        if q.iter().map(|v| v * v).sum::<f64>() < 1e-12 {
            return Err(MvsError::parse(
                path,
                format!("line {n}"),
                format!("image {id}: zero quaternion"),
            ));
        }
        // The keypoint line follows (it may be empty).
        let (pn, pline) = match lines.get(k) {
            Some((pn, l)) if !l.starts_with('#') => (*pn, l.as_str()),
            _ => {
                return Err(MvsError::parse(
                    path,
                    format!("line {}", n + 1),
                    format!("image {id} ({name}): expected its POINTS2D line"),
                ))
            }
        };
        k += 1;
        let p: Vec<&str> = pline.split_whitespace().collect();
        if !p.len().is_multiple_of(3) {
            return Err(MvsError::parse(
                path,
                format!("line {pn}"),
                format!(
                    "POINTS2D needs triples `X Y POINT3D_ID`; the line has {} values",
                    p.len()
                ),
            ));
        }
        let mut points2d = Vec::with_capacity(p.len() / 3);
        for i in (0..p.len()).step_by(3) {
            let x = finite(path, pn, &p, i, "a keypoint X")?;
            let y = finite(path, pn, &p, i + 1, "a keypoint Y")?;
            let pid: i64 = token(path, pn, &p, i + 2, "a POINT3D_ID")?;
            let point3d_id = match pid {
                -1 => None,
                v if v >= 0 => Some(v as u64),
                _ => {
                    return Err(MvsError::parse(
                        path,
                        format!("line {pn}"),
                        format!("POINT3D_ID {pid} (expected -1 or >= 0)"),
                    ))
                }
            };
            points2d.push(Point2D { x, y, point3d_id });
        }
        let image = Image {
            id,
            qvec: q,
            tvec: tv,
            camera_id,
            name,
            points2d,
        };
        insert_once(&mut images, id, image, path, format!("line {n}"), "image")?;
    }
    Ok(images)
}

pub(super) fn read_points_text(path: &Path) -> Result<BTreeMap<u64, Point3D>> {
    let mut points = BTreeMap::new();
    for (n, line) in text_lines(path)? {
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let t: Vec<&str> = line.split_whitespace().collect();
        let id: u64 = token(path, n, &t, 0, "POINT3D_ID")?;
        let mut xyz = [0.0; 3];
        for (i, v) in xyz.iter_mut().enumerate() {
            *v = finite(path, n, &t, 1 + i, "a coordinate")?;
        }
        let mut rgb = [0u8; 3];
        for (i, v) in rgb.iter_mut().enumerate() {
            *v = token(path, n, &t, 4 + i, "a colour 0..255")?;
        }
        let error: f64 = token(path, n, &t, 7, "ERROR")?;
        if !t.len().is_multiple_of(2) {
            return Err(MvsError::parse(
                path,
                format!("line {n}"),
                "the track needs pairs `IMAGE_ID POINT2D_IDX`",
            ));
        }
        let mut track = Vec::with_capacity((t.len() - 8) / 2);
        for i in (8..t.len()).step_by(2) {
            track.push((
                token(path, n, &t, i, "an IMAGE_ID")?,
                token(path, n, &t, i + 1, "a POINT2D_IDX")?,
            ));
        }
        let point = Point3D {
            id,
            xyz,
            rgb,
            error,
            track,
        };
        insert_once(&mut points, id, point, path, format!("line {n}"), "point")?;
    }
    Ok(points)
}
