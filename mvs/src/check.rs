//! Checked helpers for configuration fields and input counts, the upper
//! bounds every count read from a file or a flag is held to before anything
//! is allocated, and the check that no command writes over its own input
//! ([`outputs_apart`]).
//!
//! Each helper returns [`MvsError::InvalidArgument`] naming the field, the
//! allowed range and the value found (`num_depth: need 2..=4096, got 0`), so
//! the loaders' and the generator's `validate` functions read as one line per
//! field and say the same thing the same way.

use crate::error::{MvsError, Result};
use std::fmt::Display;
use std::path::{Component, Path, PathBuf};

/// Views of one scene, sample or pair-file block (DTU has 49, the largest
/// BlendedMVS scene a few hundred; a count above this is a corrupt header).
pub const MAX_VIEWS: usize = 4096;
/// Largest image side in pixels anywhere (flags, headers, manifests).
pub const MAX_SIDE: usize = 16384;
/// Largest number of depth hypotheses of a list `L` (the reference uses 192).
pub const MAX_DEPTH_HYPOTHESES: usize = 4096;
/// Largest `N_t` a network is built for (its `conv0` takes `N_t − 1` channels).
pub const MAX_TRAIN_VIEWS: usize = 64;

/// `value ≥ min`.
pub fn at_least(field: &'static str, value: usize, min: usize) -> Result<()> {
    if value < min {
        return Err(MvsError::invalid(
            field,
            format!("need >= {min}, got {value}"),
        ));
    }
    Ok(())
}

/// `lo ≤ value ≤ hi` for a count.
pub fn count_in(field: &'static str, value: usize, lo: usize, hi: usize) -> Result<()> {
    if !(lo..=hi).contains(&value) {
        return Err(MvsError::invalid(
            field,
            format!("need {lo}..={hi}, got {value}"),
        ));
    }
    Ok(())
}

/// A finite number `> 0`.
pub fn positive(field: &'static str, value: f64) -> Result<()> {
    if !(value > 0.0 && value.is_finite()) {
        return Err(MvsError::invalid(
            field,
            format!("need a positive finite number, got {value}"),
        ));
    }
    Ok(())
}

/// A finite number in `lo..=hi` (NaN is refused).
pub fn number_in<T: Into<f64> + Copy + Display>(
    field: &'static str,
    value: T,
    lo: f64,
    hi: f64,
) -> Result<()> {
    let v: f64 = value.into();
    if !(lo..=hi).contains(&v) {
        return Err(MvsError::invalid(
            field,
            format!("need a number in {lo}..={hi}, got {value}"),
        ));
    }
    Ok(())
}

/// A list that must hold at least one entry (`what` names an entry).
pub fn non_empty(field: &'static str, len: usize, what: &str) -> Result<()> {
    if len == 0 {
        return Err(MvsError::invalid(field, format!("no {what} given")));
    }
    Ok(())
}

/// The product of `factors` (element counts, byte sizes) without wrapping:
/// an overflow is an error naming `field` instead of a wrapped small number.
pub fn product(field: &'static str, factors: &[usize]) -> Result<usize> {
    factors
        .iter()
        .try_fold(1usize, |acc, &f| acc.checked_mul(f))
        .ok_or_else(|| {
            MvsError::invalid(
                field,
                format!("the size {factors:?} overflows the address space"),
            )
        })
}

/// A float list (depth hypotheses) that is finite and strictly increasing:
/// `v_0 < v_1 < … < v_{L−1}`, all finite. `what` names the list and its
/// source in the error (`cams/00000003_cam.txt depth hypotheses`).
pub fn increasing_finite(field: &'static str, values: &[f32], what: &str) -> Result<()> {
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(MvsError::invalid(
            field,
            format!(
                "{what}: value {i} of {} is {} (need every value finite)",
                values.len(),
                values[i]
            ),
        ));
    }
    if let Some(i) = values.windows(2).position(|w| w[1] <= w[0]) {
        return Err(MvsError::invalid(
            field,
            format!(
                "{what}: values {i} and {} are {} and {} (need a strictly increasing list; \
                 the step is too small for f32 at this depth)",
                i + 1,
                values[i],
                values[i + 1]
            ),
        ));
    }
    Ok(())
}

