//! The in-process loopback wiring of `metafly demo` and `demo --soak`: the
//! companion listens on an ephemeral UDP port of 127.0.0.1 and the SITL
//! vehicle sends to it, each side with its own [`Driver`] (real sockets,
//! real MAVLink). The demo runs both drivers as two tasks of one runtime;
//! the soak runs each on a thread and runtime of its own.

use std::time::{Duration, Instant};

use anyhow::{Context, Result};

use metafly::companion::Companion;
use metafly::io::{Connection, Driver, DriverOptions, Link};
use metafly::mav::proto::{AUTOPILOT_COMPID, COMPANION_COMPID};
use metafly::mav::tlog::TlogWriter;
use metafly::mav::Encoder;
use metafly::vehicle::{Vehicle, VehicleConfig};

/// How long the companion waits for a silent vehicle before it gives up.
const PEER_TIMEOUT: Duration = Duration::from_secs(10);

/// The companion's side: its link on an ephemeral port of 127.0.0.1 and its
/// driver, with the port the vehicle must send to.
pub async fn companion_side(
    companion: Companion,
    tlog: Option<TlogWriter<std::fs::File>>,
) -> Result<(Driver<Companion>, u16)> {
    let link = Link::open(&Connection::UdpIn {
        host: "127.0.0.1".into(),
        port: 0,
    })
    .await?;
    let port = link.local_addr().context("companion socket")?.port();
    let driver = Driver::new(
        companion,
        Encoder::new(1, COMPANION_COMPID),
        vec![link],
        tlog,
        DriverOptions {
            peer_timeout: Some(PEER_TIMEOUT),
            silence_timeout: Some(PEER_TIMEOUT),
            latency_samples: 0,
        },
    );
    Ok((driver, port))
}

/// The vehicle's side: sends to the companion's `port` on 127.0.0.1.
pub async fn vehicle_side(vehicle: VehicleConfig, port: u16) -> Result<Driver<Vehicle>> {
    let link = Link::open(&Connection::UdpOut {
        host: "127.0.0.1".into(),
        port,
    })
    .await?;
    Ok(Driver::new(
        Vehicle::new(vehicle, Instant::now()),
        Encoder::new(1, AUTOPILOT_COMPID),
        vec![link],
        None,
        DriverOptions::default(),
    ))
}
