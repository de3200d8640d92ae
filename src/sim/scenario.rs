//! Scenarios: named task distributions read from TOML files
//! (`sitl/scenarios/*.toml`), and the per-episode task they give a seed.
//!
//! A scenario file holds `name`, `description`, the `[dynamics]`, `[mdp]` and
//! `[sensing]` tables (1:1 the fields of [`TaskParams`], env units, missing
//! keys take the reference defaults) and an optional `[randomize]` table of
//! `[lo, hi]` ranges that replace single dynamics/sensing values by a fresh
//! uniform sample every episode. Unknown keys and out-of-range values are
//! refused with the file and key named; `docs/sim.md` lists every key.
//!
//! Reproducibility: everything an episode depends on follows from its seed.
//! The start, target and throw come from MT19937 seeded like Python's
//! `random.seed(seed)` (so a default-scenario episode is the reference env's
//! episode for that seed); the randomised parameters come from a separate
//! ChaCha8 stream seeded from the same seed, so randomising does not shift
//! the Python-compatible draws.

use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::env::{python_draws, Env};
use super::params::{DynamicsParams, InvalidParam, MdpParams, SensingParams, TaskParams};
use super::Obs;

/// Why a scenario could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// The file could not be read.
    #[error("cannot read scenario file {path}: {err}")]
    Io {
        /// The path as given.
        path: String,
        /// The OS error.
        err: std::io::Error,
    },
    /// Not TOML, or not the scenario schema (unknown key, wrong type, missing `name`).
    #[error("{origin}: {message}")]
    Parse {
        /// File path or other origin label.
        origin: String,
        /// Location and parser message (names the key).
        message: String,
    },
    /// A value outside its accepted range.
    #[error("{origin}: {err}")]
    Invalid {
        /// File path or other origin label.
        origin: String,
        /// The refused key and value.
        err: InvalidParam,
    },
    /// No shipped scenario has this name.
    #[error("no shipped scenario named {name:?} (shipped: {known})")]
    UnknownShipped {
        /// The requested name.
        name: String,
        /// The shipped names, comma-separated.
        known: String,
    },
}

/// Per-episode uniform ranges `[lo, hi]` [env units]. A present range
/// replaces the corresponding fixed value of the scenario every episode.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Randomize {
    /// Range of `dynamics.mass_scale`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mass_scale: Option<[f64; 2]>,
    /// Range of `dynamics.inertia_scale`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub inertia_scale: Option<[f64; 2]>,
    /// Range of `dynamics.motor_gain[0]` (rear / left motor).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rear_motor_gain: Option<[f64; 2]>,
    /// Range of `dynamics.motor_gain[1]` (front / right motor).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub front_motor_gain: Option<[f64; 2]>,
    /// Range of `dynamics.motor_lag_s` \[s\].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub motor_lag_s: Option<[f64; 2]>,
    /// Range of `dynamics.wind[0]` (x, right) [env force units].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wind_x: Option<[f64; 2]>,
    /// Range of `dynamics.wind[1]` (y, up) [env force units].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wind_y: Option<[f64; 2]>,
    /// Range of `sensing.obs_noise_std`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub obs_noise_std: Option<[f64; 2]>,
    /// Keep only draws that can hover with margin: a draw in which either
    /// motor needs more than this fraction of its full thrust to hold the
    /// drone's weight against the vertical wind
    /// ([`TaskParams::hover_command`]) is drawn again. Independent ranges
    /// wide enough for every scenario also combine into drones that can
    /// barely lift themselves (mass × 1.45 on a 0.65 motor), which no
    /// controller recovers from a throw; this removes those corners without
    /// narrowing any range.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_hover_command: Option<f64>,
}

/// Draws tried for [`Randomize::max_hover_command`] before the last one is
/// kept (validation makes the centre of the ranges feasible, so this is
/// never reached in practice).
const HOVER_REDRAWS: usize = 1000;

/// ChaCha stream number of the parameter draws ("scen"); the env's sensing
/// noise uses stream 0 of a differently keyed generator.
const PARAM_STREAM: u64 = 0x7363_656e;

impl Randomize {
    /// True when no range is set.
    pub fn is_empty(&self) -> bool {
        *self == Randomize::default()
    }

