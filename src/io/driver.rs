//! The driver loop: one sans-IO [`Endpoint`] (the companion or the SITL
//! vehicle), its links, its encoder and an optional .tlog.
//!
//! Each turn of the loop:
//!
//! 1. drain the endpoint: `poll_transmit()` → encode → every link (one frame
//!    per datagram) and the .tlog; `poll_event()` → the caller's callback;
//! 2. wait for the first of: bytes on any link, the endpoint's
//!    `poll_timeout()`, the watchdog, the periodic .tlog flush, the
//!    shutdown future;
//! 3. feed received bytes to that link's decoder (datagram mode for UDP) and
//!    every decoded message to `handle_message(Instant::now(), ..)`, each
//!    CRC-valid frame into the .tlog; call `handle_timeout(now)` when due.
//!
//! The loop ends when the endpoint is done (the companion after its
//! episodes or after a shutdown's disarm; the vehicle at once on shutdown),
//! or with an error when the watchdog fires. Stream backlogs and the .tlog
//! are flushed on every exit path.

use std::fs::File;
use std::future::{poll_fn, Future};
use std::pin::pin;
use std::task::Poll;
use std::time::{Duration, Instant, SystemTime};

use crate::companion::{Companion, Event};
use crate::mav::codec::{DecodeError, Decoder, Encoder, LinkStats};
use crate::mav::map::{Inbound, Outbound};
use crate::mav::proto::{CompanionMsg, Envelope, VehicleMsg};
use crate::mav::tlog::{unix_micros, TlogWriter};
use crate::vehicle::{Vehicle, VehicleEvent};

use super::link::{Link, Recv, TransportStats};
use super::IoError;

/// How often the .tlog is flushed while running (a killed process keeps all
/// but the last second).
pub const TLOG_FLUSH: Duration = Duration::from_secs(1);
/// Longest wait for stream backlogs at exit.
const FINAL_FLUSH: Duration = Duration::from_millis(200);
/// Receive buffer: the largest UDP datagram.
const RX_BUF: usize = 65_536;

/// A sans-IO MAVLink state machine the driver can run.
pub trait Endpoint {
    /// Messages it receives.
    type In: Inbound;
    /// Messages it sends.
    type Out: Outbound;
    /// What it reports.
    type Event;

    /// A message received at `now`.
    fn handle_message(&mut self, now: Instant, msg: Envelope<Self::In>);
    /// Timers due at `now`.
    fn handle_timeout(&mut self, now: Instant);
    /// The next message to send.
    fn poll_transmit(&mut self) -> Option<Self::Out>;
    /// The next event.
    fn poll_event(&mut self) -> Option<Self::Event>;
    /// When [`Self::handle_timeout`] is due.
    fn poll_timeout(&self) -> Option<Instant>;
    /// Begins a clean stop; true when the endpoint is finished at once.
    fn shutdown(&mut self, now: Instant) -> bool;
    /// True when the endpoint has nothing more to do.
    fn is_done(&self) -> bool;
    /// Messages accepted from the peer system so far (for the watchdog).
    fn peer_messages(&self) -> u64;
    /// True for the message that answers a received one (for the latency probe).
    fn is_answer(_msg: &Self::Out) -> bool {
        false
    }
}

impl Endpoint for Companion {
    type In = VehicleMsg;
    type Out = CompanionMsg;
    type Event = Event;

    fn handle_message(&mut self, now: Instant, msg: Envelope<VehicleMsg>) {
        Companion::handle_message(self, now, msg)
    }
    fn handle_timeout(&mut self, now: Instant) {
        Companion::handle_timeout(self, now)
    }
    fn poll_transmit(&mut self) -> Option<CompanionMsg> {
        Companion::poll_transmit(self)
    }
    fn poll_event(&mut self) -> Option<Event> {
        Companion::poll_event(self)
    }
    fn poll_timeout(&self) -> Option<Instant> {
        Companion::poll_timeout(self)
    }
    fn shutdown(&mut self, now: Instant) -> bool {
        Companion::shutdown(self, now);
        self.done().is_some()
    }
    fn is_done(&self) -> bool {
        self.done().is_some()
    }
    fn peer_messages(&self) -> u64 {
        self.stats().messages
    }
    fn is_answer(msg: &CompanionMsg) -> bool {
        matches!(msg, CompanionMsg::ActuatorControls { .. })
    }
}

