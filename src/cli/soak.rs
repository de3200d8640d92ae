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
//!   ([`VehicleEvent::MissedControl`]), plus OFFBOARD failsafes and the
//!   companion's link losses.
//! * **RSS** of the process (`/proc/self/status`) at the end of each window.
//!
//! Memory is constant by construction: latencies go into fixed-size
//! histograms, episodes into running sums; no .tlog, no plot.
//! Each window is a line on stdout and a row of `OUT/soak.csv`.

use std::cell::Cell;
use std::path::PathBuf;
use std::process::{Child, Command, ExitCode, Stdio};
use std::rc::Rc;
use std::str::FromStr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};

use metafly::bench::soak::{SoakMeter, Window};
use metafly::companion::{Companion, CompanionConfig};
use metafly::io::usage::Usage;
use metafly::io::Note;
use metafly::mav::proto::ARRIVAL_RADIUS_M;
use metafly::policy::PolicyFile;
use metafly::vehicle::{EndReason, VehicleConfig, VehicleEvent};

use super::common::{Csv, RealtimeArgs};
use super::fly::{runtime, stop_signal};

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

/// With `--realtime`, SCHED_FIFO for the calling thread, or a warning.
fn realtime_thread(rt: RealtimeArgs, side: &str) {
    if !rt.realtime {
        return;
    }
    match metafly::io::realtime::set_fifo(rt.rt_priority) {
        Ok(p) => eprintln!("real time: {side} thread SCHED_FIFO priority {p}"),
        Err(e) => eprintln!(
            "warning: real time: SCHED_FIFO refused for the {side} thread ({e}); normal scheduling"
        ),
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

    let missed = AtomicU64::new(0);
    let failsafes = AtomicU64::new(0);
    let episodes = AtomicU64::new(0);
    let arrived = AtomicU64::new(0);
    // Set when the soak's time is up: the episode the stop cuts short is not judged.
    let stopping = AtomicBool::new(false);
    let mut rss_rows: Vec<u64> = Vec::new();
    let mut total = Window::default();
    let mut csv_err: Option<anyhow::Error> = None;
    let (port_tx, port_rx) = std::sync::mpsc::channel::<u16>();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let vehicle_cfg = plan.vehicle;
    let rt = plan.realtime;

    // The vehicle and the companion each on a thread and a current-thread
    // runtime of their own, so a stall of one side shows as that side's
    // miss (the vehicle's missed ticks, the companion's jitter).
    std::thread::scope(|scope| -> Result<()> {
        let vehicle = std::thread::Builder::new()
            .name("vehicle".into())
            .spawn_scoped(scope, || -> Result<()> {
                realtime_thread(rt, "vehicle");
                let port_rx = port_rx;
                let Ok(port) = port_rx.recv() else {
                    return Ok(()); // the companion failed to start
                };
                runtime()?.block_on(async {
                    let mut vd = super::loopback::vehicle_side(vehicle_cfg, port).await?;
                    vd.run(
                        async {
                            let _ = stop_rx.await;
                        },
                        |n, _| match n {
                            Note::Event(VehicleEvent::MissedControl { .. }) => {
                                missed.fetch_add(1, Ordering::Relaxed);
                            }
                            Note::Event(VehicleEvent::OffboardFailsafe { .. }) => {
                                failsafes.fetch_add(1, Ordering::Relaxed);
                            }
                            Note::Event(VehicleEvent::EpisodeEnded(r))
                                if !stopping.load(Ordering::Relaxed) =>
                            {
                                episodes.fetch_add(1, Ordering::Relaxed);
                                if r.end == EndReason::TimeLimit
                                    && r.final_distance_m <= ARRIVAL_RADIUS_M
                                {
                                    arrived.fetch_add(1, Ordering::Relaxed);
                                }
                            }
                            _ => {}
                        },
                    )
                    .await?;
                    Ok(())
                })
            })
            .context("starting the vehicle thread")?;
        realtime_thread(rt, "companion");
        let companion_result = runtime().and_then(|r| {
            r.block_on(async {
                let (mut cd, port) = super::loopback::companion_side(companion, None).await?;
                let _ = port_tx.send(port);
                let mut meter = SoakMeter::new(started, plan.window);
                let stop = async {
                    stop_signal(Some(plan.duration), Rc::new(Cell::new(None))).await;
                    stopping.store(true, Ordering::Relaxed);
                };
                let r = cd
                    .run(stop, |n, _| {
                        let now = Instant::now();
                        if let Note::Event(e) = &n {
                            meter.on_event(now, e);
                        }
                        let m = missed.load(Ordering::Relaxed);
                        let f = failsafes.load(Ordering::Relaxed);
                        let Some((index, t, win)) = meter.poll_window(now, m, f) else {
                            return;
                        };
                        let u = Usage::now();
                        let (rss, peak) = u.map_or((0, 0), |u| (u.rss_kib, u.peak_rss_kib));
                        rss_rows.push(rss);
                        let eps = episodes.load(Ordering::Relaxed);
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
                            peak.to_string(),
                        ]);
                        if let Err(e) = row {
                            csv_err.get_or_insert(e);
                        }
                    })
                    .await;
                total = meter.total;
                r.map(|_| ()).map_err(anyhow::Error::from)
            })
        });
        // Stops the vehicle whatever happened to the companion (a failed
        // start drops `port_tx`, which also ends the vehicle thread).
        let _ = stop_tx.send(());
        drop(port_tx);
        let vehicle_result = vehicle
            .join()
            .map_err(|_| anyhow::anyhow!("the vehicle thread panicked"))?;
        companion_result?;
        vehicle_result
    })?;
    if let Some(e) = csv_err.take() {
        return Err(e.context(format!("writing {}", csv_path.display())));
    }

    let t = total;
    let rss = rss_rows;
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
        episodes.load(Ordering::Relaxed),
        arrived.load(Ordering::Relaxed),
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
    let (eps, arr) = (episodes.into_inner(), arrived.into_inner());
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
