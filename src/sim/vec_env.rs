//! Many environments stepped together over threads, with auto-reset, for
//! rollouts (PPO, GAIL, evaluation).
//!
//! `VecEnv::step(actions)` steps env `j` with `actions[j]` for every `j`,
//! resets every env whose episode ended, and leaves per env: the next
//! observation (the reset observation after an episode end, as SB3's
//! `VecEnv` does), the reward, `terminated` (failure), `truncated` (time
//! limit without failure; PPO bootstraps from [`VecEnv::terminal_obs`] then,
//! as SB3 does with `TimeLimit.truncated`), and the finished episodes'
//! statistics.
//!
//! **Seeds.** Env `j` of `n`, in its `k`-th episode (k = 0, 1, ...), runs the
//! scenario's episode with seed `base_seed + k·n + j` (wrapping u64). The
//! first round thus covers the consecutive seeds `base_seed .. base_seed+n`
//! (base 1000 with 200 envs is the reference evaluation set 1000–1199), and
//! every seed a single env or Python would use is reachable. Each env's
//! sequence depends only on `(base_seed, n, j)`, so results are bit-identical
//! for every thread count.
//!
//! **Lanes.** Envs are stepped in groups of [`LANES`] = 8 on one
//! [`EnvLanes<8>`] each (one core advances eight worlds at once; the
//! remainder of `n` uses groups of 4, 2 and 1). A lane equals its scalar
//! [`Env`] bit for bit, and each lane is reset with its own episode's
//! parameters, so the grouping changes no result.
//!
//! **Threads.** Envs are split into contiguous chunks of whole lane groups
//! (a few chunks per thread).
//! Each step, the calling thread and persistent workers claim chunks from a
//! shared counter until none are left, so a worker the OS has not scheduled
//! yet delays nothing: the caller steps its chunks too. Workers spin for a
//! short while after each step (a rollout step is only tens of µs of
//! physics, below the cost of a futex wake-up) and then park, so an idle
//! `VecEnv` uses no CPU. Which thread steps which chunk does not affect any
//! result. Stepping allocates nothing.

use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

use super::env::{python_draws, Env, EnvLanes};
use super::obs::Failure;
use super::params::TaskParams;
use super::scenario::Scenario;
use super::{Action, Obs, ACT_DIM, OBS_DIM};
use crate::frames::PX_PER_M;

/// How an episode ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EpisodeEnd {
    /// Reached `max_steps` without failing (truncated).
    TimeLimit,
    /// Failed (terminated), naming why.
    Failure(Failure),
}

/// Statistics of one finished episode, for learning curves.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpisodeStats {
    /// Index of the env that ran it.
    pub env: usize,
    /// Its episode seed (see the module docs for the rule).
    pub seed: u64,
    /// Sum of rewards.
    pub ret: f64,
    /// Number of `step()` calls.
    pub len: u32,
    /// Time limit or failure kind.
    pub end: EpisodeEnd,
    /// Distance from the frame centre to the target at the end [m].
    pub final_distance_m: f64,
}

/// Bookkeeping of one env's running episode.
#[derive(Clone, Debug)]
struct Slot {
    /// Episodes finished so far (`k` of the seed rule).
    episode: u64,
    seed: u64,
    ret: f64,
    len: u32,
    /// The episode's actions so far: [`VecEnv::env`] rebuilds a scalar
    /// [`Env`] by replaying them (a lane equals its scalar env bit for bit).
    log: Vec<Action>,
}

/// Envs one core steps together: groups of [`LANES`], and narrower groups
/// for the remainder of `n`.
#[derive(Clone, Debug)]
#[allow(clippy::large_enum_variant)] // at most three narrow groups per VecEnv
enum Group {
    W8(EnvLanes<8>),
    W4(EnvLanes<4>),
    W2(EnvLanes<2>),
    W1(EnvLanes<1>),
}

/// Runs `$body` with `$l` bound to the group's `EnvLanes<L>`, whatever `L`.
macro_rules! on_group {
    ($g:expr, $l:ident => $body:expr) => {
        match $g {
            Group::W8($l) => $body,
            Group::W4($l) => $body,
            Group::W2($l) => $body,
            Group::W1($l) => $body,
        }
    };
}

/// The lane width of the full groups.
pub const LANES: usize = 8;

