//! `metafly record`: demonstrations from the vehicle's own controller.
//!
//! The companion asks the vehicle to arm and fly AUTO (`Pilot::Vehicle`),
//! never sends a setpoint, and builds the observation of every state with
//! the one builder (`sim::obs::observe`, as in training). Each state's
//! observation is paired with the SERVO_OUTPUT_RAW of the state after it,
//! which holds the thrust commanded during that step (docs/mavlink.md
//! §3.2): PWM → u → a via `frames`. Pairs are kept only while the vehicle
//! is armed in AUTO, from the first step of an episode whose motors are not
//! off (the throw and fall steps and IDLE report 1000/1000 µs), and only
//! between consecutive states (a lost state drops its pair). An episode
//! ends when the vehicle disarms; its last pair gets `done: true`.
//!
//! The file (`metafly-demos/1`) is streamed to a temporary file beside
//! `--out` and renamed into place at the end, so no half-written file ever
//! carries the final name. AUTO runs on the vehicle's wall clock (60 Hz,
//! also in lockstep), so recording S seconds takes S seconds.
//!
//! Stop: after `--seconds` (default 60) or `--pairs`, or Ctrl-C (then the
//! pairs so far are written and the exit code is 130). The vehicle is left
//! flying in AUTO: nothing is disarmed. A link lost mid-recording (the
//! vehicle silent for `--timeout`) writes nothing and exits 1. Exit 2: bad
//! arguments. The session is `io::record::record`; this file prints.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Args;

use metafly::companion::{CompanionConfig, OnShutdown, Pilot};
use metafly::io::record::{RecordConfig, Recorded};
use metafly::io::url::DEFAULT_COMPANION;
use metafly::io::Connection;
use metafly::learn::demos::{DemoHeader, DemoWriter};
use metafly::mav::tlog::TlogWriter;

use super::fly::{runtime, seconds};
use super::link_opts;

#[derive(Args, Debug)]
pub struct RecordArgs {
    /// Where the vehicle is (as for `fly`).
    #[arg(long, default_value = DEFAULT_COMPANION)]
    pub connect: Connection,
    /// The demo file to write (metafly-demos/1, JSON Lines).
    #[arg(long)]
    pub out: PathBuf,
    /// Record for this many seconds of wall clock (default 60).
    #[arg(long, conflicts_with = "pairs")]
    pub seconds: Option<f64>,
    /// Record until this many pairs are in.
    #[arg(long)]
    pub pairs: Option<usize>,
    /// Record every frame both ways into this .tlog.
    #[arg(long)]
    pub tlog: Option<PathBuf>,
    #[command(flatten)]
    pub signing: link_opts::SigningArgs,
    /// Give up when no vehicle is heard for this many seconds (at start or later).
    #[arg(long, default_value_t = 10.0)]
    pub timeout: f64,
    /// The vehicle's system id (0: the first system heard).
    #[arg(long, default_value_t = 1)]
    pub sysid: u8,
    /// Print one JSON summary on stdout at exit.
    #[arg(long)]
    pub json: bool,
    /// No status lines.
    #[arg(long, short)]
    pub quiet: bool,
}

pub fn run(a: RecordArgs) -> Result<ExitCode> {
    let duration = match (a.seconds, a.pairs) {
        (_, Some(0)) => anyhow::bail!("--pairs must be at least 1"),
        (_, Some(_)) => None,
        (s, None) => Some(seconds("--seconds", s.unwrap_or(60.0))?),
    };
    let timeout = seconds("--timeout", a.timeout)?;
    let ccfg = CompanionConfig {
        vehicle_sysid: (a.sysid != 0).then_some(a.sysid),
        episodes: u32::MAX,
        step_events: true,
        pilot: Pilot::Vehicle { arm: true },
        on_shutdown: OnShutdown::HandBack,
        ..CompanionConfig::default()
    };
    let tlog = a
        .tlog
        .as_ref()
        .map(|p| TlogWriter::create(p).context("--tlog"))
        .transpose()?;
    super::common::ensure_parent(&a.out)?;
    let header = DemoHeader::new(
        format!("the vehicle's AUTO controller at {}", a.connect),
        std::env::args().collect::<Vec<_>>().join(" "),
    );
    let writer = DemoWriter::create(&a.out, &header).with_context(|| "--out")?;
    let tmp = metafly::learn::demos::temp_path(&a.out);
    // A refused signing setting also removes the file just begun.
    let result = a.signing.to_config().and_then(|signing| {
        let cfg = RecordConfig {
            connect: a.connect.clone(),
            out: a.out.clone(),
            companion: ccfg,
            duration,
            pairs: a.pairs,
            tlog,
            timeout,
            quiet: a.quiet,
            signing,
        };
        runtime()?.block_on(record(&a, cfg, writer))
    });
    if result.as_ref().map_or(true, |c| *c == ExitCode::from(1)) {
        // Nothing half-written stays behind.
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

async fn record(a: &RecordArgs, cfg: RecordConfig, writer: DemoWriter) -> Result<ExitCode> {
    let mut say = |l: String| eprintln!("{l}");
    let warn = link_opts::warn_unpersisted;
    match metafly::io::record::record(cfg, writer, &mut say, warn).await? {
        Recorded::LinkLost { error, pairs } => {
            eprintln!("error: {error}; {pairs} pairs were recorded and are NOT written");
            Ok(ExitCode::from(1))
        }
        Recorded::Done(s) => {
            if a.json {
                println!("{}", serde_json::to_string(&s)?);
            }
            Ok(if s.stopped == "interrupted" {
                ExitCode::from(130)
            } else {
                ExitCode::SUCCESS
            })
        }
    }
}
