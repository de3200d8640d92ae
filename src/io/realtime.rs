//! Real-time scheduling for the control thread (`--realtime`): SCHED_FIFO
//! at a moderate priority for the calling thread, and all of the process's
//! memory locked (`mlockall`), so a busy machine (cameras, logging, a
//! build) neither delays a control tick behind ordinary processes nor
//! stalls it on a page fault.
//!
//! Either step may be refused (no `CAP_SYS_NICE` / `CAP_IPC_LOCK`, an
//! `RLIMIT_RTPRIO` of 0, a container): each result is returned, the caller
//! warns and flies on with normal scheduling. Nothing here panics.
//!
//! A SCHED_FIFO thread that never slept would starve the ordinary ones on
//! its core. The drivers sleep until their next timer or datagram, a tick
//! takes tens of microseconds, and Linux's real-time throttling
//! (`/proc/sys/kernel/sched_rt_runtime_us`, 95 % by default) is left as it
//! is, so the machine stays usable; the default priority
//! ([`DEFAULT_PRIORITY`]) is below the kernel's own threaded IRQ handlers (50).

use std::io;

/// The SCHED_FIFO priority used when none is given (1 lowest … 99 highest).
pub const DEFAULT_PRIORITY: i32 = 20;

/// What [`enable`] obtained.
#[derive(Debug)]
pub struct Realtime {
    /// SCHED_FIFO at this priority for the calling thread, or why not.
    pub fifo: Result<i32, io::Error>,
    /// Memory locked (current and future pages), or why not.
    pub locked: Result<(), io::Error>,
}

impl Realtime {
    /// One line per step that the system refused, for a warning.
    pub fn warnings(&self) -> Vec<String> {
        let mut w = Vec::new();
        if let Err(e) = &self.fifo {
            w.push(format!(
                "real time: SCHED_FIFO refused ({e}); the control thread keeps normal scheduling"
            ));
        }
        if let Err(e) = &self.locked {
            w.push(format!(
                "real time: mlockall refused ({e}); memory is not locked"
            ));
        }
        w
    }

    /// A one-line summary of what was obtained.
    pub fn describe(&self) -> String {
        format!(
            "real time: {}, {}",
            match &self.fifo {
                Ok(p) => format!("SCHED_FIFO priority {p}"),
                Err(_) => "normal scheduling".to_string(),
            },
            if self.locked.is_ok() {
                "memory locked"
            } else {
                "memory not locked"
            }
        )
    }
}

/// Puts the calling thread under SCHED_FIFO at `priority` and locks the
/// process's memory. Threads the caller starts afterwards inherit the
/// scheduling policy.
pub fn enable(priority: i32) -> Realtime {
    Realtime {
        fifo: set_fifo(priority),
        locked: lock_memory(),
    }
}

/// SCHED_FIFO at `priority` for the calling thread only.
pub fn set_fifo(priority: i32) -> Result<i32, io::Error> {
    if !(1..=99).contains(&priority) {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!("priority {priority} is outside 1..=99"),
        ));
    }
    #[cfg(target_os = "linux")]
    {
        let param = libc::sched_param {
            sched_priority: priority,
        };
        // SAFETY: pthread_self() is the calling thread, `param` outlives the call.
        let rc =
            unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
        if rc == 0 {
            Ok(priority)
        } else {
            Err(io::Error::from_raw_os_error(rc))
        }
    }
    #[cfg(not(target_os = "linux"))]
    {
        Err(io::Error::new(
            io::ErrorKind::Unsupported,
            "SCHED_FIFO is only used on Linux",
        ))
    }
}

/// Locks every current and future page of the process in memory.
pub fn lock_memory() -> Result<(), io::Error> {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: mlockall takes flags only.
        let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
        if rc == 0 {
            Ok(())
        } else {
            Err(io::Error::last_os_error())
        }
    }
    #[cfg(not(target_os = "linux"))]
    {
        Err(io::Error::new(
            io::ErrorKind::Unsupported,
            "mlockall is only used on Linux",
        ))
    }
}

/// The calling thread's scheduling policy and priority (for tests and reports).
#[cfg(target_os = "linux")]
pub fn current() -> Result<(i32, i32), io::Error> {
    let mut policy = 0;
    let mut param = libc::sched_param { sched_priority: 0 };
    // SAFETY: both out-pointers are valid for the call.
    let rc = unsafe { libc::pthread_getschedparam(libc::pthread_self(), &mut policy, &mut param) };
    if rc == 0 {
        Ok((policy, param.sched_priority))
    } else {
        Err(io::Error::from_raw_os_error(rc))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_out_of_range_priority_is_refused_without_touching_the_thread() {
        for p in [0, 100, -5] {
            let e = set_fifo(p).unwrap_err();
            assert_eq!(e.kind(), io::ErrorKind::InvalidInput);
        }
        #[cfg(target_os = "linux")]
        assert_eq!(current().unwrap().0, libc::SCHED_OTHER);
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn fifo_is_granted_or_refused_with_a_warning() {
        // On a thread of its own, so the test harness's threads keep their
        // scheduling whatever happens.
        std::thread::spawn(|| {
            let r = set_fifo(DEFAULT_PRIORITY);
            match r {
                Ok(p) => {
                    assert_eq!(p, DEFAULT_PRIORITY);
                    assert_eq!(current().unwrap(), (libc::SCHED_FIFO, DEFAULT_PRIORITY));
                }
                Err(e) => {
                    let rt = Realtime {
                        fifo: Err(e),
                        locked: Ok(()),
                    };
                    assert_eq!(rt.warnings().len(), 1);
                    assert!(rt.describe().contains("normal scheduling"));
                    assert_eq!(current().unwrap().0, libc::SCHED_OTHER);
                }
            }
        })
        .join()
        .unwrap();
    }
}
