//! The machine's state around a benchmark: memory (VmRSS / VmHWM), load
//! averages, and the CPU share of this process and of others (`/proc`).

use std::time::{Duration, Instant};

pub(super) fn unix_time_s() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}

/// The 1, 5 and 15 minute load averages (empty if /proc is unreadable).
pub(super) fn loadavg() -> Vec<f64> {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| {
            s.split_whitespace()
                .take(3)
                .filter_map(|x| x.parse().ok())
                .collect()
        })
        .unwrap_or_default()
}

/// A `/proc/self/status` field in MiB (`VmRSS`, `VmHWM`), or -1.
pub(super) fn status_mib(field: &str) -> f64 {
    let text = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    text.lines()
        .find_map(|l| l.strip_prefix(field)?.strip_prefix(':'))
        .and_then(|rest| rest.split_whitespace().next()?.parse::<f64>().ok())
        .map_or(-1.0, |kib| kib / 1024.0)
}

/// Resets VmHWM to the current RSS (Linux ≥ 4.0); false if not possible.
pub(super) fn reset_peak_rss() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

/// Clock ticks per second of /proc/stat and /proc/self/stat (`USER_HZ`,
/// 100 on every Linux architecture this runs on).
const USER_HZ: f64 = 100.0;

/// (busy, steal, total) ticks over all CPUs.
fn proc_stat() -> (f64, f64, f64) {
    let text = std::fs::read_to_string("/proc/stat").unwrap_or_default();
    let v: Vec<f64> = text
        .lines()
        .next()
        .unwrap_or("")
        .split_whitespace()
        .skip(1)
        .filter_map(|x| x.parse().ok())
        .chain(std::iter::repeat(0.0))
        .take(8)
        .collect();
    let (user, nice, system, idle, iowait, irq, softirq, steal) =
        (v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7]);
    let busy = user + nice + system + irq + softirq;
    (busy, steal, busy + idle + iowait + steal)
}

/// This process's CPU time (user + system, all threads) in seconds.
pub fn process_cpu_s() -> f64 {
    let text = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // Fields after the parenthesised command name start at field 3 (state);
    // utime and stime are fields 14 and 15.
    let after = text.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<f64> = after
        .split_whitespace()
        .filter_map(|x| x.parse().ok())
        .collect();
    // `state` is not numeric, so utime is the 11th number after it.
    match (f.get(10), f.get(11)) {
        (Some(u), Some(s)) => (u + s) / USER_HZ,
        _ => 0.0,
    }
}

/// CPU use over an interval: own cores, other processes' share, steal.
pub(super) struct Contention {
    stat: (f64, f64, f64),
    cpu: f64,
    start: Instant,
}

pub(super) struct ContentionReport {
    pub own_cores: f64,
    pub others_frac: f64,
    pub steal_frac: f64,
}

impl Contention {
    pub fn start() -> Self {
        Contention {
            stat: proc_stat(),
            cpu: process_cpu_s(),
            start: Instant::now(),
        }
    }

    pub fn stop(&self) -> ContentionReport {
        let (s1, p1) = (proc_stat(), process_cpu_s());
        let wall = self.start.elapsed().as_secs_f64().max(1e-9);
        let ncpu = std::thread::available_parallelism().map_or(1, |n| n.get()) as f64;
        let busy = (s1.0 - self.stat.0) / USER_HZ;
        let own = p1 - self.cpu;
        ContentionReport {
            own_cores: own / wall,
            others_frac: ((busy - own).max(0.0) / (ncpu * wall)).min(1.0),
            steal_frac: (s1.1 - self.stat.1) / USER_HZ / (ncpu * wall),
        }
    }
}

/// Blocks until other processes use < 10 % of the machine for a 2 s window
/// or `max_wait_s` passed; returns (waited seconds, last busy share).
pub(super) fn wait_until_idle(max_wait_s: f64) -> (f64, f64) {
    let t0 = Instant::now();
    loop {
        let c = Contention::start();
        std::thread::sleep(Duration::from_secs(2));
        let frac = c.stop().others_frac;
        let waited = t0.elapsed().as_secs_f64();
        if frac < 0.10 || waited > max_wait_s {
            return (round(waited, 1), round(frac, 3));
        }
    }
}

pub(super) fn round(x: f64, digits: i32) -> f64 {
    let s = 10f64.powi(digits);
    (x * s).round() / s
}

pub(super) fn median(sorted: &[f64]) -> f64 {
    let n = sorted.len();
    if n == 0 {
        return f64::NAN;
    }
    if n % 2 == 1 {
        sorted[n / 2]
    } else {
        0.5 * (sorted[n / 2 - 1] + sorted[n / 2])
    }
}
