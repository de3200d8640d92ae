//! The versioned policy file: one JSON document holding everything the
//! flight program and on-site adaptation need, and nothing they would have
//! to guess.
//!
//! ```text
//! {
//!   "format": "metafly-policy/1",            ("metafly-policy/2" with a history)
//!   "obs_layout": "drone2d-obs/1",            (must equal crate::sim::OBS_LAYOUT)
//!   "history": { "len": 8, "layout": "drone2d-hist/2" },   (version 2 only, required there)
//!   "action_mapping": "a in [-1,1]^2 -> ...",  (must equal ACTION_MAPPING)
//!   "actor":  { "sizes": [8, 64, 64, 2], "activation": "tanh",
//!               "layers": [ { "inputs": 8, "outputs": 64,
//!                             "w": [[...8 values...], ... 64 rows],   (outputs × inputs)
//!                             "b": [...64 values...] }, ... ] },
//!   "log_std": [..2 values..],
//!   "critic": { ...same shape, [8, 64, 64, 1]... },   (optional)
//!   "normaliser": { "mean": [..8..], "var": [..8..], "count": n },
//!   "provenance": { "command_line": [...], "seed": s, "code_revision": "...",
//!                   "env_steps": n, "wall_time_s": t, "evaluation": {...} },
//!   "guard": { "dynamics": { "mass_scale": 1, "inertia_scale": 0.77,      (optional)
//!                            "motor_gain": [0.77, 0.77], "motor_lag_s": 0,
//!                            "wind": [0, 0] },
//!              "source": "identified by metafly adapt from 3400 steps ..." }
//! }
//! ```
//!
//! **Guard.** A file may carry a vehicle model, `guard`: the dynamics that
//! AUTO's recovery planner plans with when it flies the policy's
//! recoveries ([`crate::control::guarded`]), in the reference flight box.
//! `metafly adapt` writes the model it identified from its own flight;
//! `metafly fly` and `metafly eval` fly such a file guarded (`--no-guard`
//! flies the network alone). The field is optional in both versions; a
//! build older than it refuses such a file naming the unknown field
//! `guard`, rather than flying it without the guard.
//!
//! **Versions.** Version 2 adds the `history` field: the policy's inputs
//! are the current observation and the last `len` steps
//! ([`super::history`]), so the actor, critic and normaliser have
//! `8 + 10·len` inputs (`drone2d-hist/1`), or `10 + 10·len` when the layout
//! also reads the mean applied action (`drone2d-hist/2`). A memoryless policy is written as version 1, exactly
//! as before, so every version-1 file loads, flies, adapts and saves
//! unchanged; this build reads both.
//!
//! Weights are written as f32 in their shortest round-trip form, one
//! matrix row per line, so files stay small (≈ 0.1 MB for actor and critic)
//! and diff line by line. Loading checks everything and refuses with a
//! [`PolicyFileError`] naming the problem; [`PolicyFile::save_atomic`]
//! never leaves a half-written file.

use std::fs;
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use serde::{Deserialize, Serialize};
use serde_json::ser::{CompactFormatter, Formatter};

use super::history::{
    HistorySpec, HISTORY_LAYOUT, HISTORY_LAYOUT_MEAN, HISTORY_LAYOUT_ZOOM, HISTORY_MAX,
};
use super::mlp_policy::MlpPolicy;
use super::normaliser::{Normaliser, NormaliserError};
use crate::nn::{Activation, ActorCritic, Mlp};
use crate::sim::params::{DynamicsParams, InvalidParam};
use crate::sim::{ACT_DIM, OBS_DIM, OBS_LAYOUT};

/// Value of the `format` field of a memoryless policy (version 1).
pub const POLICY_FORMAT: &str = "metafly-policy/1";
/// Value of the `format` field of a policy with a history (version 2).
pub const POLICY_FORMAT_V2: &str = "metafly-policy/2";

/// The action convention every policy file declares (see [`crate::frames`]).
pub use crate::frames::ACTION_MAPPING;

/// Where a policy came from.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Provenance {
    /// The command line that produced the policy, argument by argument.
    pub command_line: Vec<String>,
    /// Training seed.
    pub seed: u64,
    /// Code revision (e.g. `git describe --always --dirty`).
    pub code_revision: String,
    /// Environment steps of training.
    pub env_steps: u64,
    /// Wall-clock training time \[s\].
    pub wall_time_s: f64,
    /// Free-form evaluation summary.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub evaluation: Option<serde_json::Map<String, serde_json::Value>>,
}

/// The vehicle model a policy file carries for its guard (see the module
/// docs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GuardModel {
    /// The dynamics AUTO's planner plans with.
    pub dynamics: DynamicsParams,
    /// Where the model came from (free text, e.g. the identification).
    pub source: String,
}

