//! Recoverability as a measurement: which throws can be survived by *any*
//! action sequence on the true dynamics, so that failure targets count only
//! the others (issue 11, part 1).
//!
//! An episode (scenario + seed) is **survivable** when some sequence of
//! `max_steps` actions, applied after the motor-off throw and fall, reaches
//! the time limit without the env's failure test firing (tilt ≥ π/2, floor,
//! walls, ceiling, non-finite; [`crate::sim::obs::failure`] on the noiseless
//! observation). Sensing noise does not change the dynamics, so it plays no
//! part in the label. [`label_episode`] decides, in this order:
//!
//! 1. **Certificates.** The AUTO controller on the true state
//!    ([`crate::control::Auto`]), AUTO from observations
//!    ([`crate::control::ObsPilot`], what `metafly eval --policy auto`
//!    flies) and any given policies each fly the whole episode; the first
//!    one that survives proves the episode survivable.
//! 2. **Search** ([`search`]). An open-loop cross-entropy search over the
//!    first `horizon` actions (held `hold` steps each, both motors free in
//!    [-1, 1]) from the post-throw state on the exact simulator
//!    ([`EnvLanes`], eight candidates per core at once), in `restarts`
//!    restarts of `iterations` iterations of `samples` candidates, keeping
//!    the `elites` best. A candidate scores the steps it survives over its
//!    plan and `lookahead` more steps of the [`Cascade`] flying on, plus a
//!    tie-breaker below one step for the mean clearance to the box and the
//!    tilt limit. Restart 0 starts from the cascade's own actions on the
//!    true dynamics, restart 1 from AUTO's, the others from hover (0, 0).
//!    Every candidate that survives plan and lookahead is checked on a full
//!    episode: the plan, then AUTO (else the cascade) flies on to
//!    `max_steps`. The first full survival ends the search; it is a
//!    certificate too, a complete action sequence on the true dynamics.
//!
//! So **survivable is proven, unsurvivable is a budget statement**: no
//! certificate and no search candidate within the printed budget survived.
//! An episode labelled unsurvivable that a policy survives is a bug in the
//! labels ([`Excess::label_bugs`]).
//!
//! Determinism: all randomness comes from ChaCha8 streams keyed by the
//! search seed, the episode seed and the restart; candidates are drawn in a
//! fixed order and scored in parallel (rayon), and the results are used in
//! candidate order, so labels do not depend on the thread count.
//!
//! Labels are cached as CSV ([`LabelSet::to_csv`], [`LabelSet::parse`]);
//! `metafly experiment recoverable` writes them to
//! `docs/results/recoverable_<scenario>.csv` and `metafly eval` reads them
//! to report [`Excess`]. Only [`LabelSet::read`] and [`LabelSet::write`]
//! touch the file system.

use std::collections::BTreeMap;
use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::control::{Auto, Cascade, Controller, ObsPilot};
use crate::experiments::csvio::Fixed;
use crate::policy::Policy;
use crate::sim::env::{python_draws, Env, EnvLanes, Phase};
use crate::sim::obs::FrameState;
use crate::sim::params::TaskParams;
use crate::sim::rng::EpisodeDraws;
use crate::sim::scenario::Scenario;
use crate::sim::Action;

/// Candidates one core steps together in the search.
const LANES: usize = 8;
/// Clearance \[px\] at which the search's tie-breaker saturates.
const CLEARANCE_SCALE_PX: f64 = 100.0;
/// Pixels one radian of tilt margin counts as in the clearance.
const PX_PER_RAD: f64 = 100.0;
/// Salt of the search's random streams ("recov").
const SEARCH_STREAM: u64 = 0x0072_6563_6f76;

/// The budget and shape of the open-loop search.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SearchConfig {
    /// Independent CEM runs (each from its own start, see the module docs).
    pub restarts: usize,
    /// CEM iterations per restart.
    pub iterations: usize,
    /// Candidates per iteration.
    pub samples: usize,
    /// Best candidates the next sampling distribution is fitted to.
    pub elites: usize,
    /// Steps each searched action is held.
    pub hold: usize,
    /// Steps of the searched plan (a multiple of `hold`).
    pub horizon: usize,
    /// Steps the cascade flies on after the plan in each candidate's score.
    pub lookahead: usize,
    /// Initial standard deviation of the sampling distribution [action units].
    pub sigma: f64,
    /// Seed of the search's random streams.
    pub seed: u64,
}

impl Default for SearchConfig {
    /// At least the budget of the search that found the razor-thin
    /// recoveries of default 1046, 1092 and 1185 (`docs/learning.md`: 3
    /// restarts × 100 iterations × 500 samples of 120 steps held 2 steps),
    /// plus a 60-step lookahead.
    fn default() -> Self {
        SearchConfig {
            restarts: 3,
            iterations: 100,
            samples: 500,
            elites: 50,
            hold: 2,
            horizon: 120,
            lookahead: 60,
            sigma: 0.8,
            seed: 0,
        }
    }
}

/// A [`SearchConfig`] that cannot be run.
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("invalid search budget: {0}")]
pub struct InvalidSearch(pub String);

impl SearchConfig {
    /// Checks that every count is positive and consistent.
    pub fn validate(&self) -> Result<(), InvalidSearch> {
        let bad = |m: &str| Err(InvalidSearch(m.to_string()));
        if self.restarts == 0 || self.iterations == 0 || self.samples == 0 {
            return bad("restarts, iterations and samples must be positive");
        }
        if self.elites == 0 || self.elites > self.samples {
            return bad("elites must be in 1..=samples");
        }
        if self.hold == 0 || self.horizon == 0 || !self.horizon.is_multiple_of(self.hold) {
            return bad("horizon must be a positive multiple of hold");
        }
        if !(self.sigma.is_finite() && self.sigma > 0.0) {
            return bad("sigma must be positive");
        }
        Ok(())
    }

    /// The most simulated steps one episode's search may use: every
    /// candidate flown over plan and lookahead (the full-episode checks of
    /// surviving candidates come on top).
    pub fn step_cap(&self) -> u64 {
        let per_iter = self.samples.div_ceil(LANES) * LANES;
        (self.restarts * self.iterations * per_iter * (self.horizon + self.lookahead)) as u64
    }

