//! `metafly bench link`: the runtime's reaction time and cost.
//!
//! * **Latency**: a state received → its setpoint sent, over loopback UDP,
//!   against the SITL vehicle in lockstep (so states come as fast as they
//!   are answered). A sample runs from the return of the receive call that
//!   delivered the datagram completing a state (its LOCAL_POSITION_NED) to
//!   the return of the send call of the answering HIL_ACTUATOR_CONTROLS —
//!   decode, estimate, observation, normaliser, policy, encode, send. The
//!   same is measured in the same run for `sitl/py_companion.py
//!   --latency-samples` (a plain pymavlink companion, which times exactly
//!   that span itself) against the same vehicle, and the ratio printed.
//!   Percentiles are nearest-rank, as the Python side computes them.
//! * **Cost**: `metafly fly` (the real binary) flying
//!   `sitl/pymavlink_sim.py` in real time at 60 Hz for a while; its CPU
//!   share of one core and its resident memory, which `fly` reads from
//!   `/proc/self` and reports in its JSON summary.
//!
//! The Rust companion runs on the same current-thread runtime and with the
//! same companion settings as `metafly fly`.

use std::fmt;
use std::io::Read;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use serde::Serialize;

use crate::companion::{Companion, CompanionConfig};
use crate::io::{Connection, Driver, DriverOptions, Link};
use crate::mav::Encoder;
use crate::policy::Policy;
use crate::sim::params::TaskParams;
use crate::vehicle::{TaskSource, Vehicle, VehicleConfig};

/// The p99 target of the Rust runtime \[µs\].
pub const TARGET_P99_US: f64 = 200.0;
/// The goal for python / rust latency.
pub const TARGET_RATIO: f64 = 10.0;
/// CPU target of `metafly fly` at 60 Hz [% of one core].
pub const TARGET_CPU_PERCENT: f64 = 2.0;
/// Memory target of `metafly fly` \[MB\].
pub const TARGET_RSS_MB: f64 = 20.0;

/// Why a measurement failed.
#[derive(Debug, thiserror::Error)]
pub enum LinkBenchError {
    /// A socket or runtime could not be set up, or the run failed.
    #[error("{0}")]
    Io(String),
    /// A helper process failed or printed something unexpected.
    #[error("{what}: {why}")]
    Child {
        /// Which process.
        what: String,
        /// What went wrong (with its stderr tail).
        why: String,
    },
}

/// What to measure.
pub struct LinkBenchConfig {
    /// Latency samples per companion.
    pub samples: usize,
    /// Makes the policy the Rust companion flies.
    pub policy: Box<dyn Fn() -> Box<dyn Policy>>,
    /// The venv's Python (with pymavlink) and the `sitl/` directory; `None` skips the Python figures.
    pub python: Option<(PathBuf, PathBuf)>,
    /// The `metafly` binary and the policy file for the `fly` cost run; `None` skips it.
    pub fly: Option<(PathBuf, PathBuf)>,
    /// Length of the `fly` cost run \[s\].
    pub fly_seconds: f64,
}

/// Latency percentiles of one companion.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Latency {
    /// Samples taken.
    pub samples: usize,
    /// Median \[µs\].
    pub p50_us: f64,
    /// 99th percentile \[µs\].
    pub p99_us: f64,
    /// Mean \[µs\].
    pub mean_us: f64,
    /// Largest \[µs\].
    pub max_us: f64,
}

impl Latency {
    /// Nearest-rank figures of `us` (any order).
    pub fn from_us(mut us: Vec<f64>) -> Option<Latency> {
        if us.is_empty() {
            return None;
        }
        us.sort_by(f64::total_cmp);
        let rank = |p: f64| {
            let i = (p / 100.0 * us.len() as f64).ceil() as usize;
            us[i.clamp(1, us.len()) - 1]
        };
        Some(Latency {
            samples: us.len(),
            p50_us: rank(50.0),
            p99_us: rank(99.0),
            mean_us: us.iter().sum::<f64>() / us.len() as f64,
            max_us: us[us.len() - 1],
        })
    }
}