/// Environment variable that lowers the memory a run may plan for, in MiB
/// (one of the limits [`memory_limit`] takes the smallest of).
/// Most cells per axis a grid of points may have (a voxel size, a thinning
/// radius): `2^40` keeps every cell index exact in f64 and far from the
/// saturation of the `i64` keys, where distinct cells would merge (a voxel
/// of 1e-300 made every positive point one voxel).
pub const MAX_GRID_CELLS_PER_AXIS: f64 = (1u64 << 40) as f64;

/// Largest compute thread count a flag or `RAYON_NUM_THREADS` may ask for.
pub const MAX_THREADS: usize = 256;

/// Checks a thread count (`--threads`, `RAYON_NUM_THREADS`): `1 ..=
/// MAX_THREADS`. Why a fixed bound and not the machine's cores: a run's
/// settings stay valid on another machine (resume), and 256 threads are
/// already far more than any machine this runs on uses well.
pub fn threads(field: &'static str, value: usize) -> Result<()> {
    if !(1..=MAX_THREADS).contains(&value) {
        return Err(MvsError::invalid(
            field,
            format!(
                "need 1..={MAX_THREADS} compute threads, got {value} (this machine has {})",
                std::thread::available_parallelism().map_or(1, |n| n.get())
            ),
        ));
    }
    Ok(())
}

/// Checks `RAYON_NUM_THREADS` if set (rayon would start that many threads
/// at the first parallel loop; a huge value exhausted the process).
pub fn rayon_threads_env() -> Result<()> {
    let Ok(text) = std::env::var("RAYON_NUM_THREADS") else {
        return Ok(());
    };
    match text.trim().parse::<usize>() {
        // 0 is rayon's "one per core".
        Ok(0) => Ok(()),
        Ok(n) => threads("RAYON_NUM_THREADS", n),
        Err(_) => Err(MvsError::invalid(
            "RAYON_NUM_THREADS",
            format!("expected a thread count 0..={MAX_THREADS} (0 = one per core), got `{text}`"),
        )),
    }
}

/// Checks the cell size `size` of a grid over `points`: positive, finite,
/// and at most [`MAX_GRID_CELLS_PER_AXIS`] cells from the origin to the
/// farthest coordinate. Errors name `field`, the smallest size accepted and
/// the cloud's reach.
pub fn grid_cell(field: &'static str, size: f64, points: &[[f32; 3]]) -> Result<()> {
    positive(field, size)?;
    let reach = points
        .iter()
        .flatten()
        .map(|v| (*v as f64).abs())
        .filter(|v| v.is_finite())
        .fold(0.0f64, f64::max);
    let min = reach / MAX_GRID_CELLS_PER_AXIS;
    if size < min {
        return Err(MvsError::invalid(
            field,
            format!(
                "a cell of {size} on a cloud reaching {reach} from the origin would need more \
                 than 2^40 cells per axis; expected at least {min:e}"
            ),
        ));
    }
    Ok(())
}

pub const MEMORY_LIMIT_ENV: &str = "LAMVS_MEMORY_LIMIT_MIB";