    /// One line describing the budget, for the CSV header and the console.
    pub fn describe(&self) -> String {
        format!(
            "restarts={} iterations={} samples={} elites={} hold={} horizon={} lookahead={} sigma={} seed={} step_cap={}",
            self.restarts,
            self.iterations,
            self.samples,
            self.elites,
            self.hold,
            self.horizon,
            self.lookahead,
            self.sigma,
            self.seed,
            self.step_cap()
        )
    }
}

/// One episode to label: its task and draws, from a scenario and a seed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EpisodeSpec {
    /// Episode seed.
    pub seed: u64,
    /// Its task parameters (sampled for a randomised scenario).
    pub params: TaskParams,
    /// Its start, target and throw.
    pub draws: EpisodeDraws,
}

impl EpisodeSpec {
    /// Episode `seed` of `scenario`, as `metafly eval` flies it.
    pub fn of(scenario: &Scenario, seed: u64) -> Self {
        let params = scenario.episode_params(seed);
        EpisodeSpec {
            seed,
            params,
            draws: python_draws(seed, &params.mdp),
        }
    }

    fn env(&self) -> Env {
        let mut env = Env::new(self.params);
        env.reset_with(self.params, self.draws, self.seed);
        env
    }

    /// The env after the throw and fall, ready for the first action.
    fn post_throw_env(&self) -> Env {
        let mut env = self.env();
        while env.phase() != Phase::Active {
            env.substep([0.0, 0.0]);
        }
        env
    }
}

/// What one flown episode (or candidate) did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Flight {
    /// Steps flown without failure.
    pub steps: u32,
    /// Reached `max_steps` without failure.
    pub survived: bool,
    /// Lowest height of the frame centre above the floor while flying \[px\].
    pub floor_clearance_px: f64,
    /// Least distance of the frame centre to a wall, floor or ceiling \[px\].
    pub box_clearance_px: f64,
}

/// Tracks a flight's clearances step by step.
#[derive(Clone, Copy, Debug)]
struct Track {
    steps: u32,
    failed: bool,
    floor: f64,
    boxed: f64,
    /// Sum of the per-step saturated clearance (the search's tie-breaker).
    shaped: f64,
}

impl Track {
    const START: Track = Track {
        steps: 0,
        failed: false,
        floor: f64::INFINITY,
        boxed: f64::INFINITY,
        shaped: 0.0,
    };

    fn push(&mut self, s: &FrameState, failed: bool, box_size: [f64; 2]) {
        if self.failed {
            return;
        }
        if failed {
            self.failed = true;
            return;
        }
        self.steps += 1;
        let b = s.x.min(box_size[0] - s.x).min(s.y).min(box_size[1] - s.y);
        self.floor = self.floor.min(s.y);
        self.boxed = self.boxed.min(b);
        let tilt = (std::f64::consts::FRAC_PI_2 - s.theta.abs()) * PX_PER_RAD;
        self.shaped += (b.min(tilt) / CLEARANCE_SCALE_PX).clamp(0.0, 1.0);
    }

    fn flight(&self, max_steps: u32) -> Flight {
        Flight {
            steps: self.steps,
            survived: !self.failed && self.steps >= max_steps,
            floor_clearance_px: if self.steps == 0 { 0.0 } else { self.floor },
            box_clearance_px: if self.steps == 0 { 0.0 } else { self.boxed },
        }
    }

    /// Steps survived plus a tie-breaker in [0, 0.9] for the mean clearance.
    fn score(&self) -> f64 {
        self.steps as f64 + 0.9 * self.shaped / self.steps.max(1) as f64
    }
}

/// Flies the rest of an episode in `env` with `next` choosing each action
/// from the true state, until it ends; `track` continues the record.
fn fly_on(env: &mut Env, track: &mut Track, mut next: impl FnMut(&Env) -> Action) {
    let box_size = env.params().mdp.box_size;
    while env.steps() < env.params().mdp.max_steps && !track.failed {
        let a = next(env);
        let r = env.step(a);
        track.push(&env.frame_state(), r.failure.is_some(), box_size);
        if r.done {
            break;
        }
    }
}

/// AUTO on the true frame state flies episode `ep` from the post-throw state.
pub fn fly_auto(ep: &EpisodeSpec) -> Flight {
    let mut env = ep.post_throw_env();
    let mut auto = Auto::new(&ep.params);
    let mut track = Track::START;
    fly_on(&mut env, &mut track, |e| {
        auto.act(&e.frame_state(), e.target())
    });
    track.flight(ep.params.mdp.max_steps)
}

/// `policy` flies episode `ep` through the gym protocol (`Env::step` from
/// the reset observation, as `metafly eval` does).
pub fn fly_policy(policy: &mut dyn Policy, ep: &EpisodeSpec) -> Flight {
    let mut env = Env::new(ep.params);
    let mut obs = env.reset_with(ep.params, ep.draws, ep.seed);
    let box_size = ep.params.mdp.box_size;
    let mut track = Track::START;
    policy.reset();
    let mut first = true;
    loop {
        let r = env.step(policy.act(&obs));
        if std::mem::take(&mut first) {
            // As `metafly eval` flies it: the throw step breaks the history.
            policy.history_break();
        }
        track.push(&env.frame_state(), r.failure.is_some(), box_size);
        obs = r.obs;
        if r.done {
            return track.flight(ep.params.mdp.max_steps);
        }
    }
}

/// Result of [`search`] on one episode.
#[derive(Clone, Debug, PartialEq)]
pub struct SearchResult {
    /// The best flight found: a full survival if one was found, else the
    /// full-episode check of the best candidate.
    pub best: Flight,
    /// A complete surviving action sequence (`max_steps` actions), if found.
    pub actions: Option<Vec<Action>>,
    /// Simulated env steps spent (every candidate lane-step and every check).
    pub steps: u64,
    /// Restarts begun (the search stops at the first survival).
    pub restarts_used: usize,
}

/// Expands knot values (two per knot) into per-step actions.
fn expand(knots: &[f64], hold: usize) -> Vec<Action> {
    knots
        .chunks_exact(2)
        .flat_map(|k| std::iter::repeat_n([k[0] as f32, k[1] as f32], hold))
        .collect()
}

/// Knot values of a per-step action sequence (the action at each knot's
/// first step), `2 · horizon / hold` values.
fn knots_of(actions: &[Action], cfg: &SearchConfig) -> Vec<f64> {
    (0..cfg.horizon / cfg.hold)
        .flat_map(|k| {
            let a = actions.get(k * cfg.hold).copied().unwrap_or([0.0, 0.0]);
            [a[0] as f64, a[1] as f64]
        })
        .collect()
}

