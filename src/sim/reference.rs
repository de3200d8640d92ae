//! Reader and verifier for the recorded drone2d reference files
//! (`drone2d-reference-trajectory/1` and `drone2d-expert-demo/1`, JSON Lines,
//! optionally gzipped).
//!
//! [`verify`] replays every episode's recorded actions from its recorded
//! draws through [`Env`] and compares every recorded value; the thresholds
//! are the spec's recommended acceptance bounds.

use std::io::{BufRead, BufReader, Read};
use std::path::Path;

use serde::Deserialize;

use super::dynamics::Drone;
use super::env::{python_draws, Env};
use super::params::TaskParams;
use super::rng::EpisodeDraws;
use super::Obs;

/// A body state row `[x, y, θ, vx, vy, ω]`.
pub type Row = [f64; 6];
/// The three bodies' rows: frame, left motor, right motor.
pub type State3 = [Row; 3];

/// Episode parameters recorded in each line.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecordedParams {
    /// Episode length limit.
    pub n_steps: u32,
    /// Motor-off steps after the throw.
    pub n_fall_steps: u32,
    /// Whether the episode starts with a throw.
    pub initial_throw: bool,
    /// Physics step \[s\]; must be 1/60.
    pub dt: f64,
}

/// One recorded `step()` call.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecordedStep {
    /// Index of the call (0-based).
    pub t: u32,
    /// Actions passed (f32 values widened to f64).
    pub a: [f64; 2],
    /// Forces the env computed.
    #[serde(rename = "F")]
    pub forces: [f64; 2],
    /// State after the step.
    pub s: State3,
    /// Observation after the step.
    pub obs: Obs,
    /// Reward.
    pub r: f64,
    /// Done flag.
    pub done: bool,
    /// The observation the policy acted on (expert demos only).
    #[serde(default)]
    pub obs_in: Option<Obs>,
}

/// One recorded episode (one line of the file).
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecordedEpisode {
    /// Schema tag.
    pub schema: String,
    /// The Python `random.seed` of the episode.
    pub seed: u64,
    /// pymunk version of the recording.
    #[serde(default)]
    pub pymunk_version: Option<String>,
    /// Env parameters.
    pub params: RecordedParams,
    /// The eight draws.
    pub draws: EpisodeDraws,
    /// State after reset.
    pub init_state: State3,
    /// Observation returned by reset.
    pub init_obs: Obs,
    /// The 12 physics sub-states of the first step (trajectories only).
    #[serde(default)]
    pub first_step_substeps: Option<Vec<State3>>,
    /// Number of recorded steps.
    pub n: usize,
    /// `"time_limit"` or `"failure"`.
    pub end: String,
    /// Episode return (expert demos only).
    #[serde(default)]
    pub ret: Option<f64>,
    /// Policy description (expert demos only).
    #[serde(default)]
    pub policy: Option<String>,
    /// The steps.
    pub steps: Vec<RecordedStep>,
}

/// Schemas this reader accepts.
pub const SCHEMAS: [&str; 2] = ["drone2d-reference-trajectory/1", "drone2d-expert-demo/1"];

/// Errors reading a reference file.
#[derive(Debug, thiserror::Error)]
pub enum ReferenceError {
    /// The file could not be opened or read; `source` says why (not repeated
    /// in the message, so a printed chain names it once).
    #[error("{path}")]
    Io {
        /// File path.
        path: String,
        /// Cause.
        source: std::io::Error,
    },
    /// A line is not a valid episode; names the line and the field path.
    #[error("{path}:{line}: field `{field}`: {message}")]
    Parse {
        /// File path.
        path: String,
        /// 1-based line number.
        line: usize,
        /// Field path inside the episode object, e.g. `steps[3].s[0][2]`.
        field: String,
        /// What is wrong.
        message: String,
    },
    /// The file holds no episodes.
    #[error("{path}: no episodes")]
    Empty {
        /// File path.
        path: String,
    },
}