impl Endpoint for Vehicle {
    type In = CompanionMsg;
    type Out = VehicleMsg;
    type Event = VehicleEvent;

    fn handle_message(&mut self, now: Instant, msg: Envelope<CompanionMsg>) {
        Vehicle::handle_message(self, now, msg)
    }
    fn handle_timeout(&mut self, now: Instant) {
        Vehicle::handle_timeout(self, now)
    }
    fn poll_transmit(&mut self) -> Option<VehicleMsg> {
        Vehicle::poll_transmit(self)
    }
    fn poll_event(&mut self) -> Option<VehicleEvent> {
        Vehicle::poll_event(self)
    }
    fn poll_timeout(&self) -> Option<Instant> {
        Vehicle::poll_timeout(self)
    }
    fn shutdown(&mut self, _now: Instant) -> bool {
        // A simulator has nothing to hand over: it stops at once.
        true
    }
    fn is_done(&self) -> bool {
        false
    }
    fn peer_messages(&self) -> u64 {
        self.stats().messages_received
    }
    fn is_answer(msg: &VehicleMsg) -> bool {
        // In lockstep a state sent while handling a control is its answer.
        matches!(msg, VehicleMsg::LocalPosition { .. })
    }
}

/// Settings of the driver loop.
#[derive(Clone, Debug, Default)]
pub struct DriverOptions {
    /// Fail with [`IoError::NoPeer`] when no message from the peer system
    /// has been accepted this long after start.
    pub peer_timeout: Option<Duration>,
    /// Fail with [`IoError::PeerSilent`] when the peer, once heard, sends
    /// nothing accepted for this long.
    pub silence_timeout: Option<Duration>,
    /// Record this many receive → answer latencies (see [`Driver::latencies`]),
    /// then shut down; 0 records none.
    pub latency_samples: usize,
}

/// Something the driver reports besides the endpoint's events.
#[derive(Debug)]
pub enum Note<'a, Ev> {
    /// An event of the endpoint.
    Event(Ev),
    /// A received candidate frame was refused (already counted in the link stats).
    Decode {
        /// Index of the link.
        link: usize,
        /// Why.
        error: &'a DecodeError,
    },
    /// A transport changed: connected, disconnected, peer learned, or a receive error.
    Link {
        /// Index of the link.
        link: usize,
        /// What happened.
        what: String,
    },
    /// A message the endpoint produced could not be encoded (not sent).
    Encode(String),
}

/// What a finished run leaves.
#[derive(Clone, Debug, serde::Serialize)]
pub struct DriverReport {
    /// Wall time of the run \[s\].
    pub wall_s: f64,
    /// MAVLink counters summed over the links.
    pub link: LinkStats,
    /// Transport counters per link.
    pub transports: Vec<TransportStats>,
    /// Frames encoded.
    pub frames_sent: u64,
    /// Messages that could not be encoded.
    pub encode_errors: u64,
    /// .tlog records written.
    pub tlog_records: u64,
    /// The shutdown future fired.
    pub interrupted: bool,
}

struct Slot<M> {
    link: Link,
    decoder: Decoder<M>,
}

/// One endpoint on its links.
pub struct Driver<E: Endpoint> {
    endpoint: E,
    slots: Vec<Slot<E::In>>,
    encoder: Encoder,
    tlog: Option<TlogWriter<File>>,
    opts: DriverOptions,
    tx_buf: Vec<u8>,
    rx_buf: Vec<u8>,
    latencies: Vec<Duration>,
    frames_sent: u64,
    encode_errors: u64,
    finished: bool,
    interrupted: bool,
}

