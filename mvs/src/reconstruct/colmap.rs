//! The COLMAP command-line program: finding it, learning which option names
//! the installed version takes, and running one subcommand with its output
//! captured to a log file.
//!
//! Option names moved between versions (COLMAP 3.x: `--SiftExtraction.use_gpu`,
//! `--SiftMatching.use_gpu`; later versions: `--FeatureExtraction.use_gpu`,
//! `--FeatureMatching.use_gpu`), so each subcommand's `-h` is read once and
//! every option is passed under the first of its known names that the
//! installed program lists. An option lamvs needs that has none of its names
//! there is an error naming the version; an optional one is left out.
//!
//! Every line COLMAP prints (stdout and stderr, in arrival order) is appended
//! to the log and handed to a callback, which turns COLMAP's own counters
//! (`Processed file [3/16]`, `Matching block [1/2, 2/2]`, `Registering image
//! #5 (7)`) into progress. A failed call is an error with the last lines of
//! its output and the log's path.

use crate::error::{MvsError, Result};
use std::collections::{BTreeSet, VecDeque};
use std::ffi::OsString;
use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Mutex;

/// How to install COLMAP, for the "not found" error.
pub const INSTALL_HINT: &str = "install it with scripts/install_colmap.sh (Debian/Ubuntu: \
     `apt-get install -y colmap`; macOS: `brew install colmap`; others: \
     https://colmap.github.io/install.html), or pass the program with --colmap PATH";

/// Lines of a failed call's output quoted in its error.
pub const TAIL_LINES: usize = 20;

/// `program` if it names an executable file, else the first executable
/// `program` in a folder of `PATH` (a bare name such as `colmap`).
pub fn find_program(program: &Path) -> Option<PathBuf> {
    if program.components().count() > 1 {
        return is_executable(program).then(|| program.to_path_buf());
    }
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .map(|dir| dir.join(program))
        .find(|p| is_executable(p))
}

fn is_executable(path: &Path) -> bool {
    let Ok(meta) = std::fs::metadata(path) else {
        return false;
    };
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        meta.is_file() && meta.permissions().mode() & 0o111 != 0
    }
    #[cfg(not(unix))]
    {
        meta.is_file()
    }
}

/// The COLMAP program to run: `explicit` (`--colmap PATH`) or `colmap` on
/// `PATH`; the error says how to install it.
pub fn locate(explicit: Option<&Path>) -> Result<PathBuf> {
    match explicit {
        Some(p) => find_program(p).ok_or_else(|| {
            MvsError::tool(
                "colmap",
                format!(
                    "{} is not an executable program; {INSTALL_HINT}",
                    p.display()
                ),
            )
        }),
        None => find_program(Path::new("colmap")).ok_or_else(|| {
            MvsError::tool(
                "colmap",
                format!("not found on PATH; lamvs reconstruct needs COLMAP for the cameras: {INSTALL_HINT}"),
            )
        }),
    }
}

/// An installed COLMAP and the options each subcommand lists.
#[derive(Debug, Clone)]
pub struct Colmap {
    pub program: PathBuf,
    /// The first line of `colmap -h`, e.g. `COLMAP 3.8`.
    pub version: String,
    options: Vec<(String, BTreeSet<String>)>,
}

/// Runs `program args…` to completion and returns stdout + stderr (for `-h`).
fn output_of(program: &Path, args: &[&str]) -> Result<String> {
    let out = Command::new(program)
        .args(args)
        .stdin(Stdio::null())
        .env("QT_QPA_PLATFORM", "offscreen")
        .output()
        .map_err(|e| {
            MvsError::tool(
                format!("colmap {}", args.join(" ")),
                format!("cannot run {}: {e}; {INSTALL_HINT}", program.display()),
            )
        })?;
    let mut text = String::from_utf8_lossy(&out.stdout).into_owned();
    text.push_str(&String::from_utf8_lossy(&out.stderr));
    Ok(text)
}

