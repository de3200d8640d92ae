//! On-site adaptation over MAVLink: the driver that carries out a
//! [`Session`]'s orders on a companion link (`metafly adapt` without
//! `--offline`; its offline twin is [`crate::learn::adapt::drive_offline`]).
//!
//! Per order: fly the sampler in OFFBOARD until the budget of transitions
//! is in ([`Collector`]); hand back to AUTO and compute the inner step on a
//! blocking thread while the link stays served (the watchdog and Ctrl-C
//! keep working); let the vehicle finish its episode on its own controller,
//! then fly one evaluation episode ([`Scorer`]). What the caller prints
//! comes out as [`Report`]s.

use std::cell::{Cell, RefCell};
use std::time::{Duration, Instant};

use crate::companion::score::Scorer;
use crate::companion::{Companion, CompanionConfig, ConfigError, Event, HandBack, Pilot};
use crate::io::signing::{
    companion_driver, LinkSigning, SigningSetupError, TimestampFileError, TimestampKeeper,
};
use crate::io::{Connection, Driver, IoError, Link, Note, Shutdown};
use crate::learn::adapt::{AdaptError, Collector, InnerStepReport, Order, Segment, Session};
use crate::learn::eval::EpisodeOutcome;
use crate::mav::proto::AckResult;
use crate::mav::tlog::TlogWriter;
use crate::mav::LinkStats;
use crate::policy::HistorySpec;

/// Everything the online driver needs, validated by its caller.
pub struct OnlineConfig {
    /// Where the vehicle is.
    pub connect: Connection,
    /// The companion's configuration (episodes unbounded, step events on).
    pub companion: CompanionConfig,
    /// MAVLink 2 signing, if asked.
    pub signing: Option<LinkSigning>,
    /// Every frame both ways, if asked.
    pub tlog: Option<TlogWriter<std::fs::File>>,
    /// Give up when no vehicle is heard for this long.
    pub timeout: Duration,
    /// No status lines.
    pub quiet: bool,
    /// The history layout of the adapted policy (what collection records).
    pub history: HistorySpec,
}

/// What the driver has to say, in order.
pub enum Report<'a> {
    /// A line about the link or the vehicle.
    Line(String),
    /// A flight for learning begins.
    Flying,
    /// An inner step is computing.
    Computing,
    /// An inner step is done.
    Stepped(&'a InnerStepReport),
    /// The evaluation flights begin.
    Evaluating,
}

/// Why the online session stopped before its end.
#[derive(Debug)]
pub enum Stopped {
    /// Ctrl-C or SIGTERM.
    Interrupted,
    /// No vehicle heard, or it went silent.
    LinkLost(IoError),
}

/// An early stop and how far the session had come.
#[derive(Debug)]
pub struct Early {
    /// Why.
    pub why: Stopped,
    /// Inner steps done.
    pub steps_done: usize,
    /// Transitions collected, including a flight cut short.
    pub pairs: u64,
}

