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
use std::io::Write;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};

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

/// Writes `bytes` to `path` atomically: creates the parent directory if
/// needed, writes `.<name>.tmp<pid>-<n>` beside the target, then renames it
/// into place (a rename within one directory is atomic on POSIX file systems).
/// Not fsync'ed: atomic against concurrent readers and interrupted writers,
/// not against power loss.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => std::path::PathBuf::from("."),
    };
    std::fs::create_dir_all(&dir).map_err(|e| MvsError::io(&dir, "creating directory", e))?;
    let name = path
        .file_name()
        .ok_or_else(|| MvsError::invalid("path", format!("{} has no file name", path.display())))?;
    let tmp = dir.join(format!(
        ".{}.tmp{}-{}",
        name.to_string_lossy(),
        std::process::id(),
        COUNTER.fetch_add(1, Ordering::Relaxed)
    ));
    let result = (|| {
        let mut file =
            std::fs::File::create(&tmp).map_err(|e| MvsError::io(&tmp, "creating", e))?;
        file.write_all(bytes)
            .map_err(|e| MvsError::io(&tmp, "writing", e))?;
        drop(file);
        std::fs::rename(&tmp, path).map_err(|e| MvsError::io(path, "renaming into place", e))
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Parses one whitespace-separated number token as a finite `f64`.
pub(crate) fn parse_finite(token: &str) -> Option<f64> {
    token.parse::<f64>().ok().filter(|v| v.is_finite())
}
