//! The companion over virtual time against a scripted fake vehicle whose
//! messages are constructed directly.

use super::*;
use crate::frames::{action_to_thrust, NedState};
use crate::mav::proto::{CompanionMsg, Envelope, Mode, VehicleMsg};
use crate::mav::LinkStats;
use crate::policy::Policy;
use crate::sim::obs::observe;
use crate::sim::obs::FrameState;
use crate::sim::{Action, Obs};
use proptest::prelude::*;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Constant hover (a = 0 → u = 0.5).
struct Hover;
impl Policy for Hover {
    fn act(&mut self, _: &Obs) -> Action {
        [0.0, 0.0]
    }
}

/// A PD law on the observation, recording what it was given.
struct Pd {
    seen: Arc<Mutex<Vec<Obs>>>,
}
impl Policy for Pd {
    fn act(&mut self, o: &Obs) -> Action {
        self.seen.lock().unwrap().push(*o);
        // o5 < 0 below the target → more collective thrust; o1 damps the climb
        // rate; o3 (tilt) and o2 (rate) are levelled by differential thrust.
        let collective = (-1.5 * o[5] - 2.0 * o[1]) as f32;
        let differential = (-o[3] - 0.3 * o[2]) as f32;
        [
            (collective - differential).clamp(-1.0, 1.0),
            (collective + differential).clamp(-1.0, 1.0),
        ]
    }
}

/// A broken policy.
struct Nan;
impl Policy for Nan {
    fn act(&mut self, _: &Obs) -> Action {
        [f32::NAN, 0.0]
    }
}

/// A time-stamped output of the companion.
#[derive(Clone, Debug)]
struct Sent {
    at_ms: u64,
    msg: CompanionMsg,
}

/// The companion, a virtual clock, and everything it sent and reported.
struct Rig {
    c: Companion,
    t0: Instant,
    now_ms: u64,
    sent: Vec<Sent>,
    events: Vec<Event>,
}

const STEP_MS: u32 = 16;

impl Rig {
    fn new(cfg: CompanionConfig) -> Self {
        Self::with_policy(cfg, Box::new(Hover))
    }

    fn with_policy(cfg: CompanionConfig, policy: Box<dyn Policy>) -> Self {
        let c = Companion::new(cfg, policy).expect("valid config");
        let t0 = Instant::now();
        let mut r = Rig {
            c,
            t0,
            now_ms: 0,
            sent: Vec::new(),
            events: Vec::new(),
        };
        r.c.handle_timeout(t0);
        r.drain();
        r
    }

    fn now(&self) -> Instant {
        self.t0 + Duration::from_millis(self.now_ms)
    }

    fn drain(&mut self) {
        while let Some(msg) = self.c.poll_transmit() {
            self.sent.push(Sent {
                at_ms: self.now_ms,
                msg,
            });
        }
        while let Some(e) = self.c.poll_event() {
            self.events.push(e);
        }
        // Timers are always in the future after a call: no busy loop.
        if let Some(t) = self.c.poll_timeout() {
            assert!(
                t > self.now(),
                "poll_timeout at or before now ({} ms)",
                self.now_ms
            );
        }
    }

    /// Advances virtual time to `ms`, firing timers on the way like a driver would.
    fn at(&mut self, ms: u64) {
        assert!(ms >= self.now_ms);
        let end = self.t0 + Duration::from_millis(ms);
        while let Some(t) = self.c.poll_timeout() {
            if t > end {
                break;
            }
            self.now_ms = (t - self.t0).as_millis() as u64;
            // Timers fall between milliseconds: hand the exact instant over.
            self.c.handle_timeout(t);
            while let Some(msg) = self.c.poll_transmit() {
                self.sent.push(Sent {
                    at_ms: self.now_ms,
                    msg,
                });
            }
            while let Some(e) = self.c.poll_event() {
                self.events.push(e);
            }
        }
        self.now_ms = ms;
        self.drain();
    }

    fn recv_from(&mut self, sysid: u8, msg: VehicleMsg) {
        self.c.handle_message(
            self.now(),
            Envelope {
                sysid,
                compid: 1,
                msg,
            },
        );
        self.drain();
    }

    fn recv(&mut self, msg: VehicleMsg) {
        self.recv_from(1, msg);
    }

    fn heartbeat(&mut self, armed: bool, mode: Mode) {
        self.recv(VehicleMsg::Heartbeat {
            armed,
            mode: Some(mode),
            custom_mode: mode.custom_mode(),
        });
    }

    fn target(&mut self, x: f32, z: f32) {
        self.recv(VehicleMsg::Target {
            time_boot_ms: 0,
            x,
            z,
        });
    }

    /// A complete state (ATTITUDE, LOCAL_POSITION_NED, SERVO_OUTPUT_RAW) at `t` ms since vehicle boot.
    fn state(&mut self, t: u32) {
        for m in state_msgs(t) {
            self.recv(m);
        }
    }

    /// Everything sent since the last call.
    fn take(&mut self) -> Vec<CompanionMsg> {
        std::mem::take(&mut self.sent)
            .into_iter()
            .map(|s| s.msg)
            .collect()
    }

    fn take_events(&mut self) -> Vec<Event> {
        std::mem::take(&mut self.events)
    }

    /// Flies states every 16 ms from `from` (vehicle ms, = rig ms) for `n` steps.
    fn fly(&mut self, from: u32, n: u32) -> u32 {
        let mut t = from;
        for _ in 0..n {
            self.at(u64::from(t));
            self.state(t);
            t += STEP_MS;
        }
        t
    }
}

fn state_msgs(t: u32) -> [VehicleMsg; 3] {
    [
        VehicleMsg::Attitude {
            time_boot_ms: t,
            pitch: 0.05,
            pitch_rate: -0.1,
        },
        VehicleMsg::LocalPosition {
            time_boot_ms: t,
            x: 4.0,
            z: -3.0,
            vx: 0.2,
            vz: -0.5,
        },
        VehicleMsg::ServoOutput {
            time_usec: t.wrapping_mul(1000),
            servo_raw: [1500, 1500],
        },
    ]
}

fn setpoint_times(msgs: &[CompanionMsg]) -> Vec<u64> {
    msgs.iter()
        .filter_map(|m| match m {
            CompanionMsg::ActuatorControls { time_usec, .. } => Some(*time_usec),
            _ => None,
        })
        .collect()
}

fn commands(msgs: &[CompanionMsg]) -> Vec<CompanionMsg> {
    msgs.iter()
        .filter(|m| {
            matches!(
                m,
                CompanionMsg::Command { .. } | CompanionMsg::SetTarget { .. }
            )
        })
        .cloned()
        .collect()
}

/// A rig past the first state, flying armed in OFFBOARD towards a vehicle target.
fn flying(cfg: CompanionConfig) -> Rig {
    let mut r = Rig::new(cfg);
    r.heartbeat(false, Mode::Idle);
    r.target(4.0, -4.0);
    r.at(100);
    r.state(100);
    r.heartbeat(true, Mode::Offboard);
    r.take();
    r.take_events();
    r
}