/// CPU and memory of `metafly fly` at 60 Hz.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FlyCost {
    /// Seconds measured.
    pub wall_s: f64,
    /// CPU [% of one core].
    pub cpu_percent: f64,
    /// Resident set at the end \[MB\].
    pub rss_mb: f64,
    /// Peak resident set \[MB\].
    pub peak_rss_mb: f64,
    /// States answered during the run.
    pub states: u64,
}

/// All figures.
#[derive(Clone, Debug, Serialize)]
pub struct LinkBenchReport {
    /// The Rust runtime.
    pub rust: Latency,
    /// `sitl/py_companion.py`, when measured.
    pub python: Option<Latency>,
    /// `metafly fly` at 60 Hz, when measured.
    pub fly: Option<FlyCost>,
}

/// Runs a lockstep SITL vehicle on its own thread and runtime, sending to
/// 127.0.0.1:`port`, until `stop` is dropped or fires.
fn vehicle_thread(
    port: u16,
    stop: tokio::sync::oneshot::Receiver<()>,
) -> std::thread::JoinHandle<Result<(), String>> {
    std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| e.to_string())?;
        rt.block_on(async move {
            let mut params = TaskParams::default();
            // Throws would end some episodes early; they change nothing here.
            params.mdp.initial_throw = false;
            let cfg = VehicleConfig {
                lockstep: true,
                first_seed: 1000,
                tasks: TaskSource::Fixed(params),
                ..VehicleConfig::default()
            };
            let conn = Connection::UdpOut {
                host: "127.0.0.1".into(),
                port,
            };
            let link = Link::open(&conn).await.map_err(|e| e.to_string())?;
            let mut d = Driver::new(
                Vehicle::new(cfg, Instant::now()),
                Encoder::new(1, 1),
                vec![link],
                None,
                DriverOptions::default(),
            );
            d.run(
                async {
                    let _ = stop.await;
                },
                |_, _| {},
            )
            .await
            .map(|_| ())
            .map_err(|e| e.to_string())
        })
    })
}

fn free_port() -> Result<u16, LinkBenchError> {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .and_then(|s| s.local_addr())
        .map(|a| a.port())
        .map_err(|e| LinkBenchError::Io(format!("no free UDP port: {e}")))
}

/// The Rust companion's latencies.
fn rust_latency(cfg: &LinkBenchConfig) -> Result<Latency, LinkBenchError> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| LinkBenchError::Io(e.to_string()))?;
    let samples = rt.block_on(async {
        let conn = Connection::UdpIn {
            host: "127.0.0.1".into(),
            port: 0,
        };
        let link = Link::open(&conn)
            .await
            .map_err(|e| LinkBenchError::Io(e.to_string()))?;
        let port = link.local_addr().map_or(0, |a| a.port());
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel();
        let vehicle = vehicle_thread(port, stop_rx);
        let ccfg = CompanionConfig {
            lockstep: true,
            episodes: u32::MAX,
            // As `metafly fly` runs it.
            step_events: true,
            ..CompanionConfig::default()
        };
        let c =
            Companion::new(ccfg, (cfg.policy)()).map_err(|e| LinkBenchError::Io(e.to_string()))?;
        let mut d = Driver::new(
            c,
            Encoder::new(1, crate::mav::proto::COMPANION_COMPID),
            vec![link],
            None,
            DriverOptions {
                peer_timeout: Some(Duration::from_secs(10)),
                silence_timeout: Some(Duration::from_secs(10)),
                latency_samples: cfg.samples,
            },
        );
        let mut last_step = None;
        let r = d
            .run(std::future::pending(), |n, _| {
                if let crate::io::Note::Event(crate::companion::Event::Step(s)) = n {
                    last_step = Some(s);
                }
            })
            .await;
        let _ = stop_tx.send(());
        let joined = vehicle
            .join()
            .map_err(|_| LinkBenchError::Io("the vehicle thread panicked".into()))?;
        r.map_err(|e| LinkBenchError::Io(e.to_string()))?;
        joined.map_err(LinkBenchError::Io)?;
        let us: Vec<f64> = d
            .latencies()
            .iter()
            .map(|d| d.as_secs_f64() * 1e6)
            .collect();
        Ok::<_, LinkBenchError>(us)
    })?;
    Latency::from_us(samples).ok_or_else(|| LinkBenchError::Io("no latency samples".into()))
}

