//! The companion state machine: messages and time in, setpoints, commands
//! and events out. Time is only ever the `now` argument.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use crate::frames::{action_to_thrust, target_to_env, thrust_to_pwm, NedState, PX_PER_M};
use crate::mav::proto::{AckResult, CompanionMsg, Envelope, Mode, VehicleMsg};
use crate::policy::Policy;
use crate::sim::obs::observe;

use super::config::{CompanionConfig, ConfigError, OnShutdown, Pilot};
use super::events::{CompanionStats, DoneReason, Event, HandBack, Request, Status, Step};
use super::timers::{next_tick, Timer, Timers};

/// How often a disarm is repeated during shutdown.
const DISARM_REPEAT: Duration = Duration::from_millis(200);

/// An envelope hand-back in force.
#[derive(Clone, Copy, Debug)]
struct Trip {
    at: Instant,
}

/// A state being assembled.
#[derive(Clone, Copy, Debug)]
struct Pending {
    time_boot_ms: u32,
    first_rx: Instant,
    /// (pitch, pitch rate).
    attitude: Option<(f32, f32)>,
    /// (x, z, vx, vz).
    position: Option<(f32, f32, f32, f32)>,
}

/// The newest complete state.
#[derive(Clone, Debug)]
struct Newest {
    time_boot_ms: u32,
    /// When it was last completed or answered.
    at: Instant,
    /// Its answer, if it got one.
    setpoint: Option<CompanionMsg>,
    /// The vehicle's arming or mode changed since: in lockstep that is
    /// when it re-sends its current state (its reading 7), so the next
    /// copy is answered again at once instead of after `reanswer_after`.
    pacing_changed: bool,
}

/// A shutdown in progress; its grace and repeat deadlines are
/// [`Timer::ShutdownGrace`] and [`Timer::ShutdownRepeat`].
#[derive(Clone, Copy, Debug)]
struct Shutdown {
    /// Handing back to AUTO rather than disarming.
    hand_back: bool,
}

/// What the vehicle has told about itself.
#[derive(Clone, Debug, Default)]
struct VehicleView {
    /// System id: the configured one, else the first heard.
    sysid: Option<u8>,
    /// Anything has been heard from that system.
    heard: bool,
    /// Per the last heartbeat; `None` before the first.
    armed: Option<bool>,
    mode: Option<Mode>,
    custom_mode: u32,
    /// Its POSITION_TARGET_LOCAL_NED (x north, z down) \[m\].
    target: Option<[f32; 2]>,
}

/// The vehicle's states as they arrive: assembly, order and freshness.
#[derive(Clone, Debug, Default)]
struct States {
    pending: Option<Pending>,
    newest: Option<Newest>,
    /// A complete state has been received: until then nothing but
    /// heartbeats may go out.
    seen: bool,
    /// The newest state is older than `stale_after`.
    stale: bool,
    /// The newest state's (x north, z down) \[m\].
    position: Option<[f64; 2]>,
    /// The last SERVO_OUTPUT_RAW servo1/servo2 \[µs\].
    servo: Option<[u16; 2]>,
}

/// Episodes, as the vehicle's arming shows them.
#[derive(Clone, Copy, Debug, Default)]
struct Episodes {
    /// Armed since the last disarm seen after the first state.
    running: bool,
    started: u32,
    ended: u32,
}

/// Who flies, and whether the motors do what the policy says.
#[derive(Clone, Copy, Debug)]
struct Control {
    pilot: Pilot,
    /// An envelope hand-back in force.
    trip: Option<Trip>,
    /// The motors follow our setpoints: the last SERVO_OUTPUT_RAW showed the
    /// thrust we sent for the state before it.
    following: bool,
}