/// The search's fixed context for one episode.
struct Searcher<'a> {
    ep: &'a EpisodeSpec,
    cfg: &'a SearchConfig,
    /// All lanes reset to the episode, before the throw.
    lanes: EnvLanes<LANES>,
    /// Scalar env after the throw and fall.
    post: Env,
    cascade: Cascade,
}

impl<'a> Searcher<'a> {
    fn new(ep: &'a EpisodeSpec, cfg: &'a SearchConfig) -> Self {
        let mut lanes = EnvLanes::<LANES>::new(ep.params);
        for k in 0..LANES {
            lanes.reset_lane(k, ep.params, ep.draws, ep.seed);
        }
        let mut cascade = Cascade::new(&ep.params);
        Controller::reset(&mut cascade, &ep.params);
        Searcher {
            ep,
            cfg,
            lanes,
            post: ep.post_throw_env(),
            cascade,
        }
    }

    /// Scores up to [`LANES`] candidates (knot vectors) together: their
    /// tracks over plan + lookahead, and the lane-steps simulated.
    fn score_batch(&self, batch: &[&[f64]]) -> (Vec<Track>, u64) {
        let cfg = self.cfg;
        let plans: Vec<Vec<Action>> = (0..LANES)
            .map(|k| expand(batch[k.min(batch.len() - 1)], cfg.hold))
            .collect();
        let mut env = self.lanes.clone();
        let mut cascades: [Cascade; LANES] = std::array::from_fn(|_| self.cascade.clone());
        let mut tracks = [Track::START; LANES];
        let box_size = self.ep.params.mdp.box_size;
        let len = (cfg.horizon + cfg.lookahead).min(self.ep.params.mdp.max_steps as usize);
        let mut steps = 0u64;
        for t in 0..len {
            let actions: [Action; LANES] = std::array::from_fn(|k| match plans[k].get(t) {
                Some(&a) => {
                    cascades[k].applied(a);
                    a
                }
                None => cascades[k].act(&env.frame_state(k), env.target(k)),
            });
            let results = env.step(&actions);
            steps += LANES as u64;
            for k in 0..LANES {
                tracks[k].push(&env.frame_state(k), results[k].failure.is_some(), box_size);
            }
            if tracks.iter().all(|t| t.failed) {
                break;
            }
        }
        (tracks[..batch.len()].to_vec(), steps)
    }

    /// Flies `plan` then AUTO (and, if AUTO fails, the cascade instead) to
    /// the end of the episode: the full survival check of a candidate.
    /// Returns the better flight, its full action sequence when it
    /// survived, and the steps simulated.
    fn check(&self, plan: &[Action]) -> (Flight, Option<Vec<Action>>, u64) {
        let max = self.ep.params.mdp.max_steps;
        let mut best: Option<Flight> = None;
        let mut spent = 0u64;
        for use_auto in [true, false] {
            let mut env = self.post.clone();
            let mut track = Track::START;
            let mut flown = Vec::with_capacity(max as usize);
            let mut auto = Auto::new(&self.ep.params);
            let mut cascade = self.cascade.clone();
            let mut t = 0;
            fly_on(&mut env, &mut track, |e| {
                let a = match plan.get(t) {
                    Some(&a) => {
                        auto.applied(a);
                        cascade.applied(a);
                        a
                    }
                    None if use_auto => auto.act(&e.frame_state(), e.target()),
                    None => cascade.act(&e.frame_state(), e.target()),
                };
                t += 1;
                flown.push(a);
                a
            });
            spent += env.steps() as u64;
            let f = track.flight(max);
            if f.survived {
                return (f, Some(flown), spent);
            }
            if best.is_none_or(|b| f.steps > b.steps) {
                best = Some(f);
            }
        }
        (best.unwrap_or(Track::START.flight(max)), None, spent)
    }

    /// The per-step actions a controller flies from the post-throw state,
    /// the warm starts of restarts 0 and 1.
    fn controller_actions(&self, ctrl: &mut dyn Controller) -> Vec<Action> {
        let mut env = self.post.clone();
        ctrl.reset(&self.ep.params);
        (0..self.cfg.horizon)
            .map(|_| {
                let a = ctrl.act(&env.frame_state(), env.target());
                env.step(a);
                a
            })
            .collect()
    }
}

