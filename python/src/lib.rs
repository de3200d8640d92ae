//! `metafly._metafly`: the Python extension module behind the `metafly`
//! package (PyO3, abi3 for CPython ≥ 3.9).
//!
//! It is a thin layer over the `metafly` library: the single env
//! ([`CoreEnv`], one [`Env`]), the batched env ([`CoreVecEnv`], one
//! [`VecEnv`] with Gymnasium's next-step or same-step autoreset), the
//! flight policy ([`CorePolicy`], a [`PolicyFile`] as `metafly fly` flies it), the
//! evaluation behind `metafly eval --json`, and the run-by-run split of the
//! experiments (`plan` / `run_planned` / `merge`) that `metafly.sweep`
//! fans out over Ray. The Gymnasium classes themselves are Python
//! (`pysrc/metafly/envs.py`); this module validates every input and turns
//! every library error into `ValueError` or `RuntimeError`, so no input
//! from Python can abort the interpreter. Long computations run with the
//! GIL released.

use std::path::{Path, PathBuf};

use numpy::ndarray::{Array1, Array2};
use numpy::{PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use metafly::control::guarded::{flier, guard_params, GuardChoice, Guarded};
use metafly::experiments::figures::{self, Options, RunRecord};
use metafly::experiments::recoverable::EvalLabels;
use metafly::learn::demos::{nominal_dynamics, Demonstrator};
use metafly::learn::eval::evaluate_demonstrator;
use metafly::policy::{MlpPolicy, Policy, PolicyFile};
use metafly::sim::env::{Env, StepResult};
use metafly::sim::obs::Failure;
use metafly::sim::scenario::{Scenario, SHIPPED};
use metafly::sim::vec_env::VecEnv;
use metafly::sim::{Action, Obs, ACT_DIM, OBS_DIM};

/// A scenario by shipped name (`default`, `heavy`, ...) or `.toml` path,
/// as `metafly eval --scenario` reads it.
fn scenario_arg(s: &str) -> PyResult<Scenario> {
    let r = if s.contains('/') || s.ends_with(".toml") {
        Scenario::load(Path::new(s))
    } else {
        Scenario::shipped(s)
    };
    r.map_err(|e| PyValueError::new_err(format!("scenario {s:?}: {e}")))
}

/// Names of the scenario files shipped in `sitl/scenarios/`.
#[pyfunction]
fn scenario_names() -> Vec<&'static str> {
    SHIPPED.iter().map(|(n, _)| *n).collect()
}

/// One action from Python: a float32 or float64 array (or a sequence of
/// two numbers) of shape (2,), finite. float64 values are rounded to f32,
/// the precision of the env's action space and of the reference's thrust
/// arithmetic.
fn parse_action(a: &Bound<'_, PyAny>) -> PyResult<Action> {
    let v: [f32; 2] = if let Ok(arr) = a.cast::<PyArray1<f32>>() {
        // SAFETY: two reads of a 1-D array under the GIL, with no Rust
        // reference to its data alive (a contiguous slice or an error).
        let s = unsafe { arr.as_slice() };
        match s {
            Ok(&[x, y]) => [x, y],
            Ok(s) => return Err(bad_shape(&[s.len()])),
            Err(_) => {
                let r = arr.readonly();
                let s = r.as_array();
                if s.len() != ACT_DIM {
                    return Err(bad_shape(&[s.len()]));
                }
                [s[0], s[1]]
            }
        }
    } else if let Ok(arr) = a.extract::<PyReadonlyArray1<'_, f64>>() {
        let s = arr.as_array();
        if s.len() != ACT_DIM {
            return Err(bad_shape(&[s.len()]));
        }
        [s[0] as f32, s[1] as f32]
    } else if let Ok(arr) = a.cast::<numpy::PyUntypedArray>() {
        use numpy::PyUntypedArrayMethods;
        return Err(PyValueError::new_err(format!(
            "action must be a float32 or float64 array of shape (2,), got dtype {} shape {:?}",
            arr.dtype(),
            arr.shape()
        )));
    } else if let Ok(v) = a.extract::<Vec<f64>>() {
        if v.len() != ACT_DIM {
            return Err(bad_shape(&[v.len()]));
        }
        [v[0] as f32, v[1] as f32]
    } else {
        return Err(PyValueError::new_err(format!(
            "action must be a float array of shape (2,), got {}",
            a.get_type().name()?
        )));
    };
    if !v.iter().all(|x| x.is_finite()) {
        return Err(PyValueError::new_err(format!(
            "action must be finite, got {v:?}"
        )));
    }
    Ok(v)
}

