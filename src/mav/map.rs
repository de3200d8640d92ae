//! The mapping between the planar protocol ([`super::proto`]) and generated
//! MAVLink `common` messages: the only code in the crate that names
//! `mavlink::dialects::common` types.
//!
//! Outbound, every field of every MAVLink struct is written explicitly
//! (never `..Default::default()`: in mavlink 0.21 a default HEARTBEAT claims
//! to be armed). Inbound, a message is *refused* — with a [`Refusal`] naming
//! the field — when a field the profile reads is not finite or out of range,
//! so such values are counted and never reach a state machine. Fields the
//! profile does not read are ignored, because MAVLink senders legitimately
//! put NaN into "unused" fields.
//!
//! The framing (sequence numbers, CRC, MAVLink 1/2) lives in
//! [`super::codec`], which only sees the opaque [`WireMessage`].

use mavlink::dialects::common as mav;
use mavlink::{
    MAVLinkV1MessageRaw, MAVLinkV2MessageRaw, MavHeader, MavlinkVersion, Message, MessageData,
};

use super::proto::{AckResult, CompanionMsg, Mode, VehicleMsg};

/// MAVLink version 3 in HEARTBEAT.mavlink_version, as every MAVLink 2 sender writes it.
const HEARTBEAT_MAVLINK_VERSION: u8 = 3;

/// STATUSTEXT carries at most this many bytes of text.
pub const STATUSTEXT_LEN: usize = 50;

/// A generated MAVLink message, opaque outside this module.
#[derive(Clone, Debug, PartialEq)]
pub struct WireMessage(mav::MavMessage);

/// Why rust-mavlink could not turn a CRC-valid payload into a message.
#[derive(Clone, Debug, PartialEq)]
pub(crate) enum ParseFault {
    /// The message id is not in the common dialect.
    Unknown,
    /// The payload does not parse (e.g. an enum value the dialect lacks).
    Invalid(String),
}

impl WireMessage {
    /// Parses a CRC-checked payload.
    pub(crate) fn parse(
        version: MavlinkVersion,
        msgid: u32,
        payload: &[u8],
    ) -> Result<Self, ParseFault> {
        match mav::MavMessage::parse(version, msgid, payload) {
            Ok(m) => Ok(WireMessage(m)),
            Err(mavlink::error::ParserError::UnknownMessage { .. }) => Err(ParseFault::Unknown),
            Err(e) => Err(ParseFault::Invalid(e.to_string())),
        }
    }

    /// The MAVLink message name, e.g. `"ATTITUDE"`.
    pub fn name(&self) -> &'static str {
        self.0.message_name()
    }

    /// The MAVLink message id.
    pub fn id(&self) -> u32 {
        self.0.message_id()
    }

    /// Serialises into a MAVLink 2 frame.
    pub(crate) fn serialize_v2(&self, header: MavHeader, raw: &mut MAVLinkV2MessageRaw) {
        raw.serialize_message(header, &self.0);
    }

    /// Serialises into a MAVLink 2 frame marked for signing; the signature
    /// itself is written by [`super::signing::Signer`].
    pub(crate) fn serialize_v2_for_signing(
        &self,
        header: MavHeader,
        raw: &mut MAVLinkV2MessageRaw,
    ) {
        raw.serialize_message_for_signing(header, &self.0);
    }

    /// Serialises into a MAVLink 1 frame. Every message of the profile has an
    /// id below 256; other ids are refused.
    pub(crate) fn serialize_v1(
        &self,
        header: MavHeader,
        raw: &mut MAVLinkV1MessageRaw,
    ) -> Result<(), EncodeError> {
        if self.id() > 255 {
            return Err(EncodeError::NotMavlink1 {
                message: self.name(),
            });
        }
        raw.serialize_message(header, &self.0);
        Ok(())
    }
}

/// The CRC_EXTRA byte of a message id (0 for ids the dialect does not know).
pub(crate) fn extra_crc(msgid: u32) -> u8 {
    mav::MavMessage::extra_crc(msgid)
}

/// Whether the common dialect defines `msgid`. (`extra_crc` cannot tell:
/// COMPONENT_INFORMATION's CRC_EXTRA is 0, the same as "unknown".)
pub(crate) fn is_known(msgid: u32) -> bool {
    mav::MavMessage::default_message_from_id(msgid).is_some()
}

