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
//!
//! # Readings of the contract where it leaves room
//!
//! 1. `time_boot_ms` counts 60 Hz ticks, not wall time: in real time the
//!    two agree; in lockstep it is the physics clock. Re-sent states keep
//!    their stamp.
//! 2. States are sent while disarmed and frozen (60 Hz), so a companion that
//!    waits for a state before its first command can start.
//! 3. Arming in IDLE switches to AUTO; DO_SET_MODE OFFBOARD/AUTO is accepted
//!    while disarmed and decides how the next episode flies.
//! 4. IDLE requested during an episode is DENIED (it would freeze the drone
//!    in mid-air); disarming is the way to cut the motors.
//! 5. Disarming in flight keeps the physics running with the motors off;
//!    re-arming in flight resumes the mode without a new episode.
//! 6. Lockstep clocks the fall steps only in OFFBOARD; in AUTO the fall runs
//!    at wall-clock pace like the rest of AUTO (nobody may be answering).
//! 7. Entering lockstep pacing (arming or OFFBOARD) re-sends the current
//!    state at once, as its answer may already have been consumed.
//! 8. Controls answering fall states are the "last valid controls" for the
//!    first motor step; arming starts a fresh OFFBOARD period.
//! 9. The OFFBOARD timer runs only during an episode; it starts at the
//!    OFFBOARD request or arming, whichever is later.
//! 10. Between episodes the vehicle shows the next episode's start state
//!     (pre-throw, frozen) and target; a target set then applies to it.
//! 11. A control "matches" when |time_usec − 1000·time_boot_ms| ≤ 8333 µs;
//!     real-time mode takes any valid control, newest arrival wins.
//! 12. ARM_DISARM param1 must be exactly 1 or 0; DO_SET_MODE param1 must be
//!     a non-negative number with bit 0 set and param2 an integer 0–2;
//!     anything else is DENIED. The ACK precedes the messages the command
//!     causes (HEARTBEAT, STATUSTEXT, state).
//! 13. Wall-clock ticks more than 3 periods late are skipped, not replayed
//!     in a burst.

pub mod config;
pub mod machine;

#[cfg(test)]
mod tests;

pub use config::{ParamsFn, TargetSource, TaskSource, VehicleConfig};
pub use machine::{
    time_boot_ms, EndReason, EpisodeReport, Vehicle, VehicleEvent, VehicleStats, HEARTBEAT_PERIOD,
    LOCKSTEP_RESEND, LOCKSTEP_TOLERANCE_US, OFFBOARD_TIMEOUT, PHYSICS_HZ, TARGET_PERIOD,
};