fn bad_shape(shape: &[usize]) -> PyErr {
    PyValueError::new_err(format!("action must have shape (2,), got {shape:?}"))
}

fn obs_array<'py>(py: Python<'py>, o: &Obs) -> Bound<'py, PyArray1<f64>> {
    PyArray1::from_slice(py, o)
}

/// One drone2d environment (the reference env, bit for bit, on the
/// `default` scenario).
#[pyclass(module = "metafly._metafly")]
struct CoreEnv {
    scenario: Scenario,
    env: Env,
    /// `None` before the first reset; `Some(true)` once the episode ended.
    done: Option<bool>,
    seed: u64,
    last_failure: Option<&'static str>,
}

fn failure_name(r: &StepResult) -> Option<&'static str> {
    r.failure.map(|f| match f {
        Failure::Tilt => "tilt",
        Failure::Ground => "ground",
        Failure::OutOfBox => "out_of_box",
        Failure::NonFinite => "non_finite",
    })
}

#[pymethods]
impl CoreEnv {
    #[new]
    fn new(scenario: &str) -> PyResult<Self> {
        let scenario = scenario_arg(scenario)?;
        let env = Env::new(scenario.params);
        Ok(CoreEnv {
            scenario,
            env,
            done: None,
            seed: 0,
            last_failure: None,
        })
    }

    /// Starts the episode of `seed`: the scenario's parameters for it and
    /// the draws of Python's `random.seed(seed)`. Returns the observation.
    fn reset<'py>(&mut self, py: Python<'py>, seed: u64) -> Bound<'py, PyArray1<f64>> {
        let o = self.scenario.reset(&mut self.env, seed);
        self.done = Some(false);
        self.seed = seed;
        self.last_failure = None;
        obs_array(py, &o)
    }

    /// One step: `(obs, reward, terminated, truncated)`.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        action: &Bound<'py, PyAny>,
    ) -> PyResult<(Bound<'py, PyArray1<f64>>, f64, bool, bool)> {
        match self.done {
            None => {
                return Err(PyRuntimeError::new_err(
                    "step() before reset(): call reset() first",
                ))
            }
            Some(true) => {
                return Err(PyRuntimeError::new_err(
                    "step() after the episode ended (terminated or truncated): call reset() first",
                ))
            }
            Some(false) => {}
        }
        let a = parse_action(action)?;
        let r = self.env.step(a);
        self.done = Some(r.done);
        self.last_failure = failure_name(&r);
        Ok((
            obs_array(py, &r.obs),
            r.reward,
            r.failure.is_some(),
            r.time_limit(),
        ))
    }

    /// Why the last step failed (`"tilt"`, `"ground"`, `"out_of_box"`,
    /// `"non_finite"`) or None.
    #[getter]
    fn failure(&self) -> Option<&'static str> {
        self.last_failure
    }

    /// The running episode's seed.
    #[getter]
    fn seed(&self) -> u64 {
        self.seed
    }

    /// `step()` calls in this episode.
    #[getter]
    fn steps(&self) -> u32 {
        self.env.steps()
    }

    /// The episode's step limit.
    #[getter]
    fn max_steps(&self) -> u32 {
        self.env.params().mdp.max_steps
    }

    /// The scenario's name.
    #[getter]
    fn scenario_name(&self) -> String {
        self.scenario.name.clone()
    }

    /// Box size \[px\] (width, height).
    #[getter]
    fn box_size(&self) -> (f64, f64) {
        let b = self.env.params().mdp.box_size;
        (b[0], b[1])
    }

    /// The target \[px\].
    #[getter]
    fn target(&self) -> (f64, f64) {
        let t = self.env.target();
        (t[0], t[1])
    }

    /// The three bodies' rows `[x, y, θ, vx, vy, ω]` (frame, left motor,
    /// right motor) in env units (px, y up).
    fn state<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let rows = self.env.drone().rows();
        let a = Array2::from_shape_fn((3, 6), |(i, j)| rows[i][j]);
        PyArray2::from_owned_array(py, a)
    }

    /// The episode's eight draws (as the reference files record them).
    fn draws<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = self.env.draws();
        let out = PyDict::new(py);
        for (k, v) in [
            ("drone_x0", d.drone_x0),
            ("drone_y0", d.drone_y0),
            ("angle0", d.angle0),
            ("target_x", d.target_x),
            ("target_y", d.target_y),
            ("throw_angle", d.throw_angle),
            ("throw_force", d.throw_force),
            ("throw_rotation", d.throw_rotation),
        ] {
            out.set_item(k, v)?;
        }
        Ok(out)
    }
}