/// What was done on the last states, to tell whether the motors followed
/// and whether the policy's history is still this flight's past.
#[derive(Clone, Copy, Debug, Default)]
struct History {
    /// The last two complete states: time stamp and the thrust sent for it.
    answered: [Option<(u32, Option<[f32; 2]>)>; 2],
    /// `time_boot_ms` of the state the policy last acted on, while its
    /// history is this flight's continuous past; `None` after anything that
    /// breaks that (see [`HISTORY_GAP_MS`]).
    policy_step: Option<u32>,
}

/// The companion state machine.
pub struct Companion {
    cfg: CompanionConfig,
    policy: Box<dyn Policy>,
    tx: VecDeque<CompanionMsg>,
    events: VecDeque<Event>,
    timers: Timers,
    vehicle: VehicleView,
    states: States,
    episodes: Episodes,
    control: Control,
    history: History,
    shutdown: Option<Shutdown>,
    done: Option<DoneReason>,
    stats: CompanionStats,
}

/// A state more than this after the one the policy last acted on \[ms\]
/// (two 60 Hz periods and some jitter) means states were lost: the policy's
/// history is reset rather than read across the gap, as it is at a new
/// episode, a mode or arming change, a lost link and whenever the policy did
/// not fly a state (envelope, AUTO). A state not newer than that one is a
/// duplicate or out of order and resets it too.
pub const HISTORY_GAP_MS: u32 = 40;

impl Companion {
    /// A companion flying `policy`. The first HEARTBEAT is queued at once;
    /// the driver then calls [`Self::handle_timeout`] with the current time
    /// (timers start from the first time the companion is given).
    pub fn new(config: CompanionConfig, policy: Box<dyn Policy>) -> Result<Self, ConfigError> {
        config.validate()?;
        let mut c = Companion {
            vehicle: VehicleView {
                sysid: config.vehicle_sysid,
                ..VehicleView::default()
            },
            control: Control {
                pilot: config.pilot,
                trip: None,
                following: false,
            },
            history: History::default(),
            cfg: config,
            policy,
            tx: VecDeque::new(),
            events: VecDeque::new(),
            timers: Timers::default(),
            states: States::default(),
            episodes: Episodes::default(),
            shutdown: None,
            done: None,
            stats: CompanionStats::default(),
        };
        c.send(CompanionMsg::Heartbeat);
        Ok(c)
    }

    /// The settings.
    pub fn config(&self) -> &CompanionConfig {
        &self.cfg
    }

    /// The counters.
    pub fn stats(&self) -> &CompanionStats {
        &self.stats
    }

    /// The vehicle's system id, once known.
    pub fn vehicle_sysid(&self) -> Option<u8> {
        self.vehicle.sysid
    }

    /// Whether anything has been heard from the vehicle system.
    pub fn heard_vehicle(&self) -> bool {
        self.vehicle.heard
    }

    /// Whether a state has been received.
    pub fn has_state(&self) -> bool {
        self.states.seen
    }

    /// Why the companion is done, once it is.
    pub fn done(&self) -> Option<DoneReason> {
        self.done
    }

    /// Who flies now.
    pub fn pilot(&self) -> Pilot {
        self.control.pilot
    }

    /// True while the policy flies: [`Pilot::Policy`] and no envelope
    /// hand-back in force.
    pub fn policy_flies(&self) -> bool {
        self.control.pilot == Pilot::Policy && self.control.trip.is_none()
    }

    /// Replaces the policy (e.g. after an adaptation step, between rollouts).
    pub fn set_policy(&mut self, policy: Box<dyn Policy>) {
        self.policy = policy;
    }

    /// Changes who flies from `now` on. Handing over to the vehicle requests
    /// AUTO at once if the vehicle is armed in another mode; handing over to
    /// the policy requests OFFBOARD (and arming) at once.
    pub fn set_pilot(&mut self, now: Instant, pilot: Pilot) {
        self.clock(now);
        if pilot != self.control.pilot {
            self.control.pilot = pilot;
            self.control.following = false;
            self.timers.clear(Timer::Retry);
            if matches!(pilot, Pilot::Vehicle { .. }) {
                self.control.trip = None;
            }
        }
        self.drive(now);
    }

