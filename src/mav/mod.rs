//! MAVLink at the protocol level, without I/O.
//!
//! * [`proto`]: the planar protocol of contract version 1 as plain Rust
//!   types (what the companion and the vehicle state machines speak).
//! * the mapping between those and generated MAVLink messages is the only
//!   code that names `mavlink` types.

pub mod proto;
