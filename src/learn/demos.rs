//! Expert demonstrations: state–action pairs for imitation learning.
//!
//! # Format `metafly-demos/1`
//!
//! JSON Lines. The first line is a header:
//!
//! ```json
//! {"format":"metafly-demos/1","obs_layout":"drone2d-obs/1",
//!  "action_mapping":"a in [-1,1]^2 -> u = a/2 + 0.5; [rear ...]",
//!  "source":"policies/expert.json on sitl/scenarios/default.toml","command":"metafly demos ..."}
//! ```
//!
//! Every further line is one pair: `{"episode":0,"t":0,"obs":[8 numbers],"a":[2 numbers],"done":false}`.
//! `obs` is the observation the expert acted on (built by
//! [`crate::sim::obs::observe`]), `a` the action it took in [-1, 1]², and
//! `done` marks the last pair of an episode that ended (failure or time
//! limit) — GAIL uses it to avoid rewarding episode ends.
//!
//! The reader also takes the reference `drone2d-expert-demo/1` files, whose
//! steps carry `obs_in` (the observation acted on) and `a`.
//!
//! # Generation
//!
//! [`generate`] flies a deterministic policy over consecutive episodes with
//! seeds `S, S+1, …` of a scenario (the same episodes `metafly eval --seed S`
//! scores) and streams one pair per step until `N` pairs are written; the
//! last episode may be cut short, and then its last pair has `done: false`.
//! For the paper's low-quality study two degradations act on the action
//! that is both executed and recorded (so the pairs stay consistent with the
//! states they lead to):
//!
//! * `epsilon` P: with probability P the action is replaced by one drawn
//!   uniformly from [-1, 1]²;
//! * `action_noise` σ: otherwise Gaussian noise N(0, σ²) is added to each
//!   component and the result is clipped to [-1, 1].
//!
//! Both draw from a ChaCha8 stream keyed by the first episode seed, so a
//! demo file is reproducible from its command line.

use std::io::{BufRead, BufWriter, Write};
use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::control::ObsPilot;
use crate::frames::ACTION_MAPPING;
use crate::policy::Policy;
use crate::sim::env::Env;
use crate::sim::params::{DynamicsParams, TaskParams};
use crate::sim::reference;
use crate::sim::scenario::Scenario;
use crate::sim::{Action, Obs, OBS_LAYOUT};

/// Format tag of the demo files this module writes.
pub const FORMAT: &str = "metafly-demos/1";

/// The header line.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DemoHeader {
    /// Must be [`FORMAT`].
    pub format: String,
    /// Must be [`OBS_LAYOUT`].
    pub obs_layout: String,
    /// Must be [`ACTION_MAPPING`].
    pub action_mapping: String,
    /// Who demonstrated (a policy file, the SITL's AUTO mode, a recording).
    #[serde(default)]
    pub source: String,
    /// The command line that made the file.
    #[serde(default)]
    pub command: String,
}

impl DemoHeader {
    /// A header for this build's layout and mapping.
    pub fn new(source: impl Into<String>, command: impl Into<String>) -> Self {
        DemoHeader {
            format: FORMAT.into(),
            obs_layout: OBS_LAYOUT.into(),
            action_mapping: ACTION_MAPPING.into(),
            source: source.into(),
            command: command.into(),
        }
    }
}

/// One state–action pair.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DemoPair {
    /// Episode index within the file.
    pub episode: u32,
    /// Step index within the episode.
    pub t: u32,
    /// Observation acted on.
    pub obs: Obs,
    /// Action taken, in [-1, 1]².
    pub a: Action,
    /// Last pair of an ended episode.
    #[serde(default)]
    pub done: bool,
}

/// A loaded demonstration set.
#[derive(Clone, Debug, PartialEq)]
pub struct Demos {
    /// The header (synthesised for reference files).
    pub header: DemoHeader,
    /// All pairs in file order.
    pub pairs: Vec<DemoPair>,
}

impl Demos {
    /// Number of distinct episodes.
    pub fn episodes(&self) -> usize {
        let mut n = 0;
        let mut last = None;
        for p in &self.pairs {
            if last != Some(p.episode) {
                n += 1;
                last = Some(p.episode);
            }
        }
        n
    }