    /// Makes a companion that is done (after its episodes or a shutdown)
    /// active again with `pilot`, keeping its link state and counters, so a
    /// driver can run it once more (e.g. the next rollout of an adaptation).
    pub fn restart(&mut self, now: Instant, pilot: Pilot) {
        self.done = None;
        self.stop_shutdown();
        self.control.trip = None;
        self.episodes.ended = 0;
        self.control.pilot = pilot;
        self.control.following = false;
        self.timers.clear(Timer::Retry);
        self.clock(now);
        self.drive(now);
    }

    /// The last SERVO_OUTPUT_RAW servo1/servo2 \[µs\], if any.
    pub fn servo_output(&self) -> Option<[u16; 2]> {
        self.states.servo
    }

    /// The current status snapshot.
    pub fn status(&self) -> Status {
        let target = self.target();
        let target_distance = match (self.states.position, target) {
            (Some([x, z]), Some([tx, tz])) => Some((x - f64::from(tx)).hypot(z - f64::from(tz))),
            _ => None,
        };
        Status {
            vehicle: self.vehicle_sysid(),
            armed: self.vehicle.armed,
            mode: self.vehicle.mode,
            custom_mode: self.vehicle.custom_mode,
            position: self.states.position,
            target,
            target_distance,
            stale: self.states.stale,
            episodes_done: self.episodes.ended,
            episodes: self.cfg.episodes,
            stats: self.stats,
        }
    }

    /// A message from the vehicle link, received at `now`.
    pub fn handle_message(&mut self, now: Instant, env: Envelope<VehicleMsg>) {
        self.clock(now);
        if !self.accept_sender(&env) {
            self.stats.foreign += 1;
            self.drive(now);
            return;
        }
        self.stats.messages += 1;
        match env.msg {
            VehicleMsg::Heartbeat {
                armed,
                mode,
                custom_mode,
            } => self.on_heartbeat(armed, mode, custom_mode),
            VehicleMsg::Attitude {
                time_boot_ms,
                pitch,
                pitch_rate,
            } => {
                if pitch.is_finite() && pitch_rate.is_finite() {
                    self.on_part(now, time_boot_ms, Some((pitch, pitch_rate)), None);
                } else {
                    self.stats.nonfinite_states += 1;
                }
            }
            VehicleMsg::LocalPosition {
                time_boot_ms,
                x,
                z,
                vx,
                vz,
            } => {
                if [x, z, vx, vz].iter().all(|v| v.is_finite()) {
                    self.on_part(now, time_boot_ms, None, Some((x, z, vx, vz)));
                } else {
                    self.stats.nonfinite_states += 1;
                }
            }
            VehicleMsg::ServoOutput {
                time_usec,
                servo_raw,
            } => {
                self.states.servo = Some(servo_raw);
                self.on_servo(time_usec, servo_raw);
                if self.cfg.step_events {
                    self.events.push_back(Event::Servo {
                        time_usec,
                        servo_raw,
                    });
                }
            }
            VehicleMsg::Target { x, z, .. } => {
                if x.is_finite() && z.is_finite() {
                    self.on_target([x, z]);
                } else {
                    self.stats.nonfinite_states += 1;
                }
            }
            VehicleMsg::CommandAck { command, result } => {
                if result != AckResult::Accepted {
                    self.stats.rejected_acks += 1;
                }
                self.events.push_back(Event::CommandAck { command, result });
            }
            VehicleMsg::StatusText { severity, text } => {
                self.events.push_back(Event::VehicleText { severity, text })
            }
        }
        self.drive(now);
    }

