//! The policy's recent past: the one builder of history-aware network
//! inputs, used alike by training (one [`History`] per env lane), evaluation
//! and the companion in flight.
//!
//! Mass, motor gains, wind and above all motor lag cannot be told from one
//! observation: the same state and command give a different next state on a
//! heavier drone, and with lagging motors the thrust actually produced
//! depends on the commands of the last few steps. A window of what happened
//! lets the network infer them.
//!
//! # Layout `drone2d-hist/1`
//!
//! For a history of length `H` the network input is
//!
//! ```text
//! [ o_t (8) | Δo_1 (8), a_{t−1} (2) | Δo_2 (8), a_{t−2} (2) | … | Δo_H, a_{t−H} ]
//!   Δo_k = o_{t−k+1} − o_{t−k}
//! ```
//!
//! `o` are the drone2d observations ([`crate::sim::obs::observe`], in
//! [−1, 1]) and `a_{t−k}` the action applied after `o_{t−k}` (the clipped
//! command that drove the motors). Differences rather than raw past
//! observations, because what tells the dynamics apart is how the state
//! changed under a command, and a difference of nearby observations is tiny
//! next to their spread: normalised as raw values it would be lost.
//!
//! **Padding.** At an episode start (and after every reset) there is no
//! past: missing entries have `Δo = 0` and `a = −1`, "motors off", which is
//! what the vehicle really did during the throw's motor-off steps before a
//! policy's first command. `H = 0` is the memoryless layout: the input is
//! `o_t` alone, exactly as in `metafly-policy/1` files.
//!
//! # Layout `drone2d-hist/2`
//!
//! `drone2d-hist/1` followed by two values, `ā` (rear, front): the mean of
//! the actions applied since the history was last reset, exponentially
//! weighted with a time constant of [`MEAN_STEPS`] steps (0.5 s), bias-
//! corrected so that it is a true mean from the first step; [`PAD_ACTION`]
//! before any. The window above is too short to tell a heavy drone from a
//! light one through noisy velocities, but whatever thrust holds the drone
//! still *is* its hover thrust: at any equilibrium `ā` equals it, per
//! motor, whatever the mass, motor gains or wind. A policy that flies
//! `ā` plus a correction towards the target has integral action, and
//! learns it from labels of the true dynamics.
//!
//! # Layout `drone2d-hist/3`
//!
//! `drone2d-hist/2` followed by four values, the target errors and the
//! velocities seen at [`ZOOM`]× magnification, `clip(ZOOM · o_i, −1, 1)` for
//! `i` = 4, 5 (target), 0, 1 (velocity). Holding the target is where the
//! env's reward `1/(|o4| + 0.1) + 1/(|o5| + 0.1)` is steepest: an offset of
//! 0.01 costs 9 % of the step's reward. Normalised over everything a
//! rollout sees, such an offset is a few hundredths of an input's spread, so
//! a small network cannot give it a gain as high as AUTO's; magnified and
//! clipped it spans the input's whole range near the target and saturates
//! away from it.
//!
//! **Only control periods.** Every entry is one 60 Hz step whose command
//! the motors really followed. The env runs the throw and its motor-off
//! fall inside an episode's first `step`, so training and evaluation break
//! the history after that step ([`super::Policy::history_break`]); a
//! vehicle streams the fall at 60 Hz with the motors off, and the companion
//! resets the history at every state whose servo outputs show that the
//! motors did not follow its last setpoint. Both start the history at the
//! first state flown with the motors on.

use crate::sim::{Action, Obs, ACT_DIM, OBS_DIM};

/// Name of the input layout written into policy files with a history.
pub const HISTORY_LAYOUT: &str = "drone2d-hist/1";

/// Name of the layout that also reads the mean applied action.
pub const HISTORY_LAYOUT_MEAN: &str = "drone2d-hist/2";

/// Name of the layout that also reads the magnified target errors and
/// velocities.
pub const HISTORY_LAYOUT_ZOOM: &str = "drone2d-hist/3";

/// Magnification of the `drone2d-hist/3` inputs: errors beyond `1/ZOOM`
/// (0.05 of the normalised range, about 20 px from the target) saturate.
pub const ZOOM: f64 = 20.0;