/// Why a policy file was refused (or could not be written).
#[derive(Debug, thiserror::Error)]
pub enum PolicyFileError {
    /// The file could not be read.
    #[error("cannot read policy file {path}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: io::Error,
    },
    /// A file's content was refused; `source` says why.
    #[error("{path}")]
    InFile {
        /// The file.
        path: PathBuf,
        /// What is wrong with its content.
        source: Box<PolicyFileError>,
    },
    /// The file could not be written (the target is left as it was).
    #[error("cannot write policy file {path}")]
    Write {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: io::Error,
    },
    /// Not JSON (truncated, corrupt) or not this schema (missing or unknown
    /// field, wrong type).
    #[error("policy file is not valid {kind} at line {line}, column {column}: {message}")]
    Json {
        /// `"JSON"` for syntax and truncation, `"policy JSON"` for schema errors.
        kind: &'static str,
        /// 1-based line.
        line: usize,
        /// 1-based column.
        column: usize,
        /// serde_json's description.
        message: String,
    },
    /// No `format` field.
    #[error("not a metafly policy file: no \"format\" field (expected \"{POLICY_FORMAT}\")")]
    MissingFormat,
    /// A `format` this build does not read.
    #[error(
        "unsupported policy format {found}, this build reads \"{POLICY_FORMAT}\" and \"{POLICY_FORMAT_V2}\""
    )]
    UnsupportedFormat {
        /// The field's JSON text.
        found: String,
    },
    /// A version-2 file without its `history` field.
    #[error("field \"history\": missing; a \"{POLICY_FORMAT_V2}\" file declares its history")]
    MissingHistory,
    /// A version-1 file with a `history` field.
    #[error("field \"history\": not part of \"{POLICY_FORMAT}\" (use \"{POLICY_FORMAT_V2}\")")]
    UnexpectedHistory,
    /// A history laid out differently from this build's.
    #[error(
        "field \"history.layout\": \"{found}\" is not one of this build's \"{HISTORY_LAYOUT}\", \"{HISTORY_LAYOUT_MEAN}\" and \"{HISTORY_LAYOUT_ZOOM}\""
    )]
    HistoryLayout {
        /// The file's layout.
        found: String,
    },
    /// A history length the companion cannot serve.
    #[error("field \"history.len\": {len} is not in 1..={HISTORY_MAX} (the longest history this build keeps)")]
    HistoryLength {
        /// The declared length.
        len: usize,
    },
    /// Observations laid out differently from this build's.
    #[error("policy observation layout \"{found}\" does not match this build's \"{OBS_LAYOUT}\"")]
    ObsLayout {
        /// The file's layout.
        found: String,
    },
    /// Actions mapped differently from this build's.
    #[error("policy action mapping \"{found}\" does not match this build's \"{ACTION_MAPPING}\"")]
    ActionMapping {
        /// The file's mapping.
        found: String,
    },
    /// Layer sizes unusable for this task.
    #[error("invalid {net} architecture {sizes:?}: {reason}")]
    Architecture {
        /// `"actor"` or `"critic"`.
        net: &'static str,
        /// The declared sizes.
        sizes: Vec<usize>,
        /// What is wrong.
        reason: String,
    },
    /// A count that does not match the architecture.
    #[error("{what}: expected {expected}, found {found}")]
    Shape {
        /// Which array or field.
        what: String,
        /// Required count.
        expected: usize,
        /// Count in the file.
        found: usize,
    },
    /// A NaN, infinite or f32-overflowing value.
    #[error("{what} is not a finite f32 ({value})")]
    NonFinite {
        /// Which value, e.g. `actor layer 1 w[3][7]`.
        what: String,
        /// Its value.
        value: f64,
    },
    /// A normaliser statistic that is NaN or infinite.
    #[error("normaliser {field}[{dim}] is not finite ({value})")]
    NonFiniteNormaliser {
        /// `"mean"` or `"var"`.
        field: &'static str,
        /// Dimension.
        dim: usize,
        /// Value.
        value: f64,
    },
    /// A guard model outside the accepted dynamics.
    #[error("field \"guard\": {0}")]
    Guard(#[source] InvalidParam),
    /// A negative normaliser variance.
    #[error("normaliser var[{dim}] is negative ({value})")]
    NegativeVariance {
        /// Dimension.
        dim: usize,
        /// Value.
        value: f64,
    },
}

impl From<NormaliserError> for PolicyFileError {
    fn from(e: NormaliserError) -> Self {
        match e {
            NormaliserError::NonFinite { field, dim, value } => {
                PolicyFileError::NonFiniteNormaliser { field, dim, value }
            }
            NormaliserError::NegativeVariance { dim, value } => {
                PolicyFileError::NegativeVariance { dim, value }
            }
            NormaliserError::Dimension { expected, found } => PolicyFileError::Shape {
                what: "normaliser statistics".into(),
                expected,
                found,
            },
            NormaliserError::Empty => PolicyFileError::Shape {
                what: "normaliser sample count".into(),
                expected: 1,
                found: 0,
            },
        }
    }
}

/// A validated policy: the model's architecture and flat parameters
/// (`[actor | log_std | critic]`, see [`ActorCritic`]), its frozen
/// normaliser and its provenance.
#[derive(Clone, Debug, PartialEq)]
pub struct PolicyFile {
    model: ActorCritic,
    params: Vec<f32>,
    normaliser: Normaliser,
    history: HistorySpec,
    guard: Option<GuardModel>,
    /// Where the policy came from.
    pub provenance: Provenance,
}

impl PolicyFile {
    /// Checks and bundles a trained memoryless model: the actor must map
    /// [`OBS_DIM`] → [`ACT_DIM`], the critic (if any) [`OBS_DIM`] → 1, and
    /// `params` must have the model's length with only finite values.
    pub fn new(
        model: ActorCritic,
        params: Vec<f32>,
        normaliser: Normaliser,
        provenance: Provenance,
    ) -> Result<PolicyFile, PolicyFileError> {
        PolicyFile::with_history(model, params, normaliser, HistorySpec::NONE, provenance)
    }

