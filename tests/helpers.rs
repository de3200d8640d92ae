//! Shared helpers of the integration tests, which all build into one test
//! binary (`tests/main.rs`): the real `metafly` binary, fixtures, the pinned
//! pymavlink virtual environment, child processes that are killed when a
//! test fails, waiting with a deadline, the Python vehicle, the shipped
//! policy, and byte bridges from a MAVLink stream (TCP, a pseudo-terminal)
//! to the Python vehicle's UDP.
//!
//! # One process, tests in parallel: [`exclusive`] and [`shared`]
//!
//! Each test file used to be a binary of its own, and cargo runs test
//! binaries one after the other, so a test only ever ran beside tests of
//! its own file. In the one binary every integration test may run beside
//! any other (libtest's threads, one per core), and some of them must not
//! share the machine with just anything: real-time flights whose
//! assertions or deadlines depend on the scheduler (latency under a flood,
//! the soak, a link loss, Ctrl-C, real-time record and signing refusals,
//! the lockstep start-up figure, the stream transports). Tests that keep
//! every core busy but assert nothing about time (building and testing the
//! Python package, the quick experiments and adaptation) must not run
//! beside those, but may run beside each other and beside lockstep
//! flights: holding the whole machine for them left a core idle through
//! their single-threaded phases (a cold wheel build, pip, pytest).
//!
//! A lock in the process orders them (a lock rather than a second
//! binary or `--test-threads=1`: the quick tests still run in parallel,
//! and the rule is visible at the top of each test):
//!
//! * [`exclusive`] (a write lock) for the timing-sensitive tests: while one
//!   runs, no other test holding either guard runs;
//! * [`shared`] (a read lock) for the tests that load the machine but
//!   tolerate load themselves (the heavy ones above, lockstep flights,
//!   fuzzing, the allocation count's child process): they run beside each
//!   other, but never beside an exclusive test;
//! * none for quick tests (argument refusals, one short command).
//!
//! The lock ignores poisoning: a failed test must not fail the ones after it.
#![allow(dead_code)]

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdout, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex, PoisonError, RwLock, RwLockReadGuard, RwLockWriteGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use metafly::mav::codec::Decoder;
use metafly::mav::proto::CompanionMsg;

/// How long a flight or a child process may take before a test gives up.
pub const LONG: Duration = Duration::from_secs(60);

static MACHINE: RwLock<()> = RwLock::new(());

/// Held by a timing-sensitive or heavy test for its whole run: no other
/// test holding [`exclusive`] or [`shared`] runs meanwhile (module docs).
pub fn exclusive() -> RwLockWriteGuard<'static, ()> {
    MACHINE.write().unwrap_or_else(PoisonError::into_inner)
}

/// Held by a test that loads the machine but tolerates load: it runs
/// beside other such tests, never beside an [`exclusive`] one.
pub fn shared() -> RwLockReadGuard<'static, ()> {
    MACHINE.read().unwrap_or_else(PoisonError::into_inner)
}

/// The project root.
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A command running the real `metafly` binary.
pub fn metafly() -> Command {
    Command::new(env!("CARGO_BIN_EXE_metafly"))
}

/// A shipped test fixture.
pub fn fixture(name: &str) -> PathBuf {
    root().join("tests/fixtures").join(name)
}

/// The venv's Python with the pinned pymavlink, created on first use (a
/// fresh clone has none; CI creates it up front).
pub fn python() -> PathBuf {
    let venv = root().join(".venv");
    let py = venv.join("bin/python");
    let stamp = venv.join(".metafly-ready");
    set_up_once(
        &root().join(".venv.lock"),
        || stamp.exists(),
        || {
            run(Command::new("python3").args(["-m", "venv"]).arg(&venv))?;
            run(Command::new(&py)
                .args(["-m", "pip", "install", "-q", "-r"])
                .arg(root().join("sitl/requirements.txt")))?;
            std::fs::write(&stamp, b"ok").map_err(|e| e.to_string())
        },
    )
    .unwrap_or_else(|e| {
        panic!(
            "could not set up the pymavlink venv in {}: {e}",
            venv.display()
        )
    });
    py
}