impl Colmap {
    /// Reads the version and the options of `subcommands` from the
    /// program's help (a few tenths of a second).
    pub fn probe(program: &Path, subcommands: &[&str]) -> Result<Colmap> {
        let help = output_of(program, &["-h"])?;
        let version = help
            .lines()
            .map(str::trim)
            .find(|l| l.to_ascii_uppercase().starts_with("COLMAP"))
            .map(|l| l.split(" -- ").next().unwrap_or(l).trim().to_string())
            .ok_or_else(|| {
                MvsError::tool(
                    "colmap -h",
                    format!(
                        "{} does not print a COLMAP version; is it COLMAP? Its output began: {}",
                        program.display(),
                        help.lines().take(3).collect::<Vec<_>>().join(" / ")
                    ),
                )
            })?;
        let mut options = Vec::new();
        for sub in subcommands {
            let text = output_of(program, &[sub, "-h"])?;
            let names: BTreeSet<String> = text
                .split_whitespace()
                .filter(|t| t.starts_with("--") && t.len() > 2)
                .map(|t| t.trim_end_matches([',', ']']).to_string())
                .collect();
            if names.is_empty() {
                return Err(MvsError::tool(
                    format!("colmap {sub} -h"),
                    format!(
                        "{version} lists no options for `{sub}`; lamvs needs feature_extractor, \
                         exhaustive_matcher, mapper and model_converter"
                    ),
                ));
            }
            options.push((sub.to_string(), names));
        }
        Ok(Colmap {
            program: program.to_path_buf(),
            version,
            options,
        })
    }

    /// The first of `names` that `sub -h` lists.
    pub fn option(&self, sub: &str, names: &[&str]) -> Option<String> {
        let listed = &self.options.iter().find(|(s, _)| s == sub)?.1;
        names
            .iter()
            .find(|n| listed.contains(**n))
            .map(|n| n.to_string())
    }

    /// [`Colmap::option`], or an error naming the version when none is listed.
    pub fn required_option(&self, sub: &str, names: &[&str]) -> Result<String> {
        self.option(sub, names).ok_or_else(|| {
            MvsError::tool(
                format!("colmap {sub}"),
                format!(
                    "{} lists none of {}; lamvs knows the option names of COLMAP 3.6 to 4.x",
                    self.version,
                    names.join(", ")
                ),
            )
        })
    }

    /// Runs `colmap sub args…`, appending its output to `log` (after a
    /// header line with the command) and calling `on_line` with every line.
    /// A non-zero exit is an error quoting the last [`TAIL_LINES`] lines.
    pub fn run(
        &self,
        sub: &str,
        args: &[OsString],
        log: &Path,
        on_line: &(dyn Fn(&str) + Sync),
    ) -> Result<()> {
        let tool = format!("colmap {sub}");
        let mut file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(log)
            .map_err(|e| MvsError::io(log, "opening the log", e))?;
        let command_line: Vec<String> = std::iter::once(self.program.display().to_string())
            .chain(std::iter::once(sub.to_string()))
            .chain(args.iter().map(|a| a.to_string_lossy().into_owned()))
            .collect();
        writeln!(file, "\n===== {}", command_line.join(" "))
            .map_err(|e| MvsError::io(log, "writing", e))?;
        let mut child = Command::new(&self.program)
            .arg(sub)
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .env("QT_QPA_PLATFORM", "offscreen")
            .spawn()
            .map_err(|e| {
                MvsError::tool(
                    &tool,
                    format!("cannot start {}: {e}", self.program.display()),
                )
            })?;
        let sink = Mutex::new((file, VecDeque::with_capacity(TAIL_LINES), None));
        let pump = |stream: Box<dyn Read + Send>| {
            let mut reader = BufReader::new(stream);
            let mut buf = Vec::new();
            loop {
                buf.clear();
                match reader.read_until(b'\n', &mut buf) {
                    Ok(0) => break,
                    Ok(_) => {}
                    Err(_) => break,
                }
                let text = String::from_utf8_lossy(&buf);
                // COLMAP redraws some counters with '\r'; each part is a line.
                for line in text.split(['\n', '\r']).filter(|l| !l.trim().is_empty()) {
                    on_line(line);
                    if let Ok(mut s) = sink.lock() {
                        let (file, tail, err) = &mut *s;
                        if let Err(e) = writeln!(file, "{line}") {
                            err.get_or_insert(e);
                        }
                        if tail.len() == TAIL_LINES {
                            tail.pop_front();
                        }
                        tail.push_back(line.to_string());
                    }
                }
            }
        };
        let stdout = child.stdout.take();
        let stderr = child.stderr.take();
        std::thread::scope(|scope| {
            if let Some(s) = stdout {
                scope.spawn(|| pump(Box::new(s)));
            }
            if let Some(s) = stderr {
                scope.spawn(|| pump(Box::new(s)));
            }
        });
        let status = child
            .wait()
            .map_err(|e| MvsError::tool(&tool, format!("waiting for it: {e}")))?;
        let (mut file, tail, write_error) = sink
            .into_inner()
            .map_err(|_| MvsError::tool(&tool, "an output reader panicked"))?;
        if let Some(e) = write_error {
            return Err(MvsError::io(log, "writing", e));
        }
        let _ = writeln!(file, "===== exit: {status}");
        if status.success() {
            return Ok(());
        }
        let quoted: Vec<String> = tail.iter().map(|l| format!("  | {l}")).collect();
        Err(MvsError::tool(
            tool,
            format!(
                "failed ({status}); the last lines of its output (all of it is in {}):\n{}",
                log.display(),
                quoted.join("\n")
            ),
        ))
    }
}

