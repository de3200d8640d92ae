//! Command-line front end: clap arguments turned once into validated
//! configuration, then handed to the library. Errors are `anyhow` here only.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod adapt;
mod bench;
mod common;
mod demo;
mod demos;
mod eval;
mod experiment;
mod fly;
mod link_opts;
mod record;
mod recoverable;
mod sim;
mod sitl;
mod soak;
mod train;

/// metafly: fly and adapt a Reptile+GAIL meta-policy for a planar drone over MAVLink.
#[derive(Parser, Debug)]
#[command(name = "metafly", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// The bundled simulator core: run headless episodes, verify against reference files.
    #[command(subcommand)]
    Sim(sim::SimCommand),
    /// Throughput measurements that print their figures.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Train a policy: PPO (and the imitation and meta-learners).
    #[command(subcommand)]
    Train(train::TrainCommand),
    /// Evaluate a policy file deterministically over episode seeds.
    Eval(eval::EvalArgs),
    /// Write expert demonstrations (state-action pairs) from a policy file.
    Demos(demos::DemosArgs),
    /// The companion runtime: fly a policy file against a vehicle over MAVLink.
    Fly(fly::FlyArgs),
    /// Adapt a policy on site: K inner Reptile+GAIL steps flown over MAVLink (or offline).
    Adapt(adapt::AdaptArgs),
    /// Record demonstrations while the vehicle's own controller flies (AUTO) over MAVLink.
    Record(record::RecordArgs),
    /// The bundled simulator as a MAVLink vehicle over UDP/TCP/serial.
    Sitl(sitl::SitlArgs),
    /// The one-command demo: in-process SITL + companion over loopback UDP, summary, .tlog and PNG.
    Demo(demo::DemoArgs),
    /// Regenerate one of the paper's experiments (CSV + PNG in docs/results).
    Experiment(experiment::ExperimentArgs),
}

/// Parses the command line and runs it; prints the error chain on failure.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Sim(c) => sim::run(c),
        Command::Bench(c) => bench::run(c),
        Command::Train(c) => train::run(c),
        Command::Eval(a) => eval::run(a),
        Command::Demos(a) => demos::run(a),
        Command::Fly(a) => fly::run(a),
        Command::Adapt(a) => adapt::run(a),
        Command::Record(a) => record::run(a),
        Command::Sitl(a) => sitl::run(a),
        Command::Demo(a) => demo::run(a),
        Command::Experiment(a) => experiment::run(a),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}