/// Why the online session could not start or go on.
#[derive(Debug, thiserror::Error)]
pub enum OnlineError {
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
    /// The learner failed.
    #[error(transparent)]
    Adapt(#[from] AdaptError),
    /// The session and its driver disagree on what comes next.
    #[error("{0}")]
    Sequence(&'static str),
}

/// How a driver run ended.
enum Ended {
    /// The phase's goal was met.
    Done,
    Interrupted,
    LinkLost(IoError),
}

impl Ended {
    fn early(self, session: &Session, extra_pairs: u64) -> Option<Early> {
        let why = match self {
            Ended::Done => return None,
            Ended::Interrupted => Stopped::Interrupted,
            Ended::LinkLost(e) => Stopped::LinkLost(e),
        };
        Some(Early {
            why,
            steps_done: session.reports().len(),
            pairs: session.pairs() + extra_pairs,
        })
    }
}

/// The companion on its link, flying a session's orders.
pub struct Online {
    driver: Driver<Companion>,
    /// The signing timestamp file's keeper, with a timestamp file.
    keeper: Option<TimestampKeeper>,
    shutdown: Shutdown,
    quiet: bool,
    history: HistorySpec,
    trips: u64,
    warn: fn(TimestampFileError),
    /// The first order, already installed in the companion.
    first_budget: Option<usize>,
}

/// The line an event is worth, if any.
fn event_line(e: &Event, link: &LinkStats, quiet: bool) -> Option<String> {
    Some(match e {
        Event::Status(s) if !quiet => s.line(Some(link)),
        Event::VehicleFound { sysid, compid } => format!("vehicle {sysid}:{compid} heard"),
        Event::CommandAck { command, result } if *result != AckResult::Accepted => {
            format!("vehicle refused command {command}: {result:?}")
        }
        Event::HandedBack(HandBack::Envelope(t)) => {
            format!("safety envelope: {t}: control handed back to AUTO")
        }
        Event::ControlResumed => "safety envelope: control taken again".into(),
        Event::LinkLost => "link lost: no fresh state".into(),
        Event::LinkRestored => "link restored".into(),
        _ => return None,
    })
}

impl Online {
    /// Opens the link and starts the companion on the session's first
    /// flight; `opened` hears the link's local address (for a start-up
    /// line) before anything is sent. `warn` hears the signing timestamp
    /// keeper's first failure. Must run inside a tokio runtime.
    pub async fn open(
        cfg: OnlineConfig,
        session: &mut Session,
        opened: impl FnOnce(Option<std::net::SocketAddr>),
        warn: fn(TimestampFileError),
    ) -> Result<Online, OnlineError> {
        // The companion starts out flying the first inner step's sampler.
        let Some(Order::Collect {
            sampler, budget, ..
        }) = session.poll()
        else {
            return Err(OnlineError::Sequence(
                "an adaptation session starts with a flight",
            ));
        };
        let own_sysid = cfg.companion.vehicle_sysid.unwrap_or(1);
        let companion = Companion::new(cfg.companion, sampler).map_err(OnlineError::Companion)?;
        let link = Link::open(&cfg.connect).await?;
        opened(link.local_addr());
        let (driver, keeper) = companion_driver(
            companion,
            own_sysid,
            cfg.signing.as_ref(),
            link,
            cfg.tlog,
            cfg.timeout,
        )?;
        Ok(Online {
            driver,
            keeper,
            shutdown: Shutdown::on_signals(),
            quiet: cfg.quiet,
            history: cfg.history,
            trips: 0,
            warn,
            first_budget: Some(budget),
        })
    }

    /// Safety-envelope hand-backs so far.
    pub fn envelope_trips(&self) -> u64 {
        self.trips
    }

    /// The link's counters.
    pub fn link_stats(&self) -> LinkStats {
        self.driver.link_stats()
    }

    /// Runs the driver until `goal` resolves or `handle` (which sees every
    /// event) returns true — then the companion hands back and stops — or
    /// a signal, or a link failure.
    async fn run(
        &mut self,
        say: &mut dyn FnMut(Report<'_>),
        goal: impl std::future::Future<Output = ()>,
        mut handle: impl FnMut(&Event) -> bool,
    ) -> Result<Ended, OnlineError> {
        let reached = tokio::sync::Notify::new();
        let reached_flag = Cell::new(false);
        let quiet = self.quiet;
        let trips = Cell::new(0u64);
        let on = |n: Note<'_, Event>, link: &LinkStats| {
            let Note::Event(e) = n else {
                if let Note::Link { what, .. } = n {
                    say(Report::Line(format!("link: {what}")));
                }
                return;
            };
            if matches!(e, Event::HandedBack(HandBack::Envelope(_))) {
                trips.set(trips.get() + 1);
            }
            if let Some(line) = event_line(&e, link, quiet) {
                say(Report::Line(line));
            }
            if handle(&e) && !reached_flag.get() {
                reached_flag.set(true);
                reached.notify_one();
            }
        };
        let shutdown = self.shutdown.clone();
        let stop = async {
            tokio::select! {
                _ = shutdown.wait() => {}
                _ = goal => {}
                _ = reached.notified() => {}
            }
        };
        let warn = self.warn;
        let r = match self.keeper.as_mut() {
            // The timestamp reservation is renewed while frames are signed.
            Some(k) => tokio::select! {
                r = self.driver.run(stop, on) => r,
                _ = k.keep(warn) => unreachable!("keep never returns"),
            },
            None => self.driver.run(stop, on).await,
        };
        self.trips += trips.get();
        match r {
            Err(e @ (IoError::NoPeer { .. } | IoError::PeerSilent { .. })) => {
                Ok(Ended::LinkLost(e))
            }
            Err(e) => Err(e.into()),
            Ok(_) if self.shutdown.fired() => Ok(Ended::Interrupted),
            Ok(_) => Ok(Ended::Done),
        }
    }

    fn restart(&mut self, pilot: Pilot) {
        self.driver.endpoint_mut().restart(Instant::now(), pilot);
    }

    /// Lets the vehicle finish its episode on its own controller.
    async fn wait_disarmed(
        &mut self,
        say: &mut dyn FnMut(Report<'_>),
    ) -> Result<Ended, OnlineError> {
        self.restart(Pilot::Vehicle { arm: false });
        if self.driver.endpoint().status().armed != Some(true) {
            return Ok(Ended::Done);
        }
        self.run(say, std::future::pending(), |e| {
            matches!(e, Event::VehicleMode { armed: false, .. })
        })
        .await
    }

    /// Flies the installed sampler until `budget` transitions are in:
    /// the segments, or how the run ended early and what it had collected.
    async fn collect(
        &mut self,
        say: &mut dyn FnMut(Report<'_>),
        budget: usize,
    ) -> Result<Result<Vec<Segment>, (Ended, u64)>, OnlineError> {
        let mut c = Collector::with_history(budget, self.history);
        let ended = self
            .run(say, std::future::pending(), |e| {
                c.on_event(e);
                c.full()
            })
            .await?;
        Ok(match ended {
            Ended::Done => Ok(c.take()),
            other => Err((other, c.steps as u64)),
        })
    }

    /// Flies, learns while the vehicle holds on its own controller, flies
    /// again, then evaluates, until the session is done: `None` then, else
    /// how and where it stopped early.
    pub async fn adapt(
        &mut self,
        session: &mut Session,
        say: &mut dyn FnMut(Report<'_>),
    ) -> Result<Option<Early>, OnlineError> {
        let mut flight_budget = self.first_budget.take();
        loop {
            if let Some(budget) = flight_budget.take() {
                say(Report::Flying);
                match self.collect(say, budget).await? {
                    Ok(segments) => session.collected(segments),
                    Err((why, n)) => return Ok(why.early(session, n)),
                }
                continue;
            }
            let Some(order) = session.poll() else {
                return Err(OnlineError::Sequence(
                    "the adaptation session waits for an answer it was not given",
                ));
            };
            match order {
                Order::Collect {
                    sampler, budget, ..
                } => {
                    self.driver.endpoint_mut().set_policy(sampler);
                    self.restart(Pilot::Policy);
                    flight_budget = Some(budget);
                }
                Order::Compute(work) => {
                    say(Report::Computing);
                    let job = tokio::task::spawn_blocking(move || work.run());
                    self.restart(Pilot::Vehicle { arm: false });
                    let result = RefCell::new(None);
                    let goal = async {
                        if let Ok(c) = job.await {
                            *result.borrow_mut() = Some(c);
                        }
                    };
                    let ended = self.run(say, goal, |_| false).await?;
                    if let Some(early) = ended.early(session, 0) {
                        return Ok(Some(early));
                    }
                    let Some(c) = result.into_inner() else {
                        return Err(OnlineError::Sequence(
                            "the adaptation thread ended without a result",
                        ));
                    };
                    say(Report::Stepped(session.computed(c)?));
                }
                Order::Evaluate { flight, policy, .. } => {
                    if flight == 0 {
                        say(Report::Evaluating);
                    }
                    // The vehicle finishes its episode on its own controller
                    // before a new one starts under ours.
                    let ended = self.wait_disarmed(say).await?;
                    if let Some(early) = ended.early(session, 0) {
                        return Ok(Some(early));
                    }
                    self.driver.endpoint_mut().set_policy(policy);
                    self.restart(Pilot::Policy);
                    let mut sc = Scorer::default();
                    let ended = self
                        .run(say, std::future::pending(), |e| {
                            sc.on_event(e);
                            !sc.outcomes.is_empty()
                        })
                        .await?;
                    if let Some(early) = ended.early(session, 0) {
                        return Ok(Some(early));
                    }
                    let o = EpisodeOutcome {
                        seed: (flight / 2) as u64,
                        ..sc.outcomes[0]
                    };
                    session.evaluated(o, sc.steps);
                }
                Order::Done => break,
            }
        }
        if self.shutdown.fired() {
            return Ok(Ended::Interrupted.early(session, 0));
        }
        Ok(None)
    }

    /// Leaves the vehicle to its own controller (one last run of the link).
    pub async fn release(&mut self, say: &mut dyn FnMut(Report<'_>)) {
        self.restart(Pilot::Vehicle { arm: false });
        let _ = self.run(say, async {}, |_| false).await;
    }

    /// Stores the last signing timestamp used, with a timestamp file.
    pub fn finish(mut self) -> Result<(), OnlineError> {
        if let Some(k) = self.keeper.take() {
            k.finish()?;
        }
        Ok(())
    }
}