/// Opens a file, transparently gunzipping it when it starts with the gzip magic.
pub fn open_maybe_gz(path: &Path) -> std::io::Result<Box<dyn BufRead>> {
    let mut f = BufReader::new(std::fs::File::open(path)?);
    let magic = f.fill_buf()?;
    if magic.starts_with(&[0x1f, 0x8b]) {
        Ok(Box::new(BufReader::new(flate2::bufread::GzDecoder::new(f))))
    } else {
        Ok(Box::new(f))
    }
}

fn parse_error(path: &str, line: usize, field: String, message: String) -> ReferenceError {
    ReferenceError::Parse {
        path: path.to_string(),
        line,
        field: if field.is_empty() || field == "." {
            "(episode)".to_string()
        } else {
            field
        },
        message,
    }
}

/// Parses one line into an episode, validating what replay relies on.
pub fn parse_episode(
    text: &str,
    path: &str,
    line: usize,
) -> Result<RecordedEpisode, ReferenceError> {
    let de = &mut serde_json::Deserializer::from_str(text);
    let ep: RecordedEpisode = serde_path_to_error::deserialize(de).map_err(|e| {
        let field = e.path().to_string();
        parse_error(path, line, field, e.into_inner().to_string())
    })?;
    let bad =
        |field: &str, message: String| Err(parse_error(path, line, field.to_string(), message));
    if !SCHEMAS.contains(&ep.schema.as_str()) {
        return bad(
            "schema",
            format!(
                "unknown schema {:?}, expected one of {SCHEMAS:?}",
                ep.schema
            ),
        );
    }
    if ep.params.dt != super::dynamics::DT {
        return bad("params.dt", format!("{} is not 1/60", ep.params.dt));
    }
    if ep.params.n_steps == 0 {
        return bad("params.n_steps", "must be positive".into());
    }
    if ep.n != ep.steps.len() {
        return bad(
            "n",
            format!("says {} steps but {} are recorded", ep.n, ep.steps.len()),
        );
    }
    if ep.steps.is_empty() {
        return bad("steps", "no steps recorded".into());
    }
    if !matches!(ep.end.as_str(), "time_limit" | "failure") {
        return bad(
            "end",
            format!("{:?} is neither \"time_limit\" nor \"failure\"", ep.end),
        );
    }
    if let Some(sub) = &ep.first_step_substeps {
        let want = usize::from(ep.params.initial_throw) + ep.params.n_fall_steps as usize + 1;
        if sub.len() != want {
            return bad(
                "first_step_substeps",
                format!("{} sub-states, expected {want}", sub.len()),
            );
        }
    }
    for (k, s) in ep.steps.iter().enumerate() {
        if s.t as usize != k {
            return bad(
                &format!("steps[{k}].t"),
                format!("is {}, expected {k}", s.t),
            );
        }
        for (i, &a) in s.a.iter().enumerate() {
            if !a.is_finite() || (a as f32) as f64 != a {
                return bad(
                    &format!("steps[{k}].a[{i}]"),
                    format!("{a} is not a finite f32 value"),
                );
            }
        }
    }
    Ok(ep)
}

/// Reads every episode of a reference file (plain or gzipped JSON Lines).
pub fn read_file(path: &Path) -> Result<Vec<RecordedEpisode>, ReferenceError> {
    let name = path.display().to_string();
    let io = |source| ReferenceError::Io {
        path: name.clone(),
        source,
    };
    let reader = open_maybe_gz(path).map_err(io)?;
    read_lines(reader, &name)
}