    /// The ranges in their fixed sampling order, each with its key and a
    /// setter writing a value into [`TaskParams`].
    #[allow(clippy::type_complexity)]
    fn entries(&self) -> [(&'static str, Option<[f64; 2]>, fn(&mut TaskParams, f64)); 8] {
        [
            ("randomize.mass_scale", self.mass_scale, |p, v| {
                p.dynamics.mass_scale = v
            }),
            ("randomize.inertia_scale", self.inertia_scale, |p, v| {
                p.dynamics.inertia_scale = v
            }),
            ("randomize.rear_motor_gain", self.rear_motor_gain, |p, v| {
                p.dynamics.motor_gain[0] = v
            }),
            (
                "randomize.front_motor_gain",
                self.front_motor_gain,
                |p, v| p.dynamics.motor_gain[1] = v,
            ),
            ("randomize.motor_lag_s", self.motor_lag_s, |p, v| {
                p.dynamics.motor_lag_s = v
            }),
            ("randomize.wind_x", self.wind_x, |p, v| {
                p.dynamics.wind[0] = v
            }),
            ("randomize.wind_y", self.wind_y, |p, v| {
                p.dynamics.wind[1] = v
            }),
            ("randomize.obs_noise_std", self.obs_noise_std, |p, v| {
                p.sensing.obs_noise_std = v
            }),
        ]
    }

    /// Every range is ordered and both its ends are valid values of the key
    /// it randomises (checked on top of `base`).
    fn validate(&self, base: &TaskParams) -> Result<(), InvalidParam> {
        if let Some(c) = self.max_hover_command {
            let mut centre = *base;
            for (_, range, set) in self.entries() {
                if let Some([lo, hi]) = range {
                    set(&mut centre, 0.5 * (lo + hi));
                }
            }
            let need = centre.hover_command();
            if !(c > 0.0 && c <= 1.0) || need[0].max(need[1]) > c {
                return Err(InvalidParam {
                    key: "randomize.max_hover_command".into(),
                    value: format!("{c}"),
                    reason: format!(
                        "must lie in (0, 1] and admit the centre of the ranges, which needs {:.3}",
                        need[0].max(need[1])
                    ),
                });
            }
        }
        for (key, range, set) in self.entries() {
            let Some(r) = range else { continue };
            if !(r[0].is_finite() && r[1].is_finite()) || r[0] > r[1] {
                return Err(InvalidParam {
                    key: key.to_string(),
                    value: format!("{r:?}"),
                    reason: "must be a finite [lo, hi] with lo <= hi".into(),
                });
            }
            for end in r {
                let mut p = *base;
                set(&mut p, end);
                p.validate().map_err(|e| InvalidParam {
                    key: key.to_string(),
                    value: format!("{r:?}"),
                    reason: format!("end {end} is refused: {}", e.reason),
                })?;
            }
        }
        Ok(())
    }

    /// Writes one sample of every present range into `p`. One uniform is
    /// drawn per entry whether or not it is present, so adding a range
    /// never changes the samples of the others.
    fn apply(&self, seed: u64, p: &mut TaskParams) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(PARAM_STREAM);
        let base = *p;
        for _ in 0..HOVER_REDRAWS {
            *p = base;
            for (_, range, set) in self.entries() {
                let u: f64 = rng.random();
                if let Some([lo, hi]) = range {
                    set(p, lo + (hi - lo) * u);
                }
            }
            let need = p.hover_command();
            if self
                .max_hover_command
                .is_none_or(|c| need[0].max(need[1]) <= c)
            {
                return;
            }
        }
    }
}

/// The on-disk schema.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ScenarioFile {
    name: String,
    description: String,
    #[serde(default)]
    dynamics: DynamicsParams,
    #[serde(default)]
    mdp: MdpParams,
    #[serde(default)]
    sensing: SensingParams,
    #[serde(default, skip_serializing_if = "Randomize::is_empty")]
    randomize: Randomize,
}

/// A validated task distribution.
#[derive(Clone, Debug, PartialEq)]
pub struct Scenario {
    /// Short name (`default`, `heavy`, ...).
    pub name: String,
    /// One-line human description.
    pub description: String,
    /// The fixed parameters (before randomisation).
    pub params: TaskParams,
    /// Per-episode ranges (empty for a fixed task).
    pub randomize: Randomize,
}