/// The open-loop cross-entropy search of the module docs on episode `ep`.
pub fn search(ep: &EpisodeSpec, cfg: &SearchConfig) -> SearchResult {
    let s = Searcher::new(ep, cfg);
    let dims = 2 * cfg.horizon / cfg.hold;
    let mut spent = 0u64;
    let mut best_flight = Track::START.flight(ep.params.mdp.max_steps);
    let mut best_score = f64::NEG_INFINITY;
    for restart in 0..cfg.restarts {
        let (mut mean, sigma0) = match restart {
            0 => (
                knots_of(&s.controller_actions(&mut s.cascade.clone()), cfg),
                cfg.sigma * 0.5,
            ),
            1 => (
                knots_of(&s.controller_actions(&mut Auto::new(&ep.params)), cfg),
                cfg.sigma * 0.5,
            ),
            _ => (vec![0.0; dims], cfg.sigma),
        };
        let mut sigma = vec![sigma0; dims];
        let mut rng = ChaCha8Rng::seed_from_u64(
            cfg.seed ^ SEARCH_STREAM ^ ep.seed.wrapping_mul(0x9e37_79b9_7f4a_7c15),
        );
        rng.set_stream(restart as u64);
        // The best candidate so far joins every population (elitism).
        let mut elite_best: Option<(f64, Vec<f64>)> = None;
        for _ in 0..cfg.iterations {
            let cands: Vec<Vec<f64>> = (0..cfg.samples)
                .map(|_| {
                    (0..dims)
                        .map(|i| (mean[i] + sigma[i] * gaussian(&mut rng)).clamp(-1.0, 1.0))
                        .collect()
                })
                .collect();
            let scored: Vec<(Vec<Track>, u64)> = cands
                .par_chunks(LANES)
                .map(|chunk| {
                    let refs: Vec<&[f64]> = chunk.iter().map(|c| c.as_slice()).collect();
                    s.score_batch(&refs)
                })
                .collect();
            let mut pop: Vec<(f64, usize, bool)> = Vec::with_capacity(cfg.samples);
            for (b, (tracks, steps)) in scored.iter().enumerate() {
                spent += steps;
                for (j, t) in tracks.iter().enumerate() {
                    let full = !t.failed;
                    pop.push((t.score(), b * LANES + j, full));
                }
            }
            // Full-episode checks of the candidates that survived plan and
            // lookahead, best first, in a fixed order.
            let mut order: Vec<usize> = (0..pop.len()).collect();
            order.sort_by(|&a, &b| pop[b].0.total_cmp(&pop[a].0).then(a.cmp(&b)));
            for &i in order.iter().filter(|&&i| pop[i].2).take(4) {
                let (f, actions, n) = s.check(&expand(&cands[pop[i].1], cfg.hold));
                spent += n;
                if actions.is_some() {
                    return SearchResult {
                        best: f,
                        actions,
                        steps: spent,
                        restarts_used: restart + 1,
                    };
                }
                if f.steps > best_flight.steps {
                    best_flight = f;
                }
            }
            let top = order[0];
            if pop[top].0 > best_score {
                best_score = pop[top].0;
                if !pop[top].2 {
                    // AUTO flying on may save even a plan the cascade loses.
                    let (f, actions, n) = s.check(&expand(&cands[pop[top].1], cfg.hold));
                    spent += n;
                    if actions.is_some() {
                        return SearchResult {
                            best: f,
                            actions,
                            steps: spent,
                            restarts_used: restart + 1,
                        };
                    }
                    if f.steps > best_flight.steps {
                        best_flight = f;
                    }
                }
            }
            if elite_best.as_ref().is_none_or(|e| pop[top].0 > e.0) {
                elite_best = Some((pop[top].0, cands[pop[top].1].clone()));
            }
            let mut elites: Vec<&[f64]> = order[..cfg.elites.min(order.len())]
                .iter()
                .map(|&i| cands[pop[i].1].as_slice())
                .collect();
            if let Some((_, e)) = &elite_best {
                elites.push(e);
            }
            let n = elites.len() as f64;
            for i in 0..dims {
                let m = elites.iter().map(|e| e[i]).sum::<f64>() / n;
                let v = elites.iter().map(|e| (e[i] - m).powi(2)).sum::<f64>() / n;
                mean[i] = m;
                sigma[i] = v.sqrt().max(0.02);
            }
        }
    }
    SearchResult {
        best: best_flight,
        actions: None,
        steps: spent,
        restarts_used: cfg.restarts,
    }
}

/// A standard normal draw (Box–Muller, one of the pair).
fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// How a label was decided.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Proof {
    /// AUTO on the true state survived the episode.
    Auto,
    /// AUTO from observations (`eval --policy auto`) survived.
    ObsAuto,
    /// The named policy survived.
    Policy(String),
    /// The search found a surviving action sequence.
    Search,
    /// Nothing survived within the budget: labelled unsurvivable.
    Exhausted,
}

impl Proof {
    /// The CSV spelling (`auto`, `obs_auto`, `policy:<name>`, `search`, `exhausted`).
    pub fn as_csv(&self) -> String {
        match self {
            Proof::Auto => "auto".into(),
            Proof::ObsAuto => "obs_auto".into(),
            Proof::Policy(n) => format!("policy:{n}"),
            Proof::Search => "search".into(),
            Proof::Exhausted => "exhausted".into(),
        }
    }

    fn parse(s: &str) -> Option<Proof> {
        Some(match s {
            "auto" => Proof::Auto,
            "obs_auto" => Proof::ObsAuto,
            "search" => Proof::Search,
            "exhausted" => Proof::Exhausted,
            _ => Proof::Policy(s.strip_prefix("policy:")?.to_string()),
        })
    }
}

/// One episode's recoverability label.
#[derive(Clone, Debug, PartialEq)]
pub struct Label {
    /// Episode seed.
    pub seed: u64,
    /// Some action sequence survives it (proven); false = none found within the budget.
    pub survivable: bool,
    /// What decided it.
    pub proof: Proof,
    /// Simulated env steps spent on this episode (certificates and search).
    pub steps: u64,
    /// The proving flight when survivable, else the longest flight found.
    pub best: Flight,
}

/// Which certificates [`label_episode`] tries before the search.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Certify {
    /// AUTO, AUTO from observations, then the given policies.
    All,
    /// None: the search alone decides (to calibrate it on throws AUTO saves).
    SearchOnly,
}

/// Labels one episode: certificates first (AUTO, AUTO from observations,
/// then `policies` in order) unless `certify` says otherwise, then the
/// [`search`].
pub fn label_episode(
    ep: &EpisodeSpec,
    cfg: &SearchConfig,
    policies: &mut [(String, Box<dyn Policy>)],
    certify: Certify,
) -> Label {
    let max = ep.params.mdp.max_steps as u64;
    let mut steps = 0u64;
    let mut best: Option<Flight> = None;
    let mut attempt = |f: Flight, steps: &mut u64| {
        *steps += f.steps as u64 + u64::from(!f.survived);
        if best.is_none_or(|b| f.steps > b.steps) {
            best = Some(f);
        }
        f.survived.then_some(f)
    };
    if certify == Certify::All {
        if let Some(f) = attempt(fly_auto(ep), &mut steps) {
            return label(ep.seed, true, Proof::Auto, steps, f);
        }
        let mut pilot = ObsPilot::new(&ep.params);
        if let Some(f) = attempt(fly_policy(&mut pilot, ep), &mut steps) {
            return label(ep.seed, true, Proof::ObsAuto, steps, f);
        }
        for (name, p) in policies.iter_mut() {
            if let Some(f) = attempt(fly_policy(p.as_mut(), ep), &mut steps) {
                return label(ep.seed, true, Proof::Policy(name.clone()), steps, f);
            }
        }
    }
    let r = search(ep, cfg);
    steps += r.steps;
    let found = r.actions.is_some();
    let best = match best {
        Some(b) if !found && b.steps > r.best.steps => b,
        _ => r.best,
    };
    debug_assert!(!found || best.steps as u64 == max);
    let proof = if found {
        Proof::Search
    } else {
        Proof::Exhausted
    };
    label(ep.seed, found, proof, steps, best)
}

