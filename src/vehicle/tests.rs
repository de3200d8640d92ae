//! Vehicle tests: a scripted companion drives the state machine over
//! virtual time (an `Instant` advanced by `Duration`s, never the clock).

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use super::*;
use crate::frames;
use crate::mav::proto::{
    AckResult, CompanionMsg, Envelope, Mode, VehicleMsg, CMD_ARM_DISARM, CMD_DO_SET_MODE,
};
use crate::sim::params::TaskParams;

const MS: Duration = Duration::from_millis(1);

/// One state as the companion assembles it.
#[derive(Clone, Copy, Debug, PartialEq)]
struct State {
    /// When the vehicle sent it.
    at: Instant,
    time_boot_ms: u32,
    x: f32,
    z: f32,
    pitch: f32,
    servo: [u16; 2],
}

/// What a scripted companion does with each complete state.
type Answer = Box<dyn FnMut(&State) -> Option<[f32; 2]>>;

/// A discrete-event loop: the vehicle's timers and a companion whose
/// messages arrive after a fixed latency.
struct Sim {
    v: Vehicle,
    t0: Instant,
    now: Instant,
    latency: Duration,
    inbox: VecDeque<(Instant, CompanionMsg)>,
    log: Vec<(Duration, VehicleMsg)>,
    events: Vec<VehicleEvent>,
    states: Vec<State>,
    answer: Option<Answer>,
    partial: Option<State>,
}

impl Sim {
    fn new(cfg: VehicleConfig) -> Self {
        Self::at(cfg, Instant::now())
    }

    fn at(cfg: VehicleConfig, t0: Instant) -> Self {
        let mut s = Sim {
            v: Vehicle::new(cfg, t0),
            t0,
            now: t0,
            latency: MS,
            inbox: VecDeque::new(),
            log: Vec::new(),
            events: Vec::new(),
            states: Vec::new(),
            answer: None,
            partial: None,
        };
        s.drain();
        s
    }

    /// Answers every complete state with the closure's thrust (None: silence).
    fn answer_with(&mut self, f: impl FnMut(&State) -> Option<[f32; 2]> + 'static) {
        self.answer = Some(Box::new(f));
    }

    fn hover(&mut self) {
        self.answer_with(|_| Some([0.5, 0.5]));
    }

    fn silent(&mut self) {
        self.answer = None;
    }

    /// Delivers `msg` to the vehicle now (no latency).
    fn send(&mut self, msg: CompanionMsg) {
        self.v.handle_message(
            self.now,
            Envelope {
                sysid: 1,
                compid: crate::mav::proto::COMPANION_COMPID,
                msg,
            },
        );
        self.drain();
    }

    fn drain(&mut self) {
        while let Some(m) = self.v.poll_transmit() {
            self.observe(&m);
            self.log.push((self.now - self.t0, m));
        }
        while let Some(e) = self.v.poll_event() {
            self.events.push(e);
        }
    }

    /// The companion side: assemble states, answer them.
    fn observe(&mut self, m: &VehicleMsg) {
        match *m {
            VehicleMsg::Attitude {
                time_boot_ms,
                pitch,
                ..
            } => {
                self.partial = Some(State {
                    at: self.now,
                    time_boot_ms,
                    x: f32::NAN,
                    z: f32::NAN,
                    pitch,
                    servo: [0, 0],
                });
            }
            VehicleMsg::LocalPosition {
                time_boot_ms, x, z, ..
            } => {
                if let Some(p) = &mut self.partial {
                    assert_eq!(p.time_boot_ms, time_boot_ms, "one time stamp per state");
                    p.x = x;
                    p.z = z;
                }
            }
            VehicleMsg::ServoOutput {
                time_usec,
                servo_raw,
            } => {
                let mut p = self.partial.take().expect("servo output closes a state");
                assert_eq!(time_usec, 1000 * p.time_boot_ms);
                p.servo = servo_raw;
                self.states.push(p);
                if let Some(f) = &mut self.answer {
                    if let Some(u) = f(&p) {
                        let msg = CompanionMsg::ActuatorControls {
                            time_usec: 1000 * p.time_boot_ms as u64,
                            thrust_setpoint: u,
                            armed: true,
                            lockstep: false,
                        };
                        self.inbox.push_back((self.now + self.latency, msg));
                    }
                }
            }
            _ => {}
        }
    }

