//! Integration tests live in `tests/tests/`. The library holds what the
//! test binaries of every crate share (a dev-dependency of each; it depends
//! on nothing, so no cycle).

#![forbid(unsafe_code)]

use std::process::Command;

/// The environment variable that marks the child process of [`alone`].
const ALONE: &str = "LAMVS_TEST_ALONE";

/// Runs test `name` (its full path in the current test binary, e.g.
/// `memory::no_grad_chain_keeps_two_buffers_alive`) alone in a child
/// process of this binary, for tests that read process-wide state — a
/// counting global allocator, the tensor pool's counters — which the
/// binary's other tests, running in parallel threads, would disturb.
///
/// Returns `true` in the child: the caller then runs its body. In the
/// parent it waits for the child, fails with the child's output unless that
/// one test ran and passed, and returns `false` (the caller returns).
pub fn alone(name: &str) -> bool {
    if std::env::var_os(ALONE).is_some() {
        return true;
    }
    let exe = std::env::current_exe().expect("the test binary's path");
    let run = Command::new(&exe)
        .args([name, "--exact", "--test-threads", "1", "--nocapture"])
        .env(ALONE, "1")
        .output()
        .expect("the test binary runs");
    let stdout = String::from_utf8_lossy(&run.stdout);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        run.status.success() && stdout.contains("1 passed"),
        "{name}, run alone in {}:\n{stdout}\n{stderr}",
        exe.display()
    );
    false
}
