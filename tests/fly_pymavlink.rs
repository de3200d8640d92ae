//! `metafly fly` (the real binary) against `sitl/pymavlink_sim.py` (an
//! independent pymavlink vehicle) over UDP on 127.0.0.1: lockstep and real
//! time reach their targets; the .tlog reads back with pymavlink's
//! `mavutil`; Ctrl-C stops cleanly with a disarm.

use std::time::Duration;

use crate::helpers::*;

#[test]
fn lockstep_over_udp_reaches_the_targets() {
    let _machine = shared();
    let port = free_udp_port();
    let p = port.to_string();
    let mut sim = python_sim(&[
        "--connect",
        &format!("udpout:127.0.0.1:{p}"),
        "--lockstep",
        "--episodes",
        "2",
        "--seed",
        "1000",
        "--throw",
        "off",
    ]);
    let mut fly = fly(&[
        "--connect",
        &format!("udpin:127.0.0.1:{p}"),
        "--lockstep",
        "--episodes",
        "2",
        "--json",
    ]);
    let status = fly.wait(LONG);
    assert!(status.success(), "{status}: {}", fly.stderr());
    for ep in json_lines(&mut sim, 2, LONG) {
        assert_reached(&ep);
        assert_eq!(ep["stale_controls"], 0, "{ep}");
    }
    let s = last_json(&mut fly);
    assert_eq!(s["done"], "episodes", "{s}");
    assert_eq!(s["episodes_flown"], 2, "{s}");
    assert_eq!(s["link"]["bad_crc"], 0, "{s}");
    // One setpoint per state: lockstep advanced on every one of them.
    assert_eq!(s["companion"]["setpoints"], s["companion"]["states"], "{s}");
    assert!(sim.wait(LONG).success());
}

#[test]
fn real_time_over_udp_reaches_the_target() {
    let _machine = exclusive();
    let port = free_udp_port();
    let mut sim = python_sim(&[
        "--connect",
        &format!("udpout:127.0.0.1:{port}"),
        "--episodes",
        "1",
        "--seed",
        "1001",
        "--throw",
        "off",
    ]);
    let mut fly = fly(&["--connect", &format!("udpin:127.0.0.1:{port}"), "--json"]);
    let status = fly.wait(LONG);
    assert!(status.success(), "{status}: {}", fly.stderr());
    let ep = &json_lines(&mut sim, 1, LONG)[0];
    assert_reached(ep);
    assert_eq!(ep["fallbacks"], 0, "{ep}");
    let s = last_json(&mut fly);
    assert_eq!(s["episodes_flown"], 1, "{s}");
    // Status lines: one a second, with mode, position, distance and link counters.
    let err = fly.stderr();
    let status_lines: Vec<&str> = err
        .lines()
        .filter(|l| l.starts_with("OFFBOARD ARMED"))
        .collect();
    assert!(status_lines.len() >= 5, "{err}");
    for l in &status_lines {
        for key in ["x ", "h ", "target ", "rx ", "drop ", "err ", "refused "] {
            assert!(l.contains(key), "{l:?} lacks {key:?}");
        }
    }
    assert!(sim.wait(LONG).success());
}

#[test]
fn the_tlog_reads_back_with_pymavlink() {
    let _machine = shared();
    let dir = tempdir();
    let tlog = dir.path().join("fly.tlog");
    let port = free_udp_port();
    let mut sim = python_sim(&[
        "--connect",
        &format!("udpout:127.0.0.1:{port}"),
        "--lockstep",
        "--episodes",
        "1",
        "--seed",
        "1002",
        "--throw",
        "off",
    ]);
    let mut fly = fly(&[
        "--connect",
        &format!("udpin:127.0.0.1:{port}"),
        "--lockstep",
        "--json",
        "--tlog",
        tlog.to_str().unwrap(),
    ]);
    assert!(fly.wait(LONG).success(), "{}", fly.stderr());
    assert_reached(&json_lines(&mut sim, 1, LONG)[0]);
    let s = last_json(&mut fly);

    let code = r#"
import json, os, sys
os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil
m = mavutil.mavlink_connection(sys.argv[1], dialect="common")
counts, last_t, monotonic, first_t = {}, 0.0, True, None
while True:
    msg = m.recv_match()
    if msg is None:
        break
    t = msg._timestamp
    first_t = t if first_t is None else first_t
    monotonic = monotonic and t >= last_t
    last_t = t
    k = "%s/%d:%d" % (msg.get_type(), msg.get_srcSystem(), msg.get_srcComponent())
    counts[k] = counts.get(k, 0) + 1
print(json.dumps({"counts": counts, "monotonic": monotonic, "first": first_t, "last": last_t}))
"#;
    let out = python_snippet(code, &[tlog.to_str().unwrap()]);
    let r: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    let c = &r["counts"];
    let n = |k: &str| c[k].as_u64().unwrap_or(0);
    // Both directions, with the ids of both sides.
    assert_eq!(
        n("HIL_ACTUATOR_CONTROLS/1:191"),
        s["companion"]["setpoints"].as_u64().unwrap(),
        "{r}"
    );
    assert!(n("HEARTBEAT/1:191") >= 1, "{r}");
    assert!(n("COMMAND_LONG/1:191") >= 2, "{r}");
    assert!(n("HEARTBEAT/1:1") >= 1, "{r}");
    assert_eq!(n("ATTITUDE/1:1"), n("LOCAL_POSITION_NED/1:1"), "{r}");
    assert!(n("ATTITUDE/1:1") >= 500, "{r}");
    assert!(n("COMMAND_ACK/1:1") >= 2, "{r}");
    assert_eq!(n("BAD_DATA/1:1"), 0, "{r}");
    // Every record pymavlink found is one the tlog counted.
    let total: u64 = c
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_u64().unwrap())
        .sum();
    assert_eq!(total, s["tlog_records"].as_u64().unwrap(), "{r}");
    // UNIX time stamps of this run, in order.
    assert_eq!(r["monotonic"], true, "{r}");
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs_f64();
    let first = r["first"].as_f64().unwrap();
    assert!(first <= now && first > now - 600.0, "{r}");
    assert!(sim.wait(LONG).success());
}

