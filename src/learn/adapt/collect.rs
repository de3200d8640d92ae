//! Flight segmentation: turning what was flown into the [`Segment`]s an
//! [`Adapter`](super::Adapter) learns from, in one place for both sources.
//!
//! * [`Collector`]: over MAVLink, from the companion's events. A transition
//!   (state k, action, state k+1) counts only when the SERVO_OUTPUT_RAW of
//!   state k+1 shows the thrust sent for state k, so throw and fall steps,
//!   AUTO after a hand-back or a fallback, and answers lost on the link are
//!   left out. A segment is a run of such consecutive transitions; it ends
//!   `Terminal` when its last state is a failure (the vehicle ends the
//!   episode there), `Truncated` on anything else (time limit, the safety
//!   envelope's hand-back, the budget, a stale link).
//! * [`collect_offline`]: in the in-process SITL core, from the env's steps.

use std::collections::VecDeque;

use super::{Sampler, Segment, SegmentEnd};
use crate::companion::pairs::{Pairer, Transition};
use crate::companion::{Event, Step};
use crate::policy::{History, HistorySpec, Policy};
use crate::sim::env::Env;
use crate::sim::obs::failure;
use crate::sim::scenario::Scenario;

/// Builds the rollout's segments from the companion's events (no I/O).
///
/// For a policy with a history it also rebuilds, exactly, the network
/// input the sampler used at every state it acted on: a mirror [`History`]
/// takes every answered [`Step`] in event order
/// (the observation and the action the sampler returned), and is reset
/// wherever the Step says the companion reset the policy's history
/// (`history_reset`). The mirror sees every answered state, also those
/// whose transition is left out of the rollout, since they are in the
/// policy's past all the same. A truncated segment's bootstrap input is the
/// mirror's view of its last state had the history gone on.
#[derive(Debug, Default)]
pub struct Collector {
    pairer: Pairer,
    open: Option<(Segment, Transition, Vec<f64>)>,
    /// The sampler's history as the companion drove it.
    mirror: Option<History>,
    /// The last states seen: time stamp, the input the policy used (if it
    /// acted), the input had its history gone on.
    recent: VecDeque<(u32, Option<Vec<f64>>, Vec<f64>)>,
    /// Finished segments.
    pub segments: Vec<Segment>,
    /// Transitions collected (flight steps under the policy's control).
    pub steps: usize,
    /// Stop accepting transitions at this many.
    pub budget: usize,
    /// Transitions not driven by our setpoints (throw, fall, AUTO, lost answers).
    pub skipped: u64,
}

impl Collector {
    /// A collector of at most `budget` transitions for a memoryless policy.
    pub fn new(budget: usize) -> Self {
        Collector {
            budget,
            ..Collector::default()
        }
    }

    /// A collector for a sampler over the history layout `spec`, created
    /// when that sampler starts flying (both histories start empty).
    pub fn with_history(budget: usize, spec: HistorySpec) -> Self {
        Collector {
            mirror: (!spec.is_none()).then(|| History::new(spec)),
            ..Collector::new(budget)
        }
    }

    /// True once the budget is spent.
    pub fn full(&self) -> bool {
        self.steps >= self.budget
    }

    /// Handles one event.
    pub fn on_event(&mut self, e: &Event) {
        match e {
            Event::VehicleMode { .. }
            | Event::EpisodeStarted(_)
            | Event::EpisodeEnded(_)
            | Event::LinkLost => {
                self.close();
                self.pairer.reset();
            }
            e => {
                if let Event::Step(s) = e {
                    self.mirror_step(s);
                }
                if let Some(tr) = self.pairer.on_event(e) {
                    self.on_transition(tr);
                }
            }
        }
    }

    /// Advances the mirror history by one state, as the sampler did.
    fn mirror_step(&mut self, s: &Step) {
        let Some(h) = &mut self.mirror else {
            return;
        };
        let d = h.spec().input_dim();
        let mut gone_on = vec![0.0; d];
        h.features(&s.obs, &mut gone_on);
        let used = s.action.map(|a| {
            if s.history_reset {
                h.reset();
            }
            let mut x = vec![0.0; d];
            h.features(&s.obs, &mut x);
            h.push(&s.obs, a.map(|v| v.clamp(-1.0, 1.0)));
            x
        });
        if self.recent.len() == 3 {
            self.recent.pop_front();
        }
        self.recent.push_back((s.time_boot_ms, used, gone_on));
    }

    /// The mirror's inputs of the state stamped `t`: (used, gone on).
    fn inputs_of(&self, t: u32) -> Option<(&Option<Vec<f64>>, &Vec<f64>)> {
        self.recent
            .iter()
            .rev()
            .find(|r| r.0 == t)
            .map(|r| (&r.1, &r.2))
    }