#[test]
fn only_heartbeats_before_the_first_state() {
    let mut r = Rig::new(CompanionConfig::default());
    for s in 0..5u64 {
        r.at(s * 1000 + 300);
        r.heartbeat(false, Mode::Idle);
        r.target(4.0, -4.0);
        r.recv(VehicleMsg::StatusText {
            severity: 6,
            text: "waiting".into(),
        });
    }
    r.at(5500);
    assert!(
        r.sent.iter().all(|s| s.msg == CompanionMsg::Heartbeat),
        "{:?}",
        r.sent
    );
    let at: Vec<u64> = r.sent.iter().map(|s| s.at_ms).collect();
    assert_eq!(at, vec![0, 1000, 2000, 3000, 4000, 5000]);
    assert!(!r.c.has_state());
    // A lone ATTITUDE is not a state either.
    r.recv(VehicleMsg::Attitude {
        time_boot_ms: 10,
        pitch: 0.0,
        pitch_rate: 0.0,
    });
    r.at(5900);
    assert!(r.take().iter().all(|m| *m == CompanionMsg::Heartbeat));
}

#[test]
fn first_state_requests_arm_and_offboard_and_retries() {
    let mut r = Rig::new(CompanionConfig::default());
    r.heartbeat(false, Mode::Idle);
    r.target(4.0, -4.0);
    r.take();
    r.at(50);
    r.state(50);
    let out = r.take();
    assert_eq!(setpoint_times(&out), vec![50_000]);
    assert_eq!(
        commands(&out),
        vec![
            CompanionMsg::arm(1, true),
            CompanionMsg::set_mode(1, Mode::Offboard)
        ]
    );
    assert!(matches!(
        out[0],
        CompanionMsg::ActuatorControls {
            armed: false,
            lockstep: false,
            ..
        }
    ));
    // No answer yet: retried every 500 ms while states keep coming.
    let t = r.fly(66, 40);
    let out = r.take();
    assert_eq!(
        commands(&out).len(),
        2,
        "arm + OFFBOARD retried once in 640 ms: {:?}",
        commands(&out)
    );
    // The vehicle arms but stays IDLE: only OFFBOARD is asked for.
    r.heartbeat(true, Mode::Idle);
    assert_eq!(
        commands(&r.take()),
        vec![CompanionMsg::set_mode(1, Mode::Offboard)]
    );
    r.heartbeat(true, Mode::Offboard);
    r.fly(t, 120);
    let out = r.take();
    assert!(commands(&out).is_empty());
    assert_eq!(setpoint_times(&out).len(), 120);
    assert!(out
        .iter()
        .all(|m| !matches!(m, CompanionMsg::ActuatorControls { armed: false, .. })));
    assert!(r.take_events().contains(&Event::EpisodeStarted(1)));
}

#[test]
fn a_vehicle_that_arms_itself_gets_no_arm_request() {
    let mut r = Rig::new(CompanionConfig::default());
    r.heartbeat(true, Mode::Offboard);
    r.target(2.0, -2.0);
    r.take();
    r.fly(0, 10);
    let out = r.take();
    assert!(commands(&out).is_empty());
    assert_eq!(setpoint_times(&out).len(), 10);
    assert!(r.events.contains(&Event::EpisodeStarted(1)));
}

#[test]
fn one_setpoint_per_fresh_state_with_its_time() {
    let mut r = flying(CompanionConfig::default());
    let mut want = Vec::new();
    for i in 0..60u32 {
        let t = 116 + i * 17;
        r.at(u64::from(t));
        let [att, pos, servo] = state_msgs(t);
        // Either order completes a state; SERVO_OUTPUT_RAW is optional.
        if i % 2 == 0 {
            r.recv(att);
            r.recv(pos);
        } else {
            r.recv(pos);
            r.recv(att);
        }
        if i % 3 == 0 {
            r.recv(servo);
        }
        want.push(u64::from(t) * 1000);
    }
    assert_eq!(setpoint_times(&r.take()), want);
    assert_eq!(r.c.stats().states, 61);
    assert_eq!(r.c.servo_output(), Some([1500, 1500]));
}

#[test]
fn duplicated_reordered_and_foreign_messages_are_ignored_and_counted() {
    let mut r = flying(CompanionConfig::default());
    r.at(116);
    let [att, pos, _] = state_msgs(116);
    r.recv(att.clone());
    r.recv(att.clone()); // duplicate part of the pending state
    r.recv(pos.clone());
    r.recv(pos.clone()); // duplicate of the answered state
    r.recv(att.clone());
    assert_eq!(setpoint_times(&r.take()), vec![116_000]);
    // An older state, complete, arriving late.
    for m in state_msgs(100) {
        r.recv(m);
    }
    // A newer state's attitude, then an older one's position: the older is dropped.
    let [att2, _, _] = state_msgs(148);
    r.recv(att2);
    let [_, pos_old, _] = state_msgs(132);
    r.recv(pos_old);
    // Another system's complete state.
    for m in state_msgs(164) {
        r.recv_from(2, m);
    }
    r.recv_from(
        2,
        VehicleMsg::Heartbeat {
            armed: false,
            mode: Some(Mode::Idle),
            custom_mode: 0,
        },
    );
    assert!(setpoint_times(&r.take()).is_empty());
    let s = *r.c.stats();
    assert_eq!(s.duplicates, 3);
    assert_eq!(s.reordered, 3);
    assert_eq!(s.foreign, 4);
    // The other system's heartbeat changed nothing.
    assert_eq!(r.c.status().armed, Some(true));
    // And the newer state still completes.
    let [_, pos2, _] = state_msgs(148);
    r.recv(pos2);
    assert_eq!(setpoint_times(&r.take()), vec![148_000]);
}

#[test]
fn a_state_resent_after_a_lost_answer_is_answered_again_identically() {
    let mut r = flying(CompanionConfig {
        lockstep: true,
        ..CompanionConfig::default()
    });
    r.at(116);
    r.state(116);
    let first = r.take();
    // The vehicle re-sends after 100 ms because our answer was lost.
    r.at(216);
    r.state(216 - 100);
    let again = r.take();
    assert_eq!(setpoint_times(&again), vec![116_000]);
    assert_eq!(first.last(), again.last());
    assert!(matches!(
        again[0],
        CompanionMsg::ActuatorControls { lockstep: true, .. }
    ));
    assert_eq!(r.c.stats().reanswered, 1);
    assert_eq!(
        r.c.stats().duplicates,
        1,
        "its LOCAL_POSITION_NED right after is a duplicate"
    );
}