#[test]
fn ctrl_c_disarms_flushes_the_tlog_and_exits_130() {
    let _machine = exclusive();
    let dir = tempdir();
    let tlog = dir.path().join("int.tlog");
    let port = free_udp_port();
    let mut sim = python_sim(&[
        "--connect",
        &format!("udpout:127.0.0.1:{port}"),
        "--episodes",
        "1",
        "--seed",
        "1003",
        "--throw",
        "off",
    ]);
    let mut fly = fly(&[
        "--connect",
        &format!("udpin:127.0.0.1:{port}"),
        "--tlog",
        tlog.to_str().unwrap(),
    ]);
    // Interrupt mid-flight, once the vehicle flies OFFBOARD.
    let end = std::time::Instant::now() + LONG;
    while !fly.stderr().contains("vehicle: OFFBOARD ARMED") {
        assert!(std::time::Instant::now() < end, "{}", fly.stderr());
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(500));
    fly.signal("INT");
    let status = fly.wait(LONG);
    let err = fly.stderr();
    assert_eq!(status.code(), Some(130), "{err}");
    assert!(err.contains("requested disarm"), "{err}");
    assert!(
        err.contains("vehicle: IDLE disarmed")
            || err.contains("vehicle: AUTO disarmed")
            || err.contains("vehicle: OFFBOARD disarmed"),
        "{err}"
    );
    assert!(!err.contains("NOT confirmed"), "{err}");
    // The vehicle, disarmed in flight, falls and ends the episode.
    let ep = &json_lines(&mut sim, 1, LONG)[0];
    assert_ne!(ep["reason"], "time_limit", "{ep}");
    // The tlog is complete up to the disarm and the heartbeat confirming it.
    let code = r#"
import os, sys
os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil
m = mavutil.mavlink_connection(sys.argv[1], dialect="common")
disarm = confirmed = 0
while True:
    msg = m.recv_match()
    if msg is None:
        break
    if msg.get_type() == "COMMAND_LONG" and msg.command == 400 and msg.param1 == 0:
        disarm += 1
    if (msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1 and disarm
            and not msg.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED):
        confirmed += 1
print(disarm, confirmed)
"#;
    let out = python_snippet(code, &[tlog.to_str().unwrap()]);
    let v: Vec<u64> = out.split_whitespace().map(|x| x.parse().unwrap()).collect();
    assert!(
        v[0] >= 1 && v[1] >= 1,
        "disarms, confirming heartbeats: {out}"
    );
    assert!(sim.wait(LONG).success());
}

/// The shipped meta-policy reads a history of past steps (metafly-policy/2):
/// the companion builds it from the MAVLink states of a vehicle with a
/// different rigid-body model, thrown as usual, and it still reaches and
/// holds every target.
#[test]
fn the_shipped_history_meta_policy_reaches_the_python_vehicles_targets() {
    let _machine = shared();
    let p = free_udp_port();
    let mut sim = python_sim(&[
        "--connect",
        &format!("udpout:127.0.0.1:{p}"),
        "--lockstep",
        "--episodes",
        "3",
        "--seed",
        "1000",
    ]);
    let meta = root().join("policies/meta.json");
    let mut fly = fly_policy(
        &meta,
        &[
            "--connect",
            &format!("udpin:127.0.0.1:{p}"),
            "--lockstep",
            "--episodes",
            "3",
            "--json",
        ],
    );
    let status = fly.wait(LONG);
    assert!(status.success(), "{status}: {}", fly.stderr());
    for ep in json_lines(&mut sim, 3, LONG) {
        assert_reached(&ep);
    }
    let s = last_json(&mut fly);
    assert_eq!(s["episodes_flown"], 3, "{s}");
    assert!(sim.wait(LONG).success());
}
