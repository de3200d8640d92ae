//! MAVLink at the protocol level, without I/O.
//!
//! * [`proto`]: the planar protocol of contract version 1 as plain Rust
//!   types (what the companion and the vehicle state machines speak).
//! * [`map`]: those types ↔ generated `mavlink::dialects::common` messages —
//!   the only code naming generated MAVLink types — with the refusal of
//!   non-finite and out-of-range fields.
//! * [`codec`]: MAVLink 1/2 framing: the [`codec::Encoder`] (our ids, sequence
//!   counter) and the incremental, sans-IO [`codec::Decoder`] with its
//!   [`codec::LinkStats`].
//! * [`tlog`]: `.tlog` files (8-byte big-endian µs UNIX time + raw frame).
//! * [`signing`]: MAVLink 2 signing — keys, the [`signing::Signer`] and its
//!   timestamp policy, the [`signing::Verifier`] and its acceptance rule.

pub mod codec;
pub mod map;
pub mod proto;
pub mod signing;
pub mod tlog;

pub use codec::{DecodeError, Decoder, Encoder, FrameHeader, LinkStats, Version};
pub use map::{EncodeError, Refusal};