    /// Runs timers and deliveries up to `end`.
    fn run_until(&mut self, end: Instant) {
        loop {
            let tv = self
                .v
                .poll_timeout()
                .expect("the vehicle always has a deadline");
            let ti = self.inbox.front().map(|m| m.0);
            let next = ti.map_or(tv, |ti| ti.min(tv));
            if next > end {
                self.now = end;
                return;
            }
            self.now = next;
            if ti == Some(next) {
                let (_, msg) = self.inbox.pop_front().unwrap();
                self.send(msg);
            } else {
                self.v.handle_timeout(self.now);
                self.drain();
            }
        }
    }

    fn run_for(&mut self, d: Duration) {
        self.run_until(self.now + d);
    }

    /// Runs until an episode ends (at most `limit`), returning its report.
    fn run_episode(&mut self, limit: Duration) -> EpisodeReport {
        let end = self.now + limit;
        let before = self.ended().len();
        while self.now < end && self.ended().len() == before {
            self.run_for(50 * MS);
        }
        self.ended()
            .get(before)
            .cloned()
            .expect("the episode ended")
    }

    fn ended(&self) -> Vec<EpisodeReport> {
        self.events
            .iter()
            .filter_map(|e| match e {
                VehicleEvent::EpisodeEnded(r) => Some(r.clone()),
                _ => None,
            })
            .collect()
    }

    fn log_from(&self, i: usize) -> Vec<&VehicleMsg> {
        self.log[i..].iter().map(|(_, m)| m).collect()
    }

    fn elapsed(&self) -> Duration {
        self.now - self.t0
    }

    fn acks(&self) -> Vec<(u16, AckResult)> {
        self.log
            .iter()
            .filter_map(|(_, m)| match m {
                VehicleMsg::CommandAck { command, result } => Some((*command, *result)),
                _ => None,
            })
            .collect()
    }

    fn texts(&self) -> Vec<String> {
        self.log
            .iter()
            .filter_map(|(_, m)| match m {
                VehicleMsg::StatusText { text, .. } => Some(text.clone()),
                _ => None,
            })
            .collect()
    }

    fn heartbeats(&self) -> Vec<(Duration, bool, Option<Mode>)> {
        self.log
            .iter()
            .filter_map(|(t, m)| match m {
                VehicleMsg::Heartbeat { armed, mode, .. } => Some((*t, *armed, *mode)),
                _ => None,
            })
            .collect()
    }

    fn start_offboard(&mut self) {
        self.send(CompanionMsg::set_mode(1, Mode::Offboard));
        self.send(CompanionMsg::arm(1, true));
    }
}

fn lockstep() -> VehicleConfig {
    VehicleConfig {
        lockstep: true,
        ..VehicleConfig::default()
    }
}

/// A config whose episodes are `steps` long.
fn short(steps: u32, lockstep: bool) -> VehicleConfig {
    let mut p = TaskParams::default();
    p.mdp.max_steps = steps;
    VehicleConfig {
        lockstep,
        tasks: TaskSource::Fixed(p),
        first_seed: 1000,
        ..VehicleConfig::default()
    }
}

/// Level, at rest, no throw and no fall: hover thrust holds the drone still.
fn calm_params(steps: u32) -> TaskParams {
    let mut p = TaskParams::default();
    p.mdp.max_steps = steps;
    p.mdp.initial_throw = false;
    p.mdp.fall_steps = 0;
    p.mdp.start_angle = [0.0, 0.0];
    p
}

/// A config of [`calm_params`] episodes.
fn calm(steps: u32, lockstep: bool) -> VehicleConfig {
    let p = calm_params(steps);
    VehicleConfig {
        lockstep,
        tasks: TaskSource::Fixed(p),
        first_seed: 1000,
        ..VehicleConfig::default()
    }
}

/// The tick count whose time stamp is `ms`.
fn ticks_of(ms: u32) -> u64 {
    let n = (ms as u64 * PHYSICS_HZ + 500) / 1000;
    assert_eq!(time_boot_ms(n), ms);
    n
}

/// Throw plus fall sub-steps of the default task.
const OPENING: usize = 11;

#[test]
fn time_stamps_round_the_step_clock() {
    assert_eq!(time_boot_ms(0), 0);
    assert_eq!(time_boot_ms(1), 17);
    assert_eq!(time_boot_ms(2), 33);
    assert_eq!(time_boot_ms(3), 50);
    assert_eq!(time_boot_ms(60), 1000);
    assert_eq!(time_boot_ms(61), 1017);
    assert_eq!(LOCKSTEP_TOLERANCE_US, 8333);
}