    /// [`PolicyFile::new`] for a model over the history layout `history`:
    /// actor, critic and normaliser take `history.input_dim()` inputs.
    pub fn with_history(
        model: ActorCritic,
        params: Vec<f32>,
        normaliser: Normaliser,
        history: HistorySpec,
        provenance: Provenance,
    ) -> Result<PolicyFile, PolicyFileError> {
        if history.len > HISTORY_MAX {
            return Err(PolicyFileError::HistoryLength { len: history.len });
        }
        let inputs = history.input_dim();
        check_arch("actor", &model.actor, inputs, ACT_DIM)?;
        if let Some(c) = &model.critic {
            check_arch("critic", c, inputs, 1)?;
        }
        if normaliser.dim() != inputs {
            return Err(PolicyFileError::Shape {
                what: "normaliser mean/var".into(),
                expected: inputs,
                found: normaliser.dim(),
            });
        }
        if params.len() != model.n_params() {
            return Err(PolicyFileError::Shape {
                what: "parameter vector".into(),
                expected: model.n_params(),
                found: params.len(),
            });
        }
        if !(provenance.wall_time_s.is_finite() && provenance.wall_time_s >= 0.0) {
            return Err(PolicyFileError::NonFinite {
                what: "provenance wall_time_s (must be finite and >= 0)".into(),
                value: provenance.wall_time_s,
            });
        }
        if let Some((i, v)) = params.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(PolicyFileError::NonFinite {
                what: format!("parameter {i}"),
                value: *v as f64,
            });
        }
        Ok(PolicyFile {
            model,
            params,
            normaliser,
            history,
            guard: None,
            provenance,
        })
    }

    /// The history layout the policy's inputs follow.
    pub fn history(&self) -> HistorySpec {
        self.history
    }

    /// Architecture and parameter layout.
    pub fn model(&self) -> &ActorCritic {
        &self.model
    }

    /// All parameters, `[actor | log_std | critic]`.
    pub fn params(&self) -> &[f32] {
        &self.params
    }

    /// The actor's parameters.
    pub fn actor_params(&self) -> &[f32] {
        &self.params[self.model.actor_range()]
    }

    /// The log standard deviations.
    pub fn log_std(&self) -> &[f32] {
        &self.params[self.model.log_std_range()]
    }

    /// The critic's parameters, if the file has a critic.
    pub fn critic_params(&self) -> Option<&[f32]> {
        self.model.critic_range().map(|r| &self.params[r])
    }

    /// The frozen normaliser.
    pub fn normaliser(&self) -> &Normaliser {
        &self.normaliser
    }

    /// The deterministic flight policy (normalise → actor → clip).
    pub fn policy(&self) -> MlpPolicy {
        MlpPolicy::with_history(
            &self.model.actor,
            self.actor_params(),
            self.normaliser.clone(),
            self.history,
        )
    }

    /// The file's JSON text (see the module docs for the layout).
    pub fn to_json(&self) -> String {
        let parts = self.model.split(&self.params);
        let (format, history) = if self.history.is_none() {
            (POLICY_FORMAT, None)
        } else {
            (
                POLICY_FORMAT_V2,
                Some(HistoryRepr {
                    len: self.history.len,
                    layout: self.history.layout().into(),
                }),
            )
        };
        let repr = Repr {
            format: format.into(),
            obs_layout: OBS_LAYOUT.into(),
            history,
            action_mapping: ACTION_MAPPING.into(),
            actor: NetRepr::of(&self.model.actor, parts.actor),
            log_std: parts.log_std.to_vec(),
            critic: self
                .model
                .critic
                .as_ref()
                .zip(parts.critic)
                .map(|(m, p)| NetRepr::of(m, p)),
            normaliser: NormRepr {
                mean: self.normaliser.mean().to_vec(),
                var: self.normaliser.var().to_vec(),
                count: self.normaliser.count(),
            },
            provenance: self.provenance.clone(),
            guard: self.guard.clone(),
        };
        let mut out = Vec::new();
        let mut ser = serde_json::Serializer::with_formatter(&mut out, RowsFormatter::default());
        repr.serialize(&mut ser)
            .expect("serialising to memory cannot fail");
        out.push(b'\n');
        String::from_utf8(out).expect("serde_json writes UTF-8")
    }

    /// Parses and validates JSON text.
    pub fn from_json(text: &[u8]) -> Result<PolicyFile, PolicyFileError> {
        // The format first (on the whole document, so syntax errors surface
        // here with their position), so that a different version is reported
        // as such rather than as whatever schema difference it has.
        let probe: Probe = serde_json::from_slice(text).map_err(json_error)?;
        let version = match probe.format {
            None => return Err(PolicyFileError::MissingFormat),
            Some(serde_json::Value::String(s)) if s == POLICY_FORMAT => 1,
            Some(serde_json::Value::String(s)) if s == POLICY_FORMAT_V2 => 2,
            Some(other) => {
                return Err(PolicyFileError::UnsupportedFormat {
                    found: other.to_string(),
                })
            }
        };
        let r: Repr = serde_json::from_slice(text).map_err(json_error)?;
        if r.obs_layout != OBS_LAYOUT {
            return Err(PolicyFileError::ObsLayout {
                found: r.obs_layout,
            });
        }
        let history = match (version, r.history) {
            (1, None) => HistorySpec::NONE,
            (1, Some(_)) => return Err(PolicyFileError::UnexpectedHistory),
            (_, None) => return Err(PolicyFileError::MissingHistory),
            (_, Some(h)) => {
                let (mean, zoom) = match h.layout.as_str() {
                    HISTORY_LAYOUT => (false, false),
                    HISTORY_LAYOUT_MEAN => (true, false),
                    HISTORY_LAYOUT_ZOOM => (true, true),
                    _ => return Err(PolicyFileError::HistoryLayout { found: h.layout }),
                };
                if h.len == 0 || h.len > HISTORY_MAX {
                    return Err(PolicyFileError::HistoryLength { len: h.len });
                }
                HistorySpec {
                    len: h.len,
                    mean,
                    zoom,
                }
            }
        };
        let inputs = history.input_dim();
        if r.action_mapping != ACTION_MAPPING {
            return Err(PolicyFileError::ActionMapping {
                found: r.action_mapping,
            });
        }
        let (actor, mut params) = r.actor.into_params("actor", inputs, ACT_DIM)?;
        if r.log_std.len() != ACT_DIM {
            return Err(PolicyFileError::Shape {
                what: "log_std".into(),
                expected: ACT_DIM,
                found: r.log_std.len(),
            });
        }
        check_finite(&r.log_std, || "log_std".into())?;
        params.extend_from_slice(&r.log_std);
        let critic = match r.critic {
            Some(c) => {
                let (m, p) = c.into_params("critic", inputs, 1)?;
                params.extend_from_slice(&p);
                Some(m)
            }
            None => None,
        };
        let n = &r.normaliser;
        for (what, v) in [("normaliser mean", &n.mean), ("normaliser var", &n.var)] {
            if v.len() != inputs {
                return Err(PolicyFileError::Shape {
                    what: what.into(),
                    expected: inputs,
                    found: v.len(),
                });
            }
        }
        let normaliser = Normaliser::new(n.mean.clone(), n.var.clone(), n.count)?;
        let file = PolicyFile::with_history(
            ActorCritic { actor, critic },
            params,
            normaliser,
            history,
            r.provenance,
        )?;
        file.with_guard(r.guard)
    }

    /// The vehicle model of the policy's guard, if the file carries one.
    pub fn guard(&self) -> Option<&GuardModel> {
        self.guard.as_ref()
    }

    /// This policy with `guard` as its guard model (`None`: no guard),
    /// refused if the dynamics are outside their accepted ranges.
    pub fn with_guard(mut self, guard: Option<GuardModel>) -> Result<PolicyFile, PolicyFileError> {
        if let Some(g) = &guard {
            g.dynamics.validate().map_err(PolicyFileError::Guard)?;
        }
        self.guard = guard;
        Ok(self)
    }

    /// Reads and validates a policy file.
    pub fn load(path: impl AsRef<Path>) -> Result<PolicyFile, PolicyFileError> {
        let path = path.as_ref();
        let bytes = fs::read(path).map_err(|source| PolicyFileError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        PolicyFile::from_json(&bytes).map_err(|e| PolicyFileError::InFile {
            path: path.to_path_buf(),
            source: Box::new(e),
        })
    }

    /// Writes the file atomically: to a temporary file in the same
    /// directory, flushed to disk (`fsync`), then renamed over `path` (and
    /// the directory synced, best effort). On any error the temporary file
    /// is removed and `path` is untouched.
    pub fn save_atomic(&self, path: impl AsRef<Path>) -> Result<(), PolicyFileError> {
        let path = path.as_ref();
        write_atomic(path, self.to_json().as_bytes()).map_err(|source| PolicyFileError::Write {
            path: path.to_path_buf(),
            source,
        })
    }
}