#[test]
fn a_lockstep_state_resent_on_entering_offboard_is_answered_again_at_once() {
    // The episode start of a lockstep vehicle: it answers states while
    // armed in AUTO (the throw), then switches to OFFBOARD, sends the
    // HEARTBEAT and re-sends the state we already answered, because only an
    // answer that arrives in lockstep pacing clocks it.
    let mut r = Rig::new(CompanionConfig {
        lockstep: true,
        ..CompanionConfig::default()
    });
    r.heartbeat(false, Mode::Idle);
    r.target(4.0, -4.0);
    r.at(100);
    r.state(100);
    r.heartbeat(true, Mode::Auto);
    r.take();
    r.at(116);
    r.state(116);
    let first = r.take();
    assert_eq!(setpoint_times(&first), vec![116_000]);
    r.at(118);
    r.heartbeat(true, Mode::Offboard);
    r.state(116);
    let again = r.take();
    assert_eq!(setpoint_times(&again), vec![116_000], "answered at once");
    assert_eq!(
        first
            .iter()
            .rev()
            .find(|m| matches!(m, CompanionMsg::ActuatorControls { .. })),
        again
            .iter()
            .rev()
            .find(|m| matches!(m, CompanionMsg::ActuatorControls { .. })),
    );
    assert_eq!(r.c.stats().reanswered, 1);
    // Once only: a network duplicate right after is still dropped.
    r.at(119);
    r.state(116);
    assert!(setpoint_times(&r.take()).is_empty());
}

#[test]
fn a_real_time_companion_still_drops_duplicates_after_a_mode_change() {
    let mut r = flying(CompanionConfig::default());
    r.at(116);
    r.state(116);
    r.take();
    r.at(118);
    r.heartbeat(true, Mode::Auto);
    r.heartbeat(true, Mode::Offboard);
    r.state(116);
    assert!(setpoint_times(&r.take()).is_empty());
}

#[test]
fn arming_waits_for_a_target() {
    // The vehicle announces its target at boot and then once a second: a
    // companion started after the boot announcement sees states first.
    // Arming then would fly an episode whose first states cannot be
    // answered (no target, no observation) for up to a second, and the
    // vehicle's 0.5 s OFFBOARD failsafe would take over.
    let mut r = Rig::new(CompanionConfig::default());
    r.heartbeat(false, Mode::Idle);
    r.at(100);
    r.state(100);
    let t = r.fly(116, 40);
    let arm = CompanionMsg::arm(1, true);
    assert!(!r.take().contains(&arm), "armed before a target was known");
    assert!(r.c.stats().no_target > 0);
    r.target(4.0, -4.0);
    // At the next retry of the OFFBOARD request at the latest.
    r.fly(t, 40);
    assert!(
        r.take().contains(&arm),
        "no arm request once the target is known"
    );
}

#[test]
fn staleness_stops_commands_and_recovery_rerequests_offboard() {
    let mut r = flying(CompanionConfig::default());
    let t = r.fly(116, 30);
    let last_state = u64::from(t - STEP_MS);
    r.take();
    r.take_events();
    // Link loss: no states. The vehicle falls back to AUTO after 0.5 s and says so.
    r.at(last_state + 99);
    assert!(!r.c.status().stale);
    r.at(last_state + 100);
    assert!(r.c.status().stale);
    assert_eq!(r.take_events(), vec![Event::LinkLost]);
    r.at(last_state + 500);
    r.heartbeat(true, Mode::Auto);
    r.at(last_state + 3000);
    let out = r.take();
    assert!(
        out.iter().all(|m| *m == CompanionMsg::Heartbeat),
        "only heartbeats while stale: {out:?}"
    );
    // A lone part of a state whose other half never comes is no state.
    r.recv(VehicleMsg::Attitude {
        time_boot_ms: t + 2000,
        pitch: 0.0,
        pitch_rate: 0.0,
    });
    assert!(r.take().iter().all(|m| *m == CompanionMsg::Heartbeat));
    // States return: answered at once, and OFFBOARD is requested again.
    let t2 = t + 3000;
    r.state(t2);
    let out = r.take();
    assert_eq!(setpoint_times(&out), vec![u64::from(t2) * 1000]);
    assert_eq!(
        commands(&out),
        vec![CompanionMsg::set_mode(1, Mode::Offboard)]
    );
    assert!(r.take_events().contains(&Event::LinkRestored));
    assert_eq!(r.c.stats().link_losses, 1);
}

#[test]
fn parts_arriving_too_far_apart_are_not_answered() {
    let mut r = flying(CompanionConfig::default());
    r.at(116);
    let [att, pos, _] = state_msgs(116);
    r.recv(att);
    r.at(216);
    r.recv(pos);
    assert!(setpoint_times(&r.take()).is_empty());
    assert_eq!(r.c.stats().stale_states, 1);
    // A lockstep vehicle re-sends it 100 ms later; now it is fresh and gets its answer.
    r.at(316);
    r.state(116);
    assert_eq!(setpoint_times(&r.take()), vec![116_000]);
    // Nothing older than the newest state is answered, answered or not.
    r.at(330);
    let [_, pos, _] = state_msgs(248);
    r.recv(pos);
    r.at(500);
    let [att, _, _] = state_msgs(248);
    r.recv(att); // 160 ms after its position: stale, unanswered
    for m in state_msgs(232) {
        r.recv(m);
    }
    assert!(setpoint_times(&r.take()).is_empty());
    r.at(516);
    r.state(264);
    assert_eq!(setpoint_times(&r.take()), vec![264_000]);
}

#[test]
fn auto_fallback_rerequests_offboard_until_it_is_back() {
    let mut r = flying(CompanionConfig::default());
    let t = r.fly(116, 10);
    r.take();
    r.heartbeat(true, Mode::Auto);
    assert_eq!(
        commands(&r.take()),
        vec![CompanionMsg::set_mode(1, Mode::Offboard)]
    );
    let t = r.fly(t, 70); // 1.1 s: retried twice
    assert_eq!(commands(&r.take()).len(), 2);
    r.heartbeat(true, Mode::Offboard);
    r.fly(t, 70);
    assert!(commands(&r.take()).is_empty());
}

#[test]
fn nan_states_give_no_setpoint() {
    let mut r = flying(CompanionConfig::default());
    r.at(116);
    r.recv(VehicleMsg::Attitude {
        time_boot_ms: 116,
        pitch: f32::NAN,
        pitch_rate: 0.0,
    });
    r.recv(VehicleMsg::LocalPosition {
        time_boot_ms: 116,
        x: 1.0,
        z: -1.0,
        vx: 0.0,
        vz: 0.0,
    });
    r.at(132);
    r.recv(VehicleMsg::Attitude {
        time_boot_ms: 132,
        pitch: 0.0,
        pitch_rate: 0.0,
    });
    r.recv(VehicleMsg::LocalPosition {
        time_boot_ms: 132,
        x: 1.0,
        z: f32::INFINITY,
        vx: 0.0,
        vz: 0.0,
    });
    r.recv(VehicleMsg::Target {
        time_boot_ms: 132,
        x: f32::NAN,
        z: -1.0,
    });
    assert!(setpoint_times(&r.take()).is_empty());
    assert_eq!(r.c.stats().nonfinite_states, 3);
    assert_eq!(r.c.status().target, Some([4.0, -4.0]));
    r.at(148);
    r.state(148);
    assert_eq!(setpoint_times(&r.take()), vec![148_000]);
}

#[test]
fn a_non_finite_policy_output_gives_no_setpoint() {
    let mut r = Rig::with_policy(CompanionConfig::default(), Box::new(Nan));
    r.heartbeat(true, Mode::Offboard);
    r.target(4.0, -4.0);
    r.fly(0, 5);
    assert!(setpoint_times(&r.take()).is_empty());
    assert_eq!(r.c.stats().nonfinite_actions, 5);
    assert_eq!(r.c.status().stats.refused(), 5);
}

