//! `metafly fly` at the I/O edge: one policy flown against a vehicle over
//! MAVLink until its episodes are flown, its duration is over or a signal
//! stops it, with a line per event for the caller to print and the
//! summary of the flight ([`Flown`], the `--json` object).

use std::cell::Cell;
use std::path::PathBuf;
use std::rc::Rc;
use std::time::Duration;

use crate::companion::{
    Companion, CompanionConfig, CompanionStats, ConfigError, DoneReason, Event, Request, Step,
};
use crate::control::guarded::{flier, GuardChoice};
use crate::io::shutdown::{stop_signal, Stop};
use crate::io::signing::{
    companion_driver, with_keeper, LinkSigning, SigningSetupError, TimestampFileError,
};
use crate::io::usage::{Usage, UsageSummary};
use crate::io::{Connection, IoError, Link, Note};
use crate::mav::proto::{AckResult, Mode};
use crate::mav::tlog::TlogWriter;
use crate::mav::LinkStats;
use crate::policy::PolicyFile;
use crate::sim::params::TaskParams;

/// Everything a flight needs, validated by its caller before any socket
/// is opened (so a bad argument never sends a byte).
pub struct FlyConfig {
    /// Where the vehicle is.
    pub connect: Connection,
    /// The policy file's path (for the lines and the summary).
    pub policy_path: PathBuf,
    /// The policy file.
    pub policy: PolicyFile,
    /// The guard's model: its name and parameters.
    pub guard: Option<(String, TaskParams)>,
    /// The companion's configuration.
    pub companion: CompanionConfig,
    /// Stop cleanly after this long.
    pub duration: Option<Duration>,
    /// Every frame both ways, and where it goes.
    pub tlog: Option<(PathBuf, TlogWriter<std::fs::File>)>,
    /// Give up when no vehicle is heard for this long.
    pub timeout: Duration,
    /// No status lines.
    pub quiet: bool,
    /// Also every refused frame and request.
    pub verbose: bool,
    /// MAVLink 2 signing, if asked.
    pub signing: Option<LinkSigning>,
}