#[test]
fn boots_idle_and_streams_the_frozen_state_at_60_hz() {
    let mut s = Sim::new(VehicleConfig::default());
    assert!(matches!(
        s.log[0].1,
        VehicleMsg::Heartbeat {
            armed: false,
            mode: Some(Mode::Idle),
            custom_mode: 0
        }
    ));
    assert!(matches!(
        s.log[1].1,
        VehicleMsg::Target {
            time_boot_ms: 0,
            ..
        }
    ));
    assert_eq!(s.states.len(), 1);
    s.run_for(Duration::from_millis(2500));
    // 60 Hz for 2.5 s, plus the boot state.
    assert_eq!(s.states.len(), 151);
    for w in s.states.windows(2) {
        let dt = w[1].time_boot_ms - w[0].time_boot_ms;
        assert!(dt == 16 || dt == 17, "{dt}");
        let wall = w[1].at - w[0].at;
        assert!(wall.abs_diff(Duration::from_nanos(16_666_667)) <= Duration::from_nanos(1));
        // Frozen: no physics while waiting.
        assert_eq!((w[0].x, w[0].z, w[0].pitch), (w[1].x, w[1].z, w[1].pitch));
        assert_eq!(w[1].servo, [1000, 1000]);
    }
    assert_eq!(s.v.stats().physics_steps, 0);
    // Heartbeats at boot, 1 s and 2 s; targets likewise.
    assert_eq!(s.heartbeats().len(), 3);
    let targets = s
        .log
        .iter()
        .filter(|(_, m)| matches!(m, VehicleMsg::Target { .. }))
        .count();
    assert_eq!(targets, 3);
}

#[test]
fn arming_runs_throw_and_fall_then_offboard_hover_controls() {
    let mut s = Sim::new(short(100, false));
    s.hover();
    s.run_for(100 * MS);
    let armed_at = s.elapsed();
    s.start_offboard();
    assert_eq!(
        s.acks(),
        vec![
            (CMD_DO_SET_MODE, AckResult::Accepted),
            (CMD_ARM_DISARM, AckResult::Accepted)
        ]
    );
    let hb = s.heartbeats();
    assert_eq!(hb[hb.len() - 2].2, Some(Mode::Offboard));
    assert_eq!(hb[hb.len() - 1], (armed_at, true, Some(Mode::Offboard)));
    assert!(s.texts().iter().any(|t| t == "episode 0 start seed 1000"));
    assert_eq!(
        s.events[0],
        VehicleEvent::EpisodeStarted {
            episode: 0,
            seed: 1000
        }
    );

    let n0 = s.states.len();
    s.run_for(Duration::from_secs(1));
    let flight: Vec<State> = s.states[n0..].to_vec();
    assert_eq!(flight.len(), 60);
    for w in flight.windows(2) {
        assert!(w[1].at - w[0].at <= Duration::from_nanos(16_666_668));
    }
    // Throw and fall: motors off; then the companion's hover thrust.
    assert!(flight[..OPENING].iter().all(|st| st.servo == [1000, 1000]));
    assert!(flight[OPENING..].iter().all(|st| st.servo == [1500, 1500]));
    assert_eq!(s.v.stats().physics_steps, 60);
    assert_eq!(s.v.env().steps() as usize, 60 - OPENING);
    // It moves: the throw is real physics.
    assert_ne!((flight[0].x, flight[0].z), (flight[59].x, flight[59].z));
    // The state shows the env's frame body.
    let f = frames::NedState::from_env(&s.v.env().frame_state());
    assert_eq!(flight[59].x, f.x as f32);
    assert_eq!(flight[59].pitch, f.pitch as f32);
}

#[test]
fn servo_output_is_the_command_of_the_step_that_ended() {
    let mut s = Sim::new(short(100, true));
    // Each state answered with a thrust derived from its own time stamp.
    let u_of = |ms: u32| {
        let c = 0.45 + (ms % 5) as f32 * 0.025;
        [c, c + 0.01 * ((ms % 3) as f32 - 1.0)]
    };
    s.answer_with(move |st| Some(u_of(st.time_boot_ms)));
    s.start_offboard();
    s.run_for(Duration::from_millis(60));
    let n = s.states.len();
    assert!(
        n > 40 && s.v.in_flight(),
        "{n} {:?} {:?}",
        s.v.stats(),
        s.texts()
    );
    let fall_end = s
        .states
        .iter()
        .position(|st| st.servo != [1000, 1000])
        .unwrap();
    for w in s.states[fall_end - 1..].windows(2) {
        // Re-sent duplicates carry the same stamp and servo; skip them.
        if w[1].time_boot_ms == w[0].time_boot_ms {
            continue;
        }
        let u = u_of(w[0].time_boot_ms);
        assert_eq!(
            w[1].servo,
            [frames::thrust_to_pwm(u[0]), frames::thrust_to_pwm(u[1])]
        );
    }
}