/// Progress counters in a line of COLMAP's output: `Processed file [i/n]`
/// → `(i, n)`; `Matching block [a/n, b/n]` → `((a−1)·n + b, n²)`;
/// `Registering image #id (k)` → `(k, 0)` (the total is the photo count).
pub fn progress_in_line(line: &str) -> Option<(u64, u64)> {
    let bracket = |rest: &str| -> Option<Vec<(u64, u64)>> {
        let inner = rest.split_once('[')?.1.split_once(']')?.0;
        inner
            .split(',')
            .map(|part| {
                let (a, b) = part.trim().split_once('/')?;
                Some((a.trim().parse().ok()?, b.trim().parse().ok()?))
            })
            .collect()
    };
    if let Some(rest) = line.split_once("Processed file").map(|x| x.1) {
        let v = bracket(rest)?;
        return v.first().copied();
    }
    if let Some(rest) = line.split_once("Matching block").map(|x| x.1) {
        let v = bracket(rest)?;
        return match v.as_slice() {
            [(a, n), (b, m)] if *a >= 1 => Some(((a - 1) * m + b, n * m)),
            [(a, n)] => Some((*a, *n)),
            _ => None,
        };
    }
    if let Some(rest) = line.split_once("Registering image #").map(|x| x.1) {
        let k = rest
            .split_once('(')?
            .1
            .split_once(')')?
            .0
            .trim()
            .parse()
            .ok()?;
        return Some((k, 0));
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counters_of_colmap_lines() {
        assert_eq!(progress_in_line("Processed file [3/16]"), Some((3, 16)));
        assert_eq!(
            progress_in_line("Matching block [1/2, 2/2] in 22.041s"),
            Some((2, 4))
        );
        assert_eq!(
            progress_in_line("Matching block [2/2, 1/2] in 1s"),
            Some((3, 4))
        );
        assert_eq!(progress_in_line("Registering image #11 (4)"), Some((4, 0)));
        assert_eq!(progress_in_line("  Features:        1604"), None);
        assert_eq!(progress_in_line("Processed file [x/16]"), None);
    }

    #[test]
    fn bare_names_are_searched_on_path_and_paths_are_checked() {
        assert!(find_program(Path::new("/nonexistent/colmap")).is_none());
        assert!(find_program(Path::new("sh")).is_some() || !Path::new("/bin/sh").exists());
        let e = locate(Some(Path::new("/nonexistent/colmap"))).unwrap_err();
        assert!(e.to_string().contains("scripts/install_colmap.sh"), "{e}");
    }
}
