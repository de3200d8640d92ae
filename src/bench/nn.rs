//! `metafly bench nn`: latency of single-observation inference and
//! throughput of batched forward/backward passes, per kernel backend, with
//! a plain nalgebra forward pass as the side-by-side reference.
//!
//! FLOP counts follow the GEMM convention (2 per multiply-add) over the
//! useful work only: forward `2·B·Σ in·out`; backward the weight gradients
//! of every layer plus the input gradients of every layer but the first.
//! Each figure is the best of several timed repetitions, timed with the
//! thread's CPU-time clock where there is one (64-bit Linux), so that other
//! processes on a shared machine do not inflate the figures (on an idle
//! machine it equals wall-clock time for these single-threaded loops), and
//! with the wall clock elsewhere; the report names the clock.
//!
//! Use: `println!("{}", metafly::bench::nn::run())`.

use std::fmt;
use std::hint::black_box;
use std::time::Duration;

use nalgebra::{SMatrix, SVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::nn::{
    Activation, ActorCritic, Adam, AdamConfig, Backend, InferenceMlp, Mlp, MlpWorkspace,
};
use crate::policy::{HistorySpec, MlpPolicy, Normaliser, Policy};
use crate::sim::{Obs, OBS_DIM};

use super::{clock, clock_name};

/// One backend's batched figures.
#[derive(Clone, Debug)]
pub struct BatchFigures {
    /// Kernel family.
    pub backend: Backend,
    /// Batch size.
    pub batch: usize,
    /// Forward pass alone [GFLOP/s].
    pub forward_gflops: f64,
    /// Forward + backward [GFLOP/s].
    pub train_gflops: f64,
    /// Time of one forward + backward of the actor \[µs\].
    pub train_us: f64,
}

/// Everything `metafly bench nn` measures.
#[derive(Clone, Debug)]
pub struct NnReport {
    /// Backend the library picks on this CPU.
    pub best: Backend,
    /// The clock the figures were timed with.
    pub clock: &'static str,
    /// `(activation, backend, ns per InferenceMlp::forward)` for 8-64-64-2.
    pub inference_ns: Vec<(Activation, Backend, f64)>,
    /// `(activation, ns per MlpPolicy::act)`: normalise + forward + clip.
    pub policy_act_ns: Vec<(Activation, f64)>,
    /// `(history layout, hidden widths, activation, ns per MlpPolicy::act)`
    /// of history policies: features + normalise + forward + clip + record.
    pub history_act_ns: Vec<(HistorySpec, Vec<usize>, Activation, f64)>,
    /// nalgebra static-matrix forward with `f32::tanh` \[ns\].
    pub nalgebra_tanh_ns: f64,
    /// nalgebra static-matrix forward with relu \[ns\].
    pub nalgebra_relu_ns: f64,
    /// 8-64-64-2 tanh actor, batched.
    pub batched: Vec<BatchFigures>,
    /// Parameters of the PPO model (actor, log-std, critic).
    pub ppo_params: usize,
    /// One Adam step over all of them \[µs\].
    pub adam_step_us: f64,
    /// One PPO minibatch of 64 (actor and critic forward + backward, Adam
    /// step over all parameters) with the best backend \[µs\].
    pub ppo_minibatch_us: f64,
}

/// Calls `f` in growing batches until one batch takes `min`, repeats that
/// `reps` times and returns the best time per call \[ns\] (the best, because
/// interference only ever adds time).
fn time_ns(min: Duration, reps: usize, mut f: impl FnMut()) -> f64 {
    let mut n = 1u64;
    loop {
        let t = clock();
        for _ in 0..n {
            f();
        }
        if clock() - t >= min {
            break;
        }
        n *= 2;
    }
    (0..reps)
        .map(|_| {
            let t = clock();
            for _ in 0..n {
                f();
            }
            (clock() - t).as_nanos() as f64 / n as f64
        })
        .fold(f64::INFINITY, f64::min)
}

/// The 8-64-64-2 actor as nalgebra static matrices (row-major source).
struct NalgebraActor {
    w1: SMatrix<f32, 64, 8>,
    b1: SVector<f32, 64>,
    w2: SMatrix<f32, 64, 64>,
    b2: SVector<f32, 64>,
    w3: SMatrix<f32, 2, 64>,
    b3: SVector<f32, 2>,
}

impl NalgebraActor {
    fn new(mlp: &Mlp, p: &[f32]) -> Self {
        let l = |i| mlp.layer(p, i);
        NalgebraActor {
            w1: SMatrix::from_row_slice(l(0).w),
            b1: SVector::from_column_slice(l(0).b),
            w2: SMatrix::from_row_slice(l(1).w),
            b2: SVector::from_column_slice(l(1).b),
            w3: SMatrix::from_row_slice(l(2).w),
            b3: SVector::from_column_slice(l(2).b),
        }
    }

    fn forward(&self, x: &SVector<f32, 8>, act: Activation) -> SVector<f32, 2> {
        let f = |v: f32| match act {
            Activation::Tanh => v.tanh(),
            Activation::Relu => v.max(0.0),
        };
        let h1 = (self.w1 * x + self.b1).map(f);
        let h2 = (self.w2 * h1 + self.b2).map(f);
        self.w3 * h2 + self.b3
    }
}

fn random_obs(rng: &mut ChaCha8Rng, n: usize) -> Vec<Obs> {
    (0..n)
        .map(|_| std::array::from_fn(|_| rng.random_range(-1.0..1.0)))
        .collect()
}

/// Runs every measurement (a few seconds) and returns the figures.
pub fn run() -> NnReport {
    let min = Duration::from_millis(25);
    let reps = 9;
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let obs = random_obs(&mut rng, 256);
    let mut report = NnReport {
        best: Backend::best(),
        clock: clock_name(),
        inference_ns: Vec::new(),
        policy_act_ns: Vec::new(),
        history_act_ns: Vec::new(),
        nalgebra_tanh_ns: 0.0,
        nalgebra_relu_ns: 0.0,
        batched: Vec::new(),
        ppo_params: 0,
        adam_step_us: 0.0,
        ppo_minibatch_us: 0.0,
    };

    for act in [Activation::Tanh, Activation::Relu] {
        let ac = ActorCritic::mlp_64x64(OBS_DIM, 2, act);
        let p: Vec<f32> = ac.init(0.0, &mut rng);
        let actor_p = ac.split(&p).actor.to_vec();
        let xs: Vec<[f32; 8]> = obs.iter().map(|o| o.map(|v| v as f32)).collect();
        for be in Backend::all_available() {
            let mut inf = InferenceMlp::with_backend(&ac.actor, &actor_p, be);
            let mut y = [0.0f32; 2];
            let mut i = 0;
            let ns = time_ns(min, reps, || {
                inf.forward(black_box(&xs[i & 255]), &mut y);
                black_box(&y);
                i += 1;
            });
            report.inference_ns.push((act, be, ns));
        }
        let mut policy = MlpPolicy::new(&ac.actor, &actor_p, Normaliser::identity());
        let mut i = 0;
        let ns = time_ns(min, reps, || {
            black_box(policy.act(black_box(&obs[i & 255])));
            i += 1;
        });
        report.policy_act_ns.push((act, ns));

        let nal = NalgebraActor::new(&ac.actor, &actor_p);
        let nx: Vec<SVector<f32, 8>> = xs.iter().map(|x| SVector::from_column_slice(x)).collect();
        let mut i = 0;
        let ns = time_ns(min, reps, || {
            black_box(nal.forward(black_box(&nx[i & 255]), act));
            i += 1;
        });
        match act {
            Activation::Tanh => report.nalgebra_tanh_ns = ns,
            Activation::Relu => report.nalgebra_relu_ns = ns,
        }
    }

    for (spec, hidden, act) in [
        (HistorySpec::new(8), vec![64, 64], Activation::Tanh),
        (HistorySpec::new(8), vec![128, 128], Activation::Relu),
        (HistorySpec::with_mean(8), vec![128, 128], Activation::Relu),
        (HistorySpec::with_zoom(8), vec![128, 128], Activation::Relu),
        (HistorySpec::new(16), vec![128, 128], Activation::Relu),
    ] {
        let ac = ActorCritic::mlp(spec.input_dim(), &hidden, 2, act).expect("sizes");
        let p: Vec<f32> = ac.init(0.0, &mut rng);
        let norm = Normaliser::identity_dim(spec.input_dim());
        let mut policy = MlpPolicy::with_history(&ac.actor, ac.split(&p).actor, norm, spec);
        let mut i = 0;
        let ns = time_ns(min, reps, || {
            black_box(policy.act(black_box(&obs[i & 255])));
            i += 1;
        });
        report.history_act_ns.push((spec, hidden, act, ns));
    }

    let mlp = Mlp::new(&[8, 64, 64, 2], Activation::Tanh).expect("sizes");
    let mut p = vec![0.0f32; mlp.n_params()];
    mlp.init_orthogonal(&mut p, crate::nn::InitGains::POLICY, &mut rng);
    for batch in [64, 2048] {
        let x: Vec<f32> = (0..batch * 8)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let d: Vec<f32> = (0..batch * 2)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let mut g = vec![0.0f32; mlp.n_params()];
        let fwd_flops = mlp.forward_flops(batch);
        let train_flops = fwd_flops + mlp.backward_flops(batch, false);
        for be in Backend::all_available() {
            let mut ws = MlpWorkspace::<f32>::with_backend(be);
            let f_ns = time_ns(min, reps, || {
                black_box(mlp.forward_batch(&p, black_box(&x), &mut ws));
            });
            let t_ns = time_ns(min, reps, || {
                mlp.forward_batch(&p, black_box(&x), &mut ws);
                mlp.backward_batch(&p, &mut ws, &d, &mut g, None);
            });
            report.batched.push(BatchFigures {
                backend: be,
                batch,
                forward_gflops: fwd_flops / f_ns,
                train_gflops: train_flops / t_ns,
                train_us: t_ns / 1e3,
            });
        }
    }

    // One PPO minibatch: both networks forward + backward, one Adam step.
    let ac = ActorCritic::mlp_64x64(OBS_DIM, 2, Activation::Tanh);
    let params: Vec<f32> = ac.init(0.0, &mut rng);
    let mut params = params;
    let critic = ac.critic.clone().expect("critic");
    let mut grads = vec![0.0f32; ac.n_params()];
    let mut adam = Adam::<f32>::new(ac.n_params(), AdamConfig::default());
    let x: Vec<f32> = (0..64 * 8).map(|_| rng.random_range(-1.0..1.0)).collect();
    let dm: Vec<f32> = (0..64 * 2).map(|_| rng.random_range(-1e-3..1e-3)).collect();
    let dv: Vec<f32> = (0..64).map(|_| rng.random_range(-1e-3..1e-3)).collect();
    let (mut wa, mut wc) = (MlpWorkspace::<f32>::new(), MlpWorkspace::<f32>::new());
    let (ra, rc) = (ac.actor_range(), ac.critic_range().expect("critic"));
    report.ppo_params = ac.n_params();
    report.adam_step_us = time_ns(min, reps, || adam.step(&mut params, black_box(&grads))) / 1e3;
    let ns = time_ns(min, reps, || {
        grads.fill(0.0);
        ac.actor.forward_batch(&params[ra.clone()], &x, &mut wa);
        critic.forward_batch(&params[rc.clone()], &x, &mut wc);
        ac.actor.backward_batch(
            &params[ra.clone()],
            &mut wa,
            &dm,
            &mut grads[ra.clone()],
            None,
        );
        critic.backward_batch(
            &params[rc.clone()],
            &mut wc,
            &dv,
            &mut grads[rc.clone()],
            None,
        );
        adam.step(&mut params, &grads);
    });
    report.ppo_minibatch_us = ns / 1e3;
    report
}

impl fmt::Display for NnReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "metafly bench nn (best backend on this CPU: {:?}; timed with the {}, best of 9)",
            self.best, self.clock
        )?;
        writeln!(f, "single-observation inference, 8-64-64-2 actor:")?;
        for (act, be, ns) in &self.inference_ns {
            writeln!(
                f,
                "  {:<5} {:<9} InferenceMlp::forward  {:>8.1} ns",
                format!("{act:?}"),
                format!("{be:?}"),
                ns
            )?;
        }
        for (act, ns) in &self.policy_act_ns {
            writeln!(
                f,
                "  {:<5} best      MlpPolicy::act         {:>8.1} ns  (normalise + forward + clip)",
                format!("{act:?}"),
                ns
            )?;
        }
        for (spec, hidden, act, ns) in &self.history_act_ns {
            let sizes: Vec<String> = hidden.iter().map(|h| h.to_string()).collect();
            writeln!(
                f,
                "  {:<5} best      MlpPolicy::act         {:>8.1} ns  (history {} {}: {}-{}-2 actor, features + normalise + forward + clip + record)",
                format!("{act:?}"),
                ns,
                spec.layout(),
                spec.len,
                spec.input_dim(),
                sizes.join("-")
            )?;
        }
        let best_inf = |a: Activation| {
            self.inference_ns
                .iter()
                .filter(|(x, _, _)| *x == a)
                .map(|(_, _, n)| *n)
                .fold(f64::INFINITY, f64::min)
        };
        writeln!(
            f,
            "  nalgebra reference: tanh {:.1} ns ({:.1}x slower), relu {:.1} ns ({:.1}x slower)",
            self.nalgebra_tanh_ns,
            self.nalgebra_tanh_ns / best_inf(Activation::Tanh),
            self.nalgebra_relu_ns,
            self.nalgebra_relu_ns / best_inf(Activation::Relu)
        )?;
        writeln!(
            f,
            "batched 8-64-64-2 tanh actor (forward; forward + backward):"
        )?;
        for b in &self.batched {
            writeln!(
                f,
                "  batch {:>4} {:<9} fwd {:>6.1} GFLOP/s   fwd+bwd {:>6.1} GFLOP/s  ({:.1} µs)",
                b.batch,
                format!("{:?}", b.backend),
                b.forward_gflops,
                b.train_gflops,
                b.train_us
            )?;
        }
        writeln!(
            f,
            "Adam step over {} parameters: {:.2} µs",
            self.ppo_params, self.adam_step_us
        )?;
        let per_update = 320.0 * self.ppo_minibatch_us * 1e-6;
        writeln!(
            f,
            "PPO minibatch of 64 (actor + critic fwd+bwd, Adam over both): {:.1} µs \
             -> SB3 schedule (2048 steps, 10 epochs x 32 minibatches) update phase {:.1} ms = {:.0} env steps/s per core",
            self.ppo_minibatch_us,
            per_update * 1e3,
            2048.0 / per_update
        )
    }
}
