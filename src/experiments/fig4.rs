//! Fig. 4 (§3.2): DQN, GAIL and behaviour cloning on CartPole, GAIL and
//! BC imitating 30 state–action pairs of a PPO expert.
//!
//! Per training seed: a PPO expert ([`crate::cartpole::ppo`], its own
//! training episodes) is trained for [`Fig4Config::expert_epochs`] epochs;
//! it flies one greedy episode on the seed's demonstration episodes, and
//! 30 of its (s, a) pairs are drawn without replacement. Then DQN (on the
//! env's reward), GAIL (on the discriminator's) and BC (on the pairs) each
//! train for [`Fig4Config::epochs`] epochs, and after every epoch their
//! greedy policy flies the same [`Fig4Config::eval_episodes`] curve
//! episodes, which no learner trains on (seed blocks of
//! [`crate::learn::seeds`]). An epoch is [`EPOCH_STEPS`] env steps for
//! DQN and GAIL (and the expert), one pass over the 30 pairs for BC.
//!
//! The paper's claims and how each is tested (Welch's t over seeds,
//! two-sided, 5 %):
//!
//! * GAIL reaches the maximum return (500) in fewer epochs than DQN (80
//!   against 200): epochs to the first evaluation at 500 on every curve
//!   episode; a seed that never gets there counts as `epochs + 1`
//!   (censored, which can only shrink a difference).
//! * GAIL's training is more stable: among the evaluations after a seed's
//!   first 500, the fraction below 500.
//! * BC on the 30 pairs does worse than DQN: the mean evaluation return
//!   over the last [`LAST_EPOCHS`] epochs, and epochs to 500 as above (the
//!   paper says BC fails "to deduce the optimal strategy"; a learner can
//!   reach it and lose it again, so both are tested).
//!
//! A claim is *reproduced* when the test finds the paper's direction at
//! p < 0.05, *contradicted* when it finds the opposite one, and *not
//! detected* otherwise.

use std::path::Path;

use rand::seq::index::sample;
use rayon::prelude::*;
use sha2::{Digest, Sha256};

use super::csvio::{self, Fixed};
use super::figures::{ExperimentError, Options, Report};
use super::replot;
use super::stats::{mean_ci, welch, Welch};
use crate::cartpole::bc::{Bc, BcConfig};
use crate::cartpole::core::{
    argmax, evaluate, rng, train, CurvePoint, EpochLearner, EvalSpec, EPOCH_STEPS,
};
use crate::cartpole::dqn::{Dqn, DqnConfig};
use crate::cartpole::env::{CartPole, MAX_RETURN};
use crate::cartpole::gail::{Gail, GailConfig, Pairs};
use crate::cartpole::ppo::{Ppo, PpoConfig};
use crate::learn::seeds::{demo_base, training_stream_base, CURVE_EVAL_SEED, EVALUATION_SEED};

/// The learners of the figure, in legend order.
pub const LEARNERS: [&str; 3] = ["DQN", "GAIL", "BC"];

/// Epochs at the end of a run whose evaluations make its final return.
pub const LAST_EPOCHS: usize = 10;

/// The CSV of every evaluated point.
pub const CSV: &str = "fig4.csv";
/// The CSV of the per-learner figures.
pub const SUMMARY_CSV: &str = "fig4_summary.csv";
/// The CSV of the tests of the paper's claims.
pub const TESTS_CSV: &str = "fig4_tests.csv";

/// `fig4.csv`'s header.
pub const HEADER: [&str; 13] = [
    "learner",
    "seed",
    "epoch",
    "env_steps",
    "train_return",
    "eval_return",
    "eval_min",
    "eval_episodes",
    "expert_return",
    "demo_pairs",
    "epoch_steps",
    "config_hash",
    "code_revision",
];

/// What one Fig. 4 run does.
#[derive(Clone, Debug, PartialEq)]
pub struct Fig4Config {
    /// Training seeds (1..=n).
    pub seeds: usize,
    /// Epochs of every learner.
    pub epochs: usize,
    /// Epochs of the PPO expert.
    pub expert_epochs: usize,
    /// Demonstrated pairs drawn from the expert's episode.
    pub pairs: usize,
    /// Curve episodes per evaluation.
    pub eval_episodes: usize,
    /// DQN's settings.
    pub dqn: DqnConfig,
    /// The expert's and GAIL's generator's PPO.
    pub ppo: PpoConfig,
    /// GAIL's discriminator.
    pub gail: GailConfig,
    /// BC's settings.
    pub bc: BcConfig,
}

