//! Event fixtures shared by the unit tests of the companion's event
//! consumers (pairing, scoring, recording, adaptation's collector).

use super::{Event, Step};
use crate::frames::NedState;
use crate::sim::Obs;

/// An answered (with `thrust`) or unanswered state stamped `t` ms, on
/// target, `obs[0] = obs0`.
pub(crate) fn step(t: u32, obs0: f64, thrust: Option<[f32; 2]>) -> Event {
    let mut obs: Obs = [0.0; 8];
    obs[0] = obs0;
    step_obs(t, obs, thrust)
}

/// A state stamped `t` ms with observation `obs`, on target.
pub(crate) fn step_obs(t: u32, obs: Obs, thrust: Option<[f32; 2]>) -> Event {
    Event::Step(Box::new(Step {
        time_boot_ms: t,
        state: NedState {
            x: 4.0,
            z: -4.0,
            ..NedState::default()
        },
        target: [4.0, -4.0],
        obs,
        action: thrust.map(|u| u.map(|v| 2.0 * v - 1.0)),
        thrust_setpoint: thrust,
        history_reset: false,
    }))
}

/// The servo outputs the vehicle streamed with its state stamped `t` ms.
pub(crate) fn servo(t: u32, raw: [u16; 2]) -> Event {
    Event::Servo {
        time_usec: t * 1000,
        servo_raw: raw,
    }
}

/// States 0..n, each answered with 0.5/0.5; servo `raw(k)` on state k.
pub(crate) fn flight(n: u32, raw: impl Fn(u32) -> [u16; 2]) -> Vec<Event> {
    let mut v = Vec::new();
    for k in 0..n {
        v.push(step(17 * k, k as f64, Some([0.5, 0.5])));
        v.push(servo(17 * k, raw(k)));
    }
    v
}
