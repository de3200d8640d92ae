//! Helpers of the runtime integration tests: child processes that are
//! killed when a test fails, waiting with a deadline, the Python vehicle,
//! the shipped policy, and byte bridges from a MAVLink stream (TCP, a
//! pseudo-terminal) to the Python vehicle's UDP.
#![allow(dead_code)]

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, UdpSocket};
use std::path::PathBuf;
use std::process::{Child, ChildStdout, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use metafly::mav::codec::Decoder;
use metafly::mav::proto::CompanionMsg;

// Shared with the other suites, formatted by their owners.
#[rustfmt::skip]
#[path = "../common/mod.rs"]
mod common;
pub use common::*;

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