    fn on_transition(&mut self, tr: Transition) {
        let Some(action) = tr.from.action.filter(|_| tr.followed_setpoint()) else {
            self.skipped += 1;
            self.close();
            return;
        };
        if self.full() {
            return;
        }
        // With a history: the input the sampler used at `from` and the one
        // it would use at `to`; without both the pair cannot be trained on.
        let inputs = match &self.mirror {
            None => Some((Vec::new(), Vec::new())),
            Some(_) => match (
                self.inputs_of(tr.from.time_boot_ms),
                self.inputs_of(tr.to.time_boot_ms),
            ) {
                (Some((Some(used), _)), Some((_, gone_on))) => {
                    Some((used.clone(), gone_on.clone()))
                }
                _ => None,
            },
        };
        let Some((input, next_input)) = inputs else {
            self.skipped += 1;
            self.close();
            return;
        };
        let continues = self
            .open
            .as_ref()
            .is_some_and(|(_, last, _)| last.to.time_boot_ms == tr.from.time_boot_ms);
        if !continues {
            self.close();
        }
        let (seg, last, last_input) = self
            .open
            .get_or_insert_with(|| (Segment::new(SegmentEnd::Terminal), tr.clone(), Vec::new()));
        seg.obs.push(tr.from.obs);
        seg.actions.push(action);
        seg.inputs.extend_from_slice(&input);
        *last = tr;
        *last_input = next_input;
        self.steps += 1;
    }

    /// Ends the open segment: terminal on a failure state, else truncated.
    pub fn close(&mut self) {
        if let Some((mut seg, last, last_input)) = self.open.take() {
            seg.end = if failure(&last.to.obs).is_some() {
                SegmentEnd::Terminal
            } else {
                SegmentEnd::Truncated {
                    last_obs: last.to.obs,
                    last_input,
                }
            };
            self.segments.push(seg);
        }
    }

    /// Closes and hands over the segments.
    pub fn take(&mut self) -> Vec<Segment> {
        self.close();
        self.pairer.reset();
        std::mem::take(&mut self.segments)
    }
}

