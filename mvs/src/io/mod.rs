//! Readers and writers for every file format the system touches: MVSNet
//! camera files, `pair.txt`, PFM depth maps, PLY point clouds and PNG/JPEG
//! images (SPEC §10).
//!
//! Every writer is atomic: the bytes go to a temporary file in the target's
//! directory which is then renamed over the target, so a reader (or a crash)
//! never sees a half-written file. Every reader returns [`MvsError`] naming
//! the file, the line or field, and what was expected — never a panic.

pub mod cam;
pub mod image;
pub mod pair;
pub mod pfm;
pub mod ply;

use crate::error::{MvsError, Result};
use std::path::Path;

/// Reads a whole file, mapping failure to [`MvsError::Io`] with the path.
pub fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| MvsError::io(path, "reading", e))
}

/// Reads a whole text file; invalid UTF-8 is a parse error naming the byte offset.
pub fn read_text(path: &Path) -> Result<String> {
    let bytes = read_bytes(path)?;
    String::from_utf8(bytes).map_err(|e| {
        MvsError::parse(
            path,
            format!("byte {}", e.utf8_error().valid_up_to()),
            "expected UTF-8 text",
        )
    })
}

/// Writes `bytes` to `path` atomically (temporary file beside it, flushed,
/// then renamed; the parent folder is created): [`layers::write_atomic`].
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    Ok(layers::write_atomic(path, bytes)?)
}

/// Parses one whitespace-separated number token as a finite `f64`.
pub(crate) fn parse_finite(token: &str) -> Option<f64> {
    token.parse::<f64>().ok().filter(|v| v.is_finite())
}

/// Parses an image size `HxW` (e.g. `128x160`): the `--size` options and the
/// `max_size` field of infer settings files.
pub fn parse_size(text: &str) -> std::result::Result<(usize, usize), String> {
    let (h, w) = text
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("expected HxW (e.g. 128x160), got `{text}`"))?;
    let parse = |s: &str| {
        s.trim()
            .parse::<usize>()
            .map_err(|_| format!("expected HxW with integer sides, got `{text}`"))
    };
    Ok((parse(h)?, parse(w)?))
}

#[cfg(test)]
mod tests {
    #[test]
    fn sizes_parse_as_height_by_width() {
        assert_eq!(super::parse_size("64x96"), Ok((64, 96)));
        assert_eq!(super::parse_size("128X160"), Ok((128, 160)));
        assert!(super::parse_size("128").is_err());
        assert!(super::parse_size("ax96").is_err());
    }
}