fn label(seed: u64, survivable: bool, proof: Proof, steps: u64, best: Flight) -> Label {
    Label {
        seed,
        survivable,
        proof,
        steps,
        best,
    }
}

/// Labels episodes `seeds` of `scenario` in parallel (rayon, one episode per
/// task; the search parallelises further). `make_policies` builds one set of
/// certificate policies per worker (they must be deterministic, so every
/// copy flies alike); `on_done` hears each finished label (progress).
/// Labels come back in seed order and do not depend on the thread count.
pub fn label_episodes(
    scenario: &Scenario,
    seeds: &[u64],
    cfg: &SearchConfig,
    make_policies: &(dyn Fn() -> Vec<(String, Box<dyn Policy>)> + Sync),
    certify: Certify,
    on_done: &(dyn Fn(&Label) + Sync),
) -> Vec<Label> {
    seeds
        .par_iter()
        .map_init(make_policies, |pols, &seed| {
            let l = label_episode(&EpisodeSpec::of(scenario, seed), cfg, pols, certify);
            on_done(&l);
            l
        })
        .collect()
}

/// Why a labels file could not be used.
#[derive(Debug, thiserror::Error)]
pub enum LabelsError {
    /// The file could not be read or written.
    #[error("{path}: {err}")]
    Io {
        /// The file.
        path: String,
        /// The OS error.
        err: std::io::Error,
    },
    /// Not a labels CSV.
    #[error("{origin}:{line}: {message}")]
    Parse {
        /// File path or other origin label.
        origin: String,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        message: String,
    },
}

/// The CSV column header.
pub const CSV_HEADER: &str =
    "seed,survivable,proof,sim_steps,best_steps,floor_clearance_px,box_clearance_px";

/// The labels of one scenario's episodes, with their provenance.
#[derive(Clone, Debug, PartialEq)]
pub struct LabelSet {
    /// Scenario name the labels belong to.
    pub scenario: String,
    /// Header lines kept with the labels (budget, revision, command), without `# `.
    pub notes: Vec<String>,
    /// Labels by seed.
    pub labels: BTreeMap<u64, Label>,
}

impl LabelSet {
    /// A set from labels of `scenario`.
    pub fn new(scenario: &str, notes: Vec<String>, labels: Vec<Label>) -> Self {
        LabelSet {
            scenario: scenario.to_string(),
            notes,
            labels: labels.into_iter().map(|l| (l.seed, l)).collect(),
        }
    }

    /// The label of `seed`, if any.
    pub fn get(&self, seed: u64) -> Option<&Label> {
        self.labels.get(&seed)
    }

    /// Seeds labelled unsurvivable, ascending.
    pub fn unsurvivable(&self) -> Vec<u64> {
        self.labels
            .values()
            .filter(|l| !l.survivable)
            .map(|l| l.seed)
            .collect()
    }

    /// The CSV text: `# scenario: <name>`, the notes as `# ` lines, the
    /// header, one row per seed ascending.
    pub fn to_csv(&self) -> String {
        // The `#` lines are not CSV records (a note's commas must stay
        // unquoted for the reader), so only the table goes through the
        // writer.
        let mut s = format!("# scenario: {}\n", self.scenario);
        for n in &self.notes {
            s += &format!("# {n}\n");
        }
        let mut w = csv::WriterBuilder::new()
            .has_headers(false)
            .from_writer(s.into_bytes());
        let mut table = || -> Result<(), csv::Error> {
            w.write_record(CSV_HEADER.split(','))?;
            for l in self.labels.values() {
                w.serialize((
                    l.seed,
                    l.survivable,
                    l.proof.as_csv(),
                    l.steps,
                    l.best.steps,
                    Fixed::<2>(l.best.floor_clearance_px),
                    Fixed::<2>(l.best.box_clearance_px),
                ))?;
            }
            Ok(())
        };
        table().expect("writing CSV into memory cannot fail");
        let bytes = w.into_inner().expect("an in-memory CSV flushes");
        String::from_utf8(bytes).expect("the CSV of UTF-8 fields is UTF-8")
    }

    /// Parses [`LabelSet::to_csv`]'s format; `origin` names the source in errors.
    pub fn parse(text: &str, origin: &str) -> Result<LabelSet, LabelsError> {
        let err = |line: usize, message: String| LabelsError::Parse {
            origin: origin.to_string(),
            line,
            message,
        };
        let mut scenario = None;
        let mut notes = Vec::new();
        let mut header = false;
        let mut labels = BTreeMap::new();
        for (i, raw) in text.lines().enumerate() {
            let n = i + 1;
            let line = raw.trim_end_matches('\r');
            if let Some(c) = line.strip_prefix('#') {
                let c = c.trim();
                match c.strip_prefix("scenario:") {
                    Some(name) => scenario = Some(name.trim().to_string()),
                    None => notes.push(c.to_string()),
                }
                continue;
            }
            if line.trim().is_empty() {
                continue;
            }
            if !header {
                if line != CSV_HEADER {
                    return Err(err(n, format!("expected the header {CSV_HEADER:?}")));
                }
                header = true;
                continue;
            }
            let f: Vec<&str> = line.split(',').collect();
            if f.len() != 7 {
                return Err(err(n, format!("expected 7 fields, found {}", f.len())));
            }
            let num = |k: usize, what: &str| -> Result<f64, LabelsError> {
                f[k].parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| err(n, format!("{what} {:?} is not a number", f[k])))
            };
            let seed: u64 = f[0]
                .parse()
                .map_err(|_| err(n, format!("seed {:?} is not an integer", f[0])))?;
            let survivable = match f[1] {
                "true" => true,
                "false" => false,
                v => return Err(err(n, format!("survivable {v:?} is not true/false"))),
            };
            let proof =
                Proof::parse(f[2]).ok_or_else(|| err(n, format!("unknown proof {:?}", f[2])))?;
            if survivable == (proof == Proof::Exhausted) {
                return Err(err(
                    n,
                    format!("proof {:?} contradicts survivable={survivable}", f[2]),
                ));
            }
            let steps: u64 = f[3]
                .parse()
                .map_err(|_| err(n, format!("sim_steps {:?} is not an integer", f[3])))?;
            let best_steps: u32 = f[4]
                .parse()
                .map_err(|_| err(n, format!("best_steps {:?} is not an integer", f[4])))?;
            let l = Label {
                seed,
                survivable,
                proof,
                steps,
                best: Flight {
                    steps: best_steps,
                    survived: survivable,
                    floor_clearance_px: num(5, "floor_clearance_px")?,
                    box_clearance_px: num(6, "box_clearance_px")?,
                },
            };
            if labels.insert(seed, l).is_some() {
                return Err(err(n, format!("seed {seed} is labelled twice")));
            }
        }
        if !header {
            return Err(err(0, "no header line: not a labels CSV".into()));
        }
        let scenario =
            scenario.ok_or_else(|| err(0, "no `# scenario: <name>` line".to_string()))?;
        Ok(LabelSet {
            scenario,
            notes,
            labels,
        })
    }

    /// Reads a labels CSV.
    pub fn read(path: &Path) -> Result<LabelSet, LabelsError> {
        let text = std::fs::read_to_string(path).map_err(|err| LabelsError::Io {
            path: path.display().to_string(),
            err,
        })?;
        Self::parse(&text, &path.display().to_string())
    }

    /// Writes the CSV atomically (temporary file, then rename).
    pub fn write(&self, path: &Path) -> Result<(), LabelsError> {
        let io = |err| LabelsError::Io {
            path: path.display().to_string(),
            err,
        };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        let tmp = path.with_extension("csv.tmp");
        std::fs::write(&tmp, self.to_csv()).map_err(io)?;
        std::fs::rename(&tmp, path).map_err(io)
    }
}

