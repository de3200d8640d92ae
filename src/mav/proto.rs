//! The planar MAVLink profile (contract version 1) as plain Rust types.
//!
//! One variant per MAVLink message of the profile, in SI/NED units exactly as
//! the fields travel (f32 where MAVLink carries f32). The companion and
//! vehicle state machines consume and produce these; the mapping module
//! turns them into and out of MAVLink frames. Nothing here does I/O.

/// Vehicle flight mode, carried in HEARTBEAT.custom_mode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "UPPERCASE")]
pub enum Mode {
    /// Motors off; the vehicle is held frozen (no physics).
    Idle = 0,
    /// The companion drives the motors.
    Offboard = 1,
    /// The vehicle's own controller flies to the current target.
    Auto = 2,
}

impl Mode {
    /// The custom_mode number of this mode.
    pub fn custom_mode(self) -> u32 {
        self as u32
    }

    /// The mode for a custom_mode number, if the profile knows it.
    pub fn from_custom_mode(m: u32) -> Option<Mode> {
        match m {
            0 => Some(Mode::Idle),
            1 => Some(Mode::Offboard),
            2 => Some(Mode::Auto),
            _ => None,
        }
    }
}

/// COMMAND_ACK results the profile uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum AckResult {
    /// MAV_RESULT_ACCEPTED.
    Accepted,
    /// MAV_RESULT_DENIED: bad parameters.
    Denied,
    /// MAV_RESULT_UNSUPPORTED: unknown command.
    Unsupported,
    /// Any other MAV_RESULT value (raw).
    Other(u8),
}

/// Component id a companion computer sends from
/// (MAV_COMP_ID_ONBOARD_COMPUTER).
pub const COMPANION_COMPID: u8 = 191;

/// Component id of the vehicle's autopilot (MAV_COMP_ID_AUTOPILOT1).
pub const AUTOPILOT_COMPID: u8 = 1;

/// An episode that ends at its time limit at most this far from its target
/// has arrived \[m\] (the demo's and the soak's pass rule).
pub const ARRIVAL_RADIUS_M: f64 = 0.5;

/// MAV_CMD_COMPONENT_ARM_DISARM.
pub const CMD_ARM_DISARM: u16 = 400;
/// MAV_CMD_DO_SET_MODE.
pub const CMD_DO_SET_MODE: u16 = 176;

/// STATUSTEXT severity (MAV_SEVERITY numbering: 0 emergency … 7 debug).
pub type Severity = u8;
/// MAV_SEVERITY_INFO.
pub const SEVERITY_INFO: Severity = 6;
/// MAV_SEVERITY_NOTICE.
pub const SEVERITY_NOTICE: Severity = 5;
/// MAV_SEVERITY_WARNING.
pub const SEVERITY_WARNING: Severity = 4;

/// Messages a vehicle sends.
#[derive(Clone, Debug, PartialEq)]
pub enum VehicleMsg {
    /// HEARTBEAT from the vehicle (type QUADROTOR, autopilot GENERIC).
    Heartbeat {
        /// base_mode has SAFETY_ARMED.
        armed: bool,
        /// custom_mode (with CUSTOM_MODE_ENABLED set); `None` if unknown.
        mode: Option<Mode>,
        /// The raw custom_mode, for reporting unknown modes.
        custom_mode: u32,
    },
    /// ATTITUDE: pitch and pitch rate (the other angles and rates are 0).
    Attitude {
        /// Shared state time stamp [ms since boot].
        time_boot_ms: u32,
        /// Pitch θ \[rad\], positive nose-up.
        pitch: f32,
        /// Pitch rate q [rad/s].
        pitch_rate: f32,
    },
    /// LOCAL_POSITION_NED in the North–Down plane.
    LocalPosition {
        /// Shared state time stamp [ms since boot].
        time_boot_ms: u32,
        /// North \[m\].
        x: f32,
        /// Down \[m\].
        z: f32,
        /// North velocity [m/s].
        vx: f32,
        /// Down velocity [m/s].
        vz: f32,
    },
    /// SERVO_OUTPUT_RAW: the commanded thrust of the step that ended in this state.
    ServoOutput {
        /// 1000 × time_boot_ms \[µs\].
        time_usec: u32,
        /// servo1_raw (rear) and servo2_raw (front) [µs PWM], 1000 + 1000·u.
        servo_raw: [u16; 2],
    },
    /// POSITION_TARGET_LOCAL_NED: the current target.
    Target {
        /// [ms since boot].
        time_boot_ms: u32,
        /// North \[m\].
        x: f32,
        /// Down \[m\].
        z: f32,
    },
    /// COMMAND_ACK.
    CommandAck {
        /// The MAV_CMD acknowledged.
        command: u16,
        /// The result.
        result: AckResult,
    },
    /// STATUSTEXT.
    StatusText {
        /// MAV_SEVERITY.
        severity: Severity,
        /// The text (at most 50 bytes travel).
        text: String,
    },
}

/// Messages a companion sends.
#[derive(Clone, Debug, PartialEq)]
pub enum CompanionMsg {
    /// HEARTBEAT from the companion (type ONBOARD_CONTROLLER, autopilot INVALID).
    Heartbeat,
    /// HIL_ACTUATOR_CONTROLS answering one state.
    ActuatorControls {
        /// 1000 × time_boot_ms of the state answered \[µs\].
        time_usec: u64,
        /// Normalised thrust setpoint, [rear (motor 1), front (motor 2)] in [0, 1].
        thrust_setpoint: [f32; 2],
        /// mode has SAFETY_ARMED.
        armed: bool,
        /// flags bit 0 (LOCKSTEP).
        lockstep: bool,
    },
    /// SET_POSITION_TARGET_LOCAL_NED (position-only).
    SetTarget {
        /// target_system (the vehicle; 0 = broadcast).
        target_system: u8,
        /// North \[m\].
        x: f32,
        /// Down \[m\].
        z: f32,
    },
    /// COMMAND_LONG.
    Command {
        /// target_system (0 = broadcast).
        target_system: u8,
        /// MAV_CMD.
        command: u16,
        /// param1..param7.
        params: [f32; 7],
    },
}

impl CompanionMsg {
    /// COMMAND_LONG ARM_DISARM to `target_system`.
    pub fn arm(target_system: u8, arm: bool) -> Self {
        let mut params = [0.0; 7];
        params[0] = if arm { 1.0 } else { 0.0 };
        CompanionMsg::Command {
            target_system,
            command: CMD_ARM_DISARM,
            params,
        }
    }

    /// COMMAND_LONG DO_SET_MODE to `target_system` (param1 bit 0 set, param2 = custom mode).
    pub fn set_mode(target_system: u8, mode: Mode) -> Self {
        let mut params = [0.0; 7];
        params[0] = 1.0;
        params[1] = mode.custom_mode() as f32;
        CompanionMsg::Command {
            target_system,
            command: CMD_DO_SET_MODE,
            params,
        }
    }
}

/// A message with the sender's MAVLink identity.
#[derive(Clone, Debug, PartialEq)]
pub struct Envelope<M> {
    /// Sender system id.
    pub sysid: u8,
    /// Sender component id.
    pub compid: u8,
    /// The message.
    pub msg: M,
}