#[test]
fn the_observation_is_the_training_one() {
    let seen = Arc::new(Mutex::new(Vec::new()));
    let mut r = Rig::with_policy(
        CompanionConfig::default(),
        Box::new(Pd { seen: seen.clone() }),
    );
    r.heartbeat(true, Mode::Offboard);
    r.target(3.0, -5.0);
    r.at(16);
    r.state(16);
    let out = r.take();
    let want_state = NedState {
        x: 4.0,
        z: -3.0,
        pitch: 0.05f32 as f64,
        vx: 0.2f32 as f64,
        vz: -0.5,
        pitch_rate: -0.1f32 as f64,
    };
    let fs: FrameState = want_state.to_env();
    let want_obs = observe(&fs, [300.0, 500.0], [800.0, 800.0]);
    assert_eq!(seen.lock().unwrap().as_slice(), &[want_obs]);
    let mut p = Pd {
        seen: Arc::new(Mutex::new(Vec::new())),
    };
    let a = p.act(&want_obs);
    let Some(&CompanionMsg::ActuatorControls {
        thrust_setpoint, ..
    }) = out
        .iter()
        .find(|m| matches!(m, CompanionMsg::ActuatorControls { .. }))
    else {
        panic!("no setpoint: {out:?}")
    };
    assert_eq!(
        thrust_setpoint,
        [action_to_thrust(a[0]), action_to_thrust(a[1])]
    );
    // Below the target: more than hover thrust on both motors.
    assert!(
        thrust_setpoint.iter().all(|&u| u > 0.5),
        "{thrust_setpoint:?}"
    );
}

#[test]
fn no_setpoint_until_a_target_is_known() {
    let mut r = Rig::new(CompanionConfig::default());
    r.heartbeat(true, Mode::Offboard);
    let t = r.fly(0, 3);
    assert!(setpoint_times(&r.take()).is_empty());
    assert_eq!(r.c.stats().no_target, 3);
    r.target(1.0, -1.0);
    r.fly(t, 1);
    assert_eq!(setpoint_times(&r.take()).len(), 1);
}

#[test]
fn a_configured_target_is_sent_once_connected_and_when_the_vehicle_differs() {
    let mut r = Rig::new(CompanionConfig {
        target: Some([2.0, -6.0]),
        ..CompanionConfig::default()
    });
    r.heartbeat(true, Mode::Offboard);
    r.target(4.0, -4.0);
    assert!(
        commands(&r.take()).is_empty(),
        "nothing before the first state"
    );
    let t = r.fly(0, 1);
    let set = CompanionMsg::SetTarget {
        target_system: 1,
        x: 2.0,
        z: -6.0,
    };
    assert_eq!(commands(&r.take()), vec![set.clone()]);
    r.target(2.0, -6.0); // accepted
    let t = r.fly(t, 60);
    assert!(commands(&r.take()).is_empty());
    r.target(5.0, -5.0); // a new episode's target
    assert_eq!(commands(&r.take()), vec![set]);
    r.fly(t, 1);
    // The configured target is what the policy flies to.
    assert_eq!(r.c.status().target, Some([2.0, -6.0]));
    assert!((r.c.status().target_distance.unwrap() - (2.0f64.hypot(3.0))).abs() < 1e-9);
}

#[test]
fn episodes_are_counted_and_rearmed_until_done() {
    let mut r = Rig::new(CompanionConfig {
        episodes: 2,
        ..CompanionConfig::default()
    });
    r.heartbeat(false, Mode::Idle);
    r.target(4.0, -4.0);
    let t = r.fly(0, 1);
    assert_eq!(
        commands(&r.take()),
        vec![
            CompanionMsg::arm(1, true),
            CompanionMsg::set_mode(1, Mode::Offboard)
        ]
    );
    r.heartbeat(true, Mode::Offboard);
    let t = r.fly(t, 30);
    r.heartbeat(false, Mode::Idle); // episode 1 ends
    assert_eq!(
        commands(&r.take()),
        vec![
            CompanionMsg::arm(1, true),
            CompanionMsg::set_mode(1, Mode::Offboard)
        ]
    );
    let t = r.fly(t, 5);
    r.heartbeat(true, Mode::Offboard);
    let t = r.fly(t, 30);
    r.heartbeat(false, Mode::Idle); // episode 2 ends
    r.take();
    r.fly(t, 60);
    let out = r.take();
    assert!(commands(&out).is_empty(), "{:?}", commands(&out));
    assert!(setpoint_times(&out).is_empty(), "no setpoints once done");
    let ev = r.take_events();
    let episodes: Vec<&Event> = ev
        .iter()
        .filter(|e| {
            matches!(
                e,
                Event::EpisodeStarted(_) | Event::EpisodeEnded(_) | Event::Done(_)
            )
        })
        .collect();
    assert_eq!(
        episodes,
        vec![
            &Event::EpisodeStarted(1),
            &Event::EpisodeEnded(1),
            &Event::EpisodeStarted(2),
            &Event::EpisodeEnded(2),
            &Event::Done(DoneReason::Episodes(2))
        ]
    );
    assert_eq!(r.c.done(), Some(DoneReason::Episodes(2)));
}

#[test]
fn one_flight_by_default_ends_when_the_vehicle_disarms() {
    let mut r = flying(CompanionConfig::default());
    let t = r.fly(116, 20);
    r.heartbeat(false, Mode::Idle);
    assert!(commands(&r.take()).is_empty());
    assert_eq!(r.c.done(), Some(DoneReason::Episodes(1)));
    r.fly(t, 5);
    assert!(setpoint_times(&r.take()).is_empty());
}

#[test]
fn shutdown_disarms_then_reports_done() {
    let mut r = flying(CompanionConfig::default());
    let t = r.fly(116, 10);
    r.take();
    r.c.shutdown(r.now());
    r.drain();
    assert_eq!(commands(&r.take()), vec![CompanionMsg::arm(1, false)]);
    r.fly(t, 2);
    assert!(
        setpoint_times(&r.take()).is_empty(),
        "no setpoints after shutdown"
    );
    r.heartbeat(false, Mode::Idle);
    assert_eq!(r.c.done(), Some(DoneReason::Shutdown { confirmed: true }));
}

#[test]
fn shutdown_repeats_the_disarm_until_the_grace_period_ends() {
    let mut r = flying(CompanionConfig::default());
    r.c.shutdown(r.now());
    r.drain();
    let start = r.now_ms;
    r.at(start + 2000);
    let disarms = r
        .sent
        .iter()
        .filter(|s| s.msg == CompanionMsg::arm(1, false))
        .count();
    assert_eq!(disarms, 5, "at 0, 200, 400, 600, 800 ms");
    assert_eq!(r.c.done(), Some(DoneReason::Shutdown { confirmed: false }));
}

#[test]
fn shutdown_before_any_state_sends_nothing() {
    let mut r = Rig::new(CompanionConfig::default());
    r.heartbeat(true, Mode::Offboard);
    r.take();
    r.c.shutdown(r.now());
    r.drain();
    assert!(r.take().is_empty());
    assert_eq!(r.c.done(), Some(DoneReason::Shutdown { confirmed: false }));
}