impl Group {
    fn new(width: usize, params: TaskParams) -> Self {
        match width {
            8 => Group::W8(EnvLanes::new(params)),
            4 => Group::W4(EnvLanes::new(params)),
            2 => Group::W2(EnvLanes::new(params)),
            1 => Group::W1(EnvLanes::new(params)),
            _ => unreachable!("group widths are 8, 4, 2 or 1"),
        }
    }

    fn width(&self) -> usize {
        on_group!(self, l => lane_count(l))
    }
}

fn lane_count<const L: usize>(_: &EnvLanes<L>) -> usize {
    L
}

/// The group widths for `n` envs: full groups of [`LANES`], then the
/// remainder as 4 + 2 + 1 lanes. Measured (`metafly bench sim`): a narrow
/// group costs less per call than a padded full one, except for 7 envs
/// where the two are within a few per cent.
fn group_widths(n: usize) -> Vec<usize> {
    let mut w = vec![LANES; n / LANES];
    for bit in [4, 2, 1] {
        if (n % LANES) & bit != 0 {
            w.push(bit);
        }
    }
    w
}

/// Starts episode `seed` of `scenario` in `lane`, as [`Scenario::reset`]
/// does for a scalar env.
fn reset_lane<const L: usize>(
    lanes: &mut EnvLanes<L>,
    lane: usize,
    scenario: &Scenario,
    seed: u64,
) -> Obs {
    let p = scenario.episode_params(seed);
    lanes.reset_lane(lane, p, python_draws(seed, &p.mdp), seed)
}

/// Room for a whole default episode's actions, reserved up front so that
/// stepping never allocates; longer episodes grow the log once.
const LOG_RESERVE: usize = 1024;

/// A chunk's per-env state and per-step buffers (indexed from the chunk's
/// first env).
struct Bufs {
    /// Index of the chunk's first env.
    start: usize,
    slots: Vec<Slot>,
    actions: Vec<Action>,
    obs: Vec<Obs>,
    rewards: Vec<f64>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    terminal_obs: Vec<Obs>,
    finished: Vec<EpisodeStats>,
}

/// The envs one thread steps at a time, with its share of the buffers.
struct Chunk {
    groups: Vec<Group>,
    b: Bufs,
}

/// `base + k·n + j`, wrapping.
fn episode_seed(base: u64, n: usize, j: usize, k: u64) -> u64 {
    base.wrapping_add(k.wrapping_mul(n as u64))
        .wrapping_add(j as u64)
}

/// Steps one group whose first env is `off` in the chunk and handles its
/// episode ends: statistics, the next seed, the reset.
fn step_group<const L: usize>(
    lanes: &mut EnvLanes<L>,
    b: &mut Bufs,
    off: usize,
    scenario: &Scenario,
    base: u64,
    n: usize,
) {
    let actions: [Action; L] = std::array::from_fn(|k| b.actions[off + k]);
    let results = lanes.step(&actions);
    for (k, r) in results.iter().enumerate() {
        let i = off + k;
        let slot = &mut b.slots[i];
        slot.ret += r.reward;
        slot.len += 1;
        b.rewards[i] = r.reward;
        b.terminated[i] = r.failure.is_some();
        b.truncated[i] = r.time_limit();
        if r.done {
            b.terminal_obs[i] = r.obs;
            let s = lanes.frame_state(k);
            let t = lanes.target(k);
            b.finished.push(EpisodeStats {
                env: b.start + i,
                seed: slot.seed,
                ret: slot.ret,
                len: slot.len,
                end: r.failure.map_or(EpisodeEnd::TimeLimit, EpisodeEnd::Failure),
                final_distance_m: (s.x - t[0]).hypot(s.y - t[1]) / PX_PER_M,
            });
            slot.episode += 1;
            slot.seed = episode_seed(base, n, b.start + i, slot.episode);
            slot.ret = 0.0;
            slot.len = 0;
            slot.log.clear();
            b.obs[i] = reset_lane(lanes, k, scenario, slot.seed);
        } else {
            slot.log.push(actions[k]);
            b.obs[i] = r.obs;
        }
    }
}