/// Flies `sampler` on episodes of `scenario` (seeds `seed, seed + 1, …`)
/// for exactly `steps` env steps (0 → no segment) and returns the pieces:
/// failures end [`SegmentEnd::Terminal`], time limits and the budget's cut
/// [`SegmentEnd::Truncated`]. The sampler's history follows evaluation's
/// rules (reset at each episode, broken after its first step, which spans
/// the throw); a history sampler's inputs are recorded as it computed them.
pub fn collect_offline(
    scenario: &Scenario,
    sampler: &mut Sampler,
    steps: usize,
    seed: u64,
) -> Vec<Segment> {
    let mut env = Env::new(scenario.params);
    let mut out = Vec::new();
    let mut left = steps;
    let mut episode = 0u64;
    let with_inputs = !sampler.history_spec().is_none();
    while left > 0 {
        let mut obs = scenario.reset(&mut env, seed.wrapping_add(episode));
        episode += 1;
        // The same history rules as evaluation (`learn::eval::run_episode`).
        sampler.reset();
        let mut seg = Segment::new(SegmentEnd::Terminal);
        loop {
            let a = sampler.act(&obs);
            if with_inputs {
                seg.inputs.extend_from_slice(sampler.last_input());
            }
            let r = env.step(a);
            if env.steps() == 1 {
                sampler.history_break();
            }
            seg.obs.push(obs);
            seg.actions.push(a);
            left -= 1;
            obs = r.obs;
            if r.done || left == 0 {
                seg.end = if r.failure.is_some() {
                    SegmentEnd::Terminal
                } else {
                    SegmentEnd::Truncated {
                        last_obs: obs,
                        last_input: if with_inputs {
                            sampler.input_at(&obs)
                        } else {
                            Vec::new()
                        },
                    }
                };
                break;
            }
        }
        out.push(seg);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::companion::test_events::{flight, servo};
    use crate::frames::NedState;
    use crate::learn::adapt::{AdaptConfig, Adapter};
    use crate::mav::proto::Mode;
    use crate::policy::PolicyFile;
    use crate::sim::Obs;

    #[test]
    fn segments_hold_only_steps_driven_by_our_setpoints() {
        let mut c = Collector::new(100);
        // Two fall steps (motors off), then ours.
        for e in flight(6, |k| if k <= 2 { [1000, 1000] } else { [1500, 1500] }) {
            c.on_event(&e);
        }
        c.on_event(&Event::EpisodeEnded(1));
        let segs = c.take();
        assert_eq!(segs.len(), 1);
        // Transitions 2→3, 3→4, 4→5.
        assert_eq!(
            segs[0].obs.iter().map(|o| o[0]).collect::<Vec<_>>(),
            vec![2.0, 3.0, 4.0]
        );
        assert_eq!(segs[0].actions, vec![[0.0, 0.0]; 3]);
        let mut last = [0.0; 8];
        last[0] = 5.0;
        assert_eq!(
            segs[0].end,
            SegmentEnd::Truncated {
                last_obs: last,
                last_input: vec![]
            }
        );
        assert_eq!(c.skipped, 2);
    }

    #[test]
    fn a_foreign_step_splits_and_a_failure_ends_terminal() {
        let mut c = Collector::new(100);
        // Step 3→4 was flown by someone else (AUTO after a hand-back).
        for e in flight(8, |k| if k == 4 { [1400, 1400] } else { [1500, 1500] }) {
            c.on_event(&e);
        }
        // A failure state ends the episode.
        let mut fail = [0.0; 8];
        fail[7] = -1.0;
        c.on_event(&Event::Step(Box::new(Step {
            time_boot_ms: 17 * 8,
            state: NedState::default(),
            target: [4.0, -4.0],
            obs: fail,
            action: Some([0.0, 0.0]),
            thrust_setpoint: Some([0.5, 0.5]),
            history_reset: false,
        })));
        c.on_event(&servo(17 * 8, [1500, 1500]));
        c.on_event(&Event::VehicleMode {
            armed: false,
            mode: Some(Mode::Idle),
            custom_mode: 0,
        });
        let segs = c.take();
        assert_eq!(segs.len(), 2, "{segs:?}");
        assert_eq!(segs[0].obs.len(), 3);
        assert!(matches!(segs[0].end, SegmentEnd::Truncated { .. }));
        assert_eq!(segs[1].obs.len(), 4);
        assert_eq!(segs[1].end, SegmentEnd::Terminal);
        assert_eq!(c.steps, 7);
    }

    /// Every state a sampler acted on and the input it computed there.
    type InputLog = std::sync::Arc<std::sync::Mutex<Vec<(Obs, Vec<f64>)>>>;

    /// The adapter's sampler, logging the input it computed at every state.
    struct Logged {
        sampler: crate::learn::adapt::Sampler,
        log: InputLog,
    }
    impl crate::policy::Policy for Logged {
        fn act(&mut self, obs: &Obs) -> crate::sim::Action {
            let a = self.sampler.act(obs);
            let input = self.sampler.last_input().to_vec();
            self.log.lock().unwrap().push((*obs, input));
            a
        }
        fn reset(&mut self) {
            self.sampler.reset();
        }
    }

    /// A random policy over a 3-step history whose means stay near hover.
    fn history_policy() -> PolicyFile {
        use crate::nn::{Activation, ActorCritic};
        use rand::SeedableRng;
        let spec = HistorySpec::new(3);
        let model = ActorCritic::mlp_64x64(spec.input_dim(), 2, Activation::Tanh);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
        let mut params = model.init::<f32, _>(-0.5, &mut rng);
        let parts = model.split_mut(&mut params);
        let out = model.actor.layer_mut(parts.actor, 2);
        out.w.iter_mut().for_each(|w| *w *= 0.05);
        let norm = crate::policy::Normaliser::identity_dim(spec.input_dim());
        PolicyFile::with_history(model, params, norm, spec, Default::default()).unwrap()
    }

    #[test]
    fn over_the_link_segments_carry_exactly_the_inputs_the_sampler_used() {
        use crate::companion::{Companion, CompanionConfig, Pilot};
        use crate::mav::proto::{Envelope, COMPANION_COMPID};
        use crate::vehicle::{Vehicle, VehicleConfig};
        use std::time::Duration;
        let policy = history_policy();
        let demos = crate::experiments::adapt::auto_demos(
            &crate::sim::scenario::Scenario::shipped("default").unwrap(),
            1 << 42,
            1,
        );
        let cfg = AdaptConfig {
            bc_steps: 5,
            disc_pretrain_steps: 5,
            ..AdaptConfig::default()
        };
        let mut ad = Adapter::new(&policy, &demos, cfg, 1).unwrap();
        let log = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let pilot = Logged {
            sampler: ad.sampler(2),
            log: log.clone(),
        };
        // The SITL vehicle and the companion, sans-IO on virtual time, the
        // messages handed over directly. Ten steps into a segment the link
        // drops the vehicle's messages for one state (a 33 ms gap: the
        // companion keeps the history, the pairer drops the transition),
        // ten steps into the next one for three (67 ms: the history is
        // reset).
        let t0 = std::time::Instant::now();
        let mut now = t0;
        let mut v = Vehicle::new(
            VehicleConfig {
                first_seed: 31,
                ..VehicleConfig::default()
            },
            t0,
        );
        let ccfg = CompanionConfig {
            step_events: true,
            pilot: Pilot::Policy,
            episodes: u32::MAX,
            ..CompanionConfig::default()
        };
        let mut c = Companion::new(ccfg, Box::new(pilot)).unwrap();
        c.handle_timeout(t0);
        let mut collector = Collector::with_history(600, policy.history());
        let mut acted = Vec::new();
        let mut drop_until: Option<std::time::Instant> = None;
        let mut drops = 0;
        while !collector.full() && now < t0 + Duration::from_secs(30) {
            loop {
                let mut moved = false;
                while let Some(m) = v.poll_transmit() {
                    moved = true;
                    if drop_until.is_none_or(|u| now > u) {
                        let msg = Envelope {
                            sysid: 1,
                            compid: 1,
                            msg: m,
                        };
                        c.handle_message(now, msg);
                    }
                }
                while let Some(m) = c.poll_transmit() {
                    moved = true;
                    let msg = Envelope {
                        sysid: 1,
                        compid: COMPANION_COMPID,
                        msg: m,
                    };
                    v.handle_message(now, msg);
                }
                while let Some(e) = c.poll_event() {
                    moved = true;
                    if let Event::Step(s) = &e {
                        if s.action.is_some() {
                            acted.push((**s).clone());
                        }
                    }
                    collector.on_event(&e);
                }
                if !moved {
                    break;
                }
            }
            let open = collector.open.as_ref().map_or(0, |o| o.0.obs.len());
            // (A segment cut by a lost state stays open until the next
            // transition: wait well past the last loss.)
            let quiet = drop_until.is_none_or(|u| now > u + Duration::from_millis(200));
            if drops < 2 && open == 10 && quiet {
                let lost = if drops == 0 { 20 } else { 55 };
                drop_until = Some(now + Duration::from_millis(lost));
                drops += 1;
            }
            let next = [v.poll_timeout(), c.poll_timeout()]
                .into_iter()
                .flatten()
                .min()
                .expect("the vehicle always has a timer");
            now = now.max(next);
            if v.poll_timeout().is_some_and(|t| t <= now) {
                v.handle_timeout(now);
            }
            if c.poll_timeout().is_some_and(|t| t <= now) {
                c.handle_timeout(now);
            }
        }
        assert!(collector.full(), "the budget was flown");
        assert_eq!(drops, 2, "both losses happened mid-segment");
        let segs = collector.take();
        // Every answered state, its Step and the sampler's own input.
        let log = log.lock().unwrap();
        assert_eq!(log.len(), acted.len());
        let d = policy.history().input_dim();
        let mut from = 0;
        let mut resumed_with_a_past = 0;
        for seg in &segs {
            assert_eq!(seg.inputs.len(), seg.obs.len() * d);
            // Segments are in flight order: find each one's run of states.
            let k = (from..acted.len())
                .find(|&k| acted[k..].iter().zip(&seg.obs).all(|(s, o)| s.obs == *o))
                .expect("each segment is a run of answered states");
            for (i, row) in seg.inputs.chunks_exact(d).enumerate() {
                assert_eq!(log[k + i].0, seg.obs[i]);
                assert_eq!(row, &log[k + i].1[..], "state {} of a segment", i);
            }
            if !acted[k].history_reset
                && seg.inputs[8..18] != [0., 0., 0., 0., 0., 0., 0., 0., -1., -1.]
            {
                resumed_with_a_past += 1;
            }
            from = k + seg.obs.len();
        }
        assert!(segs.len() >= 3, "{} segments", segs.len());
        assert!(
            resumed_with_a_past >= 1,
            "the one-state gap starts a segment inside a continuing history"
        );
        assert!(acted.iter().filter(|s| s.history_reset).count() >= 3);
        // The learner accepts them: its checks find every row consistent.
        let r = ad.inner_step(&segs).unwrap();
        assert_eq!(r.samples, 600);
    }

    #[test]
    fn the_budget_caps_the_collection() {
        let mut c = Collector::new(3);
        for e in flight(10, |_| [1500, 1500]) {
            c.on_event(&e);
        }
        assert!(c.full());
        let segs = c.take();
        assert_eq!(segs.iter().map(|s| s.obs.len()).sum::<usize>(), 3);
    }
}