    /// Keeps the first `n` pairs (whole file if shorter).
    pub fn truncate(&mut self, n: usize) {
        self.pairs.truncate(n);
    }
}

/// Errors reading or writing demonstrations; each names the file and, for
/// content errors, the line and field.
#[derive(Debug, thiserror::Error)]
pub enum DemoError {
    /// I/O failure; `source` says why (not repeated in the message, so a
    /// printed chain names it once).
    #[error("{path}")]
    Io {
        /// File.
        path: String,
        /// Cause.
        source: std::io::Error,
    },
    /// A line is malformed or inconsistent.
    #[error("{path}:{line}: field `{field}`: {message}")]
    Invalid {
        /// File.
        path: String,
        /// 1-based line.
        line: usize,
        /// Field path.
        field: String,
        /// What is wrong.
        message: String,
    },
    /// The file has no pairs.
    #[error("{path}: no demonstration pairs")]
    Empty {
        /// File.
        path: String,
    },
    /// A reference file failed to parse.
    #[error(transparent)]
    Reference(#[from] reference::ReferenceError),
}

fn invalid(path: &str, line: usize, field: &str, message: impl Into<String>) -> DemoError {
    DemoError::Invalid {
        path: path.into(),
        line,
        field: field.into(),
        message: message.into(),
    }
}

fn check_pair(p: &DemoPair, path: &str, line: usize) -> Result<(), DemoError> {
    for (i, v) in p.obs.iter().enumerate() {
        if !v.is_finite() || v.abs() > 1.0 {
            return Err(invalid(
                path,
                line,
                &format!("obs[{i}]"),
                format!("{v} is not a finite value in [-1, 1]"),
            ));
        }
    }
    for (i, v) in p.a.iter().enumerate() {
        if !v.is_finite() || v.abs() > 1.0 {
            return Err(invalid(
                path,
                line,
                &format!("a[{i}]"),
                format!("{v} is not a finite action in [-1, 1]"),
            ));
        }
    }
    Ok(())
}

fn parse_line<T: for<'de> Deserialize<'de>>(
    text: &str,
    path: &str,
    line: usize,
) -> Result<T, DemoError> {
    let de = &mut serde_json::Deserializer::from_str(text);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let field = e.path().to_string();
        let field = if field == "." {
            "(line)".to_string()
        } else {
            field
        };
        invalid(path, line, &field, e.into_inner().to_string())
    })
}

/// Reads a demo file: `metafly-demos/1`, or a reference
/// `drone2d-expert-demo/1` / `drone2d-reference-trajectory/1` file (plain or
/// gzipped), whose steps become pairs.
pub fn read(path: &Path) -> Result<Demos, DemoError> {
    let name = path.display().to_string();
    let io = |source| DemoError::Io {
        path: name.clone(),
        source,
    };
    let mut reader = reference::open_maybe_gz(path).map_err(io)?;
    let mut first = String::new();
    reader.read_line(&mut first).map_err(io)?;
    if first.trim().is_empty() {
        return Err(DemoError::Empty { path: name });
    }
    if first.contains("\"schema\"") {
        let mut text = first;
        reader.read_to_string(&mut text).map_err(io)?;
        return from_reference(reference::read_lines(text.as_bytes(), &name)?, &name);
    }
    let header: DemoHeader = parse_line(first.trim_end(), &name, 1)?;
    if header.format != FORMAT {
        return Err(invalid(
            &name,
            1,
            "format",
            format!("{:?} is not {FORMAT:?}", header.format),
        ));
    }
    if header.obs_layout != OBS_LAYOUT {
        return Err(invalid(
            &name,
            1,
            "obs_layout",
            format!(
                "{:?}, but this build uses {OBS_LAYOUT:?}",
                header.obs_layout
            ),
        ));
    }
    if header.action_mapping != ACTION_MAPPING {
        return Err(invalid(
            &name,
            1,
            "action_mapping",
            format!(
                "{:?}, but this build uses {ACTION_MAPPING:?}",
                header.action_mapping
            ),
        ));
    }
    let mut pairs = Vec::new();
    let mut buf = String::new();
    let mut line = 1;
    loop {
        buf.clear();
        let n = reader.read_line(&mut buf).map_err(|source| DemoError::Io {
            path: format!("{name}:{}", line + 1),
            source,
        })?;
        if n == 0 {
            break;
        }
        line += 1;
        if buf.trim().is_empty() {
            continue;
        }
        let p: DemoPair = parse_line(buf.trim_end(), &name, line)?;
        check_pair(&p, &name, line)?;
        pairs.push(p);
    }
    if pairs.is_empty() {
        return Err(DemoError::Empty { path: name });
    }
    Ok(Demos { header, pairs })
}