/// The scenario files shipped in `sitl/scenarios/`, compiled in, as (name, TOML).
pub const SHIPPED: [(&str, &str); 8] = [
    ("default", include_str!("../../sitl/scenarios/default.toml")),
    ("heavy", include_str!("../../sitl/scenarios/heavy.toml")),
    (
        "weak-rear-motor",
        include_str!("../../sitl/scenarios/weak-rear-motor.toml"),
    ),
    ("windy", include_str!("../../sitl/scenarios/windy.toml")),
    ("laggy", include_str!("../../sitl/scenarios/laggy.toml")),
    (
        "randomized",
        include_str!("../../sitl/scenarios/randomized.toml"),
    ),
    (
        "very-heavy",
        include_str!("../../sitl/scenarios/very-heavy.toml"),
    ),
    (
        "very-laggy",
        include_str!("../../sitl/scenarios/very-laggy.toml"),
    ),
];

impl Default for Scenario {
    /// The reference env: default parameters, nothing randomised.
    fn default() -> Self {
        Scenario::fixed(
            "default",
            "the reference drone2d env",
            TaskParams::default(),
        )
    }
}

impl Scenario {
    /// A scenario with fixed parameters (not validated; see [`Scenario::validate`]).
    pub fn fixed(name: &str, description: &str, params: TaskParams) -> Self {
        Scenario {
            name: name.to_string(),
            description: description.to_string(),
            params,
            randomize: Randomize::default(),
        }
    }

    /// Reads and validates a scenario file.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, ScenarioError> {
        let path = path.as_ref();
        let origin = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|err| ScenarioError::Io {
            path: origin.clone(),
            err,
        })?;
        Self::from_toml_str(&text, &origin)
    }

    /// Parses and validates scenario TOML; `origin` (usually the path) is
    /// put in front of every error message.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ScenarioError> {
        let file: ScenarioFile = toml::from_str(text).map_err(|e| ScenarioError::Parse {
            origin: origin.to_string(),
            message: describe_toml_error(text, &e),
        })?;
        let s = Scenario {
            name: file.name,
            description: file.description,
            params: TaskParams {
                dynamics: file.dynamics,
                mdp: file.mdp,
                sensing: file.sensing,
            },
            randomize: file.randomize,
        };
        s.validate().map_err(|err| ScenarioError::Invalid {
            origin: origin.to_string(),
            err,
        })?;
        Ok(s)
    }

    /// A scenario shipped in `sitl/scenarios/` (compiled in), by name.
    pub fn shipped(name: &str) -> Result<Self, ScenarioError> {
        let Some((_, text)) = SHIPPED.iter().find(|(n, _)| *n == name) else {
            return Err(ScenarioError::UnknownShipped {
                name: name.to_string(),
                known: SHIPPED.map(|(n, _)| n).join(", "),
            });
        };
        Self::from_toml_str(text, &format!("sitl/scenarios/{name}.toml"))
    }

    /// Checks the name, the fixed parameters and the ranges.
    pub fn validate(&self) -> Result<(), InvalidParam> {
        if self.name.trim().is_empty() {
            return Err(InvalidParam {
                key: "name".into(),
                value: format!("{:?}", self.name),
                reason: "must not be empty".into(),
            });
        }
        self.params.validate()?;
        self.randomize.validate(&self.params)
    }

    /// True when some parameter is drawn per episode.
    pub fn is_randomized(&self) -> bool {
        !self.randomize.is_empty()
    }

    /// The task of the episode with this seed: the fixed parameters with
    /// every randomised one replaced by its sample from the ChaCha8 stream
    /// of `seed` (deterministic; a fixed scenario ignores the seed).
    pub fn episode_params(&self, seed: u64) -> TaskParams {
        let mut p = self.params;
        if self.is_randomized() {
            self.randomize.apply(seed, &mut p);
        }
        p
    }

    /// Starts episode `seed` of this scenario in `env`: its parameters, the
    /// draws Python's `random.seed(seed)` gives, and `seed` for the sensing
    /// noise. Returns the initial observation.
    pub fn reset(&self, env: &mut Env, seed: u64) -> Obs {
        let p = self.episode_params(seed);
        env.reset_with(p, python_draws(seed, &p.mdp), seed)
    }

    /// A new env already reset to episode `seed`.
    pub fn make_env(&self, seed: u64) -> (Env, Obs) {
        let mut env = Env::new(self.params);
        let o = self.reset(&mut env, seed);
        (env, o)
    }

    /// The scenario as TOML in the file format (every key written out), for
    /// logs and run records; [`Scenario::from_toml_str`] reads it back equal.
    pub fn to_toml_string(&self) -> String {
        let file = ScenarioFile {
            name: self.name.clone(),
            description: self.description.clone(),
            dynamics: self.params.dynamics,
            mdp: self.params.mdp,
            sensing: self.params.sensing,
            randomize: self.randomize,
        };
        // Plain structs of numbers, strings and arrays always serialise.
        toml::to_string(&file).unwrap_or_default()
    }
}