/// Reads episodes from any JSON Lines reader; `name` labels errors.
pub fn read_lines(
    mut reader: impl BufRead,
    name: &str,
) -> Result<Vec<RecordedEpisode>, ReferenceError> {
    let mut out = Vec::new();
    let mut buf = String::new();
    let mut line = 0;
    loop {
        buf.clear();
        let n = reader
            .read_line(&mut buf)
            .map_err(|source| ReferenceError::Io {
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
        out.push(parse_episode(buf.trim_end(), name, line)?);
    }
    if out.is_empty() {
        return Err(ReferenceError::Empty {
            path: name.to_string(),
        });
    }
    Ok(out)
}

/// Quantities the verifier compares, in report order.
pub const QUANTITIES: [&str; 7] = [
    "position [px]",
    "velocity [px/s]",
    "angle [rad]",
    "angular velocity [rad/s]",
    "observation",
    "force",
    "reward",
];

/// Acceptance bound per quantity (the spec's recommended thresholds); forces
/// must match like positions.
pub const TOLERANCES: [f64; 7] = [1e-6, 1e-6, 1e-9, 1e-9, 1e-9, 1e-6, 1e-7];

/// Worst absolute deviations of one episode (or a whole file).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Deviations {
    /// Per [`QUANTITIES`] entry; NaN on our side counts as infinite.
    pub worst: [f64; 7],
    /// Steps whose done flag differed.
    pub done_mismatches: usize,
    /// Whether the replayed episode ended at the recorded length.
    pub length_ok: bool,
}

impl Deviations {
    fn note(&mut self, q: usize, ours: f64, theirs: f64) {
        let d = (ours - theirs).abs();
        let d = if d.is_nan() { f64::INFINITY } else { d };
        if d > self.worst[q] {
            self.worst[q] = d;
        }
    }

    fn note_state(&mut self, ours: &State3, theirs: &State3) {
        for (o, t) in ours.iter().zip(theirs) {
            for i in 0..6 {
                let q = match i {
                    0 | 1 => 0,
                    2 => 2,
                    3 | 4 => 1,
                    _ => 3,
                };
                self.note(q, o[i], t[i]);
            }
        }
    }

    fn note_obs(&mut self, ours: &Obs, theirs: &Obs) {
        for (o, t) in ours.iter().zip(theirs) {
            self.note(4, *o, *t);
        }
    }

    /// True when every quantity is within [`TOLERANCES`], every done flag
    /// matches and the length matches.
    pub fn pass(&self) -> bool {
        self.worst.iter().zip(TOLERANCES).all(|(w, t)| *w <= t)
            && self.done_mismatches == 0
            && self.length_ok
    }

    fn merge(&mut self, other: &Deviations) {
        for (a, b) in self.worst.iter_mut().zip(other.worst) {
            *a = a.max(b);
        }
        self.done_mismatches += other.done_mismatches;
        self.length_ok &= other.length_ok;
    }
}

/// The verification of one episode.
#[derive(Clone, Debug)]
pub struct EpisodeCheck {
    /// Episode seed.
    pub seed: u64,
    /// Worst deviations.
    pub dev: Deviations,
    /// Whether MT19937 seeded with `seed` reproduces the recorded draws exactly.
    pub draws_from_seed: bool,
    /// Whether the first-step sub-states were recorded and compared.
    pub substeps_checked: bool,
}

/// The task parameters a recorded episode was run with.
pub fn episode_params(ep: &RecordedEpisode) -> TaskParams {
    let mut p = TaskParams::default();
    p.mdp.max_steps = ep.params.n_steps;
    p.mdp.fall_steps = ep.params.n_fall_steps;
    p.mdp.initial_throw = ep.params.initial_throw;
    p
}

fn rows(d: &Drone) -> State3 {
    d.rows()
}

/// Replays one episode and measures its deviations.
pub fn check_episode(ep: &RecordedEpisode) -> EpisodeCheck {
    let params = episode_params(ep);
    let mut env = Env::new(params);
    let mut dev = Deviations {
        length_ok: true,
        ..Default::default()
    };
    let init_obs = env.reset_with(params, ep.draws, ep.seed);
    dev.note_state(&rows(env.drone()), &ep.init_state);
    dev.note_obs(&init_obs, &ep.init_obs);
    let mut prev_obs = init_obs;
    let mut substeps: Vec<State3> = Vec::with_capacity(16);
    let mut ended_at = None;
    for (k, st) in ep.steps.iter().enumerate() {
        if let Some(o) = &st.obs_in {
            dev.note_obs(&prev_obs, o);
        }
        let a = [st.a[0] as f32, st.a[1] as f32];
        let r = if k == 0 {
            env.step_observed(a, |d| substeps.push(rows(d)))
        } else {
            env.step(a)
        };
        dev.note_state(&rows(env.drone()), &st.s);
        dev.note_obs(&r.obs, &st.obs);
        dev.note(5, r.forces[0], st.forces[0]);
        dev.note(5, r.forces[1], st.forces[1]);
        dev.note(6, r.reward, st.r);
        if r.done != st.done {
            dev.done_mismatches += 1;
        }
        prev_obs = r.obs;
        if r.done && ended_at.is_none() {
            ended_at = Some(k + 1);
        }
    }
    if ended_at != Some(ep.steps.len()) {
        dev.length_ok = false;
    }
    let substeps_checked = match &ep.first_step_substeps {
        Some(rec) => {
            if rec.len() == substeps.len() {
                for (o, t) in substeps.iter().zip(rec) {
                    dev.note_state(o, t);
                }
            } else {
                dev.length_ok = false;
            }
            true
        }
        None => false,
    };
    EpisodeCheck {
        seed: ep.seed,
        dev,
        draws_from_seed: python_draws(ep.seed, &params.mdp) == ep.draws,
        substeps_checked,
    }
}

/// The verification of a whole file.
#[derive(Clone, Debug)]
pub struct Report {
    /// Per episode, in file order.
    pub episodes: Vec<EpisodeCheck>,
    /// Worst over all episodes.
    pub total: Deviations,
}

impl Report {
    /// Episodes within every tolerance.
    pub fn passed(&self) -> usize {
        self.episodes.iter().filter(|e| e.dev.pass()).count()
    }

    /// Renders the report: worst deviation per quantity against its bound,
    /// then one line per failing episode, then `verified N/N episodes`.
    pub fn render(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let _ = writeln!(s, "{:<26} {:>12} {:>10}", "quantity", "worst |Δ|", "bound");
        for ((q, w), t) in QUANTITIES.iter().zip(self.total.worst).zip(TOLERANCES) {
            let flag = if w <= t { "" } else { "  FAIL" };
            let _ = writeln!(s, "{q:<26} {w:>12.3e} {t:>10.0e}{flag}");
        }
        let _ = writeln!(
            s,
            "{:<26} {:>12}",
            "done flag mismatches", self.total.done_mismatches
        );
        let lengths = self.episodes.iter().filter(|e| e.dev.length_ok).count();
        let _ = writeln!(
            s,
            "{:<26} {:>12}",
            "lengths matching",
            format!("{lengths}/{}", self.episodes.len())
        );
        let sub = self.episodes.iter().filter(|e| e.substeps_checked).count();
        let _ = writeln!(
            s,
            "{:<26} {:>12}",
            "first-step sub-states",
            format!("{sub}/{}", self.episodes.len())
        );
        let mt = self.episodes.iter().filter(|e| e.draws_from_seed).count();
        let _ = writeln!(
            s,
            "{:<26} {:>12}",
            "MT19937 draws from seed",
            format!("{mt}/{}", self.episodes.len())
        );
        for e in self.episodes.iter().filter(|e| !e.dev.pass()) {
            let _ = writeln!(s, "episode seed {} FAILED: {:?}", e.seed, e.dev);
        }
        let _ = write!(
            s,
            "verified {}/{} episodes",
            self.passed(),
            self.episodes.len()
        );
        s
    }
}

/// Replays every episode of `episodes`.
pub fn verify(episodes: &[RecordedEpisode]) -> Report {
    let checks: Vec<EpisodeCheck> = episodes.iter().map(check_episode).collect();
    let mut total = Deviations {
        length_ok: true,
        ..Default::default()
    };
    for c in &checks {
        total.merge(&c.dev);
    }
    Report {
        episodes: checks,
        total,
    }
}

/// Reads all of `r` into a string (for small test inputs).
pub fn read_to_string(mut r: impl Read) -> std::io::Result<String> {
    let mut s = String::new();
    r.read_to_string(&mut s)?;
    Ok(s)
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
        let e = read_file(&missing).unwrap_err();
        assert!(matches!(e, ReferenceError::Io { .. }), "{e}");
        let chain = format!(
            "{:#}",
            anyhow::Error::new(e).context("reading the reference file")
        );
        assert_eq!(chain.matches(&cause).count(), 1, "{chain}");
        assert!(chain.contains("missing.jsonl"), "{chain}");
    }

    fn fixture(name: &str) -> Vec<RecordedEpisode> {
        let p = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures")
            .join(name);
        read_file(&p).unwrap()
    }

    #[test]
    fn trajectories_replay_bit_exact() {
        let eps = fixture("trajectories.jsonl.gz");
        let rep = verify(&eps);
        assert_eq!(rep.passed(), eps.len(), "{}", rep.render());
        // The port is exact, not merely within tolerance.
        assert_eq!(rep.total.worst, [0.0; 7], "{}", rep.render());
        assert!(rep.episodes.iter().all(|e| e.substeps_checked));
    }

    #[test]
    fn expert_demos_replay_bit_exact() {
        let eps = fixture("expert_demos.jsonl.gz");
        let rep = verify(&eps);
        assert_eq!(rep.passed(), eps.len(), "{}", rep.render());
        assert_eq!(rep.total.worst, [0.0; 7], "{}", rep.render());
    }

    #[test]
    fn mt19937_reproduces_every_recorded_draw() {
        for name in ["trajectories.jsonl.gz", "expert_demos.jsonl.gz"] {
            for ep in fixture(name) {
                assert_eq!(
                    python_draws(ep.seed, &episode_params(&ep).mdp),
                    ep.draws,
                    "seed {}",
                    ep.seed
                );
            }
        }
    }

    #[test]
    fn fixtures_cover_every_failure_kind() {
        use crate::sim::obs::{failure, Failure};
        let mut kinds = std::collections::HashSet::new();
        let mut walls = std::collections::HashSet::new();
        for name in ["trajectories.jsonl.gz", "expert_demos.jsonl.gz"] {
            for ep in fixture(name) {
                let last = ep.steps.last().unwrap();
                if let Some(f) = failure(&last.obs) {
                    kinds.insert(format!("{f:?}"));
                    if f == Failure::OutOfBox || f == Failure::Ground {
                        let o = last.obs;
                        walls.insert((o[6] as i32, o[7] as i32));
                    }
                }
            }
        }
        assert!(
            kinds.contains("Tilt") && kinds.contains("Ground") && kinds.contains("OutOfBox"),
            "{kinds:?}"
        );
        assert!(walls.len() >= 4, "exits through all four walls: {walls:?}");
    }

    #[test]
    fn a_corrupted_value_is_detected() {
        let mut eps = fixture("trajectories.jsonl.gz");
        eps.truncate(1);
        eps[0].steps[100].s[1][0] += 1e-5;
        let rep = verify(&eps);
        assert_eq!(rep.passed(), 0);
        assert!(rep.total.worst[0] >= 1e-5 * 0.99);
        assert!(rep.render().ends_with("verified 0/1 episodes"));
    }

    #[test]
    fn malformed_lines_name_line_and_field() {
        let good = read_to_string(
            open_maybe_gz(
                &Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/trajectories.jsonl.gz"),
            )
            .unwrap(),
        )
        .unwrap();
        let first = good.lines().next().unwrap();
        // Truncated second line.
        let text = format!("{first}\n{}\n", &first[..first.len() / 2]);
        let e = read_lines(text.as_bytes(), "f.jsonl")
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("f.jsonl:2:"), "{e}");
        // A wrong type deep inside.
        let bad = first.replacen("\"r\":", "\"r\":\"x\",\"_r\":", 1);
        let e = read_lines(bad.as_bytes(), "f.jsonl")
            .unwrap_err()
            .to_string();
        assert!(e.contains("f.jsonl:1:") && e.contains("steps[0].r"), "{e}");
        // A missing field.
        let bad = first.replacen("\"init_obs\"", "\"init_obz\"", 1);
        let e = read_lines(bad.as_bytes(), "f.jsonl")
            .unwrap_err()
            .to_string();
        assert!(e.contains("init_ob"), "{e}");
        // Not JSON at all, and empty.
        assert!(read_lines(&b"garbage\n"[..], "g")
            .unwrap_err()
            .to_string()
            .starts_with("g:1:"));
        assert!(matches!(
            read_lines(&b"\n"[..], "e"),
            Err(ReferenceError::Empty { .. })
        ));
    }
}