/// Why a received profile message was refused.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum Refusal {
    /// A field the profile reads is NaN or infinite.
    #[error("{field} is not finite ({value})")]
    NonFinite {
        /// MAVLink field name.
        field: &'static str,
        /// The value received.
        value: f32,
    },
    /// A field is outside the range the contract allows.
    #[error("{field} = {value} is outside [{lo}, {hi}]")]
    OutOfRange {
        /// MAVLink field name.
        field: &'static str,
        /// The value received.
        value: f32,
        /// Lowest allowed value.
        lo: f32,
        /// Highest allowed value.
        hi: f32,
    },
    /// A position target in another coordinate frame than MAV_FRAME_LOCAL_NED.
    #[error("coordinate_frame {frame} is not MAV_FRAME_LOCAL_NED (1)")]
    WrongFrame {
        /// The MAV_FRAME received.
        frame: u8,
    },
    /// A position target whose type_mask ignores x or z.
    #[error("type_mask {mask:#06x} ignores the x or z position")]
    NotPositionTarget {
        /// The type_mask received.
        mask: u16,
    },
}

/// Why a CRC-valid, parsed MAVLink message did not map to a profile message.
#[derive(Clone, Debug, PartialEq)]
pub enum MapFault {
    /// A valid MAVLink message that this side of the profile does not use
    /// (e.g. SYS_STATUS, or a HEARTBEAT from a non-autopilot on the companion side).
    OutsideProfile,
    /// A profile message with a value that must not be applied.
    Refused(Refusal),
}

/// A profile message could not be put on the wire.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum EncodeError {
    /// Signing is on but the frame would be MAVLink 1, which has no signature.
    #[error("{message} cannot be signed as MAVLink 1")]
    Unsignable {
        /// MAVLink message name.
        message: &'static str,
    },
    /// A float field is NaN or infinite.
    #[error("{message}.{field} is not finite ({value})")]
    NonFinite {
        /// MAVLink message name.
        message: &'static str,
        /// MAVLink field name.
        field: &'static str,
        /// The value.
        value: f32,
    },
    /// A field is outside the range the contract allows.
    #[error("{message}.{field} = {value} is outside [{lo}, {hi}]")]
    OutOfRange {
        /// MAVLink message name.
        message: &'static str,
        /// MAVLink field name.
        field: &'static str,
        /// The value.
        value: f32,
        /// Lowest allowed value.
        lo: f32,
        /// Highest allowed value.
        hi: f32,
    },
    /// A number that the MAVLink enum has no entry for.
    #[error("{message}: {what} {value} is not a value of the MAVLink common dialect")]
    NoSuchValue {
        /// MAVLink message name.
        message: &'static str,
        /// Which enum (MAV_CMD, MAV_RESULT, MAV_SEVERITY).
        what: &'static str,
        /// The number.
        value: u32,
    },
    /// The message id does not fit a MAVLink 1 header.
    #[error("{message} cannot be sent as MAVLink 1")]
    NotMavlink1 {
        /// MAVLink message name.
        message: &'static str,
    },
}

/// A profile message type that can be put on the wire.
pub trait Outbound {
    /// The generated message. With `checked`, non-finite or out-of-range
    /// fields are an error; without, they are sent as they are (for
    /// fault-injection tests only).
    fn to_wire(&self, checked: bool) -> Result<WireMessage, EncodeError>;
}

/// A profile message type that can be received.
pub trait Inbound: Sized {
    /// The profile message for a parsed MAVLink message, or why not.
    fn from_wire(wire: WireMessage) -> Result<Self, MapFault>;
}

/// Position-only type_mask: ignore velocity, acceleration, yaw and yaw rate.
fn position_only_mask() -> mav::PositionTargetTypemask {
    use mav::PositionTargetTypemask as T;
    T::POSITION_TARGET_TYPEMASK_VX_IGNORE
        | T::POSITION_TARGET_TYPEMASK_VY_IGNORE
        | T::POSITION_TARGET_TYPEMASK_VZ_IGNORE
        | T::POSITION_TARGET_TYPEMASK_AX_IGNORE
        | T::POSITION_TARGET_TYPEMASK_AY_IGNORE
        | T::POSITION_TARGET_TYPEMASK_AZ_IGNORE
        | T::POSITION_TARGET_TYPEMASK_YAW_IGNORE
        | T::POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
}

/// Checks outbound float fields when `checked`.
struct OutCheck {
    checked: bool,
    message: &'static str,
}

impl OutCheck {
    fn finite(&self, field: &'static str, value: f32) -> Result<f32, EncodeError> {
        if self.checked && !value.is_finite() {
            return Err(EncodeError::NonFinite {
                message: self.message,
                field,
                value,
            });
        }
        Ok(value)
    }

    fn unit(&self, field: &'static str, value: f32) -> Result<f32, EncodeError> {
        let value = self.finite(field, value)?;
        if self.checked && !(0.0..=1.0).contains(&value) {
            return Err(EncodeError::OutOfRange {
                message: self.message,
                field,
                value,
                lo: 0.0,
                hi: 1.0,
            });
        }
        Ok(value)
    }
}