impl Fig4Config {
    /// The full run (10 seeds, 300 epochs) or the quick one (2 seeds, 60
    /// epochs); `seeds` overrides the seed count.
    pub fn new(quick: bool, seeds: Option<usize>) -> Fig4Config {
        Fig4Config {
            seeds: seeds.unwrap_or(if quick { 2 } else { 10 }),
            epochs: if quick { 60 } else { 300 },
            expert_epochs: if quick { 100 } else { 200 },
            pairs: 30,
            eval_episodes: 10,
            dqn: DqnConfig::default(),
            ppo: PpoConfig::default(),
            gail: GailConfig::default(),
            bc: BcConfig::default(),
        }
    }

    /// The first 12 hex digits of SHA-256 over the configuration's debug
    /// text (everything but the seed count): equal hashes, equal runs.
    pub fn hash(&self) -> String {
        let mut c = self.clone();
        c.seeds = 0;
        let d = Sha256::digest(format!("{c:?}").as_bytes());
        d.iter().take(6).map(|b| format!("{b:02x}")).collect()
    }
}

/// One learner's run on one seed.
#[derive(Clone, Debug, PartialEq)]
pub struct Run {
    /// The learner (one of [`LEARNERS`]).
    pub learner: &'static str,
    /// Training seed.
    pub seed: u64,
    /// Its curve.
    pub curve: Vec<CurvePoint>,
    /// The seed's expert: mean greedy return on the reporting episodes.
    pub expert_return: f64,
}

fn curve_spec(c: &Fig4Config) -> EvalSpec {
    EvalSpec {
        first_seed: CURVE_EVAL_SEED,
        episodes: c.eval_episodes,
    }
}

/// The expert of run `seed`, its mean greedy return over 10 reporting
/// episodes, and `pairs` pairs from its greedy demonstration episode.
fn expert(c: &Fig4Config, seed: u64) -> (f64, Pairs) {
    let mut ppo = Ppo::new(
        c.ppo.clone(),
        seed,
        training_stream_base(seed, 1),
        c.expert_epochs,
    );
    for e in 1..=c.expert_epochs {
        ppo.epoch(e);
    }
    let spec = EvalSpec {
        first_seed: EVALUATION_SEED,
        episodes: 10,
    };
    let r = evaluate(spec, &mut |o| ppo.scores(o));
    let ret = r.iter().sum::<f64>() / r.len() as f64;
    let mut env = CartPole::reset(demo_base(seed));
    let mut all = Pairs::default();
    loop {
        let o = env.obs();
        let a = argmax(&ppo.scores(&o));
        all.obs.push(o);
        all.actions.push(a);
        let s = env.step(a);
        if s.terminated || s.truncated {
            break;
        }
    }
    let mut pick = sample(&mut rng(seed, 9), all.len(), c.pairs.min(all.len())).into_vec();
    pick.sort_unstable();
    let pairs = Pairs {
        obs: pick.iter().map(|&i| all.obs[i]).collect(),
        actions: pick.iter().map(|&i| all.actions[i]).collect(),
    };
    (ret, pairs)
}

/// All of one seed's runs, in [`LEARNERS`] order.
fn seed_runs(c: &Fig4Config, seed: u64) -> Vec<Run> {
    let (expert_return, pairs) = expert(c, seed);
    let first = training_stream_base(seed, 0);
    let spec = curve_spec(c);
    let mut learners: Vec<(&'static str, Box<dyn EpochLearner>)> = vec![
        ("DQN", Box::new(Dqn::new(c.dqn.clone(), seed, first))),
        (
            "GAIL",
            Box::new(Gail::new(
                c.gail.clone(),
                c.ppo.clone(),
                &pairs,
                seed,
                first,
                c.epochs,
            )),
        ),
        ("BC", Box::new(Bc::new(c.bc.clone(), pairs.clone(), seed))),
    ];
    learners
        .iter_mut()
        .map(|(name, l)| Run {
            learner: name,
            seed,
            curve: train(l.as_mut(), c.epochs, spec, &mut |_| {}),
            expert_return,
        })
        .collect()
}