fn from_reference(eps: Vec<reference::RecordedEpisode>, name: &str) -> Result<Demos, DemoError> {
    let mut pairs = Vec::new();
    for (e, ep) in eps.iter().enumerate() {
        let mut prev = ep.init_obs;
        for (k, st) in ep.steps.iter().enumerate() {
            let obs = st.obs_in.unwrap_or(prev);
            let p = DemoPair {
                episode: e as u32,
                t: k as u32,
                obs,
                a: [st.a[0] as f32, st.a[1] as f32],
                done: st.done,
            };
            check_pair(&p, name, e + 1)?;
            pairs.push(p);
            prev = st.obs;
        }
    }
    let source = eps[0]
        .policy
        .clone()
        .unwrap_or_else(|| eps[0].schema.clone());
    Ok(Demos {
        header: DemoHeader::new(source, String::new()),
        pairs,
    })
}

/// Streams pairs to a temporary file beside `path` and renames it into
/// place on [`DemoWriter::finish`], so a crash or Ctrl-C never leaves a
/// half-written demo file under the final name.
pub struct DemoWriter {
    out: BufWriter<std::fs::File>,
    tmp: PathBuf,
    path: PathBuf,
    pairs: usize,
}

impl DemoWriter {
    /// Creates the temporary file and writes the header.
    pub fn create(path: &Path, header: &DemoHeader) -> Result<Self, DemoError> {
        let name = path.display().to_string();
        let io = |source| DemoError::Io {
            path: name.clone(),
            source,
        };
        let tmp = temp_path(path);
        let file = std::fs::File::create(&tmp).map_err(io)?;
        let mut w = DemoWriter {
            out: BufWriter::new(file),
            tmp,
            path: path.to_path_buf(),
            pairs: 0,
        };
        let line = serde_json::to_string(header).expect("header serialises");
        writeln!(w.out, "{line}").map_err(io)?;
        Ok(w)
    }

    /// Appends one pair.
    pub fn push(&mut self, p: &DemoPair) -> Result<(), DemoError> {
        let line = serde_json::to_string(p).expect("pair serialises");
        writeln!(self.out, "{line}").map_err(|source| DemoError::Io {
            path: self.tmp.display().to_string(),
            source,
        })?;
        self.pairs += 1;
        Ok(())
    }

    /// Pairs written so far.
    pub fn len(&self) -> usize {
        self.pairs
    }

    /// True before the first pair.
    pub fn is_empty(&self) -> bool {
        self.pairs == 0
    }

    /// Flushes, syncs and renames the file into place.
    pub fn finish(self) -> Result<PathBuf, DemoError> {
        let name = self.path.display().to_string();
        let io = |source| DemoError::Io {
            path: name.clone(),
            source,
        };
        let file = self.out.into_inner().map_err(|e| io(e.into_error()))?;
        file.sync_all().map_err(io)?;
        std::fs::rename(&self.tmp, &self.path).map_err(io)?;
        Ok(self.path)
    }
}

/// Salt of the degradation stream, apart from the env's own streams.
const DEGRADE_STREAM: u64 = 0x6465_6d6f_0000_0000;

/// What [`generate`] records and how it degrades the expert.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DemoGenConfig {
    /// Pairs to write.
    pub pairs: usize,
    /// Seed of the first episode; episode `k` uses `seed + k`.
    pub seed: u64,
    /// Standard deviation of the Gaussian noise added to each action
    /// component (action units; 0 = none).
    pub action_noise: f64,
    /// Probability of replacing an action by a uniform random one.
    pub epsilon: f64,
}