    /// Runs the timers due at `now`.
    pub fn handle_timeout(&mut self, now: Instant) {
        self.clock(now);
        for timer in self.timers.expired(now) {
            let Some(due) = self.timers.get(timer) else {
                continue;
            };
            match timer {
                Timer::Heartbeat => {
                    self.send(CompanionMsg::Heartbeat);
                    let next = next_tick(due, now, self.cfg.heartbeat_period);
                    self.timers.set(Timer::Heartbeat, next);
                }
                Timer::Status => {
                    self.events.push_back(Event::Status(self.status()));
                    let next = next_tick(due, now, self.cfg.status_period);
                    self.timers.set(Timer::Status, next);
                }
                // Messages move these too, so drive() checks them after
                // every input, not only here.
                Timer::Stale | Timer::ShutdownGrace | Timer::ShutdownRepeat | Timer::Retry => {}
            }
        }
        self.drive(now);
    }

    /// Asks the companion to stop: the vehicle is sent a disarm (if a state
    /// was ever received) and the companion reports [`Event::Done`] when the
    /// disarm is confirmed or [`CompanionConfig::shutdown_grace`] has passed.
    /// With [`OnShutdown::HandBack`], a vehicle armed in OFFBOARD (or in an
    /// unknown mode) is handed back to AUTO instead, until a heartbeat shows
    /// it out of OFFBOARD; any other vehicle is left alone.
    pub fn shutdown(&mut self, now: Instant) {
        self.clock(now);
        if self.done.is_some() || self.shutdown.is_some() {
            return;
        }
        if self.cfg.on_shutdown == OnShutdown::HandBack {
            // No setpoint from here on.
            self.control.pilot = Pilot::Vehicle { arm: false };
            self.control.following = false;
            let in_offboard =
                self.vehicle.armed == Some(true) && self.vehicle.mode != Some(Mode::Auto);
            if !self.states.seen || !in_offboard {
                self.finish(DoneReason::Shutdown {
                    confirmed: self.states.seen && self.vehicle.armed.is_some(),
                });
                return;
            }
            self.send_auto();
            self.events.push_back(Event::HandedBack(HandBack::Shutdown));
            self.start_shutdown(now, true);
            return;
        }
        if !self.states.seen {
            // Nothing may be commanded before the first state.
            self.finish(DoneReason::Shutdown {
                confirmed: self.vehicle.armed == Some(false),
            });
            return;
        }
        self.send_disarm();
        if self.vehicle.armed == Some(false) {
            self.finish(DoneReason::Shutdown { confirmed: true });
            return;
        }
        self.start_shutdown(now, false);
    }

    /// The next message to send to the vehicle.
    pub fn poll_transmit(&mut self) -> Option<CompanionMsg> {
        self.tx.pop_front()
    }

    /// The next event to report.
    pub fn poll_event(&mut self) -> Option<Event> {
        self.events.pop_front()
    }

    /// When [`Self::handle_timeout`] must be called next; `None` before the
    /// companion has been given a time. Always later than the last time
    /// given once that call has been made.
    pub fn poll_timeout(&self) -> Option<Instant> {
        let mut due = self.timers;
        if !self.commanding() {
            // The retry deadline outlives a lost link, so a restored link
            // does not bring the next request early; but while no request
            // may go out it must not wake the driver (it may be long past).
            due.clear(Timer::Retry);
        }
        due.next_timeout()
    }

    // ---- internals ----

    fn clock(&mut self, now: Instant) {
        if self.timers.get(Timer::Heartbeat).is_none() {
            self.timers
                .set(Timer::Heartbeat, now + self.cfg.heartbeat_period);
            self.timers.set(Timer::Status, now + self.cfg.status_period);
        }
    }

    fn start_shutdown(&mut self, now: Instant, hand_back: bool) {
        self.shutdown = Some(Shutdown { hand_back });
        self.timers
            .set(Timer::ShutdownGrace, now + self.cfg.shutdown_grace);
        self.timers.set(Timer::ShutdownRepeat, now + DISARM_REPEAT);
    }

    fn stop_shutdown(&mut self) {
        self.shutdown = None;
        self.timers.clear(Timer::ShutdownGrace);
        self.timers.clear(Timer::ShutdownRepeat);
    }

