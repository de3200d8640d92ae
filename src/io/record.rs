//! `metafly record` at the I/O edge: the vehicle's own controller flies
//! (AUTO) while the companion pairs each state with the thrust commanded
//! during it ([`crate::companion::record::Recorder`]) and streams the pairs
//! into a demonstrations file, until the duration is over, enough pairs
//! are in or a signal stops it. Lines for the operator go to the caller.

use std::cell::{Cell, RefCell};
use std::path::PathBuf;
use std::rc::Rc;
use std::time::Duration;

use crate::companion::record::{RecordedEpisode, Recorder};
use crate::companion::{Companion, CompanionConfig, CompanionStats, ConfigError, Event};
use crate::io::shutdown::{stop_signal, Stop};
use crate::io::signing::{
    companion_driver, with_keeper, LinkSigning, SigningSetupError, TimestampFileError,
};
use crate::io::{Connection, IoError, Link, Note};
use crate::learn::demos::{DemoError, DemoPair, DemoWriter};
use crate::mav::proto::AckResult;
use crate::mav::tlog::TlogWriter;
use crate::mav::LinkStats;
use crate::policy::Policy;
use crate::sim::{Action, Obs};

/// Everything a recording needs, validated by its caller.
pub struct RecordConfig {
    /// Where the vehicle is.
    pub connect: Connection,
    /// The demonstrations file (for the lines and the summary).
    pub out: PathBuf,
    /// The companion's configuration (the vehicle flies itself).
    pub companion: CompanionConfig,
    /// Record for this long, or else until `pairs` are in.
    pub duration: Option<Duration>,
    /// Record until this many pairs are in.
    pub pairs: Option<usize>,
    /// Every frame both ways, if asked.
    pub tlog: Option<TlogWriter<std::fs::File>>,
    /// Give up when no vehicle is heard for this long.
    pub timeout: Duration,
    /// No status lines.
    pub quiet: bool,
    /// MAVLink 2 signing, if asked.
    pub signing: Option<LinkSigning>,
}

/// Why a recording could not start, go on or be written.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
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
    /// A pair could not be written.
    #[error("writing {path}")]
    Write {
        /// The demonstrations file.
        path: String,
        /// Why.
        source: DemoError,
    },
    /// Nothing was recorded.
    #[error("no demonstration pairs were recorded (did the vehicle fly AUTO?); nothing written")]
    Empty,
    /// The file could not be put in place.
    #[error(transparent)]
    Finish(DemoError),
}

/// The summary of a recording (`metafly record --json`).
#[derive(Debug, serde::Serialize)]
pub struct Summary {
    /// The file written.
    pub out: String,
    /// Pairs written.
    pub pairs: usize,
    /// The episodes recorded.
    pub episodes: Vec<RecordedEpisode>,
    /// `done` or `interrupted`.
    pub stopped: &'static str,
    /// Transitions outside AUTO flight, not recorded.
    pub skipped_transitions: u64,
    /// The companion's counters.
    pub companion: CompanionStats,
    /// The link's counters.
    pub link: LinkStats,
}

/// How a recording ended.
#[derive(Debug)]
pub enum Recorded {
    /// The vehicle went silent (or was never heard): nothing is written.
    LinkLost {
        /// Why.
        error: IoError,
        /// Pairs recorded and dropped.
        pairs: usize,
    },
    /// Written.
    Done(Box<Summary>),
}

/// Hover; the companion never consults it while the vehicle flies itself,
/// but it needs a policy to exist.
struct NotFlown;

impl Policy for NotFlown {
    fn act(&mut self, _: &Obs) -> Action {
        [0.0, 0.0]
    }
}