/// One-line message with line, column and enclosing table of a TOML error.
fn describe_toml_error(text: &str, e: &toml::de::Error) -> String {
    let msg = e.message().trim();
    let Some(span) = e.span() else {
        return msg.to_string();
    };
    let start = span.start.min(text.len());
    let before = &text[..start];
    let line = before.matches('\n').count() + 1;
    let line_start = before.rfind('\n').map_or(0, |i| i + 1);
    let col = start - line_start + 1;
    let line_text = text[line_start..].lines().next().unwrap_or("").trim();
    let table = before
        .lines()
        .rev()
        .map(str::trim)
        .find(|l| l.starts_with('['))
        .map(|l| format!(" in {}", l.split('#').next().unwrap_or(l).trim()))
        .unwrap_or_default();
    format!("line {line}, column {col}{table} (`{line_text}`): {msg}")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::env::Phase;

    fn all_shipped() -> Vec<Scenario> {
        SHIPPED
            .iter()
            .map(|(n, _)| Scenario::shipped(n).unwrap_or_else(|e| panic!("{e}")))
            .collect()
    }

    #[test]
    fn shipped_scenarios_load_and_are_named_after_their_file() {
        for (s, (file_name, _)) in all_shipped().iter().zip(SHIPPED) {
            assert_eq!(s.name, file_name);
            assert!(!s.description.is_empty());
            s.validate().unwrap();
        }
    }

    #[test]
    fn shipped_files_on_disk_match_the_compiled_in_copies() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("sitl/scenarios");
        let mut on_disk = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                let s = Scenario::load(&path).unwrap_or_else(|e| panic!("{e}"));
                assert_eq!(s, Scenario::shipped(&s.name).unwrap(), "{}", path.display());
                on_disk += 1;
            }
        }
        assert_eq!(on_disk, SHIPPED.len());
    }

    #[test]
    fn default_scenario_is_the_reference_env() {
        let s = Scenario::shipped("default").unwrap();
        assert_eq!(s.params, TaskParams::default());
        assert!(!s.is_randomized());
        assert_eq!(s.episode_params(7), TaskParams::default());
        // Episode `seed` is the reference env after Python's random.seed(seed).
        let mut a = Env::new(TaskParams::default());
        let mut b = Env::new(TaskParams::default());
        assert_eq!(s.reset(&mut a, 3), b.reset_seeded(3));
        for t in 0..50 {
            let act = [(t as f32 * 0.1).sin(), (t as f32 * 0.07).cos()];
            assert_eq!(a.step(act), b.step(act));
        }
    }

    #[test]
    fn unknown_key_is_refused_naming_key_and_file() {
        let text = "name = \"x\"\ndescription = \"y\"\n[dynamics]\nmas_scale = 1.3\n";
        let e = Scenario::from_toml_str(text, "dir/typo.toml").unwrap_err();
        let m = e.to_string();
        assert!(matches!(e, ScenarioError::Parse { .. }), "{m}");
        assert!(m.contains("dir/typo.toml"), "{m}");
        assert!(m.contains("mas_scale"), "{m}");
        assert!(m.contains("[dynamics]"), "{m}");
        assert!(m.contains("line 4"), "{m}");

        let top = "name = \"x\"\ndescription = \"y\"\ncolour = 3\n";
        let m = Scenario::from_toml_str(top, "t.toml")
            .unwrap_err()
            .to_string();
        assert!(m.contains("colour") && m.contains("t.toml"), "{m}");

        let rnd = "name = \"x\"\ndescription = \"y\"\n[randomize]\nmass = [1.0, 1.2]\n";
        let m = Scenario::from_toml_str(rnd, "r.toml")
            .unwrap_err()
            .to_string();
        assert!(m.contains("mass") && m.contains("[randomize]"), "{m}");

        let table = "name = \"x\"\ndescription = \"y\"\n[dynamic]\n";
        let m = Scenario::from_toml_str(table, "d.toml")
            .unwrap_err()
            .to_string();
        assert!(m.contains("dynamic"), "{m}");
    }

    #[test]
    fn a_hover_margin_redraws_only_the_draws_that_break_it() {
        let ranges = "name = \"w\"\ndescription = \"y\"\n[randomize]\n\
                      mass_scale = [0.7, 1.45]\nrear_motor_gain = [0.65, 1.15]\n";
        let free = Scenario::from_toml_str(ranges, "w.toml").unwrap();
        let kept =
            Scenario::from_toml_str(&format!("{ranges}max_hover_command = 0.75\n"), "w.toml")
                .unwrap();
        assert_eq!(TaskParams::default().hover_command(), [0.5, 0.5]);
        let (mut same, mut broke) = (0, 0);
        for seed in 0..400 {
            let (f, k) = (free.episode_params(seed), kept.episode_params(seed));
            let need = |p: &TaskParams| p.hover_command()[0].max(p.hover_command()[1]);
            assert!(need(&k) <= 0.75, "seed {seed}: {}", need(&k));
            if need(&f) <= 0.75 {
                // A feasible first draw is kept as it is.
                assert_eq!(f, k);
                same += 1;
            } else {
                broke += 1;
            }
        }
        assert!(same > 200 && broke > 10, "{same} kept, {broke} redrawn");
    }

    #[test]
    fn missing_name_and_bad_types_are_refused() {
        let m = Scenario::from_toml_str("description = \"y\"\n", "n.toml")
            .unwrap_err()
            .to_string();
        assert!(m.contains("name") && m.contains("n.toml"), "{m}");
        let m = Scenario::from_toml_str(
            "name = \"x\"\ndescription = \"y\"\n[mdp]\nmax_steps = \"long\"\n",
            "ty.toml",
        )
        .unwrap_err()
        .to_string();
        assert!(m.contains("ty.toml") && m.contains("line 4"), "{m}");
        let m = Scenario::from_toml_str("name = \"x\"\ndescription = \"y\"\n[mdp\n", "syn.toml")
            .unwrap_err()
            .to_string();
        assert!(m.contains("syn.toml"), "{m}");
        let m = Scenario::from_toml_str("name = \" \"\ndescription = \"y\"\n", "e.toml")
            .unwrap_err()
            .to_string();
        assert!(m.contains("name"), "{m}");
    }

    #[test]
    fn out_of_range_values_are_refused_naming_the_key() {
        let cases = [
            ("[dynamics]\nmass_scale = -1.0", "dynamics.mass_scale"),
            ("[dynamics]\nmass_scale = 6.0", "dynamics.mass_scale"),
            ("[dynamics]\nmass_scale = nan", "dynamics.mass_scale"),
            (
                "[dynamics]\nmotor_gain = [1.0, 2.5]",
                "dynamics.motor_gain[1]",
            ),
            ("[dynamics]\nmotor_lag_s = -0.1", "dynamics.motor_lag_s"),
            ("[dynamics]\nwind = [inf, 0.0]", "dynamics.wind[0]"),
            ("[mdp]\nbox_size = [-800.0, 800.0]", "mdp.box_size[0]"),
            ("[mdp]\nstart_y = [200.0, 900.0]", "mdp.start_y"),
            ("[mdp]\ntarget_x = [700.0, 100.0]", "mdp.target_x"),
            ("[mdp]\nfall_steps = 5000", "mdp.fall_steps"),
            ("[mdp]\nmax_steps = 0", "mdp.max_steps"),
            ("[mdp]\nthrow_force_max = -5.0", "mdp.throw_force_max"),
            ("[sensing]\nobs_noise_std = 1.5", "sensing.obs_noise_std"),
            (
                "[randomize]\nmass_scale = [1.3, 0.8]",
                "randomize.mass_scale",
            ),
            (
                "[randomize]\nrear_motor_gain = [0.5, 2.5]",
                "randomize.rear_motor_gain",
            ),
            (
                "[randomize]\nmotor_lag_s = [-0.1, 0.1]",
                "randomize.motor_lag_s",
            ),
            (
                "[randomize]\nmax_hover_command = 1.5",
                "randomize.max_hover_command",
            ),
            (
                "[randomize]\nmass_scale = [1.6, 1.8]\nmax_hover_command = 0.75",
                "randomize.max_hover_command",
            ),
            (
                "[randomize]\nobs_noise_std = [0.0, nan]",
                "randomize.obs_noise_std",
            ),
        ];
        for (body, key) in cases {
            let text = format!("name = \"x\"\ndescription = \"y\"\n{body}\n");
            let e = Scenario::from_toml_str(&text, "bad.toml").unwrap_err();
            let m = e.to_string();
            assert!(matches!(e, ScenarioError::Invalid { .. }), "{body}: {m}");
            assert!(m.contains(key) && m.starts_with("bad.toml"), "{body}: {m}");
        }
        // A negative mdp key is a type error (u32), still naming the key.
        let text = "name = \"x\"\ndescription = \"y\"\n[mdp]\nfall_steps = -1\n";
        let m = Scenario::from_toml_str(text, "neg.toml")
            .unwrap_err()
            .to_string();
        assert!(m.contains("fall_steps"), "{m}");
    }

    #[test]
    fn load_reports_missing_files() {
        let e = Scenario::load("/nonexistent/dir/none.toml").unwrap_err();
        assert!(matches!(e, ScenarioError::Io { .. }));
        assert!(e.to_string().contains("/nonexistent/dir/none.toml"));
        let e = Scenario::shipped("nope").unwrap_err().to_string();
        assert!(e.contains("nope") && e.contains("heavy"), "{e}");
    }

    #[test]
    fn toml_round_trip() {
        for s in all_shipped() {
            let back = Scenario::from_toml_str(&s.to_toml_string(), "round-trip").unwrap();
            assert_eq!(back, s);
        }
    }

    #[test]
    fn randomized_sampling_is_deterministic_in_range_and_varies() {
        let s = Scenario::shipped("randomized").unwrap();
        assert!(s.is_randomized());
        let r = s.randomize;
        let mut masses = Vec::new();
        for seed in 0..200u64 {
            let p = s.episode_params(seed);
            assert_eq!(p, s.episode_params(seed), "seed {seed}");
            p.validate().unwrap();
            let within = |v: f64, r: Option<[f64; 2]>| {
                let [lo, hi] = r.unwrap();
                lo <= v && v <= hi
            };
            assert!(within(p.dynamics.mass_scale, r.mass_scale));
            assert!(within(p.dynamics.inertia_scale, r.inertia_scale));
            assert!(within(p.dynamics.motor_gain[0], r.rear_motor_gain));
            assert!(within(p.dynamics.motor_gain[1], r.front_motor_gain));
            assert!(within(p.dynamics.motor_lag_s, r.motor_lag_s));
            assert!(within(p.dynamics.wind[0], r.wind_x));
            assert!(within(p.dynamics.wind[1], r.wind_y));
            // The MDP is not randomised.
            assert_eq!(p.mdp, s.params.mdp);
            masses.push(p.dynamics.mass_scale);
        }
        masses.sort_by(f64::total_cmp);
        masses.dedup();
        assert_eq!(masses.len(), 200, "every seed gives its own mass");
        let [lo, hi] = r.mass_scale.unwrap();
        // Spread over the range, not clumped at one end.
        assert!(masses[0] < lo + 0.1 * (hi - lo) && masses[199] > hi - 0.1 * (hi - lo));
        assert_ne!(s.episode_params(1).dynamics, s.episode_params(2).dynamics);
    }

    #[test]
    fn randomizing_leaves_the_python_draws_alone() {
        let s = Scenario::shipped("randomized").unwrap();
        let mut env = Env::new(TaskParams::default());
        let mut reference = Env::new(TaskParams::default());
        s.reset(&mut env, 11);
        reference.reset_seeded(11);
        assert_eq!(env.draws(), reference.draws());
        assert_eq!(*env.params(), s.episode_params(11));
    }

    #[test]
    fn adding_a_range_keeps_the_other_samples() {
        let mut a = Scenario::default();
        a.randomize.wind_x = Some([-100.0, 100.0]);
        let mut b = a.clone();
        b.randomize.mass_scale = Some([0.9, 1.1]);
        for seed in 0..20 {
            assert_eq!(
                a.episode_params(seed).dynamics.wind,
                b.episode_params(seed).dynamics.wind
            );
        }
    }

    /// Runs `steps` step() calls with a constant action from the upright,
    /// throw-free start (400, 400), after resetting to `seed`.
    fn fly(mut p: TaskParams, action: [f32; 2], steps: usize) -> Env {
        p.mdp.initial_throw = false;
        p.mdp.fall_steps = 0;
        p.mdp.start_x = [400.0, 400.0];
        p.mdp.start_y = [400.0, 400.0];
        p.mdp.start_angle = [0.0, 0.0];
        let s = Scenario::fixed("test", "", p);
        s.validate().unwrap();
        let (mut env, _) = s.make_env(5);
        assert_eq!(env.phase(), Phase::Active);
        for _ in 0..steps {
            env.step(action);
        }
        env
    }

    fn shipped_params(name: &str) -> TaskParams {
        Scenario::shipped(name).unwrap().params
    }

    #[test]
    fn heavy_falls_faster_under_hover_thrust() {
        let n = 30;
        let d = fly(TaskParams::default(), [0.0, 0.0], n).frame_state();
        let h = fly(shipped_params("heavy"), [0.0, 0.0], n).frame_state();
        // Nominal hover thrust holds the nominal drone still.
        assert!(d.vy.abs() < 1e-6 && (d.y - 400.0).abs() < 1e-6, "{d:?}");
        // Heavy: a = (1000/m − 1000) px/s², about −230 for m = 1.3.
        let m = shipped_params("heavy").dynamics.mass_scale;
        let expected_vy = (1000.0 / m - 1000.0) * n as f64 / 60.0;
        assert!(h.vy < -50.0, "{h:?}");
        assert!(
            (h.vy - expected_vy).abs() < 0.02 * expected_vy.abs(),
            "{} vs {expected_vy}",
            h.vy
        );
        assert!(h.y < d.y - 10.0);
        // Still controllable: full thrust climbs.
        let up = fly(shipped_params("heavy"), [1.0, 1.0], n).frame_state();
        assert!(up.vy > 50.0, "{up:?}");
    }

    #[test]
    fn weak_rear_motor_rotates_under_equal_commands() {
        let d = fly(TaskParams::default(), [0.0, 0.0], 20).frame_state();
        let w = fly(shipped_params("weak-rear-motor"), [0.0, 0.0], 20).frame_state();
        // Placement rounding leaves the nominal drone a few nano-radians off.
        assert!(d.theta.abs() < 1e-6 && d.w.abs() < 1e-6, "{d:?}");
        // The stronger front (right) motor turns the drone counter-clockwise.
        assert!(w.theta > 0.05 && w.w > 0.1, "{w:?}");
    }

    #[test]
    fn windy_drifts_with_the_wind() {
        let p = shipped_params("windy");
        let wind = p.dynamics.wind;
        let d = fly(TaskParams::default(), [0.0, 0.0], 30).frame_state();
        let w = fly(p, [0.0, 0.0], 30).frame_state();
        assert!(d.vx.abs() < 0.01, "{d:?}");
        // A free 1-kg body: v = F·t (mass 1.0, 0.5 s).
        assert!((w.vx - wind[0] * 0.5).abs() < 0.02 * wind[0].abs(), "{w:?}");
        assert!(w.x > d.x + 10.0);
        assert!(wind[1] == 0.0 || (w.vy - wind[1] * 0.5).abs() < 0.02 * wind[1].abs().max(1.0));
    }

    #[test]
    fn laggy_motors_respond_slower() {
        let p = shipped_params("laggy");
        assert!(p.dynamics.motor_lag_s > 0.0);
        for n in [1, 3, 10] {
            let d = fly(TaskParams::default(), [1.0, 1.0], n).frame_state();
            let l = fly(p, [1.0, 1.0], n).frame_state();
            assert!(l.vy < d.vy - 1.0, "after {n} steps: {} vs {}", l.vy, d.vy);
        }
        // With a long hold both reach the same acceleration: the velocity
        // gap stops growing once the filter has settled.
        let gap = |n| {
            fly(TaskParams::default(), [1.0, 1.0], n).frame_state().vy
                - fly(p, [1.0, 1.0], n).frame_state().vy
        };
        let (g1, g2) = (gap(60), gap(90));
        assert!((g2 - g1).abs() < 0.01 * g1, "{g1} {g2}");
    }
}