/// A rough estimate of the peak bytes of one network pass over `batch`
/// samples of `views` images at `height × width` (`train`: with the tape and
/// gradients). Per stage `s` (`h_s × w_s`, `D_s` hypotheses, `C_s` feature
/// channels) with `V_s = D_s h_s w_s` it counts f32 values
///
/// `N C_s h_s w_s` (features) `+ V_s (N_t − 1)` (the view-preserved volume)
/// `+ k V_s` (the 3-D U-Net's activations and the probability volume),
///
/// plus the `N × 3 × H × W` images, with `k` fitted to peak RSS measured
/// by `lamvs bench` when the factor was set (5 views, D = 48/32/8): `k = 24` in
/// eval mode (512×640: 771 MiB estimated, 700 MiB measured; 864×1152:
/// 2343 MiB against 1955 MiB) and `k = 200` in train mode, where every
/// activation and its gradient stay alive for backward (128×160: 309 MiB
/// against 387 MiB; 512×640: 4951 MiB against 5770 MiB). It is meant to
/// catch sizes that cannot fit (8192 × 8192 needs tens of GB), not to
/// predict the peak to a few percent. `None` on overflow.
pub fn network_bytes(
    config: &crate::model::LamvsConfig,
    batch: usize,
    views: usize,
    height: usize,
    width: usize,
    train: bool,
) -> Option<u64> {
    use crate::model::{FEATURE_CHANNELS, STAGE_SCALE};
    let k: u64 = if train { 200 } else { 24 };
    let (n, nt) = (views as u64, config.train_views as u64);
    let mut values = n
        .checked_mul(3)?
        .checked_mul(height as u64)?
        .checked_mul(width as u64)?;
    for s in 0..3 {
        let hw = (height / STAGE_SCALE[s]) as u64 * (width / STAGE_SCALE[s]) as u64;
        let volume = (config.ndepths[s] as u64).checked_mul(hw)?;
        let features = n.checked_mul(FEATURE_CHANNELS[s] as u64)?.checked_mul(hw)?;
        let stage = volume
            .checked_mul(nt.saturating_sub(1) + k)?
            .checked_add(features)?;
        values = values.checked_add(stage)?;
    }
    values.checked_mul(4)?.checked_mul(batch as u64)
}

/// The memory a run may plan for and the limit that sets it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct MemoryLimit {
    pub bytes: u64,
    /// What imposes it, as the error names it (`RLIMIT_AS (ulimit -v)`).
    pub source: String,
}

/// The smallest of the limits that bind this process: `LAMVS_MEMORY_LIMIT_MIB`,
/// the machine's `MemTotal` (`/proc/meminfo`), the soft `RLIMIT_AS` and
/// `RLIMIT_DATA` (`/proc/self/limits`, so no libc call) and the memory limit of
/// the process's cgroup and its ancestors (v2 `memory.max`, v1
/// `memory.limit_in_bytes`). `None` where none is known (not Linux, nothing
/// set). A process killed by the kernel or aborted by the allocator loses its
/// work; a refusal before the first allocation loses nothing.
pub fn memory_limit() -> Option<MemoryLimit> {
    let read = |path: &str| std::fs::read_to_string(path).ok();
    let mut limits = Vec::new();
    if let Some(mib) = std::env::var(MEMORY_LIMIT_ENV)
        .ok()
        .and_then(|v| v.trim().parse::<u64>().ok())
    {
        limits.push((mib.saturating_mul(1 << 20), MEMORY_LIMIT_ENV.to_string()));
    }
    if let Some(kib) = read("/proc/meminfo").and_then(|info| meminfo_total_kib(&info)) {
        limits.push((
            kib.saturating_mul(1024),
            "the machine's MemTotal".to_string(),
        ));
    }
    if let Some(text) = read("/proc/self/limits") {
        for (name, source) in [
            ("Max address space", "RLIMIT_AS (ulimit -v)"),
            ("Max data size", "RLIMIT_DATA (ulimit -d)"),
        ] {
            if let Some(bytes) = rlimit_soft(&text, name) {
                limits.push((bytes, source.to_string()));
            }
        }
    }
    if let Some(cgroups) = read("/proc/self/cgroup") {
        for (file, relative) in cgroup_memory_files(&cgroups) {
            if let Some(bytes) = read(&file).and_then(|t| cgroup_limit(&t)) {
                limits.push((bytes, format!("the cgroup limit {relative}")));
            }
        }
    }
    limits
        .into_iter()
        .min_by_key(|(bytes, _)| *bytes)
        .map(|(bytes, source)| MemoryLimit { bytes, source })
}