fn check_arch(
    net: &'static str,
    mlp: &Mlp,
    inputs: usize,
    outputs: usize,
) -> Result<(), PolicyFileError> {
    if mlp.inputs() != inputs || mlp.outputs() != outputs {
        let what = if inputs == OBS_DIM {
            format!("{OBS_DIM} observations")
        } else {
            format!("{inputs} history inputs")
        };
        return Err(PolicyFileError::Architecture {
            net,
            sizes: mlp.sizes().to_vec(),
            reason: format!("must map {what} to {outputs} outputs"),
        });
    }
    Ok(())
}

fn check_finite(v: &[f32], what: impl Fn() -> String) -> Result<(), PolicyFileError> {
    match v.iter().position(|x| !x.is_finite()) {
        None => Ok(()),
        Some(i) => Err(PolicyFileError::NonFinite {
            what: format!("{}[{i}]", what()),
            value: v[i] as f64,
        }),
    }
}

fn json_error(e: serde_json::Error) -> PolicyFileError {
    use serde_json::error::Category;
    let (line, column) = (e.line(), e.column());
    // serde_json's message ends with the position, which is reported apart.
    let text = e.to_string();
    let suffix = format!(" at line {line} column {column}");
    PolicyFileError::Json {
        kind: match e.classify() {
            Category::Data => "policy JSON",
            Category::Io | Category::Syntax | Category::Eof => "JSON",
        },
        line,
        column,
        message: text.strip_suffix(&suffix).unwrap_or(&text).to_string(),
    }
}