/// Records into `writer`; every line for the operator goes to `say`, in
/// order, and the signing timestamp keeper's first failure to `warn`.
/// Must run inside a tokio runtime.
pub async fn record(
    cfg: RecordConfig,
    writer: DemoWriter,
    say: &mut dyn FnMut(String),
    warn: fn(TimestampFileError),
) -> Result<Recorded, RecordError> {
    let RecordConfig {
        connect,
        out,
        companion: ccfg,
        duration,
        pairs: want,
        tlog,
        timeout,
        quiet,
        signing,
    } = cfg;
    let own_sysid = ccfg.vehicle_sysid.unwrap_or(1);
    let companion = Companion::new(ccfg, Box::new(NotFlown)).map_err(RecordError::Companion)?;
    let link = Link::open(&connect).await?;
    let bound = link
        .local_addr()
        .map_or(String::new(), |l| format!(" (local {l})"));
    let until = match (duration, want) {
        (Some(d), _) => format!("{:.1} s", d.as_secs_f64()),
        (None, n) => format!("{} pairs", n.unwrap_or(0)),
    };
    say(format!(
        "metafly record: {connect}{bound}, AUTO flies, recording {until} into {}{}",
        out.display(),
        LinkSigning::describe(signing.as_ref())
    ));
    let (mut driver, keeper) =
        companion_driver(companion, own_sysid, signing.as_ref(), link, tlog, timeout)?;
    let why = Rc::new(Cell::new(None));
    let enough = Rc::new(tokio::sync::Notify::new());
    let writer = RefCell::new(Some(writer));
    let write_error: RefCell<Option<DemoError>> = RefCell::new(None);
    let mut rec = Recorder::default();
    let push = |pairs: Vec<DemoPair>| {
        let mut w = writer.borrow_mut();
        for p in &pairs {
            if let Some(wr) = w.as_mut() {
                if want.is_some_and(|n| wr.len() >= n) {
                    break;
                }
                if let Err(e) = wr.push(p) {
                    write_error.borrow_mut().get_or_insert(e);
                }
            }
        }
    };
    let result = {
        let on = |n: Note<'_, Event>, link: &LinkStats| {
            let Note::Event(e) = n else {
                if let Note::Link { what, .. } = n {
                    say(format!("link: {what}"));
                }
                return;
            };
            match &e {
                Event::Status(s) if !quiet => {
                    say(format!("{}  pairs {}", s.line(Some(link)), rec.pairs()))
                }
                Event::VehicleFound { sysid, compid } => {
                    say(format!("vehicle {sysid}:{compid} heard"))
                }
                Event::VehicleMode { armed, mode, .. } => say(format!(
                    "vehicle: {}{}",
                    mode.map_or("?".into(), |m| format!("{m:?}").to_uppercase()),
                    if *armed { " ARMED" } else { " disarmed" }
                )),
                Event::CommandAck { command, result } if *result != AckResult::Accepted => {
                    say(format!("vehicle refused command {command}: {result:?}"))
                }
                Event::EpisodeEnded(n) => say(format!("episode {n} ended")),
                Event::LinkLost => say("link lost: no fresh state".into()),
                Event::LinkRestored => say("link restored".into()),
                _ => {}
            }
            let done_before = rec.episodes.len();
            push(rec.on_event(&e));
            if rec.episodes.len() > done_before {
                if let Some(ep) = rec.episodes.last() {
                    say(format!(
                        "recorded episode {}: {} pairs, return {:.1}{}",
                        ep.episode,
                        ep.pairs,
                        ep.r#return,
                        if ep.failed { " (failed)" } else { "" }
                    ));
                }
            }
            if want.is_some_and(|n| rec.pairs() >= n) {
                enough.notify_one();
            }
        };
        let stop = async {
            tokio::select! {
                _ = stop_signal(duration, why.clone()) => {}
                _ = enough.notified() => why.set(Some(Stop::Duration)),
            }
        };
        with_keeper(keeper, warn, driver.run(stop, on)).await?
    };
    let tail = rec.finish();
    push(tail);
    let c = *driver.endpoint().stats();
    let link = driver.link_stats();
    let result = match result {
        Err(e @ (IoError::NoPeer { .. } | IoError::PeerSilent { .. })) => {
            let pairs = rec.pairs();
            return Ok(Recorded::LinkLost { error: e, pairs });
        }
        r => r,
    };
    result?;
    if let Some(source) = write_error.into_inner() {
        let path = out.display().to_string();
        return Err(RecordError::Write { path, source });
    }
    let w = writer.into_inner().expect("the writer is only taken here");
    let pairs = w.len();
    if w.is_empty() {
        return Err(RecordError::Empty);
    }
    let path = w.finish().map_err(RecordError::Finish)?;
    let stopped = match why.get() {
        Some(Stop::Signal) => "interrupted",
        _ => "done",
    };
    say(format!(
        "{stopped}: {pairs} pairs in {} episodes written to {} (skipped {} transitions outside AUTO flight)",
        rec.episodes.len(),
        path.display(),
        rec.skipped
    ));
    Ok(Recorded::Done(Box::new(Summary {
        out: path.display().to_string(),
        pairs,
        skipped_transitions: rec.skipped,
        episodes: rec.episodes,
        stopped,
        companion: c,
        link,
    })))
}