/// Autoreset as Gymnasium's `AutoresetMode` defines it.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Autoreset {
    /// The step after an episode end resets that env (reward 0, flags
    /// clear, action ignored); the ending step returns the final obs.
    NextStep,
    /// The ending step resets at once and returns the new episode's first
    /// obs; the final obs goes to `final_obs`.
    SameStep,
}

/// `n` envs of one scenario over a [`VecEnv`], with output buffers that
/// Python sees as numpy arrays without copies.
#[pyclass(module = "metafly._metafly")]
struct CoreVecEnv {
    venv: VecEnv,
    mode: Autoreset,
    actions: Vec<f32>,
    hold: Vec<bool>,
    obs: Array2<f64>,
    final_obs: Array2<f64>,
    rewards: Array1<f64>,
    terminated: Array1<bool>,
    truncated: Array1<bool>,
    started: bool,
}

#[pymethods]
impl CoreVecEnv {
    #[new]
    #[pyo3(signature = (scenario, num_envs, autoreset_mode, threads=1))]
    fn new(
        scenario: &str,
        num_envs: usize,
        autoreset_mode: &str,
        threads: usize,
    ) -> PyResult<Self> {
        let scenario = scenario_arg(scenario)?;
        if num_envs == 0 {
            return Err(PyValueError::new_err("num_envs must be at least 1"));
        }
        let mode = match autoreset_mode {
            "next_step" => Autoreset::NextStep,
            "same_step" => Autoreset::SameStep,
            other => {
                return Err(PyValueError::new_err(format!(
                    "autoreset_mode {other:?}: supported are next_step and same_step"
                )))
            }
        };
        let venv = VecEnv::new(scenario, num_envs, 0, threads);
        Ok(CoreVecEnv {
            venv,
            mode,
            actions: vec![0.0; ACT_DIM * num_envs],
            hold: vec![false; num_envs],
            obs: Array2::zeros((num_envs, OBS_DIM)),
            final_obs: Array2::zeros((num_envs, OBS_DIM)),
            rewards: Array1::zeros(num_envs),
            terminated: Array1::from_elem(num_envs, false),
            truncated: Array1::from_elem(num_envs, false),
            started: false,
        })
    }

    /// Number of envs.
    #[getter]
    fn num_envs(&self) -> usize {
        self.venv.len()
    }

    /// The scenario's step limit.
    #[getter]
    fn max_steps(&self) -> u32 {
        self.venv.scenario().params.mdp.max_steps
    }

