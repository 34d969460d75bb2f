//! The folder of photographs a `lamvs reconstruct` run starts from.
//!
//! Only the top level is read, in name order. A file counts as a photograph
//! when its extension is `.jpg`, `.jpeg` or `.png` (any case): the formats
//! both COLMAP and lamvs's image reader decode. Everything else (other
//! extensions, folders, hidden files, names that are not UTF-8 or hold a line
//! break, which COLMAP's image list cannot carry) is ignored and named with
//! the reason, so a stray `notes.txt` or a `.heic` the phone wrote is not
//! fatal. A photograph whose header cannot be read, that has no pixels, or
//! that is larger than the pixel budget ([`crate::io::image::max_pixels`]) is
//! an error naming the file: it would fail later, after minutes of COLMAP.

use crate::error::{MvsError, Result};
use rayon::prelude::*;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

/// The extensions read as photographs (lower case).
pub const EXTENSIONS: [&str; 3] = ["jpg", "jpeg", "png"];

/// One photograph.
#[derive(Debug, Clone, PartialEq)]
pub struct Photo {
    /// The file name inside the folder (COLMAP's image name).
    pub name: String,
    pub width: usize,
    pub height: usize,
    /// File size and modification time: a changed file changes the
    /// fingerprint, so the steps that read it are redone.
    pub bytes: u64,
    pub modified_ns: u128,
}

/// What [`scan_photos`] found.
#[derive(Debug, Clone, PartialEq)]
pub struct PhotoScan {
    pub dir: PathBuf,
    /// In name order.
    pub photos: Vec<Photo>,
    /// Files left out: name and why.
    pub ignored: Vec<(String, String)>,
}

impl PhotoScan {
    /// Names, sizes and modification times of every photograph: the input
    /// of the first COLMAP step (not the folder's path, so a moved folder is
    /// not redone).
    pub fn fingerprint(&self) -> Value {
        Value::Array(
            self.photos
                .iter()
                .map(|p| {
                    json!([
                        p.name,
                        p.width,
                        p.height,
                        p.bytes,
                        p.modified_ns.to_string()
                    ])
                })
                .collect(),
        )
    }

    /// The distinct image sizes `(width, height)` with the first photo of each.
    pub fn sizes(&self) -> Vec<((usize, usize), &str)> {
        let mut sizes: Vec<((usize, usize), &str)> = Vec::new();
        for p in &self.photos {
            if !sizes.iter().any(|(s, _)| *s == (p.width, p.height)) {
                sizes.push(((p.width, p.height), &p.name));
            }
        }
        sizes
    }

    /// The largest photograph by pixel count.
    pub fn largest(&self) -> Option<&Photo> {
        self.photos.iter().max_by_key(|p| p.width * p.height)
    }
}

/// Why a file that is not a photograph is left out.
fn not_a_photo(name: &str) -> Option<String> {
    let ext = Path::new(name)
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    match ext.as_deref() {
        Some(e) if EXTENSIONS.contains(&e) => None,
        Some("heic" | "heif") => Some(
            "HEIC/HEIF is not read: convert it to JPEG (iPhone: Settings > Camera > Formats > \
             Most Compatible takes JPEG from the start)"
                .into(),
        ),
        Some("dng" | "cr2" | "nef" | "arw" | "raf" | "orf" | "rw2") => {
            Some("a raw file is not read: export JPEG or PNG".into())
        }
        Some("tif" | "tiff" | "bmp" | "webp") => {
            Some("this image format is not read: convert it to JPEG or PNG".into())
        }
        _ => Some("not a photograph (.jpg, .jpeg, .png)".into()),
    }
}

