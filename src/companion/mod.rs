//! The sans-IO companion state machine: MAVLink messages and time in,
//! setpoints and commands out (in the style of quinn-proto).
//!
//! A driver feeds [`Companion::handle_message`] every decoded message with its
//! reception time and calls [`Companion::handle_timeout`] when
//! [`Companion::poll_timeout`] says so; after each call it drains
//! [`Companion::poll_transmit`] (messages to encode and send) and
//! [`Companion::poll_event`] (status lines and episode events). Nothing here
//! reads a clock or touches a socket.
//!
//! Behaviour, per the MAVLink contract v1:
//!
//! * HEARTBEAT at 1 Hz from start-up; it is the only message sent before the
//!   first state, so no setpoint or command ever precedes it.
//! * One vehicle: system 1 by default, or the first system heard; other
//!   systems are ignored and counted.
//! * A *state* is the ATTITUDE and LOCAL_POSITION_NED with one
//!   time_boot_ms (in either order; SERVO_OUTPUT_RAW is optional). Each is
//!   answered once with HIL_ACTUATOR_CONTROLS (time_usec = 1000·time_boot_ms):
//!   estimate → [`crate::frames::NedState::to_env`] →
//!   [`crate::sim::obs::observe`] → policy → [`crate::frames::action_to_thrust`].
//!   Duplicates and anything older than the newest complete state are
//!   counted and dropped, so answers never go back in time. The one exception: a state re-sent at least
//!   [`CompanionConfig::reanswer_after`] after it was answered gets the same
//!   answer again, because a lockstep vehicle re-sends its current state
//!   exactly when our answer was lost; in lockstep, so does the first copy
//!   after a heartbeat shows the vehicle newly armed in OFFBOARD, because a
//!   lockstep vehicle re-sends its current state on entering lockstep pacing
//!   (an answer given before the switch did not clock it).
//! * Staleness by reception time: a state whose two parts arrive more than
//!   [`CompanionConfig::stale_after`] apart is not answered, and while the
//!   newest state is older than that, no command is sent either (the
//!   vehicle's failsafe acts); when states return, the sequence resumes.
//! * Arming/mode: after the first state, until the heartbeat shows armed and
//!   OFFBOARD, request what is missing (COMMAND_LONG 400 and 176) at once and
//!   then every [`CompanionConfig::command_retry`]. A vehicle that arms
//!   itself is accepted; a fallback to AUTO is answered by a new OFFBOARD
//!   request.
//! * Episodes: armed → disarmed (after the first state) ends one; after
//!   [`CompanionConfig::episodes`] the companion is done. A shutdown request
//!   sends a disarm (repeated until the heartbeat confirms it, at most
//!   [`CompanionConfig::shutdown_grace`]) and then reports done; with
//!   [`OnShutdown::HandBack`] it hands an OFFBOARD flight back to AUTO
//!   instead, so a vehicle in the air keeps flying on its own controller.
//! * Who flies ([`Pilot`]): the policy in OFFBOARD (`fly`, `adapt`), or the
//!   vehicle's own controller in AUTO (`record`): then the companion requests
//!   arming and AUTO, sends no setpoint at all and only reports the states it
//!   sees ([`Event::Step`] without an action).
//! * Safety envelope ([`SafetyEnvelope`]): while the motors follow our
//!   setpoints (a SERVO_OUTPUT_RAW showed the thrust we sent for the state
//!   before), a state closer than the margin to a wall, the floor or the
//!   ceiling, or tilted past the limit, hands control back to AUTO
//!   (DO_SET_MODE AUTO, no more setpoints) and ends the rollout
//!   ([`Event::HandedBack`]). Control is taken again in the next episode, or
//!   within the episode once AUTO has held for
//!   [`SafetyEnvelope::resume_after`] and the vehicle is well inside.
//! * [`pairs`]: pairs each answered or observed state with the
//!   SERVO_OUTPUT_RAW of the state after it (what the motors did meanwhile),
//!   for recorders and on-site adaptation.

use std::collections::VecDeque;
use std::fmt;
use std::time::{Duration, Instant};

use crate::frames::{action_to_thrust, target_to_env, thrust_to_pwm, NedState, PX_PER_M};
use crate::mav::proto::{AckResult, CompanionMsg, Envelope, Mode, Severity, VehicleMsg};
use crate::mav::LinkStats;
use crate::policy::Policy;
use crate::sim::obs::observe;
use crate::sim::{Action, Obs};

pub mod pairs;
pub mod record;
pub mod score;
#[cfg(test)]
pub(crate) mod test_events;
#[cfg(test)]
mod tests;

/// How often a disarm is repeated during shutdown.
const DISARM_REPEAT: Duration = Duration::from_millis(200);

