//! The sans-IO SITL vehicle: MAVLink contract v1, vehicle side.
//!
//! Feed it what arrives with [`Vehicle::handle_message`], wake it at
//! [`Vehicle::poll_timeout`] with [`Vehicle::handle_timeout`], and drain
//! [`Vehicle::poll_transmit`] and [`Vehicle::poll_event`] after each call.
//! Time is only ever the `now` argument.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use serde::Serialize;

use super::config::{TargetSource, VehicleConfig};
use crate::control::{Auto, Controller};
use crate::frames::{self, PX_PER_M};
use crate::mav::proto::{
    AckResult, CompanionMsg, Envelope, Mode, Severity, VehicleMsg, CMD_ARM_DISARM, CMD_DO_SET_MODE,
    SEVERITY_INFO, SEVERITY_NOTICE, SEVERITY_WARNING,
};
use crate::sim::env::{Env, Phase, StepResult};
use crate::sim::obs::Failure;
use crate::sim::params::TaskParams;

/// Physics steps (and state messages) per second.
pub const PHYSICS_HZ: u64 = 60;
/// HEARTBEAT period.
pub const HEARTBEAT_PERIOD: Duration = Duration::from_secs(1);
/// POSITION_TARGET_LOCAL_NED period.
pub const TARGET_PERIOD: Duration = Duration::from_secs(1);
/// Lockstep: an unanswered state is sent again after this long.
pub const LOCKSTEP_RESEND: Duration = Duration::from_millis(100);
/// OFFBOARD: this long without a valid HIL_ACTUATOR_CONTROLS falls back to AUTO.
pub const OFFBOARD_TIMEOUT: Duration = Duration::from_millis(500);
/// Lockstep: a control matches the current state when its time_usec is
/// within half a physics step of the state's \[µs\].
pub const LOCKSTEP_TOLERANCE_US: u64 = 1_000_000 / PHYSICS_HZ / 2;
/// Wall-clock ticks more than this many periods late are dropped, not replayed.
const MAX_TICK_BACKLOG: u64 = 3;

/// The state time stamp after `ticks` 60 Hz ticks: round(ticks·1000/60) ms.
/// ticks·1000/60 has fractional part 0, 1/3 or 2/3, so rounding never ties.
pub fn time_boot_ms(ticks: u64) -> u32 {
    ((ticks * 1000 + PHYSICS_HZ / 2) / PHYSICS_HZ) as u32
}

/// Wall-clock time of tick `n` after `epoch`.
fn tick_time(epoch: Instant, n: u64) -> Instant {
    epoch + Duration::from_nanos(n * 1_000_000_000 / PHYSICS_HZ)
}

/// Why an episode ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EndReason {
    /// The step limit.
    TimeLimit,
    /// Through the floor, |pitch| ≥ π/2, or a non-finite state.
    Crash,
    /// Through a side wall or the ceiling.
    OutOfBox,
}

impl EndReason {
    /// The contract's name for the reason.
    pub fn as_str(self) -> &'static str {
        match self {
            EndReason::TimeLimit => "time_limit",
            EndReason::Crash => "crash",
            EndReason::OutOfBox => "out_of_box",
        }
    }

    fn from_step(r: &StepResult) -> Self {
        match r.failure {
            None => EndReason::TimeLimit,
            Some(Failure::OutOfBox) => EndReason::OutOfBox,
            Some(Failure::Tilt | Failure::Ground | Failure::NonFinite) => EndReason::Crash,
        }
    }
}

/// A finished episode.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EpisodeReport {
    /// Episode index since start-up (0-based).
    pub episode: u64,
    /// The episode's seed.
    pub seed: u64,
    /// Sum of the drone2d rewards.
    pub ret: f64,
    /// Why it ended.
    pub end: EndReason,
    /// Distance from the frame to the target at the end \[m\].
    pub final_distance_m: f64,
    /// Action steps taken (the throw and fall sub-steps not counted).
    pub steps: u32,
    /// Action steps flown by the AUTO controller.
    pub auto_steps: u32,
    /// Action steps flown on companion controls (OFFBOARD).
    pub offboard_steps: u32,
}

