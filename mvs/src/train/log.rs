//! The run folder's logs: one JSON object per line (`train.jsonl`,
//! `val.jsonl`), plus the human-readable `log.txt`. Lines are appended and flushed as they happen;
//! on resume each file is cut back to the rows up to the resumed step, so a
//! resumed run's logs read like an uninterrupted one's.

use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

use serde_json::{Map, Value};

use crate::error::{MvsError, Result};

fn append(path: &Path) -> Result<File> {
    OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|e| MvsError::io(path, "opening the log for appending", e))
}

/// Keeps the lines of `path` for which `keep` holds (rewritten atomically).
fn cut(path: &Path, keep: &dyn Fn(&str) -> bool) -> Result<()> {
    if !path.exists() {
        return Ok(());
    }
    let file = File::open(path).map_err(|e| MvsError::io(path, "reading the log", e))?;
    let mut text = String::new();
    for line in BufReader::new(file).lines() {
        let line = line.map_err(|e| MvsError::io(path, "reading the log", e))?;
        if keep(&line) {
            text.push_str(&line);
            text.push('\n');
        }
    }
    crate::io::write_atomic(path, text.as_bytes())
}

fn step_of(json_line: &str) -> Option<u64> {
    serde_json::from_str::<Value>(json_line)
        .ok()?
        .get("step")?
        .as_u64()
}

/// One JSONL log with a fixed column list: every row carries every column.
/// One format per run — JSON lines keep types and nulls, and a spreadsheet
/// takes them through e.g. `jq -r '[.step, .loss] | @csv' train.jsonl`.
pub struct Table {
    path: PathBuf,
    file: File,
    columns: Vec<String>,
}

impl Table {
    /// Opens `{dir}/{name}.jsonl`. With `resume_step` rows after that step
    /// are dropped first; otherwise the file starts empty.
    pub fn open(
        dir: &Path,
        name: &str,
        columns: &[&str],
        resume_step: Option<u64>,
    ) -> Result<Table> {
        let path = dir.join(format!("{name}.jsonl"));
        match resume_step {
            Some(step) => cut(&path, &|l| step_of(l).is_some_and(|s| s <= step))?,
            None => crate::io::write_atomic(&path, b"")?,
        }
        Ok(Table {
            file: append(&path)?,
            path,
            columns: columns.iter().map(|c| c.to_string()).collect(),
        })
    }

    /// Appends one row; every column must be in `row`.
    pub fn write(&mut self, row: &Map<String, Value>) -> Result<()> {
        if let Some(missing) = self.columns.iter().find(|c| !row.contains_key(*c)) {
            return Err(MvsError::invalid(
                "log",
                format!("a row of {} lacks column `{missing}`", self.path.display()),
            ));
        }
        let mut line = serde_json::to_string(row)
            .map_err(|e| MvsError::invalid("log", format!("cannot encode a row: {e}")))?;
        line.push('\n');
        self.file
            .write_all(line.as_bytes())
            .and_then(|()| self.file.flush())
            .map_err(|e| MvsError::io(&self.path, "appending to the log", e))
    }
}

/// Every row of a JSONL log (for the curves).
pub fn read_rows(path: &Path) -> Result<Vec<Map<String, Value>>> {
    if !path.exists() {
        return Ok(Vec::new());
    }
    let text = std::fs::read_to_string(path).map_err(|e| MvsError::io(path, "reading", e))?;
    Ok(text
        .lines()
        .filter_map(|l| match serde_json::from_str(l) {
            Ok(Value::Object(m)) => Some(m),
            _ => None,
        })
        .collect())
}

/// The text log `log.txt`: settings at the start, epoch summaries, events.
pub struct TextLog {
    path: PathBuf,
    file: File,
}

impl TextLog {
    pub fn open(dir: &Path, fresh: bool) -> Result<TextLog> {
        let path = dir.join("log.txt");
        if fresh {
            crate::io::write_atomic(&path, b"")?;
        }
        Ok(TextLog {
            file: append(&path)?,
            path,
        })
    }

    /// Appends `text` and a newline.
    pub fn line(&mut self, text: &str) -> Result<()> {
        writeln!(self.file, "{text}")
            .and_then(|()| self.file.flush())
            .map_err(|e| MvsError::io(&self.path, "appending to the log", e))
    }
}