/// How a labelling run went, for its labels file and its report.
pub struct LabelRun<'a> {
    /// First and last episode seed.
    pub seeds: (u64, u64),
    /// The search budget.
    pub search: &'a SearchConfig,
    /// Names of the certificate policies; `None` with the search alone.
    pub certificates: Option<&'a [String]>,
    /// The code revision of the labeller.
    pub code_revision: &'a str,
    /// Its command line.
    pub command: &'a [String],
    /// Wall time \[s\].
    pub wall_s: f64,
    /// Threads it ran on.
    pub threads: usize,
}

impl LabelRun<'_> {
    /// The notes a labels file keeps about the run that made `labels`.
    pub fn notes(&self, labels: &[Label]) -> Vec<String> {
        let (first, last) = self.seeds;
        let steps: u64 = labels.iter().map(|l| l.steps).sum();
        vec![
            format!("seeds: {first}..={last}"),
            format!("search: {}", self.search.describe()),
            match self.certificates {
                None => "certificates: none (--search-only)".to_string(),
                Some(names) => format!(
                    "certificates: auto, obs_auto{}",
                    names
                        .iter()
                        .map(|n| format!(", policy:{n}"))
                        .collect::<String>()
                ),
            },
            format!("code_revision: {}", self.code_revision),
            format!("command: {}", self.command.join(" ")),
            format!(
                "sim_steps_total: {steps}; wall_time_s: {:.1}; threads: {}",
                self.wall_s, self.threads
            ),
        ]
    }

    /// The report of the run that made `set`: totals by proof, the
    /// unsurvivable seeds, a line per episode the search decided.
    pub fn report(&self, set: &LabelSet) -> Vec<String> {
        let (first, last) = self.seeds;
        let steps: u64 = set.labels.values().map(|l| l.steps).sum();
        let count =
            |p: &dyn Fn(&Proof) -> bool| set.labels.values().filter(|l| p(&l.proof)).count();
        let unsurv = set.unsurvivable();
        let mut lines = vec![
            format!(
                "## recoverable: scenario {} seeds {first}..={last} ({:.1} s, {:.1} M simulated steps)",
                set.scenario,
                self.wall_s,
                steps as f64 * 1e-6
            ),
            format!("search budget per episode: {}", self.search.describe()),
            format!(
                "survivable {} (AUTO {}, AUTO from observations {}, policies {}, search {}), unsurvivable {}",
                set.labels.len() - unsurv.len(),
                count(&|p| *p == Proof::Auto),
                count(&|p| *p == Proof::ObsAuto),
                count(&|p| matches!(p, Proof::Policy(_))),
                count(&|p| *p == Proof::Search),
                unsurv.len()
            ),
            format!("unsurvivable seeds {unsurv:?}"),
        ];
        for l in set.labels.values() {
            if l.proof == Proof::Search || !l.survivable {
                lines.push(format!(
                    "  seed {}: {} by {} after {:.1} M steps; best {} steps, floor clearance {:.1} px, box clearance {:.1} px",
                    l.seed,
                    if l.survivable { "survivable" } else { "unsurvivable" },
                    l.proof.as_csv(),
                    l.steps as f64 * 1e-6,
                    l.best.steps,
                    l.best.floor_clearance_px,
                    l.best.box_clearance_px
                ));
            }
        }
        lines
    }
}

/// The default labels file of a scenario: `<dir>/recoverable_<name>.csv`.
pub fn labels_path(dir: &Path, scenario: &str) -> std::path::PathBuf {
    dir.join(format!("recoverable_{scenario}.csv"))
}

/// Failures measured against the labels.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Excess {
    /// Evaluated episodes that have a label.
    pub labelled_episodes: usize,
    /// Of these, labelled survivable.
    pub survivable_episodes: usize,
    /// Failures on episodes labelled survivable.
    pub excess_failures: usize,
    /// `excess_failures / labelled_episodes`: the failure rate with the
    /// unsurvivable throws counted as flown; `failure_rate` of the labelled
    /// episodes minus the unsurvivable share when every unsurvivable one
    /// fails. `None` without labelled episodes.
    pub excess_failure_rate: Option<f64>,
    /// Evaluated seeds labelled unsurvivable.
    pub unsurvivable_seeds: Vec<u64>,
    /// Evaluated seeds without a label.
    pub unlabelled_seeds: Vec<u64>,
    /// Seeds labelled unsurvivable that this evaluation survived: the
    /// labels are wrong there (the search missed a recovery).
    pub label_bugs: Vec<u64>,
}