/// Sums link counters field by field.
pub fn add_link_stats(into: &mut LinkStats, s: &LinkStats) {
    into.bytes += s.bytes;
    into.skipped_bytes += s.skipped_bytes;
    into.framed_bytes += s.framed_bytes;
    into.frames += s.frames;
    into.v1_frames += s.v1_frames;
    into.signed_frames += s.signed_frames;
    into.decoded += s.decoded;
    into.bad_crc += s.bad_crc;
    into.unknown_id += s.unknown_id;
    into.bad_flags += s.bad_flags;
    into.truncated += s.truncated;
    into.parse_errors += s.parse_errors;
    into.outside_profile += s.outside_profile;
    into.refused += s.refused;
    into.unsigned += s.unsigned;
    into.bad_signature += s.bad_signature;
    into.replayed += s.replayed;
    into.dropped += s.dropped;
    into.duplicate_seq += s.duplicate_seq;
    into.reordered_seq += s.reordered_seq;
}

impl<E: Endpoint> Driver<E> {
    /// A driver for `endpoint` on `links`, framing with `encoder`, recording
    /// into `tlog` if given.
    pub fn new(
        endpoint: E,
        encoder: Encoder,
        links: Vec<Link>,
        tlog: Option<TlogWriter<File>>,
        opts: DriverOptions,
    ) -> Self {
        Driver {
            endpoint,
            slots: links
                .into_iter()
                .map(|link| Slot {
                    link,
                    decoder: Decoder::new(),
                })
                .collect(),
            encoder,
            tlog,
            latencies: Vec::with_capacity(opts.latency_samples),
            opts,
            tx_buf: Vec::with_capacity(512),
            rx_buf: vec![0; RX_BUF],
            frames_sent: 0,
            encode_errors: 0,
            finished: false,
            interrupted: false,
        }
    }

    /// Refuses, on every link, each frame not signed with `key` (see
    /// [`crate::mav::signing::Verifier`]). Outgoing frames are signed by the
    /// encoder's [`crate::mav::signing::Signer`], set before the driver is made.
    pub fn require_signatures(&mut self, key: &crate::mav::signing::SigningKey) {
        for s in &mut self.slots {
            s.decoder
                .set_verifier(Some(crate::mav::signing::Verifier::new(key.clone())));
        }
    }

    /// The encoder.
    pub fn encoder(&self) -> &Encoder {
        &self.encoder
    }

    /// The endpoint.
    pub fn endpoint(&self) -> &E {
        &self.endpoint
    }

    /// The endpoint, mutably (e.g. to read out what it collected).
    pub fn endpoint_mut(&mut self) -> &mut E {
        &mut self.endpoint
    }

    /// The links.
    pub fn links(&self) -> impl Iterator<Item = &Link> {
        self.slots.iter().map(|s| &s.link)
    }

    /// MAVLink counters summed over the links.
    pub fn link_stats(&self) -> LinkStats {
        let mut sum = LinkStats::default();
        for s in &self.slots {
            add_link_stats(&mut sum, s.decoder.stats());
        }
        sum
    }

    /// Receive → answer latencies recorded so far: from the return of the
    /// receive call that delivered the datagram or chunk completing a
    /// message to the return of the send call of the answer it caused.
    pub fn latencies(&self) -> &[Duration] {
        &self.latencies
    }