/// The observation components `drone2d-hist/3` magnifies, in input order.
pub const ZOOMED: [usize; 4] = [4, 5, 0, 1];

/// Time constant of the mean applied action of `drone2d-hist/2` \[steps\].
pub const MEAN_STEPS: f64 = 30.0;

/// Longest history a policy file may declare (inputs grow by 10 per step;
/// 64 steps ≈ 1.07 s at 60 Hz, far beyond the slowest motor lag accepted).
pub const HISTORY_MAX: usize = 64;

/// The action that pads a history with no past ("motors off").
pub const PAD_ACTION: Action = [-1.0; ACT_DIM];

/// The history a policy consumes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct HistorySpec {
    /// Past steps kept (`H`; 0 = memoryless).
    pub len: usize,
    /// `drone2d-hist/2`: the inputs end with the mean applied action.
    pub mean: bool,
    /// `drone2d-hist/3`: after the mean come the magnified errors
    /// ([`ZOOMED`]); implies `mean`.
    pub zoom: bool,
}

impl HistorySpec {
    /// The memoryless layout (`H = 0`).
    pub const NONE: HistorySpec = HistorySpec {
        len: 0,
        mean: false,
        zoom: false,
    };

    /// A `drone2d-hist/1` history of `len` steps.
    pub fn new(len: usize) -> HistorySpec {
        HistorySpec {
            len,
            mean: false,
            zoom: false,
        }
    }

    /// A `drone2d-hist/2` history of `len` steps (`len ≥ 1`).
    pub fn with_mean(len: usize) -> HistorySpec {
        HistorySpec {
            len,
            mean: true,
            zoom: false,
        }
    }

    /// A `drone2d-hist/3` history of `len` steps (`len ≥ 1`).
    pub fn with_zoom(len: usize) -> HistorySpec {
        HistorySpec {
            len,
            mean: true,
            zoom: true,
        }
    }

    /// Network inputs of this layout: `8 + 10·H`, plus 2 with the mean,
    /// plus 4 more with the magnified errors.
    pub fn input_dim(&self) -> usize {
        OBS_DIM
            + self.len * (OBS_DIM + ACT_DIM)
            + if self.mean { ACT_DIM } else { 0 }
            + if self.zoom { ZOOMED.len() } else { 0 }
    }

    /// True for `H = 0`.
    pub fn is_none(&self) -> bool {
        self.len == 0 && !self.mean
    }

    /// The layout's name in policy files.
    pub fn layout(&self) -> &'static str {
        if self.zoom {
            HISTORY_LAYOUT_ZOOM
        } else if self.mean {
            HISTORY_LAYOUT_MEAN
        } else {
            HISTORY_LAYOUT
        }
    }

    /// The layout whose inputs number `dim` (`8 + 10·H`, `10 + 10·H` with
    /// the mean, `14 + 10·H` with the magnified errors), if any: no two
    /// share a count.
    pub fn of_input_dim(dim: usize) -> Option<HistorySpec> {
        let rest = dim.checked_sub(OBS_DIM)?;
        let per = OBS_DIM + ACT_DIM;
        match rest % per {
            0 => Some(HistorySpec::new(rest / per)),
            r if r == ACT_DIM && rest / per > 0 => Some(HistorySpec::with_mean(rest / per)),
            r if r == ACT_DIM + ZOOMED.len() && rest / per > 0 => {
                Some(HistorySpec::with_zoom(rest / per))
            }
            _ => None,
        }
    }
}

/// A ring of the last `H` (observation, applied action) pairs.
#[derive(Clone, Debug, PartialEq)]
pub struct History {
    spec: HistorySpec,
    obs: Vec<Obs>,
    actions: Vec<Action>,
    /// Index of the newest entry.
    head: usize,
    /// Entries held (≤ H).
    filled: usize,
    /// Mean applied action since the last reset (`drone2d-hist/2`).
    mean: [f64; ACT_DIM],
    /// Its bias-correction weight, `Σ λ^k` (0 = no action yet).
    weight: f64,
}