    fn send(&mut self, msg: CompanionMsg) {
        match &msg {
            CompanionMsg::Heartbeat => self.stats.heartbeats += 1,
            CompanionMsg::ActuatorControls { .. } => self.stats.setpoints += 1,
            CompanionMsg::SetTarget { .. } => self.stats.targets_sent += 1,
            CompanionMsg::Command { .. } => self.stats.commands += 1,
        }
        self.tx.push_back(msg);
    }

    fn request(&mut self, what: Request, msg: CompanionMsg) {
        self.send(msg);
        self.events.push_back(Event::Requested(what));
    }

    fn send_disarm(&mut self) {
        if let Some(sys) = self.vehicle.sysid {
            self.request(Request::Disarm, CompanionMsg::arm(sys, false));
        }
    }

    fn send_auto(&mut self) {
        if let Some(sys) = self.vehicle.sysid {
            self.request(Request::Auto, CompanionMsg::set_mode(sys, Mode::Auto));
        }
    }

    fn finish(&mut self, reason: DoneReason) {
        if self.done.is_none() {
            self.done = Some(reason);
            self.stop_shutdown();
            self.timers.clear(Timer::Retry);
            self.events.push_back(Event::Done(reason));
        }
    }

    fn accept_sender(&mut self, env: &Envelope<VehicleMsg>) -> bool {
        match self.vehicle.sysid {
            Some(s) if s != env.sysid => return false,
            Some(_) => {}
            None => self.vehicle.sysid = Some(env.sysid),
        }
        if self.cfg.vehicle_compid.is_some_and(|c| c != env.compid) {
            return false;
        }
        if !self.vehicle.heard {
            self.vehicle.heard = true;
            self.events.push_back(Event::VehicleFound {
                sysid: env.sysid,
                compid: env.compid,
            });
        }
        true
    }

    /// The target flown to: the configured one, else the vehicle's.
    fn target(&self) -> Option<[f32; 2]> {
        self.cfg.target.or(self.vehicle.target)
    }

    /// Active: past the first state, not done, not shutting down.
    fn active(&self) -> bool {
        self.states.seen && self.done.is_none() && self.shutdown.is_none()
    }

    /// Arm/mode requests may go out now.
    fn commanding(&self) -> bool {
        self.active() && !self.states.stale && self.episodes.ended < self.cfg.episodes
    }

    fn on_heartbeat(&mut self, armed: bool, mode: Option<Mode>, custom_mode: u32) {
        let changed = self.vehicle.armed != Some(armed)
            || self.vehicle.mode != mode
            || self.vehicle.custom_mode != custom_mode;
        self.vehicle.armed = Some(armed);
        self.vehicle.mode = mode;
        self.vehicle.custom_mode = custom_mode;
        if changed {
            self.history.policy_step = None;
            self.events.push_back(Event::VehicleMode {
                armed,
                mode,
                custom_mode,
            });
            // React to the new situation now rather than at the next retry.
            self.timers.clear(Timer::Retry);
            if self.cfg.lockstep && armed && mode == Some(Mode::Offboard) {
                if let Some(n) = &mut self.states.newest {
                    n.pacing_changed = true;
                }
            }
        }
        if self.states.seen {
            self.track_episode(armed);
        }
        if let Some(s) = self.shutdown {
            if !armed || (s.hand_back && mode.is_some_and(|m| m != Mode::Offboard)) {
                self.finish(DoneReason::Shutdown { confirmed: true });
            }
        }
        if changed && mode != Some(Mode::Offboard) {
            self.control.following = false;
        }
    }