#[test]
fn lockstep_advances_only_on_matching_controls_and_resends() {
    let mut s = Sim::new(lockstep());
    s.run_for(100 * MS);
    s.start_offboard();
    let steps0 = s.v.stats().physics_steps;
    // Arming re-sent the current state at once.
    let cur = *s.states.last().unwrap();
    assert_eq!(cur.time_boot_ms, s.v.time_boot_ms());

    // Wall time alone does not advance the physics; re-sends every 100 ms.
    s.run_for(Duration::from_millis(250));
    assert_eq!(s.v.stats().physics_steps, steps0);
    assert_eq!(s.v.stats().lockstep_resends, 2);
    let last = *s.states.last().unwrap();
    assert_eq!(last.time_boot_ms, cur.time_boot_ms);

    let ctl = |time_usec: u64| CompanionMsg::ActuatorControls {
        time_usec,
        thrust_setpoint: [0.5, 0.5],
        armed: true,
        lockstep: true,
    };
    let t = 1000 * cur.time_boot_ms as u64;
    // A control for another state is stale: counted, ignored.
    s.send(ctl(t + 16_667));
    s.send(ctl(t.saturating_sub(9_000)));
    assert_eq!(s.v.stats().controls_stale, 2);
    assert_eq!(s.v.stats().physics_steps, steps0);
    // Within half a step: exactly one physics step and one new state.
    let n = s.states.len();
    s.send(ctl(t + 8_000));
    assert_eq!(s.v.stats().physics_steps, steps0 + 1);
    assert_eq!(s.states.len(), n + 1);
    assert_eq!(
        s.states[n].time_boot_ms,
        time_boot_ms(ticks_of(cur.time_boot_ms) + 1)
    );
    // The same answer again is now stale.
    s.send(ctl(t + 8_000));
    assert_eq!(s.v.stats().physics_steps, steps0 + 1);
    assert_eq!(s.v.stats().controls_stale, 3);
    // Answering every state runs the opening without wall time passing.
    let next = 1000 * s.states[n].time_boot_ms as u64;
    s.send(ctl(next));
    for _ in 0..20 {
        let st = 1000 * s.states.last().unwrap().time_boot_ms as u64;
        s.send(ctl(st));
    }
    assert_eq!(s.v.stats().physics_steps, steps0 + 22);
    assert_eq!(s.v.env().steps() as usize, 22 - OPENING);
}

#[test]
fn lockstep_time_advances_one_step_per_step() {
    let mut s = Sim::new(short(30, true));
    s.hover();
    s.latency = Duration::from_micros(50);
    s.start_offboard();
    let first = s.states.len() - 1;
    let t_first = s.states[first].time_boot_ms;
    let r = s.run_episode(Duration::from_secs(5));
    assert_eq!(r.steps, 30);
    assert_eq!(r.offboard_steps, 30);
    let flight = &s.states[first..first + 1 + OPENING + 30];
    let n0 = ticks_of(t_first);
    for (k, st) in flight.iter().enumerate() {
        assert_eq!(st.time_boot_ms, time_boot_ms(n0 + k as u64), "k {k}");
    }
    // 41 steps took 41 round trips of 50 µs, not 41/60 s.
    assert!(s.states[first + 41].at - s.states[first].at < Duration::from_millis(3));
}