    /// Resets every env: env `j` starts the episode of seed `seed + j`
    /// (and its `k`-th later one `seed + k·n + j`).
    fn reset(&mut self, py: Python<'_>, seed: u64) {
        py.detach(|| self.venv.reset(seed));
        self.hold.fill(false);
        self.rewards.fill(0.0);
        self.terminated.fill(false);
        self.truncated.fill(false);
        for (row, o) in self.obs.rows_mut().into_iter().zip(self.venv.obs()) {
            row.into_iter().zip(o).for_each(|(d, s)| *d = *s);
        }
        self.started = true;
    }

    /// Steps every env with `actions` (float32 or float64, shape (n, 2),
    /// finite); the results are in the buffers. Returns whether some
    /// episode ended.
    fn step(&mut self, py: Python<'_>, actions: &Bound<'_, PyAny>) -> PyResult<bool> {
        if !self.started {
            return Err(PyRuntimeError::new_err(
                "step() before reset(): call reset() first",
            ));
        }
        let n = self.venv.len();
        let check = |shape: &[usize]| -> PyResult<()> {
            if shape != [n, ACT_DIM] {
                return Err(PyValueError::new_err(format!(
                    "actions must have shape ({n}, 2), got {shape:?}"
                )));
            }
            Ok(())
        };
        if let Ok(a) = actions.extract::<PyReadonlyArray2<'_, f32>>() {
            check(a.as_array().shape())?;
            let v = a.as_array();
            for (d, s) in self.actions.iter_mut().zip(v.iter()) {
                *d = *s;
            }
        } else if let Ok(a) = actions.extract::<PyReadonlyArray2<'_, f64>>() {
            check(a.as_array().shape())?;
            let v = a.as_array();
            for (d, s) in self.actions.iter_mut().zip(v.iter()) {
                *d = *s as f32;
            }
        } else if let Ok(a) = actions.cast::<numpy::PyUntypedArray>() {
            use numpy::PyUntypedArrayMethods;
            return Err(PyValueError::new_err(format!(
                "actions must be a float32 or float64 array of shape ({n}, 2), got dtype {} shape {:?}",
                a.dtype(),
                a.shape()
            )));
        } else {
            return Err(PyValueError::new_err(format!(
                "actions must be a numpy float array of shape ({n}, 2), got {}",
                actions.get_type().name()?
            )));
        }
        if let Some(k) = self.actions.iter().position(|x| !x.is_finite()) {
            return Err(PyValueError::new_err(format!(
                "actions must be finite: env {} has {}",
                k / ACT_DIM,
                self.actions[k]
            )));
        }
        let (venv, acts, hold) = (&mut self.venv, &self.actions, &self.hold);
        py.detach(|| venv.step_holding(acts, hold));
        let mut any_done = false;
        for j in 0..n {
            self.rewards[j] = self.venv.rewards()[j];
            self.terminated[j] = self.venv.terminated()[j];
            self.truncated[j] = self.venv.truncated()[j];
            let done = self.venv.done(j);
            any_done |= done;
            let src = match (self.mode, self.venv.terminal_obs(j)) {
                (Autoreset::NextStep, Some(t)) => t,
                (Autoreset::SameStep, Some(t)) => {
                    for (d, s) in self.final_obs.row_mut(j).iter_mut().zip(t) {
                        *d = *s;
                    }
                    &self.venv.obs()[j]
                }
                (_, None) => &self.venv.obs()[j],
            };
            for (d, s) in self.obs.row_mut(j).iter_mut().zip(src) {
                *d = *s;
            }
            self.hold[j] = self.mode == Autoreset::NextStep && done;
        }
        Ok(any_done)
    }

    /// Observations (n, 8), overwritten by every step and reset.
    #[getter]
    fn obs<'py>(this: Bound<'py, Self>) -> Bound<'py, PyArray2<f64>> {
        let a = &this.borrow().obs;
        // SAFETY: the buffer lives as long as `this` (the array's base) and
        // is never reallocated, only overwritten in place.
        let arr = unsafe { PyArray2::borrow_from_array(a, this.clone().into_any()) };
        arr.readwrite().make_nonwriteable();
        arr
    }

    /// Final observations (n, 8) of the envs that ended at the last step
    /// (same-step mode; other rows are stale).
    #[getter]
    fn final_obs<'py>(this: Bound<'py, Self>) -> Bound<'py, PyArray2<f64>> {
        let a = &this.borrow().final_obs;
        // SAFETY: as for `obs`.
        let arr = unsafe { PyArray2::borrow_from_array(a, this.clone().into_any()) };
        arr.readwrite().make_nonwriteable();
        arr
    }

    /// Rewards (n,) of the last step.
    #[getter]
    fn rewards<'py>(this: Bound<'py, Self>) -> Bound<'py, PyArray1<f64>> {
        let a = &this.borrow().rewards;
        // SAFETY: as for `obs`.
        let arr = unsafe { PyArray1::borrow_from_array(a, this.clone().into_any()) };
        arr.readwrite().make_nonwriteable();
        arr
    }

    /// Terminated flags (n,) of the last step (failure).
    #[getter]
    fn terminated<'py>(this: Bound<'py, Self>) -> Bound<'py, PyArray1<bool>> {
        let a = &this.borrow().terminated;
        // SAFETY: as for `obs`.
        let arr = unsafe { PyArray1::borrow_from_array(a, this.clone().into_any()) };
        arr.readwrite().make_nonwriteable();
        arr
    }

    /// Truncated flags (n,) of the last step (time limit).
    #[getter]
    fn truncated<'py>(this: Bound<'py, Self>) -> Bound<'py, PyArray1<bool>> {
        let a = &this.borrow().truncated;
        // SAFETY: as for `obs`.
        let arr = unsafe { PyArray1::borrow_from_array(a, this.clone().into_any()) };
        arr.readwrite().make_nonwriteable();
        arr
    }

    /// The seed of env `j`'s running episode.
    fn episode_seed(&self, j: usize) -> PyResult<u64> {
        if j >= self.venv.len() {
            return Err(PyValueError::new_err(format!(
                "env {j} of {}",
                self.venv.len()
            )));
        }
        Ok(self.venv.episode_seed(j))
    }
}

