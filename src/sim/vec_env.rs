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
//! remainder of `n` takes a narrower group or a group padded with parked
//! lanes, whichever measured faster). A lane equals its scalar [`Env`] bit
//! for bit, and each lane is reset with its own episode's parameters, so
//! the grouping changes no result.
//!
//! **Seeding.** Each env's next episode seed is known in advance, so its
//! MT19937 seeding runs ahead of the reset, batched with other envs' in
//! [`SeedPrefix::for_each_batched`] (7× faster per seed than one at a
//! time), bit-exact.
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

use super::env::{draw_episode, python_draws, Env, EnvLanes};
use super::obs::Failure;
use super::params::TaskParams;
use super::rng::{EpisodeDraws, SeedPrefix, SEED_BATCH};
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
    /// Distance from the frame centre to the target at the end \[m\].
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
    /// The MT19937 prefix of the next episode's seed, computed ahead in a
    /// batch with other envs' (`None` until the chunk's next batch).
    next: Option<SeedPrefix>,
}

/// `L` lanes of one core.
#[derive(Clone, Debug)]
#[allow(clippy::large_enum_variant)] // at most two narrow groups per VecEnv
enum Lanes {
    W8(EnvLanes<8>),
    W4(EnvLanes<4>),
    W2(EnvLanes<2>),
    W1(EnvLanes<1>),
}

/// Runs `$body` with `$l` bound to the `EnvLanes<L>` inside a [`Lanes`],
/// whatever `L`.
macro_rules! on_lanes {
    ($g:expr, $l:ident => $body:expr) => {
        match $g {
            Lanes::W8($l) => $body,
            Lanes::W4($l) => $body,
            Lanes::W2($l) => $body,
            Lanes::W1($l) => $body,
        }
    };
}

/// The lane width of the full groups.
pub const LANES: usize = 8;

impl Lanes {
    fn new(width: usize, params: TaskParams) -> Self {
        match width {
            8 => Lanes::W8(EnvLanes::new(params)),
            4 => Lanes::W4(EnvLanes::new(params)),
            2 => Lanes::W2(EnvLanes::new(params)),
            1 => Lanes::W1(EnvLanes::new(params)),
            _ => unreachable!("lane widths are 8, 4, 2 or 1"),
        }
    }
}

/// Envs one core steps together: the first `real` lanes are envs, the rest
/// (if any) padding that hovers in a parked episode.
#[derive(Clone, Debug)]
struct Group {
    lanes: Lanes,
    real: usize,
}

/// `(width, real envs)` of the groups for `n` envs: full groups of
/// [`LANES`], then the remainder. Per call on one core (`metafly bench sim
/// --lanes 1,2,4,8`, with auto-reset), 8 lanes cost about 3× one lane,
/// 4 lanes 1.8–2× and 2 lanes 1.3–1.5×: so 3 envs take a padded group of
/// 4, 6 and 7 a padded group of 8, and 5 a group of 4 and one of 1.
fn group_widths(n: usize) -> Vec<(usize, usize)> {
    let mut w = vec![(LANES, LANES); n / LANES];
    match n % LANES {
        0 => {}
        5 => w.extend([(4, 4), (1, 1)]),
        r @ (1 | 2 | 4) => w.push((r, r)),
        3 => w.push((4, 3)),
        r => w.push((LANES, r)),
    }
    w
}

/// The episode padding lanes run: level at the box centre with the target
/// there, no throw or fall (so no opening sub-steps), hover thrust. It
/// restarts whenever it ends, costing no seeding.
fn park<const L: usize>(lanes: &mut EnvLanes<L>, lane: usize) {
    let mut p = TaskParams::default();
    p.mdp.initial_throw = false;
    p.mdp.fall_steps = 0;
    let [w, h] = p.mdp.box_size;
    let draws = EpisodeDraws {
        drone_x0: w / 2.0,
        drone_y0: h / 2.0,
        angle0: 0.0,
        target_x: w / 2.0,
        target_y: h / 2.0,
        throw_angle: 0.0,
        throw_force: 0.0,
        throw_rotation: 0.0,
    };
    lanes.reset_lane(lane, p, draws, 0);
}

/// Hover thrust (u = 0.5 on both motors) for the parked padding lanes.
const PARK_ACTION: Action = [0.0, 0.0];

