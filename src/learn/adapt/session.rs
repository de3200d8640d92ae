//! The adaptation session: the one sequence every adaptation runs, sans-IO.
//!
//! `metafly adapt` over MAVLink, `metafly adapt --offline`, the adaptation
//! experiments and `metafly bench adapt` all run K inner steps of
//! collect → compute, then (optionally) evaluate the original and the
//! adapted policy on whole episodes flown alternately and keep the better
//! ([`choose`]). [`Session`] owns that sequence and its bookkeeping; its
//! driver only carries out [`Order`]s:
//!
//! ```text
//! let mut s = Session::new(&policy, &demos, adapt_cfg, session_cfg)?;
//! while let Some(order) = s.poll() {
//!     match order {
//!         Order::Collect { sampler, budget, .. } => s.collected(fly(sampler, budget)),
//!         Order::Compute(work) => { s.computed(work.run())?; }      // any thread
//!         Order::Evaluate { policy, .. } => s.evaluated(fly_episode(policy), steps),
//!         Order::Done => break,
//!     }
//! }
//! let finished = s.finish();
//! ```
//!
//! Over MAVLink the driver flies a [`Collect`](Order::Collect) with the
//! companion and a [`Collector`](super::Collector), hands control back to
//! the vehicle's own controller for a [`Compute`](Order::Compute) while a
//! worker thread runs it, and flies an [`Evaluate`](Order::Evaluate) as one
//! whole episode scored by [`crate::companion::score::Scorer`]. Offline,
//! [`drive_offline`] carries the same orders out in the in-process SITL
//! core. Seeds are the session's: the sampler of step k draws from
//! `seed ^ (k << 32)` and flies episodes [`adapt_episode_base`]`(seed, k)..`
//! offline.
//!
//! # The guard: what adapts besides the network
//!
//! With [`SessionConfig::identify`], the session also identifies the
//! vehicle ([`crate::control::identify`]) from every transition it was
//! handed for learning, once the last inner step is done, and the adapted
//! policy file carries the estimate as its guard model
//! ([`crate::policy::GuardModel`]): flown by `metafly fly` (and by the
//! evaluation flights here), AUTO's recovery planner on that model flies
//! the policy's recoveries ([`crate::control::guarded`]). Each segment is
//! a piece of flight whose motors' state at its start is unknown
//! ([`Flight::unknown_start`]). An estimate is kept only if its relative
//! residual is at most [`MAX_GUARD_RESIDUAL`]; otherwise the adapted file
//! keeps the input's guard (or none) and [`Finished::identified`] says why.
//! Evaluation then compares the original as its file flies and the adapted
//! network with the new guard, and keeps the better, as always.

use super::{
    adapt_episode_base, choose, collect_offline, AdaptConfig, AdaptError, Adapter, Choice,
    InnerStepReport, Sampler, Segment, SegmentEnd,
};
use crate::control::guarded::{flier, GuardChoice};
use crate::control::identify::{identify, Flight, Identified, IdentifyError, SETTLE_STEPS};
use crate::learn::demos::Demos;
use crate::learn::eval::{evaluate_episode, EpisodeOutcome, EvalSummary};
use crate::policy::{GuardModel, Policy, PolicyFile};
use crate::sim::scenario::Scenario;

/// Largest relative residual of an identification the adapted file is
/// guarded with (the shipped scenarios identify at 0.00001–0.0008).
pub const MAX_GUARD_RESIDUAL: f64 = 0.05;

/// Why the adapted file carries no new guard model.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum GuardRefused {
    /// The flight did not determine the dynamics.
    #[error("identification: {0}")]
    Identify(IdentifyError),
    /// The model explains the flight too poorly to plan with.
    #[error("the identified model leaves {residual:.3} of the flight unexplained (at most {MAX_GUARD_RESIDUAL} is used)")]
    Residual {
        /// Relative residual.
        residual: f64,
    },
    /// The estimate is outside the accepted dynamics.
    #[error("the identified model is outside the accepted dynamics: {0}")]
    Invalid(String),
}

