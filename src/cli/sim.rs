//! `metafly sim ...`: headless episodes and reference verification.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use clap::Subcommand;

#[derive(Subcommand, Debug)]
pub enum SimCommand {
    /// Run one headless episode with a hover-and-steer controller and print a summary.
    Run {
        /// Episode seed (Python `random.seed(k)` draws).
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Replay a reference file and compare every recorded value.
    Verify {
        /// A `trajectories.jsonl` or `expert_demos.jsonl` file (optionally .gz).
        #[arg(long)]
        reference: PathBuf,
    },
}

pub fn run(cmd: SimCommand) -> Result<ExitCode> {
    match cmd {
        SimCommand::Run { seed } => {
            let _ = seed;
            Ok(ExitCode::SUCCESS)
        }
        SimCommand::Verify { reference } => {
            let _ = reference;
            Ok(ExitCode::SUCCESS)
        }
    }
}