impl Chunk {
    fn new(scenario: &Scenario, start: usize, widths: &[usize]) -> Self {
        let len: usize = widths.iter().sum();
        let reserve = (scenario.params.mdp.max_steps as usize).min(LOG_RESERVE);
        let slots = (0..len)
            .map(|_| Slot {
                episode: 0,
                seed: 0,
                ret: 0.0,
                len: 0,
                log: Vec::with_capacity(reserve),
            })
            .collect();
        Chunk {
            groups: widths
                .iter()
                .map(|&w| Group::new(w, scenario.params))
                .collect(),
            b: Bufs {
                start,
                slots,
                actions: vec![[0.0; ACT_DIM]; len],
                obs: vec![[0.0; OBS_DIM]; len],
                rewards: vec![0.0; len],
                terminated: vec![false; len],
                truncated: vec![false; len],
                terminal_obs: vec![[0.0; OBS_DIM]; len],
                // At most one episode per env ends per step: never reallocates.
                finished: Vec::with_capacity(len),
            },
        }
    }

    fn len(&self) -> usize {
        self.b.slots.len()
    }

    fn reset(&mut self, scenario: &Scenario, base: u64, n: usize) {
        let b = &mut self.b;
        b.finished.clear();
        let mut off = 0;
        for g in &mut self.groups {
            on_group!(g, l => {
                for k in 0..lane_count(l) {
                    let i = off + k;
                    let slot = &mut b.slots[i];
                    slot.episode = 0;
                    slot.seed = episode_seed(base, n, b.start + i, 0);
                    slot.ret = 0.0;
                    slot.len = 0;
                    slot.log.clear();
                    b.obs[i] = reset_lane(l, k, scenario, slot.seed);
                    b.rewards[i] = 0.0;
                    b.terminated[i] = false;
                    b.truncated[i] = false;
                }
                off += lane_count(l);
            });
        }
    }

    fn step(&mut self, scenario: &Scenario, base: u64, n: usize) {
        self.b.finished.clear();
        let mut off = 0;
        for g in &mut self.groups {
            on_group!(g, l => step_group(l, &mut self.b, off, scenario, base, n));
            off += g.width();
        }
    }

    /// The group holding the chunk's env `i`, and its lane there.
    fn lane_of(&self, i: usize) -> (&Group, usize) {
        let mut off = 0;
        for g in &self.groups {
            if i < off + g.width() {
                return (g, i - off);
            }
            off += g.width();
        }
        unreachable!("groups cover every env of the chunk")
    }
}

/// Keeps the chunks on separate cache lines: their locks are written by
/// different threads every step.
#[repr(align(128))]
struct Padded(Mutex<Chunk>);

/// State shared between the caller and the workers.
struct Shared {
    scenario: Scenario,
    n: usize,
    chunks: Vec<Padded>,
    /// Bumped once per step; parked or spinning workers wake on a change.
    generation: AtomicU64,
    /// The base seed of the seed rule.
    base_seed: AtomicU64,
    /// Next chunk index to claim in the current step (≥ chunks.len(): none left).
    next: AtomicUsize,
    /// Chunks finished in the current step.
    done: AtomicUsize,
    shutdown: AtomicBool,
    /// Set by a worker that panicked.
    failed: AtomicBool,
    spin: Duration,
}

impl Shared {
    fn lock(&self, i: usize) -> MutexGuard<'_, Chunk> {
        // A poisoned chunk means a worker panicked mid-step; `failed` reports it.
        self.chunks[i].0.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Claims and steps chunks until none are left.
    fn work(&self) {
        loop {
            let c = self.next.fetch_add(1, Ordering::AcqRel);
            if c >= self.chunks.len() {
                return;
            }
            let done = Done(self);
            let base = self.base_seed.load(Ordering::Acquire);
            self.lock(c).step(&self.scenario, base, self.n);
            drop(done);
        }
    }
}

/// Counts a claimed chunk as done even when its step panics, so the caller
/// never waits forever.
struct Done<'a>(&'a Shared);

impl Drop for Done<'_> {
    fn drop(&mut self) {
        if thread::panicking() {
            self.0.failed.store(true, Ordering::Release);
        }
        self.0.done.fetch_add(1, Ordering::AcqRel);
    }
}

fn worker(shared: Arc<Shared>) {
    // Workers start before the first step, at generation 0; loading the
    // counter here instead could miss a step published before this line.
    let mut seen = 0;
    loop {
        let mut spun_since = None;
        let mut spins = 0u32;
        loop {
            if shared.shutdown.load(Ordering::Acquire) {
                return;
            }
            let g = shared.generation.load(Ordering::Acquire);
            if g != seen {
                seen = g;
                break;
            }
            spins = spins.wrapping_add(1);
            if !spins.is_multiple_of(64) {
                std::hint::spin_loop();
                continue;
            }
            let now = Instant::now();
            let since = *spun_since.get_or_insert(now);
            if now.duration_since(since) >= shared.spin {
                // An unpark issued after the generation bump makes this return.
                thread::park();
            } else {
                // Let a descheduled caller or another process have the core.
                thread::yield_now();
            }
        }
        shared.work();
    }
}