/// Things the vehicle reports to its driver.
#[derive(Clone, Debug, PartialEq)]
pub enum VehicleEvent {
    /// Arming started an episode.
    EpisodeStarted {
        /// Episode index.
        episode: u64,
        /// Its seed.
        seed: u64,
    },
    /// An episode ended; the vehicle is disarmed and IDLE.
    EpisodeEnded(EpisodeReport),
    /// OFFBOARD went 0.5 s without valid controls; the vehicle is in AUTO.
    OffboardFailsafe {
        /// Episode index.
        episode: u64,
    },
    /// A real-time OFFBOARD physics step ran without a control received
    /// since the previous tick (the last one was held): a missed control tick.
    MissedControl {
        /// Episode index.
        episode: u64,
        /// time_boot_ms of the state the step started from \[ms\].
        time_boot_ms: u32,
    },
}

/// Counters of what the vehicle received and did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct VehicleStats {
    /// Messages handled.
    pub messages_received: u64,
    /// Companion heartbeats.
    pub heartbeats_received: u64,
    /// HIL_ACTUATOR_CONTROLS received.
    pub controls_received: u64,
    /// Controls taken as valid (stored, timer reset, lockstep advanced).
    pub controls_accepted: u64,
    /// Controls refused: outside [0, 1] or not finite.
    pub controls_refused: u64,
    /// Lockstep controls whose time_usec did not match the current state.
    pub controls_stale: u64,
    /// COMMAND_LONG addressed to this vehicle.
    pub commands_received: u64,
    /// COMMAND_LONG for another system (ignored, not acknowledged).
    pub commands_other_system: u64,
    /// Commands answered UNSUPPORTED.
    pub commands_unsupported: u64,
    /// Commands answered DENIED.
    pub commands_denied: u64,
    /// Targets accepted.
    pub targets_accepted: u64,
    /// Targets refused (outside the box or not finite).
    pub targets_refused: u64,
    /// States sent again because lockstep waited 100 ms.
    pub lockstep_resends: u64,
    /// OFFBOARD → AUTO fallbacks.
    pub failsafes: u64,
    /// States sent (re-sends included).
    pub states_sent: u64,
    /// Physics sub-steps run (throw, fall and action steps).
    pub physics_steps: u64,
    /// Real-time OFFBOARD steps without a control since the previous tick
    /// (see [`VehicleEvent::MissedControl`]).
    pub missed_controls: u64,
    /// Episodes started.
    pub episodes_started: u64,
    /// Episodes finished.
    pub episodes_finished: u64,
}

/// The 60 Hz wall-clock schedule: tick `n` is due at `epoch + n/60 s`.
#[derive(Clone, Copy, Debug)]
struct WallClock {
    epoch: Instant,
    n: u64,
}

impl WallClock {
    fn due(&self) -> Instant {
        tick_time(self.epoch, self.n)
    }
}

/// The SITL vehicle state machine.
#[derive(Debug)]
pub struct Vehicle {
    cfg: VehicleConfig,
    params: TaskParams,
    env: Env,
    auto: Auto,
    mode: Mode,
    armed: bool,
    in_flight: bool,
    episode: u64,
    seed: u64,
    ret: f64,
    auto_steps: u32,
    offboard_steps: u32,
    /// 60 Hz ticks since start-up: the clock of time_boot_ms.
    ticks: u64,
    /// Commanded thrust u of the step that ended in the current state.
    servo_u: [f32; 2],
    /// Last valid controls of this OFFBOARD period.
    offboard_u: Option<[f32; 2]>,
    /// A valid OFFBOARD control arrived since the last tick.
    fresh_control: bool,
    /// Start of the 0.5 s OFFBOARD timer (last valid control, OFFBOARD entry or arming).
    failsafe_ref: Instant,
    wall: Option<WallClock>,
    resend_at: Option<Instant>,
    next_heartbeat: Instant,
    next_target: Instant,
    tx: VecDeque<VehicleMsg>,
    events: VecDeque<VehicleEvent>,
    stats: VehicleStats,
}

