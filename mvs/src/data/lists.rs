//! Split lists: one scan or scene name per line (SPEC §10.6).

use crate::error::{MvsError, Result};
use crate::io::read_text;
use std::path::Path;

/// Reads a list file: one name per line; surrounding whitespace is trimmed,
/// blank lines are skipped, a line with inner whitespace is an error.
pub fn read_list(path: &Path) -> Result<Vec<String>> {
    let text = read_text(path)?;
    let mut names = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let name = line.trim();
        if name.is_empty() {
            continue;
        }
        if name.split_whitespace().count() != 1 {
            return Err(MvsError::parse(
                path,
                format!("line {}", i + 1),
                format!(
                    "expected one name per line, got `{}`",
                    crate::io::cam::shorten(name)
                ),
            ));
        }
        names.push(name.to_string());
    }
    Ok(names)
}

/// Writes a list file atomically, one name per line.
pub fn write_list(path: &Path, names: &[String]) -> Result<()> {
    let mut text = names.join("\n");
    text.push('\n');
    crate::io::write_atomic(path, text.as_bytes())
}

/// `scan{n}` for each number.
fn scans(numbers: &[u32]) -> Vec<String> {
    numbers.iter().map(|n| format!("scan{n}")).collect()
}

/// DTU test scans (22).
pub fn dtu_test() -> Vec<String> {
    scans(&[
        1, 4, 9, 10, 11, 12, 13, 15, 23, 24, 29, 32, 33, 34, 48, 49, 62, 75, 77, 110, 114, 118,
    ])
}

/// DTU validation scans (18).
pub fn dtu_val() -> Vec<String> {
    scans(&[
        3, 5, 17, 21, 28, 35, 37, 38, 40, 43, 56, 59, 66, 67, 82, 86, 106, 117,
    ])
}

/// DTU training scans (79).
pub fn dtu_train() -> Vec<String> {
    scans(&[
        2, 6, 7, 8, 14, 16, 18, 19, 20, 22, 30, 31, 36, 39, 41, 42, 44, 45, 46, 47, 50, 51, 52, 53,
        55, 57, 58, 60, 61, 63, 64, 65, 68, 69, 70, 71, 72, 74, 76, 83, 84, 85, 87, 88, 89, 90, 91,
        92, 93, 94, 95, 96, 97, 98, 99, 100, 101, 102, 103, 104, 105, 107, 108, 109, 111, 112, 113,
        115, 116, 119, 120, 121, 122, 123, 124, 125, 126, 127, 128,
    ])
}

/// BlendedMVS validation scenes (7).
pub fn blended_val() -> Vec<String> {
    [
        "5b7a3890fc8fcf6781e2593a",
        "5c189f2326173c3a09ed7ef3",
        "5b950c71608de421b1e7318f",
        "5a6400933d809f1d8200af15",
        "59d2657f82ca7774b1ec081d",
        "5ba19a8a360c7c30c1c169df",
        "59817e4a1bd4b175e7038d19",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

#[cfg(test)]
mod tests {
    #[test]
    fn split_sizes_match_spec() {
        assert_eq!(super::dtu_test().len(), 22);
        assert_eq!(super::dtu_val().len(), 18);
        assert_eq!(super::dtu_train().len(), 79);
        assert_eq!(super::blended_val().len(), 7);
    }
}