/// `n` environments of one scenario, stepped together.
pub struct VecEnv {
    shared: Arc<Shared>,
    workers: Vec<JoinHandle<()>>,
    base_seed: u64,
    obs: Vec<Obs>,
    rewards: Vec<f64>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    terminal_obs: Vec<Obs>,
    finished: Vec<EpisodeStats>,
}

/// How long workers spin for the next step before parking, by default.
pub const DEFAULT_SPIN: Duration = Duration::from_micros(200);
/// Chunks per thread (with more than one thread).
const CHUNKS_PER_THREAD: usize = 4;

impl VecEnv {
    /// `n` envs of `scenario` on `threads` threads (0 = one per available
    /// core; capped at `n`), reset to their first episodes (seeds
    /// `base_seed .. base_seed + n`).
    ///
    /// # Panics
    /// If `n` is 0 or a worker thread cannot be spawned.
    pub fn new(scenario: Scenario, n: usize, base_seed: u64, threads: usize) -> Self {
        Self::with_spin(scenario, n, base_seed, threads, DEFAULT_SPIN)
    }

    /// Like [`VecEnv::new`] with the workers' spin time before parking.
    pub fn with_spin(
        scenario: Scenario,
        n: usize,
        base_seed: u64,
        threads: usize,
        spin: Duration,
    ) -> Self {
        assert!(n > 0, "a VecEnv needs at least one env");
        let threads = if threads == 0 {
            thread::available_parallelism().map_or(1, |t| t.get())
        } else {
            threads
        }
        .min(n);
        // One chunk per thread would leave the caller waiting for a worker
        // the OS has not scheduled; a few per thread let it take over.
        // Chunks hold whole lane groups, so a group is never split.
        let widths = group_widths(n);
        let n_chunks = if threads == 1 {
            1
        } else {
            (CHUNKS_PER_THREAD * threads).min(widths.len())
        };
        let mut chunks = Vec::with_capacity(n_chunks);
        let (mut start, mut g) = (0, 0);
        for c in 0..n_chunks {
            let count = widths.len() / n_chunks + usize::from(c < widths.len() % n_chunks);
            let w = &widths[g..g + count];
            chunks.push(Padded(Mutex::new(Chunk::new(&scenario, start, w))));
            start += w.iter().sum::<usize>();
            g += count;
        }
        let shared = Arc::new(Shared {
            scenario,
            n,
            chunks,
            generation: AtomicU64::new(0),
            base_seed: AtomicU64::new(base_seed),
            next: AtomicUsize::new(n_chunks),
            done: AtomicUsize::new(0),
            shutdown: AtomicBool::new(false),
            failed: AtomicBool::new(false),
            spin,
        });
        let workers = (1..threads)
            .map(|t| {
                let s = Arc::clone(&shared);
                thread::Builder::new()
                    .name(format!("vecenv-{t}"))
                    .spawn(move || worker(s))
                    .expect("spawning a VecEnv worker thread")
            })
            .collect();
        let mut v = VecEnv {
            shared,
            workers,
            base_seed,
            obs: vec![[0.0; OBS_DIM]; n],
            rewards: vec![0.0; n],
            terminated: vec![false; n],
            truncated: vec![false; n],
            terminal_obs: vec![[0.0; OBS_DIM]; n],
            finished: Vec::with_capacity(n),
        };
        v.reset(base_seed);
        v
    }

    /// Number of envs.
    pub fn len(&self) -> usize {
        self.shared.n
    }

    /// Always false (a `VecEnv` has at least one env).
    pub fn is_empty(&self) -> bool {
        false
    }

    /// Threads stepping the envs (the caller's included).
    pub fn threads(&self) -> usize {
        self.workers.len() + 1
    }

    /// The scenario every env runs.
    pub fn scenario(&self) -> &Scenario {
        &self.shared.scenario
    }

    /// The base of the seed rule.
    pub fn base_seed(&self) -> u64 {
        self.base_seed
    }