impl Vehicle {
    /// A vehicle that boots at `now`: disarmed, IDLE, the first episode's
    /// start state frozen. Its heartbeat, target and first state are queued.
    pub fn new(cfg: VehicleConfig, now: Instant) -> Self {
        let seed = cfg.first_seed;
        let params = cfg.tasks.params(seed);
        let mut v = Vehicle {
            params,
            env: Env::new(params),
            auto: Auto::new(&params),
            mode: Mode::Idle,
            armed: false,
            in_flight: false,
            episode: 0,
            seed,
            ret: 0.0,
            auto_steps: 0,
            offboard_steps: 0,
            ticks: 0,
            servo_u: [0.0, 0.0],
            offboard_u: None,
            fresh_control: false,
            failsafe_ref: now,
            wall: Some(WallClock { epoch: now, n: 1 }),
            resend_at: None,
            next_heartbeat: now + HEARTBEAT_PERIOD,
            next_target: now + TARGET_PERIOD,
            tx: VecDeque::new(),
            events: VecDeque::new(),
            stats: VehicleStats::default(),
            cfg,
        };
        v.prepare_episode();
        v.send_heartbeat();
        v.send_target();
        v.send_state();
        v
    }

    /// The configuration.
    pub fn config(&self) -> &VehicleConfig {
        &self.cfg
    }

    /// The current mode.
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// True while armed.
    pub fn armed(&self) -> bool {
        self.armed
    }

    /// True while an episode runs (armed, or disarmed and falling).
    pub fn in_flight(&self) -> bool {
        self.in_flight
    }

    /// Index of the current (or, between episodes, the next) episode.
    pub fn episode(&self) -> u64 {
        self.episode
    }

    /// Seed of the current (or next) episode.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The simulated world.
    pub fn env(&self) -> &Env {
        &self.env
    }

    /// The time stamp of the current state [ms since boot].
    pub fn time_boot_ms(&self) -> u32 {
        time_boot_ms(self.ticks)
    }

    /// The counters.
    pub fn stats(&self) -> &VehicleStats {
        &self.stats
    }

    /// The next message to send, oldest first.
    pub fn poll_transmit(&mut self) -> Option<VehicleMsg> {
        self.tx.pop_front()
    }

    /// The next event, oldest first.
    pub fn poll_event(&mut self) -> Option<VehicleEvent> {
        self.events.pop_front()
    }

    /// When [`Vehicle::handle_timeout`] must next be called.
    pub fn poll_timeout(&self) -> Option<Instant> {
        let mut t = self.next_heartbeat.min(self.next_target);
        if let Some(w) = self.wall {
            t = t.min(w.due());
        }
        if let Some(r) = self.resend_at {
            t = t.min(r);
        }
        if self.failsafe_armed() {
            t = t.min(self.failsafe_ref + OFFBOARD_TIMEOUT);
        }
        Some(t)
    }

    /// Runs whatever is due at `now`: the OFFBOARD failsafe, one
    /// wall-clock tick, a lockstep re-send, heartbeat and target.
    pub fn handle_timeout(&mut self, now: Instant) {
        if self.failsafe_armed() && now >= self.failsafe_ref + OFFBOARD_TIMEOUT {
            self.failsafe(now);
        }
        if let Some(w) = self.wall {
            if now >= w.due() {
                self.tick(now);
                // The tick may have changed the pacing (an episode ended).
                if let Some(w) = &mut self.wall {
                    w.n += 1;
                    let late = tick_time(w.due(), MAX_TICK_BACKLOG);
                    if late < now {
                        *w = WallClock { epoch: now, n: 1 };
                    }
                }
            }
        }
        if let Some(r) = self.resend_at {
            if now >= r {
                self.stats.lockstep_resends += 1;
                self.send_state();
                self.resend_at = Some(now + LOCKSTEP_RESEND);
            }
        }
        if now >= self.next_heartbeat {
            self.send_heartbeat();
            self.next_heartbeat = next_period(self.next_heartbeat, HEARTBEAT_PERIOD, now);
        }
        if now >= self.next_target {
            self.send_target();
            self.next_target = next_period(self.next_target, TARGET_PERIOD, now);
        }
    }

