//! `pair.txt`: the ranked source views of every reference view (SPEC §10.2).
//!
//! ```text
//! V
//! ref_id                                   ┐ V blocks
//! M id_1 score_1 id_2 score_2 … id_M score_M ┘ sources by descending score
//! ```

use super::cam::shorten;
use super::{parse_finite, read_text, write_atomic};
use crate::error::{MvsError, Result};
use std::fmt::Write as _;
use std::path::Path;

/// One reference view and its ranked sources.
#[derive(Debug, Clone, PartialEq)]
pub struct PairEntry {
    pub ref_id: usize,
    /// `(view id, score)`, best first, as stored.
    pub sources: Vec<(usize, f64)>,
}

impl PairEntry {
    /// The source ids in ranked order.
    pub fn source_ids(&self) -> Vec<usize> {
        self.sources.iter().map(|&(id, _)| id).collect()
    }
}

/// A whole pair file, blocks in file order.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PairFile {
    pub entries: Vec<PairEntry>,
}

impl PairFile {
    /// The reference view ids in file order (repeats next to each other
    /// dropped): the views a scene's tools iterate over.
    pub fn reference_ids(&self) -> Vec<usize> {
        let mut ids: Vec<usize> = self.entries.iter().map(|e| e.ref_id).collect();
        ids.dedup();
        ids
    }
}

/// Reads a pair file. The count line, every id and every `M` must be
/// non-negative integers, each source line must hold exactly `1 + 2M` tokens
/// and scores must be finite numbers; a source list names distinct views other
/// than its reference. Lines after the `V` blocks must be blank.
pub fn read_pair(path: &Path) -> Result<PairFile> {
    parse_pair(path, &read_text(path)?)
}

/// [`read_pair`] on text in memory (`path` is only used in errors).
pub fn parse_pair(path: &Path, text: &str) -> Result<PairFile> {
    let lines: Vec<&str> = text.lines().collect();
    let get = |i: usize, what: &str| -> Result<&str> {
        lines.get(i).map(|l| l.trim()).ok_or_else(|| {
            MvsError::parse(
                path,
                format!("line {}", i + 1),
                format!("file ends after {} lines; expected {what}", lines.len()),
            )
        })
    };
    let integer = |i: usize, token: &str, what: &str| -> Result<usize> {
        token.parse::<usize>().map_err(|_| {
            MvsError::parse(
                path,
                format!("line {}", i + 1),
                format!(
                    "expected a non-negative integer {what}, got `{}`",
                    shorten(token)
                ),
            )
        })
    };
    let count_line = get(0, "the number of views")?;
    let count = integer(0, count_line, "(the number of views)")?;
    // Every block needs two lines: a larger count than that is a corrupt header,
    // and refusing it here also bounds the allocation below.
    if count > lines.len() / 2 {
        return Err(MvsError::parse(
            path,
            "line 1",
            format!(
                "header says {count} views, which need {} lines, but the file has {}",
                1 + 2 * count,
                lines.len()
            ),
        ));
    }
    let mut entries = Vec::with_capacity(count);
    for v in 0..count {
        let ref_line = 1 + 2 * v;
        let ref_id = integer(
            ref_line,
            get(ref_line, "a reference view id")?,
            "(reference view id)",
        )?;
        let src_line = ref_line + 1;
        let tokens: Vec<&str> = get(src_line, "a source list `M id score …`")?
            .split_whitespace()
            .collect();
        let m = match tokens.first() {
            Some(t) => integer(src_line, t, "M (number of sources)")?,
            None => {
                return Err(MvsError::parse(
                    path,
                    format!("line {}", src_line + 1),
                    "expected a source list `M id_1 score_1 …`, got an empty line",
                ))
            }
        };
        // Compared as `(len − 1) / 2` so that a huge `M` cannot wrap `1 + 2M`;
        // the check also bounds the allocation below by the line's length.
        if tokens.len().is_multiple_of(2) || m != (tokens.len() - 1) / 2 {
            return Err(MvsError::parse(
                path,
                format!("line {}", src_line + 1),
                format!(
                    "expected {} tokens (M = {m} id/score pairs after M), got {}",
                    m.checked_mul(2)
                        .and_then(|t| t.checked_add(1))
                        .map_or("1 + 2·M".to_string(), |t| t.to_string()),
                    tokens.len()
                ),
            ));
        }
        let mut sources = Vec::with_capacity(m);
        for k in 0..m {
            let id = integer(
                src_line,
                tokens[1 + 2 * k],
                &format!("(id of source {})", k + 1),
            )?;
            let score = parse_finite(tokens[2 + 2 * k]).ok_or_else(|| {
                MvsError::parse(
                    path,
                    format!("line {}", src_line + 1),
                    format!(
                        "expected a finite score for source {}, got `{}`",
                        k + 1,
                        shorten(tokens[2 + 2 * k])
                    ),
                )
            })?;
            sources.push((id, score));
        }
        // A view is not its own source, and a source listed twice would be
        // tested twice (fusion) or fed twice (the network).
        let mut seen = std::collections::HashSet::with_capacity(m);
        for (k, &(id, _)) in sources.iter().enumerate() {
            let why = if id == ref_id {
                format!("source {} is the reference view {ref_id} itself", k + 1)
            } else if !seen.insert(id) {
                format!("source {} repeats view {id}", k + 1)
            } else {
                continue;
            };
            return Err(MvsError::parse(
                path,
                format!("line {}", src_line + 1),
                format!("{why}; expected distinct views other than the reference"),
            ));
        }
        entries.push(PairEntry { ref_id, sources });
    }
    if let Some(extra) = (1 + 2 * count..lines.len()).find(|&i| !lines[i].trim().is_empty()) {
        return Err(MvsError::parse(
            path,
            format!("line {}", extra + 1),
            format!("expected the end of the file after {count} view blocks"),
        ));
    }
    Ok(PairFile { entries })
}

/// Writes a pair file; scores in their shortest round-trip decimal form.
pub fn write_pair(path: &Path, pair: &PairFile) -> Result<()> {
    write_atomic(path, format_pair(pair).as_bytes())
}

/// The text [`write_pair`] writes.
pub fn format_pair(pair: &PairFile) -> String {
    let mut s = format!("{}\n", pair.entries.len());
    for e in &pair.entries {
        let _ = write!(s, "{}\n{}", e.ref_id, e.sources.len());
        for &(id, score) in &e.sources {
            let _ = write!(s, " {id} {score:?}");
        }
        s.push('\n');
    }
    s
}