#[test]
fn the_first_vehicle_heard_is_the_one_flown() {
    let mut r = Rig::new(CompanionConfig {
        vehicle_sysid: None,
        ..CompanionConfig::default()
    });
    r.recv_from(
        7,
        VehicleMsg::Heartbeat {
            armed: false,
            mode: Some(Mode::Idle),
            custom_mode: 0,
        },
    );
    r.recv_from(
        7,
        VehicleMsg::Target {
            time_boot_ms: 0,
            x: 4.0,
            z: -4.0,
        },
    );
    r.recv_from(
        1,
        VehicleMsg::Heartbeat {
            armed: true,
            mode: Some(Mode::Offboard),
            custom_mode: 1,
        },
    );
    for m in state_msgs(16) {
        r.recv_from(7, m);
    }
    let out = r.take();
    assert!(commands(&out).contains(&CompanionMsg::arm(7, true)));
    assert_eq!(r.c.vehicle_sysid(), Some(7));
    assert_eq!(r.c.stats().foreign, 1);
    assert!(r.events.contains(&Event::VehicleFound {
        sysid: 7,
        compid: 1
    }));
}

#[test]
fn a_configured_component_filters_the_others() {
    let mut r = Rig::new(CompanionConfig {
        vehicle_compid: Some(1),
        ..CompanionConfig::default()
    });
    r.c.handle_message(
        r.now(),
        Envelope {
            sysid: 1,
            compid: 154,
            msg: state_msgs(16)[0].clone(),
        },
    );
    r.drain();
    assert_eq!(r.c.stats().foreign, 1);
}

#[test]
fn status_is_reported_every_second() {
    let mut r = flying(CompanionConfig::default());
    r.fly(116, 130); // to ~2.2 s
    let statuses: Vec<Status> = r
        .events
        .iter()
        .filter_map(|e| match e {
            Event::Status(s) => Some(s.clone()),
            _ => None,
        })
        .collect();
    assert_eq!(statuses.len(), 2);
    let s = &statuses[1];
    assert_eq!((s.armed, s.mode), (Some(true), Some(Mode::Offboard)));
    assert_eq!(s.position, Some([4.0, -3.0]));
    assert!((s.target_distance.unwrap() - 1.0).abs() < 1e-9);
    let link = LinkStats {
        frames: 900,
        dropped: 2,
        bad_crc: 1,
        refused: 3,
        ..LinkStats::default()
    };
    let line = s.line(Some(&link));
    for part in [
        "OFFBOARD ARMED",
        "x   4.00 m",
        "h   3.00 m",
        "target  1.00 m",
        "rx 900 drop 2 err 1 refused 3",
        "ep 0/1",
    ] {
        assert!(line.contains(part), "{line:?} lacks {part:?}");
    }
    assert!(Status {
        armed: None,
        ..s.clone()
    }
    .to_string()
    .starts_with("no vehicle"));
}

#[test]
fn step_events_carry_the_transition() {
    let mut r = flying(CompanionConfig {
        step_events: true,
        ..CompanionConfig::default()
    });
    r.at(116);
    r.state(116);
    let steps: Vec<Step> = r
        .take_events()
        .into_iter()
        .filter_map(|e| match e {
            Event::Step(s) => Some(*s),
            _ => None,
        })
        .collect();
    assert_eq!(steps.len(), 1);
    assert_eq!(steps[0].time_boot_ms, 116);
    assert_eq!(steps[0].thrust_setpoint, Some([0.5, 0.5]));
    assert_eq!(steps[0].target, [4.0, -4.0]);
    let [_, _, servo] = state_msgs(132);
    r.recv(servo);
    assert_eq!(
        r.take_events(),
        vec![Event::Servo {
            time_usec: 132_000,
            servo_raw: [1500, 1500]
        }]
    );
}

#[test]
fn invalid_configs_are_refused() {
    let bad = [
        (
            CompanionConfig {
                episodes: 0,
                ..CompanionConfig::default()
            },
            ConfigError::NoEpisodes,
        ),
        (
            CompanionConfig {
                stale_after: Duration::ZERO,
                ..CompanionConfig::default()
            },
            ConfigError::ZeroPeriod("stale_after"),
        ),
        (
            CompanionConfig {
                target: Some([f32::NAN, 1.0]),
                ..CompanionConfig::default()
            },
            ConfigError::Target {
                x: f32::NAN,
                z: 1.0,
                w: 8.0,
                h: 8.0,
            },
        ),
        (
            CompanionConfig {
                target: Some([4.0, 1.0]),
                ..CompanionConfig::default()
            },
            ConfigError::Target {
                x: 4.0,
                z: 1.0,
                w: 8.0,
                h: 8.0,
            },
        ),
        (
            CompanionConfig {
                target: Some([8.0, -4.0]),
                ..CompanionConfig::default()
            },
            ConfigError::Target {
                x: 8.0,
                z: -4.0,
                w: 8.0,
                h: 8.0,
            },
        ),
        (
            CompanionConfig {
                box_size_px: [0.0, 800.0],
                ..CompanionConfig::default()
            },
            ConfigError::BoxSize([0.0, 800.0]),
        ),
    ];
    for (cfg, want) in bad {
        match Companion::new(cfg, Box::new(Hover)) {
            Err(e) => assert_eq!(e.to_string(), want.to_string()),
            Ok(_) => panic!("accepted an invalid config"),
        }
    }
}

/// One scripted vehicle action.
#[derive(Clone, Debug)]
enum Act {
    Wait(u16),
    Part { back: u8, att: bool },
    Heartbeat(bool, u8),
    Foreign,
}

fn act() -> impl Strategy<Value = Act> {
    prop_oneof![
        (1u16..300).prop_map(Act::Wait),
        (0u8..4, any::<bool>()).prop_map(|(back, att)| Act::Part { back, att }),
        (any::<bool>(), 0u8..3).prop_map(|(a, m)| Act::Heartbeat(a, m)),
        Just(Act::Foreign),
    ]
}

proptest! {
    #![proptest_config(proptest::test_runner::Config { cases: 128, failure_persistence: None, ..Default::default() })]

    /// Whatever the vehicle does: nothing but heartbeats before the first
    /// state, setpoint times never go backwards, and a state is answered
    /// twice only when it came again after `reanswer_after`.
    #[test]
    fn random_vehicle_scripts_keep_the_rules(script in proptest::collection::vec(act(), 1..200)) {
        let mut r = Rig::new(CompanionConfig::default());
        r.target(4.0, -4.0);
        let mut newest = 0u32;
        let mut ms = 0u64;
        for a in script {
            match a {
                Act::Wait(d) => { ms += u64::from(d); newest = ms as u32; r.at(ms); }
                Act::Part { back, att } => {
                    let t = newest.saturating_sub(u32::from(back) * STEP_MS);
                    let [a_msg, p_msg, _] = state_msgs(t);
                    r.recv(if att { a_msg } else { p_msg });
                }
                Act::Heartbeat(armed, m) => {
                    let mode = [Mode::Idle, Mode::Offboard, Mode::Auto][usize::from(m)];
                    r.heartbeat(armed, mode);
                }
                Act::Foreign => { for m in state_msgs(newest) { r.recv_from(9, m); } }
            }
            let first_state_at = r.events.iter().position(|e| matches!(e, Event::FirstState { .. }));
            if first_state_at.is_none() {
                prop_assert!(r.sent.iter().all(|s| s.msg == CompanionMsg::Heartbeat));
            }
        }
        let mut last: Option<(u64, u64)> = None;
        for s in &r.sent {
            if let CompanionMsg::ActuatorControls { time_usec, .. } = s.msg {
                if let Some((lt, lat)) = last {
                    prop_assert!(time_usec >= lt, "setpoint went back in time");
                    if time_usec == lt {
                        prop_assert!(s.at_ms - lat >= 50, "answered twice within 50 ms");
                    }
                }
                last = Some((time_usec, s.at_ms));
            }
        }
        let st = r.c.stats();
        prop_assert_eq!(st.foreign % 3, 0);
        prop_assert!(st.setpoints <= st.states + st.reanswered);
    }
}