/// Runs `setup` unless `ready()` says it is done, serialised across test
/// processes (and threads) with the lock directory `lock`: whoever holds it
/// sets up, the others wait and find it ready.
pub fn set_up_once(
    lock: &Path,
    ready: impl Fn() -> bool,
    setup: impl FnOnce() -> Result<(), String>,
) -> Result<(), String> {
    if ready() {
        return Ok(());
    }
    while std::fs::create_dir(lock).is_err() {
        if ready() {
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    let result = if ready() { Ok(()) } else { setup() };
    let _ = std::fs::remove_dir(lock);
    result
}

/// Runs `cmd` to its end; a failure carries its status and output.
pub fn run(cmd: &mut Command) -> Result<(), String> {
    let out = cmd.output().map_err(|e| format!("{cmd:?}: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "{cmd:?} failed ({}):\n{}{}",
            out.status,
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ))
    }
}

/// A free UDP port on 127.0.0.1 (bound then released).
pub fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A temporary directory for a test's files.
pub fn tempdir() -> tempfile::TempDir {
    tempfile::tempdir().unwrap()
}

/// Reads a file to a string, with the path in the panic message.
pub fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The shipped policy the tests fly.
pub fn policy() -> PathBuf {
    let p = root().join("policies/expert.json");
    assert!(
        p.exists(),
        "{} is missing: the tests fly the shipped policy",
        p.display()
    );
    p
}

/// A child process killed on drop.
pub struct Proc {
    pub name: String,
    pub child: Child,
    stdout_lines: Option<mpsc::Receiver<String>>,
    stderr: Arc<Mutex<String>>,
    stderr_thread: Option<JoinHandle<()>>,
}

impl Proc {
    /// Starts `cmd` with stdout and stderr piped; stdout is read line by line.
    pub fn spawn(name: &str, cmd: &mut Command) -> Proc {
        let mut child = cmd
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("{name}: {cmd:?}: {e}"));
        let stdout: ChildStdout = child.stdout.take().unwrap();
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                match line {
                    Ok(l) => {
                        if tx.send(l).is_err() {
                            return;
                        }
                    }
                    Err(_) => return,
                }
            }
        });
        let stderr = Arc::new(Mutex::new(String::new()));
        let mut err_pipe = child.stderr.take().unwrap();
        let sink = stderr.clone();
        let stderr_thread = std::thread::spawn(move || {
            let mut buf = [0u8; 4096];
            loop {
                match err_pipe.read(&mut buf) {
                    Ok(0) | Err(_) => return,
                    Ok(n) => sink
                        .lock()
                        .unwrap()
                        .push_str(&String::from_utf8_lossy(&buf[..n])),
                }
            }
        });
        Proc {
            name: name.to_string(),
            child,
            stdout_lines: Some(rx),
            stderr,
            stderr_thread: Some(stderr_thread),
        }
    }

    /// What it wrote to stderr so far.
    pub fn stderr(&self) -> String {
        self.stderr.lock().unwrap().clone()
    }

    /// Waits until its stderr shows `text`, at most `timeout` (then panics
    /// with its stderr).
    pub fn wait_for_stderr(&self, text: &str, timeout: Duration) {
        let end = Instant::now() + timeout;
        while !self.stderr().contains(text) {
            assert!(
                Instant::now() < end,
                "{}: no {text:?} within {timeout:?} in:\n{}",
                self.name,
                self.stderr()
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// The next stdout line, waiting at most `timeout`.
    pub fn line(&mut self, timeout: Duration) -> Option<String> {
        self.stdout_lines.as_ref()?.recv_timeout(timeout).ok()
    }

    /// Waits for the exit, at most `timeout` (then kills it and panics with its stderr).
    pub fn wait(&mut self, timeout: Duration) -> ExitStatus {
        let end = Instant::now() + timeout;
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                if let Some(t) = self.stderr_thread.take() {
                    let _ = t.join();
                }
                return s;
            }
            if Instant::now() >= end {
                let _ = self.child.kill();
                let _ = self.child.wait();
                panic!(
                    "{} did not finish within {timeout:?}; stderr:\n{}",
                    self.name,
                    self.stderr()
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// All remaining stdout lines (after the process ended).
    pub fn rest_of_stdout(&mut self) -> Vec<String> {
        let mut v = Vec::new();
        if let Some(rx) = &self.stdout_lines {
            while let Ok(l) = rx.recv_timeout(Duration::from_millis(500)) {
                v.push(l);
            }
        }
        v
    }

    /// Sends a signal by name (`INT`, `TERM`).
    pub fn signal(&self, sig: &str) {
        let ok = Command::new("kill")
            .arg(format!("-{sig}"))
            .arg(self.child.id().to_string())
            .status()
            .unwrap()
            .success();
        assert!(ok, "kill -{sig} {}", self.child.id());
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// `sitl/pymavlink_sim.py` with `args`.
pub fn python_sim(args: &[&str]) -> Proc {
    let mut cmd = Command::new(python());
    cmd.arg(root().join("sitl/pymavlink_sim.py")).args(args);
    Proc::spawn("pymavlink_sim", &mut cmd)
}

/// `metafly fly --policy <shipped> ` + `args`.
pub fn fly(args: &[&str]) -> Proc {
    fly_policy(&policy(), args)
}

/// `metafly fly --policy POLICY` with `args`.
pub fn fly_policy(policy: &std::path::Path, args: &[&str]) -> Proc {
    let mut cmd = metafly();
    cmd.arg("fly").arg("--policy").arg(policy).args(args);
    Proc::spawn("metafly fly", &mut cmd)
}

/// `metafly sitl` with `args`.
pub fn sitl(args: &[&str]) -> Proc {
    let mut cmd = metafly();
    cmd.arg("sitl").args(args);
    Proc::spawn("metafly sitl", &mut cmd)
}

/// `metafly record` with `args`.
pub fn record(args: &[&str]) -> Proc {
    let mut cmd = metafly();
    cmd.arg("record").args(args);
    Proc::spawn("metafly record", &mut cmd)
}

/// `metafly adapt` with `args`.
pub fn adapt(args: &[&str]) -> Proc {
    let mut cmd = metafly();
    cmd.arg("adapt").args(args);
    Proc::spawn("metafly adapt", &mut cmd)
}

/// A gzip file's text.
pub fn read_gz(path: &Path) -> String {
    let f = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut s = String::new();
    flate2::read::GzDecoder::new(f)
        .read_to_string(&mut s)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    s
}

/// Reads `n` JSON lines of a process's stdout.
pub fn json_lines(p: &mut Proc, n: usize, timeout: Duration) -> Vec<serde_json::Value> {
    let end = Instant::now() + timeout;
    let mut v = Vec::new();
    while v.len() < n {
        let left = end.saturating_duration_since(Instant::now());
        let Some(l) = p.line(left) else {
            panic!(
                "{}: {} of {n} JSON lines within {timeout:?}; stderr:\n{}",
                p.name,
                v.len(),
                p.stderr()
            );
        };
        v.push(
            serde_json::from_str(&l).unwrap_or_else(|e| panic!("{}: not JSON: {l:?}: {e}", p.name)),
        );
    }
    v
}

/// The single JSON object a finished process printed last on stdout.
pub fn last_json(p: &mut Proc) -> serde_json::Value {
    let lines = p.rest_of_stdout();
    let l = lines
        .last()
        .unwrap_or_else(|| panic!("{}: no stdout; stderr:\n{}", p.name, p.stderr()));
    serde_json::from_str(l).unwrap_or_else(|e| panic!("{}: not JSON: {l:?}: {e}", p.name))
}

/// Asserts a Python-vehicle episode line shows a flight that ended at its target.
pub fn assert_reached(ep: &serde_json::Value) {
    assert_eq!(ep["reason"], "time_limit", "{ep}");
    let d = ep["final_distance_m"].as_f64().unwrap();
    assert!(d <= 0.5, "final distance {d} m: {ep}");
    assert_eq!(ep["refused_controls"], 0, "{ep}");
}

/// Copies MAVLink between a byte stream (TCP, a pseudo-terminal master) and
/// a UDP vehicle: stream bytes are cut into frames, one datagram each (the
/// Python vehicle parses each datagram on its own); datagrams are written
/// to the stream as they come. Stops when dropped.
pub struct Bridge {
    /// The UDP port the vehicle sends to (`udpout:127.0.0.1:PORT`).
    pub udp_port: u16,
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
}

impl Bridge {
    pub fn new<R, W>(mut stream_rx: R, mut stream_tx: W) -> Bridge
    where
        R: Read + Send + 'static,
        W: Write + Send + 'static,
    {
        let udp = UdpSocket::bind("127.0.0.1:0").unwrap();
        udp.set_read_timeout(Some(Duration::from_millis(50)))
            .unwrap();
        let udp_port = udp.local_addr().unwrap().port();
        let udp2 = udp.try_clone().unwrap();
        let vehicle: Arc<Mutex<Option<SocketAddr>>> = Arc::new(Mutex::new(None));
        let stop = Arc::new(AtomicBool::new(false));
        let (v1, s1) = (vehicle.clone(), stop.clone());
        let to_stream = std::thread::spawn(move || {
            let mut buf = [0u8; 2048];
            while !s1.load(Ordering::Relaxed) {
                if let Ok((n, from)) = udp.recv_from(&mut buf) {
                    *v1.lock().unwrap() = Some(from);
                    if stream_tx.write_all(&buf[..n]).is_err() {
                        return;
                    }
                    let _ = stream_tx.flush();
                }
            }
        });
        let (v2, s2) = (vehicle, stop.clone());
        let to_udp = std::thread::spawn(move || {
            let mut dec = Decoder::<CompanionMsg>::new();
            let mut buf = [0u8; 4096];
            while !s2.load(Ordering::Relaxed) {
                let n = match stream_rx.read(&mut buf) {
                    Ok(0) => return,
                    Ok(n) => n,
                    Err(e)
                        if matches!(
                            e.kind(),
                            std::io::ErrorKind::TimedOut | std::io::ErrorKind::WouldBlock
                        ) =>
                    {
                        continue
                    }
                    Err(_) => return,
                };
                dec.push(&buf[..n]);
                while dec.next().is_some() {
                    let (Some(frame), Some(to)) = (dec.last_frame(), *v2.lock().unwrap()) else {
                        continue;
                    };
                    let _ = udp2.send_to(frame, to);
                }
            }
        });
        Bridge {
            udp_port,
            stop,
            threads: vec![to_stream, to_udp],
        }
    }
}

impl Drop for Bridge {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // The threads notice within their read timeouts; do not wait on a
        // stream read that may never time out.
        self.threads.clear();
    }
}

/// Runs a Python snippet with the venv's Python and returns its stdout.
pub fn python_snippet(code: &str, args: &[&str]) -> String {
    let out = Command::new(python())
        .arg("-c")
        .arg(code)
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "python snippet failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}