/// Epochs until the first evaluation at the maximum return, or `epochs + 1`.
pub fn epochs_to_max(curve: &[CurvePoint], epochs: usize) -> f64 {
    curve
        .iter()
        .find(|p| p.eval_return >= MAX_RETURN)
        .map_or((epochs + 1) as f64, |p| p.epoch as f64)
}

/// Among the evaluations after the first at the maximum, the fraction
/// below it (NaN if the maximum was never reached or reached last).
pub fn drop_fraction(curve: &[CurvePoint]) -> f64 {
    let Some(k) = curve.iter().position(|p| p.eval_return >= MAX_RETURN) else {
        return f64::NAN;
    };
    let after = &curve[k + 1..];
    if after.is_empty() {
        return f64::NAN;
    }
    after.iter().filter(|p| p.eval_return < MAX_RETURN).count() as f64 / after.len() as f64
}

/// The mean evaluation return over the last [`LAST_EPOCHS`] epochs.
pub fn final_return(curve: &[CurvePoint]) -> f64 {
    let n = curve.len().min(LAST_EPOCHS);
    curve[curve.len() - n..]
        .iter()
        .map(|p| p.eval_return)
        .sum::<f64>()
        / n as f64
}

/// The verdict of a test of "a is smaller than b" (`smaller`) or larger
/// (a reproduced claim is a difference in its direction at p < 0.05).
pub fn verdict(w: &Welch, smaller: bool) -> &'static str {
    // NaN p (no test possible) is no detection.
    if w.p.is_nan() || w.p >= 0.05 {
        "not detected"
    } else if (w.diff < 0.0) == smaller {
        "reproduced"
    } else {
        "contradicted"
    }
}

/// Runs Fig. 4 with `o` (`quick`, `seeds`, `out_dir`, `threads`).
pub fn run(o: &Options, log: &mut dyn FnMut(&str)) -> Result<Report, ExperimentError> {
    let c = Fig4Config::new(o.quick, o.seeds);
    if c.seeds == 0 {
        return Err(ExperimentError::Invalid(
            "fig4: --seeds must be at least 1".into(),
        ));
    }
    std::fs::create_dir_all(&o.out_dir).map_err(|e| ExperimentError::Io {
        path: o.out_dir.display().to_string(),
        source: e,
    })?;
    log(&format!(
        "fig4: {} seeds × (PPO expert {} epochs, DQN, GAIL, BC {} epochs) of {EPOCH_STEPS} env steps, on {} threads",
        c.seeds, c.expert_epochs, c.epochs, o.threads
    ));
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(o.threads.max(1))
        .build()
        .map_err(|e| ExperimentError::Invalid(format!("thread pool: {e}")))?;
    let done = std::sync::Mutex::new(0usize);
    let t0 = std::time::Instant::now();
    let logged = std::sync::Mutex::new(Vec::<String>::new());
    let per_seed: Vec<Vec<Run>> = pool.install(|| {
        (1..=c.seeds as u64)
            .into_par_iter()
            .map(|seed| {
                let runs = seed_runs(&c, seed);
                let mut n = done.lock().unwrap_or_else(|e| e.into_inner());
                *n += 1;
                let el = t0.elapsed().as_secs_f64();
                let eta = el / *n as f64 * (c.seeds - *n) as f64;
                let mut line = format!(
                    "seed {seed} done ({}/{}, ETA {eta:.0} s): expert {:.0}",
                    *n, c.seeds, runs[0].expert_return
                );
                for r in &runs {
                    line += &format!(
                        ", {} epochs to 500: {}, final {:.0}",
                        r.learner,
                        epochs_to_max(&r.curve, c.epochs),
                        final_return(&r.curve)
                    );
                }
                logged.lock().unwrap_or_else(|e| e.into_inner()).push(line);
                runs
            })
            .collect()
    });
    for l in logged.into_inner().unwrap_or_else(|e| e.into_inner()) {
        log(&l);
    }
    let runs: Vec<Run> = per_seed.into_iter().flatten().collect();
    let mut r = Report {
        name: "fig4".into(),
        ..Report::default()
    };
    write_csv(&o.out_dir, &c, &runs, &mut r)?;
    summarise(&o.out_dir, &c, &runs, &mut r)?;
    r.files.push(replot::fig4(&o.out_dir)?);
    Ok(r)
}