#[test]
fn through_real_mavlink_bytes_with_faults_on_the_link() {
    use crate::mav::{Decoder, Encoder, Version};
    let mut vehicle = Encoder::new(1, 1);
    let mut link_in = Decoder::<VehicleMsg>::new();
    let mut companion_out = Encoder::new(1, crate::mav::proto::COMPANION_COMPID);
    let mut vehicle_in = Decoder::<crate::mav::proto::CompanionMsg>::new();
    let mut c = Companion::new(CompanionConfig::default(), Box::new(Hover)).unwrap();
    let t0 = Instant::now();
    c.handle_timeout(t0);
    let mut heard = Vec::new();
    for step in 0..30u32 {
        let now = t0 + Duration::from_millis(u64::from(step) * 16);
        let t = 1000 + step * 16;
        let mut datagram = Vec::new();
        if step == 0 {
            let hb = VehicleMsg::Heartbeat {
                armed: false,
                mode: Some(Mode::Idle),
                custom_mode: 0,
            };
            vehicle.encode(&hb, &mut datagram).unwrap();
            vehicle.set_version(Version::V1);
            vehicle
                .encode(
                    &VehicleMsg::Target {
                        time_boot_ms: t,
                        x: 4.0,
                        z: -4.0,
                    },
                    &mut datagram,
                )
                .unwrap();
            vehicle.set_version(Version::V2);
        }
        let [att, pos, servo] = state_msgs(t);
        // Odd steps: the attitude travels as MAVLink 1; every 5th: a NaN
        // position (refused by the mapping) and a garbage datagram.
        vehicle.set_version(if step % 2 == 1 {
            Version::V1
        } else {
            Version::V2
        });
        vehicle.encode(&att, &mut datagram).unwrap();
        vehicle.set_version(Version::V2);
        if step % 5 == 4 {
            let nan = VehicleMsg::LocalPosition {
                time_boot_ms: t,
                x: f32::NAN,
                z: 0.0,
                vx: 0.0,
                vz: 0.0,
            };
            vehicle.encode_unchecked(&nan, &mut datagram).unwrap();
            link_in.push_datagram(&[0xFD, 0x40, 0x00, 0xFE, 0x13, 0x37]);
        } else {
            vehicle.encode(&pos, &mut datagram).unwrap();
        }
        vehicle.encode(&servo, &mut datagram).unwrap();
        link_in.push_datagram(&datagram);
        while let Some(item) = link_in.next() {
            if let Ok(env) = item {
                c.handle_message(now, env);
            }
        }
        c.handle_timeout(now);
        let mut out = Vec::new();
        while let Some(m) = c.poll_transmit() {
            companion_out.encode(&m, &mut out).unwrap();
        }
        vehicle_in.push_datagram(&out);
        while let Some(item) = vehicle_in.next() {
            heard.push(item.expect("the companion sends only valid profile messages"));
        }
    }
    assert!(heard
        .iter()
        .all(|e| (e.sysid, e.compid) == (1, crate::mav::proto::COMPANION_COMPID)));
    let msgs: Vec<CompanionMsg> = heard.into_iter().map(|e| e.msg).collect();
    assert_eq!(msgs[0], CompanionMsg::Heartbeat);
    let times = setpoint_times(&msgs);
    let want: Vec<u64> = (0..30u32)
        .filter(|s| s % 5 != 4)
        .map(|s| u64::from(1000 + s * 16) * 1000)
        .collect();
    assert_eq!(times, want);
    assert_eq!(
        commands(&msgs)[..2],
        [
            CompanionMsg::arm(1, true),
            CompanionMsg::set_mode(1, Mode::Offboard)
        ]
    );
    let link = link_in.stats();
    assert_eq!(link.refused, 6);
    assert_eq!(link.v1_frames, 16);
    assert!(link.errors() >= 6, "{link:?}");
    assert_eq!(link.dropped, 0);
}

// ---- pilots, the safety envelope and hand-back ----

/// A state at `t` with position (x, z) [m], pitch [rad] and servo PWM.
fn state_at(r: &mut Rig, t: u32, x: f32, z: f32, pitch: f32, servo: [u16; 2]) {
    r.recv(VehicleMsg::Attitude {
        time_boot_ms: t,
        pitch,
        pitch_rate: 0.0,
    });
    r.recv(VehicleMsg::LocalPosition {
        time_boot_ms: t,
        x,
        z,
        vx: 0.0,
        vz: 0.0,
    });
    r.recv(VehicleMsg::ServoOutput {
        time_usec: t.wrapping_mul(1000),
        servo_raw: servo,
    });
}

fn mode_requests(msgs: &[CompanionMsg]) -> Vec<u32> {
    msgs.iter()
        .filter_map(|m| match m {
            CompanionMsg::Command {
                command, params, ..
            } if *command == crate::mav::proto::CMD_DO_SET_MODE => Some(params[1] as u32),
            _ => None,
        })
        .collect()
}

fn arm_requests(msgs: &[CompanionMsg]) -> Vec<f32> {
    msgs.iter()
        .filter_map(|m| match m {
            CompanionMsg::Command {
                command, params, ..
            } if *command == crate::mav::proto::CMD_ARM_DISARM => Some(params[0]),
            _ => None,
        })
        .collect()
}

fn enveloped() -> CompanionConfig {
    CompanionConfig {
        step_events: true,
        episodes: 5,
        envelope: Some(SafetyEnvelope {
            margin_m: 0.5,
            tilt_limit_rad: 1.0,
            lookahead_s: 0.0,
            resume_after: Some(Duration::from_millis(500)),
        }),
        ..CompanionConfig::default()
    }
}

