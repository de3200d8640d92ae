//! What the companion tells its driver: events, the status snapshot,
//! answered steps and counters. Plain data, so drivers, recorders and tests
//! can hold and compare them without the machine.

use std::fmt;

use crate::frames::NedState;
use crate::mav::proto::{AckResult, Mode, Severity};
use crate::mav::LinkStats;
use crate::sim::{Action, Obs};

use super::config::EnvelopeTrip;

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
    /// vehicle disarmed (or, with [`OnShutdown::HandBack`](super::OnShutdown::HandBack), out of OFFBOARD).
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
    /// A state was answered (only with [`CompanionConfig::step_events`](super::CompanionConfig::step_events)).
    Step(Box<Step>),
    /// SERVO_OUTPUT_RAW of the vehicle: the thrust commanded during the step
    /// that ended at `time_usec` (only with [`CompanionConfig::step_events`](super::CompanionConfig::step_events)).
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
    /// Shutdown with [`OnShutdown::HandBack`](super::OnShutdown::HandBack).
    Shutdown,
}
