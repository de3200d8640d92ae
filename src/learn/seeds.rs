//! Every block of episode seeds the learners, the trainers and the
//! experiments fly, in one place, so that no figure is ever measured on
//! episodes that trained, selected or demonstrated it.
//!
//! Episode seed `k` fixes an episode's draws (and, on the default task,
//! reproduces Python's `random.seed(k)` of the reference env), so a block
//! of seeds is a set of episodes. The rule: **blocks never overlap**, which
//! [`BLOCKS`] lists and a unit test checks; user-given ranges are checked
//! with [`check_apart_from_evaluation`].
//!
//! | block | seeds | flown by |
//! |---|---|---|
//! | [`EVALUATION`] | 1000–1199 | reporting: final evaluations in provenance, experiments' tables |
//! | [`VALIDATION`] | 5000–6999 | checkpoint selection, curve evaluations, the adaptation defaults' choice |
//! | [`CHOOSE`] | 7000–7999 | on-site adaptation's keep-the-better flights |
//! | [`TRAINING`] | 2⁴⁰ + … | PPO/GAIL/distillation training episodes ([`training_base`]) |
//! | [`META_TASKS`] | 2⁴¹ + … | Reptile's per-task inner loops ([`task_episode_base`]) |
//! | [`DEMOS`] | 2⁴² + … | flown demonstrations ([`demo_base`]) |
//! | [`ADAPT`] | 2⁴³ + … | offline adaptation's inner steps |
//!
//! Validation is one block on purpose: checkpoint selection and the
//! learning curves' periodic evaluations both only steer or monitor
//! training, and their defaults have always been the same first seed.

use std::ops::Range;

/// The reporting set: the reference evaluation episodes 1000–1199.
pub const EVALUATION: Range<u64> = 1000..1200;
/// First seed of the reporting set (the final deterministic evaluations).
pub const EVALUATION_SEED: u64 = EVALUATION.start;

/// Validation episodes: checkpoint selection and curve evaluations.
pub const VALIDATION: Range<u64> = 5000..7000;
/// First validation seed (`--select-seed`'s default, curve evaluations).
pub const VALIDATION_SEED: u64 = VALIDATION.start;
/// First seed of the learning curves' periodic evaluations.
pub const CURVE_EVAL_SEED: u64 = VALIDATION_SEED;

/// The keep-the-better flights of on-site adaptation.
pub const CHOOSE: Range<u64> = 7000..8000;
/// First seed of the keep-the-better flights.
pub const CHOOSE_SEED: u64 = CHOOSE.start;

/// Training episodes of PPO, GAIL and distillation (2²⁴ seeds per
/// training seed below 2¹⁶).
pub const TRAINING: Range<u64> = (1 << 40)..(1 << 41);
/// Reptile's inner-loop episodes.
pub const META_TASKS: Range<u64> = (1 << 41)..(1 << 42);
/// Flown demonstrations.
pub const DEMOS: Range<u64> = (1 << 42)..(1 << 43);
/// Offline adaptation's inner steps.
pub const ADAPT: Range<u64> = (1 << 43)..(1 << 44);

/// Every built-in block with its name, for the disjointness check.
pub const BLOCKS: [(&str, Range<u64>); 7] = [
    ("evaluation", EVALUATION),
    ("validation", VALIDATION),
    ("choose", CHOOSE),
    ("training", TRAINING),
    ("meta-tasks", META_TASKS),
    ("demonstrations", DEMOS),
    ("adaptation", ADAPT),
];

/// Episode seeds per training stream (a scenario of a curriculum).
pub const STREAM_SEEDS: u64 = 1 << 20;
/// Streams one training seed may run (its 2²⁴ block over [`STREAM_SEEDS`]).
pub const MAX_STREAMS: usize = 16;

/// First episode seed of a training run with `seed`: far above any
/// evaluation seed, so training never sees the episodes it is judged on.
pub fn training_base(seed: u64) -> u64 {
    TRAINING.start + (seed << 24)
}

