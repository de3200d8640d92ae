//! `metafly fly` over the stream transports, TCP (both directions of
//! connection) and a serial port (a pseudo-terminal), to
//! `sitl/pymavlink_sim.py` through a bridge that carries the stream's frames
//! to the Python vehicle's UDP and back.

use std::net::{TcpListener, TcpStream};
use std::time::{Duration, Instant};

use crate::helpers::*;

fn lockstep_sim(port: u16, seed: &str) -> Proc {
    python_sim(&[
        "--connect",
        &format!("udpout:127.0.0.1:{port}"),
        "--lockstep",
        "--episodes",
        "1",
        "--seed",
        seed,
        "--throw",
        "off",
    ])
}

fn finish(mut fly: Proc, mut sim: Proc) -> serde_json::Value {
    let status = fly.wait(LONG);
    assert!(status.success(), "{status}: {}", fly.stderr());
    let ep = json_lines(&mut sim, 1, LONG).remove(0);
    assert_reached(&ep);
    let s = last_json(&mut fly);
    assert_eq!(s["episodes_flown"], 1, "{s}");
    assert_eq!(s["link"]["bad_crc"], 0, "{s}");
    assert_eq!(s["link"]["skipped_bytes"], 0, "{s}");
    assert!(sim.wait(LONG).success());
    s
}

#[test]
fn tcpout_flies_to_the_target() {
    let _machine = exclusive();
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let tcp_port = listener.local_addr().unwrap().port();
    // The runtime connects (and retries) before the bridge accepts.
    let fly = fly(&[
        "--connect",
        &format!("tcpout:127.0.0.1:{tcp_port}"),
        "--lockstep",
        "--json",
        // The Python vehicle starts after the stream connects; on a loaded
        // machine its pymavlink import alone can take seconds.
        "--timeout",
        "30",
    ]);
    let (stream, _) = listener.accept().unwrap();
    stream
        .set_read_timeout(Some(Duration::from_millis(50)))
        .unwrap();
    stream.set_nodelay(true).unwrap();
    let bridge = Bridge::new(stream.try_clone().unwrap(), stream);
    let sim = lockstep_sim(bridge.udp_port, "1006");
    let s = finish(fly, sim);
    assert!(s["link"]["frames"].as_u64().unwrap() > 1000, "{s}");
}

#[test]
fn tcpin_flies_to_the_target() {
    let _machine = exclusive();
    let tcp_port = {
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().port()
    };
    let fly = fly(&[
        "--connect",
        &format!("tcpin:127.0.0.1:{tcp_port}"),
        "--lockstep",
        "--json",
        // The Python vehicle starts after the stream connects; on a loaded
        // machine its pymavlink import alone can take seconds.
        "--timeout",
        "30",
    ]);
    let end = Instant::now() + LONG;
    let stream = loop {
        match TcpStream::connect(("127.0.0.1", tcp_port)) {
            Ok(s) => break s,
            Err(e) => {
                assert!(
                    Instant::now() < end,
                    "cannot connect: {e}: {}",
                    fly.stderr()
                );
                std::thread::sleep(Duration::from_millis(20));
            }
        }
    };
    stream
        .set_read_timeout(Some(Duration::from_millis(50)))
        .unwrap();
    stream.set_nodelay(true).unwrap();
    let bridge = Bridge::new(stream.try_clone().unwrap(), stream);
    let sim = lockstep_sim(bridge.udp_port, "1007");
    finish(fly, sim);
}

#[cfg(unix)]
#[test]
fn serial_over_a_pseudo_terminal_flies_to_the_target() {
    let _machine = exclusive();
    let (mut master, slave) = serialport::TTYPort::pair().expect("a pseudo-terminal pair");
    let path = serialport::SerialPort::name(&slave).expect("the slave's device path");
    serialport::SerialPort::set_timeout(&mut master, Duration::from_millis(50)).unwrap();
    let master_rx = master.try_clone_native().unwrap();
    let bridge = Bridge::new(master_rx, master);
    let fly = fly(&[
        "--connect",
        &format!("serial:{path}:921600"),
        "--lockstep",
        "--json",
        // The Python vehicle starts after the stream connects; on a loaded
        // machine its pymavlink import alone can take seconds.
        "--timeout",
        "30",
    ]);
    let sim = lockstep_sim(bridge.udp_port, "1008");
    let s = finish(fly, sim);
    assert!(s["link"]["frames"].as_u64().unwrap() > 1000, "{s}");
    // Keep the slave open until the end so the master never sees a hang-up.
    drop(slave);
}
