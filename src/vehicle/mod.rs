//! The SITL vehicle state machine: modes, arming, AUTO controller, lockstep
//! and episodes, speaking MAVLink contract v1 as the planar protocol types
//! of [`crate::mav::proto`] (never generated MAVLink types). Sans-IO in the
//! style of quinn-proto: the driver feeds messages and time, and drains
//! messages and events.
//!
//! # Behaviour
//!
//! * **Boot**: disarmed, IDLE, the first episode's start state frozen.
//!   HEARTBEAT, POSITION_TARGET_LOCAL_NED and a state go out at once.
//! * **Clock**: the vehicle counts 60 Hz *ticks*; a tick is one physics
//!   sub-step in flight or one frozen-state resend while waiting. Every state
//!   carries `time_boot_ms = round(ticks·1000/60)` (see [`time_boot_ms`]),
//!   which never resets; in lockstep it advances by exactly one physics step
//!   per step, whatever the wall clock does. SERVO_OUTPUT_RAW.time_usec is
//!   1000·time_boot_ms (wrapping like the u32 field).
//! * **States**: ATTITUDE, LOCAL_POSITION_NED, SERVO_OUTPUT_RAW with one
//!   time stamp, after every tick. The servo values are the commanded u of
//!   the step that just ended (0 during the throw and fall and while
//!   disarmed), as `frames::thrust_to_pwm`.
//! * **Periodic**: HEARTBEAT every 1 s and at once on a mode or arming
//!   change; the target every 1 s and at once on a change.
//! * **Commands** addressed to its sysid or 0 get a COMMAND_ACK (first,
//!   before anything they cause): ARM_DISARM (param1 exactly 1 or 0),
//!   DO_SET_MODE (param1 bit 0, param2 = 0, 1 or 2); bad parameters DENIED,
//!   other commands UNSUPPORTED. Commands for other systems are ignored.
//! * **Episodes**: arming while no episode runs starts one (IDLE becomes
//!   AUTO): the throw and the fall sub-steps run one per tick with the motors
//!   off, then the motors follow the mode. The episode ends at the time limit,
//!   a crash (floor, |pitch| ≥ π/2, non-finite) or leaving the box: the vehicle
//!   disarms, goes IDLE, sends a STATUSTEXT and a [`VehicleEvent`], prepares
//!   the next seed's episode (its start state is what the frozen vehicle now
//!   shows) and announces its target.
//! * **OFFBOARD**: the motors follow the last valid HIL_ACTUATOR_CONTROLS of
//!   this OFFBOARD period (entering OFFBOARD or arming starts a period; until
//!   the first control the current commanded thrust is held). Controls
//!   received during the fall count as received (timer, last value) but move
//!   no motor. 0.5 s without a valid control while an episode runs → AUTO,
//!   HEARTBEAT, STATUSTEXT.
//! * **Refused controls** (outside [0, 1], not finite): counted, never
//!   applied, no timer reset, no lockstep step.
//! * **Lockstep** (config option): while an episode runs in OFFBOARD
//!   (fall steps included), each control whose time_usec is within half a
//!   step of the current state's advances one physics step at once; others
//!   are counted stale. The current state is sent again every 100 ms until
//!   answered. In AUTO and while waiting between episodes the vehicle ticks
//!   at 60 Hz wall-clock pace, as it always does without lockstep.
//! * **Disarm in flight**: motors off (u = 0), physics continues; the
//!   episode ends as the fall does. Arming again in flight restores the
//!   motors without a new episode. IDLE is refused in flight.
//! * **Targets**: SET_POSITION_TARGET_LOCAL_NED strictly inside the box
//!   (0 < x < 8 m, 0 < −z < 8 m) and finite moves the target of the current
//!   (or, while waiting, the upcoming) episode; otherwise it is refused with
//!   a STATUSTEXT. Each new episode starts from its [`TargetSource`].

pub mod config;
pub mod machine;

#[cfg(test)]
mod tests;

pub use config::{ParamsFn, TargetSource, TaskSource, VehicleConfig};
pub use machine::{
    time_boot_ms, EndReason, EpisodeReport, Vehicle, VehicleEvent, VehicleStats, HEARTBEAT_PERIOD,
    LOCKSTEP_RESEND, LOCKSTEP_TOLERANCE_US, OFFBOARD_TIMEOUT, PHYSICS_HZ, TARGET_PERIOD,
};