/// Settings of the companion state machine.
#[derive(Clone, Debug, PartialEq)]
pub struct CompanionConfig {
    /// The vehicle's system id; `None` accepts the first system heard.
    pub vehicle_sysid: Option<u8>,
    /// The vehicle's component id; `None` accepts every component of the
    /// vehicle system (non-autopilot heartbeats are already filtered by the
    /// mapping).
    pub vehicle_compid: Option<u8>,
    /// A fixed target (x north, z down) \[m\]; `None` follows the vehicle's
    /// POSITION_TARGET_LOCAL_NED.
    pub target: Option<[f32; 2]>,
    /// Episodes to fly before done (≥ 1).
    pub episodes: u32,
    /// Set the LOCKSTEP flag on setpoints.
    pub lockstep: bool,
    /// A state older than this (by reception time) is stale \[s\].
    pub stale_after: Duration,
    /// HEARTBEAT period.
    pub heartbeat_period: Duration,
    /// Arm / OFFBOARD request retry period.
    pub command_retry: Duration,
    /// Period of [`Event::Status`].
    pub status_period: Duration,
    /// A state received again at least this long after it was answered is
    /// answered again (its answer was lost).
    pub reanswer_after: Duration,
    /// Longest wait for the disarm to be confirmed on shutdown.
    pub shutdown_grace: Duration,
    /// Flight box of the observation \[px\] (800 × 800 in the reference env).
    pub box_size_px: [f64; 2],
    /// Emit an [`Event::Step`] per answered (or, while the vehicle flies
    /// itself, observed) state and an [`Event::Servo`] per SERVO_OUTPUT_RAW
    /// (for recording and adaptation).
    pub step_events: bool,
    /// Who flies at start ([`Companion::set_pilot`] changes it).
    pub pilot: Pilot,
    /// What a shutdown does to a flying vehicle.
    pub on_shutdown: OnShutdown,
    /// Hand control back to AUTO near the box edges or past a tilt limit.
    pub envelope: Option<SafetyEnvelope>,
}

/// Who flies the vehicle.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pilot {
    /// The policy, in OFFBOARD: arming and OFFBOARD are requested, every
    /// fresh state is answered with a setpoint.
    Policy,
    /// The vehicle's own controller, in AUTO: no setpoints. With `arm`,
    /// arming and AUTO are requested (recording); without, AUTO is only
    /// requested while the vehicle is armed in another mode (holding while
    /// the companion computes).
    Vehicle {
        /// Request arming too.
        arm: bool,
    },
}

/// What [`Companion::shutdown`] does.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OnShutdown {
    /// Disarm (the contract's recommendation; right for a simulator or on
    /// the ground).
    Disarm,
    /// Hand an OFFBOARD flight back to AUTO and leave the vehicle armed
    /// (right in the air: the vehicle's controller holds the target).
    HandBack,
}

/// The safety envelope of OFFBOARD flight.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SafetyEnvelope {
    /// Hand back when closer than this to a side wall, the floor or the
    /// ceiling of the flight box \[m\].
    pub margin_m: f64,
    /// Hand back when |pitch| exceeds this \[rad\].
    pub tilt_limit_rad: f64,
    /// The position checked is the one this far ahead at the current
    /// velocity \[s\], so a fast approach hands back early enough for AUTO to
    /// brake (0: the position itself).
    pub lookahead_s: f64,
    /// Take control again within the episode once AUTO has held this long
    /// and the vehicle is at least twice the margin inside the box and
    /// tilted less than half the limit; `None`: only in the next episode.
    pub resume_after: Option<Duration>,
}

impl Default for SafetyEnvelope {
    fn default() -> Self {
        SafetyEnvelope {
            margin_m: 0.3,
            tilt_limit_rad: 75f64.to_radians(),
            lookahead_s: 0.25,
            resume_after: Some(Duration::from_secs(1)),
        }
    }
}

/// Why the envelope tripped.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EnvelopeTrip {
    /// Within the margin of the floor (altitude \[m\]).
    Floor(f64),
    /// Within the margin of the ceiling (altitude \[m\]).
    Ceiling(f64),
    /// Within the margin of a side wall (north position \[m\]).
    Wall(f64),
    /// Tilted past the limit (pitch \[rad\]).
    Tilt(f64),
}

impl fmt::Display for EnvelopeTrip {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            EnvelopeTrip::Floor(h) => write!(f, "near the floor (h {h:.2} m)"),
            EnvelopeTrip::Ceiling(h) => write!(f, "near the ceiling (h {h:.2} m)"),
            EnvelopeTrip::Wall(x) => write!(f, "near a side wall (x {x:.2} m)"),
            EnvelopeTrip::Tilt(p) => write!(f, "tilted {:.0} deg", p.to_degrees()),
        }
    }
}