/// Compares an evaluation's `(seed, failed)` pairs with `labels`.
pub fn excess(episodes: &[(u64, bool)], labels: &LabelSet) -> Excess {
    let mut e = Excess {
        labelled_episodes: 0,
        survivable_episodes: 0,
        excess_failures: 0,
        excess_failure_rate: None,
        unsurvivable_seeds: Vec::new(),
        unlabelled_seeds: Vec::new(),
        label_bugs: Vec::new(),
    };
    for &(seed, failed) in episodes {
        let Some(l) = labels.get(seed) else {
            e.unlabelled_seeds.push(seed);
            continue;
        };
        e.labelled_episodes += 1;
        if l.survivable {
            e.survivable_episodes += 1;
            e.excess_failures += usize::from(failed);
        } else {
            e.unsurvivable_seeds.push(seed);
            if !failed {
                e.label_bugs.push(seed);
            }
        }
    }
    if e.labelled_episodes > 0 {
        e.excess_failure_rate = Some(e.excess_failures as f64 / e.labelled_episodes as f64);
    }
    e
}

/// What an evaluation measured against the recoverability labels:
/// `metafly eval` and the Python `metafly.evaluate` report these fields.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalLabels {
    /// The labels file used, if any.
    pub file: Option<std::path::PathBuf>,
    /// The comparison (None without a labels file).
    pub excess: Option<Excess>,
    /// What the caller should tell the user: a missing default file,
    /// unlabelled seeds, label bugs (prefixed `LABEL BUG`).
    pub notes: Vec<String>,
}

/// Why an evaluation's labels could not be used.
#[derive(Debug, thiserror::Error)]
pub enum EvalLabelsError {
    /// The labels file is unreadable or malformed.
    #[error(transparent)]
    Labels(#[from] LabelsError),
    /// The file labels another scenario.
    #[error("{file} labels scenario {labelled:?}, not the evaluated {evaluated:?}")]
    Scenario {
        /// The labels file.
        file: String,
        /// Its scenario.
        labelled: String,
        /// The evaluated one.
        evaluated: String,
    },
}

/// The JSON keys [`EvalLabels::add_json`] sets (all null without labels).
pub const EVAL_LABEL_KEYS: [&str; 7] = [
    "labels_file",
    "excess_failure_rate",
    "excess_failures",
    "labelled_episodes",
    "survivable_episodes",
    "unsurvivable_seeds",
    "label_bugs",
];

impl EvalLabels {
    /// Compares evaluated `outcomes` of `scenario` with the labels of
    /// `labels`, else of the scenario's default file under `results_dir`
    /// when it exists (no labels then: a note, not an error). A given file
    /// that is missing, malformed or labels another scenario is an error.
    pub fn for_outcomes(
        labels: Option<&Path>,
        results_dir: &Path,
        scenario: &str,
        outcomes: &[crate::learn::eval::EpisodeOutcome],
    ) -> Result<EvalLabels, EvalLabelsError> {
        let default = labels_path(results_dir, scenario);
        let file = match labels {
            Some(p) => p.to_path_buf(),
            None if default.exists() => default,
            None => {
                return Ok(EvalLabels {
                    file: None,
                    excess: None,
                    notes: vec![format!(
                        "no recoverability labels for scenario {scenario} ({} missing; make them with \
                         `metafly experiment recoverable --scenario {scenario}`): excess_failure_rate is null",
                        default.display()
                    )],
                });
            }
        };
        let set = LabelSet::read(&file)?;
        if set.scenario != scenario {
            return Err(EvalLabelsError::Scenario {
                file: file.display().to_string(),
                labelled: set.scenario,
                evaluated: scenario.to_string(),
            });
        }
        let pairs: Vec<(u64, bool)> = outcomes
            .iter()
            .map(|o| (o.seed, o.failure.is_some()))
            .collect();
        let e = excess(&pairs, &set);
        let mut notes = Vec::new();
        if !e.unlabelled_seeds.is_empty() {
            notes.push(format!(
                "{} of {} evaluated seeds have no label in {} (excess_failure_rate covers the labelled {})",
                e.unlabelled_seeds.len(),
                outcomes.len(),
                file.display(),
                e.labelled_episodes
            ));
        }
        if !e.label_bugs.is_empty() {
            notes.push(format!(
                "LABEL BUG: {} labels seeds {:?} unsurvivable, but this evaluation survived them; \
                 the labels are wrong there (re-run the search with a larger budget or this policy as --certify)",
                file.display(),
                e.label_bugs
            ));
        }
        Ok(EvalLabels {
            file: Some(file),
            excess: Some(e),
            notes,
        })
    }

    /// Sets [`EVAL_LABEL_KEYS`] on an evaluation's JSON object.
    pub fn add_json(&self, v: &mut serde_json::Value) {
        let null = serde_json::Value::Null;
        for k in EVAL_LABEL_KEYS {
            v[k] = null.clone();
        }
        if let Some(f) = &self.file {
            v["labels_file"] = f.display().to_string().into();
        }
        if let Some(x) = &self.excess {
            v["excess_failure_rate"] = x.excess_failure_rate.map_or(null, Into::into);
            v["excess_failures"] = x.excess_failures.into();
            v["labelled_episodes"] = x.labelled_episodes.into();
            v["survivable_episodes"] = x.survivable_episodes.into();
            v["unsurvivable_seeds"] = x.unsurvivable_seeds.clone().into();
            v["label_bugs"] = x.label_bugs.clone().into();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn default_ep(seed: u64) -> EpisodeSpec {
        EpisodeSpec::of(&Scenario::default(), seed)
    }

    fn small() -> SearchConfig {
        SearchConfig {
            restarts: 1,
            iterations: 3,
            samples: 24,
            elites: 6,
            ..SearchConfig::default()
        }
    }

    #[test]
    fn auto_certifies_a_throw_it_survives() {
        let l = label_episode(&default_ep(1000), &small(), &mut [], Certify::All);
        assert!(l.survivable);
        assert_eq!(l.proof, Proof::Auto);
        assert_eq!(l.best.steps, 500);
        assert!(l.best.floor_clearance_px > 0.0);
        assert_eq!(l.steps, 500);
    }

    #[test]
    fn a_known_unsurvivable_throw_stays_unsurvivable_on_a_small_budget() {
        // Default 1039: AUTO fails it, and a search of ~150 M steps found no
        // survival (issue 11). A small budget must not either.
        let cfg = small();
        let l = label_episode(&default_ep(1039), &cfg, &mut [], Certify::All);
        assert!(!l.survivable, "{l:?}");
        assert_eq!(l.proof, Proof::Exhausted);
        assert!(l.best.steps < 500);
        // Certificates plus every candidate (at most the cap) plus checks.
        assert!(l.steps > cfg.step_cap() / 10, "{l:?}");
    }

    #[test]
    fn the_search_is_deterministic() {
        let cfg = small();
        let ep = default_ep(1119);
        let a = search(&ep, &cfg);
        let b = search(&ep, &cfg);
        assert_eq!(a, b);
        assert!(a.steps > 0);
        assert!(a.actions.is_none());
    }

    /// Replays `actions` from the post-throw state of `ep`: steps flown
    /// and whether any failed.
    fn replay(ep: &EpisodeSpec, actions: &[Action]) -> (u32, bool) {
        let mut env = ep.post_throw_env();
        let mut failed = false;
        for a in actions {
            let s = env.step(*a);
            failed |= s.failure.is_some();
            if s.done {
                break;
            }
        }
        (env.steps(), failed)
    }

    #[test]
    fn the_search_alone_saves_a_razor_thin_throw() {
        // Default 1185: 16 of 17 PPO policies trained while tuning lost it
        // (docs/learning.md). With no certificates the default search finds
        // a full survival, and its actions replay to one on a fresh env.
        let ep = default_ep(1185);
        let l = label_episode(&ep, &SearchConfig::default(), &mut [], Certify::SearchOnly);
        assert!(l.survivable, "{l:?}");
        assert_eq!(l.proof, Proof::Search);
        assert_eq!(l.best.steps, 500);
        let r = search(&ep, &SearchConfig::default());
        let actions = r.actions.expect("the search saves it");
        assert_eq!(actions.len(), 500);
        assert_eq!(replay(&ep, &actions), (500, false));
        // A small change of the found sequence is not a survival for free:
        // the replay really tests the actions.
        let mut cut = actions.clone();
        cut.iter_mut().take(60).for_each(|a| *a = [-1.0, -1.0]);
        assert!(replay(&ep, &cut).1, "motors off for a second should crash");
    }

    #[test]
    fn labels_are_independent_of_the_thread_count() {
        let cfg = small();
        let seeds = [1000, 1039];
        let run = |threads| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| {
                    label_episodes(
                        &Scenario::default(),
                        &seeds,
                        &cfg,
                        &Vec::new,
                        Certify::All,
                        &|_| {},
                    )
                })
        };
        assert_eq!(run(1), run(3));
    }

