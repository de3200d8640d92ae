//! The in-process loopback of `metafly demo` and `demo --soak`: the
//! companion listens on an ephemeral UDP port of 127.0.0.1 and the SITL
//! vehicle sends to it, each side with its own [`Driver`] (real sockets,
//! real MAVLink). [`demo`] runs both drivers as two tasks of one runtime;
//! [`soak`] runs each on a thread and a current-thread runtime of its own,
//! so a stall of one side shows as that side's miss (the vehicle's missed
//! ticks, the companion's jitter).
//!
//! What the caller prints comes out through its callbacks; the soak's
//! measurements are [`crate::bench::soak`].

use std::cell::{Cell, RefCell};
use std::rc::Rc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use crate::bench::soak::{SoakMeter, Window};
use crate::companion::{Companion, Event};
use crate::experiments::plot::{Flight, FlightSample};
use crate::io::shutdown::stop_signal;
use crate::io::usage::Usage;
use crate::io::{Connection, Driver, DriverOptions, IoError, Link, Note};
use crate::mav::proto::{ARRIVAL_RADIUS_M, AUTOPILOT_COMPID, COMPANION_COMPID};
use crate::mav::tlog::TlogWriter;
use crate::mav::Encoder;
use crate::vehicle::{EndReason, EpisodeReport, Vehicle, VehicleConfig, VehicleEvent};

/// How long the companion waits for a silent vehicle before it gives up.
const PEER_TIMEOUT: Duration = Duration::from_secs(10);

/// Why a loopback run could not start or go on.
#[derive(Debug, thiserror::Error)]
pub enum LoopbackError {
    /// A driver failed.
    #[error(transparent)]
    Io(#[from] IoError),
    /// The companion's socket has no local address.
    #[error("companion socket")]
    NoLocalAddr,
    /// A thread or runtime could not be started.
    #[error("{what}")]
    Start {
        /// What was being started.
        what: &'static str,
        /// Why.
        source: std::io::Error,
    },
    /// The vehicle's thread panicked.
    #[error("the vehicle thread panicked")]
    VehiclePanicked,
}

/// The current-thread runtime of one side: one thread is plenty for 60 Hz
/// and keeps latency and CPU low.
fn runtime() -> Result<tokio::runtime::Runtime, LoopbackError> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|source| LoopbackError::Start {
            what: "starting the tokio runtime",
            source,
        })
}

/// The companion's side: its link on an ephemeral port of 127.0.0.1 and its
/// driver, with the port the vehicle must send to.
pub async fn companion_side(
    companion: Companion,
    tlog: Option<TlogWriter<std::fs::File>>,
) -> Result<(Driver<Companion>, u16), LoopbackError> {
    let link = Link::open(&Connection::UdpIn {
        host: "127.0.0.1".into(),
        port: 0,
    })
    .await?;
    let port = link.local_addr().ok_or(LoopbackError::NoLocalAddr)?.port();
    let driver = Driver::new(
        companion,
        Encoder::new(1, COMPANION_COMPID),
        vec![link],
        tlog,
        DriverOptions {
            peer_timeout: Some(PEER_TIMEOUT),
            silence_timeout: Some(PEER_TIMEOUT),
            latency_samples: 0,
        },
    );
    Ok((driver, port))
}

/// The vehicle's side: sends to the companion's `port` on 127.0.0.1.
pub async fn vehicle_side(vehicle: VehicleConfig, port: u16) -> Result<Driver<Vehicle>, IoError> {
    let link = Link::open(&Connection::UdpOut {
        host: "127.0.0.1".into(),
        port,
    })
    .await?;
    Ok(Driver::new(
        Vehicle::new(vehicle, Instant::now()),
        Encoder::new(1, AUTOPILOT_COMPID),
        vec![link],
        None,
        DriverOptions::default(),
    ))
}

/// What the demo has to say, in order.
pub enum DemoNote<'a> {
    /// Both sides are up on `port`.
    Connected(u16),
    /// The vehicle ended an episode, after `wall` seconds.
    Episode(&'a EpisodeReport, f64),
    /// The vehicle lost OFFBOARD in its 0-based episode.
    Failsafe(u64),
    /// The companion lost the link.
    LinkLost,
}