    /// Handles one message from a companion or ground station.
    pub fn handle_message(&mut self, now: Instant, env: Envelope<CompanionMsg>) {
        self.stats.messages_received += 1;
        match env.msg {
            CompanionMsg::Heartbeat => self.stats.heartbeats_received += 1,
            CompanionMsg::ActuatorControls {
                time_usec,
                thrust_setpoint,
                ..
            } => self.handle_controls(now, time_usec, thrust_setpoint),
            CompanionMsg::SetTarget {
                target_system,
                x,
                z,
            } => {
                if target_system != 0 && target_system != self.cfg.sysid {
                    self.stats.commands_other_system += 1;
                    return;
                }
                self.handle_target(x, z)
            }
            CompanionMsg::Command {
                target_system,
                command,
                params,
            } => {
                if target_system != 0 && target_system != self.cfg.sysid {
                    self.stats.commands_other_system += 1;
                    return;
                }
                self.stats.commands_received += 1;
                // The acknowledgement goes out before what the command caused.
                let at = self.tx.len();
                let result = match command {
                    CMD_ARM_DISARM => self.command_arm(now, params),
                    CMD_DO_SET_MODE => self.command_mode(now, params),
                    _ => {
                        self.stats.commands_unsupported += 1;
                        AckResult::Unsupported
                    }
                };
                if result == AckResult::Denied {
                    self.stats.commands_denied += 1;
                }
                self.tx
                    .insert(at, VehicleMsg::CommandAck { command, result });
            }
        }
    }

    /// True when the physics waits for companion controls.
    fn lockstep_clocked(&self) -> bool {
        self.cfg.lockstep && self.in_flight && self.mode == Mode::Offboard
    }

    /// True when the 0.5 s OFFBOARD timer runs.
    fn failsafe_armed(&self) -> bool {
        self.in_flight && self.mode == Mode::Offboard
    }

    /// Switches between wall-clock ticks and lockstep after any change of
    /// mode, arming or episode.
    fn update_pacing(&mut self, now: Instant) {
        if self.lockstep_clocked() {
            self.wall = None;
            if self.resend_at.is_none() {
                // The companion may have answered this state before the
                // switch; showing it again gets the answer that clocks it.
                self.send_state();
                self.resend_at = Some(now + LOCKSTEP_RESEND);
            }
        } else {
            self.resend_at = None;
            if self.wall.is_none() {
                self.wall = Some(WallClock { epoch: now, n: 1 });
            }
        }
    }

    fn handle_controls(&mut self, now: Instant, time_usec: u64, u: [f32; 2]) {
        self.stats.controls_received += 1;
        if !u.iter().all(|v| v.is_finite() && (0.0..=1.0).contains(v)) {
            self.stats.controls_refused += 1;
            return;
        }
        if self.lockstep_clocked() {
            let state_us = 1000 * time_boot_ms(self.ticks) as u64;
            if time_usec.abs_diff(state_us) > LOCKSTEP_TOLERANCE_US {
                self.stats.controls_stale += 1;
                return;
            }
            self.accept_controls(now, u);
            self.tick(now);
            if self.lockstep_clocked() {
                self.resend_at = Some(now + LOCKSTEP_RESEND);
            }
        } else {
            self.accept_controls(now, u);
        }
    }

    fn accept_controls(&mut self, now: Instant, u: [f32; 2]) {
        self.stats.controls_accepted += 1;
        if self.mode == Mode::Offboard {
            self.offboard_u = Some(u);
            self.fresh_control = true;
            self.failsafe_ref = now;
        }
    }

    fn handle_target(&mut self, x: f32, z: f32) {
        let (w, h) = (
            self.params.mdp.box_size[0] / PX_PER_M,
            self.params.mdp.box_size[1] / PX_PER_M,
        );
        let (x, z) = (x as f64, z as f64);
        let why = if !x.is_finite() || !z.is_finite() {
            Some("not finite")
        } else if !(x > 0.0 && x < w && -z > 0.0 && -z < h) {
            Some("outside the box")
        } else {
            None
        };
        match why {
            Some(why) => {
                self.stats.targets_refused += 1;
                self.status(SEVERITY_WARNING, format!("target refused: {why}"));
            }
            None => {
                self.stats.targets_accepted += 1;
                let t = frames::target_to_env(x, z);
                if t != self.env.target() {
                    self.env.set_target(t);
                    self.send_target();
                }
            }
        }
    }