impl DemoGenConfig {
    /// Clean demonstrations: `pairs` pairs from episode `seed` on.
    pub fn clean(pairs: usize, seed: u64) -> Self {
        DemoGenConfig {
            pairs,
            seed,
            action_noise: 0.0,
            epsilon: 0.0,
        }
    }

    /// Checks the values are usable.
    pub fn validate(&self) -> Result<(), String> {
        if self.pairs == 0 {
            return Err("pairs must be positive".into());
        }
        if !(self.action_noise.is_finite() && self.action_noise >= 0.0) {
            return Err(format!(
                "action_noise must be finite and >= 0, got {}",
                self.action_noise
            ));
        }
        if !(0.0..=1.0).contains(&self.epsilon) {
            return Err(format!("epsilon must lie in [0, 1], got {}", self.epsilon));
        }
        Ok(())
    }
}

/// What a generation run flew.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct DemoGenSummary {
    /// Pairs written.
    pub pairs: usize,
    /// Episodes started.
    pub episodes: usize,
    /// Episodes flown to their end (failure or time limit).
    pub complete_episodes: usize,
    /// Mean env return of the complete episodes (of the executed, degraded
    /// actions; NaN if none completed).
    pub mean_return: f64,
    /// Failed fraction of the complete episodes.
    pub failure_rate: f64,
    /// Pairs whose action was replaced by a random one.
    pub random_actions: usize,
}

/// Who flies the demonstrations.
pub enum Demonstrator<'a> {
    /// A policy (the same one on every episode and task).
    Policy(&'a mut dyn Policy),
    /// The model-based AUTO controller, rebuilt for every episode on that
    /// episode's true parameters: what the SITL's AUTO mode flies when a
    /// recorder asks it for demonstrations of a task.
    Auto,
    /// The AUTO controller planning with these dynamics whatever the
    /// episode's are, on the episode's flight box and sensing: with the
    /// reference dynamics ([`nominal_dynamics`]) a model-based controller
    /// that was never told the vehicle changed, with identified ones
    /// ([`crate::control::identify`]) one that learnt it from a flight.
    AutoModel(DynamicsParams),
}

impl Demonstrator<'_> {
    /// The policy that flies an episode with parameters `params`; `slot`
    /// holds the AUTO controller built for it.
    pub fn for_episode<'s>(
        &'s mut self,
        params: &TaskParams,
        slot: &'s mut Option<ObsPilot>,
    ) -> &'s mut dyn Policy {
        match self {
            Demonstrator::Policy(p) => &mut **p,
            Demonstrator::Auto => slot.insert(ObsPilot::new(params)),
            Demonstrator::AutoModel(d) => slot.insert(ObsPilot::new(&with_dynamics(params, *d))),
        }
    }
}

/// The reference env's dynamics (mass, inertia, motors, lag, wind).
pub fn nominal_dynamics() -> DynamicsParams {
    TaskParams::default().dynamics
}

/// `params` with `dynamics` and everything else kept.
pub fn with_dynamics(params: &TaskParams, dynamics: DynamicsParams) -> TaskParams {
    TaskParams {
        dynamics,
        ..*params
    }
}