impl History {
    /// An empty history of `spec.len` steps.
    pub fn new(spec: HistorySpec) -> History {
        History {
            spec,
            obs: vec![[0.0; OBS_DIM]; spec.len],
            actions: vec![PAD_ACTION; spec.len],
            head: 0,
            filled: 0,
            mean: [0.0; ACT_DIM],
            weight: 0.0,
        }
    }

    /// The layout.
    pub fn spec(&self) -> HistorySpec {
        self.spec
    }

    /// Entries held (at most `H`).
    pub fn filled(&self) -> usize {
        self.filled
    }

    /// Forgets the past (new episode, mode change, lost link).
    pub fn reset(&mut self) {
        self.filled = 0;
        self.weight = 0.0;
    }

    /// Records that `action` was applied after observing `obs`.
    pub fn push(&mut self, obs: &Obs, action: Action) {
        if self.spec.mean {
            // Bias-corrected exponential mean: a true mean of the actions
            // seen until about MEAN_STEPS of them, then a moving one.
            self.weight = self.weight * (1.0 - 1.0 / MEAN_STEPS) + 1.0;
            for (m, &a) in self.mean.iter_mut().zip(&action) {
                *m += (a as f64 - *m) / self.weight;
            }
        }
        let h = self.spec.len;
        if h == 0 {
            return;
        }
        self.head = (self.head + 1) % h;
        self.obs[self.head] = *obs;
        self.actions[self.head] = action;
        self.filled = (self.filled + 1).min(h);
    }

    /// Writes the network input for the current observation `obs` into
    /// `out` (`spec.input_dim()` values, layout in the module docs).
    pub fn features(&self, obs: &Obs, out: &mut [f64]) {
        let h = self.spec.len;
        assert_eq!(out.len(), self.spec.input_dim(), "history feature length");
        out[..OBS_DIM].copy_from_slice(obs);
        let mut newer = *obs;
        for k in 0..h {
            let row = &mut out[OBS_DIM + k * (OBS_DIM + ACT_DIM)..][..OBS_DIM + ACT_DIM];
            if k < self.filled {
                let i = (self.head + h - k) % h;
                let older = &self.obs[i];
                for d in 0..OBS_DIM {
                    row[d] = newer[d] - older[d];
                }
                row[OBS_DIM] = self.actions[i][0] as f64;
                row[OBS_DIM + 1] = self.actions[i][1] as f64;
                newer = *older;
            } else {
                row[..OBS_DIM].fill(0.0);
                row[OBS_DIM] = PAD_ACTION[0] as f64;
                row[OBS_DIM + 1] = PAD_ACTION[1] as f64;
            }
        }
        if self.spec.mean {
            let tail = &mut out[OBS_DIM + h * (OBS_DIM + ACT_DIM)..][..ACT_DIM];
            if self.weight > 0.0 {
                tail.copy_from_slice(&self.mean);
            } else {
                tail.copy_from_slice(&PAD_ACTION.map(f64::from));
            }
        }
        if self.spec.zoom {
            let tail = &mut out[OBS_DIM + h * (OBS_DIM + ACT_DIM) + ACT_DIM..];
            for (z, &i) in tail.iter_mut().zip(&ZOOMED) {
                *z = (ZOOM * obs[i]).clamp(-1.0, 1.0);
            }
        }
    }
}

/// One [`History`] per env lane, for batched rollouts: features for every
/// lane in one flat row-major buffer.
#[derive(Clone, Debug)]
pub struct HistoryLanes {
    lanes: Vec<History>,
}

impl HistoryLanes {
    /// `n` empty histories of layout `spec`.
    pub fn new(spec: HistorySpec, n: usize) -> HistoryLanes {
        HistoryLanes {
            lanes: vec![History::new(spec); n],
        }
    }

    /// The layout.
    pub fn spec(&self) -> HistorySpec {
        self.lanes.first().map_or(HistorySpec::NONE, History::spec)
    }

    /// Lanes.
    pub fn len(&self) -> usize {
        self.lanes.len()
    }

    /// True without lanes.
    pub fn is_empty(&self) -> bool {
        self.lanes.is_empty()
    }

