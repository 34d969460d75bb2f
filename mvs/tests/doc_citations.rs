//! Every section the repository cites exists in `docs/`.
//!
//! Code, scripts, fixtures and READMEs cite the method's description as
//! "SPEC §5.3", "SPEC 5.3" or a bare "§5.3" (ranges such as "§5.1–5.2" cite
//! both ends); each such number must be the number of a heading
//! `## §5.3 …` in a markdown file under `docs/` (docs/SPEC.md). And a
//! document named in capitals (`NAME.md`) must be a file of the repository,
//! so no comment points at notes that only exist outside it.
//!
//! The scan covers every `.rs`, `.py`, `.sh`, `.md` and `.toml` file of the
//! workspace except `target/`, `.git/` and this file (whose examples below
//! are not citations).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

const SECTION: char = '§';

/// The workspace root (the parent of the `mvs` crate).
fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("mvs sits inside the workspace")
        .to_path_buf()
}

/// Source and documentation files below `dir`, skipping build output and VCS data.
fn files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        let name = entry.file_name();
        let name = name.to_string_lossy();
        if path.is_dir() {
            if !(name == "target" || name.starts_with('.')) {
                files(&path, out);
            }
        } else if ["rs", "py", "sh", "md", "toml"]
            .iter()
            .any(|ext| path.extension().is_some_and(|e| e == *ext))
        {
            out.push(path);
        }
    }
}

/// A section number at the start of `s` (`5`, `5.3`, `13.10`; a trailing
/// dot ends a sentence and is not part of it), with the bytes it used.
fn number(s: &str) -> Option<(String, usize)> {
    let mut end = 0;
    let bytes = s.as_bytes();
    while end < bytes.len() {
        let c = bytes[end];
        let digit_after_dot = c == b'.' && bytes.get(end + 1).is_some_and(u8::is_ascii_digit);
        if c.is_ascii_digit() || (digit_after_dot && end > 0) {
            end += 1;
        } else {
            break;
        }
    }
    (end > 0).then(|| (s[..end].to_string(), end))
}

/// The section numbers `text` cites: after `§` (one optional space) and
/// after `SPEC ` (then a digit); a range `a–b` / `a-b` adds its end `b`.
fn citations(text: &str) -> Vec<String> {
    let mut found = Vec::new();
    let mut starts: Vec<usize> = text
        .match_indices(SECTION)
        .map(|(i, _)| i + SECTION.len_utf8())
        .collect();
    starts.extend(text.match_indices("SPEC ").map(|(i, _)| i + "SPEC ".len()));
    for start in starts {
        let mut rest = &text[start..];
        if !text[..start].ends_with("SPEC ") {
            rest = rest.strip_prefix(' ').unwrap_or(rest);
        }
        let Some((first, used)) = number(rest) else {
            continue;
        };
        found.push(first);
        let after = &rest[used..];
        let range_end = after
            .strip_prefix('–')
            .or_else(|| after.strip_prefix('-'))
            // `a–§b` is counted at its own `§`.
            .filter(|r| !r.starts_with(SECTION))
            .and_then(number);
        if let Some((last, _)) = range_end {
            found.push(last);
        }
    }
    found
}

/// Section numbers of the headings `#… §N title` in `text`.
fn headings(text: &str) -> Vec<String> {
    text.lines()
        .filter_map(|line| {
            let rest = line.strip_prefix('#')?.trim_start_matches('#').trim_start();
            number(rest.strip_prefix(SECTION)?).map(|(n, _)| n)
        })
        .collect()
}

/// Document names in capitals ending in `.md` (`README.md`, `docs/SPEC.md`): their file names.
fn capital_documents(text: &str) -> Vec<String> {
    let mut names = Vec::new();
    for (i, _) in text.match_indices(".md") {
        let after = text[i + 3..].chars().next();
        if after.is_some_and(|c| c.is_alphanumeric() || c == '_') {
            continue;
        }
        let stem: String = text[..i]
            .chars()
            .rev()
            .take_while(|c| c.is_ascii_alphanumeric() || *c == '_' || *c == '-')
            .collect::<Vec<_>>()
            .into_iter()
            .rev()
            .collect();
        if !stem.is_empty() && stem.chars().all(|c| !c.is_ascii_lowercase()) {
            names.push(format!("{stem}.md"));
        }
    }
    names
}

#[test]
fn the_parsers_read_citations_headings_and_document_names() {
    let s = SECTION;
    assert_eq!(
        citations(&format!(
            "(SPEC {s}5.3, {s}13.10) and {s}9. Then {s}5.1–5.2, {s} 8, SPEC 8.2; {s}4.1-{s}4.4"
        )),
        ["5.3", "13.10", "9", "5.1", "5.2", "8", "4.1", "4.4", "8.2"]
    );
    assert!(citations("SPEC section, SPECS 3, x§y").is_empty());
    assert_eq!(
        headings(&format!(
            "# Title\n## {s}5 Cost\n### {s}5.3 View\n#### no\ntext {s}7\n"
        )),
        ["5", "5.3"]
    );
    assert_eq!(
        capital_documents("see models/README.md, docs/SPEC.md and summary.md or X.mdx"),
        ["README.md", "SPEC.md"]
    );
}

#[test]
fn every_cited_section_and_document_exists_in_the_repository() {
    let root = root();
    let mut all = Vec::new();
    files(&root, &mut all);
    let this_file = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/doc_citations.rs");
    let this_file = this_file.canonicalize().unwrap_or(this_file);
    let docs = root.join("docs");

    let mut sections = BTreeSet::new();
    let mut document_names = BTreeSet::new();
    for path in &all {
        if let Some(name) = path.file_name() {
            document_names.insert(name.to_string_lossy().into_owned());
        }
        if path.starts_with(&docs) && path.extension().is_some_and(|e| e == "md") {
            let text = std::fs::read_to_string(path).expect("docs are UTF-8");
            sections.extend(headings(&text));
        }
    }
    assert!(
        sections.contains("5.3") && sections.contains("13.10"),
        "docs/SPEC.md should carry the numbered headings, found {sections:?}"
    );

    let mut missing: BTreeMap<String, Vec<String>> = BTreeMap::new();
    let mut cited = 0;
    for path in &all {
        if path.canonicalize().is_ok_and(|p| p == this_file) {
            continue;
        }
        let Ok(text) = std::fs::read_to_string(path) else {
            continue;
        };
        let shown = path
            .strip_prefix(&root)
            .unwrap_or(path)
            .display()
            .to_string();
        for (line_no, line) in text.lines().enumerate() {
            for n in citations(line) {
                cited += 1;
                if !sections.contains(&n) {
                    missing
                        .entry(format!("§{n}"))
                        .or_default()
                        .push(format!("{shown}:{}", line_no + 1));
                }
            }
            for doc in capital_documents(line) {
                if !document_names.contains(&doc) {
                    missing
                        .entry(doc)
                        .or_default()
                        .push(format!("{shown}:{}", line_no + 1));
                }
            }
        }
    }
    assert!(
        cited > 100,
        "only {cited} citations found: is the scan looking in {root:?}?"
    );
    assert!(
        missing.is_empty(),
        "cited but not in the repository (no heading under docs/, or no such file):\n{}",
        missing
            .iter()
            .map(|(what, at)| format!("  {what}: {}", at.join(", ")))
            .collect::<Vec<_>>()
            .join("\n")
    );
}
