//! Recording demonstrations from the companion's events (no I/O): the
//! pairs `metafly record` writes while the vehicle flies its own AUTO
//! controller. A pair is (state k, the command the servo outputs of state
//! k+1 show): the throw and fall steps with the motors off, anything
//! outside armed AUTO, and transitions across a lost state are left out.

use super::pairs::{Pairer, Transition};
use super::Event;
use crate::learn::demos::DemoPair;
use crate::mav::proto::Mode;
use crate::sim::obs::{failure, step_reward};

/// One recorded episode, for the summary.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct RecordedEpisode {
    /// Index in the file.
    pub episode: u32,
    /// Pairs recorded.
    pub pairs: u32,
    /// Env return over the recorded steps (reporting only).
    pub r#return: f64,
    /// The vehicle disarmed (failure or time limit) before recording stopped.
    pub ended: bool,
    /// The last state was a failure (crash or out of the box).
    pub failed: bool,
}

/// Turns the companion's events into demonstration pairs (pure: no I/O).
#[derive(Debug, Default)]
pub struct Recorder {
    pairer: Pairer,
    auto_armed: bool,
    in_flight: bool,
    current: RecordedEpisode,
    pending: Option<DemoPair>,
    /// Finished episodes.
    pub episodes: Vec<RecordedEpisode>,
    /// Transitions seen outside AUTO flight or across a lost state.
    pub skipped: u64,
}

impl Recorder {
    /// Handles one event; returns the pairs that are final now.
    pub fn on_event(&mut self, e: &Event) -> Vec<DemoPair> {
        let mut out = Vec::new();
        match e {
            Event::VehicleMode { armed, mode, .. } => {
                let auto = *armed && *mode == Some(Mode::Auto);
                if auto != self.auto_armed {
                    self.pairer.reset();
                }
                self.auto_armed = auto;
            }
            Event::EpisodeStarted(_) => self.new_episode(&mut out, false),
            Event::EpisodeEnded(_) => self.new_episode(&mut out, true),
            e => {
                if let Some(tr) = self.pairer.on_event(e) {
                    self.on_transition(&tr, &mut out)
                }
            }
        }
        out
    }

    fn on_transition(&mut self, tr: &Transition, out: &mut Vec<DemoPair>) {
        if !self.auto_armed {
            self.skipped += 1;
            return;
        }
        if !self.in_flight {
            if tr.motors_off() {
                // The throw and fall steps: not the controller's doing.
                self.skipped += 1;
                return;
            }
            self.in_flight = true;
        }
        let pair = DemoPair {
            episode: self.current.episode,
            t: self.current.pairs,
            obs: tr.from.obs,
            a: tr.applied_action(),
            done: false,
        };
        self.current.pairs += 1;
        self.current.r#return += step_reward(&tr.to.obs);
        self.current.failed = failure(&tr.to.obs).is_some();
        out.extend(self.pending.replace(pair));
    }

    /// Pairs recorded so far, the pending one included.
    pub fn pairs(&self) -> usize {
        self.episodes
            .iter()
            .map(|e| e.pairs as usize)
            .sum::<usize>()
            + self.current.pairs as usize
    }

    fn new_episode(&mut self, out: &mut Vec<DemoPair>, ended: bool) {
        if let Some(mut p) = self.pending.take() {
            p.done = ended;
            out.push(p);
        }
        if self.current.pairs > 0 {
            let next = self.current.episode + 1;
            let mut done = std::mem::take(&mut self.current);
            done.ended = ended;
            self.episodes.push(done);
            self.current.episode = next;
        }
        self.current.failed = false;
        self.current.r#return = 0.0;
        self.in_flight = false;
        self.pairer.reset();
    }

