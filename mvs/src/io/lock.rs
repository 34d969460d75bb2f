//! One run at a time per output folder: an advisory lock on
//! `OUT/.lamvs.lock` held for the whole run by every command that writes a
//! multi-file output (`infer`, `fuse`, `eval depth`, `train`, `reconstruct`,
//! `demo`, `synth`).
//!
//! Why `flock(2)` (std's `File::try_lock`) and not a "PID file exists" rule:
//! the kernel drops the lock when the holder's last descriptor closes, so a
//! killed run (even `kill -9`) never leaves a lock behind, and no stale-PID
//! guess is needed. The file itself stays (a harmless empty-ish file); it
//! holds the PID and command of its last holder only for the message.
//!
//! A second run fails at once (no waiting): a blocked job in a queue is
//! harder to see than an error naming the folder and the holder. The one
//! exception is a sharded `infer` (`--shard i/n`, n > 1): shards of a job
//! array are meant to run at once into one `--out` (disjoint view files,
//! identical manifests), so they take the lock *shared*; anything else
//! (another unsharded infer, `fuse`, ...) still fails while they run.

use crate::error::{MvsError, Result};
use std::fs::{File, OpenOptions, TryLockError};
use std::io::Write;
use std::path::{Path, PathBuf};

/// The lock file's name inside the output folder.
pub const LOCK_FILE: &str = ".lamvs.lock";

/// How a run holds its folder.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LockMode {
    /// The only run writing the folder.
    Exclusive,
    /// One of several cooperating runs (shards of one `infer` job array).
    Shared,
}

/// A held lock; released when dropped (or when the process dies).
#[derive(Debug)]
pub struct OutputLock {
    path: PathBuf,
    _file: File,
}

impl OutputLock {
    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// Locks output folder `dir` (created if missing) for `command` (e.g.
/// `"lamvs fuse"`), or fails at once naming the folder, the flag `flag`
/// that set it and the PID that holds it.
pub fn lock_output(
    flag: &'static str,
    dir: &Path,
    command: &str,
    mode: LockMode,
) -> Result<OutputLock> {
    std::fs::create_dir_all(dir).map_err(|e| MvsError::io(dir, "creating the output folder", e))?;
    let path = dir.join(LOCK_FILE);
    let mut file = OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .map_err(|e| MvsError::io(&path, "opening the lock file", e))?;
    let got = match mode {
        LockMode::Exclusive => file.try_lock(),
        LockMode::Shared => file.try_lock_shared(),
    };
    match got {
        Ok(()) => {}
        Err(TryLockError::WouldBlock) => {
            let holder = std::fs::read_to_string(&path).unwrap_or_default();
            let holder = holder.trim();
            let holder = if holder.is_empty() {
                "another process".to_string()
            } else {
                format!("PID {holder}")
            };
            return Err(MvsError::invalid(
                flag,
                format!(
                    "{} is in use by {holder} (lock {}); one run writes an output folder at a \
                     time: wait for it to finish or choose another folder",
                    dir.display(),
                    path.display()
                ),
            ));
        }
        Err(TryLockError::Error(e)) => {
            return Err(MvsError::io(&path, "locking the output folder", e));
        }
    }
    // Who holds it, for the message of a run that finds it taken. Shared
    // holders overwrite each other: any one of them is a true answer.
    let me = format!("{} ({command})\n", std::process::id());
    let _ = file.set_len(0).and_then(|()| file.write_all(me.as_bytes()));
    Ok(OutputLock { path, _file: file })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_fails_and_a_dropped_one_frees_the_folder() {
        let dir = std::env::temp_dir().join(format!("lamvs_lock_{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let first = lock_output("--out", &dir, "lamvs test", LockMode::Exclusive).unwrap();
        let err = lock_output("--out", &dir, "lamvs test", LockMode::Exclusive)
            .unwrap_err()
            .to_string();
        assert!(err.contains(&std::process::id().to_string()), "{err}");
        assert!(err.contains("in use"), "{err}");
        assert!(lock_output("--out", &dir, "lamvs test", LockMode::Shared).is_err());
        drop(first);
        let a = lock_output("--out", &dir, "lamvs test", LockMode::Shared).unwrap();
        let b = lock_output("--out", &dir, "lamvs test", LockMode::Shared).unwrap();
        assert!(lock_output("--out", &dir, "lamvs test", LockMode::Exclusive).is_err());
        drop((a, b));
        lock_output("--out", &dir, "lamvs test", LockMode::Exclusive).unwrap();
        let _ = std::fs::remove_dir_all(&dir);
    }
}