    fn track_episode(&mut self, armed: bool) {
        if armed != self.episodes.running {
            // A new flight: the envelope and the policy's history start afresh.
            self.control.trip = None;
            self.control.following = false;
            self.history.policy_step = None;
        }
        if armed && !self.episodes.running {
            self.episodes.running = true;
            self.episodes.started += 1;
            self.events
                .push_back(Event::EpisodeStarted(self.episodes.started));
        } else if !armed && self.episodes.running {
            self.episodes.running = false;
            self.episodes.ended += 1;
            self.events
                .push_back(Event::EpisodeEnded(self.episodes.ended));
            if self.episodes.ended >= self.cfg.episodes && self.shutdown.is_none() {
                self.finish(DoneReason::Episodes(self.episodes.ended));
            }
        }
    }

    fn on_target(&mut self, target: [f32; 2]) {
        if self.vehicle.target != Some(target) {
            self.vehicle.target = Some(target);
            self.events.push_back(Event::TargetChanged {
                x: target[0],
                z: target[1],
            });
        }
        if let Some(want) = self.cfg.target {
            if want != target && self.active() {
                self.send_target(want);
            }
        }
    }

    fn send_target(&mut self, [x, z]: [f32; 2]) {
        if let Some(sys) = self.vehicle.sysid {
            self.request(
                Request::Target,
                CompanionMsg::SetTarget {
                    target_system: sys,
                    x,
                    z,
                },
            );
        }
    }

    /// One ATTITUDE (`att`) or LOCAL_POSITION_NED (`pos`) with finite values.
    fn on_part(
        &mut self,
        now: Instant,
        t: u32,
        att: Option<(f32, f32)>,
        pos: Option<(f32, f32, f32, f32)>,
    ) {
        let active = self.active();
        let reassembling = self.states.pending.is_some_and(|p| p.time_boot_ms == t);
        if let Some(n) = &mut self.states.newest {
            if t < n.time_boot_ms {
                self.stats.reordered += 1;
                return;
            }
            if t == n.time_boot_ms && !reassembling {
                let resent = n.pacing_changed
                    || now.saturating_duration_since(n.at) >= self.cfg.reanswer_after;
                if !resent || !active {
                    self.stats.duplicates += 1;
                    return;
                }
                n.pacing_changed = false;
                if let Some(again) = n.setpoint.clone() {
                    n.at = now;
                    self.stats.reanswered += 1;
                    self.send(again);
                    self.fresh(now);
                    return;
                }
                // Re-sent but never answered (e.g. it arrived stale, or
                // before a target was known): assemble it afresh below.
            }
        }
        match &mut self.states.pending {
            Some(p) if t < p.time_boot_ms => {
                self.stats.reordered += 1;
                return;
            }
            Some(p) if t == p.time_boot_ms => {
                if (att.is_some() && p.attitude.is_some())
                    || (pos.is_some() && p.position.is_some())
                {
                    self.stats.duplicates += 1;
                    return;
                }
                p.attitude = p.attitude.or(att);
                p.position = p.position.or(pos);
            }
            slot => {
                if slot.is_some() {
                    self.stats.incomplete += 1;
                }
                *slot = Some(Pending {
                    time_boot_ms: t,
                    first_rx: now,
                    attitude: att,
                    position: pos,
                });
            }
        }
        if let Some(p) = self.states.pending {
            if let (Some(a), Some(q)) = (p.attitude, p.position) {
                self.states.pending = None;
                self.on_state(now, t, p.first_rx, a, q);
            }
        }
    }

    /// SERVO_OUTPUT_RAW of the state stamped `time_usec`: the thrust applied
    /// during the step before it, i.e. our answer to the state before.
    fn on_servo(&mut self, time_usec: u32, raw: [u16; 2]) {
        let [prev, cur] = self.history.answered;
        let Some((t, _)) = cur else {
            return;
        };
        if t.wrapping_mul(1000) != time_usec {
            return;
        }
        self.control.following = match prev {
            Some((_, Some(u))) => raw == [thrust_to_pwm(u[0]), thrust_to_pwm(u[1])],
            _ => false,
        };
        if !self.control.following {
            // The motors did not fly our last setpoint (the motor-off fall
            // after a throw, AUTO): the step is not in the policy's past.
            self.history.policy_step = None;
        }
    }