/// What a session runs besides the learner's own configuration.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SessionConfig {
    /// Transitions flown per inner step (60 a second of flight).
    pub steps_per_inner: usize,
    /// Whole evaluation episodes per policy after the last inner step
    /// (0: no evaluation, the adapted policy is the result).
    pub eval_flights: usize,
    /// The session's seed (learner, samplers, offline episodes).
    pub seed: u64,
    /// Identify the vehicle from the flight and guard the adapted policy
    /// with the estimate (see the module docs).
    pub identify: bool,
}

/// What the driver must do next.
pub enum Order {
    /// Fly `sampler` under the companion until `budget` transitions driven
    /// by its setpoints are collected, then hand the segments to
    /// [`Session::collected`]. Offline the episodes are
    /// `episode_base, episode_base + 1, …`.
    Collect {
        /// Inner step (0-based).
        k: u32,
        /// The stochastic policy to fly.
        sampler: Box<Sampler>,
        /// Transitions to collect.
        budget: usize,
        /// First offline episode seed.
        episode_base: u64,
    },
    /// Hand control back (the vehicle holds on its own controller) and run
    /// [`Work::run`], on any thread; give the result to
    /// [`Session::computed`].
    Compute(Box<Work>),
    /// Fly `policy` (deterministic) on one whole episode from its start and
    /// give the outcome to [`Session::evaluated`]. Flights alternate
    /// between the original and the adapted policy, original first;
    /// offline the episode of flight `flight` is `eval_seed + flight / 2`.
    Evaluate {
        /// Evaluation flight, 0-based, of `2 × eval_flights`.
        flight: usize,
        /// Which policy flies.
        which: Choice,
        /// That policy, as its file flies (guarded if the file carries a
        /// guard model).
        policy: Box<dyn Policy>,
    },
    /// The sequence is over: [`Session::finish`].
    Done,
}

/// One inner step's computation, movable to a worker thread.
pub struct Work {
    adapter: Adapter,
    segments: Vec<Segment>,
}

impl Work {
    /// Runs the inner step ([`Adapter::inner_step`]).
    pub fn run(self: Box<Self>) -> Computed {
        let mut this = *self;
        let result = this.adapter.inner_step(&this.segments);
        Computed {
            adapter: this.adapter,
            result,
        }
    }
}

/// A finished [`Work`].
pub struct Computed {
    adapter: Adapter,
    result: Result<InnerStepReport, AdaptError>,
}

#[derive(Debug)]
enum Phase {
    Collect(u32),
    Collecting(u32),
    Compute(u32, Vec<Segment>),
    Computing(u32),
    Evaluate(usize),
    Evaluating(usize),
    Done,
}

/// The adaptation sequence and its bookkeeping (see the module docs).
pub struct Session {
    original: PolicyFile,
    cfg: SessionConfig,
    steps: u32,
    /// `None` while a [`Work`] holds it.
    adapter: Option<Adapter>,
    adapted: Option<PolicyFile>,
    phase: Phase,
    reports: Vec<InnerStepReport>,
    pairs: u64,
    segments: usize,
    compute_s: f64,
    /// Per [`Choice`] (original, adapted): outcomes and steps flown.
    outcomes: [Vec<EpisodeOutcome>; 2],
    steps_flown: [u64; 2],
    /// The learning flight, as identification reads it.
    flights: Vec<Flight>,
    identified: Option<Result<Identified, GuardRefused>>,
}

/// What a session produced.
#[derive(Clone, Debug)]
pub struct Finished {
    /// The adapted policy.
    pub adapted: PolicyFile,
    /// The decision, when the session evaluated.
    pub kept: Option<Choice>,
    /// Evaluation of the original policy, when the session evaluated.
    pub original_eval: Option<EvalSummary>,
    /// Evaluation of the adapted policy, when the session evaluated.
    pub adapted_eval: Option<EvalSummary>,
    /// Steps flown in evaluation: original, adapted.
    pub eval_steps: [u64; 2],
    /// One report per inner step.
    pub reports: Vec<InnerStepReport>,
    /// Transitions collected for learning.
    pub pairs: u64,
    /// Segments they came in.
    pub segments: usize,
    /// Setup and inner-step computation \[s\].
    pub compute_s: f64,
    /// The identification the adapted file is guarded with, or why it
    /// carries none; `None` when not asked.
    pub identified: Option<Result<Identified, GuardRefused>>,
}