/// Inbound field checks.
fn finite_in(field: &'static str, value: f32) -> Result<f32, MapFault> {
    if value.is_finite() {
        Ok(value)
    } else {
        Err(MapFault::Refused(Refusal::NonFinite { field, value }))
    }
}

fn unit_in(field: &'static str, value: f32) -> Result<f32, MapFault> {
    let value = finite_in(field, value)?;
    if (0.0..=1.0).contains(&value) {
        Ok(value)
    } else {
        Err(MapFault::Refused(Refusal::OutOfRange {
            field,
            value,
            lo: 0.0,
            hi: 1.0,
        }))
    }
}

/// A MAV_CMD for a command number. The generated enums implement
/// `num_traits::FromPrimitive`, which this crate does not depend on; parsing
/// a COMMAND_ACK payload with rust-mavlink's own deserialiser performs the
/// same lookup.
fn mav_cmd(message: &'static str, command: u16) -> Result<mav::MavCmd, EncodeError> {
    let [lo, hi] = command.to_le_bytes();
    // Result 0 (ACCEPTED) is valid, so only the command can fail.
    mav::COMMAND_ACK_DATA::deser(MavlinkVersion::V2, &[lo, hi, 0])
        .map(|ack| ack.command)
        .map_err(|_| EncodeError::NoSuchValue {
            message,
            what: "MAV_CMD",
            value: command.into(),
        })
}

fn mav_result(result: AckResult) -> Result<mav::MavResult, EncodeError> {
    let raw = match result {
        AckResult::Accepted => 0,
        AckResult::Denied => 2,
        AckResult::Unsupported => 3,
        AckResult::Other(r) => r,
    };
    // Both fields are enums: carry a valid command (400) next to the result.
    let [lo, hi] = crate::mav::proto::CMD_ARM_DISARM.to_le_bytes();
    mav::COMMAND_ACK_DATA::deser(MavlinkVersion::V2, &[lo, hi, raw])
        .map(|ack| ack.result)
        .map_err(|_| EncodeError::NoSuchValue {
            message: "COMMAND_ACK",
            what: "MAV_RESULT",
            value: raw.into(),
        })
}

fn ack_result(result: mav::MavResult) -> AckResult {
    match result {
        mav::MavResult::MAV_RESULT_ACCEPTED => AckResult::Accepted,
        mav::MavResult::MAV_RESULT_DENIED => AckResult::Denied,
        mav::MavResult::MAV_RESULT_UNSUPPORTED => AckResult::Unsupported,
        other => AckResult::Other(other as u8),
    }
}

fn mav_severity(severity: u8) -> Result<mav::MavSeverity, EncodeError> {
    use mav::MavSeverity as S;
    Ok(match severity {
        0 => S::MAV_SEVERITY_EMERGENCY,
        1 => S::MAV_SEVERITY_ALERT,
        2 => S::MAV_SEVERITY_CRITICAL,
        3 => S::MAV_SEVERITY_ERROR,
        4 => S::MAV_SEVERITY_WARNING,
        5 => S::MAV_SEVERITY_NOTICE,
        6 => S::MAV_SEVERITY_INFO,
        7 => S::MAV_SEVERITY_DEBUG,
        v => {
            return Err(EncodeError::NoSuchValue {
                message: "STATUSTEXT",
                what: "MAV_SEVERITY",
                value: v.into(),
            })
        }
    })
}

/// The text as STATUSTEXT bytes: cut to 50 bytes at a character boundary, NUL-padded.
fn statustext_bytes(text: &str) -> [u8; STATUSTEXT_LEN] {
    let mut end = text.len().min(STATUSTEXT_LEN);
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    let mut out = [0u8; STATUSTEXT_LEN];
    out[..end].copy_from_slice(&text.as_bytes()[..end]);
    out
}

