//! `metafly bench`: throughput and latency measurements that print their
//! figures. Timings live here and in criterion benches, never in tests.

pub mod adapt;
pub mod link;
pub mod nn;
pub mod ppo;
pub mod sim;
pub mod soak;