impl SafetyEnvelope {
    /// Checks the settings.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let ok = self.margin_m.is_finite()
            && self.margin_m >= 0.0
            && self.lookahead_s.is_finite()
            && self.lookahead_s >= 0.0
            && self.tilt_limit_rad.is_finite()
            && self.tilt_limit_rad > 0.0
            && self.tilt_limit_rad < std::f64::consts::FRAC_PI_2;
        if ok {
            Ok(())
        } else {
            Err(ConfigError::Envelope(*self))
        }
    }

    /// The first rule `state` breaks in a box of `box_m` \[m\], with the margin
    /// and tilt limit scaled by `scale` (1 to trip, 2 and ½ to resume). The
    /// position is looked [`Self::lookahead_s`] ahead; the reported value is
    /// that predicted position.
    pub fn check(&self, state: &NedState, box_m: [f64; 2], scale: f64) -> Option<EnvelopeTrip> {
        let m = self.margin_m * scale;
        let h = -(state.z + state.vz * self.lookahead_s);
        let x = state.x + state.vx * self.lookahead_s;
        // A NaN anywhere trips (the companion never passes one, but the
        // envelope must not be the place that trusts it).
        if state.pitch.is_nan() || state.pitch.abs() >= self.tilt_limit_rad / scale {
            Some(EnvelopeTrip::Tilt(state.pitch))
        } else if h.is_nan() || h <= m {
            Some(EnvelopeTrip::Floor(h))
        } else if h >= box_m[1] - m {
            Some(EnvelopeTrip::Ceiling(h))
        } else if x.is_nan() || x <= m || x >= box_m[0] - m {
            Some(EnvelopeTrip::Wall(x))
        } else {
            None
        }
    }
}

impl Default for CompanionConfig {
    fn default() -> Self {
        CompanionConfig {
            vehicle_sysid: Some(1),
            vehicle_compid: None,
            target: None,
            episodes: 1,
            lockstep: false,
            stale_after: Duration::from_millis(100),
            heartbeat_period: Duration::from_secs(1),
            command_retry: Duration::from_millis(500),
            status_period: Duration::from_secs(1),
            reanswer_after: Duration::from_millis(50),
            shutdown_grace: Duration::from_secs(1),
            box_size_px: [800.0, 800.0],
            step_events: false,
            pilot: Pilot::Policy,
            on_shutdown: OnShutdown::Disarm,
            envelope: None,
        }
    }
}

/// An invalid [`CompanionConfig`].
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// `episodes` is 0.
    #[error("episodes must be at least 1")]
    NoEpisodes,
    /// A period that must be positive is zero.
    #[error("{0} must be longer than zero")]
    ZeroPeriod(&'static str),
    /// The fixed target is not finite or not strictly inside the flight box.
    #[error(
        "target x {x} m, z {z} m is not inside the flight box (0 < x < {w} m, 0 < -z < {h} m)"
    )]
    Target {
        /// North \[m\].
        x: f32,
        /// Down \[m\].
        z: f32,
        /// Box width \[m\].
        w: f64,
        /// Box height \[m\].
        h: f64,
    },
    /// The box size is not a positive finite number.
    #[error("box size {0:?} px must be positive and finite")]
    BoxSize([f64; 2]),
    /// The envelope's margin is negative or not finite, or its tilt limit is
    /// not in (0, π/2).
    #[error("safety envelope {0:?}: the margin and look-ahead must be finite and >= 0, the tilt limit in (0, 90) deg")]
    Envelope(SafetyEnvelope),
}

impl CompanionConfig {
    /// Checks the settings.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.episodes == 0 {
            return Err(ConfigError::NoEpisodes);
        }
        for (name, d) in [
            ("stale_after", self.stale_after),
            ("heartbeat_period", self.heartbeat_period),
            ("command_retry", self.command_retry),
            ("status_period", self.status_period),
        ] {
            if d.is_zero() {
                return Err(ConfigError::ZeroPeriod(name));
            }
        }
        if !self.box_size_px.iter().all(|v| v.is_finite() && *v > 0.0) {
            return Err(ConfigError::BoxSize(self.box_size_px));
        }
        if let Some(e) = &self.envelope {
            e.validate()?;
        }
        if let Some([x, z]) = self.target {
            let [w, h] = self.box_size_px.map(|v| v / crate::frames::PX_PER_M);
            let (x64, alt) = (f64::from(x), -f64::from(z));
            // NaN fails every comparison, so it is refused here too.
            if !(x64 > 0.0 && x64 < w && alt > 0.0 && alt < h) {
                return Err(ConfigError::Target { x, z, w, h });
            }
        }
        Ok(())
    }
}

/// Counters of the companion (the link's own are in [`LinkStats`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct CompanionStats {
    /// Messages accepted from the vehicle.
    pub messages: u64,
    /// Messages from other systems (or other components, if one is configured), ignored.
    pub foreign: u64,
    /// Complete states assembled.
    pub states: u64,
    /// HIL_ACTUATOR_CONTROLS sent (re-answers included).
    pub setpoints: u64,
    /// State messages repeating one already held or answered.
    pub duplicates: u64,
    /// State messages older than the newest state, ignored.
    pub reordered: u64,
    /// Partial states abandoned because a newer one began.
    pub incomplete: u64,
    /// States not answered because their parts arrived too far apart.
    pub stale_states: u64,
    /// State messages with non-finite values, ignored.
    pub nonfinite_states: u64,
    /// Policy outputs that were not finite: no setpoint.
    pub nonfinite_actions: u64,
    /// States not answered because no target was known yet.
    pub no_target: u64,
    /// States answered again after a re-send.
    pub reanswered: u64,
    /// HEARTBEATs sent.
    pub heartbeats: u64,
    /// COMMAND_LONGs sent.
    pub commands: u64,
    /// SET_POSITION_TARGET_LOCAL_NEDs sent.
    pub targets_sent: u64,
    /// Times the newest state went stale.
    pub link_losses: u64,
    /// COMMAND_ACKs other than ACCEPTED.
    pub rejected_acks: u64,
    /// Times the safety envelope handed control back to AUTO.
    pub envelope_trips: u64,
    /// Times the policy's history was reset before it acted (first state of
    /// a flight, after a gap, a mode change, a lost link or a hand-back).
    pub history_resets: u64,
}

