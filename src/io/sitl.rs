//! `metafly sitl` at the I/O edge: the sans-IO [`Vehicle`] on a driver
//! over one or more links, episodes back to back until enough are finished,
//! the duration is over or a signal stops it. Lines for the operator and
//! each finished episode go to the caller.

use std::cell::Cell;
use std::path::PathBuf;
use std::rc::Rc;
use std::time::{Duration, Instant};

use crate::io::shutdown::{stop_signal, Stop};
use crate::io::signing::{
    enable, signer_for, with_keeper, LinkSigning, SigningSetupError, TimestampFileError,
};
use crate::io::{Connection, Driver, DriverOptions, IoError, Link, Note};
use crate::mav::tlog::TlogWriter;
use crate::mav::LinkStats;
use crate::vehicle::{EpisodeReport, Vehicle, VehicleConfig, VehicleEvent};

/// Where the SITL sends by default: a companion and a ground station.
pub const DEFAULT_SITL_CONNECT: [&str; 2] = ["udpout:127.0.0.1:14540", "udpout:127.0.0.1:14550"];

/// `sitl`'s validated configuration.
pub struct SitlConfig {
    /// The links to open.
    pub connect: Vec<Connection>,
    /// The vehicle.
    pub vehicle: VehicleConfig,
    /// The scenario's name (for the start-up line).
    pub scenario: String,
    /// Stop after this many finished episodes (0: never).
    pub episodes: u64,
    /// Every frame both ways, and where it goes.
    pub tlog: Option<(PathBuf, TlogWriter<std::fs::File>)>,
    /// Stop after this long.
    pub duration: Option<Duration>,
    /// Also every refused frame and missed control.
    pub verbose: bool,
    /// MAVLink 2 signing, if asked.
    pub signing: Option<LinkSigning>,
}

/// Why the SITL could not start or go on.
#[derive(Debug, thiserror::Error)]
pub enum SitlError {
    /// A link failed.
    #[error(transparent)]
    Io(#[from] IoError),
    /// The signing settings could not be put to use.
    #[error(transparent)]
    Signing(#[from] SigningSetupError),
    /// The signing timestamp could not be stored at the end.
    #[error(transparent)]
    Timestamp(#[from] TimestampFileError),
}

/// What the SITL has to say, in order.
pub enum SitlNote<'a> {
    /// A line for the operator.
    Line(String),
    /// A finished episode and its wall time \[s\].
    Episode(&'a EpisodeReport, Option<f64>),
}

/// The JSON line of a finished episode.
pub fn episode_json(r: &EpisodeReport, wall_s: Option<f64>) -> serde_json::Value {
    serde_json::json!({
        "episode": r.episode,
        "seed": r.seed,
        "return": r.ret,
        "reason": r.end.as_str(),
        "final_distance_m": r.final_distance_m,
        "steps": r.steps,
        "auto_steps": r.auto_steps,
        "offboard_steps": r.offboard_steps,
        "wall_s": wall_s,
    })
}

/// Runs the vehicle; `true` when a signal stopped it. Must run inside a
/// tokio runtime.
pub async fn sitl(
    cfg: SitlConfig,
    say: &mut dyn FnMut(SitlNote<'_>),
    warn: fn(TimestampFileError),
) -> Result<bool, SitlError> {
    let mut links = Vec::new();
    for c in &cfg.connect {
        links.push(Link::open(c).await?);
    }
    let names: Vec<String> = links
        .iter()
        .map(|l| match l.local_addr() {
            Some(a) => format!("{} (local {a})", l.connection()),
            None => l.connection().to_string(),
        })
        .collect();
    say(SitlNote::Line(format!(
        "metafly sitl: vehicle {}:1, scenario {}, {}, first seed {}, on {}{}",
        cfg.vehicle.sysid,
        cfg.scenario,
        if cfg.vehicle.lockstep {
            "lockstep"
        } else {
            "real time 60 Hz"
        },
        cfg.vehicle.first_seed,
        names.join(", "),
        LinkSigning::describe(cfg.signing.as_ref())
    )));
    let (tlog_path, tlog) = match cfg.tlog {
        Some((p, w)) => (Some(p), Some(w)),
        None => (None, None),
    };
    let sysid = cfg.vehicle.sysid;
    let mut driver = Driver::new(
        Vehicle::new(cfg.vehicle, Instant::now()),
        signer_for(sysid, 1, cfg.signing.as_ref()),
        links,
        tlog,
        DriverOptions::default(),
    );
    let keeper = enable(&mut driver, cfg.signing.as_ref())?;
    let why = Rc::new(Cell::new(None));
    let enough = Rc::new(tokio::sync::Notify::new());
    let shutdown = {
        let (why, enough) = (why.clone(), enough.clone());
        async move {
            tokio::select! {
                _ = stop_signal(cfg.duration, why) => {}
                _ = enough.notified() => {}
            }
        }
    };
    let mut finished = 0u64;
    let mut started_at: Option<Instant> = None;
    let verbose = cfg.verbose;
    let episodes = cfg.episodes;
    let run = driver.run(shutdown, |n, _: &LinkStats| match n {
        Note::Event(VehicleEvent::EpisodeStarted { episode, seed }) => {
            started_at = Some(Instant::now());
            say(SitlNote::Line(format!("episode {episode} started (seed {seed})")));
        }
        Note::Event(VehicleEvent::EpisodeEnded(r)) => {
            let wall = started_at.take().map(|t| t.elapsed().as_secs_f64());
            say(SitlNote::Line(format!(
                "episode {} ended: {}, return {:.1}, final distance {:.3} m, {} OFFBOARD / {} AUTO steps",
                r.episode,
                r.end.as_str(),
                r.ret,
                r.final_distance_m,
                r.offboard_steps,
                r.auto_steps
            )));
            say(SitlNote::Episode(&r, wall));
            finished += 1;
            if episodes > 0 && finished >= episodes {
                enough.notify_one();
            }
        }
        Note::Event(VehicleEvent::OffboardFailsafe { episode }) => say(SitlNote::Line(format!(
            "episode {episode}: no controls for 0.5 s, OFFBOARD -> AUTO"
        ))),
        Note::Event(VehicleEvent::MissedControl {
            episode,
            time_boot_ms,
        }) => {
            if verbose {
                say(SitlNote::Line(format!(
                    "episode {episode}: no control for the state of {time_boot_ms} ms"
                )))
            }
        }
        Note::Link { link, what } => say(SitlNote::Line(format!("link {link}: {what}"))),
        Note::Decode { error, .. } => {
            if verbose {
                say(SitlNote::Line(format!("refused: {error}")))
            }
        }
        Note::Encode(e) => say(SitlNote::Line(format!("not sent: {e}"))),
    });
    let report = with_keeper(keeper, warn, run).await??;
    let s = driver.endpoint().stats();
    say(SitlNote::Line(format!(
        "done: {finished} episodes, {} states sent, {} controls ({} refused, {} stale), {} missed control ticks, {} failsafes, rx {} err {} unauth {}",
        s.states_sent,
        s.controls_received,
        s.controls_refused,
        s.controls_stale,
        s.missed_controls,
        s.failsafes,
        report.link.frames,
        report.link.errors(),
        report.link.auth_refused()
    )));
    if let Some(p) = tlog_path {
        say(SitlNote::Line(format!(
            "tlog {} ({} records)",
            p.display(),
            report.tlog_records
        )));
    }
    Ok(why.get() == Some(Stop::Signal))
}