    /// Lane `j`'s history.
    pub fn lane(&self, j: usize) -> &History {
        &self.lanes[j]
    }

    /// Forgets lane `j`'s past (its episode ended).
    pub fn reset(&mut self, j: usize) {
        self.lanes[j].reset();
    }

    /// Records the applied actions after observing `obs` (one per lane).
    pub fn push(&mut self, obs: &[Obs], actions: &[Action]) {
        assert!(obs.len() == self.lanes.len() && actions.len() == self.lanes.len());
        for ((h, o), a) in self.lanes.iter_mut().zip(obs).zip(actions) {
            h.push(o, *a);
        }
    }

    /// Every lane's input for its current observation, row-major into
    /// `out` (resized to `lanes × input_dim`).
    pub fn features(&self, obs: &[Obs], out: &mut Vec<f64>) {
        let d = self.spec().input_dim();
        assert_eq!(obs.len(), self.lanes.len(), "one observation per lane");
        out.resize(obs.len() * d, 0.0);
        for ((h, o), row) in self.lanes.iter().zip(obs).zip(out.chunks_exact_mut(d)) {
            h.features(o, row);
        }
    }
}

/// One recorded step of a flown sequence: the observation acted on, the
/// action applied and where the step sits in its episode.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RecordedStep<'a> {
    /// Episode the step belongs to.
    pub episode: u32,
    /// Steps since the episode started (0 = the step that spans the throw).
    pub t: u32,
    /// The observation acted on.
    pub obs: &'a Obs,
    /// The action applied (clipped to [−1, 1] before it enters the history).
    pub action: Action,
}

