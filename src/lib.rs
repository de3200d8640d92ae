//! metafly: fly and adapt a Reptile+GAIL meta-policy for a planar drone over MAVLink.
//!
//! # Layout
//!
//! Everything is pure, deterministic code that takes time as an argument,
//! except two thin edges: the tokio/MAVLink I/O loop and the sessions run
//! on it ([`io`]), and the CLI (`src/cli`, binary only; `anyhow` lives
//! there), which parses flags into configuration, calls the library and
//! prints.
//!
//! | module | holds |
//! | --- | --- |
//! | [`sim`] | exact drone2d dynamics (3 bodies, 6 pivot joints, sequential impulses), the env logic (draws, throw, fall, observation, reward, termination), task parameters and scenarios, batched stepping, the reference-file verifier |
//! | [`frames`] | env units (px, y up) ↔ SI/NED (m, z down), motor order, action `a` ↔ normalised thrust `u` |
//! | [`control`] | model-based controllers on the true dynamics: the SITL's AUTO mode, a second expert; least-squares identification of their model from a flight (`control::identify`) and a learned policy whose recoveries AUTO's planner flies (`control::guarded`: what a policy file with a guard model flies, `flier`) |
//! | [`nn`] | MLPs with exact hand-written gradients, Gaussian policy head, Adam |
//! | [`policy`] | the [`policy::Policy`] trait, the policy's history of recent steps (the one builder of history inputs, [`policy::history`]), the versioned policy file (`metafly-policy/1`, and `/2` with a history) with its frozen normaliser and an optional guard model (`policy::GuardModel`) |
//! | [`learn`] | rollouts, PPO, GAIL, Reptile, distillation of the AUTO controller, on-site adaptation (sans-IO: `learn::adapt::Session` orders the flights, its callers fly them, and identifies the vehicle from them for the adapted file's guard; flight segmentation in `learn::adapt::collect`; the table, status lines and `--json` summary in `learn::adapt::report`), demonstrations, evaluation, the one training driver of every learner (`learn::run`: curves, checkpoint selection, final evaluation), the episode-seed blocks (`learn::seeds`) and the blocks the learners share: one behaviour-cloning loss (`learn::bc`), one PPO minibatch update (`learn::ppo_update`) |
//! | [`mav`] | the planar protocol types, MAVLink message mapping (the only code naming generated MAVLink types), tlog, link statistics, MAVLink 2 signing |
//! | [`companion`] | the sans-IO companion state machine (`handle_message(now, ..)`, `handle_timeout(now)`, `poll_transmit()`): who flies (policy in OFFBOARD or the vehicle in AUTO), safety envelope, one timer table; the consumers of its events: state/servo pairing, recording (`companion::record`), scoring evaluation flights (`companion::score`) |
//! | [`vehicle`] | the SITL vehicle state machine: modes, arming, AUTO controller, lockstep, episodes |
//! | [`io`] | tokio drivers: UDP/TCP/serial links, timers, shutdown (`io::Shutdown`, a cancellation token); SCHED_FIFO and locked memory for `--realtime`; MAVLink 2 signing settings and the persisted timestamp (`io::signing`); the sessions the commands run over MAVLink, each reporting through its caller's callback: `fly` (`io::fly`), `record` (`io::record`), `sitl` (`io::sitl`), online adaptation (`io::adapt`: a `learn::adapt::Session` flown on the link), the demo's and the soak's in-process loopback (`io::loopback`) |
//! | [`bench`](mod@bench) | `metafly bench` measurements (`bench::guard`: a guarded policy's compute per control step); the soak's jitter and window counters (`bench::soak`) |
//! | [`cartpole`] | Gymnasium's `CartPole-v1` dynamics (bit-exact against a recorded fixture) and the discrete-action learners of the paper's Fig. 4: DQN, categorical PPO, GAIL, behaviour cloning, over one epoch loop |
//! | [`experiments`] | the paper's experiments (Fig. 9–14, Table 3) as functions writing CSV and PNG (every PNG drawn from its CSV files, `experiments::replot`, which `metafly experiment replot` runs alone), the shipped meta-policy's recipe (`experiments::meta_recipe`) and its evaluation on changed dynamics (`experiments::generalise`), the vehicle identified from a flight (`experiments::identify`) and adaptation with the identified guard (`experiments::adapt_guard`), and the recoverability labels (`experiments::recoverable`: which throws any action sequence survives, the search that decides it, the labels CSV, the excess failure rate) |
//!
//! Data flow in flight:
//!
//! ```text
//! MAVLink bytes ─► io (udp/tcp/serial, tlog tap) ─► mav (messages ↔ planar telemetry / thrust)
//!   ─► companion: estimate ─► sim::obs::observe ─► policy::history ─► normaliser ─► policy ─► frames (a → u) ─► setpoint
//!   ─► mav ─► io ─► MAVLink bytes
//! ```
//!
//! The SITL vehicle is the same [`sim`] dynamics behind a [`vehicle`] state
//! machine; training runs [`sim`] + [`nn`] + [`learn`] in-process with no
//! MAVLink at all.

pub mod bench;
pub mod cartpole;
pub mod companion;
pub mod control;
pub mod experiments;
pub mod frames;
pub mod io;
pub mod learn;
pub mod mav;
pub mod nn;
pub mod policy;
pub mod sim;
pub mod vehicle;