/// Starts episode `seed` of `scenario` in `lane`, as [`Scenario::reset`]
/// does for a scalar env, with the draws from `prefix` when it is that
/// seed's.
fn reset_lane<const L: usize>(
    lanes: &mut EnvLanes<L>,
    lane: usize,
    scenario: &Scenario,
    seed: u64,
    prefix: Option<SeedPrefix>,
) -> Obs {
    let p = scenario.episode_params(seed);
    let draws = match prefix {
        Some(pre) if pre.seed() == seed => draw_episode(&mut pre.draws(), &p.mdp),
        _ => python_draws(seed, &p.mdp),
    };
    lanes.reset_lane(lane, p, draws, seed)
}

/// A chunk's per-env state and per-step buffers (indexed from the chunk's
/// first env).
struct Bufs {
    /// Index of the chunk's first env.
    start: usize,
    slots: Vec<Slot>,
    actions: Vec<Action>,
    /// Envs that sit out the current step ([`VecEnv::step_holding`]).
    hold: Vec<bool>,
    /// Some `hold` entry is set.
    holding: bool,
    obs: Vec<Obs>,
    rewards: Vec<f64>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    terminal_obs: Vec<Obs>,
    finished: Vec<EpisodeStats>,
    /// Slots whose `next` prefix is `None`.
    missing: usize,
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
    real: usize,
    b: &mut Bufs,
    off: usize,
    scenario: &Scenario,
    base: u64,
    n: usize,
) {
    let actions: [Action; L] = std::array::from_fn(|k| {
        if k < real {
            b.actions[off + k]
        } else {
            PARK_ACTION
        }
    });
    let results = if b.holding {
        let active: [bool; L] = std::array::from_fn(|k| k >= real || !b.hold[off + k]);
        lanes.step_some(&actions, &active)
    } else {
        lanes.step(&actions)
    };
    for (k, r) in results.iter().enumerate() {
        if k >= real {
            if r.done {
                park(lanes, k);
            }
            continue;
        }
        let i = off + k;
        if b.holding && b.hold[i] {
            // Not stepped: its observation stays, nothing happened.
            b.rewards[i] = 0.0;
            b.terminated[i] = false;
            b.truncated[i] = false;
            continue;
        }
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
            let prefix = slot.next.take();
            b.missing += usize::from(prefix.is_some());
            b.obs[i] = reset_lane(lanes, k, scenario, slot.seed, prefix);
        } else {
            b.obs[i] = r.obs;
        }
    }
}

impl Chunk {
    fn new(scenario: &Scenario, start: usize, widths: &[(usize, usize)]) -> Self {
        let len: usize = widths.iter().map(|w| w.1).sum();
        let slots = (0..len)
            .map(|_| Slot {
                episode: 0,
                seed: 0,
                ret: 0.0,
                len: 0,
                next: None,
            })
            .collect();
        let groups = widths
            .iter()
            .map(|&(w, real)| {
                let mut lanes = Lanes::new(w, scenario.params);
                on_lanes!(&mut lanes, l => (real..w).for_each(|k| park(l, k)));
                Group { lanes, real }
            })
            .collect();
        Chunk {
            groups,
            b: Bufs {
                start,
                slots,
                actions: vec![[0.0; ACT_DIM]; len],
                hold: vec![false; len],
                holding: false,
                obs: vec![[0.0; OBS_DIM]; len],
                rewards: vec![0.0; len],
                terminated: vec![false; len],
                truncated: vec![false; len],
                terminal_obs: vec![[0.0; OBS_DIM]; len],
                // At most one episode per env ends per step: never reallocates.
                finished: Vec::with_capacity(len),
                missing: len,
            },
        }
    }

    fn len(&self) -> usize {
        self.b.slots.len()
    }

