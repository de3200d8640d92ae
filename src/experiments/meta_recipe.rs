//! The shipped meta-policy's recipe: one TOML file
//! (`policies/recipes/meta.toml`) and one function from it to the policy,
//! used by `metafly train meta` and by `metafly experiment generalise`
//! (which trains it for several seeds).
//!
//! Two stages and an optional third, all on the meta-training task
//! distribution (`tasks`: every episode or task draws mass, inertia,
//! per-motor gains, motor lag, wind and sensor noise from ranges wider than
//! every shipped scenario):
//!
//! 1. **pre-training by DAgger distillation** of the AUTO controller
//!    ([`crate::learn::distill`]): AUTO on each episode's true dynamics (a
//!    privileged teacher) labels every state the student visits; the
//!    student reads a history of past steps ([`crate::policy::history`]), so
//!    it can tell the dynamics apart from what it observes;
//! 2. **Reptile + GAIL** (the paper's Algorithm 2, [`crate::learn::reptile`])
//!    from the student: tasks drawn from the same distribution, AUTO
//!    demonstrations per task, GAIL inner steps whose behaviour-cloning line
//!    uses DAgger relabelling of the visited states
//!    ([`crate::learn::gail::GailConfig::dagger`]);
//! 3. **PPO fine-tuning on the env reward** (`finetune_steps`, `[finetune]`
//!    over [`PpoConfig::fast`], the network and history the student's):
//!    domain randomisation over the same tasks. Imitation alone leaves the
//!    policy only as good as its copy of AUTO, whose recovery labels it
//!    cannot reproduce from what it observes; the reward says what a
//!    recovery is for.
//!
//! Everything is deterministic for a seed and independent of `threads`.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::learn::demos::Demonstrator;
use crate::learn::distill::{DistillConfig, DistillError};
use crate::learn::eval::EvalSummary;
use crate::learn::gail::GailError;
use crate::learn::meta::{ExpertPool, TaskDistribution};
use crate::learn::overlay::overlay_table;
use crate::learn::ppo::PpoConfig;
use crate::learn::reptile::ReptileConfig;
use crate::learn::run::{
    finish, model_history, policy_file, train, FinalEval, Learner, RunError, Start,
};
use crate::nn::ActorCritic;
use crate::policy::file::PolicyFileError;
use crate::policy::history::HistorySpec;
use crate::policy::normaliser::Normaliser;
use crate::policy::PolicyFile;
use crate::sim::scenario::{Scenario, ScenarioError};

/// The recipe file's schema; paths are relative to the file's folder.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RecipeFile {
    tasks: PathBuf,
    starts: Option<PathBuf>,
    distill_steps: u64,
    meta_steps: u64,
    demo_tasks: usize,
    demo_episodes: usize,
    #[serde(default)]
    distill: toml::Table,
    #[serde(default)]
    reptile: toml::Table,
    #[serde(default)]
    finetune_steps: u64,
    #[serde(default)]
    finetune: toml::Table,
}

/// A loaded recipe.
#[derive(Clone, Debug)]
pub struct MetaRecipe {
    /// The file it came from.
    pub path: PathBuf,
    /// The meta-training task distribution.
    pub tasks: Scenario,
    /// A second distillation stream of the same tasks with short episodes
    /// (more throw recoveries per sample), if any.
    pub starts: Option<Scenario>,
    /// Env steps of the distillation stage.
    pub distill_steps: u64,
    /// Env steps of the Reptile + GAIL stage.
    pub meta_steps: u64,
    /// Tasks AUTO demonstrates for the expert pool.
    pub demo_tasks: usize,
    /// AUTO episodes per demonstrated task.
    pub demo_episodes: usize,
    /// The distillation's configuration (the file's `[distill]` over
    /// [`DistillConfig::default`]).
    pub distill: DistillConfig,
    /// The meta-learner's (the file's `[reptile]` over
    /// [`ReptileConfig::reptile_gail`]); its `ppo` network and history are
    /// the distilled student's.
    pub reptile: ReptileConfig,
    /// Env steps of the PPO fine-tuning stage (0 = none).
    pub finetune_steps: u64,
    /// Its configuration (the file's `[finetune]` over
    /// [`PpoConfig::fast`]); network and history are the student's.
    pub finetune: PpoConfig,
}

