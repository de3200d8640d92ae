//! Scoring whole episodes flown by a deterministic policy over the link,
//! from the companion's events (no I/O): what `metafly adapt` compares the
//! original and the adapted policy on.
//!
//! Returns are the env's reward recomputed from the observations
//! ([`step_reward`], −10 for a failure): for reporting only, no learner
//! sees them. A hand-back by the safety envelope counts as the flight's
//! failure (−10, flight over); a fallback to AUTO mid-flight too.

use super::pairs::{Pairer, Transition};
use super::{Event, HandBack};
use crate::learn::eval::EpisodeOutcome;
use crate::mav::proto::Mode;
use crate::sim::obs::{failure, step_reward, Failure, FAILURE_REWARD};

/// Scores whole episodes flown by a deterministic policy.
#[derive(Debug, Default)]
pub struct Scorer {
    pairer: Pairer,
    flight: Option<Flight>,
    /// Episodes flown to their end.
    pub outcomes: Vec<EpisodeOutcome>,
    /// Flight steps scored.
    pub steps: u64,
}

#[derive(Debug)]
struct Flight {
    ret: f64,
    length: u32,
    started: bool,
    over: Option<Failure>,
    last: Option<Transition>,
}

impl Scorer {
    /// Handles one event; an episode counts only if it started while the
    /// scorer was listening.
    pub fn on_event(&mut self, e: &Event) {
        match e {
            Event::EpisodeStarted(_) => {
                self.pairer.reset();
                self.flight = Some(Flight {
                    ret: 0.0,
                    length: 0,
                    started: false,
                    over: None,
                    last: None,
                });
            }
            Event::EpisodeEnded(_) => {
                self.pairer.reset();
                if let Some(f) = self.flight.take() {
                    self.finish(f);
                }
            }
            Event::HandedBack(HandBack::Envelope(trip)) => {
                use super::EnvelopeTrip as T;
                let why = match trip {
                    T::Tilt(_) => Failure::Tilt,
                    T::Floor(_) => Failure::Ground,
                    T::Wall(_) | T::Ceiling(_) => Failure::OutOfBox,
                };
                self.abort(why);
            }
            // A fallback to AUTO mid-flight: the policy lost control. No
            // `Failure` names it; `NonFinite` ("never flown on") is closest.
            Event::VehicleMode {
                armed: true, mode, ..
            } if *mode != Some(Mode::Offboard)
                && self.flight.as_ref().is_some_and(|f| f.started) =>
            {
                self.abort(Failure::NonFinite);
            }
            e => {
                if let Some(tr) = self.pairer.on_event(e) {
                    self.on_transition(tr);
                }
            }
        }
    }

    fn abort(&mut self, why: Failure) {
        if let Some(f) = &mut self.flight {
            if f.over.is_none() {
                f.over = Some(why);
                f.ret += FAILURE_REWARD;
                f.length += 1;
            }
        }
    }

    fn on_transition(&mut self, tr: Transition) {
        let Some(f) = &mut self.flight else {
            return;
        };
        if f.over.is_some() {
            return;
        }
        // The flight starts with the first step our setpoint drove; a later
        // step driven by an older answer (late on the link) still counts.
        if !f.started && !tr.followed_setpoint() {
            return;
        }
        f.started = true;
        f.ret += step_reward(&tr.to.obs);
        f.length += 1;
        self.steps += 1;
        f.last = Some(tr);
    }

    fn finish(&mut self, f: Flight) {
        // Started means at least one scored step.
        let Some(t) = &f.last else {
            return;
        };
        let dist = (t.to.state.x - f64::from(t.to.target[0]))
            .hypot(t.to.state.z - f64::from(t.to.target[1]));
        self.outcomes.push(EpisodeOutcome {
            seed: self.outcomes.len() as u64,
            ret: f.ret,
            length: f.length,
            failure: f.over.or(failure(&t.to.obs)),
            final_distance_m: dist,
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::companion::test_events::flight;
    use crate::learn::eval::ARRIVAL_RADIUS_M;

    #[test]
    fn scores_count_whole_episodes_and_envelope_trips_fail() {
        let mut s = Scorer::default();
        // Not started while listening: ignored.
        for e in flight(4, |_| [1500, 1500]) {
            s.on_event(&e);
        }
        s.on_event(&Event::EpisodeEnded(1));
        assert!(s.outcomes.is_empty());
        s.on_event(&Event::EpisodeStarted(2));
        for e in flight(5, |_| [1500, 1500]) {
            s.on_event(&e);
        }
        s.on_event(&Event::EpisodeEnded(2));
        assert_eq!(s.outcomes.len(), 1);
        let o = s.outcomes[0];
        assert_eq!(o.length, 4);
        assert!(o.failure.is_none());
        assert!(o.final_distance_m < ARRIVAL_RADIUS_M);
        // obs[4] = obs[5] = 0: on target, 20 per step.
        assert!((o.ret - 80.0).abs() < 1e-9, "{}", o.ret);
        s.on_event(&Event::EpisodeStarted(3));
        for e in flight(3, |_| [1500, 1500]) {
            s.on_event(&e);
        }
        s.on_event(&Event::HandedBack(HandBack::Envelope(
            crate::companion::EnvelopeTrip::Floor(0.2),
        )));
        for e in flight(3, |_| [1500, 1500]) {
            s.on_event(&e);
        }
        s.on_event(&Event::EpisodeEnded(3));
        let o = s.outcomes[1];
        assert_eq!(o.failure, Some(Failure::Ground));
        assert!((o.ret - (40.0 + FAILURE_REWARD)).abs() < 1e-9, "{}", o.ret);
    }
}