    /// Restarts every env at episode 0 with a new base seed; fills
    /// [`VecEnv::obs`] with the initial observations.
    pub fn reset(&mut self, base_seed: u64) {
        self.base_seed = base_seed;
        self.shared.base_seed.store(base_seed, Ordering::Release);
        for c in 0..self.shared.chunks.len() {
            self.shared
                .lock(c)
                .reset(&self.shared.scenario, base_seed, self.shared.n);
        }
        self.gather();
    }

    /// Steps every env: env `j` takes `actions[j]`; finished episodes are
    /// reset at once (see the module docs).
    ///
    /// # Panics
    /// If `actions.len() != self.len()`, or if an env panicked on a worker.
    pub fn step(&mut self, actions: &[Action]) {
        assert_eq!(actions.len(), self.shared.n, "one action per env");
        for c in 0..self.shared.chunks.len() {
            let mut ch = self.shared.lock(c);
            let (s, l) = (ch.b.start, ch.len());
            ch.b.actions.copy_from_slice(&actions[s..s + l]);
        }
        self.step_prepared();
    }

    /// Like [`VecEnv::step`] with the actions as a flat `[a0_rear, a0_front,
    /// a1_rear, ...]` slice (a policy's output buffer).
    ///
    /// # Panics
    /// If `actions.len() != 2 · self.len()`.
    pub fn step_flat(&mut self, actions: &[f32]) {
        assert_eq!(actions.len(), ACT_DIM * self.shared.n, "two values per env");
        let shared = &*self.shared;
        for c in 0..shared.chunks.len() {
            let mut ch = shared.lock(c);
            let s = ch.b.start;
            for (i, a) in ch.b.actions.iter_mut().enumerate() {
                let k = (s + i) * ACT_DIM;
                *a = [actions[k], actions[k + 1]];
            }
        }
        self.step_prepared();
    }

    /// Steps with the actions already in the chunks.
    fn step_prepared(&mut self) {
        let shared = &*self.shared;
        let total = shared.chunks.len();
        shared.done.store(0, Ordering::Release);
        shared.next.store(0, Ordering::Release);
        shared.generation.fetch_add(1, Ordering::AcqRel);
        for w in &self.workers {
            w.thread().unpark();
        }
        shared.work();
        let mut spins = 0u32;
        while shared.done.load(Ordering::Acquire) != total {
            spins = spins.wrapping_add(1);
            if spins.is_multiple_of(256) {
                thread::yield_now();
            } else {
                std::hint::spin_loop();
            }
        }
        assert!(
            !shared.failed.load(Ordering::Acquire),
            "a VecEnv worker panicked while stepping"
        );
        self.gather();
    }

    /// Copies the chunks' results into the contiguous buffers.
    fn gather(&mut self) {
        self.finished.clear();
        for c in 0..self.shared.chunks.len() {
            let ch = self.shared.lock(c);
            let b = &ch.b;
            let r = b.start..b.start + b.slots.len();
            self.obs[r.clone()].copy_from_slice(&b.obs);
            self.rewards[r.clone()].copy_from_slice(&b.rewards);
            self.terminated[r.clone()].copy_from_slice(&b.terminated);
            self.truncated[r.clone()].copy_from_slice(&b.truncated);
            self.terminal_obs[r].copy_from_slice(&b.terminal_obs);
            self.finished.extend_from_slice(&b.finished);
        }
    }

    /// Observations after the last step (or reset), one per env.
    pub fn obs(&self) -> &[Obs] {
        &self.obs
    }

    /// The same, as one flat `n × 8` slice.
    pub fn obs_flat(&self) -> &[f64] {
        self.obs.as_flattened()
    }

    /// Writes the observations as f32 into `out` (`n × 8`), for a network.
    ///
    /// # Panics
    /// If `out.len() != 8 · self.len()`.
    pub fn write_obs_f32(&self, out: &mut [f32]) {
        assert_eq!(out.len(), OBS_DIM * self.shared.n, "n × 8 floats");
        for (o, v) in out.iter_mut().zip(self.obs.as_flattened()) {
            *o = *v as f32;
        }
    }

    /// Rewards of the last step.
    pub fn rewards(&self) -> &[f64] {
        &self.rewards
    }

    /// Episode ended in failure at the last step (no bootstrap).
    pub fn terminated(&self) -> &[bool] {
        &self.terminated
    }

    /// Episode ended at the time limit at the last step (bootstrap from
    /// [`VecEnv::terminal_obs`]).
    pub fn truncated(&self) -> &[bool] {
        &self.truncated
    }