/// Reads the folder (module docs).
pub fn scan_photos(dir: &Path) -> Result<PhotoScan> {
    if !dir.is_dir() {
        return Err(MvsError::dataset(
            dir,
            "not a folder; expected a folder of photographs (.jpg, .jpeg, .png)",
        ));
    }
    let entries = std::fs::read_dir(dir).map_err(|e| MvsError::io(dir, "listing", e))?;
    let mut found = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| MvsError::io(dir, "listing", e))?;
        found.push(entry.path());
    }
    found.sort();
    let mut photos = Vec::new();
    let mut ignored = Vec::new();
    let max_pixels = crate::io::image::max_pixels();
    for path in found {
        let Some(name) = path.file_name().and_then(|n| n.to_str()).map(str::to_owned) else {
            ignored.push((
                path.file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default(),
                "the name is not UTF-8 text (COLMAP's image list needs text names)".into(),
            ));
            continue;
        };
        if path.is_dir() {
            ignored.push((name, "a folder (only the top level is read)".into()));
            continue;
        }
        if name.starts_with('.') {
            ignored.push((name, "a hidden file".into()));
            continue;
        }
        if name.contains(['\n', '\r']) {
            ignored.push((name, "the name holds a line break".into()));
            continue;
        }
        if let Some(why) = not_a_photo(&name) {
            ignored.push((name, why));
            continue;
        }
        let meta = std::fs::metadata(&path).map_err(|e| MvsError::io(&path, "reading", e))?;
        let (w, h) = image::image_dimensions(&path).map_err(|e| MvsError::Image {
            path: path.clone(),
            message: format!(
                "cannot read the image header ({e}); fix the file or move it out of the folder"
            ),
        })?;
        let pixels = u64::from(w) * u64::from(h);
        if pixels == 0 {
            return Err(MvsError::Image {
                path,
                message: format!("the image is {w} x {h}: no pixels"),
            });
        }
        if pixels > max_pixels
            || w as usize > crate::check::MAX_SIDE
            || h as usize > crate::check::MAX_SIDE
        {
            return Err(MvsError::Image {
                path,
                message: format!(
                    "{w} x {h} = {pixels} pixels is larger than lamvs reads (at most {max_pixels} \
                     pixels and {} a side; {} raises the pixel budget); resize the photographs, e.g. \
                     `mogrify -resize '4000x4000>' *.jpg` (docs/data.md, \"Your own photos\")",
                    crate::check::MAX_SIDE,
                    crate::io::image::MAX_PIXELS_ENV
                ),
            });
        }
        let modified_ns = meta
            .modified()
            .ok()
            .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
            .map(|d| d.as_nanos())
            .unwrap_or(0);
        photos.push(Photo {
            name,
            width: w as usize,
            height: h as usize,
            bytes: meta.len(),
            modified_ns,
        });
    }
    if photos.is_empty() {
        let shown: Vec<String> = ignored
            .iter()
            .take(5)
            .map(|(n, why)| format!("{n} ({why})"))
            .collect();
        return Err(MvsError::dataset(
            dir,
            if ignored.is_empty() {
                "the folder is empty; expected photographs (.jpg, .jpeg, .png)".to_string()
            } else {
                format!(
                    "no photographs (.jpg, .jpeg, .png) in the folder; {} other entries ignored: {}{}",
                    ignored.len(),
                    shown.join(", "),
                    if ignored.len() > 5 { ", …" } else { "" }
                )
            },
        ));
    }
    Ok(PhotoScan {
        dir: dir.to_path_buf(),
        photos,
        ignored,
    })
}

/// Decodes every photograph in full (in parallel), so a file whose header
/// is fine but whose data is truncated or corrupt is named now rather than
/// by COLMAP (which skips it silently) or by inference (minutes later).
/// Returns the first failure in name order.
pub fn check_decodes(scan: &PhotoScan) -> Result<()> {
    let failures: Vec<(usize, MvsError)> = scan
        .photos
        .par_iter()
        .enumerate()
        .filter_map(|(i, p)| {
            crate::io::image::read_rgb8(&scan.dir.join(&p.name))
                .err()
                .map(|e| (i, e))
        })
        .collect();
    match failures.into_iter().min_by_key(|(i, _)| *i) {
        Some((_, MvsError::Image { path, message })) => Err(MvsError::Image {
            path,
            message: format!("{message}; fix the file or move it out of the folder"),
        }),
        Some((_, e)) => Err(e),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn extensions_and_reasons() {
        assert_eq!(not_a_photo("a.JPG"), None);
        assert_eq!(not_a_photo("b.jpeg"), None);
        assert_eq!(not_a_photo("c.png"), None);
        assert!(not_a_photo("d.HEIC")
            .unwrap()
            .contains("convert it to JPEG"));
        assert!(not_a_photo("notes.txt")
            .unwrap()
            .contains("not a photograph"));
        assert!(not_a_photo("noext").is_some());
    }
}