impl Finished {
    /// The policy to keep: the adapted one unless evaluation chose the
    /// original.
    pub fn kept_policy<'a>(&'a self, original: &'a PolicyFile) -> &'a PolicyFile {
        match self.kept {
            Some(Choice::Original) => original,
            _ => &self.adapted,
        }
    }
}

impl Session {
    /// Prepares the learner ([`Adapter::new`]: behaviour cloning and the
    /// discriminator's pretraining, counted as compute).
    pub fn new(
        policy: &PolicyFile,
        demos: &Demos,
        adapt: AdaptConfig,
        cfg: SessionConfig,
    ) -> Result<Session, AdaptError> {
        let t0 = std::time::Instant::now();
        let steps = adapt.steps;
        let adapter = Adapter::new(policy, demos, adapt, cfg.seed)?;
        Ok(Session {
            original: policy.clone(),
            cfg,
            steps,
            adapter: Some(adapter),
            adapted: None,
            phase: if steps == 0 {
                Phase::Evaluate(0)
            } else {
                Phase::Collect(0)
            },
            reports: Vec::new(),
            pairs: 0,
            segments: 0,
            compute_s: t0.elapsed().as_secs_f64(),
            outcomes: [Vec::new(), Vec::new()],
            steps_flown: [0, 0],
            flights: Vec::new(),
            identified: None,
        })
    }

    /// The next order, or `None` while the last one is unanswered.
    pub fn poll(&mut self) -> Option<Order> {
        match std::mem::replace(&mut self.phase, Phase::Done) {
            Phase::Collect(k) => {
                let ad = self.adapter.as_ref().expect("the adapter is home");
                let order = Order::Collect {
                    k,
                    sampler: Box::new(ad.sampler(self.cfg.seed ^ (u64::from(k) << 32))),
                    budget: self.cfg.steps_per_inner,
                    episode_base: adapt_episode_base(self.cfg.seed, u64::from(k)),
                };
                self.phase = Phase::Collecting(k);
                Some(order)
            }
            Phase::Compute(k, segments) => {
                self.phase = Phase::Computing(k);
                let adapter = self.adapter.take().expect("the adapter is home");
                Some(Order::Compute(Box::new(Work { adapter, segments })))
            }
            Phase::Evaluate(flight) if flight < 2 * self.cfg.eval_flights => {
                let which = if flight % 2 == 0 {
                    Choice::Original
                } else {
                    Choice::Adapted
                };
                let policy = match which {
                    Choice::Original => flier(&self.original, GuardChoice::FromFile),
                    Choice::Adapted => flier(self.adapted_policy(), GuardChoice::FromFile),
                };
                self.phase = Phase::Evaluating(flight);
                Some(Order::Evaluate {
                    flight,
                    which,
                    policy,
                })
            }
            Phase::Evaluate(_) | Phase::Done => Some(Order::Done),
            waiting => {
                self.phase = waiting;
                None
            }
        }
    }

    /// The segments of step k's flight.
    pub fn collected(&mut self, segments: Vec<Segment>) {
        if let Phase::Collecting(k) = self.phase {
            self.pairs += segments.iter().map(|s| s.actions.len() as u64).sum::<u64>();
            self.segments += segments.len();
            if self.cfg.identify {
                self.flights.extend(segments.iter().filter_map(flight_of));
            }
            self.phase = Phase::Compute(k, segments);
        }
    }

    /// The finished inner step. A refused or diverged step ends the
    /// session with its error (the adapter is kept for [`Self::finish`]).
    pub fn computed(&mut self, c: Computed) -> Result<&InnerStepReport, AdaptError> {
        let Phase::Computing(k) = self.phase else {
            return Err(AdaptError::Session("a computation nobody ordered"));
        };
        self.adapter = Some(c.adapter);
        self.adapted = None;
        match c.result {
            Ok(r) => {
                self.compute_s += r.compute_s;
                self.reports.push(r);
                self.phase = if k + 1 < self.steps {
                    Phase::Collect(k + 1)
                } else {
                    self.identify_now();
                    Phase::Evaluate(0)
                };
                Ok(self.reports.last().expect("just pushed"))
            }
            Err(e) => {
                self.phase = Phase::Done;
                Err(e)
            }
        }
    }

