//! An in-memory companion ↔ vehicle pair (after quinn's test `Pair`): both
//! sans-IO state machines joined through real MAVLink bytes — each side's
//! [`Encoder`] output is delivered, one frame per datagram, to the other
//! side's [`Decoder`] after a fixed latency — on virtual time, with no
//! sockets. A filter on the vehicle → companion direction simulates link
//! loss.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use crate::companion::{Companion, CompanionConfig, Event};
use crate::control::ObsPilot;
use crate::mav::codec::{Decoder, Encoder};
use crate::mav::proto::{CompanionMsg, Mode, VehicleMsg};
use crate::sim::params::TaskParams;
use crate::vehicle::{EndReason, EpisodeReport, TaskSource, Vehicle, VehicleConfig, VehicleEvent};

const MS: Duration = Duration::from_millis(1);

/// A frame in flight.
struct InFlight {
    at: Instant,
    bytes: Vec<u8>,
}

/// What the companion sent, with its virtual time.
struct Sent {
    at: Instant,
    msg: CompanionMsg,
}

struct Pair {
    t0: Instant,
    now: Instant,
    latency: Duration,
    vehicle: Vehicle,
    companion: Companion,
    v_enc: Encoder,
    c_enc: Encoder,
    v_dec: Decoder<CompanionMsg>,
    c_dec: Decoder<VehicleMsg>,
    to_companion: VecDeque<InFlight>,
    to_vehicle: VecDeque<InFlight>,
    /// Vehicle → companion frames are delivered only while this says so.
    link_up: Box<dyn FnMut(Duration) -> bool>,
    sent: Vec<Sent>,
    c_events: Vec<(Instant, Event)>,
    v_events: Vec<(Instant, VehicleEvent)>,
    /// (time, mode) of every vehicle mode change seen.
    modes: Vec<(Instant, Mode)>,
}

impl Pair {
    fn new(vcfg: VehicleConfig, ccfg: CompanionConfig, params: &TaskParams) -> Pair {
        let t0 = Instant::now();
        let mut companion = Companion::new(ccfg, Box::new(ObsPilot::new(params))).unwrap();
        companion.handle_timeout(t0);
        let vehicle = Vehicle::new(vcfg, t0);
        let mut p = Pair {
            t0,
            now: t0,
            latency: MS,
            vehicle,
            companion,
            v_enc: Encoder::new(1, 1),
            c_enc: Encoder::new(1, crate::mav::proto::COMPANION_COMPID),
            v_dec: Decoder::new(),
            c_dec: Decoder::new(),
            to_companion: VecDeque::new(),
            to_vehicle: VecDeque::new(),
            link_up: Box::new(|_| true),
            sent: Vec::new(),
            c_events: Vec::new(),
            v_events: Vec::new(),
            modes: Vec::new(),
        };
        p.drain();
        p
    }

    fn elapsed(&self) -> Duration {
        self.now - self.t0
    }

    /// Moves everything both sides queued onto the wire.
    fn drain(&mut self) {
        let at = self.now + self.latency;
        let elapsed = self.elapsed();
        while let Some(m) = self.vehicle.poll_transmit() {
            if let VehicleMsg::Heartbeat {
                mode: Some(mode), ..
            } = m
            {
                if self.modes.last().is_none_or(|&(_, last)| last != mode) {
                    self.modes.push((self.now, mode));
                }
            }
            let mut bytes = Vec::new();
            self.v_enc.encode(&m, &mut bytes).unwrap();
            if (self.link_up)(elapsed) {
                self.to_companion.push_back(InFlight { at, bytes });
            }
        }
        while let Some(m) = self.companion.poll_transmit() {
            let mut bytes = Vec::new();
            self.c_enc.encode(&m, &mut bytes).unwrap();
            self.to_vehicle.push_back(InFlight { at, bytes });
            self.sent.push(Sent {
                at: self.now,
                msg: m,
            });
        }
        while let Some(e) = self.vehicle.poll_event() {
            self.v_events.push((self.now, e));
        }
        while let Some(e) = self.companion.poll_event() {
            self.c_events.push((self.now, e));
        }
    }

    /// Runs the discrete-event loop until `end` (virtual) or the companion is done.
    fn run_until(&mut self, end: Duration) {
        let end = self.t0 + end;
        while self.companion.done().is_none() {
            let next = [
                self.vehicle.poll_timeout(),
                self.companion.poll_timeout(),
                self.to_companion.front().map(|f| f.at),
                self.to_vehicle.front().map(|f| f.at),
            ]
            .into_iter()
            .flatten()
            .min()
            .expect("the vehicle always has a timer");
            if next > end {
                self.now = end;
                return;
            }
            self.now = self.now.max(next);
            let now = self.now;
            while self.to_vehicle.front().is_some_and(|f| f.at <= now) {
                let f = self.to_vehicle.pop_front().unwrap();
                self.v_dec.push_datagram(&f.bytes);
                while let Some(r) = self.v_dec.next() {
                    self.vehicle.handle_message(now, r.unwrap());
                }
            }
            while self.to_companion.front().is_some_and(|f| f.at <= now) {
                let f = self.to_companion.pop_front().unwrap();
                self.c_dec.push_datagram(&f.bytes);
                while let Some(r) = self.c_dec.next() {
                    self.companion.handle_message(now, r.unwrap());
                }
            }
            if self.vehicle.poll_timeout().is_some_and(|t| t <= now) {
                self.vehicle.handle_timeout(now);
            }
            if self.companion.poll_timeout().is_some_and(|t| t <= now) {
                self.companion.handle_timeout(now);
            }
            self.drain();
        }
    }