impl Outbound for VehicleMsg {
    fn to_wire(&self, checked: bool) -> Result<WireMessage, EncodeError> {
        use mav::MavModeFlag as F;
        let m = match self {
            VehicleMsg::Heartbeat {
                armed,
                mode,
                custom_mode,
            } => {
                let mut base_mode = F::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
                if *armed {
                    base_mode |= F::MAV_MODE_FLAG_SAFETY_ARMED;
                }
                mav::MavMessage::HEARTBEAT(mav::HEARTBEAT_DATA {
                    custom_mode: mode.map_or(*custom_mode, Mode::custom_mode),
                    mavtype: mav::MavType::MAV_TYPE_QUADROTOR,
                    autopilot: mav::MavAutopilot::MAV_AUTOPILOT_GENERIC,
                    base_mode,
                    system_status: if *armed {
                        mav::MavState::MAV_STATE_ACTIVE
                    } else {
                        mav::MavState::MAV_STATE_STANDBY
                    },
                    mavlink_version: HEARTBEAT_MAVLINK_VERSION,
                })
            }
            VehicleMsg::Attitude {
                time_boot_ms,
                pitch,
                pitch_rate,
            } => {
                let c = OutCheck {
                    checked,
                    message: "ATTITUDE",
                };
                mav::MavMessage::ATTITUDE(mav::ATTITUDE_DATA {
                    time_boot_ms: *time_boot_ms,
                    roll: 0.0,
                    pitch: c.finite("pitch", *pitch)?,
                    yaw: 0.0,
                    rollspeed: 0.0,
                    pitchspeed: c.finite("pitchspeed", *pitch_rate)?,
                    yawspeed: 0.0,
                })
            }
            VehicleMsg::LocalPosition {
                time_boot_ms,
                x,
                z,
                vx,
                vz,
            } => {
                let c = OutCheck {
                    checked,
                    message: "LOCAL_POSITION_NED",
                };
                mav::MavMessage::LOCAL_POSITION_NED(mav::LOCAL_POSITION_NED_DATA {
                    time_boot_ms: *time_boot_ms,
                    x: c.finite("x", *x)?,
                    y: 0.0,
                    z: c.finite("z", *z)?,
                    vx: c.finite("vx", *vx)?,
                    vy: 0.0,
                    vz: c.finite("vz", *vz)?,
                })
            }
            VehicleMsg::ServoOutput {
                time_usec,
                servo_raw,
            } => mav::MavMessage::SERVO_OUTPUT_RAW(mav::SERVO_OUTPUT_RAW_DATA {
                time_usec: *time_usec,
                servo1_raw: servo_raw[0],
                servo2_raw: servo_raw[1],
                servo3_raw: 0,
                servo4_raw: 0,
                servo5_raw: 0,
                servo6_raw: 0,
                servo7_raw: 0,
                servo8_raw: 0,
                port: 0,
            }),
            VehicleMsg::Target { time_boot_ms, x, z } => {
                let c = OutCheck {
                    checked,
                    message: "POSITION_TARGET_LOCAL_NED",
                };
                mav::MavMessage::POSITION_TARGET_LOCAL_NED(mav::POSITION_TARGET_LOCAL_NED_DATA {
                    time_boot_ms: *time_boot_ms,
                    x: c.finite("x", *x)?,
                    y: 0.0,
                    z: c.finite("z", *z)?,
                    vx: 0.0,
                    vy: 0.0,
                    vz: 0.0,
                    afx: 0.0,
                    afy: 0.0,
                    afz: 0.0,
                    yaw: 0.0,
                    yaw_rate: 0.0,
                    type_mask: position_only_mask(),
                    coordinate_frame: mav::MavFrame::MAV_FRAME_LOCAL_NED,
                })
            }
            VehicleMsg::CommandAck { command, result } => {
                mav::MavMessage::COMMAND_ACK(mav::COMMAND_ACK_DATA {
                    command: mav_cmd("COMMAND_ACK", *command)?,
                    result: mav_result(*result)?,
                })
            }
            VehicleMsg::StatusText { severity, text } => {
                mav::MavMessage::STATUSTEXT(mav::STATUSTEXT_DATA {
                    severity: mav_severity(*severity)?,
                    text: mavlink::types::CharArray::new(statustext_bytes(text)),
                })
            }
        };
        Ok(WireMessage(m))
    }
}