fn meminfo_total_kib(info: &str) -> Option<u64> {
    let line = info.lines().find(|l| l.starts_with("MemTotal:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// The soft limit of the `/proc/self/limits` row `name` in bytes; `None` for
/// `unlimited` or an unreadable row.
fn rlimit_soft(limits: &str, name: &str) -> Option<u64> {
    let row = limits.lines().find(|l| l.starts_with(name))?;
    row[name.len()..].split_whitespace().next()?.parse().ok()
}

/// A cgroup memory file's limit; `None` for `max` or the v1 "no limit"
/// value (page-rounded `i64::MAX`, anything at or above 2^62).
fn cgroup_limit(text: &str) -> Option<u64> {
    let bytes: u64 = text.trim().parse().ok()?;
    (bytes < 1 << 62).then_some(bytes)
}

/// The memory-limit files of the process's cgroup and of each ancestor, with
/// the cgroup's path for the message. The path `/proc/self/cgroup` names may
/// lie outside a container's mount (whose root is then the cgroup itself), so
/// the mount root's own file is tried too.
fn cgroup_memory_files(cgroups: &str) -> Vec<(String, String)> {
    let mut files = Vec::new();
    for line in cgroups.lines() {
        let mut fields = line.splitn(3, ':');
        let (Some(id), Some(controllers), Some(path)) =
            (fields.next(), fields.next(), fields.next())
        else {
            continue;
        };
        let (root, file) = if id == "0" && controllers.is_empty() {
            ("/sys/fs/cgroup", "memory.max")
        } else if controllers.split(',').any(|c| c == "memory") {
            ("/sys/fs/cgroup/memory", "memory.limit_in_bytes")
        } else {
            continue;
        };
        let mut dir = std::path::Path::new(path);
        loop {
            let relative = dir.to_string_lossy().trim_start_matches('/').to_string();
            let full = if relative.is_empty() {
                format!("{root}/{file}")
            } else {
                format!("{root}/{relative}/{file}")
            };
            files.push((full, format!("{}/{file}", dir.display())));
            match dir.parent() {
                Some(parent) => dir = parent,
                None => break,
            }
        }
    }
    files.sort();
    files.dedup_by(|a, b| a.0 == b.0);
    files
}

/// Refuses a run whose estimate ([`network_bytes`]) exceeds the memory
/// limit ([`memory_limit`]), before anything is allocated. `field` names the
/// argument that drives the need (`--size`), `what` the run
/// (`bench infer at 8192x8192, 5 views`); the error names the limit too.
pub fn fits_in_memory(field: &'static str, what: &str, estimate: Option<u64>) -> Result<()> {
    let Some(limit) = memory_limit() else {
        return Ok(());
    };
    let mib = |b: u64| b / (1 << 20);
    match estimate {
        Some(bytes) if bytes <= limit.bytes => Ok(()),
        Some(bytes) => Err(MvsError::invalid(
            field,
            format!(
                "{what} needs about {} MiB, more than the {} MiB this process may use \
                 (set by {}; {MEMORY_LIMIT_ENV} can only lower it)",
                mib(bytes),
                mib(limit.bytes),
                limit.source
            ),
        )),
        None => Err(MvsError::invalid(
            field,
            format!("{what}: the memory estimate overflows 64 bits"),
        )),
    }
}

/// A file or folder a command reads or writes, and the flag or argument
/// that named it (`--json`, `PLY`, `--scene`). A folder stands for
/// everything under it.
#[derive(Debug, Clone, PartialEq)]
pub struct Place {
    pub flag: &'static str,
    pub path: PathBuf,
}

impl Place {
    pub fn new(flag: &'static str, path: impl Into<PathBuf>) -> Place {
        Place {
            flag,
            path: path.into(),
        }
    }
}

/// The places `base/name` for each of `names`, all named by `flag`.
pub fn places_in(flag: &'static str, base: &Path, names: &[&str]) -> Vec<Place> {
    names
        .iter()
        .map(|n| Place::new(flag, base.join(n)))
        .collect()
}

/// What every command reads of a scene in the MVSNet test layout.
pub const SCENE_READS: &[&str] = &["pair.txt", "cams", "images"];

/// `path` made absolute with symbolic links and `..` resolved, also when it
/// does not exist yet (an output): the nearest existing ancestor is
/// canonicalised and the rest appended (lexically, which is exact there, as
/// nothing below a missing folder can be a link).
pub fn resolve_path(path: &Path) -> PathBuf {
    let abs = match std::env::current_dir() {
        Ok(cwd) if path.is_relative() => cwd.join(path),
        _ => path.to_path_buf(),
    };
    let parts: Vec<Component> = abs.components().collect();
    for k in (1..=parts.len()).rev() {
        let head: PathBuf = parts[..k].iter().collect();
        if let Ok(mut resolved) = std::fs::canonicalize(&head) {
            for part in &parts[k..] {
                match part {
                    Component::ParentDir => {
                        resolved.pop();
                    }
                    Component::Normal(name) => resolved.push(name),
                    _ => {}
                }
            }
            return resolved;
        }
    }
    abs
}

/// Refuses, before anything is written, a command whose output could
/// overwrite one of its inputs: an output that is an input, lies inside an
/// input folder, or is a folder holding an input (paths compared after
/// [`resolve_path`], so `a/../b`, `./b` and links are seen through).
///
/// Callers name what they really touch, as precisely as they know it before
/// reading: `lamvs infer --out DIR` writes `DIR/<scene>/cams` and the other
/// result folders, not all of `DIR`, and reads `SCENE/cams`, `SCENE/images`
/// and `SCENE/pair.txt`; so `--out` set to the scene's parent (where
/// `DIR/<scene>/cams` *is* `SCENE/cams`) is refused while `lamvs fuse DIR`,
/// which reads `DIR/<scene>/depth_est` and writes `DIR/<scene>/mask`, is
/// not. The error names the output's flag and both paths.
pub fn outputs_apart(inputs: &[Place], outputs: &[Place]) -> Result<()> {
    let inputs: Vec<(&Place, PathBuf)> =
        inputs.iter().map(|p| (p, resolve_path(&p.path))).collect();
    for out in outputs {
        let written = resolve_path(&out.path);
        for (input, read) in &inputs {
            let relation = if written == *read {
                "is"
            } else if written.starts_with(read) {
                "lies inside"
            } else if read.starts_with(&written) {
                "holds"
            } else {
                continue;
            };
            return Err(MvsError::invalid(
                out.flag,
                format!(
                    "the output {} {relation} the input {} ({}){}: the command would write over \
                     its own input; choose an output apart from the inputs",
                    out.path.display(),
                    input.path.display(),
                    input.flag,
                    if *read == input.path && written == out.path {
                        String::new()
                    } else if written == *read {
                        format!(" [both resolve to {}]", read.display())
                    } else {
                        format!(" [resolved: {} and {}]", written.display(), read.display())
                    }
                ),
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn memory_limits_are_read_from_proc_and_cgroup_files() {
        let limits = "Limit                     Soft Limit           Hard Limit           Units\n\
                      Max data size             unlimited            unlimited            bytes\n\
                      Max address space         2147483648           unlimited            bytes\n";
        assert_eq!(rlimit_soft(limits, "Max address space"), Some(2 << 30));
        assert_eq!(rlimit_soft(limits, "Max data size"), None);
        assert_eq!(cgroup_limit("max\n"), None);
        assert_eq!(cgroup_limit("9223372036854771712\n"), None);
        assert_eq!(cgroup_limit("1073741824\n"), Some(1 << 30));
        assert_eq!(
            meminfo_total_kib("MemTotal:       24576000 kB\nMemFree: 1 kB"),
            Some(24576000)
        );
        let files = cgroup_memory_files("4:memory:/a/b\n1:cpu:/\n0::/user.slice/x\n");
        let names: Vec<&str> = files.iter().map(|(f, _)| f.as_str()).collect();
        assert_eq!(
            names,
            [
                "/sys/fs/cgroup/memory.max",
                "/sys/fs/cgroup/memory/a/b/memory.limit_in_bytes",
                "/sys/fs/cgroup/memory/a/memory.limit_in_bytes",
                "/sys/fs/cgroup/memory/memory.limit_in_bytes",
                "/sys/fs/cgroup/user.slice/memory.max",
                "/sys/fs/cgroup/user.slice/x/memory.max",
            ]
        );
    }

    #[test]
    fn helpers_name_the_field_range_and_value() {
        let e = count_in("num_depth", 0, 2, 4096).unwrap_err().to_string();
        assert_eq!(e, "num_depth: need 2..=4096, got 0");
        assert!(positive("distance", f64::NAN).is_err());
        assert!(positive("distance", 1e-300).is_ok());
        assert!(number_in("tie_gap", f32::NAN, 0.0, 1.0).is_err());
        assert!(number_in("tie_gap", 0.5f32, 0.0, 1.0).is_ok());
        assert!(product("size", &[usize::MAX, 2]).is_err());
        assert_eq!(product("size", &[3, 4, 5]).unwrap(), 60);
        assert!(increasing_finite("d", &[1.0, 2.0, 2.0], "x").is_err());
        assert!(increasing_finite("d", &[1.0, f32::INFINITY], "x").is_err());
        assert!(increasing_finite("d", &[1.0, 2.0, 3.0], "x").is_ok());
        assert!(at_least("views", 1, 2).is_err());
        assert!(non_empty("scans", 0, "scans").is_err());
        let config = crate::model::LamvsConfig::default();
        let small = network_bytes(&config, 1, 5, 128, 160, false).unwrap();
        assert!(small < 200 << 20, "{small}");
        let huge = network_bytes(&config, 1, 5, 8192, 8192, false).unwrap();
        assert!(huge > 32 << 30, "{huge}");
        assert!(network_bytes(&config, usize::MAX, usize::MAX, 16384, 16384, true).is_none());
    }

    #[test]
    fn outputs_apart_refuses_same_inside_and_holding() {
        let dir = std::env::temp_dir().join(format!("lamvs-check-apart-{}", std::process::id()));
        let scene = dir.join("scan1");
        std::fs::create_dir_all(scene.join("cams")).unwrap();
        let inputs = [
            Place::new("SCENE", scene.join("cams")),
            Place::new("PLY", dir.join("a.ply")),
        ];
        let refused = |out: PathBuf| outputs_apart(&inputs, &[Place::new("--out", out)]);
        // The same path (also through `..` and a missing folder), inside, holding.
        let e = refused(dir.join("x/../a.ply")).unwrap_err().to_string();
        assert!(
            e.starts_with("--out: the output ") && e.contains(" is the input "),
            "{e}"
        );
        assert!(
            e.contains("a.ply (PLY)") && e.contains("both resolve to"),
            "{e}"
        );
        assert!(refused(scene.join("cams/new.json")).is_err());
        let e = refused(scene.clone()).unwrap_err().to_string();
        assert!(e.contains(" holds the input "), "{e}");
        // Beside an input, or a sibling with a common name prefix, is fine.
        assert!(refused(scene.join("mask")).is_ok());
        assert!(refused(dir.join("a.ply.eval.json")).is_ok());
        assert!(refused(dir.join("scan1/cams2")).is_ok());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
