//! `metafly demos`: expert demonstrations in the `metafly-demos/1` format
//! (see [`metafly::learn::demos`]), optionally degraded for the paper's
//! low-quality study.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Args;

use metafly::learn::demos::{generate, DemoGenConfig, DemoHeader, DemoWriter, Demonstrator};
use metafly::policy::{MlpPolicy, PolicyFile};

use super::bench::scenario_arg;

#[derive(Args, Debug)]
pub struct DemosArgs {
    /// The expert: a policy file (flown deterministically), `auto` for the
    /// model-based AUTO controller on each episode's true dynamics, or
    /// `auto-nominal` for AUTO planning with the nominal dynamics.
    #[arg(long)]
    pub expert: ExpertArg,
    /// Scenario: a shipped name or a path to a .toml file.
    #[arg(long, default_value = "sitl/scenarios/default.toml")]
    pub scenario: String,
    /// State-action pairs to write (the paper uses 1000 per task).
    #[arg(long, default_value_t = 1000)]
    pub pairs: usize,
    /// Seed of the first episode; episode k uses seed + k (the episodes `metafly eval --seed` scores).
    #[arg(long, default_value_t = metafly::learn::seeds::EVALUATION_SEED)]
    pub seed: u64,
    /// Output file (.jsonl), written atomically.
    #[arg(long)]
    pub out: PathBuf,
    /// Gaussian noise std added to every executed and recorded action, then clipped to [-1, 1].
    #[arg(long, default_value_t = 0.0)]
    pub action_noise: f64,
    /// Probability of replacing an action by a uniformly random one in [-1, 1]².
    #[arg(long, default_value_t = 0.0)]
    pub epsilon: f64,
}

/// `--expert`: a policy file, `auto` or `auto-nominal`.
#[derive(Clone, Debug)]
pub enum ExpertArg {
    /// The model-based AUTO controller on each episode's true dynamics.
    Auto,
    /// AUTO planning with the nominal dynamics whatever the episode's are.
    AutoNominal,
    /// A policy file.
    File(PathBuf),
}

impl std::str::FromStr for ExpertArg {
    type Err = std::convert::Infallible;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(match s {
            "auto" => ExpertArg::Auto,
            "auto-nominal" => ExpertArg::AutoNominal,
            _ => ExpertArg::File(PathBuf::from(s)),
        })
    }
}

impl std::fmt::Display for ExpertArg {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ExpertArg::Auto => f.write_str("auto"),
            ExpertArg::AutoNominal => f.write_str("auto-nominal"),
            ExpertArg::File(p) => write!(f, "{}", p.display()),
        }
    }
}

/// A loaded `--expert`.
pub enum LoadedExpert {
    /// AUTO.
    Auto,
    /// AUTO on the nominal dynamics.
    AutoNominal,
    /// A policy file's deterministic policy.
    Policy(Box<MlpPolicy>),
}

impl ExpertArg {
    /// Loads the policy file, if any.
    pub fn load(&self) -> Result<LoadedExpert> {
        Ok(match self {
            ExpertArg::Auto => LoadedExpert::Auto,
            ExpertArg::AutoNominal => LoadedExpert::AutoNominal,
            ExpertArg::File(p) => LoadedExpert::Policy(Box::new(PolicyFile::load(p)?.policy())),
        })
    }
}

impl LoadedExpert {
    /// The demonstrator flying it.
    pub fn demonstrator(&mut self) -> Demonstrator<'_> {
        match self {
            LoadedExpert::Auto => Demonstrator::Auto,
            LoadedExpert::AutoNominal => {
                Demonstrator::AutoModel(metafly::learn::demos::nominal_dynamics())
            }
            LoadedExpert::Policy(p) => Demonstrator::Policy(&mut **p),
        }
    }
}

pub fn run(a: DemosArgs) -> Result<ExitCode> {
    let cfg = DemoGenConfig {
        pairs: a.pairs,
        seed: a.seed,
        action_noise: a.action_noise,
        epsilon: a.epsilon,
    };
    cfg.validate().map_err(anyhow::Error::msg)?;
    let mut expert = a.expert.load()?;
    let scenario = scenario_arg(&a.scenario).context("loading the scenario")?;
    let mut source = format!("{} on scenario {}", a.expert, scenario.name);
    if cfg.action_noise > 0.0 || cfg.epsilon > 0.0 {
        source.push_str(&format!(
            ", degraded: action_noise {}, epsilon {}",
            cfg.action_noise, cfg.epsilon
        ));
    }
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    if let Some(dir) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let mut w = DemoWriter::create(&a.out, &DemoHeader::new(source, command))?;
    let s = generate(&mut expert.demonstrator(), &scenario, &cfg, |p| w.push(p))?;
    let path = w.finish()?;
    eprintln!(
        "wrote {} pairs from {} episodes (seeds {}..{}) to {}; {} complete episodes: mean return {:.1}, failures {:.1}%, {} random actions",
        s.pairs,
        s.episodes,
        a.seed,
        a.seed + s.episodes as u64 - 1,
        path.display(),
        s.complete_episodes,
        s.mean_return,
        100.0 * s.failure_rate,
        s.random_actions
    );
    Ok(ExitCode::SUCCESS)
}
