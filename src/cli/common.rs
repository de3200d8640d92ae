//! Helpers shared by the commands: provenance, progress bars, CSV curves.

use std::path::Path;

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};

use metafly::learn::eval::EvalSummary;
use metafly::policy::Provenance;

/// The code revision this binary was built from.
pub const CODE_REVISION: &str = env!("METAFLY_GIT_REV");

/// Provenance of a policy made by this process.
pub fn provenance(
    seed: u64,
    env_steps: u64,
    wall_time_s: f64,
    eval: Option<&EvalSummary>,
) -> Provenance {
    Provenance {
        command_line: std::env::args().collect(),
        seed,
        code_revision: CODE_REVISION.to_string(),
        env_steps,
        wall_time_s,
        evaluation: eval.map(|e| match serde_json::to_value(e) {
            Ok(serde_json::Value::Object(m)) => m,
            _ => serde_json::Map::new(),
        }),
    }
}

/// A progress bar over `total` env steps (hidden when stderr is not a terminal).
pub fn steps_bar(total: u64) -> ProgressBar {
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} steps {per_sec} {msg}",
        )
        .expect("valid template"),
    );
    bar
}

/// A CSV file with a header line, flushed per row so a killed run keeps its
/// curve (the `csv` crate's writer: a field with a comma or quote is quoted).
pub struct Csv {
    out: csv::Writer<std::fs::File>,
    path: std::path::PathBuf,
}

impl Csv {
    /// Creates `path` (and its directory) with `header` (comma-separated
    /// column names).
    pub fn create(path: &Path, header: &str) -> Result<Self> {
        ensure_parent(path)?;
        let out = csv::WriterBuilder::new()
            .has_headers(false)
            .from_path(path)
            .with_context(|| format!("creating {}", path.display()))?;
        let mut c = Csv {
            out,
            path: path.to_path_buf(),
        };
        c.row(header.split(','))?;
        Ok(c)
    }

    /// Appends one row.
    pub fn row<I>(&mut self, fields: I) -> Result<()>
    where
        I: IntoIterator,
        I::Item: AsRef<[u8]>,
    {
        self.out
            .write_record(fields)
            .and_then(|()| Ok(self.out.flush()?))
            .with_context(|| format!("writing {}", self.path.display()))
    }
}

/// Creates the parent directory of `path` if it has one.
pub fn ensure_parent(path: &Path) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    Ok(())
}

/// Writes a trained policy atomically, creating its directory.
pub fn save_policy(file: &metafly::policy::PolicyFile, out: &Path) -> Result<()> {
    ensure_parent(out)?;
    file.save_atomic(out)?;
    Ok(())
}

/// Prints the final deterministic evaluation a trainer stores in provenance.
pub fn print_final_eval(scenario: &str, e: &EvalSummary) {
    eprintln!(
        "deterministic eval on {} seeds 1000..{}: mean return {:.1}, median {:.1}, failures {:.1}%, arrival {:.1}%",
        scenario,
        999 + e.episodes,
        e.mean_return,
        e.median_return,
        100.0 * e.failure_rate,
        100.0 * e.arrival_rate
    );
}

/// Where a learning curve goes by default: beside the output, `.curve.csv`.
pub fn default_curve_path(out: &Path) -> std::path::PathBuf {
    out.with_extension("curve.csv")
}

/// `--realtime [--rt-priority N]` of the commands that fly.
#[derive(clap::Args, Debug, Clone, Copy, Default)]
pub struct RealtimeArgs {
    /// Real time: SCHED_FIFO for the control thread and all memory locked
    /// (mlockall); where the system refuses, a warning and normal scheduling.
    #[arg(long)]
    pub realtime: bool,
    /// SCHED_FIFO priority with --realtime (1..=99; moderate by default, below
    /// the kernel's interrupt threads).
    #[arg(long, default_value_t = metafly::io::realtime::DEFAULT_PRIORITY,
          value_parser = clap::value_parser!(i32).range(1..=99), requires = "realtime")]
    pub rt_priority: i32,
}

impl RealtimeArgs {
    /// With `--realtime`: puts the calling thread (the one that will run the
    /// control loop) under SCHED_FIFO and locks memory, printing what was
    /// obtained on stderr and a warning for what was refused.
    pub fn apply(&self) -> Option<metafly::io::realtime::Realtime> {
        if !self.realtime {
            return None;
        }
        let rt = metafly::io::realtime::enable(self.rt_priority);
        for w in rt.warnings() {
            eprintln!("warning: {w}");
        }
        eprintln!("{}", rt.describe());
        Some(rt)
    }
}