    fn reset(&mut self, scenario: &Scenario, base: u64, n: usize) {
        let b = &mut self.b;
        b.finished.clear();
        for (i, slot) in b.slots.iter_mut().enumerate() {
            slot.episode = 0;
            slot.seed = episode_seed(base, n, b.start + i, 0);
            slot.ret = 0.0;
            slot.len = 0;
            slot.next = None;
        }
        b.missing = b.slots.len();
        // The first episodes' prefixes, batched, then the second ones'.
        let seeds: Vec<u64> = b.slots.iter().map(|s| s.seed).collect();
        let mut first = Vec::with_capacity(seeds.len());
        SeedPrefix::for_each_batched(&seeds, |_, p| first.push(p));
        let mut off = 0;
        for g in &mut self.groups {
            on_lanes!(&mut g.lanes, l => {
                for k in 0..g.real {
                    let i = off + k;
                    let seed = b.slots[i].seed;
                    b.obs[i] = reset_lane(l, k, scenario, seed, Some(first[i]));
                    b.rewards[i] = 0.0;
                    b.terminated[i] = false;
                    b.truncated[i] = false;
                }
            });
            off += g.real;
        }
        Self::prefetch(b, base, n, 1);
    }

    /// Computes the missing next-episode prefixes, batched, once enough are
    /// missing to fill a batch (or all of a small chunk's are): an env that
    /// ends again before that seeds on its own at the reset.
    fn prefetch(b: &mut Bufs, base: u64, n: usize, min_missing: usize) {
        if b.missing == 0 || b.missing < min_missing {
            return;
        }
        b.missing = 0;
        let mut seeds = [0u64; SEED_BATCH];
        let mut at = [0usize; SEED_BATCH];
        let mut m = 0;
        fn flush(slots: &mut [Slot], seeds: &[u64], at: &[usize]) {
            SeedPrefix::for_each_batched(seeds, |q, p| slots[at[q]].next = Some(p));
        }
        for i in 0..b.slots.len() {
            let s = &b.slots[i];
            if s.next.is_none() {
                seeds[m] = episode_seed(base, n, b.start + i, s.episode + 1);
                at[m] = i;
                m += 1;
                if m == SEED_BATCH {
                    flush(&mut b.slots, &seeds, &at);
                    m = 0;
                }
            }
        }
        if m > 0 {
            flush(&mut b.slots, &seeds[..m], &at[..m]);
        }
    }

    fn step(&mut self, scenario: &Scenario, base: u64, n: usize) {
        self.b.finished.clear();
        let mut off = 0;
        for g in &mut self.groups {
            let real = g.real;
            on_lanes!(&mut g.lanes, l => step_group(l, real, &mut self.b, off, scenario, base, n));
            off += real;
        }
        let batch = SEED_BATCH.min(self.len());
        Self::prefetch(&mut self.b, base, n, batch);
    }

    /// The group holding the chunk's env `i`, and its lane there.
    fn lane_of(&self, i: usize) -> (&Group, usize) {
        let mut off = 0;
        for g in &self.groups {
            if i < off + g.real {
                return (g, i - off);
            }
            off += g.real;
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
    /// Workers that have started running.
    started: AtomicUsize,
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
    shared.started.fetch_add(1, Ordering::AcqRel);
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
            start += w.iter().map(|g| g.1).sum::<usize>();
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
            started: AtomicUsize::new(0),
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
            .collect::<Vec<_>>();
        // A thread's start-up allocates (its name, thread-locals); waiting
        // for it here keeps every allocation out of the steps, even when
        // the OS schedules a worker late and the caller steps alone.
        while shared.started.load(Ordering::Acquire) < workers.len() {
            thread::yield_now();
        }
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
            ch.b.holding = false;
        }
        self.step_prepared();
    }

