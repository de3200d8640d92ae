//! This process's CPU time and resident memory, read from Linux `/proc`
//! (`/proc/self/stat` utime + stime of all threads, `/proc/self/status`
//! VmRSS and VmHWM). `None` on systems without them.

use std::time::Instant;

/// Clock ticks per second of `/proc/self/stat` (USER_HZ, fixed at 100 in
/// the Linux user ABI on every architecture Rust targets).
const USER_HZ: f64 = 100.0;

/// A reading of the process's resource use.
#[derive(Clone, Copy, Debug)]
pub struct Usage {
    /// When it was taken.
    pub at: Instant,
    /// User + system CPU time of all threads \[s\] (10 ms resolution).
    pub cpu_s: f64,
    /// Resident set size \[KiB\].
    pub rss_kib: u64,
    /// Peak resident set size \[KiB\].
    pub peak_rss_kib: u64,
}

/// CPU share and memory between two readings.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct UsageSummary {
    /// Wall time between the readings \[s\].
    pub wall_s: f64,
    /// CPU time used [% of one core].
    pub cpu_percent: f64,
    /// Resident set size at the end \[KiB\].
    pub rss_kib: u64,
    /// Peak resident set size \[KiB\].
    pub peak_rss_kib: u64,
}

impl Usage {
    /// Reads the current values.
    pub fn now() -> Option<Usage> {
        let at = Instant::now();
        let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
        let status = std::fs::read_to_string("/proc/self/status").ok()?;
        Some(Usage {
            at,
            cpu_s: parse_cpu_ticks(&stat)? as f64 / USER_HZ,
            rss_kib: parse_kib(&status, "VmRSS:")?,
            peak_rss_kib: parse_kib(&status, "VmHWM:")?,
        })
    }

    /// The use since `earlier`.
    pub fn since(&self, earlier: &Usage) -> UsageSummary {
        let wall_s = self.at.saturating_duration_since(earlier.at).as_secs_f64();
        let cpu = (self.cpu_s - earlier.cpu_s).max(0.0);
        UsageSummary {
            wall_s,
            cpu_percent: if wall_s > 0.0 {
                100.0 * cpu / wall_s
            } else {
                0.0
            },
            rss_kib: self.rss_kib,
            peak_rss_kib: self.peak_rss_kib,
        }
    }
}

/// utime + stime \[ticks\] from a `/proc/PID/stat` line. The command name in
/// parentheses may hold spaces, so fields are counted after its closing one.
pub fn parse_cpu_ticks(stat: &str) -> Option<u64> {
    let after = &stat[stat.rfind(')')? + 1..];
    let f: Vec<&str> = after.split_whitespace().collect();
    // After the name: state is field 3, utime field 14, stime field 15.
    let utime: u64 = f.get(11)?.parse().ok()?;
    let stime: u64 = f.get(12)?.parse().ok()?;
    Some(utime + stime)
}

/// A `Key:   1234 kB` value of `/proc/PID/status` \[KiB\].
pub fn parse_kib(status: &str, key: &str) -> Option<u64> {
    status
        .lines()
        .find_map(|l| l.strip_prefix(key))?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stat_fields_after_a_name_with_spaces() {
        let stat = "1234 (a b) c) S 1 2 3 4 5 6 7 8 9 10 250 37 0 0 20 0";
        assert_eq!(parse_cpu_ticks(stat), Some(287));
        assert_eq!(parse_cpu_ticks("garbage"), None);
    }

    #[test]
    fn status_values() {
        let s = "Name:\tx\nVmHWM:\t    8000 kB\nVmRSS:\t    7000 kB\n";
        assert_eq!(parse_kib(s, "VmRSS:"), Some(7000));
        assert_eq!(parse_kib(s, "VmHWM:"), Some(8000));
        assert_eq!(parse_kib(s, "VmSwap:"), None);
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn this_process_has_readings() {
        let a = Usage::now().unwrap();
        let b = Usage::now().unwrap();
        let s = b.since(&a);
        assert!(s.rss_kib > 0 && s.peak_rss_kib >= s.rss_kib);
        assert!(s.cpu_percent >= 0.0);
    }
}