/// A deterministic flight policy loaded from a policy file (version 1, or
/// version 2 with a history that `act_one` keeps step by step), flown as
/// `metafly fly` flies it: guarded by AUTO's planner on the file's model
/// when it carries one.
#[pyclass(module = "metafly._metafly")]
struct CorePolicy {
    file: PolicyFile,
    policy: MlpPolicy,
    /// What flies when the file carries a guard model.
    guarded: Option<Guarded>,
    path: String,
}

impl CorePolicy {
    /// What flies: the guarded policy, else the network.
    fn flier(&mut self) -> &mut dyn Policy {
        match &mut self.guarded {
            Some(g) => g,
            None => &mut self.policy,
        }
    }
}

fn check_obs_row(row: &[f64], k: usize) -> PyResult<Obs> {
    let mut o = [0.0; OBS_DIM];
    o.copy_from_slice(row);
    if !o.iter().all(|v| v.is_finite()) {
        return Err(PyValueError::new_err(format!(
            "observation {k} is not finite: {o:?}"
        )));
    }
    Ok(o)
}

#[pymethods]
impl CorePolicy {
    #[new]
    fn new(path: PathBuf) -> PyResult<Self> {
        let f = PolicyFile::load(&path).map_err(|e| {
            PyValueError::new_err(format!("policy {}: {}", path.display(), chain(&e)))
        })?;
        Ok(CorePolicy {
            policy: f.policy(),
            guarded: f
                .guard()
                .map(|g| Guarded::new(f.policy(), &guard_params(g))),
            file: f,
            path: path.display().to_string(),
        })
    }

