//! `metafly bench`: throughput and latency measurements that print their
//! figures. Timings live here and in criterion benches, never in tests.

pub mod adapt;
pub mod guard;
pub mod link;
pub mod nn;
pub mod ppo;
pub mod sim;
pub mod soak;

use std::time::{Duration, Instant};

/// The calling thread's CPU time (`CLOCK_THREAD_CPUTIME_ID`).
#[cfg(all(target_os = "linux", target_pointer_width = "64"))]
fn thread_cpu_time() -> Option<Duration> {
    #[repr(C)]
    struct Timespec {
        tv_sec: i64,
        tv_nsec: i64,
    }
    extern "C" {
        fn clock_gettime(clock: i32, ts: *mut Timespec) -> i32;
    }
    const CLOCK_THREAD_CPUTIME_ID: i32 = 3;
    let mut ts = Timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: libc's clock_gettime writes one timespec (two 64-bit fields
    // on 64-bit Linux) through the pointer, which is valid for writes.
    let rc = unsafe { clock_gettime(CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    (rc == 0).then(|| Duration::new(ts.tv_sec as u64, ts.tv_nsec as u32))
}

#[cfg(not(all(target_os = "linux", target_pointer_width = "64")))]
fn thread_cpu_time() -> Option<Duration> {
    None
}

/// Thread CPU time where available, else time since the first call.
pub(crate) fn clock() -> Duration {
    static START: std::sync::OnceLock<Instant> = std::sync::OnceLock::new();
    thread_cpu_time().unwrap_or_else(|| START.get_or_init(Instant::now).elapsed())
}

/// Name of the clock [`clock`] reads.
pub(crate) fn clock_name() -> &'static str {
    if thread_cpu_time().is_some() {
        "thread CPU time"
    } else {
        "wall clock"
    }
}