    fn note_answer(&mut self, t: u32, thrust: Option<[f32; 2]>) {
        if self.history.answered[1].is_some_and(|(t1, _)| t1 == t) {
            self.history.answered[1] = Some((t, thrust));
        } else {
            self.history.answered = [self.history.answered[1], Some((t, thrust))];
        }
    }

    /// Trips or lifts the envelope for `state`; true while the policy flies.
    fn envelope(&mut self, now: Instant, state: &NedState) -> bool {
        if self.control.pilot != Pilot::Policy {
            return false;
        }
        let Some(env) = self.cfg.envelope else {
            return true;
        };
        let box_m = self.cfg.box_size_px.map(|v| v / PX_PER_M);
        match self.control.trip {
            None => {
                if !(self.control.following && self.episodes.running) {
                    return true;
                }
                let Some(why) = env.check(state, box_m, 1.0) else {
                    return true;
                };
                self.control.trip = Some(Trip { at: now });
                self.control.following = false;
                self.stats.envelope_trips += 1;
                self.events
                    .push_back(Event::HandedBack(HandBack::Envelope(why)));
                self.timers.clear(Timer::Retry);
                false
            }
            Some(trip) => {
                let held = env
                    .resume_after
                    .is_some_and(|d| now.saturating_duration_since(trip.at) >= d);
                let auto =
                    self.vehicle.armed == Some(true) && self.vehicle.mode == Some(Mode::Auto);
                if held && auto && env.check(state, box_m, 2.0).is_none() {
                    self.control.trip = None;
                    self.events.push_back(Event::ControlResumed);
                    self.timers.clear(Timer::Retry);
                }
                // This state is answered by AUTO either way; OFFBOARD is
                // requested from the next one on.
                false
            }
        }
    }

    /// The newest state was received at `now`.
    fn fresh(&mut self, now: Instant) {
        self.timers.set(Timer::Stale, now + self.cfg.stale_after);
        if self.states.stale {
            self.states.stale = false;
            self.events.push_back(Event::LinkRestored);
        }
    }

    fn on_state(
        &mut self,
        now: Instant,
        t: u32,
        first_rx: Instant,
        att: (f32, f32),
        pos: (f32, f32, f32, f32),
    ) {
        self.stats.states += 1;
        self.states.newest = Some(Newest {
            time_boot_ms: t,
            at: now,
            setpoint: None,
            pacing_changed: false,
        });
        let state = NedState {
            x: f64::from(pos.0),
            z: f64::from(pos.1),
            pitch: f64::from(att.0),
            vx: f64::from(pos.2),
            vz: f64::from(pos.3),
            pitch_rate: f64::from(att.1),
        };
        self.states.position = Some([state.x, state.z]);
        self.fresh(now);
        if !self.states.seen {
            self.states.seen = true;
            self.events.push_back(Event::FirstState { time_boot_ms: t });
            if self.vehicle.armed == Some(true) {
                self.track_episode(true);
            }
            if let Some(want) = self.cfg.target {
                if self.vehicle.target != Some(want) {
                    self.send_target(want);
                }
            }
        }
        self.note_answer(t, None);
        if now.saturating_duration_since(first_rx) >= self.cfg.stale_after {
            self.stats.stale_states += 1;
            return;
        }
        if !self.active() {
            return;
        }
        let Some(target) = self.target() else {
            self.stats.no_target += 1;
            return;
        };
        let env_state = state.to_env();
        if !env_state.is_finite() {
            // f32 inputs are finite, but their products in px may overflow.
            self.stats.nonfinite_states += 1;
            return;
        }
        let obs = observe(
            &env_state,
            target_to_env(f64::from(target[0]), f64::from(target[1])),
            self.cfg.box_size_px,
        );
        if !self.envelope(now, &state) {
            self.history.policy_step = None;
            if self.cfg.step_events {
                self.events.push_back(Event::Step(Box::new(Step {
                    time_boot_ms: t,
                    state,
                    target,
                    obs,
                    action: None,
                    thrust_setpoint: None,
                    history_reset: false,
                })));
            }
            return;
        }
        let continuous = self
            .history
            .policy_step
            .is_some_and(|p| t > p && t - p <= HISTORY_GAP_MS);
        if !continuous {
            self.policy.reset();
            self.stats.history_resets += 1;
        }
        self.history.policy_step = Some(t);
        let action = self.policy.act(&obs);
        if !action.iter().all(|a| a.is_finite()) {
            self.stats.nonfinite_actions += 1;
            return;
        }
        let thrust_setpoint = [action_to_thrust(action[0]), action_to_thrust(action[1])];
        let setpoint = CompanionMsg::ActuatorControls {
            time_usec: u64::from(t) * 1000,
            thrust_setpoint,
            armed: self.vehicle.armed == Some(true),
            lockstep: self.cfg.lockstep,
        };
        self.send(setpoint.clone());
        self.note_answer(t, Some(thrust_setpoint));
        if let Some(n) = &mut self.states.newest {
            n.setpoint = Some(setpoint);
        }
        if self.cfg.step_events {
            self.events.push_back(Event::Step(Box::new(Step {
                time_boot_ms: t,
                state,
                target,
                obs,
                action: Some(action),
                thrust_setpoint: Some(thrust_setpoint),
                history_reset: !continuous,
            })));
        }
    }