    /// Like [`VecEnv::step_flat`], except that every env `j` with `hold[j]`
    /// sits the step out: its state, episode and observation stay exactly
    /// as they are, its action is ignored, and its reward is 0 with neither
    /// flag set. This is what Gymnasium's next-step autoreset needs: an env
    /// reset at an episode end is held for one step, then flies its new
    /// episode from the reset observation. Results equal those of envs
    /// that were never stepped, bit for bit.
    ///
    /// # Panics
    /// If `actions.len() != 2 · self.len()` or `hold.len() != self.len()`.
    pub fn step_holding(&mut self, actions: &[f32], hold: &[bool]) {
        assert_eq!(actions.len(), ACT_DIM * self.shared.n, "two values per env");
        assert_eq!(hold.len(), self.shared.n, "one hold flag per env");
        let shared = &*self.shared;
        for c in 0..shared.chunks.len() {
            let mut ch = shared.lock(c);
            let b = &mut ch.b;
            let s = b.start;
            for (i, a) in b.actions.iter_mut().enumerate() {
                let k = (s + i) * ACT_DIM;
                *a = [actions[k], actions[k + 1]];
            }
            let l = b.hold.len();
            b.hold.copy_from_slice(&hold[s..s + l]);
            b.holding = b.hold.iter().any(|&h| h);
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
            ch.b.holding = false;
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
    /// replay): its lane copied out of the group ([`EnvLanes::lane_env`]),
    /// at a cost independent of the episode's length; stepping the copy
    /// gives what stepping env `j` would, bit for bit.
    pub fn env(&self, j: usize) -> Env {
        let (c, i) = self.locate(j);
        let ch = self.shared.lock(c);
        let (g, lane) = ch.lane_of(i);
        on_lanes!(&g.lanes, l => l.lane_env(lane))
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

    /// Held envs sit steps out exactly: every env equals a scalar env that
    /// is simply not stepped while held (13 envs: a group of 8, of 4 and of
    /// 1; a held env right after its reset keeps its opening sub-steps for
    /// its first real step).
    #[test]
    fn held_envs_sit_the_step_out_bit_for_bit() {
        let s = Scenario::shipped("randomized").unwrap();
        let n = 13;
        let base = 700;
        for threads in [1, 2] {
            let mut v = VecEnv::new(s.clone(), n, base, threads);
            let mut singles: Vec<(Env, u64)> =
                (0..n).map(|j| (s.make_env(base + j as u64).0, 0)).collect();
            let mut rng = ChaCha8Rng::seed_from_u64(5);
            let (mut held_after_reset, mut finished) = (0, 0);
            let mut just_reset = vec![false; n];
            for _ in 0..800 {
                let a = actions(&mut rng, n);
                let hold: Vec<bool> = (0..n)
                    .map(|j| just_reset[j] || rng.random_range(0..10) == 0)
                    .collect();
                let before = v.obs().to_vec();
                v.step_holding(a.as_flattened(), &hold);
                for (j, (env, k)) in singles.iter_mut().enumerate() {
                    if hold[j] {
                        held_after_reset += usize::from(just_reset[j]);
                        just_reset[j] = false;
                        assert_eq!(v.obs()[j], before[j]);
                        assert_eq!(v.rewards()[j], 0.0);
                        assert!(!v.done(j));
                        continue;
                    }
                    let r = env.step(a[j]);
                    assert_eq!(v.rewards()[j].to_bits(), r.reward.to_bits());
                    assert_eq!(v.terminated()[j], r.failure.is_some());
                    assert_eq!(v.truncated()[j], r.time_limit());
                    if r.done {
                        assert_eq!(v.terminal_obs(j), Some(&r.obs));
                        *k += 1;
                        let o = s.reset(env, base + *k * n as u64 + j as u64);
                        assert_eq!(v.obs()[j], o);
                        just_reset[j] = true;
                        finished += 1;
                    } else {
                        assert_eq!(v.obs()[j], r.obs);
                    }
                }
            }
            assert!(finished > n && held_after_reset > n, "{finished}");
            // Plain steps after holding behave as before.
            let a = actions(&mut rng, n);
            v.step(&a);
            for (j, (env, _)) in singles.iter_mut().enumerate() {
                if !just_reset[j] {
                    let r = env.step(a[j]);
                    if !r.done {
                        assert_eq!(v.obs()[j], r.obs);
                    }
                }
            }
        }
    }

    /// Every env of a lane-batched `VecEnv` (full groups of 8 and the
    /// 4 + 2 + 1 remainder) runs exactly the scalar `Env` episode of its
    /// seed, with per-episode randomised parameters; `env(j)` rebuilds it.
    #[test]
    fn lanes_equal_scalar_envs_for_a_randomized_scenario() {
        let s = Scenario::shipped("randomized").unwrap();
        assert!(s.is_randomized());
        let n = 23;
        assert_eq!(group_widths(n), vec![(8, 8), (8, 8), (8, 7)]);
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

    /// `env(j)` is the lane itself: stepped beside the `VecEnv`, the copy
    /// gives the same observations (sensing noise included) and rewards, bit
    /// for bit, for lanes anywhere in their groups.
    #[test]
    fn an_env_copy_steps_exactly_like_its_lane() {
        let s = Scenario::shipped("randomized").unwrap();
        let n = 11; // groups of 8, 2 and 1
        let mut v = VecEnv::new(s, n, 77, 2);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for _ in 0..130 {
            v.step(&actions(&mut rng, n));
        }
        let mut copies: Vec<(usize, Env)> =
            [0, 5, 8, 9, 10].iter().map(|&j| (j, v.env(j))).collect();
        for step in 0..60 {
            let a = actions(&mut rng, n);
            v.step(&a);
            for (j, e) in &mut copies {
                let r = e.step(a[*j]);
                let what = format!("env {j} step {step}");
                assert_eq!(v.rewards()[*j].to_bits(), r.reward.to_bits(), "{what}");
                let obs = if r.done {
                    v.terminal_obs(*j).copied()
                } else {
                    Some(v.obs()[*j])
                };
                let bits = |o: &Obs| o.map(f64::to_bits);
                assert_eq!(obs.as_ref().map(bits), Some(bits(&r.obs)), "{what}");
                if r.done {
                    // The VecEnv reset the lane for its next seed: copy again.
                    *e = v.env(*j);
                }
            }
        }
    }

    #[test]
    fn group_widths_cover_n() {
        for n in 1..70 {
            let w = group_widths(n);
            assert_eq!(w.iter().map(|g| g.1).sum::<usize>(), n);
            assert!(w
                .iter()
                .all(|&(w, r)| [1, 2, 4, 8].contains(&w) && 0 < r && r <= w));
            assert!(w.iter().filter(|g| g.0 != LANES).count() <= 2);
        }
        assert_eq!(group_widths(5), [(4, 4), (1, 1)]);
        assert_eq!(group_widths(11), [(8, 8), (4, 3)]);
    }

    /// Every remainder shape (exact narrow groups and padded ones) gives
    /// the scalar env's episodes, and the padding lanes never surface.
    #[test]
    fn every_remainder_shape_matches_scalar_envs() {
        let s = Scenario::shipped("laggy").unwrap();
        for n in [1, 2, 3, 5, 6, 13] {
            let mut v = VecEnv::new(s.clone(), n, 77, 1);
            let mut singles: Vec<(Env, u64)> =
                (0..n).map(|j| (s.make_env(77 + j as u64).0, 0)).collect();
            let mut rng = ChaCha8Rng::seed_from_u64(n as u64);
            let mut ends = 0;
            for step in 0..300 {
                let a = actions(&mut rng, n);
                v.step(&a);
                assert_eq!(v.obs().len(), n);
                for (j, (env, k)) in singles.iter_mut().enumerate() {
                    let r = env.step(a[j]);
                    let o = if r.done {
                        *k += 1;
                        ends += 1;
                        s.reset(env, 77 + *k * n as u64 + j as u64)
                    } else {
                        r.obs
                    };
                    assert_eq!(v.obs()[j], o, "n {n} env {j} step {step}");
                    assert_eq!(v.rewards()[j], r.reward, "n {n} env {j} step {step}");
                }
                assert!(v.finished().iter().all(|e| e.env < n));
            }
            assert!(ends >= n, "n {n}: {ends} episode ends");
        }
    }

    /// Resets seeded from prefetched prefixes and from scratch agree: a
    /// chunk of 40 envs (prefetching in batches of 16) against the same
    /// envs in 40 separate one-env `VecEnv`s can't tell them apart.
    #[test]
    fn prefetched_seeds_give_the_same_episodes() {
        let s = Scenario::default();
        let n = 40;
        let mut v = VecEnv::new(s.clone(), n, 9, 1);
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let mut singles: Vec<(Env, u64)> =
            (0..n).map(|j| (s.make_env(9 + j as u64).0, 0)).collect();
        let mut ends = 0;
        for _ in 0..400 {
            let a = actions(&mut rng, n);
            v.step(&a);
            for (j, (env, k)) in singles.iter_mut().enumerate() {
                let r = env.step(a[j]);
                if r.done {
                    *k += 1;
                    ends += 1;
                    let o = s.reset(env, 9 + *k * n as u64 + j as u64);
                    assert_eq!(v.obs()[j], o);
                    assert_eq!(env.draws(), v.env(j).draws());
                }
            }
        }
        assert!(ends > 4 * n);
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