    fn sample_set() -> LabelSet {
        let f = |steps, floor| Flight {
            steps,
            survived: steps == 500,
            floor_clearance_px: floor,
            box_clearance_px: floor / 2.0,
        };
        let l = |seed, survivable, proof, best| Label {
            seed,
            survivable,
            proof,
            steps: 1234,
            best,
        };
        LabelSet::new(
            "default",
            vec!["search: restarts=1".into()],
            vec![
                l(1, true, Proof::Auto, f(500, 12.5)),
                l(2, false, Proof::Exhausted, f(61, 0.5)),
                l(
                    3,
                    true,
                    Proof::Policy("policies/expert.json".into()),
                    f(500, 3.0),
                ),
                l(4, true, Proof::Search, f(500, 9.5)),
                l(5, true, Proof::ObsAuto, f(500, 40.0)),
            ],
        )
    }

    #[test]
    fn csv_round_trip() {
        let s = sample_set();
        let back = LabelSet::parse(&s.to_csv(), "test").unwrap();
        assert_eq!(back, s);
        assert_eq!(back.unsurvivable(), vec![2]);
    }

    #[test]
    fn the_shipped_labels_are_written_back_byte_for_byte() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/results");
        let mut seen = 0;
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            let name = p.file_name().unwrap().to_string_lossy().into_owned();
            if !(name.starts_with("recoverable_") && name.ends_with(".csv")) {
                continue;
            }
            let text = std::fs::read_to_string(&p).unwrap();
            let set = LabelSet::parse(&text, &name).unwrap();
            assert!(
                set.to_csv() == text,
                "{name} is not written back as shipped"
            );
            seen += 1;
        }
        assert!(seen > 0, "no recoverable_*.csv in {}", dir.display());
    }

    #[test]
    fn corrupt_csv_is_refused_with_the_line() {
        let good = sample_set().to_csv();
        for (bad, want) in [
            (good.replace("1,true,auto", "1,maybe,auto"), "survivable"),
            (
                good.replace("2,false,exhausted", "2,false,auto"),
                "contradicts",
            ),
            (good.replace("4,true,search", "x,true,search"), "seed"),
            (good.replace(CSV_HEADER, "seed,label"), "header"),
            (good.replace("# scenario: default\n", ""), "scenario"),
            (good.replace(",12.50,", ",12.50,3,"), "7 fields"),
            (good.clone() + "1,true,auto,1,500,1.00,1.00\n", "twice"),
        ] {
            let e = LabelSet::parse(&bad, "f.csv").unwrap_err().to_string();
            assert!(e.starts_with("f.csv:") && e.contains(want), "{e}");
        }
    }

    #[test]
    fn excess_counts_failures_on_survivable_throws_only() {
        let s = sample_set();
        // 1 and 3 fail (survivable: excess), 2 fails (unsurvivable), 4
        // survives, 9 has no label.
        let e = excess(
            &[(1, true), (2, true), (3, true), (4, false), (9, true)],
            &s,
        );
        assert_eq!(e.labelled_episodes, 4);
        assert_eq!(e.survivable_episodes, 3);
        assert_eq!(e.excess_failures, 2);
        assert_eq!(e.excess_failure_rate, Some(0.5));
        assert_eq!(e.unsurvivable_seeds, vec![2]);
        assert_eq!(e.unlabelled_seeds, vec![9]);
        assert!(e.label_bugs.is_empty());
        // Surviving an episode labelled unsurvivable exposes a label bug.
        let e = excess(&[(2, false)], &s);
        assert_eq!(e.label_bugs, vec![2]);
        assert_eq!(e.excess_failure_rate, Some(0.0));
        assert_eq!(excess(&[(9, true)], &s).excess_failure_rate, None);
    }

    #[test]
    fn budget_checks() {
        assert!(SearchConfig::default().validate().is_ok());
        assert_eq!(SearchConfig::default().step_cap(), 3 * 100 * 504 * 180);
        for bad in [
            SearchConfig {
                horizon: 121,
                ..SearchConfig::default()
            },
            SearchConfig {
                elites: 0,
                ..SearchConfig::default()
            },
            SearchConfig {
                samples: 0,
                ..SearchConfig::default()
            },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
    }
}
