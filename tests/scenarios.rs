//! Integration test: every scenario file in `sitl/scenarios/` loads through
//! the public API and runs batched over threads, and stepping (single env
//! and `VecEnv`, auto-resets included) performs no heap allocation.
//!
//! The allocation count comes from a counting global allocator, which sees
//! every thread of the process. The other integration tests share this
//! binary and run in parallel, so the test runs itself again in a child
//! process of the binary that runs this one test alone (`--exact`, one
//! thread): no other test allocates while the counter is armed. Unarmed
//! (the parent and every other test), the allocator only passes through.

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::Path;
use std::process::Command;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use metafly::sim::scenario::Scenario;
use metafly::sim::vec_env::VecEnv;
use metafly::sim::Action;

use crate::helpers::shared;

/// Set in the child process that does the counting.
const CHILD: &str = "METAFLY_ALLOCATION_COUNT_CHILD";

struct Counting;

static ARMED: AtomicBool = AtomicBool::new(false);
static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if ARMED.load(Ordering::Relaxed) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if ARMED.load(Ordering::Relaxed) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Allocations made while running `f`.
fn allocations_during(f: impl FnOnce()) -> usize {
    let before = ALLOCATIONS.load(Ordering::SeqCst);
    ARMED.store(true, Ordering::SeqCst);
    f();
    ARMED.store(false, Ordering::SeqCst);
    ALLOCATIONS.load(Ordering::SeqCst) - before
}

/// Deterministic actions in [-1, 1]² without an RNG crate.
fn action_table(n: usize) -> Vec<Action> {
    (0..n)
        .map(|i| {
            let t = i as f32;
            [(t * 0.37).sin(), (t * 0.23 + 1.0).cos()]
        })
        .collect()
}

#[test]
fn shipped_scenarios_load_and_step_without_allocating() {
    if std::env::var_os(CHILD).is_none() {
        let _machine = shared();
        let module = module_path!().split_once("::").map_or("", |m| m.1);
        let name = format!("{module}::shipped_scenarios_load_and_step_without_allocating");
        let out = Command::new(std::env::current_exe().unwrap())
            .args([&name, "--exact", "--test-threads=1", "--nocapture"])
            .env(CHILD, "1")
            .output()
            .unwrap();
        let all = format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(out.status.success(), "{name} in a child process:\n{all}");
        // It ran (a filter that matches nothing passes too).
        assert!(
            all.contains("1 passed"),
            "{name} in a child process:\n{all}"
        );
        return;
    }
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("sitl/scenarios");
    let mut scenarios = Vec::new();
    for entry in std::fs::read_dir(&dir).expect("sitl/scenarios exists") {
        let path = entry.expect("readable directory").path();
        if path.extension().is_some_and(|e| e == "toml") {
            let s = Scenario::load(&path).unwrap_or_else(|e| panic!("{e}"));
            let stem = path
                .file_stem()
                .and_then(|s| s.to_str())
                .unwrap_or_default();
            assert_eq!(s.name, stem, "scenario name matches its file name");
            scenarios.push(s);
        }
    }
    assert!(scenarios.len() >= 6, "the six shipped scenarios");
    let table = action_table(4096);

    for s in &scenarios {
        let n = 8;
        let mut v = VecEnv::new(s.clone(), n, 1000, 2);
        let mut actions = vec![[0.0f32; 2]; n];
        let mut flat = vec![0.0f32; 2 * n];
        let mut obs32 = vec![0.0f32; 8 * n];
        let (mut env, _) = s.make_env(0);
        let mut seed = 0;
        let mut k = 0usize;
        let mut run = |steps: usize, v: &mut VecEnv, finished: &mut usize| {
            for _ in 0..steps {
                for a in actions.iter_mut() {
                    *a = table[k % table.len()];
                    k += 1;
                }
                v.step(&actions);
                *finished += v.finished().len();
                v.write_obs_f32(&mut obs32);
                for (f, a) in flat.iter_mut().zip(actions.iter().flatten()) {
                    *f = -*a;
                }
                v.step_flat(&flat);
                *finished += v.finished().len();
                let r = env.step(table[k % table.len()]);
                if r.done {
                    seed += 1;
                    s.reset(&mut env, seed);
                }
            }
        };
        // Warm up: workers running, every buffer touched, resets seen.
        let mut finished = 0;
        run(300, &mut v, &mut finished);
        let mut finished_armed = 0;
        let count = allocations_during(|| run(1500, &mut v, &mut finished_armed));
        assert_eq!(
            count, 0,
            "scenario {}: heap allocations while stepping",
            s.name
        );
        assert!(
            finished_armed > n,
            "scenario {}: auto-resets happened",
            s.name
        );
        // Sanity: the counter does count.
        let c = allocations_during(|| drop(std::hint::black_box(vec![1u8; 64])));
        assert_eq!(c, 1);
    }
}