/// The demo's flights.
pub struct DemoRun {
    /// The vehicle's episode reports, each with its wall time \[s\].
    pub reports: Vec<(EpisodeReport, f64)>,
    /// The same episodes as the companion saw them (seed and return from
    /// the vehicle's reports).
    pub tracks: Vec<Flight>,
    /// Records written to the .tlog.
    pub tlog_records: u64,
}

impl DemoRun {
    /// Episodes that arrived: the time limit within [`ARRIVAL_RADIUS_M`].
    pub fn arrived(&self) -> usize {
        self.reports
            .iter()
            .filter(|(r, _)| {
                r.end == EndReason::TimeLimit && r.final_distance_m <= ARRIVAL_RADIUS_M
            })
            .count()
    }
}

/// Flies `companion` against the vehicle `vehicle` until the companion is
/// done, both as tasks of the calling thread's runtime; `note` hears each
/// event worth a line.
pub async fn demo(
    companion: Companion,
    vehicle: VehicleConfig,
    tlog: TlogWriter<std::fs::File>,
    note: &mut dyn FnMut(DemoNote<'_>),
) -> Result<DemoRun, LoopbackError> {
    let note = RefCell::new(note);
    let (mut cd, port) = companion_side(companion, Some(tlog)).await?;
    let mut vd = vehicle_side(vehicle, port).await?;
    (note.borrow_mut())(DemoNote::Connected(port));
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let mut reports: Vec<(EpisodeReport, f64)> = Vec::new();
    let mut ep_start = Instant::now();
    let vehicle = vd.run(
        async {
            let _ = stop_rx.await;
        },
        |n, _| match n {
            Note::Event(VehicleEvent::EpisodeStarted { .. }) => ep_start = Instant::now(),
            Note::Event(VehicleEvent::EpisodeEnded(r)) => {
                let wall = ep_start.elapsed().as_secs_f64();
                (note.borrow_mut())(DemoNote::Episode(&r, wall));
                reports.push((r, wall));
            }
            Note::Event(VehicleEvent::OffboardFailsafe { episode }) => {
                (note.borrow_mut())(DemoNote::Failsafe(episode))
            }
            _ => {}
        },
    );
    let mut tracks: Vec<Flight> = Vec::new();
    let mut flying = false;
    let mut t0_ms = 0u32;
    let companion = async {
        let r = cd
            .run(std::future::pending(), |n, _| match n {
                Note::Event(Event::EpisodeStarted(_)) => {
                    flying = true;
                    tracks.push(Flight::default());
                }
                Note::Event(Event::EpisodeEnded(_)) => flying = false,
                Note::Event(Event::Step(s)) if flying => {
                    if let Some(t) = tracks.last_mut() {
                        if t.samples.is_empty() {
                            t0_ms = s.time_boot_ms;
                        }
                        t.samples.push(FlightSample {
                            t_s: f64::from(s.time_boot_ms.wrapping_sub(t0_ms)) / 1000.0,
                            x_m: s.state.x,
                            alt_m: -s.state.z,
                            pitch_rad: s.state.pitch,
                            thrust: s.thrust_setpoint.map(|u| u.map(f64::from)),
                        });
                        t.target = Some((f64::from(s.target[0]), -f64::from(s.target[1])));
                    }
                }
                Note::Event(Event::LinkLost) => (note.borrow_mut())(DemoNote::LinkLost),
                _ => {}
            })
            .await;
        let _ = stop_tx.send(());
        r
    };
    let (v, c) = tokio::join!(vehicle, companion);
    v?;
    let c = c?;
    // The companion's episodes and the vehicle's reports are the same
    // episodes in the same order.
    for (t, (r, _)) in tracks.iter_mut().zip(&reports) {
        t.seed = Some(r.seed);
        t.ret = Some(r.ret);
    }
    Ok(DemoRun {
        reports,
        tracks,
        tlog_records: c.tlog_records,
    })
}

/// What a soak flies.
pub struct SoakSetup {
    /// The companion, flying the policy.
    pub companion: Companion,
    /// The vehicle, in real time.
    pub vehicle: VehicleConfig,
    /// How long to fly.
    pub duration: Duration,
    /// The report window.
    pub window: Duration,
    /// SCHED_FIFO priority of both threads, with `--realtime`.
    pub rt_priority: Option<i32>,
}

/// One finished window of a soak.
pub struct WindowRow {
    /// 1-based index.
    pub index: u64,
    /// Seconds since the start.
    pub t_s: f64,
    /// Its counters.
    pub window: Window,
    /// Episodes judged so far.
    pub episodes: u64,
    /// Resident memory at its end \[KiB\] (0 where unknown).
    pub rss_kib: u64,
    /// Peak resident memory at its end \[KiB\].
    pub peak_rss_kib: u64,
}

/// The whole soak.
pub struct SoakTotals {
    /// Every window merged.
    pub total: Window,
    /// Resident memory at the end of each window \[KiB\].
    pub rss_kib: Vec<u64>,
    /// Episodes flown to their end (the one the stop cuts short is not judged).
    pub episodes: u64,
    /// Of them, arrived: the time limit within [`ARRIVAL_RADIUS_M`].
    pub arrived: u64,
}

/// With a priority, SCHED_FIFO for the calling thread; `say` hears what
/// was obtained or refused.
fn realtime_thread(priority: Option<i32>, side: &str, say: fn(String)) {
    let Some(priority) = priority else { return };
    match crate::io::realtime::set_fifo(priority) {
        Ok(p) => say(format!("real time: {side} thread SCHED_FIFO priority {p}")),
        Err(e) => say(format!(
            "warning: real time: SCHED_FIFO refused for the {side} thread ({e}); normal scheduling"
        )),
    }
}

/// Flies the soak from `started` until its duration is over or a signal
/// stops it; `on_window` hears each finished window (on the calling
/// thread, which runs the companion), `say` the threads' real-time lines.
pub fn soak(
    setup: SoakSetup,
    started: Instant,
    on_window: &mut dyn FnMut(WindowRow),
    say: fn(String),
) -> Result<SoakTotals, LoopbackError> {
    let SoakSetup {
        companion,
        vehicle: vehicle_cfg,
        duration,
        window,
        rt_priority,
    } = setup;
    let missed = AtomicU64::new(0);
    let failsafes = AtomicU64::new(0);
    let episodes = AtomicU64::new(0);
    let arrived = AtomicU64::new(0);
    // Set when the soak's time is up: the episode the stop cuts short is not judged.
    let stopping = AtomicBool::new(false);
    let mut rss_rows: Vec<u64> = Vec::new();
    let mut total = Window::default();
    let (port_tx, port_rx) = std::sync::mpsc::channel::<u16>();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();

    std::thread::scope(|scope| -> Result<(), LoopbackError> {
        let vehicle = std::thread::Builder::new()
            .name("vehicle".into())
            .spawn_scoped(scope, || -> Result<(), LoopbackError> {
                realtime_thread(rt_priority, "vehicle", say);
                let port_rx = port_rx;
                let Ok(port) = port_rx.recv() else {
                    return Ok(()); // the companion failed to start
                };
                runtime()?.block_on(async {
                    let mut vd = vehicle_side(vehicle_cfg, port).await?;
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
            .map_err(|source| LoopbackError::Start {
                what: "starting the vehicle thread",
                source,
            })?;
        realtime_thread(rt_priority, "companion", say);
        let companion_result = runtime().and_then(|r| {
            r.block_on(async {
                let (mut cd, port) = companion_side(companion, None).await?;
                let _ = port_tx.send(port);
                let mut meter = SoakMeter::new(started, window);
                let stop = async {
                    stop_signal(Some(duration), Rc::new(Cell::new(None))).await;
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
                        let Some((index, t_s, window)) = meter.poll_window(now, m, f) else {
                            return;
                        };
                        let u = Usage::now();
                        let (rss_kib, peak_rss_kib) =
                            u.map_or((0, 0), |u| (u.rss_kib, u.peak_rss_kib));
                        rss_rows.push(rss_kib);
                        on_window(WindowRow {
                            index,
                            t_s,
                            window,
                            episodes: episodes.load(Ordering::Relaxed),
                            rss_kib,
                            peak_rss_kib,
                        });
                    })
                    .await;
                total = meter.total;
                r.map(|_| ()).map_err(LoopbackError::from)
            })
        });
        // Stops the vehicle whatever happened to the companion (a failed
        // start drops `port_tx`, which also ends the vehicle thread).
        let _ = stop_tx.send(());
        drop(port_tx);
        let vehicle_result = vehicle.join().map_err(|_| LoopbackError::VehiclePanicked)?;
        companion_result?;
        vehicle_result
    })?;
    Ok(SoakTotals {
        total,
        rss_kib: rss_rows,
        episodes: episodes.into_inner(),
        arrived: arrived.into_inner(),
    })
}