    /// The file it was loaded from.
    #[getter]
    fn path(&self) -> String {
        self.path.clone()
    }

    /// Past steps the policy reads (0 for a memoryless policy).
    #[getter]
    fn history(&self) -> usize {
        self.policy.history_spec().len
    }

    /// Forgets the history (call at each episode start).
    fn reset(&mut self) {
        self.flier().reset();
    }

    /// Whether AUTO's planner on the file's vehicle model flies the
    /// recoveries (a file `metafly adapt` guarded).
    #[getter]
    fn guarded(&self) -> bool {
        self.file.guard().is_some()
    }

    /// Forgets the history after an episode's first step, which in the env
    /// spans the throw and the motor-off fall (what `metafly eval` and the
    /// companion do); a no-op for a memoryless policy.
    fn history_break(&mut self) {
        self.flier().history_break();
    }

    /// The action (2,) float32 for one observation (8,).
    fn act_one<'py>(
        &mut self,
        py: Python<'py>,
        obs: PyReadonlyArray1<'py, f64>,
    ) -> PyResult<Bound<'py, PyArray1<f32>>> {
        let v = obs.as_array();
        if v.len() != OBS_DIM {
            return Err(PyValueError::new_err(format!(
                "observation must have shape (8,), got ({},)",
                v.len()
            )));
        }
        let row: Vec<f64> = v.iter().copied().collect();
        let o = check_obs_row(&row, 0)?;
        Ok(PyArray1::from_slice(py, &self.flier().act(&o)))
    }

    /// Actions (n, 2) float32 for observations (n, 8).
    fn act_batch<'py>(
        &mut self,
        py: Python<'py>,
        obs: PyReadonlyArray2<'py, f64>,
    ) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let v = obs.as_array();
        if v.ncols() != OBS_DIM {
            return Err(PyValueError::new_err(format!(
                "observations must have shape (n, 8), got {:?}",
                v.shape()
            )));
        }
        if self.file.guard().is_some() {
            // The guard keeps a plan and a motor filter between steps.
            return Err(PyValueError::new_err(format!(
                "{}: the policy is guarded by AUTO's planner, which keeps a plan between steps; act on one observation per step (and reset() at each episode start), not on a batch",
                self.path
            )));
        }
        let history = self.policy.history_spec().len;
        if history > 0 {
            // Rows of a batch are not one flight's consecutive steps.
            return Err(PyValueError::new_err(format!(
                "{}: the policy reads a history of {history} past steps; act on one observation per step (and reset() at each episode start), not on a batch",
                self.path
            )));
        }
        let rows: Vec<Obs> = v
            .rows()
            .into_iter()
            .enumerate()
            .map(|(k, r)| check_obs_row(&r.iter().copied().collect::<Vec<_>>(), k))
            .collect::<PyResult<_>>()?;
        let policy = &mut self.policy;
        let out: Vec<Action> = py.detach(|| rows.iter().map(|o| policy.act(o)).collect());
        let a = Array2::from_shape_fn((out.len(), ACT_DIM), |(i, j)| out[i][j]);
        Ok(PyArray2::from_owned_array(py, a))
    }
}