fn write_csv(
    dir: &Path,
    c: &Fig4Config,
    runs: &[Run],
    r: &mut Report,
) -> Result<(), ExperimentError> {
    let hash = c.hash();
    let rev = env!("METAFLY_GIT_REV");
    let rows = runs.iter().flat_map(|run| {
        let hash = hash.clone();
        run.curve.iter().map(move |p| {
            (
                run.learner,
                run.seed,
                p.epoch,
                p.env_steps,
                Fixed::<2>(p.train_return),
                Fixed::<1>(p.eval_return),
                Fixed::<0>(p.eval_min),
                c.eval_episodes,
                Fixed::<1>(run.expert_return),
                c.pairs,
                EPOCH_STEPS,
                hash.clone(),
                rev,
            )
        })
    });
    r.files.push(csvio::write(&dir.join(CSV), &HEADER, rows)?);
    Ok(())
}

/// Per-learner figures over seeds: `(mean, lo, hi)` of a per-seed measure.
fn per_learner(runs: &[Run], learner: &str, f: impl Fn(&Run) -> f64) -> Vec<f64> {
    runs.iter()
        .filter(|x| x.learner == learner)
        .map(f)
        .collect()
}

fn summarise(
    dir: &Path,
    c: &Fig4Config,
    runs: &[Run],
    r: &mut Report,
) -> Result<(), ExperimentError> {
    let n = c.epochs;
    let to_max = |l: &str| per_learner(runs, l, |x| epochs_to_max(&x.curve, n));
    let fin = |l: &str| per_learner(runs, l, |x| final_return(&x.curve));
    let drops = |l: &str| per_learner(runs, l, |x| drop_fraction(&x.curve));
    let experts = per_learner(runs, "DQN", |x| x.expert_return);
    let (em, elo, ehi) = mean_ci(&experts);
    r.lines.push(format!(
        "PPO experts ({} epochs): greedy return {em:.1} [{elo:.1}, {ehi:.1}] on 10 reporting episodes; {} pairs each; an epoch is {EPOCH_STEPS} env steps (BC: one pass over the pairs); curves on {} episodes from seed {CURVE_EVAL_SEED}",
        c.expert_epochs, c.pairs, c.eval_episodes
    ));
    r.lines.push("| learner | seeds | reached 500 | epochs to 500, mean [95% CI] (unreached = epochs + 1) | evaluations below 500 after the first 500, mean [95% CI] | final return (last 10 epochs), mean [95% CI] |".into());
    r.lines.push("| --- | --- | --- | --- | --- | --- |".into());
    let mut rows = Vec::new();
    for l in LEARNERS {
        let t = to_max(l);
        let reached = t.iter().filter(|&&v| v <= n as f64).count();
        let (tm, tlo, thi) = mean_ci(&t);
        let (dm, dlo, dhi) = mean_ci(&drops(l));
        let (fm, flo, fhi) = mean_ci(&fin(l));
        r.lines.push(format!(
            "| {l} | {} | {reached} | {tm:.1} [{tlo:.1}, {thi:.1}] | {dm:.2} [{dlo:.2}, {dhi:.2}] | {fm:.1} [{flo:.1}, {fhi:.1}] |",
            t.len()
        ));
        rows.push((
            l,
            t.len(),
            reached,
            Fixed::<1>(tm),
            Fixed::<1>(tlo),
            Fixed::<1>(thi),
            Fixed::<3>(dm),
            Fixed::<3>(dlo),
            Fixed::<3>(dhi),
            Fixed::<1>(fm),
            Fixed::<1>(flo),
            Fixed::<1>(fhi),
        ));
    }
    r.files.push(csvio::write(
        &dir.join(SUMMARY_CSV),
        &[
            "learner",
            "seeds",
            "reached_500",
            "epochs_to_500_mean",
            "epochs_to_500_ci95_lo",
            "epochs_to_500_ci95_hi",
            "drop_fraction_mean",
            "drop_fraction_ci95_lo",
            "drop_fraction_ci95_hi",
            "final_return_mean",
            "final_return_ci95_lo",
            "final_return_ci95_hi",
        ],
        rows,
    )?);
    let tests = [
        (
            "GAIL reaches 500 in fewer epochs than DQN",
            welch(&to_max("GAIL"), &to_max("DQN")),
            true,
        ),
        (
            "GAIL drops below 500 less often than DQN after first reaching it",
            welch(&drops("GAIL"), &drops("DQN")),
            true,
        ),
        (
            "BC's final return is below DQN's",
            welch(&fin("BC"), &fin("DQN")),
            true,
        ),
        (
            "BC reaches 500 later than DQN (or never)",
            welch(&to_max("BC"), &to_max("DQN")),
            false,
        ),
    ];
    r.files.push(csvio::write(
        &dir.join(TESTS_CSV),
        &["claim", "difference", "welch_t", "df", "p", "verdict"],
        tests.iter().map(|(what, w, smaller)| {
            (
                what,
                Fixed::<2>(w.diff),
                Fixed::<3>(w.t),
                Fixed::<1>(w.df),
                Fixed::<4>(w.p),
                verdict(w, *smaller),
            )
        }),
    )?);
    r.lines.push(
        "| paper's claim | difference (first − second) | Welch t | df | p | verdict |".into(),
    );
    r.lines.push("| --- | --- | --- | --- | --- | --- |".into());
    for (what, w, smaller) in &tests {
        r.lines.push(format!(
            "| {what} | {:.2} | {:.2} | {:.1} | {:.4} | {} |",
            w.diff,
            w.t,
            w.df,
            w.p,
            verdict(w, *smaller)
        ));
    }
    // That learning happened, which the quick run asserts: DQN and GAIL
    // end above where they started, the experts above a random policy.
    let start = |l: &str| {
        per_learner(runs, l, |x| x.curve[0].eval_return)
            .iter()
            .sum::<f64>()
            / c.seeds as f64
    };
    let mean = |v: Vec<f64>| v.iter().sum::<f64>() / v.len() as f64;
    r.check(
        format!("the PPO experts return more than 100 (mean {em:.0})"),
        em > 100.0,
    );
    for l in ["DQN", "GAIL"] {
        let (s, f) = (start(l), mean(fin(l)));
        r.check(
            format!("{l} learns: final return {f:.0} above its start {s:.0}"),
            f > s + 20.0,
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn point(epoch: usize, r: f64) -> CurvePoint {
        CurvePoint {
            epoch,
            env_steps: 0,
            train_return: f64::NAN,
            eval_return: r,
            eval_min: r,
        }
    }

    #[test]
    fn epochs_to_max_drops_and_final_return() {
        let c: Vec<CurvePoint> = [10.0, 200.0, 500.0, 480.0, 500.0]
            .iter()
            .enumerate()
            .map(|(i, &r)| point(i, r))
            .collect();
        assert_eq!(epochs_to_max(&c, 4), 2.0);
        assert_eq!(drop_fraction(&c), 0.5);
        assert_eq!(epochs_to_max(&c[..2], 1), 2.0);
        assert!(drop_fraction(&c[..2]).is_nan());
        assert!(drop_fraction(&c[..3]).is_nan());
        assert_eq!(
            final_return(&c),
            (10.0 + 200.0 + 500.0 + 480.0 + 500.0) / 5.0
        );
    }

    #[test]
    fn verdicts_follow_the_test() {
        let w = |diff, p| Welch {
            diff,
            t: 0.0,
            df: 1.0,
            p,
        };
        assert_eq!(verdict(&w(-3.0, 0.01), true), "reproduced");
        assert_eq!(verdict(&w(3.0, 0.01), true), "contradicted");
        assert_eq!(verdict(&w(-3.0, 0.2), true), "not detected");
        assert_eq!(verdict(&w(-3.0, f64::NAN), true), "not detected");
    }

    #[test]
    fn the_config_hash_ignores_the_seed_count_only() {
        let a = Fig4Config::new(false, Some(3));
        assert_eq!(a.hash(), Fig4Config::new(false, None).hash());
        assert_ne!(a.hash(), Fig4Config::new(true, Some(3)).hash());
        assert_eq!(a.hash().len(), 12);
    }

    #[test]
    fn zero_seeds_are_refused_with_the_option_named() {
        let o = Options {
            quick: true,
            seeds: Some(0),
            out_dir: std::env::temp_dir().join("metafly-fig4-never-written"),
            expert: "unused".into(),
            policy: None,
            threads: 1,
        };
        let e = run(&o, &mut |_| {}).unwrap_err();
        assert!(e.to_string().contains("--seeds"), "{e}");
        assert!(!o.out_dir.exists());
    }
}