/// First episode seed of stream `k` of a training run (0 is the main
/// scenario, 1.. the curriculum's others), [`STREAM_SEEDS`] each inside the
/// run's 2²⁴ block.
pub fn training_stream_base(seed: u64, k: usize) -> u64 {
    training_base(seed) + ((k as u64) << 20)
}

/// First episode seed of the `m`-th task of a Reptile run: 2¹⁶ episodes
/// per task before two tasks' seeds could meet (wrapping).
pub fn task_episode_base(seed: u64, m: u64) -> u64 {
    META_TASKS
        .start
        .wrapping_add(seed << 36)
        .wrapping_add(m << 16)
}

/// First seed of the demonstrations flown for a run with `seed`.
pub fn demo_base(seed: u64) -> u64 {
    DEMOS.start.wrapping_add(seed << 24)
}

/// A user-given block of seeds that would fly reporting episodes.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{what}: episodes {first}..{} overlap the evaluation seeds {}..{}", first + *episodes as u64, EVALUATION.start, EVALUATION.end - 1)]
pub struct OverlapError {
    /// What the seeds are for (e.g. the option's name).
    pub what: String,
    /// First seed.
    pub first: u64,
    /// Episodes.
    pub episodes: usize,
}

/// Checks that `episodes` episodes from seed `first` stay apart from the
/// reporting set [`EVALUATION`], so a choice made on them is not a
/// selection on the reported figures.
pub fn check_apart_from_evaluation(
    what: &str,
    first: u64,
    episodes: usize,
) -> Result<(), OverlapError> {
    let end = first.saturating_add(episodes as u64);
    if first >= EVALUATION.end || end <= EVALUATION.start {
        Ok(())
    } else {
        Err(OverlapError {
            what: what.to_string(),
            first,
            episodes,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_built_in_blocks_are_disjoint() {
        for (i, (a, ra)) in BLOCKS.iter().enumerate() {
            assert!(ra.start < ra.end, "{a} is empty");
            for (b, rb) in &BLOCKS[i + 1..] {
                assert!(
                    ra.end <= rb.start || rb.end <= ra.start,
                    "{a} {ra:?} overlaps {b} {rb:?}"
                );
            }
        }
    }

    #[test]
    fn the_seed_functions_stay_in_their_blocks() {
        for seed in [0, 1, 7, 0xffff] {
            for k in 0..MAX_STREAMS {
                let b = training_stream_base(seed, k);
                assert!(TRAINING.contains(&b) && TRAINING.contains(&(b + STREAM_SEEDS - 1)));
            }
        }
        for seed in [0, 1, 31] {
            assert!(META_TASKS.contains(&task_episode_base(seed, 1000)));
        }
        for seed in [0, 1, 0xffff] {
            assert!(DEMOS.contains(&demo_base(seed)));
        }
        assert_eq!(demo_base(3), crate::learn::meta::demo_seed_base(3));
        assert_eq!(
            ADAPT.start + (5 << 24) + (2 << 16),
            crate::learn::adapt::adapt_episode_base(5, 2)
        );
        // The adaptation experiment's keep-the-better flights (10 from
        // 7000 + 100·seed) stay in their block for its seeds.
        assert!(CHOOSE.contains(&(CHOOSE_SEED + 100 * 9 + 9)));
    }

    #[test]
    fn user_ranges_must_keep_off_the_evaluation_seeds() {
        assert!(check_apart_from_evaluation("v", 5000, 400).is_ok());
        assert!(check_apart_from_evaluation("v", 1200, 1).is_ok());
        assert!(check_apart_from_evaluation("v", 600, 400).is_ok());
        assert!(check_apart_from_evaluation("v", 600, 401).is_err());
        assert!(check_apart_from_evaluation("v", 1199, 1).is_err());
        let e = check_apart_from_evaluation("--select-seed", 900, 200).unwrap_err();
        assert_eq!(
            e.to_string(),
            "--select-seed: episodes 900..1100 overlap the evaluation seeds 1000..1199"
        );
    }
}