/// `metafly eval --json`'s object, as JSON text: `policy` is a policy file
/// path, `auto` or `auto-nominal`, or `loaded` a loaded policy (then
/// `policy` is its name).
/// The recoverability label fields compare with `labels`, else with the
/// scenario's file under `results_dir` when it exists; what the CLI would
/// print as notes is under `_notes`.
#[pyfunction]
#[pyo3(signature = (policy, scenario, episodes, seed, loaded=None, labels=None, results_dir="docs/results"))]
#[allow(clippy::too_many_arguments)]
fn evaluate_json(
    py: Python<'_>,
    policy: &str,
    scenario: &str,
    episodes: usize,
    seed: u64,
    loaded: Option<PyRef<'_, CorePolicy>>,
    labels: Option<std::path::PathBuf>,
    results_dir: &str,
) -> PyResult<String> {
    if episodes == 0 {
        return Err(PyValueError::new_err("episodes must be positive"));
    }
    let scenario = scenario_arg(scenario)?;
    let file = match &loaded {
        Some(p) => Some(p.file.clone()),
        None if policy == "auto" || policy == "auto-nominal" => None,
        None => Some(
            PolicyFile::load(policy)
                .map_err(|e| PyValueError::new_err(format!("policy {policy}: {}", chain(&e))))?,
        ),
    };
    let guarded = file.as_ref().is_some_and(|f| f.guard().is_some());
    let mut owned: Option<Box<dyn Policy>> = file.as_ref().map(|f| flier(f, GuardChoice::FromFile));
    let (s, outcomes) = py.detach(|| {
        let mut d = match &mut owned {
            Some(p) => Demonstrator::Policy(&mut **p),
            None if policy == "auto-nominal" => Demonstrator::AutoModel(nominal_dynamics()),
            None => Demonstrator::Auto,
        };
        evaluate_demonstrator(&mut d, &scenario, seed, episodes)
    });
    let failed: Vec<u64> = outcomes
        .iter()
        .filter(|o| o.failure.is_some())
        .map(|o| o.seed)
        .collect();
    let marks = EvalLabels::for_outcomes(
        labels.as_deref(),
        Path::new(results_dir),
        &scenario.name,
        &outcomes,
    )
    .map_err(|e| PyValueError::new_err(chain(&e)))?;
    let mut v = serde_json::to_value(&s).map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
    v["failed_seeds"] = failed.into();
    marks.add_json(&mut v);
    v["_notes"] = marks.notes.clone().into();
    v["policy"] = policy.into();
    v["guard"] = guarded.then_some("policy file").into();
    v["scenario"] = scenario.name.clone().into();
    Ok(v.to_string())
}

#[allow(clippy::too_many_arguments)]
fn options(
    quick: bool,
    seeds: Option<usize>,
    out_dir: PathBuf,
    expert: PathBuf,
    policy: Option<PathBuf>,
    threads: usize,
) -> PyResult<Options> {
    if threads == 0 {
        return Err(PyValueError::new_err("threads must be positive"));
    }
    Ok(Options {
        quick,
        seeds,
        out_dir,
        expert,
        policy,
        threads,
    })
}

fn experiment_err(e: figures::ExperimentError) -> PyErr {
    PyRuntimeError::new_err(chain(&e))
}

/// An error and every cause below it, each once (as `metafly` prints
/// them): the library's errors name a file and leave the OS error to
/// `source()`.
fn chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        s.push_str(": ");
        s.push_str(&c.to_string());
        cause = c.source();
    }
    s
}

/// Names of the experiments that split into independent runs.
#[pyfunction]
fn sweepable() -> Vec<&'static str> {
    figures::SWEEPABLE.to_vec()
}

/// The runs of experiment `name` in serial order: `[(index, label, seed)]`.
#[pyfunction]
#[pyo3(signature = (name, quick, seeds, out_dir, expert, policy=None, threads=1))]
#[allow(clippy::too_many_arguments)]
fn experiment_plan(
    py: Python<'_>,
    name: &str,
    quick: bool,
    seeds: Option<usize>,
    out_dir: PathBuf,
    expert: PathBuf,
    policy: Option<PathBuf>,
    threads: usize,
) -> PyResult<Vec<(usize, String, u64)>> {
    let o = options(quick, seeds, out_dir, expert, policy, threads)?;
    let p = py
        .detach(|| figures::plan(name, &o, &mut |_| {}))
        .map_err(experiment_err)?;
    Ok(p.into_iter().map(|r| (r.index, r.label, r.seed)).collect())
}

