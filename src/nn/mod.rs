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
//! approximation of [`tanh`].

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
pub use gaussian::{clip_unit, DiagGaussian};
pub use infer::InferenceMlp;
pub use init::{orthogonal, InitGains};
pub use kernels::Backend;
pub use loss::{clipped_value_loss, value_loss};
pub use mlp::{Activation, LayerShape, LayerView, LayerViewMut, Mlp, MlpError, MlpWorkspace};
pub use real::Real;