/// Flies `expert` on `scenario` as [`DemoGenConfig`] says and hands every
/// pair to `sink` (e.g. [`DemoWriter::push`]); stops at the first sink error.
pub fn generate<E>(
    expert: &mut Demonstrator<'_>,
    scenario: &Scenario,
    cfg: &DemoGenConfig,
    mut sink: impl FnMut(&DemoPair) -> Result<(), E>,
) -> Result<DemoGenSummary, E> {
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ DEGRADE_STREAM);
    let mut env = Env::new(scenario.params);
    let mut summary = DemoGenSummary::default();
    let (mut ret_sum, mut failures) = (0.0, 0usize);
    let mut written = 0;
    let mut episode = 0u32;
    while written < cfg.pairs {
        let seed = cfg.seed.wrapping_add(episode as u64);
        let mut obs = scenario.reset(&mut env, seed);
        let mut pilot = None;
        let policy = expert.for_episode(&scenario.episode_params(seed), &mut pilot);
        policy.reset();
        summary.episodes += 1;
        let mut ret = 0.0;
        let mut t = 0u32;
        loop {
            let mut a = policy.act(&obs);
            if cfg.epsilon > 0.0 && rng.random::<f64>() < cfg.epsilon {
                a = [rng.random_range(-1.0..=1.0), rng.random_range(-1.0..=1.0)];
                summary.random_actions += 1;
            } else if cfg.action_noise > 0.0 {
                for v in &mut a {
                    let z: f64 = rng.sample(StandardNormal);
                    *v = (*v as f64 + cfg.action_noise * z).clamp(-1.0, 1.0) as f32;
                }
            }
            let r = env.step(a);
            if t == 0 {
                // The throw step is not a control period (as in evaluation).
                policy.history_break();
            }
            ret += r.reward;
            sink(&DemoPair {
                episode,
                t,
                obs,
                a,
                done: r.done,
            })?;
            written += 1;
            t += 1;
            obs = r.obs;
            if r.done {
                summary.complete_episodes += 1;
                ret_sum += ret;
                failures += usize::from(r.failure.is_some());
                break;
            }
            if written == cfg.pairs {
                break;
            }
        }
        episode += 1;
    }
    summary.pairs = written;
    let n = summary.complete_episodes;
    summary.mean_return = if n == 0 { f64::NAN } else { ret_sum / n as f64 };
    summary.failure_rate = if n == 0 {
        f64::NAN
    } else {
        failures as f64 / n as f64
    };
    Ok(summary)
}