#[derive(Deserialize)]
struct Probe {
    format: Option<serde_json::Value>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Repr {
    format: String,
    obs_layout: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    history: Option<HistoryRepr>,
    action_mapping: String,
    actor: NetRepr,
    log_std: Vec<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    critic: Option<NetRepr>,
    normaliser: NormRepr,
    provenance: Provenance,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    guard: Option<GuardModel>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct NetRepr {
    sizes: Vec<usize>,
    activation: Activation,
    layers: Vec<LayerRepr>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct LayerRepr {
    inputs: usize,
    outputs: usize,
    /// `outputs` rows of `inputs` values.
    w: Vec<Vec<f32>>,
    b: Vec<f32>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct HistoryRepr {
    len: usize,
    layout: String,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct NormRepr {
    mean: Vec<f64>,
    var: Vec<f64>,
    count: u64,
}

impl NetRepr {
    fn of(mlp: &Mlp, params: &[f32]) -> NetRepr {
        NetRepr {
            sizes: mlp.sizes().to_vec(),
            activation: mlp.activation(),
            layers: (0..mlp.layers().len())
                .map(|l| {
                    let v = mlp.layer(params, l);
                    LayerRepr {
                        inputs: v.inputs,
                        outputs: v.outputs,
                        w: v.w.chunks_exact(v.inputs).map(<[f32]>::to_vec).collect(),
                        b: v.b.to_vec(),
                    }
                })
                .collect(),
        }
    }

    /// Checks the network against its declared sizes and the task, and
    /// flattens its weights into the [`Mlp`] layout.
    fn into_params(
        self,
        net: &'static str,
        inputs: usize,
        outputs: usize,
    ) -> Result<(Mlp, Vec<f32>), PolicyFileError> {
        let mlp =
            Mlp::new(&self.sizes, self.activation).map_err(|e| PolicyFileError::Architecture {
                net,
                sizes: self.sizes.clone(),
                reason: e.to_string(),
            })?;
        check_arch(net, &mlp, inputs, outputs)?;
        let shape = |what: String, expected: usize, found: usize| {
            if expected == found {
                Ok(())
            } else {
                Err(PolicyFileError::Shape {
                    what,
                    expected,
                    found,
                })
            }
        };
        shape(
            format!("{net} layers"),
            mlp.layers().len(),
            self.layers.len(),
        )?;
        let mut params = vec![0.0f32; mlp.n_params()];
        for (l, layer) in self.layers.into_iter().enumerate() {
            let v = mlp.layer_mut(&mut params, l);
            let name = format!("{net} layer {l}");
            shape(format!("{name} inputs"), v.inputs, layer.inputs)?;
            shape(format!("{name} outputs"), v.outputs, layer.outputs)?;
            shape(format!("{name} w rows"), v.outputs, layer.w.len())?;
            for (o, row) in layer.w.iter().enumerate() {
                shape(format!("{name} w[{o}] length"), v.inputs, row.len())?;
                check_finite(row, || format!("{name} w[{o}]"))?;
                v.w[o * v.inputs..(o + 1) * v.inputs].copy_from_slice(row);
            }
            shape(format!("{name} b length"), v.outputs, layer.b.len())?;
            check_finite(&layer.b, || format!("{name} b"))?;
            v.b.copy_from_slice(&layer.b);
        }
        Ok((mlp, params))
    }
}

/// serde_json's pretty layout, except that arrays of scalars stay on one
/// line: a weight row is one line, a layer one object.
#[derive(Default)]
struct RowsFormatter {
    depth: usize,
    stack: Vec<Frame>,
    /// Set between `begin_array_value` and the value's first byte: whether
    /// it is the array's first element.
    pending: Option<bool>,
}

enum Frame {
    Array { multiline: bool },
    Object { keys: bool },
}

impl RowsFormatter {
    fn newline<W: ?Sized + Write>(&self, w: &mut W, depth: usize) -> io::Result<()> {
        w.write_all(b"\n")?;
        for _ in 0..depth {
            w.write_all(b"  ")?;
        }
        Ok(())
    }

    /// Writes the separator before an array element, once its kind is known.
    fn before_value<W: ?Sized + Write>(&mut self, w: &mut W, container: bool) -> io::Result<()> {
        if let Some(first) = self.pending.take() {
            if container {
                if !first {
                    w.write_all(b",")?;
                }
                self.newline(w, self.depth)?;
                if let Some(Frame::Array { multiline }) = self.stack.last_mut() {
                    *multiline = true;
                }
            } else if !first {
                w.write_all(b", ")?;
            }
        }
        Ok(())
    }
}

macro_rules! scalar {
    ($($name:ident($t:ty)),* $(,)?) => {
        $(
            fn $name<W: ?Sized + Write>(&mut self, w: &mut W, v: $t) -> io::Result<()> {
                self.before_value(w, false)?;
                CompactFormatter.$name(w, v)
            }
        )*
    };
}

impl Formatter for RowsFormatter {
    scalar!(
        write_bool(bool),
        write_i8(i8),
        write_i16(i16),
        write_i32(i32),
        write_i64(i64),
        write_i128(i128),
        write_u8(u8),
        write_u16(u16),
        write_u32(u32),
        write_u64(u64),
        write_u128(u128),
        write_f32(f32),
        write_f64(f64),
        write_number_str(&str),
    );

    fn write_null<W: ?Sized + Write>(&mut self, w: &mut W) -> io::Result<()> {
        self.before_value(w, false)?;
        CompactFormatter.write_null(w)
    }

    fn begin_string<W: ?Sized + Write>(&mut self, w: &mut W) -> io::Result<()> {
        self.before_value(w, false)?;
        CompactFormatter.begin_string(w)
    }

    fn begin_array<W: ?Sized + Write>(&mut self, w: &mut W) -> io::Result<()> {
        self.before_value(w, true)?;
        self.depth += 1;
        self.stack.push(Frame::Array { multiline: false });
        w.write_all(b"[")
    }

    fn end_array<W: ?Sized + Write>(&mut self, w: &mut W) -> io::Result<()> {
        self.depth -= 1;
        if let Some(Frame::Array { multiline: true }) = self.stack.pop() {
            self.newline(w, self.depth)?;
        }
        w.write_all(b"]")
    }

    fn begin_array_value<W: ?Sized + Write>(&mut self, _w: &mut W, first: bool) -> io::Result<()> {
        self.pending = Some(first);
        Ok(())
    }

    fn end_array_value<W: ?Sized + Write>(&mut self, _w: &mut W) -> io::Result<()> {
        Ok(())
    }

    fn begin_object<W: ?Sized + Write>(&mut self, w: &mut W) -> io::Result<()> {
        self.before_value(w, true)?;
        self.depth += 1;
        self.stack.push(Frame::Object { keys: false });
        w.write_all(b"{")
    }

    fn end_object<W: ?Sized + Write>(&mut self, w: &mut W) -> io::Result<()> {
        self.depth -= 1;
        if let Some(Frame::Object { keys: true }) = self.stack.pop() {
            self.newline(w, self.depth)?;
        }
        w.write_all(b"}")
    }

    fn begin_object_key<W: ?Sized + Write>(&mut self, w: &mut W, first: bool) -> io::Result<()> {
        if let Some(Frame::Object { keys }) = self.stack.last_mut() {
            *keys = true;
        }
        if !first {
            w.write_all(b",")?;
        }
        self.newline(w, self.depth)
    }

    fn end_object_key<W: ?Sized + Write>(&mut self, _w: &mut W) -> io::Result<()> {
        Ok(())
    }

    fn begin_object_value<W: ?Sized + Write>(&mut self, w: &mut W) -> io::Result<()> {
        w.write_all(b": ")
    }

    fn end_object_value<W: ?Sized + Write>(&mut self, _w: &mut W) -> io::Result<()> {
        Ok(())
    }
}

/// Temp file in `path`'s directory, fsync, rename over `path`.
fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let name = path
        .file_name()
        .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, "path has no file name"))?
        .to_string_lossy()
        .into_owned();
    let (tmp, mut file) = loop {
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let tmp = dir.join(format!(".{name}.{}.{n}.tmp", std::process::id()));
        match fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&tmp)
        {
            Ok(f) => break (tmp, f),
            Err(e) if e.kind() == io::ErrorKind::AlreadyExists && n < 1_000_000 => continue,
            Err(e) => return Err(e),
        }
    };
    let result = file
        .write_all(bytes)
        .and_then(|_| file.sync_all())
        .and_then(|_| {
            drop(file);
            fs::rename(&tmp, path)
        });
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
        return result;
    }
    // Makes the rename itself durable; the new file is in place either way.
    #[cfg(unix)]
    if let Ok(d) = fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::Policy;
    use crate::sim::Obs;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use serde_json::{json, Value};

    fn sample_file(act: Activation, critic: bool) -> PolicyFile {
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        let mut model = ActorCritic::mlp_64x64(OBS_DIM, ACT_DIM, act);
        if !critic {
            model.critic = None;
        }
        let mut params: Vec<f32> = model.init(-0.5, &mut rng);
        // Arbitrary bit patterns, not just tidy initial values.
        params
            .iter_mut()
            .for_each(|p| *p += rng.random_range(-0.1f32..0.1));
        let normaliser = Normaliser::new(
            std::array::from_fn::<f64, OBS_DIM, _>(|i| 0.1 * i as f64 - 0.3),
            std::array::from_fn::<f64, OBS_DIM, _>(|i| 0.05 + 0.2 * i as f64),
            12345,
        )
        .unwrap();
        let provenance = Provenance {
            command_line: vec![
                "metafly".into(),
                "train".into(),
                "--seed".into(),
                "3".into(),
            ],
            seed: 3,
            code_revision: "abc1234-dirty".into(),
            env_steps: 1_000_000,
            wall_time_s: 812.5,
            evaluation: Some(
                json!({"mean_return": 412.3, "episodes": 100})
                    .as_object()
                    .unwrap()
                    .clone(),
            ),
        };
        PolicyFile::new(model, params, normaliser, provenance).unwrap()
    }

    /// A version-2 sample: 2×32 tanh over a history of `len` steps.
    fn history_file(len: usize) -> PolicyFile {
        spec_file(HistorySpec::new(len))
    }