impl Outbound for CompanionMsg {
    fn to_wire(&self, checked: bool) -> Result<WireMessage, EncodeError> {
        let m = match self {
            CompanionMsg::Heartbeat => mav::MavMessage::HEARTBEAT(mav::HEARTBEAT_DATA {
                custom_mode: 0,
                mavtype: mav::MavType::MAV_TYPE_ONBOARD_CONTROLLER,
                autopilot: mav::MavAutopilot::MAV_AUTOPILOT_INVALID,
                base_mode: mav::MavModeFlag::empty(),
                system_status: mav::MavState::MAV_STATE_ACTIVE,
                mavlink_version: HEARTBEAT_MAVLINK_VERSION,
            }),
            CompanionMsg::ActuatorControls {
                time_usec,
                thrust_setpoint,
                armed,
                lockstep,
            } => {
                let c = OutCheck {
                    checked,
                    message: "HIL_ACTUATOR_CONTROLS",
                };
                let mut controls = [0.0f32; 16];
                controls[0] = c.unit("controls[0]", thrust_setpoint[0])?;
                controls[1] = c.unit("controls[1]", thrust_setpoint[1])?;
                mav::MavMessage::HIL_ACTUATOR_CONTROLS(mav::HIL_ACTUATOR_CONTROLS_DATA {
                    time_usec: *time_usec,
                    flags: if *lockstep {
                        mav::HilActuatorControlsFlags::HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP
                    } else {
                        mav::HilActuatorControlsFlags::empty()
                    },
                    controls,
                    mode: if *armed {
                        mav::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED
                    } else {
                        mav::MavModeFlag::empty()
                    },
                })
            }
            CompanionMsg::SetTarget {
                target_system,
                x,
                z,
            } => {
                let c = OutCheck {
                    checked,
                    message: "SET_POSITION_TARGET_LOCAL_NED",
                };
                mav::MavMessage::SET_POSITION_TARGET_LOCAL_NED(
                    mav::SET_POSITION_TARGET_LOCAL_NED_DATA {
                        time_boot_ms: 0,
                        x: c.finite("x", *x)?,
                        y: 0.0,
                        z: c.finite("z", *z)?,
                        vx: 0.0,
                        vy: 0.0,
                        vz: 0.0,
                        afx: 0.0,
                        afy: 0.0,
                        afz: 0.0,
                        yaw: 0.0,
                        yaw_rate: 0.0,
                        type_mask: position_only_mask(),
                        target_system: *target_system,
                        target_component: 0,
                        coordinate_frame: mav::MavFrame::MAV_FRAME_LOCAL_NED,
                    },
                )
            }
            CompanionMsg::Command {
                target_system,
                command,
                params,
            } => {
                let c = OutCheck {
                    checked,
                    message: "COMMAND_LONG",
                };
                const NAMES: [&str; 7] = [
                    "param1", "param2", "param3", "param4", "param5", "param6", "param7",
                ];
                let mut p = [0.0f32; 7];
                for i in 0..7 {
                    p[i] = c.finite(NAMES[i], params[i])?;
                }
                mav::MavMessage::COMMAND_LONG(mav::COMMAND_LONG_DATA {
                    param1: p[0],
                    param2: p[1],
                    param3: p[2],
                    param4: p[3],
                    param5: p[4],
                    param6: p[5],
                    param7: p[6],
                    command: mav_cmd("COMMAND_LONG", *command)?,
                    target_system: *target_system,
                    // Component 0 addresses every component of the vehicle
                    // system; PX4, ArduPilot and pymavlink vehicles accept it.
                    target_component: 0,
                    confirmation: 0,
                })
            }
        };
        Ok(WireMessage(m))
    }
}

/// Checks the frame and mask of a position target and returns (x, z).
fn position_target(
    frame: mav::MavFrame,
    mask: mav::PositionTargetTypemask,
    x: f32,
    z: f32,
) -> Result<(f32, f32), MapFault> {
    use mav::PositionTargetTypemask as T;
    if frame != mav::MavFrame::MAV_FRAME_LOCAL_NED {
        return Err(MapFault::Refused(Refusal::WrongFrame {
            frame: frame as u8,
        }));
    }
    if mask.intersects(T::POSITION_TARGET_TYPEMASK_X_IGNORE | T::POSITION_TARGET_TYPEMASK_Z_IGNORE)
    {
        return Err(MapFault::Refused(Refusal::NotPositionTarget {
            mask: mask.bits(),
        }));
    }
    Ok((finite_in("x", x)?, finite_in("z", z)?))
}