fn child_err(what: &str, why: impl Into<String>) -> LinkBenchError {
    LinkBenchError::Child {
        what: what.to_string(),
        why: why.into(),
    }
}

fn tail(bytes: &[u8]) -> String {
    let s = String::from_utf8_lossy(bytes);
    let lines: Vec<&str> = s.lines().collect();
    lines[lines.len().saturating_sub(5)..].join("\n")
}

/// The pymavlink companion's own latency figures.
fn python_latency(
    cfg: &LinkBenchConfig,
    python: &PathBuf,
    sitl: &std::path::Path,
) -> Result<Latency, LinkBenchError> {
    const WHAT: &str = "sitl/py_companion.py";
    let port = free_port()?;
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel();
    let out = Command::new(python)
        .arg(sitl.join("py_companion.py"))
        .args(["--connect", &format!("udpin:127.0.0.1:{port}")])
        .args(["--lockstep", "--episodes", "0", "--timeout", "30"])
        .args(["--latency-samples", &cfg.samples.to_string()])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| child_err(WHAT, format!("cannot start {}: {e}", python.display())));
    let child = out?;
    let vehicle = vehicle_thread(port, stop_rx);
    let out = child
        .wait_with_output()
        .map_err(|e| child_err(WHAT, e.to_string()))?;
    let _ = stop_tx.send(());
    let _ = vehicle.join();
    if !out.status.success() {
        return Err(child_err(
            WHAT,
            format!("exit {}: {}", out.status, tail(&out.stderr)),
        ));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let v: serde_json::Value = serde_json::from_str(text.trim())
        .map_err(|e| child_err(WHAT, format!("not one JSON line ({e}): {text:?}")))?;
    let f = |k: &str| {
        v[k].as_f64()
            .ok_or_else(|| child_err(WHAT, format!("no {k} in {v}")))
    };
    Ok(Latency {
        samples: f("samples")? as usize,
        p50_us: f("p50_us")?,
        p99_us: f("p99_us")?,
        mean_us: f("mean_us")?,
        max_us: f("max_us")?,
    })
}

/// `metafly fly` against the Python vehicle in real time.
fn fly_cost(
    cfg: &LinkBenchConfig,
    python: &PathBuf,
    sitl: &std::path::Path,
    metafly: &PathBuf,
    policy: &PathBuf,
) -> Result<FlyCost, LinkBenchError> {
    const WHAT: &str = "metafly fly";
    let port = free_port()?;
    let mut sim = Command::new(python)
        .arg(sitl.join("pymavlink_sim.py"))
        .args(["--connect", &format!("udpout:127.0.0.1:{port}")])
        .args(["--throw", "off", "--seed", "1000"])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| child_err("sitl/pymavlink_sim.py", e.to_string()))?;
    let out = Command::new(metafly)
        .arg("fly")
        .args(["--connect", &format!("udpin:127.0.0.1:{port}")])
        .arg("--policy")
        .arg(policy)
        .args(["--episodes", "1000000", "--json", "--quiet"])
        .args(["--duration", &cfg.fly_seconds.to_string()])
        .stdin(Stdio::null())
        .output();
    let _ = sim.kill();
    let mut sim_err = Vec::new();
    if let Some(mut e) = sim.stderr.take() {
        let _ = e.read_to_end(&mut sim_err);
    }
    let _ = sim.wait();
    let out =
        out.map_err(|e| child_err(WHAT, format!("cannot start {}: {e}", metafly.display())))?;
    if !out.status.success() {
        return Err(child_err(
            WHAT,
            format!(
                "exit {}: {}\nvehicle: {}",
                out.status,
                tail(&out.stderr),
                tail(&sim_err)
            ),
        ));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let v: serde_json::Value = serde_json::from_str(text.trim())
        .map_err(|e| child_err(WHAT, format!("not one JSON line ({e}): {text:?}")))?;
    let u = &v["usage"];
    let num = |x: &serde_json::Value, k: &str| {
        x[k].as_f64()
            .ok_or_else(|| child_err(WHAT, format!("no {k} in {v}")))
    };
    Ok(FlyCost {
        wall_s: num(u, "wall_s")?,
        cpu_percent: num(u, "cpu_percent")?,
        rss_mb: num(u, "rss_kib")? / 1024.0,
        peak_rss_mb: num(u, "peak_rss_kib")? / 1024.0,
        states: num(&v["companion"], "states")? as u64,
    })
}