    /// Staleness, shutdown repeats and the arm/mode sequence at `now`.
    fn drive(&mut self, now: Instant) {
        // The stale timer runs exactly while the newest state is fresh.
        if self.timers.is_expired(Timer::Stale, now) {
            self.timers.clear(Timer::Stale);
            self.states.stale = true;
            self.history.policy_step = None;
            self.stats.link_losses += 1;
            self.events.push_back(Event::LinkLost);
        }
        if let Some(s) = self.shutdown {
            let repeat = self.timers.get(Timer::ShutdownRepeat);
            if self.timers.is_expired(Timer::ShutdownGrace, now) {
                self.finish(DoneReason::Shutdown { confirmed: false });
            } else if let Some(due) = repeat.filter(|&due| now >= due) {
                if s.hand_back {
                    self.send_auto();
                } else {
                    self.send_disarm();
                }
                self.timers
                    .set(Timer::ShutdownRepeat, next_tick(due, now, DISARM_REPEAT));
            }
            return;
        }
        if !self.commanding() {
            return;
        }
        let armed = self.vehicle.armed == Some(true);
        let (want_arm, want_mode) = match (self.control.pilot, self.control.trip) {
            (Pilot::Policy, None) => (true, Mode::Offboard),
            // Handed back: AUTO holds the vehicle; never arm it for AUTO.
            (Pilot::Policy, Some(_)) => (false, Mode::Auto),
            (Pilot::Vehicle { arm }, _) => (arm, Mode::Auto),
        };
        // Arming before a target is known would start an episode whose
        // first states cannot be observed (no target, no observation).
        let need_arm = want_arm && !armed && self.target().is_some();
        let need_mode = self.vehicle.mode != Some(want_mode) && (want_arm || armed);
        if !need_arm && !need_mode {
            self.timers.clear(Timer::Retry);
            return;
        }
        if self.timers.get(Timer::Retry).is_some_and(|t| now < t) {
            return;
        }
        let Some(sys) = self.vehicle.sysid else {
            return;
        };
        if need_arm {
            self.request(Request::Arm, CompanionMsg::arm(sys, true));
        }
        if need_mode {
            let what = match want_mode {
                Mode::Offboard => Request::Offboard,
                _ => Request::Auto,
            };
            self.request(what, CompanionMsg::set_mode(sys, want_mode));
        }
        self.timers.set(Timer::Retry, now + self.cfg.command_retry);
    }
}