    fn conns(&self) -> String {
        self.slots
            .iter()
            .map(|s| s.link.connection().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    }

    fn report(&self, started: Instant) -> DriverReport {
        DriverReport {
            wall_s: started.elapsed().as_secs_f64(),
            link: self.link_stats(),
            transports: self.slots.iter().map(|s| *s.link.stats()).collect(),
            frames_sent: self.frames_sent,
            encode_errors: self.encode_errors,
            tlog_records: self.tlog.as_ref().map_or(0, |t| t.records()),
            interrupted: self.interrupted,
        }
    }

    /// Sends what the endpoint queued and reports its events. Returns when
    /// the last answer's send call returned, if one was sent.
    fn pump(&mut self, on: &mut impl FnMut(Note<'_, E::Event>, &LinkStats)) -> Option<Instant> {
        let mut answered = None;
        while let Some(msg) = self.endpoint.poll_transmit() {
            self.tx_buf.clear();
            let unix_us = unix_micros(SystemTime::now());
            if let Err(e) = self.encoder.encode_at(unix_us, &msg, &mut self.tx_buf) {
                self.encode_errors += 1;
                on(Note::Encode(e.to_string()), &self.link_stats());
                continue;
            }
            self.frames_sent += 1;
            for s in &mut self.slots {
                s.link.send(&self.tx_buf);
            }
            if E::is_answer(&msg) {
                answered = Some(Instant::now());
            }
            if let Some(t) = &mut self.tlog {
                // The frame is whole by construction.
                let _ = t.write(unix_us, &self.tx_buf);
            }
        }
        if let Some(first) = self.endpoint.poll_event() {
            let stats = self.link_stats();
            on(Note::Event(first), &stats);
            while let Some(ev) = self.endpoint.poll_event() {
                on(Note::Event(ev), &stats);
            }
        }
        if self.endpoint.is_done() {
            self.finished = true;
        }
        answered
    }

    /// Decodes what link `i` delivered into `rx_buf[..n]`.
    fn receive(
        &mut self,
        i: usize,
        n: usize,
        datagram: bool,
        now: Instant,
        on: &mut impl FnMut(Note<'_, E::Event>, &LinkStats),
    ) {
        let slot = &mut self.slots[i];
        let frames_before = slot.decoder.stats().frames;
        if datagram {
            slot.decoder.push_datagram(&self.rx_buf[..n]);
        } else {
            slot.decoder.push(&self.rx_buf[..n]);
        }
        while let Some(r) = slot.decoder.next() {
            if let (Some(t), Some(frame)) = (&mut self.tlog, slot.decoder.last_frame()) {
                let _ = t.write(unix_micros(SystemTime::now()), frame);
            }
            match r {
                Ok(env) => self.endpoint.handle_message(now, env),
                Err(error) => {
                    let stats = slot.decoder.stats().clone();
                    on(
                        Note::Decode {
                            link: i,
                            error: &error,
                        },
                        &stats,
                    )
                }
            }
        }
        if datagram
            && slot.decoder.stats().frames > frames_before
            && slot.link.frames_from_last_source(now)
        {
            let what = format!(
                "peer {}",
                slot.link.peer().unwrap_or_else(|| "?".to_string())
            );
            on(Note::Link { link: i, what }, &slot.decoder.stats().clone());
        }
    }

    /// Runs until the endpoint is done, the watchdog fires, or (after
    /// `shutdown` resolves) the endpoint has stopped cleanly. May be called
    /// again after it returned, once the endpoint has work again (e.g. a
    /// companion restarted for the next rollout): the links, counters and
    /// .tlog carry over.
    pub async fn run(
        &mut self,
        shutdown: impl Future<Output = ()>,
        mut on: impl FnMut(Note<'_, E::Event>, &LinkStats),
    ) -> Result<DriverReport, IoError> {
        self.finished = false;
        self.interrupted = false;
        let started = Instant::now();
        let result = self.run_inner(started, shutdown, &mut on).await;
        // Whatever happened, hand over what is buffered.
        let _ = tokio::time::timeout(
            FINAL_FLUSH,
            poll_fn(|cx| {
                let mut all = true;
                for s in &mut self.slots {
                    all &= s.link.poll_flush(cx).is_ready();
                }
                if all {
                    Poll::Ready(())
                } else {
                    Poll::Pending
                }
            }),
        )
        .await;
        let flushed = match &mut self.tlog {
            Some(t) => t.flush().map_err(IoError::from),
            None => Ok(()),
        };
        result?;
        flushed?;
        Ok(self.report(started))
    }

    async fn run_inner(
        &mut self,
        started: Instant,
        shutdown: impl Future<Output = ()>,
        on: &mut impl FnMut(Note<'_, E::Event>, &LinkStats),
    ) -> Result<(), IoError> {
        let mut shutdown = pin!(shutdown);
        let mut shutdown_fired = false;
        let mut next_flush = started + TLOG_FLUSH;
        let mut peer_count = self.endpoint.peer_messages();
        let mut last_peer = started;
        // Timers start from the first time the endpoint is given.
        self.endpoint.handle_timeout(started);
        loop {
            let _ = self.pump(on);
            if self.finished {
                return Ok(());
            }
            let now = Instant::now();
            // Watchdog.
            let count = self.endpoint.peer_messages();
            if count != peer_count {
                peer_count = count;
                last_peer = now;
            }
            let mut deadline = next_flush;
            if count == 0 {
                if let Some(t) = self.opts.peer_timeout {
                    if now >= started + t {
                        let l = self.link_stats();
                        let detail = if l.bytes == 0 {
                            "nothing received".to_string()
                        } else {
                            format!(
                                "{} bytes, {} valid frames, none from the vehicle system",
                                l.bytes, l.frames
                            )
                        };
                        return Err(IoError::NoPeer {
                            conn: self.conns(),
                            after: t,
                            detail,
                        });
                    }
                    deadline = deadline.min(started + t);
                }
            } else if let Some(t) = self.opts.silence_timeout {
                if now >= last_peer + t {
                    return Err(IoError::PeerSilent {
                        conn: self.conns(),
                        after: t,
                    });
                }
                deadline = deadline.min(last_peer + t);
            }
            if let Some(t) = self.endpoint.poll_timeout() {
                deadline = deadline.min(t);
            }

            let sleep = pin!(tokio::time::sleep_until(deadline.into()));
            let mut sleep = sleep;
            let slots = &mut self.slots;
            let buf = &mut self.rx_buf;
            let shut = &mut shutdown;
            let fired = shutdown_fired;
            let wake = poll_fn(|cx| {
                if !fired && shut.as_mut().poll(cx).is_ready() {
                    return Poll::Ready(Wake::Shutdown);
                }
                for (i, s) in slots.iter_mut().enumerate() {
                    let _ = s.link.poll_flush(cx);
                    if let Poll::Ready(r) = s.link.poll_recv(cx, buf) {
                        return Poll::Ready(Wake::Recv(i, r));
                    }
                }
                if sleep.as_mut().poll(cx).is_ready() {
                    return Poll::Ready(Wake::Timer);
                }
                Poll::Pending
            })
            .await;
            let now = Instant::now();
            match wake {
                Wake::Shutdown => {
                    shutdown_fired = true;
                    self.interrupted = true;
                    if self.endpoint.shutdown(now) {
                        self.finished = true;
                    }
                }
                Wake::Recv(i, Recv::Datagram(n)) => {
                    self.receive(i, n, true, now, on);
                    self.answer(now, on);
                }
                Wake::Recv(i, Recv::Bytes(n)) => {
                    self.receive(i, n, false, now, on);
                    self.answer(now, on);
                }
                Wake::Recv(i, Recv::Connected(peer)) => on(
                    Note::Link {
                        link: i,
                        what: format!("connected to {peer}"),
                    },
                    &self.link_stats(),
                ),
                Wake::Recv(i, Recv::Disconnected(why)) => on(
                    Note::Link {
                        link: i,
                        what: format!("disconnected: {why}"),
                    },
                    &self.link_stats(),
                ),
                Wake::Recv(i, Recv::Transient(why)) => {
                    on(Note::Link { link: i, what: why }, &self.link_stats())
                }
                Wake::Timer => {}
            }
            if self.endpoint.poll_timeout().is_some_and(|t| now >= t) {
                self.endpoint.handle_timeout(now);
            }
            if now >= next_flush {
                if let Some(t) = &mut self.tlog {
                    t.flush()?;
                }
                next_flush = now + TLOG_FLUSH;
            }
        }
    }

    /// Sends the answers to what was just received, timing them for the probe.
    fn answer(&mut self, rx: Instant, on: &mut impl FnMut(Note<'_, E::Event>, &LinkStats)) {
        if let Some(sent) = self.pump(on) {
            if self.latencies.len() < self.opts.latency_samples {
                self.latencies.push(sent.saturating_duration_since(rx));
                if self.latencies.len() == self.opts.latency_samples
                    && self.endpoint.shutdown(Instant::now())
                {
                    self.finished = true;
                }
            }
        }
    }
}

enum Wake {
    Shutdown,
    Recv(usize, Recv),
    Timer,
}

#[cfg(test)]
mod tests;