impl CompanionStats {
    /// Everything the companion refused to act on (non-finite states and actions).
    pub fn refused(&self) -> u64 {
        self.nonfinite_states + self.nonfinite_actions
    }
}

/// A snapshot for the 1 Hz status line.
#[derive(Clone, Debug, PartialEq)]
pub struct Status {
    /// Vehicle system id, once known.
    pub vehicle: Option<u8>,
    /// Armed, per the last vehicle heartbeat.
    pub armed: Option<bool>,
    /// Mode, per the last vehicle heartbeat.
    pub mode: Option<Mode>,
    /// Raw custom_mode of that heartbeat.
    pub custom_mode: u32,
    /// Newest state's (x north, z down) \[m\].
    pub position: Option<[f64; 2]>,
    /// The target flown to (x north, z down) \[m\].
    pub target: Option<[f32; 2]>,
    /// Distance from the newest state to the target \[m\].
    pub target_distance: Option<f64>,
    /// The newest state is stale.
    pub stale: bool,
    /// Episodes finished.
    pub episodes_done: u32,
    /// Episodes to fly.
    pub episodes: u32,
    /// Companion counters.
    pub stats: CompanionStats,
}

impl Status {
    /// The status line, with the link's counters when given
    /// (rx = frames received, drop = sequence gaps, err = reception errors,
    /// refused = refused by the mapping and by the companion).
    pub fn line(&self, link: Option<&LinkStats>) -> String {
        let mode = match (self.mode, self.armed) {
            (_, None) => "no vehicle".to_string(),
            (Some(m), Some(a)) => format!("{m:?}{}", if a { " armed" } else { "" }).to_uppercase(),
            (None, Some(a)) => {
                format!("mode {}{}", self.custom_mode, if a { " ARMED" } else { "" })
            }
        };
        let mut s = mode;
        match self.position {
            Some([x, z]) => s += &format!("  x {x:6.2} m  h {:6.2} m", -z),
            None => s += "  no state",
        }
        match self.target_distance {
            Some(d) => s += &format!("  target {d:5.2} m"),
            None => s += "  target ?",
        }
        if self.stale {
            s += "  STALE";
        }
        if self.episodes == u32::MAX {
            s += &format!("  ep {}", self.episodes_done);
        } else {
            s += &format!("  ep {}/{}", self.episodes_done, self.episodes);
        }
        let refused = self.stats.refused() + link.map_or(0, |l| l.refused);
        match link {
            Some(l) => {
                s += &format!(
                    "  rx {} drop {} err {} refused {}",
                    l.frames,
                    l.dropped,
                    l.errors(),
                    refused
                )
            }
            None => s += &format!("  rx {} refused {}", self.stats.messages, refused),
        }
        s
    }
}

impl fmt::Display for Status {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.line(None))
    }
}

/// What was requested from the vehicle.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Request {
    /// ARM_DISARM 1.
    Arm,
    /// DO_SET_MODE OFFBOARD.
    Offboard,
    /// DO_SET_MODE AUTO.
    Auto,
    /// ARM_DISARM 0.
    Disarm,
    /// SET_POSITION_TARGET_LOCAL_NED.
    Target,
}

/// One answered state (or, while the vehicle flies itself, one observed
/// state), for recorders and on-site adaptation.
#[derive(Clone, Debug, PartialEq)]
pub struct Step {
    /// The state's time stamp [ms since vehicle boot].
    pub time_boot_ms: u32,
    /// The estimate (SI, NED).
    pub state: NedState,
    /// The target used (x north, z down) \[m\].
    pub target: [f32; 2],
    /// The observation given to the policy.
    pub obs: Obs,
    /// The policy's action; `None` when the state was not answered because
    /// the vehicle flies itself.
    pub action: Option<Action>,
    /// The thrust sent [rear, front], if any.
    pub thrust_setpoint: Option<[f32; 2]>,
    /// The policy's history was reset just before it acted on this state
    /// (always false when `action` is `None`): with it, a listener can
    /// rebuild exactly the inputs a history policy saw (on-site adaptation
    /// trains on them) without re-deriving the companion's reset rules.
    pub history_reset: bool,
}