/// The network inputs a policy with `spec` saw at every step of a recorded
/// sequence (demonstrations, a flight log), rebuilt by replaying it through
/// a [`History`] with the rules training and evaluation use: a new episode
/// or a gap in `t` forgets the past, and the episode's first step (`t = 0`)
/// breaks it. Returns `spec.input_dim()` values per step.
pub fn replay_inputs<'a>(
    spec: HistorySpec,
    steps: impl IntoIterator<Item = RecordedStep<'a>>,
) -> Vec<f64> {
    let d = spec.input_dim();
    let mut h = History::new(spec);
    let mut out = Vec::new();
    let mut last: Option<(u32, u32)> = None;
    for s in steps {
        if last != Some((s.episode, s.t.wrapping_sub(1))) {
            h.reset();
        }
        let start = out.len();
        out.resize(start + d, 0.0);
        h.features(s.obs, &mut out[start..]);
        h.push(s.obs, s.action.map(|v| v.clamp(-1.0, 1.0)));
        if s.t == 0 {
            h.reset();
        }
        last = Some((s.episode, s.t));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn o(v: f64) -> Obs {
        std::array::from_fn(|i| v + i as f64 * 0.01)
    }

    #[test]
    fn memoryless_layout_is_the_observation() {
        let h = History::new(HistorySpec::NONE);
        let mut out = vec![0.0; 8];
        h.features(&o(0.3), &mut out);
        assert_eq!(out, o(0.3).to_vec());
        assert_eq!(HistorySpec::NONE.input_dim(), OBS_DIM);
        assert_eq!(HistorySpec::of_input_dim(8), Some(HistorySpec::NONE));
        assert_eq!(HistorySpec::of_input_dim(88), Some(HistorySpec::new(8)));
        assert_eq!(HistorySpec::of_input_dim(7), None);
        assert_eq!(HistorySpec::of_input_dim(21), None);
        assert_eq!(
            HistorySpec::of_input_dim(20),
            Some(HistorySpec::with_mean(1)),
            "8 + 10 + 2: one step and the mean"
        );
    }

    #[test]
    fn features_follow_the_documented_layout() {
        let spec = HistorySpec::new(3);
        assert_eq!(spec.input_dim(), 38);
        let mut h = History::new(spec);
        let mut out = vec![f64::NAN; 38];
        // Empty: padding only.
        h.features(&o(0.5), &mut out);
        for k in 0..3 {
            let row = &out[8 + 10 * k..8 + 10 * (k + 1)];
            assert_eq!(&row[..8], &[0.0; 8]);
            assert_eq!(&row[8..], &[-1.0, -1.0]);
        }
        h.push(&o(0.1), [0.25, -0.5]);
        h.push(&o(0.2), [0.5, 0.75]);
        h.features(&o(0.4), &mut out);
        assert_eq!(&out[..8], &o(0.4));
        // k = 1: o_t − o_{t−1} = 0.4 − 0.2, a_{t−1}.
        for d in 0..8 {
            assert!((out[8 + d] - 0.2).abs() < 1e-12);
            assert!((out[18 + d] - 0.1).abs() < 1e-12);
        }
        assert_eq!(&out[16..18], &[0.5, 0.75]);
        assert_eq!(&out[26..28], &[0.25, -0.5]);
        assert_eq!(&out[28..36], &[0.0; 8]);
        assert_eq!(&out[36..38], &[-1.0, -1.0]);
    }

    #[test]
    fn the_zoom_layout_ends_with_the_magnified_errors() {
        let spec = HistorySpec::with_zoom(2);
        assert_eq!(spec.input_dim(), 34);
        assert_eq!(spec.layout(), HISTORY_LAYOUT_ZOOM);
        assert_eq!(HistorySpec::of_input_dim(34), Some(spec));
        assert_eq!(
            HistorySpec::of_input_dim(14),
            None,
            "magnified errors need a window"
        );
        let mut h = History::new(spec);
        let mut mean = History::new(HistorySpec::with_mean(2));
        h.push(&o(0.1), [0.5, -0.5]);
        mean.push(&o(0.1), [0.5, -0.5]);
        let mut obs = o(0.0);
        obs[4] = 0.01;
        obs[5] = -0.2;
        obs[0] = -0.0025;
        obs[1] = 0.5;
        let mut out = vec![f64::NAN; 34];
        let mut want = vec![0.0; 30];
        h.features(&obs, &mut out);
        mean.features(&obs, &mut want);
        assert_eq!(&out[..30], &want[..], "drone2d-hist/2 before the tail");
        assert_eq!(&out[30..], &[0.2, -1.0, -0.05, 1.0]);
        // NaN stays NaN, so that a non-finite state is refused downstream.
        obs[0] = f64::NAN;
        h.features(&obs, &mut out);
        assert!(out[32].is_nan());
    }

    #[test]
    fn the_mean_layout_ends_with_the_mean_applied_action() {
        let spec = HistorySpec::with_mean(2);
        assert_eq!(spec.input_dim(), 30);
        assert_eq!(spec.layout(), HISTORY_LAYOUT_MEAN);
        assert_eq!(HistorySpec::of_input_dim(30), Some(spec));
        assert_eq!(HistorySpec::of_input_dim(10), None, "a mean needs a window");
        let mut h = History::new(spec);
        let mut out = vec![f64::NAN; 30];
        h.features(&o(0.0), &mut out);
        assert_eq!(&out[28..], &[-1.0, -1.0], "no action yet: padding");
        // The window part is drone2d-hist/1's, unchanged.
        let mut plain = History::new(HistorySpec::new(2));
        let mut want = vec![0.0; 28];
        // Bias-corrected: a true mean of the first steps.
        h.push(&o(0.1), [0.5, -0.5]);
        plain.push(&o(0.1), [0.5, -0.5]);
        h.features(&o(0.2), &mut out);
        assert_eq!(&out[28..], &[0.5, -0.5]);
        h.push(&o(0.2), [0.0, 0.5]);
        plain.push(&o(0.2), [0.0, 0.5]);
        h.features(&o(0.3), &mut out);
        plain.features(&o(0.3), &mut want);
        assert_eq!(&out[..28], &want[..]);
        let l = 1.0 - 1.0 / MEAN_STEPS;
        let w = [(0.5 * l + 0.0) / (l + 1.0), (-0.5 * l + 0.5) / (l + 1.0)];
        assert!((out[28] - w[0]).abs() < 1e-12 && (out[29] - w[1]).abs() < 1e-12);
        // A held action becomes the mean, long after the window forgot it.
        for _ in 0..400 {
            h.push(&o(0.3), [0.3, 0.6]);
        }
        h.features(&o(0.3), &mut out);
        assert!((out[28] - 0.3).abs() < 1e-6 && (out[29] - 0.6).abs() < 1e-6);
        h.reset();
        h.features(&o(0.3), &mut out);
        assert_eq!(&out[28..], &[-1.0, -1.0], "a reset forgets the mean too");
    }

    #[test]
    fn the_ring_keeps_only_the_last_steps_and_reset_forgets() {
        let mut h = History::new(HistorySpec::new(2));
        for k in 0..5 {
            h.push(&o(k as f64), [k as f32 / 10.0, 0.0]);
        }
        assert_eq!(h.filled(), 2);
        let mut out = vec![0.0; 28];
        h.features(&o(5.0), &mut out);
        assert!((out[8] - 1.0).abs() < 1e-12 && (out[18] - 1.0).abs() < 1e-12);
        assert_eq!(out[16], 0.4f32 as f64);
        assert_eq!(out[26], 0.3f32 as f64);
        h.reset();
        assert_eq!(h.filled(), 0);
        let mut fresh = vec![0.0; 28];
        History::new(HistorySpec::new(2)).features(&o(5.0), &mut fresh);
        h.features(&o(5.0), &mut out);
        assert_eq!(out, fresh);
    }

    #[test]
    fn a_replayed_sequence_gives_the_inputs_flown() {
        for spec in [HistorySpec::new(3), HistorySpec::with_mean(3)] {
            replays_as_flown(spec);
        }
    }

    fn replays_as_flown(spec: HistorySpec) {
        // Fly two short episodes through a History as evaluation does
        // (break after the first step), with a gap in the second.
        let obs: Vec<Obs> = (0..9).map(|k| o(k as f64 / 10.0)).collect();
        let acts: Vec<Action> = (0..9).map(|k| [k as f32 / 9.0, 2.0]).collect();
        let idx = [
            (0u32, 0u32),
            (0, 1),
            (0, 2),
            (0, 3),
            (1, 0),
            (1, 1),
            (1, 2),
            (1, 4),
            (1, 5),
        ];
        let mut flown = Vec::new();
        let mut h = History::new(spec);
        for (k, &(_, t)) in idx.iter().enumerate() {
            if t == 0 || (k > 0 && idx[k - 1].1 + 1 != t) {
                h.reset();
            }
            let mut f = vec![0.0; spec.input_dim()];
            h.features(&obs[k], &mut f);
            flown.extend(f);
            h.push(&obs[k], [acts[k][0], 1.0]);
            if t == 0 {
                h.reset();
            }
        }
        let replayed = replay_inputs(
            spec,
            idx.iter()
                .enumerate()
                .map(|(k, &(episode, t))| RecordedStep {
                    episode,
                    t,
                    obs: &obs[k],
                    action: acts[k],
                }),
        );
        assert_eq!(replayed, flown);
        // Memoryless: the observations themselves.
        let plain = replay_inputs(
            HistorySpec::NONE,
            obs.iter().map(|o| RecordedStep {
                episode: 0,
                t: 1,
                obs: o,
                action: [0.0; 2],
            }),
        );
        assert_eq!(plain, obs.concat());
    }

    #[test]
    fn lanes_match_single_histories() {
        let spec = HistorySpec::new(2);
        let mut lanes = HistoryLanes::new(spec, 2);
        let mut singles = [History::new(spec), History::new(spec)];
        for t in 0..4 {
            let obs = [o(t as f64), o(-(t as f64))];
            let acts = [[0.1 * t as f32, 0.0], [0.0, -0.1 * t as f32]];
            lanes.push(&obs, &acts);
            for j in 0..2 {
                singles[j].push(&obs[j], acts[j]);
            }
            if t == 2 {
                lanes.reset(1);
                singles[1].reset();
            }
        }
        let obs = [o(9.0), o(8.0)];
        let mut flat = Vec::new();
        lanes.features(&obs, &mut flat);
        for j in 0..2 {
            let mut one = vec![0.0; 28];
            singles[j].features(&obs[j], &mut one);
            assert_eq!(&flat[28 * j..28 * (j + 1)], &one[..]);
        }
    }
}
