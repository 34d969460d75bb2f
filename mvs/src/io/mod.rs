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
pub mod lock;
pub mod pair;
pub mod pfm;
pub mod ply;

use crate::error::{MvsError, Result};
use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Duration;

/// Reads a whole file, mapping failure to [`MvsError::Io`] with the path.
pub fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    layers::read_file(path).map_err(|e| MvsError::io(path, "reading", e))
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
/// The first write of a process into a folder also removes the temporary
/// files that interrupted writes left there ([`remove_stale_temps`]).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    if let Some(dir) = path.parent() {
        let dir = if dir.as_os_str().is_empty() {
            Path::new(".")
        } else {
            dir
        };
        static CLEANED: Mutex<Option<HashSet<PathBuf>>> = Mutex::new(None);
        let first = CLEANED
            .lock()
            .map(|mut seen| {
                seen.get_or_insert_with(HashSet::new)
                    .insert(dir.to_path_buf())
            })
            .unwrap_or(false);
        if first {
            remove_stale_temps(dir, STALE_TEMP_AGE);
        }
    }
    layers::write_atomic(path, bytes)?;
    RECORDED.with(|r| {
        if let Some(list) = r.borrow_mut().as_mut() {
            list.push(path.to_path_buf());
        }
    });
    Ok(())
}

thread_local! {
    /// The paths [`write_atomic`] wrote on this thread inside [`record_writes`].
    static RECORDED: std::cell::RefCell<Option<Vec<PathBuf>>> = const { std::cell::RefCell::new(None) };
}

/// Runs `f` and returns, with its result, every path [`write_atomic`] wrote
/// on this thread meanwhile (in order; the writers of this module all go
/// through it). A multi-file output (a synthetic scene) lists them in its
/// completion marker.
pub fn record_writes<T>(f: impl FnOnce() -> T) -> (T, Vec<PathBuf>) {
    let outer = RECORDED.with(|r| r.borrow_mut().replace(Vec::new()));
    let value = f();
    let mut list = RECORDED
        .with(|r| std::mem::replace(&mut *r.borrow_mut(), outer))
        .unwrap_or_default();
    // A nested recording's files also belong to the outer one.
    RECORDED.with(|r| {
        if let Some(o) = r.borrow_mut().as_mut() {
            o.extend(list.iter().cloned());
        }
    });
    list.dedup();
    (value, list)
}

/// A temporary file older than this is stale even if its PID is alive
/// again (PIDs are reused): no single write takes an hour.
pub const STALE_TEMP_AGE: Duration = Duration::from_secs(3600);

/// The writer PID of a temporary-file name `.{NAME}.{PID}-{N}.tmp`, the
/// pattern [`layers::write_atomic`] uses; `None` for every other name.
pub fn temp_file_pid(name: &str) -> Option<u32> {
    let inner = name.strip_prefix('.')?.strip_suffix(".tmp")?;
    let (target, pid_n) = inner.rsplit_once('.')?;
    let (pid, n) = pid_n.split_once('-')?;
    let digits = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    if target.is_empty() || !digits(pid) || !digits(n) {
        return None;
    }
    pid.parse().ok()
}

/// Removes the temporary files of interrupted writes in `dir`, and only
/// those. The rule: a file is removed when its name matches
/// `.{NAME}.{PID}-{N}.tmp` ([`temp_file_pid`]) and either no process `PID`
/// is running (checked through `/proc/PID`, Linux) and it is not this
/// process, or it was last modified more than `max_age` ago. Everything else
/// — other hidden files, a live writer's temp file — is left alone. Errors
/// (a folder that cannot be listed, a file removed meanwhile) are ignored:
/// cleaning is best effort and never fails a write. Returns the count removed.
pub fn remove_stale_temps(dir: &Path, max_age: Duration) -> usize {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    let proc_fs = Path::new("/proc/self").exists();
    let me = std::process::id();
    let mut removed = 0;
    for entry in entries.flatten() {
        let name = entry.file_name();
        let Some(pid) = name.to_str().and_then(temp_file_pid) else {
            continue;
        };
        let Ok(meta) = entry.metadata() else { continue };
        if !meta.is_file() {
            continue;
        }
        let dead = proc_fs && pid != me && !Path::new(&format!("/proc/{pid}")).exists();
        let old = meta
            .modified()
            .ok()
            .and_then(|t| t.elapsed().ok())
            .is_some_and(|age| age > max_age);
        if (dead || old) && std::fs::remove_file(entry.path()).is_ok() {
            removed += 1;
        }
    }
    removed
}

/// A path as text for a JSON report or marker: every path that reaches JSON
/// goes through here. serde refuses a path that is not UTF-8 (`json!(path)`
/// panics on it), so invalid bytes become U+FFFD, as `Path::display` shows
/// them; a UTF-8 path is unchanged (old settings and markers still match).
pub fn path_text(path: &Path) -> String {
    path.to_string_lossy().into_owned()
}

/// [`path_text`] of an optional path (`null` in JSON when absent).
pub fn path_text_opt(path: Option<&Path>) -> Option<String> {
    path.map(path_text)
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
    let (h, w) = (parse(h)?, parse(w)?);
    let max = crate::check::MAX_SIDE;
    if !(1..=max).contains(&h) || !(1..=max).contains(&w) {
        return Err(format!("expected sides of 1..={max} pixels, got `{text}`"));
    }
    Ok((h, w))
}

#[cfg(test)]
mod tests {
    #[test]
    fn sizes_parse_as_height_by_width() {
        assert_eq!(super::parse_size("64x96"), Ok((64, 96)));
        assert_eq!(super::parse_size("128X160"), Ok((128, 160)));
        assert!(super::parse_size("128").is_err());
        assert!(super::parse_size("ax96").is_err());
        assert!(super::parse_size("0x96").is_err());
        assert!(super::parse_size("99999x96").is_err());
    }
}