/// Why the companion is done.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DoneReason {
    /// The configured number of episodes has been flown.
    Episodes(u32),
    /// Shutdown was requested; `confirmed` when a heartbeat showed the
    /// vehicle disarmed (or, with [`OnShutdown::HandBack`], out of OFFBOARD).
    Shutdown {
        /// The vehicle is known to be disarmed / handed back.
        confirmed: bool,
    },
}

/// Something for the driver to report.
#[derive(Clone, Debug, PartialEq)]
pub enum Event {
    /// The first message of the vehicle system.
    VehicleFound {
        /// System id.
        sysid: u8,
        /// Component id.
        compid: u8,
    },
    /// The first complete state.
    FirstState {
        /// Its time stamp [ms since vehicle boot].
        time_boot_ms: u32,
    },
    /// The vehicle's heartbeat changed arming or mode.
    VehicleMode {
        /// Armed.
        armed: bool,
        /// Mode, if the profile knows it.
        mode: Option<Mode>,
        /// Raw custom_mode.
        custom_mode: u32,
    },
    /// A command or target was sent.
    Requested(Request),
    /// The vehicle acknowledged a command.
    CommandAck {
        /// MAV_CMD.
        command: u16,
        /// Result.
        result: AckResult,
    },
    /// The vehicle reported a new target (x north, z down) \[m\].
    TargetChanged {
        /// North \[m\].
        x: f32,
        /// Down \[m\].
        z: f32,
    },
    /// An episode began (the vehicle armed), counted from 1.
    EpisodeStarted(u32),
    /// An episode ended (the vehicle disarmed), counted from 1.
    EpisodeEnded(u32),
    /// The newest state went stale: setpoints and commands stop.
    LinkLost,
    /// States arrive again.
    LinkRestored,
    /// STATUSTEXT from the vehicle.
    VehicleText {
        /// MAV_SEVERITY.
        severity: Severity,
        /// Text.
        text: String,
    },
    /// Periodic status.
    Status(Status),
    /// Control was handed back to AUTO: no more setpoints in this rollout.
    HandedBack(HandBack),
    /// After an envelope hand-back, the policy takes control again.
    ControlResumed,
    /// A state was answered (only with [`CompanionConfig::step_events`]).
    Step(Box<Step>),
    /// SERVO_OUTPUT_RAW of the vehicle: the thrust commanded during the step
    /// that ended at `time_usec` (only with [`CompanionConfig::step_events`]).
    Servo {
        /// 1000 × time_boot_ms of the state it belongs to \[µs\] (wraps after 71 min).
        time_usec: u32,
        /// servo1_raw (rear), servo2_raw (front) [µs PWM].
        servo_raw: [u16; 2],
    },
    /// Finished; nothing more will be requested from the vehicle.
    Done(DoneReason),
}

/// Why control went back to the vehicle.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum HandBack {
    /// The safety envelope tripped.
    Envelope(EnvelopeTrip),
    /// Shutdown with [`OnShutdown::HandBack`].
    Shutdown,
}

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

#[derive(Clone, Copy, Debug)]
struct Shutdown {
    deadline: Instant,
    /// When the disarm (or AUTO) request is repeated.
    next_repeat: Instant,
    /// Handing back to AUTO rather than disarming.
    hand_back: bool,
}