/// Why a flight could not start or go on.
#[derive(Debug, thiserror::Error)]
pub enum FlyError {
    /// The link failed (other than a silent vehicle).
    #[error(transparent)]
    Io(#[from] IoError),
    /// The signing settings could not be put to use.
    #[error(transparent)]
    Signing(#[from] SigningSetupError),
    /// The signing timestamp could not be stored at the end.
    #[error(transparent)]
    Timestamp(#[from] TimestampFileError),
    /// The companion refused its configuration.
    #[error("companion")]
    Companion(#[source] ConfigError),
}

/// One episode as the companion saw it.
#[derive(Clone, Debug, serde::Serialize)]
pub struct EpisodeSeen {
    /// Its number.
    pub episode: u32,
    /// States answered.
    pub states: u64,
    /// Distance to the target at the last state \[m\].
    pub final_distance_m: Option<f64>,
    /// Position at the last state (x, z) \[m\].
    pub final_m: Option<[f64; 2]>,
    /// The target (x, z) \[m\].
    pub target_m: Option<[f32; 2]>,
}

/// The summary of a flight (`metafly fly --json`).
#[derive(Debug, serde::Serialize)]
pub struct Summary {
    /// The connection string.
    pub connect: String,
    /// The policy file.
    pub policy: String,
    /// The `--guard` model's scenario name.
    pub guard: Option<String>,
    /// Why it stopped: `episodes`, `duration`, `interrupted` or `stopped`.
    pub done: &'static str,
    /// Episodes ended.
    pub episodes_flown: u32,
    /// Each of them.
    pub episodes: Vec<EpisodeSeen>,
    /// The companion's counters.
    pub companion: CompanionStats,
    /// The link's counters.
    pub link: LinkStats,
    /// Frames sent.
    pub frames_sent: u64,
    /// Records written to the .tlog.
    pub tlog_records: u64,
    /// CPU and memory over the flight (Linux).
    pub usage: Option<UsageSummary>,
}

/// How a flight ended.
#[derive(Debug)]
pub enum Flown {
    /// No vehicle heard, or it went silent.
    LinkLost(IoError),
    /// Stopped cleanly; `interrupted` by a signal.
    Done {
        /// The summary.
        summary: Box<Summary>,
        /// A signal stopped it.
        interrupted: bool,
    },
}

fn mode_text(armed: bool, mode: Option<Mode>, custom: u32) -> String {
    let m = mode.map_or(format!("mode {custom}"), |m| {
        format!("{m:?}").to_uppercase()
    });
    format!("{m}{}", if armed { " ARMED" } else { " disarmed" })
}

fn distance(s: &Step) -> f64 {
    (s.state.x - f64::from(s.target[0])).hypot(s.state.z - f64::from(s.target[1]))
}

/// Flies `cfg`; every line for the operator goes to `say`, in order, and
/// the signing timestamp keeper's first failure to `warn`. Must run inside
/// a tokio runtime.
pub async fn fly(
    cfg: FlyConfig,
    say: &mut dyn FnMut(String),
    warn: fn(TimestampFileError),
) -> Result<Flown, FlyError> {
    let FlyConfig {
        connect,
        policy_path,
        policy,
        guard,
        companion: ccfg,
        duration,
        tlog,
        timeout,
        quiet,
        verbose,
        signing,
    } = cfg;
    let episodes = ccfg.episodes;
    let own_sysid = ccfg.vehicle_sysid.unwrap_or(1);
    let flown = flier(
        &policy,
        guard
            .as_ref()
            .map_or(GuardChoice::Off, |(_, m)| GuardChoice::Model(m)),
    );
    let companion = Companion::new(ccfg, flown).map_err(FlyError::Companion)?;
    let link = Link::open(&connect).await?;
    let bound = link
        .local_addr()
        .map_or(String::new(), |a| format!(" (local {a})"));
    say(format!(
        "metafly fly: {connect}{bound}, policy {}{}, {episodes} episode{}{}",
        policy_path.display(),
        guard.as_ref().map_or(String::new(), |(name, _)| format!(
            " guarded on model {name}"
        )),
        if episodes == 1 { "" } else { "s" },
        LinkSigning::describe(signing.as_ref())
    ));
    let (tlog_path, tlog) = match tlog {
        Some((p, w)) => (Some(p), Some(w)),
        None => (None, None),
    };
    let (mut driver, keeper) =
        companion_driver(companion, own_sysid, signing.as_ref(), link, tlog, timeout)?;
    let why = Rc::new(Cell::new(None));
    let start_usage = Usage::now();
    let mut seen: Vec<EpisodeSeen> = Vec::new();
    let mut last_step: Option<Step> = None;
    let mut ep_states = 0u64;
    let result = {
        let on = |n: Note<'_, Event>, link: &LinkStats| match n {
            Note::Event(e) => match e {
                Event::Status(s) => {
                    if !quiet {
                        say(s.line(Some(link)));
                    }
                }
                Event::Step(s) => {
                    ep_states += 1;
                    last_step = Some(*s);
                }
                Event::Servo { .. } => {}
                Event::VehicleFound { sysid, compid } => {
                    say(format!("vehicle {sysid}:{compid} heard"))
                }
                Event::FirstState { time_boot_ms } => {
                    say(format!("first state (vehicle time {time_boot_ms} ms)"))
                }
                Event::VehicleMode {
                    armed,
                    mode,
                    custom_mode,
                } => say(format!("vehicle: {}", mode_text(armed, mode, custom_mode))),
                Event::Requested(r) => {
                    if verbose {
                        say(format!("requested {r:?}"))
                    } else if r == Request::Disarm {
                        say("requested disarm".into())
                    }
                }
                Event::CommandAck { command, result } => {
                    if result != AckResult::Accepted {
                        say(format!("vehicle refused command {command}: {result:?}"))
                    }
                }
                Event::TargetChanged { x, z } => say(format!("target x {x:.2} m, h {:.2} m", -z)),
                Event::EpisodeStarted(n) => {
                    ep_states = 0;
                    last_step = None;
                    say(format!("episode {n} started"));
                }
                Event::EpisodeEnded(n) => {
                    let e = EpisodeSeen {
                        episode: n,
                        states: ep_states,
                        final_distance_m: last_step.as_ref().map(distance),
                        final_m: last_step.as_ref().map(|s| [s.state.x, s.state.z]),
                        target_m: last_step.as_ref().map(|s| s.target),
                    };
                    say(match (e.final_m, e.final_distance_m) {
                        (Some([x, z]), Some(d)) => format!(
                            "episode {n} ended: {} states, last x {x:.2} m h {:.2} m, {d:.3} m from the target",
                            e.states, -z
                        ),
                        _ => format!("episode {n} ended (no state answered)"),
                    });
                    seen.push(e);
                }
                Event::LinkLost => say("link lost: no fresh state, setpoints stopped".into()),
                Event::LinkRestored => say("link restored".into()),
                Event::VehicleText { severity, text } => {
                    say(format!("vehicle says [{severity}]: {text}"))
                }
                Event::HandedBack(why) => say(format!("control handed back to AUTO: {why:?}")),
                Event::ControlResumed => say("control taken again".into()),
                Event::Done(_) => {}
            },
            Note::Decode { error, .. } => {
                if verbose {
                    say(format!("refused: {error}"))
                }
            }
            Note::Link { what, .. } => say(format!("link: {what}")),
            Note::Encode(e) => say(format!("not sent: {e}")),
        };
        with_keeper(
            keeper,
            warn,
            driver.run(stop_signal(duration, why.clone()), on),
        )
        .await?
    };
    let usage = match (start_usage, Usage::now()) {
        (Some(a), Some(b)) => Some(b.since(&a)),
        _ => None,
    };
    let done = driver.endpoint().done();
    let link = driver.link_stats();
    if let Some(p) = &tlog_path {
        say(format!("tlog {}", p.display()));
    }
    let report = match result {
        Ok(r) => r,
        Err(e @ (IoError::NoPeer { .. } | IoError::PeerSilent { .. })) => {
            return Ok(Flown::LinkLost(e));
        }
        Err(e) => return Err(e.into()),
    };
    let c = *driver.endpoint().stats();
    let done_text = match (done, why.get()) {
        (Some(DoneReason::Episodes(_)), _) => "episodes",
        (_, Some(Stop::Duration)) => "duration",
        (_, Some(Stop::Signal)) => "interrupted",
        _ => "stopped",
    };
    let confirmed = match done {
        Some(DoneReason::Shutdown { confirmed }) => confirmed,
        _ => true,
    };
    say(format!(
        "done ({done_text}): {} of {episodes} episodes, {} states, {} setpoints, rx {} drop {} err {} refused {} unauth {}{}",
        seen.len(),
        c.states,
        c.setpoints,
        link.frames,
        link.dropped,
        link.errors(),
        link.refused + c.refused(),
        link.auth_refused(),
        if confirmed { "" } else { "; disarm NOT confirmed by the vehicle" }
    ));
    if let Some(u) = &usage {
        say(format!(
            "cpu {:.2}% of one core over {:.1} s, rss {:.1} MB (peak {:.1} MB)",
            u.cpu_percent,
            u.wall_s,
            u.rss_kib as f64 / 1024.0,
            u.peak_rss_kib as f64 / 1024.0
        ));
    }
    let summary = Summary {
        connect: connect.to_string(),
        policy: policy_path.display().to_string(),
        guard: guard.map(|(name, _)| name),
        done: done_text,
        episodes_flown: seen.len() as u32,
        episodes: seen,
        companion: c,
        link,
        frames_sent: report.frames_sent,
        tlog_records: report.tlog_records,
        usage,
    };
    let interrupted = why.get() == Some(Stop::Signal) && done_text == "interrupted";
    Ok(Flown::Done {
        summary: Box::new(summary),
        interrupted,
    })
}