    /// A version-2 sample: 2×32 tanh over the history layout `spec`.
    fn spec_file(spec: HistorySpec) -> PolicyFile {
        let mut rng = ChaCha8Rng::seed_from_u64(23);
        let d = spec.input_dim();
        let model = ActorCritic::mlp(d, &[32, 32], ACT_DIM, Activation::Tanh).unwrap();
        let params: Vec<f32> = model.init(-0.5, &mut rng);
        let normaliser = Normaliser::new(
            (0..d).map(|i| 0.01 * i as f64).collect::<Vec<_>>(),
            (0..d).map(|i| 0.5 + 0.01 * i as f64).collect::<Vec<_>>(),
            99,
        )
        .unwrap();
        PolicyFile::with_history(model, params, normaliser, spec, Provenance::default()).unwrap()
    }

    #[test]
    fn version_2_round_trips_with_its_history_and_version_1_stays_version_1() {
        let f = history_file(4);
        let text = f.to_json();
        assert!(text.starts_with("{\n  \"format\": \"metafly-policy/2\",\n"));
        let v: Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["history"], json!({"len": 4, "layout": "drone2d-hist/1"}));
        let g = PolicyFile::from_json(text.as_bytes()).unwrap();
        assert_eq!(f, g);
        assert_eq!(g.history(), HistorySpec::new(4));
        assert_eq!(g.to_json(), text);
        let (mut pf, mut pg) = (f.policy(), g.policy());
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        for _ in 0..50 {
            let o = obs(&mut rng);
            assert_eq!(pf.act(&o).map(f32::to_bits), pg.act(&o).map(f32::to_bits));
        }
        // A memoryless file is written as version 1, byte for byte as before.
        let v1 = sample_file(Activation::Tanh, true);
        assert_eq!(v1.history(), HistorySpec::NONE);
        assert!(v1.to_json().contains("\"format\": \"metafly-policy/1\""));
        assert!(!v1.to_json().contains("\"history\""));
    }

    #[test]
    fn the_mean_layout_round_trips_and_a_layout_that_does_not_fit_is_refused() {
        let f = spec_file(HistorySpec::with_mean(4));
        let text = f.to_json();
        let v: Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["history"], json!({"len": 4, "layout": "drone2d-hist/2"}));
        let g = PolicyFile::from_json(text.as_bytes()).unwrap();
        assert_eq!(g.history(), HistorySpec::with_mean(4));
        assert_eq!(g.to_json(), text);
        // The same network declared as the window-only layout: 2 inputs short.
        let mut v = v;
        v["history"]["layout"] = json!(HISTORY_LAYOUT);
        let e = PolicyFile::from_json(serde_json::to_string(&v).unwrap().as_bytes()).unwrap_err();
        assert!(
            matches!(&e, PolicyFileError::Architecture { net: "actor", .. }),
            "{e}"
        );
        assert!(e.to_string().contains("48 history inputs"), "{e}");
    }

    #[test]
    fn the_zoom_layout_round_trips_and_is_not_read_as_the_mean_layout() {
        let f = spec_file(HistorySpec::with_zoom(4));
        let text = f.to_json();
        let v: Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["history"], json!({"len": 4, "layout": "drone2d-hist/3"}));
        let g = PolicyFile::from_json(text.as_bytes()).unwrap();
        assert_eq!(g.history(), HistorySpec::with_zoom(4));
        assert_eq!(g.to_json(), text);
        let mut v = v;
        v["history"]["layout"] = json!(HISTORY_LAYOUT_MEAN);
        let e = PolicyFile::from_json(serde_json::to_string(&v).unwrap().as_bytes()).unwrap_err();
        assert!(
            matches!(&e, PolicyFileError::Architecture { net: "actor", .. }),
            "{e}"
        );
    }

    #[test]
    fn version_2_refuses_bad_histories_and_mismatched_shapes() {
        let edited = |edit: &dyn Fn(&mut Value)| {
            let mut v: Value = serde_json::from_str(&history_file(4).to_json()).unwrap();
            edit(&mut v);
            PolicyFile::from_json(serde_json::to_string(&v).unwrap().as_bytes()).unwrap_err()
        };
        let e = edited(&|v| v["history"]["layout"] = json!("drone2d-hist/9"));
        assert!(matches!(e, PolicyFileError::HistoryLayout { .. }), "{e}");
        assert!(e.to_string().contains("history.layout"), "{e}");
        for len in [0, HISTORY_MAX + 1, 100_000] {
            let e = edited(&|v| v["history"]["len"] = json!(len));
            assert!(matches!(e, PolicyFileError::HistoryLength { .. }), "{e}");
            assert!(e.to_string().contains("history.len"), "{e}");
        }
        // A length that does not match the actor's inputs.
        let e = edited(&|v| v["history"]["len"] = json!(3));
        assert!(
            matches!(&e, PolicyFileError::Architecture { net: "actor", .. }),
            "{e}"
        );
        assert!(e.to_string().contains("38 history inputs"), "{e}");
        // A normaliser of the memoryless size.
        let e = edited(&|v| {
            v["normaliser"]["mean"] = json!(vec![0.0; 8]);
            v["normaliser"]["var"] = json!(vec![1.0; 8]);
        });
        assert!(matches!(e, PolicyFileError::Shape { .. }), "{e}");
        let e = edited(&|v| {
            v.as_object_mut().unwrap().remove("history");
        });
        assert!(matches!(e, PolicyFileError::MissingHistory), "{e}");
    }

    fn obs(rng: &mut ChaCha8Rng) -> Obs {
        std::array::from_fn(|_| rng.random_range(-1.0..1.0))
    }

    #[test]
    fn round_trip_is_bit_exact_and_acts_identically() {
        let dir = tempfile::tempdir().unwrap();
        for (act, critic) in [(Activation::Tanh, true), (Activation::Relu, false)] {
            let f = sample_file(act, critic);
            let path = dir.path().join("policy.json");
            f.save_atomic(&path).unwrap();
            let g = PolicyFile::load(&path).unwrap();
            assert_eq!(f, g);
            assert!(f
                .params()
                .iter()
                .zip(g.params())
                .all(|(a, b)| a.to_bits() == b.to_bits()));
            assert_eq!(g.critic_params().is_some(), critic);
            let (mut pf, mut pg) = (f.policy(), g.policy());
            let mut rng = ChaCha8Rng::seed_from_u64(5);
            for _ in 0..500 {
                let o = obs(&mut rng);
                let (a, b) = (pf.act(&o), pg.act(&o));
                assert_eq!(a.map(f32::to_bits), b.map(f32::to_bits));
            }
            // Saving again gives the same bytes (deterministic, diffable).
            assert_eq!(fs::read_to_string(&path).unwrap(), g.to_json());
        }
    }

    #[test]
    fn shortest_f32_text_round_trips_every_bit_pattern_sampled() {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let xs: Vec<f32> = (0..200_000)
            .map(|_| f32::from_bits(rng.random::<u32>()))
            .filter(|x| x.is_finite())
            .collect();
        let mut out = Vec::new();
        xs.serialize(&mut serde_json::Serializer::with_formatter(
            &mut out,
            RowsFormatter::default(),
        ))
        .unwrap();
        let back: Vec<f32> = serde_json::from_slice(&out).unwrap();
        assert!(xs
            .iter()
            .zip(&back)
            .all(|(a, b)| a.to_bits() == b.to_bits()));
    }

    #[test]
    fn layout_is_pretty_small_and_one_row_per_line() {
        let text = sample_file(Activation::Tanh, true).to_json();
        assert!(text.starts_with(
            "{\n  \"format\": \"metafly-policy/1\",\n  \"obs_layout\": \"drone2d-obs/1\",\n"
        ));
        assert!(text.len() < 200_000, "{} bytes", text.len());
        // 64 + 64 + 2 weight rows in the actor, 64 + 64 + 1 in the critic.
        let rows = text
            .lines()
            .filter(|l| l.trim_start().starts_with('[') && l.len() > 40)
            .count();
        assert_eq!(rows, 64 + 64 + 2 + 64 + 64 + 1);
        assert!(text.contains("\"sizes\": [8, 64, 64, 2]"));
        assert!(text.contains("\"activation\": \"tanh\""));
        let v: Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["actor"]["layers"].as_array().unwrap().len(), 3);
        assert_eq!(v["provenance"]["evaluation"]["episodes"], 100);
    }

    /// The sample file's JSON with `edit` applied, then loaded.
    fn load_edited(edit: impl FnOnce(&mut Value)) -> PolicyFileError {
        let mut v: Value =
            serde_json::from_str(&sample_file(Activation::Tanh, true).to_json()).unwrap();
        edit(&mut v);
        PolicyFile::from_json(serde_json::to_string_pretty(&v).unwrap().as_bytes()).unwrap_err()
    }

    #[test]
    fn refuses_missing_or_wrong_format() {
        let e = load_edited(|v| {
            v.as_object_mut().unwrap().remove("format");
        });
        assert!(matches!(e, PolicyFileError::MissingFormat), "{e}");
        let e = load_edited(|v| v["format"] = json!("metafly-policy/3"));
        assert!(
            matches!(&e, PolicyFileError::UnsupportedFormat { found } if found == "\"metafly-policy/3\""),
            "{e}"
        );
        assert!(e.to_string().contains("metafly-policy/1"));
        assert!(e.to_string().contains("metafly-policy/2"));
        // A version-2 file must declare its history; version 1 must not.
        let e = load_edited(|v| v["format"] = json!("metafly-policy/2"));
        assert!(matches!(e, PolicyFileError::MissingHistory), "{e}");
        let e = load_edited(|v| v["history"] = json!({"len": 4, "layout": HISTORY_LAYOUT}));
        assert!(matches!(e, PolicyFileError::UnexpectedHistory), "{e}");
        let e = load_edited(|v| v["format"] = json!(1));
        assert!(
            matches!(e, PolicyFileError::UnsupportedFormat { .. }),
            "{e}"
        );
    }

    #[test]
    fn refuses_wrong_obs_layout_and_action_mapping() {
        let e = load_edited(|v| v["obs_layout"] = json!("drone2d-obs/0"));
        assert!(
            matches!(&e, PolicyFileError::ObsLayout { found } if found == "drone2d-obs/0"),
            "{e}"
        );
        let e = load_edited(|v| v["action_mapping"] = json!("a -> u = a"));
        assert!(matches!(e, PolicyFileError::ActionMapping { .. }), "{e}");
    }

    #[test]
    fn refuses_shapes_that_do_not_match_the_architecture() {
        let e = load_edited(|v| {
            v["actor"]["layers"][1]["w"][5]
                .as_array_mut()
                .unwrap()
                .pop()
                .map(|_| ())
                .unwrap()
        });
        assert!(
            matches!(&e, PolicyFileError::Shape { what, expected: 64, found: 63 } if what == "actor layer 1 w[5] length"),
            "{e}"
        );
        let e = load_edited(|v| v["critic"]["layers"][2]["b"] = json!([0.0, 1.0]));
        assert!(
            matches!(&e, PolicyFileError::Shape { what, expected: 1, found: 2 } if what == "critic layer 2 b length"),
            "{e}"
        );
        let e = load_edited(|v| {
            v["actor"]["layers"].as_array_mut().unwrap().pop();
        });
        assert!(
            matches!(&e, PolicyFileError::Shape { what, .. } if what == "actor layers"),
            "{e}"
        );
        let e = load_edited(|v| v["log_std"] = json!([0.0]));
        assert!(
            matches!(&e, PolicyFileError::Shape { what, .. } if what == "log_std"),
            "{e}"
        );
        let e = load_edited(|v| v["normaliser"]["var"] = json!([1.0, 1.0]));
        assert!(
            matches!(&e, PolicyFileError::Shape { what, expected: 8, found: 2 } if what == "normaliser var"),
            "{e}"
        );
        // Architecture itself: wrong observation width, wrong critic output.
        let e = load_edited(|v| v["actor"]["sizes"] = json!([10, 64, 64, 2]));
        assert!(
            matches!(e, PolicyFileError::Architecture { net: "actor", .. }),
            "{e}"
        );
        let e = load_edited(|v| v["critic"]["sizes"] = json!([8, 64, 64, 2]));
        assert!(
            matches!(e, PolicyFileError::Architecture { net: "critic", .. }),
            "{e}"
        );
        let e = load_edited(|v| v["actor"]["sizes"] = json!([8, 0, 2]));
        assert!(matches!(e, PolicyFileError::Architecture { .. }), "{e}");
    }

    #[test]
    fn refuses_non_finite_values_and_negative_variance() {
        // 1e39 is a valid JSON number but overflows f32: serde_json refuses
        // it with its position (JSON itself has no NaN or infinity).
        let e = load_edited(|v| v["actor"]["layers"][0]["w"][3][2] = json!(1e39));
        assert!(
            matches!(&e, PolicyFileError::Json { message, line, .. } if message.contains("out of range") && *line > 1),
            "{e}"
        );
        let e = load_edited(|v| v["log_std"][1] = json!(-1e300));
        assert!(
            matches!(&e, PolicyFileError::Json { message, .. } if message.contains("out of range")),
            "{e}"
        );
        let e = load_edited(|v| v["normaliser"]["var"][4] = json!(-0.25));
        assert!(
            matches!(e, PolicyFileError::NegativeVariance { dim: 4, value } if value == -0.25),
            "{e}"
        );
        // JSON has no NaN: serde_json writes it as null, which is refused as a type error.
        let e = load_edited(|v| v["normaliser"]["mean"][0] = Value::Null);
        assert!(
            matches!(
                e,
                PolicyFileError::Json {
                    kind: "policy JSON",
                    ..
                }
            ),
            "{e}"
        );
        // In memory, non-finite statistics and parameters are refused too.
        assert!(matches!(
            PolicyFileError::from(Normaliser::new([f64::NAN; 8], [1.0; 8], 1).unwrap_err()),
            PolicyFileError::NonFiniteNormaliser {
                field: "mean",
                dim: 0,
                ..
            }
        ));
        let f = sample_file(Activation::Tanh, false);
        let mut p = f.params().to_vec();
        p[7] = f32::NAN;
        let e = PolicyFile::new(
            f.model().clone(),
            p,
            Normaliser::identity(),
            Provenance::default(),
        )
        .unwrap_err();
        assert!(
            matches!(&e, PolicyFileError::NonFinite { what, .. } if what == "parameter 7"),
            "{e}"
        );
        let prov = Provenance {
            wall_time_s: f64::NAN,
            ..Provenance::default()
        };
        let e = PolicyFile::new(
            f.model().clone(),
            f.params().to_vec(),
            Normaliser::identity(),
            prov,
        )
        .unwrap_err();
        assert!(matches!(e, PolicyFileError::NonFinite { .. }), "{e}");
    }

    #[test]
    fn a_guard_model_round_trips_in_both_versions_and_bad_dynamics_are_refused() {
        let d = DynamicsParams {
            motor_gain: [0.77, 0.75],
            motor_lag_s: 0.08,
            ..DynamicsParams::default()
        };
        let g = GuardModel {
            dynamics: d,
            source: "identified in a test".into(),
        };
        for f in [sample_file(Activation::Tanh, true), history_file(8)] {
            assert!(f.guard().is_none());
            assert!(
                !f.to_json().contains("\"guard\""),
                "no field without a guard"
            );
            let guarded = f.clone().with_guard(Some(g.clone())).unwrap();
            let back = PolicyFile::from_json(guarded.to_json().as_bytes()).unwrap();
            assert_eq!(back, guarded);
            assert_eq!(back.guard(), Some(&g));
            // The network is the same one.
            assert_eq!(back.params(), f.params());
            // Dynamics outside their accepted ranges are refused, on load too.
            let mut bad = g.clone();
            bad.dynamics.mass_scale = -1.0;
            let e = f.clone().with_guard(Some(bad)).unwrap_err();
            assert!(e.to_string().contains("guard"), "{e}");
            let text = guarded
                .to_json()
                .replace("\"motor_lag_s\": 0.08", "\"motor_lag_s\": -3");
            let e = PolicyFile::from_json(text.as_bytes()).unwrap_err();
            assert!(matches!(e, PolicyFileError::Guard(_)), "{e}");
            assert!(e.to_string().contains("motor_lag_s"), "{e}");
            // An unknown field inside the guard is a schema error.
            let text = guarded.to_json().replace("\"source\"", "\"sourse\"");
            assert!(PolicyFile::from_json(text.as_bytes()).is_err());
        }
    }

    #[test]
    fn refuses_truncated_corrupt_or_unknown_json_with_position() {
        let text = sample_file(Activation::Tanh, true).to_json();
        let cut = &text.as_bytes()[..text.len() / 2];
        match PolicyFile::from_json(cut).unwrap_err() {
            PolicyFileError::Json {
                kind: "JSON",
                line,
                column,
                ..
            } => {
                assert_eq!(line, 1 + cut.iter().filter(|&&c| c == b'\n').count());
                assert!(column > 0);
            }
            e => panic!("{e}"),
        }
        let mut bad = text.clone().into_bytes();
        let at = text.find("\"seed\"").unwrap();
        bad[at + 8] = b'#';
        let e = PolicyFile::from_json(&bad).unwrap_err();
        assert!(
            matches!(e, PolicyFileError::Json { kind: "JSON", line, .. } if line > 100),
            "{e}"
        );
        assert!(e.to_string().contains("line"), "{e}");
        // The position is stated once, not repeated inside the message.
        assert_eq!(e.to_string().matches("line").count(), 1, "{e}");
        let e = PolicyFile::from_json(b"").unwrap_err();
        assert!(matches!(e, PolicyFileError::Json { .. }), "{e}");
        let e = load_edited(|v| v["normaliser"]["extra"] = json!(1));
        assert!(
            matches!(&e, PolicyFileError::Json { kind: "policy JSON", message, .. } if message.contains("extra")),
            "{e}"
        );
        let e = load_edited(|v| {
            v.as_object_mut().unwrap().remove("provenance");
        });
        assert!(
            matches!(&e, PolicyFileError::Json { message, .. } if message.contains("provenance")),
            "{e}"
        );
        let e = PolicyFile::load("/nonexistent/metafly/policy.json").unwrap_err();
        assert!(matches!(e, PolicyFileError::Read { .. }), "{e}");
    }

    #[test]
    fn save_atomic_replaces_whole_files_and_never_clobbers_on_error() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.json");
        fs::write(&path, "old contents").unwrap();
        let f = sample_file(Activation::Tanh, true);
        f.save_atomic(&path).unwrap();
        assert_eq!(PolicyFile::load(&path).unwrap(), f);

        // Renaming onto a directory fails: the directory stays, no temp file remains.
        let blocked = dir.path().join("blocked");
        fs::create_dir(&blocked).unwrap();
        fs::write(blocked.join("keep"), "x").unwrap();
        let e = f.save_atomic(&blocked).unwrap_err();
        assert!(matches!(e, PolicyFileError::Write { .. }), "{e}");
        assert!(blocked.join("keep").exists());
        // A missing directory fails before anything is written.
        assert!(f.save_atomic(dir.path().join("missing/p.json")).is_err());
        let names: Vec<_> = fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 2, "{names:?}");
        assert_eq!(PolicyFile::load(&path).unwrap(), f);
    }
}
