//! Tokio drivers at the I/O edge: UDP, TCP and serial links, timers,
//! the .tlog tap and shutdown.
//!
//! Everything with behaviour lives in the sans-IO state machines
//! ([`crate::companion::Companion`], [`crate::vehicle::Vehicle`]); this
//! module only moves their messages between sockets and them:
//!
//! * [`url`]: connection strings (`udpin:0.0.0.0:14540`, `udpout:`,
//!   `tcpin:`, `tcpout:`, `serial:/dev/ttyUSB0:921600`).
//! * [`link`]: one open transport, polled without blocking.
//! * [`driver`]: the loop — received bytes → [`crate::mav::Decoder`] →
//!   `handle_message(Instant::now(), ..)`; sleep until `poll_timeout()`;
//!   `poll_transmit()` → [`crate::mav::Encoder`] → every link; every frame
//!   both ways into the .tlog; a shutdown future; flush at the end.
//! * [`adapt`]: on-site adaptation over MAVLink, a
//!   [`crate::learn::adapt::Session`]'s orders flown on a companion link.
//! * [`fly`]: one policy flown against a vehicle (`metafly fly`), its
//!   event lines and summary.
//! * [`loopback`]: the in-process SITL and companion of `metafly demo`
//!   and `demo --soak` over loopback UDP.
//! * [`record`]: demonstrations recorded while the vehicle flies itself
//!   (`metafly record`).
//! * [`sitl`]: the SITL vehicle on its links (`metafly sitl`).
//! * [`usage`]: the process's CPU time and resident memory (Linux `/proc`).
//! * [`realtime`]: SCHED_FIFO and locked memory for `--realtime`.
//! * [`shutdown`]: SIGINT/SIGTERM as one process-wide cancellation token.
//! * [`signing`]: MAVLink 2 signing settings of a command, the persisted
//!   signing timestamp kept beside a driver, the drivers that sign.
//!
//! `docs/runtime.md` describes the runtime built on these.

pub mod adapt;
pub mod driver;
pub mod fly;
pub mod link;
pub mod loopback;
pub mod realtime;
pub mod record;
pub mod shutdown;
pub mod signing;
pub mod sitl;
pub mod url;
pub mod usage;

#[cfg(test)]
mod pair;

use std::io;
use std::time::Duration;

pub use driver::{Driver, DriverOptions, DriverReport, Endpoint, Note};
pub use link::{Link, Recv, TransportStats};
pub use shutdown::Shutdown;
pub use url::{Connection, ConnectionError};

/// Why a driver could not start or had to stop.
#[derive(Debug, thiserror::Error)]
pub enum IoError {
    /// A host name did not resolve.
    #[error("cannot resolve {host}")]
    Resolve {
        /// The name.
        host: String,
        /// Why.
        source: io::Error,
    },
    /// A socket could not be bound or a device opened.
    #[error("cannot open {conn}")]
    Open {
        /// The connection string.
        conn: String,
        /// Why.
        source: io::Error,
    },
    /// Nothing from the peer system within the start-up timeout.
    #[error("no vehicle heard on {conn} within {:.1} s ({detail})", after.as_secs_f64())]
    NoPeer {
        /// The connection string(s).
        conn: String,
        /// The timeout.
        after: Duration,
        /// What did arrive, if anything.
        detail: String,
    },
    /// The peer went silent for longer than the timeout.
    #[error("vehicle silent on {conn} for {:.1} s", after.as_secs_f64())]
    PeerSilent {
        /// The connection string(s).
        conn: String,
        /// The timeout.
        after: Duration,
    },
    /// Writing the .tlog failed.
    #[error(transparent)]
    Tlog(#[from] crate::mav::tlog::TlogError),
}