    /// True when env `j`'s episode ended at the last step (either way).
    pub fn done(&self, j: usize) -> bool {
        self.terminated[j] || self.truncated[j]
    }

    /// The final observation of env `j`'s episode if it ended at the last
    /// step (its [`VecEnv::obs`] entry is then the next episode's first).
    pub fn terminal_obs(&self, j: usize) -> Option<&Obs> {
        self.done(j).then(|| &self.terminal_obs[j])
    }

    /// Episodes that ended at the last step, in env order.
    pub fn finished(&self) -> &[EpisodeStats] {
        &self.finished
    }

    /// The seed of env `j`'s running episode.
    pub fn episode_seed(&self, j: usize) -> u64 {
        let (c, i) = self.locate(j);
        self.shared.lock(c).b.slots[i].seed
    }

    /// A copy of env `j` as a scalar [`Env`] (for inspection, rendering or
    /// replay): it is rebuilt by replaying the running episode's actions,
    /// so it costs one `Env::step` per step taken so far.
    pub fn env(&self, j: usize) -> Env {
        let (c, i) = self.locate(j);
        let ch = self.shared.lock(c);
        let (g, lane) = ch.lane_of(i);
        let (params, draws) = on_group!(g, l => (*l.params(lane), *l.draws(lane)));
        let slot = &ch.b.slots[i];
        let mut env = Env::new(params);
        env.reset_with(params, draws, slot.seed);
        for &a in &slot.log {
            env.step(a);
        }
        env
    }

    fn locate(&self, j: usize) -> (usize, usize) {
        assert!(j < self.shared.n, "env index {j} out of range");
        for c in 0..self.shared.chunks.len() {
            let ch = self.shared.lock(c);
            if j < ch.b.start + ch.len() {
                return (c, j - ch.b.start);
            }
        }
        unreachable!("chunks cover every env index")
    }
}