/// The companion state machine.
pub struct Companion {
    cfg: CompanionConfig,
    policy: Box<dyn Policy>,
    tx: VecDeque<CompanionMsg>,
    events: VecDeque<Event>,
    next_heartbeat: Option<Instant>,
    next_status: Option<Instant>,
    vehicle_sysid: Option<u8>,
    heard: bool,
    armed: Option<bool>,
    mode: Option<Mode>,
    custom_mode: u32,
    vehicle_target: Option<[f32; 2]>,
    pending: Option<Pending>,
    newest: Option<Newest>,
    have_state: bool,
    last_state_rx: Option<Instant>,
    stale: bool,
    position: Option<[f64; 2]>,
    servo: Option<[u16; 2]>,
    in_episode: bool,
    episodes_started: u32,
    episodes_done: u32,
    next_retry: Option<Instant>,
    shutdown: Option<Shutdown>,
    done: Option<DoneReason>,
    stats: CompanionStats,
    pilot: Pilot,
    trip: Option<Trip>,
    /// The motors follow our setpoints: the last SERVO_OUTPUT_RAW showed the
    /// thrust we sent for the state before it.
    following: bool,
    /// The last two complete states: time stamp and the thrust sent for it.
    answered: [Option<(u32, Option<[f32; 2]>)>; 2],
    /// `time_boot_ms` of the state the policy last acted on, while its
    /// history is this flight's continuous past; `None` after anything that
    /// breaks that (see [`HISTORY_GAP_MS`]).
    policy_step: Option<u32>,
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
            vehicle_sysid: config.vehicle_sysid,
            pilot: config.pilot,
            trip: None,
            following: false,
            answered: [None, None],
            policy_step: None,
            cfg: config,
            policy,
            tx: VecDeque::new(),
            events: VecDeque::new(),
            next_heartbeat: None,
            next_status: None,
            heard: false,
            armed: None,
            mode: None,
            custom_mode: 0,
            vehicle_target: None,
            pending: None,
            newest: None,
            have_state: false,
            last_state_rx: None,
            stale: false,
            position: None,
            servo: None,
            in_episode: false,
            episodes_started: 0,
            episodes_done: 0,
            next_retry: None,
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
        self.vehicle_sysid
    }

    /// Whether anything has been heard from the vehicle system.
    pub fn heard_vehicle(&self) -> bool {
        self.heard
    }

    /// Whether a state has been received.
    pub fn has_state(&self) -> bool {
        self.have_state
    }

    /// Why the companion is done, once it is.
    pub fn done(&self) -> Option<DoneReason> {
        self.done
    }

    /// Who flies now.
    pub fn pilot(&self) -> Pilot {
        self.pilot
    }

    /// True while the policy flies: [`Pilot::Policy`] and no envelope
    /// hand-back in force.
    pub fn policy_flies(&self) -> bool {
        self.pilot == Pilot::Policy && self.trip.is_none()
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
        if pilot != self.pilot {
            self.pilot = pilot;
            self.following = false;
            self.next_retry = None;
            if matches!(pilot, Pilot::Vehicle { .. }) {
                self.trip = None;
            }
        }
        self.drive(now);
    }

    /// Makes a companion that is done (after its episodes or a shutdown)
    /// active again with `pilot`, keeping its link state and counters, so a
    /// driver can run it once more (e.g. the next rollout of an adaptation).
    pub fn restart(&mut self, now: Instant, pilot: Pilot) {
        self.done = None;
        self.shutdown = None;
        self.trip = None;
        self.episodes_done = 0;
        self.pilot = pilot;
        self.following = false;
        self.next_retry = None;
        self.clock(now);
        self.drive(now);
    }

    /// The last SERVO_OUTPUT_RAW servo1/servo2 \[µs\], if any.
    pub fn servo_output(&self) -> Option<[u16; 2]> {
        self.servo
    }

    /// The current status snapshot.
    pub fn status(&self) -> Status {
        let target = self.target();
        let target_distance = match (self.position, target) {
            (Some([x, z]), Some([tx, tz])) => Some((x - f64::from(tx)).hypot(z - f64::from(tz))),
            _ => None,
        };
        Status {
            vehicle: self.vehicle_sysid(),
            armed: self.armed,
            mode: self.mode,
            custom_mode: self.custom_mode,
            position: self.position,
            target,
            target_distance,
            stale: self.stale,
            episodes_done: self.episodes_done,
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
                self.servo = Some(servo_raw);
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
        if self.next_heartbeat.is_some_and(|t| now >= t) {
            self.send(CompanionMsg::Heartbeat);
            self.next_heartbeat = self
                .next_heartbeat
                .map(|t| next_tick(t, now, self.cfg.heartbeat_period));
        }
        if self.next_status.is_some_and(|t| now >= t) {
            self.events.push_back(Event::Status(self.status()));
            self.next_status = self
                .next_status
                .map(|t| next_tick(t, now, self.cfg.status_period));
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
            self.pilot = Pilot::Vehicle { arm: false };
            self.following = false;
            let in_offboard = self.armed == Some(true) && self.mode != Some(Mode::Auto);
            if !self.have_state || !in_offboard {
                self.finish(DoneReason::Shutdown {
                    confirmed: self.have_state && self.armed.is_some(),
                });
                return;
            }
            self.send_auto();
            self.events.push_back(Event::HandedBack(HandBack::Shutdown));
            self.shutdown = Some(Shutdown {
                deadline: now + self.cfg.shutdown_grace,
                next_repeat: now + DISARM_REPEAT,
                hand_back: true,
            });
            return;
        }
        if !self.have_state {
            // Nothing may be commanded before the first state.
            self.finish(DoneReason::Shutdown {
                confirmed: self.armed == Some(false),
            });
            return;
        }
        self.send_disarm();
        if self.armed == Some(false) {
            self.finish(DoneReason::Shutdown { confirmed: true });
            return;
        }
        self.shutdown = Some(Shutdown {
            deadline: now + self.cfg.shutdown_grace,
            next_repeat: now + DISARM_REPEAT,
            hand_back: false,
        });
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
        let mut t = [self.next_heartbeat, self.next_status]
            .into_iter()
            .flatten()
            .min();
        let mut add = |x: Option<Instant>| {
            if let Some(x) = x {
                t = Some(t.map_or(x, |t: Instant| t.min(x)));
            }
        };
        if self.have_state && !self.stale {
            add(self.last_state_rx.map(|r| r + self.cfg.stale_after));
        }
        if let Some(s) = self.shutdown {
            if self.done.is_none() {
                add(Some(s.deadline.min(s.next_repeat)));
            }
        } else if self.commanding() {
            add(self.next_retry);
        }
        t
    }

    // ---- internals ----

    fn clock(&mut self, now: Instant) {
        if self.next_heartbeat.is_none() {
            self.next_heartbeat = Some(now + self.cfg.heartbeat_period);
            self.next_status = Some(now + self.cfg.status_period);
        }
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
        if let Some(sys) = self.vehicle_sysid {
            self.request(Request::Disarm, CompanionMsg::arm(sys, false));
        }
    }

    fn send_auto(&mut self) {
        if let Some(sys) = self.vehicle_sysid {
            self.request(Request::Auto, CompanionMsg::set_mode(sys, Mode::Auto));
        }
    }

    fn finish(&mut self, reason: DoneReason) {
        if self.done.is_none() {
            self.done = Some(reason);
            self.shutdown = None;
            self.next_retry = None;
            self.events.push_back(Event::Done(reason));
        }
    }

    fn accept_sender(&mut self, env: &Envelope<VehicleMsg>) -> bool {
        match self.vehicle_sysid {
            Some(s) if s != env.sysid => return false,
            Some(_) => {}
            None => self.vehicle_sysid = Some(env.sysid),
        }
        if self.cfg.vehicle_compid.is_some_and(|c| c != env.compid) {
            return false;
        }
        if !self.heard {
            self.heard = true;
            self.events.push_back(Event::VehicleFound {
                sysid: env.sysid,
                compid: env.compid,
            });
        }
        true
    }

    /// The target flown to: the configured one, else the vehicle's.
    fn target(&self) -> Option<[f32; 2]> {
        self.cfg.target.or(self.vehicle_target)
    }

    /// Active: past the first state, not done, not shutting down.
    fn active(&self) -> bool {
        self.have_state && self.done.is_none() && self.shutdown.is_none()
    }

    /// Arm/mode requests may go out now.
    fn commanding(&self) -> bool {
        self.active() && !self.stale && self.episodes_done < self.cfg.episodes
    }

    fn on_heartbeat(&mut self, armed: bool, mode: Option<Mode>, custom_mode: u32) {
        let changed =
            self.armed != Some(armed) || self.mode != mode || self.custom_mode != custom_mode;
        self.armed = Some(armed);
        self.mode = mode;
        self.custom_mode = custom_mode;
        if changed {
            self.policy_step = None;
            self.events.push_back(Event::VehicleMode {
                armed,
                mode,
                custom_mode,
            });
            // React to the new situation now rather than at the next retry.
            self.next_retry = None;
            if self.cfg.lockstep && armed && mode == Some(Mode::Offboard) {
                if let Some(n) = &mut self.newest {
                    n.pacing_changed = true;
                }
            }
        }
        if self.have_state {
            self.track_episode(armed);
        }
        if let Some(s) = self.shutdown {
            if !armed || (s.hand_back && mode.is_some_and(|m| m != Mode::Offboard)) {
                self.finish(DoneReason::Shutdown { confirmed: true });
            }
        }
        if changed && mode != Some(Mode::Offboard) {
            self.following = false;
        }
    }

    fn track_episode(&mut self, armed: bool) {
        if armed != self.in_episode {
            // A new flight: the envelope and the policy's history start afresh.
            self.trip = None;
            self.following = false;
            self.policy_step = None;
        }
        if armed && !self.in_episode {
            self.in_episode = true;
            self.episodes_started += 1;
            self.events
                .push_back(Event::EpisodeStarted(self.episodes_started));
        } else if !armed && self.in_episode {
            self.in_episode = false;
            self.episodes_done += 1;
            self.events
                .push_back(Event::EpisodeEnded(self.episodes_done));
            if self.episodes_done >= self.cfg.episodes && self.shutdown.is_none() {
                self.finish(DoneReason::Episodes(self.episodes_done));
            }
        }
    }

    fn on_target(&mut self, target: [f32; 2]) {
        if self.vehicle_target != Some(target) {
            self.vehicle_target = Some(target);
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
        if let Some(sys) = self.vehicle_sysid {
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
        let reassembling = self.pending.is_some_and(|p| p.time_boot_ms == t);
        if let Some(n) = &mut self.newest {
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
        match &mut self.pending {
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
        if let Some(p) = self.pending {
            if let (Some(a), Some(q)) = (p.attitude, p.position) {
                self.pending = None;
                self.on_state(now, t, p.first_rx, a, q);
            }
        }
    }

    /// SERVO_OUTPUT_RAW of the state stamped `time_usec`: the thrust applied
    /// during the step before it, i.e. our answer to the state before.
    fn on_servo(&mut self, time_usec: u32, raw: [u16; 2]) {
        let [prev, cur] = self.answered;
        let Some((t, _)) = cur else {
            return;
        };
        if t.wrapping_mul(1000) != time_usec {
            return;
        }
        self.following = match prev {
            Some((_, Some(u))) => raw == [thrust_to_pwm(u[0]), thrust_to_pwm(u[1])],
            _ => false,
        };
        if !self.following {
            // The motors did not fly our last setpoint (the motor-off fall
            // after a throw, AUTO): the step is not in the policy's past.
            self.policy_step = None;
        }
    }

    fn note_answer(&mut self, t: u32, thrust: Option<[f32; 2]>) {
        if self.answered[1].is_some_and(|(t1, _)| t1 == t) {
            self.answered[1] = Some((t, thrust));
        } else {
            self.answered = [self.answered[1], Some((t, thrust))];
        }
    }

    /// Trips or lifts the envelope for `state`; true while the policy flies.
    fn envelope(&mut self, now: Instant, state: &NedState) -> bool {
        if self.pilot != Pilot::Policy {
            return false;
        }
        let Some(env) = self.cfg.envelope else {
            return true;
        };
        let box_m = self.cfg.box_size_px.map(|v| v / PX_PER_M);
        match self.trip {
            None => {
                if !(self.following && self.in_episode) {
                    return true;
                }
                let Some(why) = env.check(state, box_m, 1.0) else {
                    return true;
                };
                self.trip = Some(Trip { at: now });
                self.following = false;
                self.stats.envelope_trips += 1;
                self.events
                    .push_back(Event::HandedBack(HandBack::Envelope(why)));
                self.next_retry = None;
                false
            }
            Some(trip) => {
                let held = env
                    .resume_after
                    .is_some_and(|d| now.saturating_duration_since(trip.at) >= d);
                let auto = self.armed == Some(true) && self.mode == Some(Mode::Auto);
                if held && auto && env.check(state, box_m, 2.0).is_none() {
                    self.trip = None;
                    self.events.push_back(Event::ControlResumed);
                    self.next_retry = None;
                }
                // This state is answered by AUTO either way; OFFBOARD is
                // requested from the next one on.
                false
            }
        }
    }

    /// The newest state was received at `now`.
    fn fresh(&mut self, now: Instant) {
        self.last_state_rx = Some(now);
        if self.stale {
            self.stale = false;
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
        self.newest = Some(Newest {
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
        self.position = Some([state.x, state.z]);
        self.fresh(now);
        if !self.have_state {
            self.have_state = true;
            self.events.push_back(Event::FirstState { time_boot_ms: t });
            if self.armed == Some(true) {
                self.track_episode(true);
            }
            if let Some(want) = self.cfg.target {
                if self.vehicle_target != Some(want) {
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
            self.policy_step = None;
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
            .policy_step
            .is_some_and(|p| t > p && t - p <= HISTORY_GAP_MS);
        if !continuous {
            self.policy.reset();
            self.stats.history_resets += 1;
        }
        self.policy_step = Some(t);
        let action = self.policy.act(&obs);
        if !action.iter().all(|a| a.is_finite()) {
            self.stats.nonfinite_actions += 1;
            return;
        }
        let thrust_setpoint = [action_to_thrust(action[0]), action_to_thrust(action[1])];
        let setpoint = CompanionMsg::ActuatorControls {
            time_usec: u64::from(t) * 1000,
            thrust_setpoint,
            armed: self.armed == Some(true),
            lockstep: self.cfg.lockstep,
        };
        self.send(setpoint.clone());
        self.note_answer(t, Some(thrust_setpoint));
        if let Some(n) = &mut self.newest {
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
        if self.have_state && !self.stale {
            if let Some(rx) = self.last_state_rx {
                if now.saturating_duration_since(rx) >= self.cfg.stale_after {
                    self.stale = true;
                    self.policy_step = None;
                    self.stats.link_losses += 1;
                    self.events.push_back(Event::LinkLost);
                }
            }
        }
        if let Some(s) = self.shutdown {
            if now >= s.deadline {
                self.finish(DoneReason::Shutdown { confirmed: false });
            } else if now >= s.next_repeat {
                if s.hand_back {
                    self.send_auto();
                } else {
                    self.send_disarm();
                }
                self.shutdown = Some(Shutdown {
                    next_repeat: next_tick(s.next_repeat, now, DISARM_REPEAT),
                    ..s
                });
            }
            return;
        }
        if !self.commanding() {
            return;
        }
        let armed = self.armed == Some(true);
        let (want_arm, want_mode) = match (self.pilot, self.trip) {
            (Pilot::Policy, None) => (true, Mode::Offboard),
            // Handed back: AUTO holds the vehicle; never arm it for AUTO.
            (Pilot::Policy, Some(_)) => (false, Mode::Auto),
            (Pilot::Vehicle { arm }, _) => (arm, Mode::Auto),
        };
        // Arming before a target is known would start an episode whose
        // first states cannot be observed (no target, no observation).
        let need_arm = want_arm && !armed && self.target().is_some();
        let need_mode = self.mode != Some(want_mode) && (want_arm || armed);
        if !need_arm && !need_mode {
            self.next_retry = None;
            return;
        }
        if self.next_retry.is_some_and(|t| now < t) {
            return;
        }
        let Some(sys) = self.vehicle_sysid else {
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
        self.next_retry = Some(now + self.cfg.command_retry);
    }
}

/// The tick after `due` for a timer of `period`, skipping missed ticks so a
/// late call does not cause a burst.
fn next_tick(due: Instant, now: Instant, period: Duration) -> Instant {
    let next = due + period;
    if next > now {
        next
    } else {
        now + period
    }
}
