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
//!
//! # Layout
//!
//! | file | holds |
//! | --- | --- |
//! | [`config`] | [`CompanionConfig`], [`Pilot`], [`OnShutdown`], [`SafetyEnvelope`] and their validation |
//! | [`events`] | [`Event`] and what it carries ([`Status`], [`Step`], [`DoneReason`], ...), [`CompanionStats`] |
//! | [`machine`] | [`Companion`]: the state machine, `handle_*` and `poll_*` with an explicit `now` |
//! | `timers.rs` | the table of the machine's deadlines behind [`Companion::poll_timeout`] |
//! | [`pairs`] | [`pairs::Pairer`]: states paired with the servo output that followed them |
//! | [`record`] | [`record::Recorder`]: demonstration pairs from an AUTO flight's events (`metafly record`) |
//! | [`score`] | [`score::Scorer`]: whole evaluation episodes scored from the events (`metafly adapt`) |
//! | `test_events.rs` | event fixtures for the unit tests of these consumers |
//! | `tests.rs` | the machine against a scripted vehicle over virtual time |

pub mod config;
pub mod events;
pub mod machine;
pub mod pairs;
pub mod record;
pub mod score;
#[cfg(test)]
pub(crate) mod test_events;
#[cfg(test)]
mod tests;
mod timers;

pub use config::{CompanionConfig, ConfigError, EnvelopeTrip, OnShutdown, Pilot, SafetyEnvelope};
pub use events::{CompanionStats, DoneReason, Event, HandBack, Request, Status, Step};
pub use machine::{Companion, HISTORY_GAP_MS};