#[test]
fn offboard_falls_back_to_auto_after_half_a_second_of_silence() {
    for lockstep in [false, true] {
        let mut s = Sim::new(calm(400, lockstep));
        s.latency = 10 * MS;
        s.hover();
        s.start_offboard();
        s.run_for(Duration::from_millis(500));
        assert_eq!(s.v.mode(), Mode::Offboard);
        s.silent();
        s.inbox.clear();
        let quiet = s.elapsed();
        s.run_for(Duration::from_millis(480));
        assert_eq!(s.v.mode(), Mode::Offboard, "lockstep {lockstep}");
        s.run_for(Duration::from_millis(30));
        assert_eq!(s.v.mode(), Mode::Auto, "lockstep {lockstep}");
        assert_eq!(s.v.stats().failsafes, 1);
        let (t, armed, mode) = *s.heartbeats().last().unwrap();
        assert!(armed && mode == Some(Mode::Auto));
        // The last control was sent one latency before the silence began
        // and arrived at most one step later.
        assert!(
            t >= quiet + Duration::from_millis(483) && t <= quiet + Duration::from_millis(501),
            "{t:?} {quiet:?}"
        );
        assert!(s.texts().iter().any(|x| x.starts_with("OFFBOARD lost")));
        assert!(s
            .events
            .contains(&VehicleEvent::OffboardFailsafe { episode: 0 }));
        // AUTO keeps flying at 60 Hz on its own.
        let steps = s.v.stats().physics_steps;
        s.run_for(Duration::from_secs(1));
        assert!((59..=61).contains(&(s.v.stats().physics_steps - steps)));
        assert_eq!(s.v.mode(), Mode::Auto);
    }
}

#[test]
fn refused_controls_are_counted_never_applied_and_keep_the_timer() {
    let mut s = Sim::new(short(400, false));
    s.hover();
    s.start_offboard();
    s.run_for(Duration::from_millis(400));
    // From now on the companion sends only garbage.
    s.answer_with(|st| {
        Some(if st.time_boot_ms % 2 == 0 {
            [1.5, 0.5]
        } else {
            [f32::NAN, 0.5]
        })
    });
    s.run_for(20 * MS);
    let from = s.log.len();
    s.run_for(Duration::from_millis(280));
    assert!(s.v.stats().controls_refused >= 15);
    for m in s.log_from(from) {
        if let VehicleMsg::ServoOutput { servo_raw, .. } = m {
            assert_eq!(*servo_raw, [1500, 1500]);
        }
    }
    assert_eq!(s.v.mode(), Mode::Offboard);
    s.run_for(Duration::from_millis(250));
    assert_eq!(
        s.v.mode(),
        Mode::Auto,
        "refused controls must not feed the failsafe timer"
    );

    // In lockstep a refused control with the right time stamp does not step.
    let mut s = Sim::new(lockstep());
    s.start_offboard();
    let t = 1000 * s.v.time_boot_ms() as u64;
    let steps = s.v.stats().physics_steps;
    for u in [[-0.1, 0.5], [0.5, 1.01], [f32::INFINITY, 0.5]] {
        s.send(CompanionMsg::ActuatorControls {
            time_usec: t,
            thrust_setpoint: u,
            armed: true,
            lockstep: true,
        });
    }
    assert_eq!(s.v.stats().physics_steps, steps);
    assert_eq!(s.v.stats().controls_refused, 3);
    assert_eq!(s.v.stats().controls_stale, 0);
}

#[test]
fn commands_are_acknowledged_per_contract() {
    let mut s = Sim::new(VehicleConfig::default());
    let cmd = |target_system, command, p1: f32, p2: f32| {
        let mut params = [0.0; 7];
        params[0] = p1;
        params[1] = p2;
        CompanionMsg::Command {
            target_system,
            command,
            params,
        }
    };
    s.send(cmd(1, CMD_ARM_DISARM, 2.0, 0.0));
    s.send(cmd(1, CMD_ARM_DISARM, f32::NAN, 0.0));
    s.send(cmd(1, 511, 0.0, 0.0));
    s.send(cmd(7, CMD_ARM_DISARM, 1.0, 0.0));
    s.send(cmd(1, CMD_DO_SET_MODE, 0.0, 1.0));
    s.send(cmd(1, CMD_DO_SET_MODE, 1.0, 3.0));
    s.send(cmd(1, CMD_DO_SET_MODE, 1.0, 1.5));
    s.send(cmd(0, CMD_DO_SET_MODE, 217.0, 2.0));
    assert_eq!(s.v.mode(), Mode::Auto);
    assert!(!s.v.armed());
    s.send(cmd(0, CMD_ARM_DISARM, 1.0, 0.0));
    assert!(s.v.armed() && s.v.in_flight());
    s.send(cmd(1, CMD_DO_SET_MODE, 1.0, 0.0));
    assert_eq!(
        s.acks(),
        vec![
            (CMD_ARM_DISARM, AckResult::Denied),
            (CMD_ARM_DISARM, AckResult::Denied),
            (511, AckResult::Unsupported),
            (CMD_DO_SET_MODE, AckResult::Denied),
            (CMD_DO_SET_MODE, AckResult::Denied),
            (CMD_DO_SET_MODE, AckResult::Denied),
            (CMD_DO_SET_MODE, AckResult::Accepted),
            (CMD_ARM_DISARM, AckResult::Accepted),
            (CMD_DO_SET_MODE, AckResult::Denied),
        ]
    );
    let st = s.v.stats();
    assert_eq!(
        (
            st.commands_other_system,
            st.commands_unsupported,
            st.commands_denied
        ),
        (1, 1, 6)
    );
    assert_eq!(s.v.mode(), Mode::Auto);
    // The acknowledgement precedes what the command caused.
    let i = s
        .log
        .iter()
        .rposition(|(_, m)| {
            matches!(
                m,
                VehicleMsg::CommandAck {
                    command: CMD_ARM_DISARM,
                    ..
                }
            )
        })
        .unwrap();
    assert!(matches!(
        s.log[i + 1].1,
        VehicleMsg::Heartbeat { armed: true, .. }
    ));
}