impl Inbound for VehicleMsg {
    fn from_wire(wire: WireMessage) -> Result<Self, MapFault> {
        use mav::MavModeFlag as F;
        Ok(match wire.0 {
            mav::MavMessage::HEARTBEAT(h) => {
                // Ground stations and companions identify themselves with
                // MAV_AUTOPILOT_INVALID; only an autopilot's heartbeat says
                // anything about the vehicle's mode and arming.
                if h.autopilot == mav::MavAutopilot::MAV_AUTOPILOT_INVALID {
                    return Err(MapFault::OutsideProfile);
                }
                let mode = if h.base_mode.contains(F::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) {
                    Mode::from_custom_mode(h.custom_mode)
                } else {
                    None
                };
                VehicleMsg::Heartbeat {
                    armed: h.base_mode.contains(F::MAV_MODE_FLAG_SAFETY_ARMED),
                    mode,
                    custom_mode: h.custom_mode,
                }
            }
            mav::MavMessage::ATTITUDE(a) => VehicleMsg::Attitude {
                time_boot_ms: a.time_boot_ms,
                pitch: finite_in("pitch", a.pitch)?,
                pitch_rate: finite_in("pitchspeed", a.pitchspeed)?,
            },
            mav::MavMessage::LOCAL_POSITION_NED(p) => VehicleMsg::LocalPosition {
                time_boot_ms: p.time_boot_ms,
                x: finite_in("x", p.x)?,
                z: finite_in("z", p.z)?,
                vx: finite_in("vx", p.vx)?,
                vz: finite_in("vz", p.vz)?,
            },
            // Port 0 carries the main outputs, where motors 1 and 2 live.
            mav::MavMessage::SERVO_OUTPUT_RAW(s) if s.port == 0 => VehicleMsg::ServoOutput {
                time_usec: s.time_usec,
                servo_raw: [s.servo1_raw, s.servo2_raw],
            },
            mav::MavMessage::POSITION_TARGET_LOCAL_NED(t) => {
                let (x, z) = position_target(t.coordinate_frame, t.type_mask, t.x, t.z)?;
                VehicleMsg::Target {
                    time_boot_ms: t.time_boot_ms,
                    x,
                    z,
                }
            }
            mav::MavMessage::COMMAND_ACK(a) => VehicleMsg::CommandAck {
                command: a.command as u16,
                result: ack_result(a.result),
            },
            mav::MavMessage::STATUSTEXT(s) => {
                let bytes: &[u8; STATUSTEXT_LEN] = &s.text;
                let len = bytes.iter().position(|&b| b == 0).unwrap_or(STATUSTEXT_LEN);
                VehicleMsg::StatusText {
                    severity: s.severity as u8,
                    text: String::from_utf8_lossy(&bytes[..len]).into_owned(),
                }
            }
            _ => return Err(MapFault::OutsideProfile),
        })
    }
}

impl Inbound for CompanionMsg {
    fn from_wire(wire: WireMessage) -> Result<Self, MapFault> {
        Ok(match wire.0 {
            // A heartbeat from an autopilot is another vehicle, not a companion.
            mav::MavMessage::HEARTBEAT(h)
                if h.autopilot == mav::MavAutopilot::MAV_AUTOPILOT_INVALID =>
            {
                CompanionMsg::Heartbeat
            }
            mav::MavMessage::HIL_ACTUATOR_CONTROLS(c) => CompanionMsg::ActuatorControls {
                time_usec: c.time_usec,
                thrust_setpoint: [
                    unit_in("controls[0]", c.controls[0])?,
                    unit_in("controls[1]", c.controls[1])?,
                ],
                armed: c
                    .mode
                    .contains(mav::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED),
                lockstep: c
                    .flags
                    .contains(mav::HilActuatorControlsFlags::HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP),
            },
            mav::MavMessage::SET_POSITION_TARGET_LOCAL_NED(t) => {
                let (x, z) = position_target(t.coordinate_frame, t.type_mask, t.x, t.z)?;
                CompanionMsg::SetTarget {
                    target_system: t.target_system,
                    x,
                    z,
                }
            }
            // Parameters pass through verbatim, NaN included: MAVLink uses NaN
            // for "unused", and the vehicle must answer bad ones with DENIED,
            // which it can only do if it sees the command.
            mav::MavMessage::COMMAND_LONG(c) => CompanionMsg::Command {
                target_system: c.target_system,
                command: c.command as u16,
                params: [
                    c.param1, c.param2, c.param3, c.param4, c.param5, c.param6, c.param7,
                ],
            },
            _ => return Err(MapFault::OutsideProfile),
        })
    }
}

/// Hand-built generated messages for tests elsewhere in the crate (fault
/// injection that the checked encoders refuse to produce).
#[cfg(test)]
pub(crate) mod testing {
    use super::*;

    /// A valid common-dialect message outside the planar profile (SYS_STATUS).
    pub(crate) fn sys_status() -> WireMessage {
        WireMessage(mav::MavMessage::SYS_STATUS(mav::SYS_STATUS_DATA {
            onboard_control_sensors_present: mav::MavSysStatusSensor::empty(),
            onboard_control_sensors_enabled: mav::MavSysStatusSensor::empty(),
            onboard_control_sensors_health: mav::MavSysStatusSensor::empty(),
            load: 0,
            voltage_battery: 12000,
            current_battery: -1,
            battery_remaining: -1,
            drop_rate_comm: 0,
            errors_comm: 0,
            errors_count1: 0,
            errors_count2: 0,
            errors_count3: 0,
            errors_count4: 0,
        }))
    }