/// Runs the measurements.
pub fn run(cfg: &LinkBenchConfig) -> Result<LinkBenchReport, LinkBenchError> {
    let rust = rust_latency(cfg)?;
    let python = match &cfg.python {
        Some((py, sitl)) => Some(python_latency(cfg, py, sitl)?),
        None => None,
    };
    let fly = match (&cfg.python, &cfg.fly) {
        (Some((py, sitl)), Some((exe, policy))) if cfg.fly_seconds > 0.0 => {
            Some(fly_cost(cfg, py, sitl, exe, policy)?)
        }
        _ => None,
    };
    Ok(LinkBenchReport { rust, python, fly })
}

fn mark(ok: bool) -> &'static str {
    if ok {
        "ok"
    } else {
        "MISSED"
    }
}

impl fmt::Display for LinkBenchReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "state received -> setpoint sent, loopback UDP, lockstep SITL vehicle ({} samples)",
            self.rust.samples
        )?;
        writeln!(
            f,
            "{:<28} {:>9} {:>9} {:>9} {:>9}",
            "companion", "p50 µs", "p99 µs", "mean µs", "max µs"
        )?;
        let row = |f: &mut fmt::Formatter<'_>, name: &str, l: &Latency| {
            writeln!(
                f,
                "{name:<28} {:>9.1} {:>9.1} {:>9.1} {:>9.1}",
                l.p50_us, l.p99_us, l.mean_us, l.max_us
            )
        };
        row(f, "metafly (Rust)", &self.rust)?;
        if let Some(p) = &self.python {
            row(f, "py_companion.py (pymavlink)", p)?;
            let (r50, r99) = (p.p50_us / self.rust.p50_us, p.p99_us / self.rust.p99_us);
            writeln!(
                f,
                "{:<28} {:>8.1}x {:>8.1}x   (goal >= {TARGET_RATIO}x: {})",
                "ratio python / rust",
                r50,
                r99,
                mark(r50.min(r99) >= TARGET_RATIO)
            )?;
        }
        writeln!(
            f,
            "metafly p99 {:.1} µs (target <= {TARGET_P99_US} µs: {})",
            self.rust.p99_us,
            mark(self.rust.p99_us <= TARGET_P99_US)
        )?;
        if let Some(c) = &self.fly {
            writeln!(
                f,
                "metafly fly at 60 Hz vs pymavlink_sim.py, {:.1} s, {} states: cpu {:.2}% of one core (target <= {TARGET_CPU_PERCENT}%: {}), rss {:.1} MB, peak {:.1} MB (target <= {TARGET_RSS_MB} MB: {})",
                c.wall_s,
                c.states,
                c.cpu_percent,
                mark(c.cpu_percent <= TARGET_CPU_PERCENT),
                c.rss_mb,
                c.peak_rss_mb,
                mark(c.peak_rss_mb <= TARGET_RSS_MB)
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_percentiles() {
        let l = Latency::from_us((1..=100).map(f64::from).rev().collect()).unwrap();
        assert_eq!((l.p50_us, l.p99_us, l.max_us), (50.0, 99.0, 100.0));
        assert_eq!(l.mean_us, 50.5);
        let one = Latency::from_us(vec![7.0]).unwrap();
        assert_eq!((one.p50_us, one.p99_us), (7.0, 7.0));
        assert!(Latency::from_us(vec![]).is_none());
    }

    #[test]
    fn the_rust_latency_run_collects_its_samples() {
        let cfg = LinkBenchConfig {
            samples: 200,
            policy: Box::new(|| Box::new(crate::control::ObsPilot::new(&TaskParams::default()))),
            python: None,
            fly: None,
            fly_seconds: 0.0,
        };
        let r = run(&cfg).unwrap();
        assert_eq!(r.rust.samples, 200);
        assert!(r.rust.p50_us > 0.0 && r.rust.p50_us <= r.rust.p99_us);
        assert!(r.python.is_none() && r.fly.is_none());
        let text = r.to_string();
        assert!(text.contains("metafly (Rust)"), "{text}");
    }
}