impl Drop for VecEnv {
    fn drop(&mut self) {
        self.shared.shutdown.store(true, Ordering::Release);
        for w in &self.workers {
            w.thread().unpark();
        }
        for w in self.workers.drain(..) {
            // A worker that panicked has already reported through `failed`.
            let _ = w.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::params::TaskParams;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn actions(rng: &mut ChaCha8Rng, n: usize) -> Vec<Action> {
        (0..n)
            .map(|_| [rng.random_range(-1.0..=1.0), rng.random_range(-1.0..=1.0)])
            .collect()
    }

    /// Everything a run produces, for bitwise comparison.
    fn run(scenario: &Scenario, n: usize, threads: usize, steps: usize) -> Vec<u64> {
        let mut v = VecEnv::new(scenario.clone(), n, 40, threads);
        assert_eq!(v.threads(), threads.min(n));
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut out = Vec::new();
        for _ in 0..steps {
            v.step(&actions(&mut rng, n));
            out.extend(v.obs_flat().iter().map(|x| x.to_bits()));
            out.extend(v.rewards().iter().map(|x| x.to_bits()));
            out.extend(v.terminated().iter().map(|&b| b as u64));
            out.extend(v.truncated().iter().map(|&b| b as u64));
            for j in 0..n {
                if let Some(t) = v.terminal_obs(j) {
                    out.extend(t.iter().map(|x| x.to_bits()));
                }
            }
            for e in v.finished() {
                out.extend([e.env as u64, e.seed, e.ret.to_bits(), e.len as u64]);
                out.push(e.final_distance_m.to_bits());
            }
        }
        out
    }

    #[test]
    fn results_do_not_depend_on_the_thread_count() {
        let s = Scenario::shipped("randomized").unwrap();
        let one = run(&s, 7, 1, 400);
        assert_eq!(one, run(&s, 7, 2, 400));
        assert_eq!(one, run(&s, 7, 3, 400));
        assert_eq!(one, run(&s, 7, 7, 400));
        assert_ne!(one, run(&Scenario::default(), 7, 2, 400));
    }

    #[test]
    fn each_env_runs_the_single_env_episode_of_its_seed() {
        let s = Scenario::shipped("windy").unwrap();
        let n = 5;
        let mut v = VecEnv::new(s.clone(), n, 100, 2);
        let mut singles: Vec<(Env, u64, u64)> = (0..n)
            .map(|j| {
                let (e, o) = s.make_env(100 + j as u64);
                assert_eq!(v.obs()[j], o);
                (e, 0, 100 + j as u64)
            })
            .collect();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut finished = 0;
        for _ in 0..600 {
            let a = actions(&mut rng, n);
            v.step(&a);
            for (j, (env, k, seed)) in singles.iter_mut().enumerate() {
                let r = env.step(a[j]);
                assert_eq!(v.rewards()[j], r.reward);
                assert_eq!(v.terminated()[j], r.failure.is_some());
                assert_eq!(v.truncated()[j], r.time_limit());
                if r.done {
                    assert_eq!(v.terminal_obs(j), Some(&r.obs));
                    *k += 1;
                    *seed = 100 + *k * n as u64 + j as u64;
                    let o = s.reset(env, *seed);
                    assert_eq!(v.obs()[j], o);
                    assert_eq!(v.episode_seed(j), *seed);
                    finished += 1;
                } else {
                    assert_eq!(v.terminal_obs(j), None);
                    assert_eq!(v.obs()[j], r.obs);
                }
            }
        }
        assert!(finished > n, "random actions end episodes quickly");
    }

    /// Every env of a lane-batched `VecEnv` (full groups of 8 and the
    /// 4 + 2 + 1 remainder) runs exactly the scalar `Env` episode of its
    /// seed, with per-episode randomised parameters; `env(j)` rebuilds it.
    #[test]
    fn lanes_equal_scalar_envs_for_a_randomized_scenario() {
        let s = Scenario::shipped("randomized").unwrap();
        assert!(s.is_randomized());
        let n = 23;
        assert_eq!(group_widths(n), vec![8, 8, 4, 2, 1]);
        let base = 5000;
        let mut v = VecEnv::new(s.clone(), n, base, 2);
        let mut singles: Vec<(Env, u64)> = (0..n)
            .map(|j| {
                let (e, o) = s.make_env(base + j as u64);
                assert_eq!(v.obs()[j], o);
                (e, 0)
            })
            .collect();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (mut finished, mut params_seen) = (0, std::collections::HashSet::new());
        for step in 0..700 {
            let a = actions(&mut rng, n);
            v.step(&a);
            let mut ended = v.finished().iter();
            for (j, (env, k)) in singles.iter_mut().enumerate() {
                let r = env.step(a[j]);
                let what = format!("env {j} step {step}");
                assert_eq!(v.rewards()[j].to_bits(), r.reward.to_bits(), "{what}");
                assert_eq!(v.terminated()[j], r.failure.is_some(), "{what}");
                assert_eq!(v.truncated()[j], r.time_limit(), "{what}");
                if r.done {
                    assert_eq!(v.terminal_obs(j), Some(&r.obs), "{what}");
                    let e = ended.next().expect("an EpisodeStats per end");
                    assert_eq!((e.env, e.seed), (j, base + *k * n as u64 + j as u64));
                    params_seen.insert(env.params().dynamics.mass_scale.to_bits());
                    *k += 1;
                    let o = s.reset(env, base + *k * n as u64 + j as u64);
                    assert_eq!(v.obs()[j], o, "{what}: reset obs");
                    finished += 1;
                } else {
                    assert_eq!(v.obs()[j], r.obs, "{what}");
                }
            }
            assert!(ended.next().is_none());
            if step % 97 == 13 {
                for j in [0, 9, 17, 20, 22] {
                    let e = v.env(j);
                    let (want, _) = &singles[j];
                    assert_eq!(e.frame_state(), want.frame_state(), "env({j})");
                    assert_eq!((e.steps(), e.phase()), (want.steps(), want.phase()));
                    assert_eq!(e.params(), want.params());
                    assert_eq!(e.true_obs(), want.true_obs());
                }
            }
        }
        assert!(finished > 3 * n, "{finished} episodes");
        assert!(params_seen.len() > n, "parameters are drawn per episode");
    }

    #[test]
    fn group_widths_cover_n() {
        for n in 1..70 {
            let w = group_widths(n);
            assert_eq!(w.iter().sum::<usize>(), n);
            assert!(w.iter().filter(|&&x| x != LANES).count() <= 3);
            assert!(w.windows(2).all(|p| p[0] >= p[1]));
        }
    }

    #[test]
    fn truncation_reports_terminal_obs_and_stats() {
        let mut p = TaskParams::default();
        p.mdp.max_steps = 3;
        p.mdp.initial_throw = false;
        p.mdp.fall_steps = 0;
        p.mdp.start_angle = [0.0, 0.0];
        p.mdp.start_x = [400.0, 400.0];
        p.mdp.start_y = [400.0, 400.0];
        p.mdp.target_x = [400.0, 400.0];
        p.mdp.target_y = [300.0, 300.0];
        let mut v = VecEnv::new(Scenario::fixed("short", "", p), 3, 0, 2);
        let hover = [[0.0f32, 0.0]; 3];
        v.step(&hover);
        v.step(&hover);
        assert!(v.finished().is_empty() && v.terminal_obs(0).is_none());
        let before = v.env(1);
        v.step(&hover);
        assert_eq!(v.truncated(), &[true; 3]);
        assert_eq!(v.terminated(), &[false; 3]);
        assert_eq!(v.finished().len(), 3);
        let e = v.finished()[1];
        assert_eq!(
            (e.env, e.seed, e.len, e.end),
            (1, 1, 3, EpisodeEnd::TimeLimit)
        );
        let mut expect = before;
        let r = expect.step([0.0, 0.0]);
        assert_eq!(v.terminal_obs(1), Some(&r.obs));
        let s = expect.frame_state();
        assert!((e.final_distance_m - (s.x - 400.0).hypot(s.y - 300.0) / 100.0).abs() < 1e-12);
        // Hovering level at (4, 4) m with the target 1 m below.
        assert!((e.final_distance_m - 1.0).abs() < 1e-4, "{e:?}");
        assert!(e.ret > 0.0);
        // Seeds of the second round continue the rule: base + 1·n + j.
        assert_eq!(v.episode_seed(2), 5);
        // The next episode starts where the last one did (same fixed start),
        // with a fresh step count: one more hover step repeats step 1.
        assert_eq!(v.obs()[1], v.env(1).true_obs());
    }

    #[test]
    fn failures_are_terminated_with_their_kind() {
        let mut v = VecEnv::new(Scenario::default(), 4, 0, 2);
        let off = [[-1.0f32, -1.0]; 4];
        let mut ends = Vec::new();
        for _ in 0..200 {
            v.step(&off);
            for e in v.finished() {
                assert!(v.terminated()[e.env] && !v.truncated()[e.env]);
                assert!(matches!(e.end, EpisodeEnd::Failure(_)));
                assert_eq!(v.rewards()[e.env], -10.0);
                ends.push(e.end);
            }
        }
        // Motors off: every drone falls or tips; all four envs finish.
        assert!(ends.len() >= 4);
        assert!(ends.contains(&EpisodeEnd::Failure(Failure::Ground)));
    }

    #[test]
    fn reset_restarts_the_seed_rule_and_f32_obs_match() {
        let mut v = VecEnv::new(Scenario::default(), 3, 10, 2);
        let first = v.obs().to_vec();
        v.step(&[[0.5, -0.5]; 3]);
        v.reset(10);
        assert_eq!(v.obs(), &first[..]);
        assert_eq!(v.episode_seed(2), 12);
        let mut f = vec![0.0f32; 24];
        v.write_obs_f32(&mut f);
        for (a, b) in f.iter().zip(v.obs_flat()) {
            assert_eq!(*a, *b as f32);
        }
        let mut w = VecEnv::new(Scenario::default(), 3, 10, 1);
        v.step_flat(&[0.1, 0.2, 0.3, 0.4, 0.5, 0.6]);
        w.step(&[[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]]);
        assert_eq!(v.obs(), w.obs());
        assert_eq!(v.rewards(), w.rewards());
    }

    #[test]
    fn vec_env_can_move_between_threads() {
        fn send_sync<T: Send + Sync>() {}
        send_sync::<VecEnv>();
        let v = VecEnv::new(Scenario::default(), 2, 0, 2);
        let obs = thread::spawn(move || {
            let mut v = v;
            v.step(&[[0.0, 0.0]; 2]);
            v.obs().to_vec()
        })
        .join()
        .unwrap();
        assert_eq!(obs.len(), 2);
    }

    #[test]
    fn idle_workers_park_and_resume() {
        let mut v = VecEnv::with_spin(Scenario::default(), 4, 0, 2, Duration::from_micros(1));
        let mut w = VecEnv::new(Scenario::default(), 4, 0, 1);
        for _ in 0..5 {
            thread::sleep(Duration::from_millis(2));
            v.step(&[[0.2, 0.1]; 4]);
            w.step(&[[0.2, 0.1]; 4]);
            assert_eq!(v.obs(), w.obs());
        }
    }
}