    fn command_arm(&mut self, now: Instant, params: [f32; 7]) -> AckResult {
        if params[0] == 1.0 {
            if !self.armed {
                self.arm(now);
            }
            AckResult::Accepted
        } else if params[0] == 0.0 {
            if self.armed {
                self.armed = false;
                self.send_heartbeat();
                self.status(SEVERITY_NOTICE, "disarmed: motors off".to_string());
            }
            AckResult::Accepted
        } else {
            AckResult::Denied
        }
    }

    fn command_mode(&mut self, now: Instant, params: [f32; 7]) -> AckResult {
        let (p1, p2) = (params[0], params[1]);
        if !p1.is_finite()
            || p1 < 0.0
            || (p1 as u32) & 1 == 0
            || !p2.is_finite()
            || p2.fract() != 0.0
            || p2 < 0.0
        {
            return AckResult::Denied;
        }
        let Some(mode) = Mode::from_custom_mode(p2 as u32) else {
            return AckResult::Denied;
        };
        if mode == Mode::Idle && self.in_flight {
            self.status(
                SEVERITY_WARNING,
                "IDLE refused in flight: disarm".to_string(),
            );
            return AckResult::Denied;
        }
        if mode != self.mode {
            self.mode = mode;
            if mode == Mode::Offboard {
                self.offboard_u = None;
                self.failsafe_ref = now;
            }
            self.send_heartbeat();
            self.update_pacing(now);
        }
        AckResult::Accepted
    }

    fn arm(&mut self, now: Instant) {
        self.armed = true;
        self.failsafe_ref = now;
        if !self.in_flight {
            self.in_flight = true;
            if self.mode == Mode::Idle {
                self.mode = Mode::Auto;
            }
            self.offboard_u = None;
            self.ret = 0.0;
            self.auto_steps = 0;
            self.offboard_steps = 0;
            self.auto.reset(&self.params);
            self.stats.episodes_started += 1;
            self.events.push_back(VehicleEvent::EpisodeStarted {
                episode: self.episode,
                seed: self.seed,
            });
            self.send_heartbeat();
            self.status(
                SEVERITY_INFO,
                format!("episode {} start seed {}", self.episode, self.seed),
            );
        } else {
            self.send_heartbeat();
        }
        self.update_pacing(now);
    }

    fn failsafe(&mut self, now: Instant) {
        self.mode = Mode::Auto;
        self.stats.failsafes += 1;
        self.events.push_back(VehicleEvent::OffboardFailsafe {
            episode: self.episode,
        });
        self.send_heartbeat();
        self.status(
            SEVERITY_WARNING,
            "OFFBOARD lost: no controls 0.5 s, AUTO".to_string(),
        );
        self.update_pacing(now);
    }

    /// One 60 Hz tick: a frozen state while waiting, else one physics sub-step.
    fn tick(&mut self, now: Instant) {
        let fresh = std::mem::take(&mut self.fresh_control);
        if !self.in_flight {
            self.ticks += 1;
            self.servo_u = [0.0, 0.0];
            self.send_state();
            return;
        }
        self.stats.physics_steps += 1;
        let mut done = None;
        if self.env.phase() == Phase::Active {
            let (u, a) = if self.armed && self.mode == Mode::Auto {
                let a = self.auto.act(&self.env.frame_state(), self.env.target());
                self.auto_steps += 1;
                (
                    [
                        frames::action_to_thrust(a[0]),
                        frames::action_to_thrust(a[1]),
                    ],
                    a,
                )
            } else {
                let u = match (self.armed, self.mode) {
                    (true, Mode::Offboard) => {
                        self.offboard_steps += 1;
                        if !fresh && !self.cfg.lockstep {
                            self.stats.missed_controls += 1;
                            self.events.push_back(VehicleEvent::MissedControl {
                                episode: self.episode,
                                time_boot_ms: time_boot_ms(self.ticks),
                            });
                        }
                        self.offboard_u.unwrap_or(self.servo_u)
                    }
                    _ => [0.0, 0.0],
                };
                let a = [
                    frames::thrust_to_action(u[0]),
                    frames::thrust_to_action(u[1]),
                ];
                self.auto.applied(a);
                (u, a)
            };
            let sub = self.env.substep(a);
            let r = self.env.finish_step(sub.forces);
            self.ret += r.reward;
            self.servo_u = u;
            if r.done {
                done = Some(r);
            }
        } else {
            // Throw and fall: the motors are off.
            self.env.substep([-1.0, -1.0]);
            self.servo_u = [0.0, 0.0];
        }
        self.ticks += 1;
        self.send_state();
        if let Some(r) = done {
            self.end_episode(now, &r);
        }
    }