#[test]
fn the_vehicle_pilot_arms_in_auto_and_never_sends_a_setpoint() {
    let mut r = Rig::new(CompanionConfig {
        pilot: Pilot::Vehicle { arm: true },
        step_events: true,
        ..CompanionConfig::default()
    });
    r.heartbeat(false, Mode::Idle);
    r.target(4.0, -4.0);
    r.at(100);
    r.state(100);
    let sent = r.take();
    assert_eq!(arm_requests(&sent), vec![1.0]);
    assert_eq!(mode_requests(&sent), vec![Mode::Auto.custom_mode()]);
    r.heartbeat(true, Mode::Auto);
    r.take();
    r.take_events();
    r.fly(116, 30);
    let sent = r.take();
    assert!(setpoint_times(&sent).is_empty(), "{sent:?}");
    assert!(commands(&sent).is_empty(), "{sent:?}");
    let steps: Vec<Step> = r
        .take_events()
        .into_iter()
        .filter_map(|e| match e {
            Event::Step(s) => Some(*s),
            _ => None,
        })
        .collect();
    assert_eq!(steps.len(), 30);
    assert!(steps
        .iter()
        .all(|s| s.action.is_none() && s.thrust_setpoint.is_none()));
    // The observation is still the training one.
    assert_eq!(steps[0].obs, steps[1].obs);
    // Shutdown in the air with HandBack leaves an AUTO flight alone.
    let mut r2 = Rig::new(CompanionConfig {
        pilot: Pilot::Vehicle { arm: true },
        on_shutdown: OnShutdown::HandBack,
        ..CompanionConfig::default()
    });
    r2.heartbeat(true, Mode::Auto);
    r2.target(4.0, -4.0);
    r2.at(100);
    r2.state(100);
    r2.take();
    let now = r2.now();
    r2.c.shutdown(now);
    r2.drain();
    assert!(commands(&r2.take()).is_empty());
    assert_eq!(r2.c.done(), Some(DoneReason::Shutdown { confirmed: true }));
}

#[test]
fn the_envelope_hands_back_to_auto_and_resumes_when_well_inside() {
    let mut r = flying(enveloped());
    // Following is established by the servo of the next state.
    state_at(&mut r, 116, 4.0, -3.0, 0.0, [1500, 1500]);
    state_at(&mut r, 132, 4.0, -3.0, 0.0, [1500, 1500]);
    assert!(r.c.policy_flies());
    r.take();
    r.take_events();
    // Near the floor: no setpoint, DO_SET_MODE AUTO at once.
    state_at(&mut r, 148, 4.0, -0.4, 0.0, [1500, 1500]);
    let sent = r.take();
    assert!(setpoint_times(&sent).is_empty(), "{sent:?}");
    assert_eq!(mode_requests(&sent), vec![Mode::Auto.custom_mode()]);
    assert!(arm_requests(&sent).is_empty());
    let ev = r.take_events();
    assert!(
        ev.contains(&Event::HandedBack(HandBack::Envelope(EnvelopeTrip::Floor(
            0.4000000059604645
        )))),
        "{ev:?}"
    );
    assert!(!r.c.policy_flies());
    assert_eq!(r.c.stats().envelope_trips, 1);
    r.heartbeat(true, Mode::Auto);
    // AUTO flies; the companion neither answers nor asks for OFFBOARD,
    // until it has held 0.5 s and the vehicle is well inside.
    for k in 0..20u32 {
        let t = 164 + 16 * k;
        r.at(u64::from(t));
        state_at(&mut r, t, 4.0, -3.0, 0.0, [1400, 1400]);
    }
    let sent = r.take();
    assert!(setpoint_times(&sent).is_empty(), "{sent:?}");
    assert!(mode_requests(&sent).is_empty(), "{sent:?}");
    r.at(700);
    state_at(&mut r, 700, 4.0, -3.0, 0.0, [1400, 1400]);
    assert!(r.take_events().contains(&Event::ControlResumed));
    assert_eq!(mode_requests(&r.take()), vec![Mode::Offboard.custom_mode()]);
    r.heartbeat(true, Mode::Offboard);
    r.at(716);
    state_at(&mut r, 716, 4.0, -3.0, 0.0, [1400, 1400]);
    assert_eq!(setpoint_times(&r.take()), vec![716_000]);
}

#[test]
fn the_envelope_waits_for_the_motors_to_follow_and_checks_tilt() {
    let mut r = flying(enveloped());
    // Motors off (throw and fall steps): the envelope does not judge.
    for k in 0..5u32 {
        let t = 116 + 16 * k;
        r.at(u64::from(t));
        state_at(&mut r, t, 4.0, -0.2, 1.3, [1000, 1000]);
    }
    assert!(r.c.policy_flies());
    assert_eq!(setpoint_times(&r.take()).len(), 5);
    // Once they follow, a tilt past the limit trips.
    state_at(&mut r, 196, 4.0, -3.0, 0.0, [1500, 1500]);
    state_at(&mut r, 212, 4.0, -3.0, 0.0, [1500, 1500]);
    assert!(r.c.policy_flies());
    state_at(&mut r, 228, 4.0, -3.0, -1.1, [1500, 1500]);
    assert!(!r.c.policy_flies());
    assert!(r.take_events().iter().any(|e| matches!(
        e,
        Event::HandedBack(HandBack::Envelope(EnvelopeTrip::Tilt(_)))
    )));
    // The episode ends: the next one is the policy's again.
    r.heartbeat(false, Mode::Idle);
    assert!(r.c.policy_flies());
    r.take();
    r.at(1000);
    r.state(1000);
    let sent = r.take();
    assert_eq!(arm_requests(&sent), vec![1.0]);
    assert_eq!(mode_requests(&sent), vec![Mode::Offboard.custom_mode()]);
}

#[test]
fn shutdown_with_hand_back_selects_auto_instead_of_disarming() {
    let mut r = flying(CompanionConfig {
        on_shutdown: OnShutdown::HandBack,
        ..CompanionConfig::default()
    });
    let now = r.now();
    r.c.shutdown(now);
    r.drain();
    let sent = r.take();
    assert_eq!(mode_requests(&sent), vec![Mode::Auto.custom_mode()]);
    assert!(arm_requests(&sent).is_empty());
    assert!(r
        .take_events()
        .contains(&Event::HandedBack(HandBack::Shutdown)));
    // No setpoint once handing back; repeated until the heartbeat shows AUTO.
    r.at(116);
    r.state(116);
    r.at(350);
    let sent = r.take();
    assert!(setpoint_times(&sent).is_empty());
    assert_eq!(mode_requests(&sent), vec![Mode::Auto.custom_mode()]);
    assert_eq!(r.c.done(), None);
    r.heartbeat(true, Mode::Auto);
    assert_eq!(r.c.done(), Some(DoneReason::Shutdown { confirmed: true }));
}

#[test]
fn a_done_companion_restarts_with_a_new_policy() {
    struct Full;
    impl Policy for Full {
        fn act(&mut self, _: &Obs) -> Action {
            [1.0, 1.0]
        }
    }
    let mut r = flying(CompanionConfig {
        on_shutdown: OnShutdown::HandBack,
        ..CompanionConfig::default()
    });
    let now = r.now();
    r.c.shutdown(now);
    r.heartbeat(true, Mode::Auto);
    assert!(r.c.done().is_some());
    r.take();
    r.c.set_policy(Box::new(Full));
    let now = r.now();
    r.c.restart(now, Pilot::Policy);
    r.drain();
    assert_eq!(r.c.done(), None);
    assert_eq!(mode_requests(&r.take()), vec![Mode::Offboard.custom_mode()]);
    r.heartbeat(true, Mode::Offboard);
    r.at(116);
    r.state(116);
    let sent = r.take();
    assert!(sent.iter().any(|m| matches!(
        m,
        CompanionMsg::ActuatorControls {
            thrust_setpoint,
            ..
        } if *thrust_setpoint == [1.0, 1.0]
    )));
    // Handing over to the vehicle while armed in OFFBOARD asks for AUTO.
    let now = r.now();
    r.c.set_pilot(now, Pilot::Vehicle { arm: false });
    r.drain();
    assert_eq!(mode_requests(&r.take()), vec![Mode::Auto.custom_mode()]);
}

