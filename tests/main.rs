//! The integration tests, built as one test binary (`autotests = false`
//! and one `[[test]]` in Cargo.toml): one link of the library and its
//! dependencies instead of one per file. Each file of `tests/` is a module
//! of it, run alone with `cargo test --release --test main MODULE::`; the
//! shared helpers, and the lock that keeps timing-sensitive and heavy
//! tests apart now that they share a process, are in [`helpers`].

mod helpers;

mod adapt_offline;
mod cartpole;
mod demo;
mod eval_cli;
mod experiment_quick;
mod flood;
mod fly_faults;
mod fly_pymavlink;
mod fly_stream;
mod fuzz;
mod pymavlink_selftest;
mod python_pkg;
mod record_adapt;
mod recoverable_cli;
mod scenarios;
mod signing;
mod sim_verify;
mod sitl_fly;
mod soak;