/// Why a recipe could not be loaded or trained.
#[derive(Debug, thiserror::Error)]
pub enum RecipeError {
    /// The file could not be read.
    #[error("cannot read recipe {path}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The file's content was refused.
    #[error("recipe {path}: {reason}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A scenario named by the recipe did not load.
    #[error("recipe {path}")]
    Scenario {
        /// The recipe file.
        path: PathBuf,
        /// Why the scenario was refused.
        source: ScenarioError,
    },
    /// The distillation refused its inputs.
    #[error(transparent)]
    Distill(#[from] DistillError),
    /// The expert pool could not be built.
    #[error(transparent)]
    Gail(#[from] GailError),
    /// The meta-training stage failed.
    #[error(transparent)]
    Run(#[from] RunError),
}

impl MetaRecipe {
    /// Reads and checks a recipe file.
    pub fn load(path: impl AsRef<Path>) -> Result<MetaRecipe, RecipeError> {
        let path = path.as_ref().to_path_buf();
        let text = std::fs::read_to_string(&path).map_err(|source| RecipeError::Read {
            path: path.clone(),
            source,
        })?;
        let invalid = |reason: String| RecipeError::Invalid {
            path: path.clone(),
            reason,
        };
        let f: RecipeFile = toml::from_str(&text).map_err(|e| invalid(e.to_string()))?;
        let dir = path.parent().unwrap_or(Path::new("."));
        let scenario = |p: &Path| {
            Scenario::load(dir.join(p)).map_err(|source| RecipeError::Scenario {
                path: path.clone(),
                source,
            })
        };
        let tasks = scenario(&f.tasks)?;
        let starts = f.starts.as_deref().map(scenario).transpose()?;
        let distill: DistillConfig = overlay_table(&DistillConfig::default(), f.distill)
            .map_err(|e| invalid(format!("[distill]: {e}")))?;
        distill.validate().map_err(|e| invalid(e.to_string()))?;
        let mut reptile: ReptileConfig = overlay_table(&ReptileConfig::reptile_gail(), f.reptile)
            .map_err(|e| invalid(format!("[reptile]: {e}")))?;
        // The second stage continues the student: same network, same history.
        student_net(&mut reptile.ppo, &distill);
        reptile.validate().map_err(|e| invalid(e.to_string()))?;
        let mut finetune: PpoConfig = overlay_table(&PpoConfig::fast(), f.finetune)
            .map_err(|e| invalid(format!("[finetune]: {e}")))?;
        student_net(&mut finetune, &distill);
        finetune
            .validate()
            .map_err(|e| invalid(format!("[finetune]: {e}")))?;
        if f.distill_steps == 0 || f.meta_steps == 0 || f.demo_tasks == 0 || f.demo_episodes == 0 {
            return Err(invalid(
                "distill_steps, meta_steps, demo_tasks and demo_episodes must be positive".into(),
            ));
        }
        Ok(MetaRecipe {
            path,
            tasks,
            starts,
            distill_steps: f.distill_steps,
            meta_steps: f.meta_steps,
            demo_tasks: f.demo_tasks,
            demo_episodes: f.demo_episodes,
            distill,
            reptile,
            finetune_steps: f.finetune_steps,
            finetune,
        })
    }

    /// The recipe with every budget divided by `factor` (at least one
    /// round / iteration each): `--quick` runs and tests.
    pub fn scaled_down(&self, factor: u64) -> MetaRecipe {
        let f = factor.max(1);
        let mut r = self.clone();
        r.distill_steps = (r.distill_steps / f).max(1);
        r.meta_steps = (r.meta_steps / f).max(1);
        if r.finetune_steps > 0 {
            r.finetune_steps = (r.finetune_steps / f).max(1);
        }
        r.demo_tasks = (r.demo_tasks / f as usize).max(1);
        r
    }
}

/// The later stages continue the student: its network and input layout.
fn student_net(cfg: &mut PpoConfig, student: &DistillConfig) {
    cfg.hidden = student.hidden.clone();
    cfg.activation = student.activation;
    cfg.set_history_spec(student.history_spec());
}

/// A trained network with its normaliser and input layout.
#[derive(Clone, Debug)]
pub struct Net {
    /// Architecture.
    pub model: ActorCritic,
    /// Parameters `[actor | log_std | critic]`.
    pub params: Vec<f32>,
    /// Frozen normaliser.
    pub normaliser: Normaliser,
    /// Input layout.
    pub history: HistorySpec,
    /// Env steps of the stage that made it.
    pub env_steps: u64,
}

/// The stages' results.
#[derive(Clone, Debug)]
pub struct MetaTrained {
    /// The distilled student (stage 1).
    pub student: Net,
    /// The meta-policy (stage 2, fine-tuned by stage 3 if the recipe has
    /// one; its `env_steps` count both).
    pub meta: Net,
    /// Pairs in the expert pool and its mean AUTO return.
    pub pool: (usize, f64),
}

/// The two files `metafly train meta` writes, before the caller stamps
/// the command line, code revision and wall time into their provenance.
#[derive(Clone, Debug)]
pub struct MetaFiles {
    /// The distilled student (no final evaluation).
    pub student: PolicyFile,
    /// The meta-policy, with the final evaluation on the default scenario.
    pub meta: PolicyFile,
    /// That evaluation, if any episodes were asked for.
    pub evaluation: Option<EvalSummary>,
}

impl Net {
    /// Where the next stage starts.
    fn start(&self) -> Start {
        Start {
            model: self.model.clone(),
            params: self.params.clone(),
            normaliser: self.normaliser.clone(),
        }
    }

    fn file(&self, seed: u64) -> Result<PolicyFile, PolicyFileError> {
        let f = policy_file(
            &self.model,
            &self.params,
            &self.normaliser,
            seed,
            self.env_steps,
        )?;
        debug_assert_eq!(f.history(), self.history);
        Ok(f)
    }
}

impl MetaTrained {
    /// The student's and the meta-policy's files for training seed `seed`,
    /// the meta-policy evaluated deterministically on `eval_episodes`
    /// reporting episodes of the default scenario (`threads` threads). Its
    /// provenance counts both stages' env steps, and records its own
    /// stage's as `selected_at_env_steps`, as it always has.
    pub fn files(
        &self,
        seed: u64,
        eval_episodes: usize,
        threads: usize,
    ) -> Result<MetaFiles, RecipeError> {
        let default = Scenario::shipped("default").map_err(|source| RecipeError::Scenario {
            path: PathBuf::from("default"),
            source,
        })?;
        let none = FinalEval {
            scenario: default.clone(),
            episodes: 0,
        };
        let file = |n: &Net| n.file(seed).map_err(RunError::from);
        let (student, _) = finish(
            file(&self.student)?,
            seed,
            self.student.env_steps,
            &none,
            threads,
        );
        let (meta, evaluation) = finish(
            file(&self.meta)?,
            seed,
            self.student.env_steps + self.meta.env_steps,
            &FinalEval {
                scenario: default,
                episodes: eval_episodes,
            },
            threads,
        );
        Ok(MetaFiles {
            student,
            meta,
            evaluation,
        })
    }
}

/// Trains `recipe` with `seed`: distillation, then Reptile + GAIL from the
/// student. `log` hears one line per stage.
pub fn train_meta(
    recipe: &MetaRecipe,
    seed: u64,
    threads: usize,
    log: &mut dyn FnMut(&str),
) -> Result<MetaTrained, RecipeError> {
    let stage1 = Learner::Distill {
        cfg: recipe.distill.clone(),
        scenario: recipe.tasks.clone(),
        // A second stream of the same tasks with short episodes.
        mix: recipe.starts.iter().cloned().collect(),
    };
    let d = train(
        &stage1,
        None,
        seed,
        recipe.distill_steps,
        threads,
        None,
        &mut |_| {},
    )?;
    log(&format!(
        "seed {seed}: distilled {} env steps ({} rounds)",
        d.env_steps, d.iterations
    ));
    let student = Net {
        history: model_history(&d.model),
        model: d.model,
        params: d.params,
        normaliser: d.normaliser,
        env_steps: d.env_steps,
    };
    let dist = TaskDistribution::new(recipe.tasks.clone(), recipe.reptile.zone_fraction);
    let pool = ExpertPool::collect(
        &mut Demonstrator::Auto,
        &dist,
        recipe.demo_tasks,
        recipe.demo_episodes,
        0.0,
        seed,
        student.history,
    )?;
    let pool_figures = (pool.pairs(), pool.mean_return());
    let learner = Learner::ReptileGail {
        cfg: recipe.reptile.clone(),
        pool,
    };
    let t = train(
        &learner,
        Some(student.start()),
        seed,
        recipe.meta_steps,
        threads,
        None,
        &mut |_| {},
    )?;
    log(&format!(
        "seed {seed}: Reptile + GAIL {} env steps over {} demonstrated pairs",
        t.env_steps, pool_figures.0
    ));
    let mut meta = Net {
        model: t.model,
        params: t.params,
        normaliser: t.normaliser,
        history: student.history,
        env_steps: t.env_steps,
    };
    if recipe.finetune_steps > 0 {
        let cfg = PpoConfig {
            threads,
            ..recipe.finetune.clone()
        };
        let learner = Learner::Ppo {
            cfg,
            scenario: recipe.tasks.clone(),
            mix: recipe.starts.iter().cloned().collect(),
        };
        let f = train(
            &learner,
            Some(meta.start()),
            seed,
            recipe.finetune_steps,
            threads,
            None,
            &mut |_| {},
        )?;
        log(&format!(
            "seed {seed}: PPO fine-tuning {} env steps on the env reward",
            f.env_steps
        ));
        meta = Net {
            model: f.model,
            params: f.params,
            normaliser: f.normaliser,
            history: student.history,
            env_steps: meta.env_steps + f.env_steps,
        };
    }
    Ok(MetaTrained {
        meta,
        student,
        pool: pool_figures,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shipped() -> MetaRecipe {
        MetaRecipe::load(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/policies/recipes/meta.toml"
        ))
        .unwrap()
    }

    #[test]
    fn the_shipped_recipe_loads_with_the_students_network() {
        let r = shipped();
        assert_eq!(r.tasks.name, "tasks-wide");
        assert_eq!(r.reptile.ppo.history, r.distill.history);
        assert!(r.distill.history > 0);
        assert!(r.reptile.gail.dagger);
        assert_eq!(r.reptile.ppo.hidden, r.distill.hidden);
        assert!(r.finetune_steps > 0);
        assert_eq!(r.finetune.hidden, r.distill.hidden);
        assert_eq!(r.finetune.history_spec(), r.distill.history_spec());
    }

    #[test]
    fn a_tiny_recipe_trains_every_stage_deterministically() {
        let mut r = shipped().scaled_down(1000);
        r.distill.n_envs = 4;
        r.distill.round_steps = 50;
        r.reptile.tasks = 2;
        r.reptile.inner_iters = 1;
        r.finetune.n_envs = 4;
        r.finetune.batch_size = 128;
        let run = || train_meta(&r, 3, 1, &mut |_| {}).unwrap();
        let (a, b) = (run(), run());
        assert_eq!(a.meta.params, b.meta.params);
        assert_ne!(a.meta.params, a.student.params, "stage 2 moved the student");
        assert!(a.meta.params.iter().all(|v| v.is_finite()));
        assert_eq!(a.meta.history, r.distill.history_spec());
    }

    #[test]
    fn bad_recipes_are_refused_naming_the_problem() {
        let dir = tempfile::tempdir().unwrap();
        let write = |text: &str| {
            let p = dir.path().join("r.toml");
            std::fs::write(&p, text).unwrap();
            p
        };
        let base = "tasks = \"t.toml\"\ndistill_steps = 10\nmeta_steps = 10\ndemo_tasks = 1\ndemo_episodes = 1\n";
        std::fs::write(
            dir.path().join("t.toml"),
            "name = \"t\"\ndescription = \"d\"\n",
        )
        .unwrap();
        assert!(MetaRecipe::load(write(base)).is_ok());
        let e = MetaRecipe::load(write(&format!("{base}[distill]\nreplai = 2.0\n")))
            .unwrap_err()
            .to_string();
        assert!(e.contains("replai") && e.contains("r.toml"), "{e}");
        let e = MetaRecipe::load(write(&base.replace("t.toml", "missing.toml"))).unwrap_err();
        assert!(matches!(e, RecipeError::Scenario { .. }), "{e}");
        let e = MetaRecipe::load(write(&base.replace("meta_steps = 10", "meta_steps = 0")))
            .unwrap_err()
            .to_string();
        assert!(e.contains("meta_steps"), "{e}");
        let e = MetaRecipe::load(dir.path().join("none.toml")).unwrap_err();
        assert!(matches!(e, RecipeError::Read { .. }));
    }
}
