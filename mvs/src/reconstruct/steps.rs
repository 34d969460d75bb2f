//! Completion markers of the `lamvs reconstruct` steps: `DIR/steps/{step}.json`,
//! written atomically after the step's outputs.
//!
//! A marker holds the step's settings (as JSON), its key, the files it
//! produced with their sizes, its wall time and its details (what the report
//! shows). The key is FNV-1a 64 of the settings and of the *output id* of the
//! step before it, and every completed step draws a fresh output id; so a
//! step is redone when its own settings change, when any step before it was
//! redone (even with the same settings: COLMAP is not bit-reproducible), or
//! when one of its files is missing or has another size. A redone step
//! removes its old outputs first, so no stale file survives a change.

use crate::error::{MvsError, Result};
use crate::infer::fnv1a64;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

/// The version of the marker format (part of every key: a format change
/// redoes everything rather than misreading old markers).
const FORMAT: &str = "lamvs reconstruct 1";

/// One completed step.
#[derive(Debug, Clone, PartialEq)]
pub struct Marker {
    pub step: String,
    pub key: String,
    /// Fresh per completion; the next step's key includes it.
    pub output_id: String,
    pub settings: Value,
    /// Paths relative to the run folder, with sizes in bytes.
    pub files: Vec<(String, u64)>,
    pub seconds: f64,
    pub details: Value,
}

/// `DIR/steps/{step}.json`.
pub fn marker_path(dir: &Path, step: &str) -> PathBuf {
    dir.join("steps").join(format!("{step}.json"))
}

/// The key of a step with `settings` after the step whose output id is
/// `upstream` (`""` for the first step).
pub fn step_key(settings: &Value, upstream: &str) -> String {
    let text = json!({"format": FORMAT, "settings": settings, "upstream": upstream}).to_string();
    format!("{:016x}", fnv1a64(text.as_bytes()))
}

/// A new output id (time, process and key: unique per completion).
fn new_output_id(key: &str) -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    let text = format!("{key} {nanos} {}", std::process::id());
    format!("{:016x}", fnv1a64(text.as_bytes()))
}

/// Every file under `paths` (files or folders, relative to `dir`),
/// recursively, in sorted order, with sizes.
pub fn list_files(dir: &Path, paths: &[&str]) -> Result<Vec<(String, u64)>> {
    fn walk(dir: &Path, rel: &Path, out: &mut Vec<(String, u64)>) -> Result<()> {
        let full = dir.join(rel);
        let meta = std::fs::metadata(&full).map_err(|e| MvsError::io(&full, "reading", e))?;
        if meta.is_dir() {
            let mut names = Vec::new();
            for entry in std::fs::read_dir(&full).map_err(|e| MvsError::io(&full, "listing", e))? {
                let entry = entry.map_err(|e| MvsError::io(&full, "listing", e))?;
                names.push(entry.file_name());
            }
            names.sort();
            for name in names {
                walk(dir, &rel.join(name), out)?;
            }
        } else {
            out.push((crate::io::path_text(rel), meta.len()));
        }
        Ok(())
    }
    let mut out = Vec::new();
    for p in paths {
        walk(dir, Path::new(p), &mut out)?;
    }
    Ok(out)
}

impl Marker {
    /// A marker for a step that just completed.
    pub fn completed(
        step: &str,
        key: String,
        settings: Value,
        files: Vec<(String, u64)>,
        seconds: f64,
        details: Value,
    ) -> Marker {
        Marker {
            step: step.to_string(),
            output_id: new_output_id(&key),
            key,
            settings,
            files,
            seconds,
            details,
        }
    }

    fn json(&self) -> Value {
        json!({
            "step": self.step,
            "key": self.key,
            "output_id": self.output_id,
            "settings": self.settings,
            "seconds": self.seconds,
            "details": self.details,
            "files": self.files.iter().map(|(p, b)| json!([p, b])).collect::<Vec<_>>(),
        })
    }

    /// Writes `DIR/steps/{step}.json` atomically.
    pub fn write(&self, dir: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(&self.json())
            .map_err(|e| MvsError::invalid("marker", e.to_string()))?;
        crate::io::write_atomic(
            &marker_path(dir, &self.step),
            format!("{text}\n").as_bytes(),
        )
    }

    /// Reads a marker; `None` when it is missing or not a marker (a broken
    /// marker only means the step is redone).
    pub fn read(dir: &Path, step: &str) -> Option<Marker> {
        let text = std::fs::read_to_string(marker_path(dir, step)).ok()?;
        let v: Value = serde_json::from_str(&text).ok()?;
        let s = |k: &str| v.get(k)?.as_str().map(str::to_owned);
        let files = v
            .get("files")?
            .as_array()?
            .iter()
            .map(|f| Some((f.get(0)?.as_str()?.to_owned(), f.get(1)?.as_u64()?)))
            .collect::<Option<Vec<_>>>()?;
        Some(Marker {
            step: s("step")?,
            key: s("key")?,
            output_id: s("output_id")?,
            settings: v.get("settings")?.clone(),
            files,
            seconds: v.get("seconds")?.as_f64()?,
            details: v.get("details")?.clone(),
        })
    }

    /// The marker of `step` if it has `key` and every file it lists is
    /// there with its size.
    pub fn complete(dir: &Path, step: &str, key: &str) -> Option<Marker> {
        let m = Marker::read(dir, step)?;
        let intact = m.key == key
            && m.files.iter().all(|(p, bytes)| {
                std::fs::metadata(dir.join(p))
                    .is_ok_and(|meta| meta.is_file() && meta.len() == *bytes)
            });
        intact.then_some(m)
    }
}

/// Removes files or folders (relative to `dir`) if they exist.
pub fn remove_outputs(dir: &Path, paths: &[&str]) -> Result<()> {
    for p in paths {
        let full = dir.join(p);
        let result = match std::fs::symlink_metadata(&full) {
            Ok(meta) if meta.is_dir() => std::fs::remove_dir_all(&full),
            Ok(_) => std::fs::remove_file(&full),
            Err(_) => continue,
        };
        result.map_err(|e| MvsError::io(&full, "removing an old output", e))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_follow_settings_and_upstream() {
        let a = step_key(&json!({"x": 1}), "u1");
        assert_eq!(a, step_key(&json!({"x": 1}), "u1"));
        assert_ne!(a, step_key(&json!({"x": 2}), "u1"));
        assert_ne!(a, step_key(&json!({"x": 1}), "u2"));
    }

    #[test]
    fn markers_round_trip_and_check_their_files() {
        let dir = std::env::temp_dir().join(format!("lamvs-steps-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        crate::io::write_atomic(&dir.join("out/a.txt"), b"abc").unwrap();
        let files = list_files(&dir, &["out"]).unwrap();
        assert_eq!(files, vec![("out/a.txt".to_string(), 3)]);
        let key = step_key(&json!({"x": 1}), "");
        let m = Marker::completed(
            "s",
            key.clone(),
            json!({"x": 1}),
            files,
            1.5,
            json!({"n": 2}),
        );
        m.write(&dir).unwrap();
        assert_eq!(Marker::complete(&dir, "s", &key), Some(m.clone()));
        assert_eq!(Marker::complete(&dir, "s", "other"), None);
        crate::io::write_atomic(&dir.join("out/a.txt"), b"abcd").unwrap();
        assert_eq!(Marker::complete(&dir, "s", &key), None);
        remove_outputs(&dir, &["out", "missing"]).unwrap();
        assert!(!dir.join("out").exists());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
