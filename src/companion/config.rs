//! Settings of the companion: who flies, what a shutdown does, the safety
//! envelope, the timing of heartbeats, retries and staleness, and the checks
//! that refuse a configuration the machine could not fly safely.

use std::fmt;
use std::time::Duration;

use crate::frames::NedState;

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
    /// Period of [`Event::Status`](super::Event::Status).
    pub status_period: Duration,
    /// A state received again at least this long after it was answered is
    /// answered again (its answer was lost).
    pub reanswer_after: Duration,
    /// Longest wait for the disarm to be confirmed on shutdown.
    pub shutdown_grace: Duration,
    /// Flight box of the observation \[px\] (800 × 800 in the reference env).
    pub box_size_px: [f64; 2],
    /// Emit an [`Event::Step`](super::Event::Step) per answered (or, while the vehicle flies
    /// itself, observed) state and an [`Event::Servo`](super::Event::Servo) per SERVO_OUTPUT_RAW
    /// (for recording and adaptation).
    pub step_events: bool,
    /// Who flies at start ([`Companion::set_pilot`](super::Companion::set_pilot) changes it).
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

/// What [`Companion::shutdown`](super::Companion::shutdown) does.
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
