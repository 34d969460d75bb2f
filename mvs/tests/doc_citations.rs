//! Every section, document and path the repository cites exists in it.
//!
//! Code, scripts, fixtures and READMEs cite the method's description as
//! "SPEC §5.3", "SPEC 5.3" or a bare "§5.3" (ranges such as "§5.1–5.2" cite
//! both ends); each such number must be the number of a heading
//! `## §5.3 …` in a markdown file under `docs/` (docs/SPEC.md). And a
//! document named in capitals (`NAME.md`) must be a file of the repository,
//! so no comment points at notes that only exist outside it.
//!
//! Paths: in Markdown files and Rust doc comments, a path written in
//! backticks (or on a line of a fenced code block in Markdown) whose first
//! component is one of the repository's own top-level folders
//! ([`TRACKED_FOLDERS`]) must exist, relative to the repository root or, for
//! crate-relative paths such as `tests/it.rs` in a crate's docs, to the
//! citing file's crate or folder; and every relative Markdown link
//! `[text](target)` must reach a file or folder. Paths outside those folders
//! (`runs/…`, `OUT/…`, `target/…`) are what commands write at run time and
//! are not checked; nor are patterns (`*`, `{a,b}`, `<case>`, `$VAR`, `…`).
//! Nothing may point at the sibling folder that once held the PyTorch
//! reference and data beside the repository (`reference/` and
//! `tests/fixtures/` hold them now).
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

/// Top-level folders of the repository: a cited path starting with one of
/// them names a file the repository must have.
const TRACKED_FOLDERS: [&str; 9] = [
    "autograd",
    "docs",
    "layers",
    "models",
    "mvs",
    "reference",
    "scripts",
    "tensor",
    "tests",
];

/// Text that would point outside the repository, at the folder beside it.
fn cites_outside(line: &str) -> bool {
    // Spelled in pieces so that this file does not match itself.
    let sibling = format!("../{}/", "shared");
    let absolute = format!("/work/{}", "shared");
    line.contains(&sibling) || line.contains(&absolute)
}

/// One word of a command or sentence as a repository path, if it is one:
/// punctuation around it and a `:line`, `::test_name` or `#anchor` suffix
/// removed; `None` for patterns and placeholders and for paths outside
/// [`TRACKED_FOLDERS`].
fn as_tracked_path(word: &str) -> Option<String> {
    let word = word.trim_start_matches(['(', '[', '"', '\'']);
    let word = word.trim_end_matches(['.', ',', ';', ':', ')', ']', '"', '\'', '!', '?']);
    let word = word.split(['#', ':']).next().unwrap_or_default();
    if word.contains(['*', '?', '{', '}', '<', '>', '$', '…', '|', '=', '\\'])
        || word.contains("...")
    {
        return None;
    }
    let (first, rest) = word.split_once('/')?;
    (TRACKED_FOLDERS.contains(&first) && !rest.starts_with('/')).then(|| word.to_string())
}

/// The repository paths in the backticked spans of `line`.
fn backticked_paths(line: &str) -> Vec<String> {
    line.split('`')
        .skip(1)
        .step_by(2)
        .flat_map(|span| span.split_whitespace().filter_map(as_tracked_path))
        .collect()
}

/// The relative targets of the Markdown links `[text](target)` in `line`
/// (not URLs, not `#anchors` of the same page; the anchor part removed).
fn link_targets(line: &str) -> Vec<String> {
    let mut targets = Vec::new();
    for (i, _) in line.match_indices("](") {
        let rest = &line[i + 2..];
        let Some(end) = rest.find(')') else {
            continue;
        };
        let target = rest[..end].split('#').next().unwrap_or_default().trim();
        let external = target.contains("://") || target.starts_with("mailto:");
        if !target.is_empty() && !external && !target.contains(char::is_whitespace) {
            targets.push(target.to_string());
        }
    }
    targets
}