    fn reports(&self) -> Vec<EpisodeReport> {
        self.v_events
            .iter()
            .filter_map(|(_, e)| match e {
                VehicleEvent::EpisodeEnded(r) => Some(r.clone()),
                _ => None,
            })
            .collect()
    }

    fn setpoint_times(&self) -> Vec<Instant> {
        self.sent
            .iter()
            .filter(|s| matches!(s.msg, CompanionMsg::ActuatorControls { .. }))
            .map(|s| s.at)
            .collect()
    }
}

fn no_throw() -> TaskParams {
    let mut p = TaskParams::default();
    p.mdp.initial_throw = false;
    p
}

fn configs(lockstep: bool, episodes: u32) -> (VehicleConfig, CompanionConfig, TaskParams) {
    let params = no_throw();
    let v = VehicleConfig {
        lockstep,
        first_seed: 1000,
        tasks: TaskSource::Fixed(params),
        ..VehicleConfig::default()
    };
    let c = CompanionConfig {
        lockstep,
        episodes,
        ..CompanionConfig::default()
    };
    (v, c, params)
}

fn assert_flew_to_target(p: &Pair, episodes: usize) {
    let reports = p.reports();
    assert_eq!(reports.len(), episodes, "{reports:?}");
    for r in &reports {
        assert_eq!(r.end, EndReason::TimeLimit, "{r:?}");
        assert!(r.final_distance_m <= 0.5, "{r:?}");
        // Flown by the companion, not the vehicle's own AUTO.
        assert_eq!(r.auto_steps, 0, "{r:?}");
        assert_eq!(r.offboard_steps, r.steps, "{r:?}");
    }
    assert!(p.companion.done().is_some());
    assert_eq!(p.vehicle.stats().controls_refused, 0);
}

#[test]
fn lockstep_pair_flies_episodes_through_mavlink_bytes() {
    let (v, c, params) = configs(true, 2);
    let mut p = Pair::new(v, c, &params);
    p.run_until(Duration::from_secs(120));
    assert_flew_to_target(&p, 2);
    // Lockstep: every physics step was clocked by a matching control.
    assert_eq!(p.vehicle.stats().controls_stale, 0);
    assert_eq!(p.c_dec.stats().errors(), 0);
    assert_eq!(p.v_dec.stats().errors(), 0);
}

#[test]
fn real_time_pair_flies_to_the_target() {
    let (v, c, params) = configs(false, 1);
    let mut p = Pair::new(v, c, &params);
    p.run_until(Duration::from_secs(60));
    assert_flew_to_target(&p, 1);
    // 60 Hz wall clock: an 8.3 s episode takes about that long in virtual time.
    let ended = p
        .v_events
        .iter()
        .find(|(_, e)| matches!(e, VehicleEvent::EpisodeEnded(_)))
        .unwrap()
        .0;
    let started = p
        .v_events
        .iter()
        .find(|(_, e)| matches!(e, VehicleEvent::EpisodeStarted { .. }))
        .unwrap()
        .0;
    let flight = (ended - started).as_secs_f64();
    assert!((8.0..9.0).contains(&flight), "{flight} s");
}

#[test]
fn link_loss_stops_streaming_vehicle_falls_back_and_the_pair_recovers() {
    let (v, c, params) = configs(false, 1);
    let mut p = Pair::new(v, c, &params);
    let (cut, back) = (Duration::from_secs(3), Duration::from_secs(4));
    p.link_up = Box::new(move |t| t < cut || t >= back);
    p.run_until(Duration::from_secs(60));

    let cut_at = p.t0 + cut;
    // The last state before the cut was sent just before it; every setpoint
    // after the cut answers it or earlier ones, and none comes later than
    // the staleness threshold (100 ms) plus one state period after the cut.
    let during: Vec<Instant> = p
        .setpoint_times()
        .into_iter()
        .filter(|&t| t >= cut_at && t < p.t0 + back)
        .collect();
    assert!(
        during.iter().all(|&t| t <= cut_at + 2 * MS + MS),
        "setpoints during the loss: {:?}",
        during.iter().map(|&t| t - cut_at).collect::<Vec<_>>()
    );
    // The companion noticed within the threshold.
    let lost = p
        .c_events
        .iter()
        .find(|(_, e)| matches!(e, Event::LinkLost))
        .expect("LinkLost")
        .0;
    assert!(lost - cut_at <= Duration::from_millis(100) + 20 * MS + 2 * MS);
    // The vehicle fell back to AUTO 0.5 s after the last control...
    let fallback = p
        .v_events
        .iter()
        .find(|(_, e)| matches!(e, VehicleEvent::OffboardFailsafe { .. }))
        .expect("failsafe")
        .0;
    let fb = fallback - cut_at;
    assert!(
        fb >= Duration::from_millis(450) && fb <= Duration::from_millis(560),
        "{fb:?}"
    );
    // ... and went back to OFFBOARD when the companion asked again.
    let modes: Vec<(Duration, Mode)> = p.modes.iter().map(|&(t, m)| (t - p.t0, m)).collect();
    let auto_then_offboard = modes.windows(2).any(|w| {
        w[0].1 == Mode::Auto && w[1].1 == Mode::Offboard && w[1].0 >= back && w[0].0 >= cut
    });
    assert!(auto_then_offboard, "{modes:?}");
    assert!(p
        .c_events
        .iter()
        .any(|(t, e)| matches!(e, Event::LinkRestored) && *t >= p.t0 + back));
    // The episode still ends normally at the target.
    let r = &p.reports()[0];
    assert_eq!(r.end, EndReason::TimeLimit, "{r:?}");
    assert!(r.final_distance_m <= 0.5, "{r:?}");
    assert!(r.auto_steps > 0 && r.offboard_steps > 0, "{r:?}");
}
