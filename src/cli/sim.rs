//! `metafly sim ...`: headless episodes and reference verification.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Subcommand;

use metafly::sim::reference;

#[derive(Subcommand, Debug)]
pub enum SimCommand {
    /// Replay a reference file and compare every recorded value; exit 0 only when all episodes are within bounds.
    Verify {
        /// A `trajectories.jsonl` or `expert_demos.jsonl` file (plain or gzipped).
        #[arg(long)]
        reference: PathBuf,
    },
}

pub fn run(cmd: SimCommand) -> Result<ExitCode> {
    match cmd {
        SimCommand::Verify { reference } => verify(&reference),
    }
}

fn verify(path: &std::path::Path) -> Result<ExitCode> {
    let episodes = reference::read_file(path).context("reading the reference file")?;
    let report = reference::verify(&episodes);
    println!("{}", report.render());
    Ok(if report.passed() == episodes.len() {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}