/// Runs run `index` of the plan; returns its record as text
/// (`metafly-run-record/1`, exact).
#[pyfunction]
#[pyo3(signature = (name, index, quick, seeds, out_dir, expert, policy=None, threads=1))]
#[allow(clippy::too_many_arguments)]
fn experiment_run(
    py: Python<'_>,
    name: &str,
    index: usize,
    quick: bool,
    seeds: Option<usize>,
    out_dir: PathBuf,
    expert: PathBuf,
    policy: Option<PathBuf>,
    threads: usize,
) -> PyResult<String> {
    let o = options(quick, seeds, out_dir, expert, policy, threads)?;
    py.detach(|| figures::run_planned(name, &o, index, &mut |_| {}))
        .map(|r| r.encode())
        .map_err(experiment_err)
}

/// A report as a dict: `name`, `lines`, `checks` [(what, passed)], `files`.
fn report_dict<'py>(py: Python<'py>, r: &figures::Report) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("name", &r.name)?;
    d.set_item("lines", &r.lines)?;
    let checks: Vec<(String, bool)> = r
        .checks
        .iter()
        .map(|c| (c.what.clone(), c.passed))
        .collect();
    d.set_item("checks", checks)?;
    let files: Vec<String> = r.files.iter().map(|f| f.display().to_string()).collect();
    d.set_item("files", files)?;
    Ok(d)
}

/// Writes the experiment's CSV/PNG from run records (plan order; missing
/// runs left out), as the serial run does; returns the report.
#[pyfunction]
#[pyo3(signature = (name, records, quick, seeds, out_dir, expert, policy=None, threads=1))]
#[allow(clippy::too_many_arguments)]
fn experiment_merge<'py>(
    py: Python<'py>,
    name: &str,
    records: Vec<String>,
    quick: bool,
    seeds: Option<usize>,
    out_dir: PathBuf,
    expert: PathBuf,
    policy: Option<PathBuf>,
    threads: usize,
) -> PyResult<Bound<'py, PyDict>> {
    let o = options(quick, seeds, out_dir, expert, policy, threads)?;
    let recs: Vec<RunRecord> = records
        .iter()
        .map(|t| RunRecord::decode(t))
        .collect::<Result<_, _>>()
        .map_err(|e| PyValueError::new_err(e.to_string()))?;
    let r = py
        .detach(|| figures::merge(name, &o, &recs, &mut |_| {}))
        .map_err(experiment_err)?;
    report_dict(py, &r)
}

/// The whole experiment in this process, exactly as `metafly experiment
/// NAME` runs it (the serial reference of a sweep).
#[pyfunction]
#[pyo3(signature = (name, quick, seeds, out_dir, expert, policy=None, threads=1))]
#[allow(clippy::too_many_arguments)]
fn experiment_serial<'py>(
    py: Python<'py>,
    name: &str,
    quick: bool,
    seeds: Option<usize>,
    out_dir: PathBuf,
    expert: PathBuf,
    policy: Option<PathBuf>,
    threads: usize,
) -> PyResult<Bound<'py, PyDict>> {
    let o = options(quick, seeds, out_dir, expert, policy, threads)?;
    let r = py
        .detach(|| figures::run(name, &o, &mut |_| {}))
        .map_err(experiment_err)?;
    report_dict(py, &r)
}

#[pymodule]
fn _metafly(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<CoreEnv>()?;
    m.add_class::<CoreVecEnv>()?;
    m.add_class::<CorePolicy>()?;
    m.add_function(wrap_pyfunction!(scenario_names, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate_json, m)?)?;
    m.add_function(wrap_pyfunction!(sweepable, m)?)?;
    m.add_function(wrap_pyfunction!(experiment_plan, m)?)?;
    m.add_function(wrap_pyfunction!(experiment_run, m)?)?;
    m.add_function(wrap_pyfunction!(experiment_merge, m)?)?;
    m.add_function(wrap_pyfunction!(experiment_serial, m)?)?;
    m.add("OBS_DIM", OBS_DIM)?;
    m.add("ACT_DIM", ACT_DIM)?;
    Ok(())
}
