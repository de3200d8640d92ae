//! `metafly demo --soak DURATION`: the demo's in-process SITL and companion
//! (real UDP sockets on 127.0.0.1, real MAVLink, real time at 60 Hz) flown
//! episode after episode for a long time, reporting per window and overall:
//!
//! * **setpoint jitter**: |interval between two consecutive setpoints of an
//!   episode − 1/60 s|, taken when the companion computes each setpoint (it
//!   is sent right after). The vehicle and the companion run on threads
//!   (and current-thread runtimes) of their own, so this is the companion
//!   side's view: the vehicle's 60 Hz clock plus the companion's wake-up.
//! * With `--hog N`, N busy-loop processes keep the cores busy for the
//!   soak's duration; with `--realtime` both threads run under SCHED_FIFO
//!   with memory locked ([`metafly::io::realtime`]).
//! * **missed control ticks**: real-time OFFBOARD physics steps of the
//!   vehicle that found no control received since the previous tick
//!   (`VehicleEvent::MissedControl`), plus OFFBOARD failsafes and the
//!   companion's link losses.
//! * **RSS** of the process (`/proc/self/status`) at the end of each window.
//!
//! Memory is constant by construction: latencies go into fixed-size
//! histograms, episodes into running sums; no .tlog, no plot.
//! Each window is a line on stdout and a row of `OUT/soak.csv`. The two
//! sides' wiring is `io::loopback::soak`; this file prints.

use std::path::PathBuf;
use std::process::{Child, Command, ExitCode, Stdio};
use std::str::FromStr;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};

use metafly::companion::{Companion, CompanionConfig};
use metafly::io::loopback::{soak, SoakSetup, WindowRow};
use metafly::io::usage::Usage;
use metafly::mav::proto::ARRIVAL_RADIUS_M;
use metafly::policy::PolicyFile;
use metafly::vehicle::VehicleConfig;

use super::common::{Csv, RealtimeArgs};

/// A length of time on the command line: `90`, `90s`, `15m`, `1h`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DurationArg(pub Duration);

impl FromStr for DurationArg {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let t = s.trim();
        let (num, scale) = match t.char_indices().last() {
            Some((i, 's')) => (&t[..i], 1.0),
            Some((i, 'm')) => (&t[..i], 60.0),
            Some((i, 'h')) => (&t[..i], 3600.0),
            _ => (t, 1.0),
        };
        let v: f64 = num
            .trim()
            .parse()
            .map_err(|_| format!("expected a duration like 90, 90s, 15m or 1h, got {s:?}"))?;
        let secs = v * scale;
        if !(secs.is_finite() && secs > 0.0 && secs < 1e7) {
            return Err(format!("{s:?} is not a positive duration below 10^7 s"));
        }
        Ok(DurationArg(Duration::from_secs_f64(secs)))
    }
}

/// What `--soak` needs from `demo`'s arguments.
pub struct SoakPlan {
    pub policy_path: String,
    pub policy: PolicyFile,
    pub scenario: String,
    pub vehicle: VehicleConfig,
    pub duration: Duration,
    pub window: Duration,
    pub out: PathBuf,
    /// Busy-loop processes to run beside the soak.
    pub hog: u32,
    /// SCHED_FIFO and locked memory for both threads.
    pub realtime: RealtimeArgs,
}

/// CPU hogs: busy-loop child processes, killed (by their own pids) and
/// reaped when dropped.
struct Hog(Vec<Child>);

impl Hog {
    fn start(n: u32) -> Result<Hog> {
        let mut hog = Hog(Vec::new());
        for _ in 0..n {
            let child = Command::new("sh")
                .args(["-c", "while :; do :; done"])
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .spawn()
                .context("starting a --hog process (sh)")?;
            hog.0.push(child);
        }
        Ok(hog)
    }
}