    /// The outcome of an evaluation flight and the steps it flew.
    pub fn evaluated(&mut self, outcome: EpisodeOutcome, steps: u64) {
        if let Phase::Evaluating(flight) = self.phase {
            let i = flight % 2;
            self.outcomes[i].push(outcome);
            self.steps_flown[i] += steps;
            self.phase = Phase::Evaluate(flight + 1);
        }
    }

    /// Identifies the vehicle from the learning flight so far and guards
    /// [`Self::adapted_policy`] with it (see the module docs); the session
    /// does this itself after its last inner step. Nothing without
    /// [`SessionConfig::identify`].
    pub fn identify_now(&mut self) {
        if !self.cfg.identify {
            return;
        }
        let t0 = std::time::Instant::now();
        let box_size = crate::sim::params::TaskParams::default().mdp.box_size;
        let r = identify(&self.flights, box_size)
            .map_err(GuardRefused::Identify)
            .and_then(|id| {
                if id.residual <= MAX_GUARD_RESIDUAL {
                    id.dynamics
                        .validate()
                        .map(|()| id)
                        .map_err(|e| GuardRefused::Invalid(e.to_string()))
                } else {
                    Err(GuardRefused::Residual {
                        residual: id.residual,
                    })
                }
            });
        self.identified = Some(r);
        self.adapted = None;
        self.compute_s += t0.elapsed().as_secs_f64();
    }

    /// The latest identification, or why it was refused; `None` before one.
    pub fn identified(&self) -> Option<&Result<Identified, GuardRefused>> {
        self.identified.as_ref()
    }

    /// The adapted policy as it stands (the input before the first step),
    /// guarded by the identified model once there is one.
    pub fn adapted_policy(&mut self) -> &PolicyFile {
        if self.adapted.is_none() {
            // Without an accepted identification the file keeps the
            // input's guard, which `Adapter::policy` carries over.
            let guard = match &self.identified {
                Some(Ok(id)) => Some(GuardModel {
                    dynamics: id.dynamics,
                    source: format!(
                        "identified by metafly adapt from {} steps of its flight (relative residual {:.5})",
                        id.samples, id.residual
                    ),
                }),
                _ => None,
            };
            self.adapted = self.adapter.as_ref().map(|a| match guard {
                Some(g) => a
                    .policy()
                    .with_guard(Some(g))
                    .expect("identify_now validated the dynamics"),
                None => a.policy(),
            });
        }
        self.adapted.as_ref().unwrap_or(&self.original)
    }

    /// The inner steps done so far.
    pub fn reports(&self) -> &[InnerStepReport] {
        &self.reports
    }

    /// Transitions collected so far.
    pub fn pairs(&self) -> u64 {
        self.pairs
    }

    /// Setup and inner-step computation so far \[s\].
    pub fn compute_s(&self) -> f64 {
        self.compute_s
    }

    /// The session's configuration.
    pub fn config(&self) -> &SessionConfig {
        &self.cfg
    }

    /// Ends the session.
    pub fn finish(mut self) -> Finished {
        let adapted = self.adapted_policy().clone();
        let evaluated = self.cfg.eval_flights > 0
            && self
                .outcomes
                .iter()
                .all(|o| o.len() == self.cfg.eval_flights);
        let [o, a] = &self.outcomes;
        let (original_eval, adapted_eval) = if evaluated {
            (
                Some(EvalSummary::from_outcomes(o)),
                Some(EvalSummary::from_outcomes(a)),
            )
        } else {
            (None, None)
        };
        Finished {
            kept: original_eval
                .as_ref()
                .zip(adapted_eval.as_ref())
                .map(|(b, a)| choose(b, a)),
            adapted,
            original_eval,
            adapted_eval,
            eval_steps: self.steps_flown,
            reports: self.reports,
            pairs: self.pairs,
            segments: self.segments,
            compute_s: self.compute_s,
            identified: self.identified,
        }
    }
}