#[test]
fn bad_envelopes_are_refused() {
    for e in [
        SafetyEnvelope {
            margin_m: -0.1,
            ..SafetyEnvelope::default()
        },
        SafetyEnvelope {
            tilt_limit_rad: 2.0,
            ..SafetyEnvelope::default()
        },
        SafetyEnvelope {
            margin_m: f64::NAN,
            ..SafetyEnvelope::default()
        },
        SafetyEnvelope {
            lookahead_s: -1.0,
            ..SafetyEnvelope::default()
        },
    ] {
        let cfg = CompanionConfig {
            envelope: Some(e),
            ..CompanionConfig::default()
        };
        assert!(matches!(cfg.validate(), Err(ConfigError::Envelope(_))));
    }
}

#[test]
fn the_envelope_looks_ahead_at_the_velocity() {
    let e = SafetyEnvelope::default();
    let at = |z: f64, vz: f64| NedState {
        x: 4.0,
        z,
        vz,
        ..NedState::default()
    };
    // 1 m up, falling at 3 m/s: 0.25 m in 0.25 s, inside the margin.
    assert!(matches!(
        e.check(&at(-1.0, 3.0), [8.0, 8.0], 1.0),
        Some(EnvelopeTrip::Floor(h)) if (h - 0.25).abs() < 1e-9
    ));
    assert_eq!(e.check(&at(-1.0, 0.0), [8.0, 8.0], 1.0), None);
    // Climbing away from the floor is fine even inside the margin... until
    // the prediction leaves it.
    assert_eq!(e.check(&at(-0.2, -2.0), [8.0, 8.0], 1.0), None);
}

/// Counts the calls a policy gets and the resets between them.
#[derive(Clone, Default)]
struct Counting {
    log: Arc<Mutex<Vec<char>>>,
}
impl Policy for Counting {
    fn act(&mut self, _: &Obs) -> Action {
        self.log.lock().unwrap().push('a');
        [0.0, 0.0]
    }
    fn reset(&mut self) {
        self.log.lock().unwrap().push('R');
    }
}

impl Counting {
    /// The log since the last call, as a string ("RaaaR..").
    fn take(&self) -> String {
        std::mem::take(&mut *self.log.lock().unwrap())
            .into_iter()
            .collect()
    }
}

#[test]
fn the_policy_history_is_reset_at_each_break_in_the_flight_and_only_then() {
    let p = Counting::default();
    let cfg = CompanionConfig {
        step_events: true,
        ..CompanionConfig::default()
    };
    let mut r = Rig::with_policy(cfg, Box::new(p.clone()));
    r.heartbeat(false, Mode::Idle);
    r.target(4.0, -4.0);
    r.at(100);
    r.state(100);
    // The first state of a flight starts a fresh history.
    assert_eq!(p.take(), "Ra");
    r.heartbeat(true, Mode::Offboard);
    // Arming and the mode change break the sequence: one reset, then steady.
    let t = r.fly(116, 10);
    assert_eq!(p.take(), "Raaaaaaaaaa");
    // A duplicate re-sent state and an older, reordered one: no new act and
    // no reset (the duplicate is re-answered from the cache).
    r.state(t - STEP_MS);
    r.state(t - 3 * STEP_MS);
    assert_eq!(p.take(), "");
    // One lost state (a 32 ms gap) is still a continuous history; two lost
    // states (48 ms) are not.
    let t = r.fly(t + STEP_MS, 2);
    assert_eq!(p.take(), "aa");
    let t = r.fly(t + 2 * STEP_MS, 3);
    assert_eq!(p.take(), "Raaa");
    // A lost link, then states again: a fresh history.
    r.at(u64::from(t) + 200);
    assert!(r.c.status().stale);
    r.fly(t + 200, 2);
    let log = p.take();
    assert!(
        log.starts_with('R') && log.matches('R').count() == 1,
        "{log}"
    );
    assert!(r.c.stats().history_resets >= 4);
    // Every answered Step reports whether the history was reset before it:
    // the same sequence the policy saw.
    let flags: String = r
        .events
        .iter()
        .filter_map(|e| match e {
            Event::Step(s) if s.action.is_some() => Some(if s.history_reset { "Ra" } else { "a" }),
            Event::Step(s) => {
                assert!(!s.history_reset);
                None
            }
            _ => None,
        })
        .collect();
    assert_eq!(
        flags,
        ["Ra", "Raaaaaaaaaa", "", "aa", "Raaa", &log].concat(),
        "reset flags of the Step events"
    );
}

#[test]
fn the_policy_history_is_reset_when_the_envelope_hands_back() {
    let p = Counting::default();
    let mut r = Rig::with_policy(enveloped(), Box::new(p.clone()));
    r.heartbeat(false, Mode::Idle);
    r.target(4.0, -4.0);
    r.at(100);
    r.state(100);
    r.heartbeat(true, Mode::Offboard);
    state_at(&mut r, 116, 4.0, -3.0, 0.0, [1500, 1500]);
    state_at(&mut r, 132, 4.0, -3.0, 0.0, [1500, 1500]);
    assert!(r.c.policy_flies());
    assert_eq!(p.take(), "RaRaa");
    // Near the floor: handed back to AUTO, the policy is not asked.
    state_at(&mut r, 148, 4.0, -0.4, 0.0, [1500, 1500]);
    r.heartbeat(true, Mode::Auto);
    for k in 0..20u32 {
        let t = 164 + 16 * k;
        r.at(u64::from(t));
        state_at(&mut r, t, 4.0, -3.0, 0.0, [1400, 1400]);
    }
    assert_eq!(p.take(), "");
    r.at(700);
    state_at(&mut r, 700, 4.0, -3.0, 0.0, [1400, 1400]);
    r.heartbeat(true, Mode::Offboard);
    for t in [716, 732, 748] {
        r.at(u64::from(t));
        state_at(&mut r, t, 4.0, -3.0, 0.0, [1500, 1500]);
    }
    // Back in OFFBOARD the policy flies from a fresh history, and keeps it
    // once the servo outputs show the motors following its setpoints (the
    // servo of 716 still shows AUTO's, so 732 starts afresh once more).
    assert_eq!(p.take(), "RaRaa");
    // Motors that stop following (AUTO took over without a heartbeat yet)
    // break the history at the next state.
    state_at(&mut r, 764, 4.0, -3.0, 0.0, [1400, 1400]);
    state_at(&mut r, 780, 4.0, -3.0, 0.0, [1500, 1500]);
    assert_eq!(p.take(), "aRa");
}