    fn end_episode(&mut self, now: Instant, r: &StepResult) {
        let end = EndReason::from_step(r);
        let s = self.env.frame_state();
        let t = self.env.target();
        let report = EpisodeReport {
            episode: self.episode,
            seed: self.seed,
            ret: self.ret,
            end,
            final_distance_m: (s.x - t[0]).hypot(s.y - t[1]) / PX_PER_M,
            steps: self.env.steps(),
            auto_steps: self.auto_steps,
            offboard_steps: self.offboard_steps,
        };
        self.status(
            SEVERITY_NOTICE,
            format!(
                "episode {} end: {}, return {:.1}",
                self.episode,
                end.as_str(),
                self.ret
            ),
        );
        self.events.push_back(VehicleEvent::EpisodeEnded(report));
        self.stats.episodes_finished += 1;
        self.armed = false;
        self.in_flight = false;
        self.mode = Mode::Idle;
        self.send_heartbeat();
        self.episode += 1;
        self.seed = self.cfg.first_seed.wrapping_add(self.episode);
        self.prepare_episode();
        self.send_target();
        self.update_pacing(now);
    }

    /// Builds the world of the current seed, frozen at its start.
    fn prepare_episode(&mut self) {
        self.params = self.cfg.tasks.params(self.seed);
        self.env = Env::new(self.params);
        self.env.reset_seeded(self.seed);
        if let TargetSource::Fixed { x, z } = self.cfg.target {
            self.env.set_target(frames::target_to_env(x, z));
        }
        self.auto.reset(&self.params);
    }

    fn send_heartbeat(&mut self) {
        self.tx.push_back(VehicleMsg::Heartbeat {
            armed: self.armed,
            mode: Some(self.mode),
            custom_mode: self.mode.custom_mode(),
        });
    }

    fn send_target(&mut self) {
        let (x, z) = frames::target_from_env(self.env.target());
        self.tx.push_back(VehicleMsg::Target {
            time_boot_ms: time_boot_ms(self.ticks),
            x: x as f32,
            z: z as f32,
        });
    }

    /// Queues ATTITUDE, LOCAL_POSITION_NED and SERVO_OUTPUT_RAW of the current state.
    fn send_state(&mut self) {
        self.stats.states_sent += 1;
        let ms = time_boot_ms(self.ticks);
        let s = frames::NedState::from_env(&self.env.frame_state());
        self.tx.push_back(VehicleMsg::Attitude {
            time_boot_ms: ms,
            pitch: s.pitch as f32,
            pitch_rate: s.pitch_rate as f32,
        });
        self.tx.push_back(VehicleMsg::LocalPosition {
            time_boot_ms: ms,
            x: s.x as f32,
            z: s.z as f32,
            vx: s.vx as f32,
            vz: s.vz as f32,
        });
        self.tx.push_back(VehicleMsg::ServoOutput {
            time_usec: ms.wrapping_mul(1000),
            servo_raw: [
                frames::thrust_to_pwm(self.servo_u[0]),
                frames::thrust_to_pwm(self.servo_u[1]),
            ],
        });
    }

    fn status(&mut self, severity: Severity, mut text: String) {
        text.truncate(50);
        self.tx.push_back(VehicleMsg::StatusText { severity, text });
    }
}

/// The next periodic deadline after `prev`, skipping periods already past.
fn next_period(prev: Instant, period: Duration, now: Instant) -> Instant {
    let next = prev + period;
    if next <= now {
        now + period
    } else {
        next
    }
}