#[test]
fn arming_from_idle_flies_auto_and_reaches_the_target() {
    let mut s = Sim::new(VehicleConfig {
        first_seed: 1000,
        ..VehicleConfig::default()
    });
    s.send(CompanionMsg::arm(1, true));
    assert_eq!(s.v.mode(), Mode::Auto);
    let r = s.run_episode(Duration::from_secs(10));
    assert_eq!(r.end, EndReason::TimeLimit);
    assert_eq!(r.steps, 500);
    assert_eq!(r.auto_steps, 500);
    assert!(r.final_distance_m < 0.02, "{r:?}");
    // The same episode through the evaluation harness gives the same return.
    let p = TaskParams::default();
    let e = crate::control::run_episode(&mut crate::control::Auto::new(&p), &p, 1000);
    assert_eq!(r.ret, e.ret);
    assert!(r.ret > 7000.0);
}

#[test]
fn episode_end_disarms_goes_idle_and_announces_the_next_target() {
    let mut s = Sim::new(short(30, false));
    s.hover();
    s.start_offboard();
    let r = s.run_episode(Duration::from_secs(3));
    assert_eq!(
        (r.episode, r.seed, r.end, r.steps),
        (0, 1000, EndReason::TimeLimit, 30)
    );
    assert!(!s.v.armed() && !s.v.in_flight());
    assert_eq!(s.v.mode(), Mode::Idle);
    assert_eq!((s.v.episode(), s.v.seed()), (1, 1001));
    let texts = s.texts();
    let end = texts
        .iter()
        .find(|t| t.starts_with("episode 0 end: time_limit, return "))
        .expect("end text");
    assert!(end.len() <= 50);
    // After the end: heartbeat (disarmed, IDLE) and the next episode's target.
    let i = s.log.iter().position(|(_, m)| matches!(m, VehicleMsg::StatusText { text, .. } if text.starts_with("episode 0 end"))).unwrap();
    let after: Vec<&VehicleMsg> = s.log[i..].iter().map(|(_, m)| m).collect();
    assert!(after.iter().any(|m| matches!(
        m,
        VehicleMsg::Heartbeat {
            armed: false,
            mode: Some(Mode::Idle),
            ..
        }
    )));
    let next = crate::sim::env::python_draws(1001, &TaskParams::default().mdp);
    let (x, z) = frames::target_from_env([next.target_x, next.target_y]);
    assert!(after
        .iter()
        .any(|m| matches!(m, VehicleMsg::Target { x: tx, z: tz, .. } if *tx == x as f32 && *tz == z as f32)));
    // Waiting: frozen, no physics; arming again starts episode 1.
    let steps = s.v.stats().physics_steps;
    s.run_for(Duration::from_millis(500));
    assert_eq!(s.v.stats().physics_steps, steps);
    s.send(CompanionMsg::arm(1, true));
    assert!(s.events.contains(&VehicleEvent::EpisodeStarted {
        episode: 1,
        seed: 1001
    }));
}

#[test]
fn zero_thrust_crashes_and_is_reported() {
    let mut s = Sim::new(short(500, false));
    s.answer_with(|_| Some([0.0, 0.0]));
    s.start_offboard();
    let r = s.run_episode(Duration::from_secs(10));
    assert_eq!(r.end, EndReason::Crash);
    assert!(r.steps < 100 && r.ret < 1000.0);
    assert!(s
        .texts()
        .iter()
        .any(|t| t.starts_with("episode 0 end: crash")));
}