    /// A ground-station heartbeat (MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID).
    pub(crate) fn gcs_heartbeat() -> WireMessage {
        WireMessage(mav::MavMessage::HEARTBEAT(mav::HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: mav::MavType::MAV_TYPE_GCS,
            autopilot: mav::MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: mav::MavModeFlag::empty(),
            system_status: mav::MavState::MAV_STATE_ACTIVE,
            mavlink_version: HEARTBEAT_MAVLINK_VERSION,
        }))
    }

    /// A position target in the wrong frame (MAV_FRAME_BODY_FRD).
    pub(crate) fn body_frame_target() -> WireMessage {
        WireMessage(mav::MavMessage::POSITION_TARGET_LOCAL_NED(
            mav::POSITION_TARGET_LOCAL_NED_DATA {
                time_boot_ms: 5,
                x: 1.0,
                y: 0.0,
                z: -1.0,
                vx: 0.0,
                vy: 0.0,
                vz: 0.0,
                afx: 0.0,
                afy: 0.0,
                afz: 0.0,
                yaw: 0.0,
                yaw_rate: 0.0,
                type_mask: position_only_mask(),
                coordinate_frame: mav::MavFrame::MAV_FRAME_BODY_FRD,
            },
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn roundtrip_vehicle(m: &VehicleMsg) -> VehicleMsg {
        VehicleMsg::from_wire(m.to_wire(true).expect("encodes")).expect("maps back")
    }

    fn roundtrip_companion(m: &CompanionMsg) -> CompanionMsg {
        CompanionMsg::from_wire(m.to_wire(true).expect("encodes")).expect("maps back")
    }

    #[test]
    fn vehicle_heartbeat_fields_are_explicit() {
        let w = VehicleMsg::Heartbeat {
            armed: false,
            mode: Some(Mode::Idle),
            custom_mode: 0,
        }
        .to_wire(true)
        .unwrap();
        let mav::MavMessage::HEARTBEAT(h) = w.0 else {
            panic!("not a heartbeat")
        };
        assert_eq!(h.mavtype, mav::MavType::MAV_TYPE_QUADROTOR);
        assert_eq!(h.autopilot, mav::MavAutopilot::MAV_AUTOPILOT_GENERIC);
        assert_eq!(
            h.base_mode,
            mav::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        );
        assert_eq!(h.system_status, mav::MavState::MAV_STATE_STANDBY);
        assert_eq!(h.mavlink_version, 3);
    }

    #[test]
    fn companion_heartbeat_is_not_armed() {
        let mav::MavMessage::HEARTBEAT(h) = CompanionMsg::Heartbeat.to_wire(true).unwrap().0 else {
            panic!("not a heartbeat")
        };
        assert_eq!(h.mavtype, mav::MavType::MAV_TYPE_ONBOARD_CONTROLLER);
        assert_eq!(h.autopilot, mav::MavAutopilot::MAV_AUTOPILOT_INVALID);
        assert!(h.base_mode.is_empty());
    }

    #[test]
    fn armed_heartbeat_and_modes() {
        for mode in [Mode::Idle, Mode::Offboard, Mode::Auto] {
            for armed in [false, true] {
                let m = VehicleMsg::Heartbeat {
                    armed,
                    mode: Some(mode),
                    custom_mode: mode.custom_mode(),
                };
                assert_eq!(roundtrip_vehicle(&m), m);
            }
        }
        let unknown = VehicleMsg::Heartbeat {
            armed: true,
            mode: None,
            custom_mode: 77,
        };
        assert_eq!(roundtrip_vehicle(&unknown), unknown);
    }

    #[test]
    fn non_autopilot_heartbeats_are_outside_the_vehicle_profile() {
        assert_eq!(
            VehicleMsg::from_wire(testing::gcs_heartbeat()),
            Err(MapFault::OutsideProfile)
        );
        assert_eq!(
            CompanionMsg::from_wire(testing::gcs_heartbeat()),
            Ok(CompanionMsg::Heartbeat)
        );
        let vehicle_hb = VehicleMsg::Heartbeat {
            armed: false,
            mode: Some(Mode::Idle),
            custom_mode: 0,
        };
        assert_eq!(
            CompanionMsg::from_wire(vehicle_hb.to_wire(true).unwrap()),
            Err(MapFault::OutsideProfile)
        );
        assert_eq!(
            VehicleMsg::from_wire(testing::sys_status()),
            Err(MapFault::OutsideProfile)
        );
    }

    #[test]
    fn commands_and_acks() {
        let arm = CompanionMsg::arm(1, true);
        assert_eq!(roundtrip_companion(&arm), arm);
        let mode = CompanionMsg::set_mode(1, Mode::Offboard);
        assert_eq!(roundtrip_companion(&mode), mode);
        for result in [
            AckResult::Accepted,
            AckResult::Denied,
            AckResult::Unsupported,
            AckResult::Other(4),
        ] {
            let ack = VehicleMsg::CommandAck {
                command: 176,
                result,
            };
            assert_eq!(roundtrip_vehicle(&ack), ack);
        }
        assert!(matches!(
            VehicleMsg::CommandAck {
                command: 65000,
                result: AckResult::Accepted
            }
            .to_wire(true),
            Err(EncodeError::NoSuchValue {
                what: "MAV_CMD",
                ..
            })
        ));
        assert!(matches!(
            VehicleMsg::CommandAck {
                command: 400,
                result: AckResult::Other(200)
            }
            .to_wire(true),
            Err(EncodeError::NoSuchValue {
                what: "MAV_RESULT",
                ..
            })
        ));
    }

    #[test]
    fn statustext_is_cut_at_a_char_boundary() {
        let long = "é".repeat(40); // 80 bytes
        let m = VehicleMsg::StatusText {
            severity: 6,
            text: long,
        };
        let VehicleMsg::StatusText { text, .. } = roundtrip_vehicle(&m) else {
            panic!()
        };
        assert_eq!(text, "é".repeat(25));
        assert!(matches!(
            VehicleMsg::StatusText {
                severity: 9,
                text: String::new()
            }
            .to_wire(true),
            Err(EncodeError::NoSuchValue {
                what: "MAV_SEVERITY",
                ..
            })
        ));
    }

    #[test]
    fn non_finite_and_out_of_range_are_refused_both_ways() {
        let nan = VehicleMsg::Attitude {
            time_boot_ms: 1,
            pitch: f32::NAN,
            pitch_rate: 0.0,
        };
        assert!(matches!(
            nan.to_wire(true),
            Err(EncodeError::NonFinite { field: "pitch", .. })
        ));
        let refused = VehicleMsg::from_wire(nan.to_wire(false).unwrap());
        assert!(matches!(
            refused,
            Err(MapFault::Refused(Refusal::NonFinite { field: "pitch", .. }))
        ));

        let inf = VehicleMsg::LocalPosition {
            time_boot_ms: 1,
            x: 0.0,
            z: f32::INFINITY,
            vx: 0.0,
            vz: 0.0,
        };
        assert!(matches!(
            VehicleMsg::from_wire(inf.to_wire(false).unwrap()),
            Err(MapFault::Refused(Refusal::NonFinite { field: "z", .. }))
        ));

        let over = CompanionMsg::ActuatorControls {
            time_usec: 1,
            thrust_setpoint: [0.5, 1.5],
            armed: true,
            lockstep: false,
        };
        assert!(matches!(
            over.to_wire(true),
            Err(EncodeError::OutOfRange {
                field: "controls[1]",
                ..
            })
        ));
        assert!(matches!(
            CompanionMsg::from_wire(over.to_wire(false).unwrap()),
            Err(MapFault::Refused(Refusal::OutOfRange {
                field: "controls[1]",
                ..
            }))
        ));
        let nan_ctl = CompanionMsg::ActuatorControls {
            time_usec: 1,
            thrust_setpoint: [f32::NAN, 0.5],
            armed: true,
            lockstep: false,
        };
        assert!(matches!(
            CompanionMsg::from_wire(nan_ctl.to_wire(false).unwrap()),
            Err(MapFault::Refused(Refusal::NonFinite {
                field: "controls[0]",
                ..
            }))
        ));

        let nan_target = CompanionMsg::SetTarget {
            target_system: 1,
            x: f32::NAN,
            z: -2.0,
        };
        assert!(matches!(
            CompanionMsg::from_wire(nan_target.to_wire(false).unwrap()),
            Err(MapFault::Refused(Refusal::NonFinite { field: "x", .. }))
        ));
        assert!(matches!(
            VehicleMsg::from_wire(testing::body_frame_target()),
            Err(MapFault::Refused(Refusal::WrongFrame { frame: 12 }))
        ));
    }

    #[test]
    fn command_params_pass_through_for_the_vehicle_to_judge() {
        let mut params = [0.0; 7];
        params[0] = f32::NAN;
        let m = CompanionMsg::Command {
            target_system: 1,
            command: 400,
            params,
        };
        assert!(m.to_wire(true).is_err());
        let back = CompanionMsg::from_wire(m.to_wire(false).unwrap()).unwrap();
        let CompanionMsg::Command { params: p, .. } = back else {
            panic!()
        };
        assert!(p[0].is_nan());
    }

    #[test]
    fn known_ids() {
        assert!(is_known(0));
        assert!(is_known(93));
        assert!(!is_known(1_000_000));
        // COMPONENT_INFORMATION (395) has CRC_EXTRA 0 yet exists.
        assert!(is_known(395));
        assert_eq!(extra_crc(0), 50);
    }
}