    /// Ends the recording: the last pair (of an episode cut short, so
    /// `done: false`) and the summary of that episode.
    pub fn finish(&mut self) -> Vec<DemoPair> {
        let out: Vec<DemoPair> = self.pending.take().into_iter().collect();
        if self.current.pairs > 0 {
            self.episodes.push(std::mem::take(&mut self.current));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::companion::test_events::{servo, step_obs};

    /// An unanswered state stamped `t` ms with `obs[4] = x`.
    fn step(t: u32, x: f64) -> Event {
        let mut obs = [0.0; 8];
        obs[4] = x;
        step_obs(t, obs, None)
    }

    fn feed(r: &mut Recorder, evs: Vec<Event>) -> Vec<DemoPair> {
        evs.iter().flat_map(|e| r.on_event(e)).collect()
    }

    fn auto(armed: bool) -> Event {
        Event::VehicleMode {
            armed,
            mode: Some(if armed { Mode::Auto } else { Mode::Idle }),
            custom_mode: if armed { 2 } else { 0 },
        }
    }

    #[test]
    fn pairs_skip_the_fall_and_end_with_done() {
        let mut r = Recorder::default();
        let mut evs = vec![auto(true), Event::EpisodeStarted(1)];
        // Throw and two fall steps with the motors off, then AUTO flies.
        let servos = [
            [1000, 1000],
            [1000, 1000],
            [1000, 1000],
            [1600, 1400],
            [1550, 1450],
        ];
        for (k, s) in servos.iter().enumerate() {
            let t = 17 * k as u32;
            evs.push(step(t, k as f64 / 10.0));
            evs.push(servo(t, *s));
        }
        evs.push(auto(false));
        evs.push(Event::EpisodeEnded(1));
        let pairs = feed(&mut r, evs);
        assert_eq!(pairs.len(), 2, "{pairs:?}");
        // The servo of state 3 holds the command given at state 2.
        assert_eq!(pairs[0].obs[4], 0.2);
        assert!((pairs[0].a[0] - 0.2).abs() < 1e-6 && (pairs[0].a[1] + 0.2).abs() < 1e-6);
        assert_eq!(pairs[1].obs[4], 0.3);
        assert_eq!((pairs[0].t, pairs[1].t), (0, 1));
        assert!(!pairs[0].done && pairs[1].done);
        assert_eq!(r.episodes.len(), 1);
        assert!(r.episodes[0].ended);
        assert_eq!(r.finish(), vec![]);
    }

    #[test]
    fn nothing_is_recorded_outside_auto_and_a_cut_episode_ends_not_done() {
        let mut r = Recorder::default();
        let mut evs = vec![Event::VehicleMode {
            armed: true,
            mode: Some(Mode::Offboard),
            custom_mode: 1,
        }];
        for k in 0..4u32 {
            evs.push(step(17 * k, 0.0));
            evs.push(servo(17 * k, [1500, 1500]));
        }
        assert!(feed(&mut r, evs).is_empty());
        assert_eq!(r.skipped, 3);
        let mut evs = vec![auto(true)];
        for k in 4..8u32 {
            evs.push(step(17 * k, 0.0));
            evs.push(servo(17 * k, [1500, 1500]));
        }
        let mut pairs = feed(&mut r, evs);
        pairs.extend(r.finish());
        assert_eq!(pairs.len(), 3);
        assert!(pairs.iter().all(|p| !p.done && p.a == [0.0, 0.0]));
        assert_eq!(r.pairs(), 3);
        assert!(!r.episodes[0].ended);
    }

    #[test]
    fn episodes_are_numbered_in_the_file() {
        let mut r = Recorder::default();
        let mut all = Vec::new();
        for ep in 0..2u32 {
            let mut evs = vec![auto(true), Event::EpisodeStarted(ep + 1)];
            for k in 0..3u32 {
                let t = 1000 * ep + 17 * k;
                evs.push(step(t, 0.0));
                evs.push(servo(t, [1500, 1500]));
            }
            evs.push(auto(false));
            evs.push(Event::EpisodeEnded(ep + 1));
            all.extend(feed(&mut r, evs));
        }
        let eps: Vec<u32> = all.iter().map(|p| p.episode).collect();
        assert_eq!(eps, vec![0, 0, 1, 1]);
        assert_eq!(r.episodes.len(), 2);
        assert!(r.episodes.iter().all(|e| e.r#return > 0.0));
    }
}
