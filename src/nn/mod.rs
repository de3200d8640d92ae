//! Small dense neural networks with hand-written, finite-difference-checked
//! gradients: the building blocks of PPO, GAIL, Reptile and on-site
//! adaptation.
//!
//! * [`Mlp`]: architecture and flat parameter layout, batched
//!   [`Mlp::forward_batch`] / [`Mlp::backward_batch`] in a reusable
//!   [`MlpWorkspace`] (feature-major, SIMD kernels chosen at run time).
//! * [`InferenceMlp`]: allocation-free single-sample evaluation for flight.
//! * [`DiagGaussian`]: the Gaussian policy head with state-independent log-std.
//! * [`ActorCritic`]: the `[actor | log_std | critic]` flat-vector layout.
//! * [`Adam`], [`clip_grad_norm`]: PyTorch-semantics optimiser and clipping.
//! * [`value_loss`], [`clipped_value_loss`]: the critic's losses.
//! * [`InitGains`], [`Mlp::init_orthogonal`]: orthogonal initialisation.
//!
//! Everything is generic over [`Real`] (`f32` for work, `f64` for the
//! gradient checks in the tests); hidden tanh in `f32` is the fast
//! approximation of [`tanh`] (max abs error 3.3·10⁻⁷), in training and in
//! flight alike.
//!
//! # Why hand-written kernels
//!
//! Decided by measurement (`metafly bench nn`, Xeon with AVX-512, one core):
//! forward + backward of the 8-64-64-2 actor at batch 64 runs at ≈ 100
//! GFLOP/s with the AVX-512 kernels and ≈ 70 GFLOP/s with AVX2 + FMA; the
//! same matrix products through `matrixmultiply` 0.3 (`sgemm` with strides,
//! so no transposes) took 77 GFLOP/s at batch 64 and 72 at 2048 *before*
//! the bias, activation and derivative passes it would still need. At these
//! sizes packing and separate passes dominate, while the fused epilogues and
//! the feature-major layout (every product vectorises over samples, even
//! the 1- and 2-wide output layers) keep everything in registers and L1.
//! A full PPO minibatch (actor and critic forward + backward at 64, Adam over
//! all 9669 parameters) takes ≈ 41 µs of CPU time.

mod actor_critic;
mod adam;
mod buf;
mod gaussian;
mod infer;
mod init;
pub mod kernels;
mod loss;
mod mlp;
mod real;
pub mod tanh;

pub use actor_critic::{ActorCritic, ActorCriticParams, ActorCriticParamsMut};
pub use adam::{clip_grad_norm, l2_norm, Adam, AdamConfig};
pub use gaussian::{censored_log_prob, clip_unit, DiagGaussian};
pub use infer::InferenceMlp;
pub use init::{orthogonal, InitGains};
pub use kernels::Backend;
pub use loss::{clipped_value_loss, value_loss};
pub use mlp::{Activation, LayerShape, LayerView, LayerViewMut, Mlp, MlpError, MlpWorkspace};
pub use real::Real;