impl Drop for Hog {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// Runs the soak; exit 0 when no window saw a failsafe and every episode
/// flown to its end arrived (time limit within 0.5 m), else 1.
pub fn run(plan: SoakPlan) -> Result<ExitCode> {
    std::fs::create_dir_all(&plan.out)
        .with_context(|| format!("creating {}", plan.out.display()))?;
    let csv_path = plan.out.join("soak.csv");
    let mut csv = Csv::create(
        &csv_path,
        "window,t_s,setpoints,jitter_p50_ms,jitter_p99_ms,jitter_max_ms,missed_ticks,failsafes,link_losses,episodes,rss_kib,peak_rss_kib",
    )?;
    println!(
        "metafly demo --soak: policy {}, scenario {}, real time 60 Hz for {:.0} s, windows of {:.0} s, csv {}",
        plan.policy_path,
        plan.scenario,
        plan.duration.as_secs_f64(),
        plan.window.as_secs_f64(),
        csv_path.display()
    );
    println!(
        "{:>6} {:>8} {:>9} {:>9} {:>9} {:>9} {:>6} {:>5} {:>5} {:>5} {:>8}",
        "window",
        "t s",
        "setpts",
        "jit p50",
        "jit p99",
        "jit max",
        "missed",
        "fsafe",
        "lost",
        "eps",
        "rss MB"
    );
    let ccfg = CompanionConfig {
        lockstep: false,
        episodes: u32::MAX,
        step_events: true,
        ..CompanionConfig::default()
    };
    let companion = Companion::new(
        ccfg,
        metafly::control::guarded::flier(
            &plan.policy,
            metafly::control::guarded::GuardChoice::FromFile,
        ),
    )?;
    let _hog = Hog::start(plan.hog)?;
    if plan.hog > 0 {
        println!("cpu hog: {} busy-loop processes until the end", plan.hog);
    }
    if plan.realtime.realtime {
        // Locked before the threads start; each thread sets its own policy.
        if let Err(e) = metafly::io::realtime::lock_memory() {
            eprintln!("warning: real time: mlockall refused ({e}); memory is not locked");
        }
    }
    let started = Instant::now();
    let start_usage = Usage::now();
    let setup = SoakSetup {
        companion,
        vehicle: plan.vehicle,
        duration: plan.duration,
        window: plan.window,
        rt_priority: plan.realtime.realtime.then_some(plan.realtime.rt_priority),
    };
    let mut csv_err: Option<anyhow::Error> = None;
    let mut on_window = |w: WindowRow| {
        let win = &w.window;
        let (index, t, eps, rss) = (w.index, w.t_s, w.episodes, w.rss_kib);
        println!(
            "{:>6} {:>8.0} {:>9} {:>6.3} ms {:>6.3} ms {:>6.3} ms {:>6} {:>5} {:>5} {:>5} {:>8.2}",
            index,
            t,
            win.setpoints,
            ms(win.jitter.percentile(50.0)),
            ms(win.jitter.percentile(99.0)),
            ms(win.jitter.max()),
            win.missed,
            win.failsafes,
            win.link_losses,
            eps,
            rss as f64 / 1024.0
        );
        let row = csv.row(&[
            index.to_string(),
            format!("{t:.1}"),
            win.setpoints.to_string(),
            format!("{:.4}", ms(win.jitter.percentile(50.0))),
            format!("{:.4}", ms(win.jitter.percentile(99.0))),
            format!("{:.4}", ms(win.jitter.max())),
            win.missed.to_string(),
            win.failsafes.to_string(),
            win.link_losses.to_string(),
            eps.to_string(),
            rss.to_string(),
            w.peak_rss_kib.to_string(),
        ]);
        if let Err(e) = row {
            csv_err.get_or_insert(e);
        }
    };
    let totals = soak(setup, started, &mut on_window, |l| eprintln!("{l}"))?;
    if let Some(e) = csv_err.take() {
        return Err(e.context(format!("writing {}", csv_path.display())));
    }

    let t = totals.total;
    let rss = totals.rss_kib;
    let wall = started.elapsed().as_secs_f64();
    let usage = match (start_usage, Usage::now()) {
        (Some(a), Some(b)) => Some(b.since(&a)),
        _ => None,
    };
    println!();
    println!(
        "soak: {:.0} s, {} windows, {} episodes ({} arrived within {ARRIVAL_RADIUS_M} m at the time limit), {} setpoints",
        wall,
        rss.len(),
        totals.episodes,
        totals.arrived,
        t.setpoints
    );
    println!(
        "setpoint jitter |interval - 16.667 ms|: p50 {:.3} ms, p99 {:.3} ms, p99.9 {:.3} ms, max {:.3} ms",
        ms(t.jitter.percentile(50.0)),
        ms(t.jitter.percentile(99.0)),
        ms(t.jitter.percentile(99.9)),
        ms(t.jitter.max())
    );
    println!(
        "missed control ticks {} ({:.3} per 1000 setpoints), OFFBOARD failsafes {}, link losses {}",
        t.missed,
        1000.0 * t.missed as f64 / t.setpoints.max(1) as f64,
        t.failsafes,
        t.link_losses
    );
    if let (Some(first), Some(last)) = (rss.first(), rss.last()) {
        println!(
            "rss first window {:.2} MB, last window {:.2} MB, max {:.2} MB",
            *first as f64 / 1024.0,
            *last as f64 / 1024.0,
            rss.iter().copied().max().unwrap_or(0) as f64 / 1024.0
        );
    }
    if let Some(u) = usage {
        println!(
            "cpu {:.2}% of one core (vehicle and companion threads), peak rss {:.2} MB",
            u.cpu_percent,
            u.peak_rss_kib.max(u.rss_kib) as f64 / 1024.0
        );
    }
    let (eps, arr) = (totals.episodes, totals.arrived);
    let ok = t.failsafes == 0 && eps > 0 && arr == eps;
    Ok(if ok {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_parse_with_units() {
        let d = |s: &str| s.parse::<DurationArg>().map(|d| d.0);
        assert_eq!(d("90"), Ok(Duration::from_secs(90)));
        assert_eq!(d("90s"), Ok(Duration::from_secs(90)));
        assert_eq!(d("15m"), Ok(Duration::from_secs(900)));
        assert_eq!(d("1h"), Ok(Duration::from_secs(3600)));
        assert_eq!(d("0.5s"), Ok(Duration::from_millis(500)));
        for bad in ["", "h", "-1m", "0", "nan", "1d", "1e9h"] {
            assert!(d(bad).is_err(), "{bad}");
        }
    }
}