/// A segment as a piece of flight for identification (its motors' state at
/// its start unknown); `None` if too short to fit anything.
fn flight_of(seg: &Segment) -> Option<Flight> {
    let mut obs = seg.obs.clone();
    let mut actions = seg.actions.clone();
    match &seg.end {
        SegmentEnd::Truncated { last_obs, .. } => obs.push(*last_obs),
        // No observation after the failing step.
        SegmentEnd::Terminal => {
            actions.pop();
        }
    }
    (actions.len() > SETTLE_STEPS && obs.len() == actions.len() + 1)
        .then(|| Flight::unknown_start(obs, actions))
}

/// Carries a session's orders out in the in-process SITL core on
/// `scenario` (evaluation episodes `eval_seed + i`); `on_step` sees each
/// inner step's report and the session after it.
pub fn drive_offline(
    session: &mut Session,
    scenario: &Scenario,
    eval_seed: u64,
    mut on_step: impl FnMut(&InnerStepReport, &mut Session),
) -> Result<(), AdaptError> {
    while let Some(order) = session.poll() {
        match order {
            Order::Collect {
                mut sampler,
                budget,
                episode_base,
                ..
            } => session.collected(collect_offline(
                scenario,
                &mut sampler,
                budget,
                episode_base,
            )),
            Order::Compute(work) => {
                let r = session.computed(work.run())?.clone();
                on_step(&r, session);
            }
            Order::Evaluate {
                flight, mut policy, ..
            } => {
                let seed = eval_seed + (flight / 2) as u64;
                let o = evaluate_episode(&mut *policy, |s| scenario.episode_params(s), seed);
                session.evaluated(o, u64::from(o.length));
            }
            Order::Done => break,
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::experiments::adapt::auto_demos;

    fn setup(steps: u32, eval_flights: usize) -> (PolicyFile, Demos, AdaptConfig, SessionConfig) {
        let sc = Scenario::shipped("heavy").unwrap();
        let policy = PolicyFile::load(
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("policies/meta-default.json"),
        )
        .unwrap();
        let demos = auto_demos(&sc, 1 << 40, 1);
        let cfg = AdaptConfig {
            steps,
            bc_steps: 5,
            disc_pretrain_steps: 5,
            ..AdaptConfig::default()
        };
        let s = SessionConfig {
            steps_per_inner: 300,
            eval_flights,
            seed: 3,
            identify: false,
        };
        (policy, demos, cfg, s)
    }

    #[test]
    fn the_sequence_is_collect_compute_then_alternating_evaluation() {
        let (policy, demos, cfg, scfg) = setup(2, 2);
        let sc = Scenario::shipped("heavy").unwrap();
        let mut s = Session::new(&policy, &demos, cfg, scfg).unwrap();
        let mut seen = Vec::new();
        while let Some(order) = s.poll() {
            if !matches!(order, Order::Done) {
                assert!(s.poll().is_none(), "one order at a time");
            }
            match order {
                Order::Collect {
                    k,
                    mut sampler,
                    budget,
                    episode_base,
                } => {
                    assert_eq!(episode_base, adapt_episode_base(3, u64::from(k)));
                    seen.push(format!("collect {k}"));
                    s.collected(collect_offline(&sc, &mut sampler, budget, episode_base));
                }
                Order::Compute(w) => {
                    seen.push("compute".into());
                    s.computed(w.run()).unwrap();
                }
                Order::Evaluate {
                    flight,
                    which,
                    mut policy,
                } => {
                    seen.push(format!("evaluate {flight} {which:?}"));
                    let o = evaluate_episode(&mut *policy, |x| sc.episode_params(x), 1000);
                    s.evaluated(o, u64::from(o.length));
                }
                Order::Done => break,
            }
        }
        assert_eq!(
            seen,
            [
                "collect 0",
                "compute",
                "collect 1",
                "compute",
                "evaluate 0 Original",
                "evaluate 1 Adapted",
                "evaluate 2 Original",
                "evaluate 3 Adapted"
            ]
        );
        let f = s.finish();
        assert_eq!(f.reports.len(), 2);
        assert_eq!(f.pairs, 600);
        assert!(f.kept.is_some());
        assert_eq!(f.original_eval.unwrap().episodes, 2);
    }

    #[test]
    fn offline_driving_is_the_loop_it_replaced_bit_for_bit() {
        let (policy, demos, cfg, scfg) = setup(2, 0);
        let sc = Scenario::shipped("heavy").unwrap();
        // The hand-written loop every caller used to run.
        let mut ad = Adapter::new(&policy, &demos, cfg.clone(), scfg.seed).unwrap();
        for k in 0..2u64 {
            let mut sampler = ad.sampler(scfg.seed ^ (k << 32));
            let segs = collect_offline(&sc, &mut sampler, 300, adapt_episode_base(scfg.seed, k));
            ad.inner_step(&segs).unwrap();
        }
        let mut s = Session::new(&policy, &demos, cfg, scfg).unwrap();
        drive_offline(&mut s, &sc, 1000, |_, _| {}).unwrap();
        let f = s.finish();
        assert_eq!(f.kept, None, "no evaluation asked");
        assert_eq!(f.adapted.params(), ad.policy().params());
    }

    #[test]
    fn the_adapted_file_is_guarded_by_the_vehicle_identified_from_the_flight() {
        let (policy, demos, cfg, mut scfg) = setup(3, 0);
        let sc = Scenario::shipped("heavy").unwrap();
        scfg.identify = true;
        let mut s = Session::new(&policy, &demos, cfg.clone(), scfg).unwrap();
        drive_offline(&mut s, &sc, 1000, |_, _| {}).unwrap();
        let f = s.finish();
        let id = f.identified.clone().unwrap().unwrap();
        let g = f.adapted.guard().expect("guarded");
        assert_eq!(g.dynamics, id.dynamics);
        assert!(g.source.contains(&format!("{} steps", id.samples)), "{g:?}");
        // Heavy is 1.3 × the mass: thrust per unit mass 1/1.3.
        for k in 0..2 {
            let p = g.dynamics.motor_gain[k] / g.dynamics.mass_scale;
            assert!((p * 1.3 - 1.0).abs() < 0.03, "{g:?}");
        }
        // Every transition was read, less the settling of each segment.
        assert!(id.samples < 900 && id.samples > 600, "{id:?}");
        // Without identification the same network comes out, unguarded.
        scfg.identify = false;
        let mut s = Session::new(&policy, &demos, cfg, scfg).unwrap();
        drive_offline(&mut s, &sc, 1000, |_, _| {}).unwrap();
        let plain = s.finish();
        assert!(plain.identified.is_none() && plain.adapted.guard().is_none());
        assert_eq!(plain.adapted.params(), f.adapted.params());
    }

    #[test]
    fn too_little_flight_leaves_the_file_unguarded_and_says_why() {
        let (policy, demos, mut cfg, mut scfg) = setup(1, 0);
        cfg.steps = 1;
        scfg.steps_per_inner = 40;
        scfg.identify = true;
        let sc = Scenario::shipped("heavy").unwrap();
        let mut s = Session::new(&policy, &demos, cfg, scfg).unwrap();
        drive_offline(&mut s, &sc, 1000, |_, _| {}).unwrap();
        let f = s.finish();
        let e = f.identified.unwrap().unwrap_err();
        assert!(matches!(e, GuardRefused::Identify(_)), "{e}");
        assert!(f.adapted.guard().is_none());
    }

    #[test]
    fn an_unordered_answer_is_refused_and_changes_nothing() {
        let (policy, demos, cfg, scfg) = setup(1, 0);
        let mut s = Session::new(&policy, &demos, cfg, scfg).unwrap();
        // An evaluation outcome before anything was flown is ignored.
        let o = EpisodeOutcome {
            seed: 0,
            ret: 1.0,
            length: 1,
            failure: None,
            final_distance_m: 0.0,
        };
        s.evaluated(o, 1);
        s.collected(Vec::new());
        assert!(matches!(s.poll(), Some(Order::Collect { k: 0, .. })));
        assert!(s.poll().is_none());
    }
}