#[test]
fn disarm_in_flight_cuts_the_motors_and_the_fall_ends_the_episode() {
    let mut s = Sim::new(short(500, false));
    s.send(CompanionMsg::arm(1, true));
    s.run_for(Duration::from_millis(800));
    assert!(s.states.last().unwrap().servo != [1000, 1000]);
    s.send(CompanionMsg::arm(1, false));
    assert!(!s.v.armed() && s.v.in_flight());
    let from = s.log.len();
    let r = s.run_episode(Duration::from_secs(5));
    assert_eq!(r.end, EndReason::Crash);
    for m in s.log_from(from) {
        if let VehicleMsg::ServoOutput { servo_raw, .. } = m {
            assert_eq!(*servo_raw, [1000, 1000]);
        }
    }
}

#[test]
fn targets_inside_the_box_move_the_target_others_are_refused() {
    let mut s = Sim::new(VehicleConfig::default());
    s.send(CompanionMsg::SetTarget {
        target_system: 1,
        x: 2.5,
        z: -6.0,
    });
    assert_eq!(s.v.env().target(), [250.0, 600.0]);
    assert!(
        matches!(s.log.last().unwrap().1, VehicleMsg::Target { x, z, .. } if x == 2.5 && z == -6.0)
    );
    for (x, z) in [
        (9.0, -4.0),
        (4.0, 1.0),
        (0.0, -4.0),
        (4.0, -8.0),
        (f32::NAN, -4.0),
        (4.0, f32::NEG_INFINITY),
    ] {
        s.send(CompanionMsg::SetTarget {
            target_system: 0,
            x,
            z,
        });
    }
    assert_eq!(s.v.stats().targets_refused, 6);
    assert_eq!(s.v.env().target(), [250.0, 600.0]);
    let texts = s.texts();
    assert_eq!(
        texts
            .iter()
            .filter(|t| t.starts_with("target refused"))
            .count(),
        6
    );
    // AUTO flies to it.
    let mut p = TaskParams::default();
    p.mdp.max_steps = 300;
    let mut s = Sim::new(VehicleConfig {
        tasks: TaskSource::Fixed(p),
        target: TargetSource::Fixed { x: 4.0, z: -4.0 },
        first_seed: 1001,
        ..VehicleConfig::default()
    });
    s.send(CompanionMsg::arm(1, true));
    s.run_for(Duration::from_secs(2));
    s.send(CompanionMsg::SetTarget {
        target_system: 1,
        x: 2.0,
        z: -3.0,
    });
    let r = s.run_episode(Duration::from_secs(10));
    assert_eq!(r.end, EndReason::TimeLimit);
    assert!(r.final_distance_m < 0.02, "{r:?}");
    // The next episode starts from the configured target again.
    assert_eq!(s.v.env().target(), [400.0, 400.0]);
}

#[test]
fn lockstep_auto_runs_at_wall_clock_pace() {
    let mut s = Sim::new(short(500, true));
    s.send(CompanionMsg::arm(1, true));
    s.run_for(Duration::from_secs(1));
    assert!((59..=61).contains(&s.v.stats().physics_steps));
    assert_eq!(s.v.stats().lockstep_resends, 0);
}

#[test]
fn per_episode_parameters_come_from_the_task_source() {
    let f: ParamsFn = std::sync::Arc::new(|seed| {
        let mut p = TaskParams::default();
        p.mdp.max_steps = 10 + (seed % 3) as u32;
        p
    });
    let mut s = Sim::new(VehicleConfig {
        tasks: TaskSource::PerEpisode(f),
        first_seed: 4,
        ..VehicleConfig::default()
    });
    let mut lens = vec![];
    for _ in 0..3 {
        s.send(CompanionMsg::arm(1, true));
        lens.push(s.run_episode(Duration::from_secs(2)).steps);
    }
    assert_eq!(lens, vec![11, 12, 10]);
}