/// The folder of the crate `file` belongs to (the nearest folder with a
/// `Cargo.toml`), if below the root.
fn crate_dir(root: &Path, file: &Path) -> Option<PathBuf> {
    file.ancestors()
        .skip(1)
        .take_while(|dir| dir.starts_with(root))
        .find(|dir| dir.join("Cargo.toml").is_file())
        .map(Path::to_path_buf)
}

#[test]
fn the_path_parsers_find_repository_paths_and_links() {
    assert_eq!(
        backticked_paths(
            "run `scripts/bench_vs_torch.sh -r 3 micro`, read `reference/README.md`, \
             `mvs/src/golden/mod.rs:42`, `mvs/tests/it.rs::a_test` and `docs/SPEC.md#5` \
             (`runs/rich1`, `OUT/x`)"
        ),
        [
            "scripts/bench_vs_torch.sh",
            "reference/README.md",
            "mvs/src/golden/mod.rs",
            "mvs/tests/it.rs",
            "docs/SPEC.md"
        ]
    );
    assert!(backticked_paths(
        "`tests/fixtures/golden/s*_*`, `mvs/src/cli/bench/{a,b}.rs`, `tests/<case>`, \
         `$O/s0`, `G=reference/x.py`, `tensor/…`, not in backticks: scripts/x.sh"
    )
    .is_empty());
    assert_eq!(
        link_targets("[a](docs/data.md#layouts), [b](https://x.org/y), [c](#here), [d](../x.md)"),
        ["docs/data.md", "../x.md"]
    );
    assert!(cites_outside(&format!("see ../{}/ref/x.py", "shared")));
    assert!(!cites_outside(
        "reference/lamvs_ref.py, shared bilinear corners"
    ));
}

#[test]
fn every_cited_path_exists_and_nothing_points_outside_the_repository() {
    let root = root();
    let mut all = Vec::new();
    files(&root, &mut all);
    let this_file = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/doc_citations.rs");
    let this_file = this_file.canonicalize().unwrap_or(this_file);

    let mut problems: BTreeMap<String, Vec<String>> = BTreeMap::new();
    let mut checked = 0;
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
        let markdown = path.extension().is_some_and(|e| e == "md");
        let rust = path.extension().is_some_and(|e| e == "rs");
        let here = path.parent().unwrap_or(&root).to_path_buf();
        let bases: Vec<PathBuf> = [
            Some(root.clone()),
            crate_dir(&root, path),
            Some(here.clone()),
        ]
        .into_iter()
        .flatten()
        .collect();
        let mut in_fence = false;
        for (line_no, line) in text.lines().enumerate() {
            let at = format!("{shown}:{}", line_no + 1);
            if cites_outside(line) {
                problems
                    .entry("points outside the repository".into())
                    .or_default()
                    .push(at.clone());
            }
            let mut paths = Vec::new();
            if markdown {
                if line.trim_start().starts_with("```") {
                    in_fence = !in_fence;
                    continue;
                }
                if in_fence {
                    paths.extend(line.split_whitespace().filter_map(as_tracked_path));
                } else {
                    paths.extend(backticked_paths(line));
                    for target in link_targets(line) {
                        checked += 1;
                        if !here.join(&target).exists() {
                            problems
                                .entry(format!("link {target}"))
                                .or_default()
                                .push(at.clone());
                        }
                    }
                }
            } else if rust {
                let trimmed = line.trim_start();
                if trimmed.starts_with("///") || trimmed.starts_with("//!") {
                    paths.extend(backticked_paths(line));
                }
            }
            for cited in paths {
                checked += 1;
                if !bases.iter().any(|base| base.join(&cited).exists()) {
                    problems.entry(cited).or_default().push(at.clone());
                }
            }
        }
    }
    assert!(
        checked > 200,
        "only {checked} paths found: is the scan looking in {root:?}?"
    );
    assert!(
        problems.is_empty(),
        "cited paths that are not in the repository:\n{}",
        problems
            .iter()
            .map(|(what, at)| format!("  {what}: {}", at.join(", ")))
            .collect::<Vec<_>>()
            .join("\n")
    );
}