/// A hidden temporary name in the same directory (so rename is atomic).
pub fn temp_path(path: &Path) -> PathBuf {
    let file = path
        .file_name()
        .map(|f| f.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{file}.tmp-{}", std::process::id()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The chain as `metafly` prints it (`error: {:#}`) names the OS error
    /// once.
    #[test]
    fn a_missing_file_prints_its_cause_once() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("missing.jsonl");
        let cause = std::fs::File::open(&missing).unwrap_err().to_string();
        let e = read(&missing).unwrap_err();
        assert!(matches!(e, DemoError::Io { .. }), "{e}");
        let chain = format!("{:#}", anyhow::Error::new(e).context("--demos"));
        assert_eq!(chain.matches(&cause).count(), 1, "{chain}");
        assert!(chain.contains("missing.jsonl"), "{chain}");
    }

    fn pair(e: u32, t: u32) -> DemoPair {
        DemoPair {
            episode: e,
            t,
            obs: [0.1, -0.2, 0.0, 0.3, -0.5, 0.25, 0.0, 1.0],
            a: [0.5, -1.0],
            done: t == 2,
        }
    }

    #[test]
    fn round_trip_and_atomic_rename() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("d.jsonl");
        let mut w = DemoWriter::create(&path, &DemoHeader::new("test", "cmd")).unwrap();
        for e in 0..2 {
            for t in 0..3 {
                w.push(&pair(e, t)).unwrap();
            }
        }
        assert!(!path.exists(), "nothing under the final name before finish");
        w.finish().unwrap();
        let d = read(&path).unwrap();
        assert_eq!(d.pairs.len(), 6);
        assert_eq!(d.episodes(), 2);
        assert_eq!(d.pairs[4], pair(1, 1));
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    fn expert() -> crate::policy::MlpPolicy {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("policies/expert.json");
        crate::policy::PolicyFile::load(p).unwrap().policy()
    }

    #[test]
    fn generated_demos_round_trip_and_replay_the_episodes() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("g.jsonl");
        let scenario = Scenario::default();
        let cfg = DemoGenConfig::clean(1200, 1000);
        let mut w = DemoWriter::create(&path, &DemoHeader::new("expert", "test")).unwrap();
        let mut kept = Vec::new();
        let s = generate(
            &mut Demonstrator::Policy(&mut expert()),
            &scenario,
            &cfg,
            |p| {
                kept.push(*p);
                w.push(p)
            },
        )
        .unwrap();
        w.finish().unwrap();
        assert_eq!(s.pairs, 1200);
        let d = read(&path).unwrap();
        assert_eq!(d.pairs, kept, "reader returns exactly what was written");
        assert_eq!(d.episodes(), s.episodes);
        assert_eq!(
            d.pairs.iter().filter(|p| p.done).count(),
            s.complete_episodes
        );
        // Every pair is the expert's deterministic action on its observation,
        // and each episode starts at the reset observation of seed 1000 + k.
        let mut pol = expert();
        for p in &d.pairs {
            assert_eq!(pol.act(&p.obs), p.a);
            if p.t == 0 {
                let (_, o) = scenario.make_env(1000 + p.episode as u64);
                assert_eq!(p.obs, o);
            }
        }
        // Consecutive pairs of an episode chain through the env.
        let (mut env, _) = scenario.make_env(1000);
        for w in d.pairs.windows(2).take_while(|w| w[1].episode == 0) {
            assert_eq!(env.step(w[0].a).obs, w[1].obs);
        }
        assert!(s.random_actions == 0);
    }

    #[test]
    fn auto_demos_are_the_controller_on_each_episodes_true_dynamics() {
        let scenario = Scenario::shipped("heavy").unwrap();
        let cfg = DemoGenConfig::clean(3 * 500, 1000);
        let mut pairs = Vec::new();
        let s = generate(&mut Demonstrator::Auto, &scenario, &cfg, |p| {
            pairs.push(*p);
            Ok::<(), DemoError>(())
        })
        .unwrap();
        assert!(s.mean_return > 7000.0, "{s:?}");
        // Episode by episode, the actions are those of a fresh AUTO
        // controller built on the scenario's parameters.
        let mut pilot = None;
        for p in &pairs {
            if p.t == 0 {
                pilot = Some(ObsPilot::new(&scenario.params));
            }
            assert_eq!(pilot.as_mut().unwrap().act(&p.obs), p.a, "{p:?}");
        }
        // A policy built for the default dynamics would fly other actions.
        let mut other = ObsPilot::new(&Scenario::default().params);
        assert!(pairs.iter().take(100).any(|p| other.act(&p.obs) != p.a));
    }

    #[test]
    fn nominal_auto_plans_with_the_reference_dynamics_on_the_episodes_box() {
        let mut heavy = Scenario::shipped("heavy").unwrap();
        heavy.params.mdp.max_steps = 200;
        let cfg = DemoGenConfig::clean(2 * 200, 1000);
        let mut pairs = Vec::new();
        generate(
            &mut Demonstrator::AutoModel(nominal_dynamics()),
            &heavy,
            &cfg,
            |p| {
                pairs.push(*p);
                Ok::<(), DemoError>(())
            },
        )
        .unwrap();
        let nominal = with_dynamics(&heavy.params, nominal_dynamics());
        assert_eq!(nominal.dynamics, TaskParams::default().dynamics);
        assert_eq!(nominal.mdp, heavy.params.mdp);
        let mut pilot = None;
        for p in &pairs {
            if p.t == 0 {
                pilot = Some(ObsPilot::new(&nominal));
            }
            assert_eq!(pilot.as_mut().unwrap().act(&p.obs), p.a, "{p:?}");
        }
        // It is not the AUTO that knows the payload.
        let mut knowing = ObsPilot::new(&heavy.params);
        assert!(pairs.iter().take(100).any(|p| knowing.act(&p.obs) != p.a));
    }

    #[test]
    fn degraded_demos_score_lower() {
        let scenario = Scenario::default();
        let run = |noise: f64, eps: f64| {
            let cfg = DemoGenConfig {
                action_noise: noise,
                epsilon: eps,
                ..DemoGenConfig::clean(20 * 500, 1000)
            };
            let mut pairs = Vec::new();
            let s = generate(
                &mut Demonstrator::Policy(&mut expert()),
                &scenario,
                &cfg,
                |p| {
                    pairs.push(*p);
                    Ok::<(), DemoError>(())
                },
            )
            .unwrap();
            (s, pairs)
        };
        let (clean, clean_pairs) = run(0.0, 0.0);
        let (noisy, noisy_pairs) = run(0.5, 0.0);
        let (random, _) = run(0.0, 0.5);
        assert!(clean.mean_return > 7000.0, "{clean:?}");
        assert!(noisy.mean_return < clean.mean_return - 500.0, "{noisy:?}");
        assert!(random.mean_return < clean.mean_return - 500.0, "{random:?}");
        let frac = random.random_actions as f64 / random.pairs as f64;
        assert!((frac - 0.5).abs() < 0.05, "{frac}");
        // Degraded actions stay in the bounds and differ from the expert's.
        assert!(noisy_pairs
            .iter()
            .all(|p| p.a.iter().all(|v| v.abs() <= 1.0)));
        assert_ne!(clean_pairs[5].a, noisy_pairs[5].a);
        // Same command, same file.
        assert_eq!(run(0.5, 0.0).1, noisy_pairs);
        assert!(DemoGenConfig {
            epsilon: 1.5,
            ..DemoGenConfig::clean(1, 0)
        }
        .validate()
        .is_err());
        assert!(DemoGenConfig {
            action_noise: f64::NAN,
            ..DemoGenConfig::clean(1, 0)
        }
        .validate()
        .is_err());
    }

    #[test]
    fn reads_reference_expert_demos() {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/expert_demos.jsonl.gz");
        let d = read(&p).unwrap();
        assert_eq!(d.episodes(), 20);
        assert_eq!(d.pairs.len(), 18 * 500 + 33 + 26);
        assert_eq!(d.pairs[0].a, [1.0, -1.0]);
        assert!(d.pairs.iter().filter(|p| p.done).count() == 20);
    }

    fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn refusals_name_file_line_and_field() {
        let dir = tempfile::tempdir().unwrap();
        let header = serde_json::to_string(&DemoHeader::new("s", "c")).unwrap();
        let good = serde_json::to_string(&pair(0, 0)).unwrap();

        let e = read(&write(dir.path(), "empty.jsonl", "")).unwrap_err();
        assert!(matches!(e, DemoError::Empty { .. }), "{e}");
        let e = read(&write(dir.path(), "h.jsonl", &format!("{header}\n"))).unwrap_err();
        assert!(
            e.to_string().contains("h.jsonl: no demonstration pairs"),
            "{e}"
        );

        let bad_layout = header.replace(OBS_LAYOUT, "drone2d-obs/0");
        let e = read(&write(
            dir.path(),
            "l.jsonl",
            &format!("{bad_layout}\n{good}\n"),
        ))
        .unwrap_err()
        .to_string();
        assert!(e.contains("l.jsonl:1: field `obs_layout`"), "{e}");

        let bad_map = header.replace("u = a/2 + 0.5", "u = a");
        let e = read(&write(
            dir.path(),
            "m.jsonl",
            &format!("{bad_map}\n{good}\n"),
        ))
        .unwrap_err()
        .to_string();
        assert!(e.contains("m.jsonl:1: field `action_mapping`"), "{e}");

        let nan = good.replacen("0.1", "NaN", 1);
        let e = read(&write(
            dir.path(),
            "n.jsonl",
            &format!("{header}\n{good}\n{nan}\n"),
        ))
        .unwrap_err()
        .to_string();
        assert!(e.contains("n.jsonl:3:"), "{e}");

        let wide = good.replacen("\"a\":[0.5", "\"a\":[1.5", 1);
        let e = read(&write(
            dir.path(),
            "w.jsonl",
            &format!("{header}\n{wide}\n"),
        ))
        .unwrap_err()
        .to_string();
        assert!(e.contains("w.jsonl:2: field `a[0]`"), "{e}");

        let short = good.replacen(",0.0,1.0]", "]", 1);
        let e = read(&write(
            dir.path(),
            "s.jsonl",
            &format!("{header}\n{short}\n"),
        ))
        .unwrap_err()
        .to_string();
        assert!(e.contains("s.jsonl:2: field `obs`"), "{e}");

        let e = read(&dir.path().join("missing.jsonl"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing.jsonl"), "{e}");
    }
}