/// Runs a fixed script: boot, OFFBOARD with a state-dependent answer,
/// silence (failsafe), a target change, a second episode in AUTO.
fn scripted_run(
    t0: Instant,
    lockstep: bool,
) -> (Vec<(Duration, VehicleMsg)>, Vec<VehicleEvent>, VehicleStats) {
    // A calm first episode (it must survive OFFBOARD on a fixed thrust
    // pattern), then thrown ones that AUTO recovers from.
    let tasks: ParamsFn = std::sync::Arc::new(|seed| {
        if seed == 1000 {
            calm_params(120)
        } else {
            let mut p = TaskParams::default();
            p.mdp.max_steps = 120;
            p
        }
    });
    let cfg = VehicleConfig {
        lockstep,
        tasks: TaskSource::PerEpisode(tasks),
        first_seed: 1000,
        ..VehicleConfig::default()
    };
    let mut s = Sim::at(cfg, t0);
    // Slow enough that lockstep is still in its first episode at the silence.
    s.latency = 10 * MS;
    s.answer_with(|st| {
        let k = st.time_boot_ms as f32;
        Some([
            0.5 + 0.01 * (k * 0.01).sin(),
            0.5 + 0.01 * (k * 0.013).cos(),
        ])
    });
    s.start_offboard();
    s.run_for(Duration::from_millis(700));
    s.silent();
    s.inbox.clear();
    s.run_for(Duration::from_millis(700));
    s.send(CompanionMsg::SetTarget {
        target_system: 1,
        x: 3.0,
        z: -3.0,
    });
    s.run_episode(Duration::from_secs(5));
    s.send(CompanionMsg::arm(1, true));
    s.run_episode(Duration::from_secs(5));
    (s.log, s.events, *s.v.stats())
}

#[test]
fn same_inputs_give_the_same_outputs() {
    let t0 = Instant::now();
    for lockstep in [false, true] {
        let a = scripted_run(t0, lockstep);
        let b = scripted_run(t0, lockstep);
        assert_eq!(a.0.len(), b.0.len());
        assert_eq!(a, b);
        assert_eq!(a.2.episodes_finished, 2);
        assert_eq!(a.2.failsafes, 1);
    }
    // A different boot instant shifts nothing but the instants.
    let c = scripted_run(t0 + Duration::from_secs(3), false);
    assert_eq!(c, scripted_run(t0, false));
}

#[test]
fn entering_offboard_holds_the_current_thrust_until_the_first_control() {
    let mut s = Sim::new(short(500, false));
    s.send(CompanionMsg::arm(1, true));
    s.run_for(Duration::from_millis(1500));
    let held = s.states.last().unwrap().servo;
    assert_ne!(held, [1000, 1000]);
    s.send(CompanionMsg::set_mode(1, Mode::Offboard));
    let from = s.states.len();
    s.run_for(Duration::from_millis(200));
    assert!(s.states[from..].iter().all(|st| st.servo == held));
    assert_eq!(s.states.len() - from, 12);
    s.answer_with(|_| Some([0.52, 0.48]));
    let from = s.states.len();
    s.run_for(Duration::from_millis(100));
    // The first state after the switch still shows the held command.
    assert_eq!(s.states[from].servo, held);
    assert!(s.states[from + 1..]
        .iter()
        .all(|st| st.servo == [1520, 1480]));
    assert_eq!(s.v.mode(), Mode::Offboard);
}

#[test]
fn real_time_offboard_steps_without_a_fresh_control_are_missed_ticks() {
    let mut s = Sim::new(calm(400, false));
    // Answer every state except every 10th: each unanswered one leaves the
    // next physics step without a fresh control.
    let mut k = 0u32;
    s.answer_with(move |_| {
        k += 1;
        (!k.is_multiple_of(10)).then_some([0.5, 0.5])
    });
    s.start_offboard();
    s.run_for(Duration::from_secs(2));
    assert_eq!(s.v.mode(), Mode::Offboard);
    let st = *s.v.stats();
    let events = s
        .events
        .iter()
        .filter(|e| matches!(e, VehicleEvent::MissedControl { .. }))
        .count() as u64;
    assert_eq!(st.missed_controls, events);
    // About one in ten of the ~120 steps, give or take the first ones.
    assert!((9..=15).contains(&st.missed_controls), "{st:?}");

    // A companion answering every state misses only the first step: the
    // state queued at boot went out before the script started answering.
    // Lockstep never counts: its steps are clocked by controls.
    for lockstep in [false, true] {
        let mut s = Sim::new(calm(400, lockstep));
        s.hover();
        s.start_offboard();
        s.run_for(Duration::from_secs(2));
        assert!(s.v.stats().physics_steps > 100);
        let expected = if lockstep { 0 } else { 1 };
        assert_eq!(s.v.stats().missed_controls, expected, "lockstep {lockstep}");
    }
}
