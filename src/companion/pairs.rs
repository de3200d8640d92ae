//! Transitions from the companion's events: each state paired with the
//! SERVO_OUTPUT_RAW of the state after it.
//!
//! The MAVLink contract (§3.2) reports in SERVO_OUTPUT_RAW of state k+1 the
//! thrust commanded during the physics step from state k to k+1, whoever
//! commanded it. [`Pairer`] takes the [`Step`] and [`Event::Servo`](super::Event::Servo)
//! (crate::companion::Event::Servo) events in the order the companion
//! emits them (a state's Step when its LOCAL_POSITION_NED completes it, then
//! its SERVO_OUTPUT_RAW) and yields one [`Transition`] per consecutive pair
//! of states: `record` turns them into demonstration pairs, `adapt` into
//! on-policy samples (keeping only those whose servo shows our setpoint).

use crate::frames::{pwm_to_thrust, thrust_to_action, thrust_to_pwm};
use crate::sim::Action;

use super::Step;

/// Two states more than this apart \[ms\] are not consecutive (a state was
/// lost between them): no transition. One step is 16–17 ms at 60 Hz and at
/// most 20 ms at the contract's 50 Hz floor.
pub const MAX_GAP_MS: u32 = 30;

/// PWM \[µs\] of motors that are off.
pub const MOTORS_OFF: [u16; 2] = [1000, 1000];

/// State `from`, what the motors were told during the step, state `to`.
#[derive(Clone, Debug, PartialEq)]
pub struct Transition {
    /// The state acted on.
    pub from: Step,
    /// SERVO_OUTPUT_RAW of `to` [µs PWM]: the command during the step.
    pub servo_raw: [u16; 2],
    /// The state the step ended in.
    pub to: Step,
}

impl Transition {
    /// The action the motors were told, a = 2u − 1 with u from the PWM
    /// (exact to the PWM's 1 µs, i.e. 0.002 in a).
    pub fn applied_action(&self) -> Action {
        self.servo_raw
            .map(|pwm| thrust_to_action(pwm_to_thrust(pwm)).clamp(-1.0, 1.0))
    }

    /// True when the servo shows the thrust we sent for `from` (to the PWM's
    /// rounding): the step was driven by our setpoint.
    pub fn followed_setpoint(&self) -> bool {
        self.from
            .thrust_setpoint
            .is_some_and(|u| self.servo_raw == [thrust_to_pwm(u[0]), thrust_to_pwm(u[1])])
    }

    /// True when the motors were off during the step (throw, fall, idle).
    pub fn motors_off(&self) -> bool {
        self.servo_raw == MOTORS_OFF
    }
}

/// Pairs [`Step`]s with the SERVO_OUTPUT_RAW that follows them.
#[derive(Clone, Debug, Default)]
pub struct Pairer {
    prev: Option<Step>,
    cur: Option<Step>,
}

impl Pairer {
    /// An empty pairer.
    pub fn new() -> Self {
        Pairer::default()
    }

    /// A new state.
    pub fn step(&mut self, s: Step) {
        self.prev = self.cur.take();
        self.cur = Some(s);
    }

    /// A SERVO_OUTPUT_RAW stamped `time_usec`; the transition into the
    /// newest state if it belongs to it and the state before is its
    /// predecessor. Each transition is yielded once (a re-sent servo
    /// message yields nothing).
    pub fn servo(&mut self, time_usec: u32, servo_raw: [u16; 2]) -> Option<Transition> {
        let cur = self.cur.as_ref()?;
        if cur.time_boot_ms.wrapping_mul(1000) != time_usec {
            return None;
        }
        let prev = self.prev.take()?;
        let gap = cur.time_boot_ms.wrapping_sub(prev.time_boot_ms);
        if gap == 0 || gap > MAX_GAP_MS {
            return None;
        }
        Some(Transition {
            from: prev,
            servo_raw,
            to: cur.clone(),
        })
    }

    /// Feeds a companion event: [`Event::Step`](super::Event::Step) and
    /// [`Event::Servo`](super::Event::Servo) go to [`Self::step`] and
    /// [`Self::servo`]; every other event is ignored here.
    pub fn on_event(&mut self, e: &super::Event) -> Option<Transition> {
        match e {
            super::Event::Step(s) => {
                self.step((**s).clone());
                None
            }
            super::Event::Servo {
                time_usec,
                servo_raw,
            } => self.servo(*time_usec, *servo_raw),
            _ => None,
        }
    }

    /// Forgets everything (an episode boundary).
    pub fn reset(&mut self) {
        self.prev = None;
        self.cur = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frames::NedState;

    fn step(t: u32, thrust: Option<[f32; 2]>) -> Step {
        Step {
            time_boot_ms: t,
            state: NedState::default(),
            target: [4.0, -4.0],
            obs: [t as f64 / 1000.0; 8],
            action: thrust.map(|u| u.map(thrust_to_action)),
            thrust_setpoint: thrust,
            history_reset: false,
        }
    }

    #[test]
    fn the_servo_of_the_next_state_pairs_with_the_state_before() {
        let mut p = Pairer::new();
        p.step(step(0, Some([0.6, 0.4])));
        assert_eq!(p.servo(0, [1000, 1000]), None, "no state before");
        p.step(step(17, Some([0.5, 0.5])));
        let tr = p.servo(17_000, [1600, 1400]).unwrap();
        assert_eq!(tr.from.time_boot_ms, 0);
        assert_eq!(tr.to.time_boot_ms, 17);
        assert!(tr.followed_setpoint());
        assert!(!tr.motors_off());
        let a = tr.applied_action();
        assert!(
            (a[0] - 0.2).abs() < 1e-6 && (a[1] + 0.2).abs() < 1e-6,
            "{a:?}"
        );
        assert_eq!(p.servo(17_000, [1600, 1400]), None, "a re-sent servo");
    }

    #[test]
    fn a_servo_of_another_state_or_after_a_gap_gives_nothing() {
        let mut p = Pairer::new();
        p.step(step(0, Some([0.5, 0.5])));
        p.step(step(17, Some([0.5, 0.5])));
        assert_eq!(p.servo(0, [1500, 1500]), None);
        p.step(step(67, None));
        assert_eq!(p.servo(67_000, [1500, 1500]), None, "50 ms gap");
        p.step(step(83, None));
        let tr = p.servo(83_000, [1500, 1501]).unwrap();
        assert!(!tr.followed_setpoint(), "no setpoint was sent for 67");
        p.reset();
        p.step(step(100, None));
        assert_eq!(p.servo(100_000, [1500, 1500]), None);
    }

    #[test]
    fn another_command_than_ours_is_not_followed() {
        let mut p = Pairer::new();
        p.step(step(0, Some([0.5, 0.5])));
        p.step(step(16, Some([0.5, 0.5])));
        assert!(!p.servo(16_000, [1000, 1000]).unwrap().followed_setpoint());
    }

    #[test]
    fn time_usec_wraps_like_the_contract_says() {
        let t0 = 4_294_960u32; // 1000·t wraps past 2^32 here
        let mut p = Pairer::new();
        p.step(step(t0, None));
        p.step(step(t0 + 17, None));
        assert!(p
            .servo((t0 + 17).wrapping_mul(1000), [1500, 1500])
            .is_some());
    }
}
