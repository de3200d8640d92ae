//! `metafly sitl` (the bundled simulator as a MAVLink vehicle, real
//! binary) flown by `metafly fly` in lockstep over UDP, and by the plain
//! pymavlink companion `sitl/py_companion.py`; its .tlog read back with
//! pymavlink's `mavutil`.

use std::process::Command;

use crate::helpers::*;

#[test]
fn fly_reaches_the_sitl_targets_in_lockstep() {
    let _machine = shared();
    let dir = tempdir();
    let tlog = dir.path().join("sitl.tlog");
    let port = free_udp_port();
    // The companion listens first, so it hears the vehicle's boot messages.
    let mut fly = fly(&[
        "--connect",
        &format!("udpin:127.0.0.1:{port}"),
        "--lockstep",
        "--episodes",
        "2",
        "--json",
    ]);
    let mut sitl = sitl(&[
        "--connect",
        &format!("udpout:127.0.0.1:{port}"),
        "--lockstep",
        "--episodes",
        "2",
        "--seed",
        "1000",
        "--tlog",
        tlog.to_str().unwrap(),
    ]);
    let status = fly.wait(LONG);
    assert!(status.success(), "{status}: {}", fly.stderr());
    let eps = json_lines(&mut sitl, 2, LONG);
    for (k, ep) in eps.iter().enumerate() {
        assert_eq!(ep["episode"], k as u64, "{ep}");
        assert_eq!(ep["seed"], 1000 + k as u64, "{ep}");
        assert_eq!(ep["reason"], "time_limit", "{ep}");
        assert!(ep["final_distance_m"].as_f64().unwrap() <= 0.5, "{ep}");
        // Flown by the companion: every flight step on its controls.
        assert_eq!(ep["auto_steps"], 0, "{ep}");
        assert_eq!(ep["offboard_steps"], ep["steps"], "{ep}");
        assert!(ep["return"].as_f64().unwrap() > 0.0, "{ep}");
    }
    assert!(sitl.wait(LONG).success(), "{}", sitl.stderr());
    let s = last_json(&mut fly);
    assert_eq!(s["episodes_flown"], 2, "{s}");
    assert_eq!(s["link"]["bad_crc"], 0, "{s}");

    let code = r#"
import json, os, sys
os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil
m = mavutil.mavlink_connection(sys.argv[1], dialect="common")
counts = {}
while True:
    msg = m.recv_match()
    if msg is None:
        break
    k = "%s/%d:%d" % (msg.get_type(), msg.get_srcSystem(), msg.get_srcComponent())
    counts[k] = counts.get(k, 0) + 1
print(json.dumps(counts))
"#;
    let c: serde_json::Value =
        serde_json::from_str(python_snippet(code, &[tlog.to_str().unwrap()]).trim()).unwrap();
    let n = |k: &str| c[k].as_u64().unwrap_or(0);
    assert!(n("ATTITUDE/1:1") >= 1000, "{c}");
    assert_eq!(n("ATTITUDE/1:1"), n("LOCAL_POSITION_NED/1:1"), "{c}");
    assert_eq!(n("ATTITUDE/1:1"), n("SERVO_OUTPUT_RAW/1:1"), "{c}");
    assert!(n("HIL_ACTUATOR_CONTROLS/1:191") >= 1000, "{c}");
    assert!(n("POSITION_TARGET_LOCAL_NED/1:1") >= 2, "{c}");
    assert!(n("STATUSTEXT/1:1") >= 4, "{c}");
    assert!(n("COMMAND_ACK/1:1") >= 2, "{c}");
    assert_eq!(n("BAD_DATA/1:1"), 0, "{c}");
}

#[test]
fn the_pymavlink_companion_flies_the_sitl() {
    let _machine = shared();
    let port = free_udp_port();
    let mut sitl = sitl(&[
        "--connect",
        &format!("udpout:127.0.0.1:{port}"),
        "--lockstep",
        "--episodes",
        "1",
        "--seed",
        "1001",
    ]);
    let out = Command::new(python())
        .arg(root().join("sitl/py_companion.py"))
        .args([
            "--connect",
            &format!("udpin:127.0.0.1:{port}"),
            "--lockstep",
            "--episodes",
            "1",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let ep = &json_lines(&mut sitl, 1, LONG)[0];
    assert_ne!(ep["offboard_steps"], 0, "{ep}");
    assert!(sitl.wait(LONG).success(), "{}", sitl.stderr());
    let py: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&out.stdout).trim()).unwrap();
    assert_eq!(py["episodes"], 1, "{py}");
    assert_eq!(py["parse_errors"], 0, "{py}");
}

#[test]
fn bad_sitl_arguments_are_refused_before_anything_runs() {
    for (args, want) in [
        (vec!["--scenario", "nope"], "no shipped scenario named"),
        (vec!["--target=9,-1"], "not inside the flight box"),
        (vec!["--connect", "bogus:1"], "unknown kind"),
        (vec!["--sysid", "0"], "broadcast"),
    ] {
        let out = metafly().arg("sitl").args(&args).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(want), "{args:?}: {err}");
        assert!(out.stdout.is_empty());
    }
}

/// A policy with a history (`metafly-policy/2`) flies the SITL through
/// `metafly fly` like any other: the companion builds the history from the
/// states it receives and resets it at each flight. The fixture is the
/// history-8 student of docs/results.md (its critic removed); on laggy
/// seeds 1003 and 1004 `metafly eval` has it arrive within 0.08 m.
#[test]
fn a_history_policy_flies_the_sitl_in_lockstep() {
    let _machine = shared();
    let policy = fixture("history-h8.json");
    let port = free_udp_port();
    let mut fly = fly_policy(
        &policy,
        &[
            "--connect",
            &format!("udpin:127.0.0.1:{port}"),
            "--lockstep",
            "--episodes",
            "2",
            "--json",
        ],
    );
    let mut sitl = sitl(&[
        "--connect",
        &format!("udpout:127.0.0.1:{port}"),
        "--lockstep",
        "--episodes",
        "2",
        "--scenario",
        "laggy",
        "--seed",
        "1003",
    ]);
    let status = fly.wait(LONG);
    assert!(status.success(), "{status}: {}", fly.stderr());
    for ep in json_lines(&mut sitl, 2, LONG) {
        assert_eq!(ep["reason"], "time_limit", "{ep}");
        assert!(ep["final_distance_m"].as_f64().unwrap() <= 0.5, "{ep}");
        assert_eq!(ep["offboard_steps"], ep["steps"], "{ep}");
    }
    assert!(sitl.wait(LONG).success(), "{}", sitl.stderr());
    let s = last_json(&mut fly);
    assert_eq!(s["episodes_flown"], 2, "{s}");
    // A fresh history at every state of the throw's motor-off fall (the
    // servo outputs show the motors not following: 11 sub-steps) and around
    // the arming and mode changes at a flight's start; none once the policy
    // flies (the flights arrive as `metafly eval` has them: within 0.1 m).
    let resets = s["companion"]["history_resets"].as_u64().unwrap();
    assert!((2..=2 * 16).contains(&resets), "{s}");
    for e in s["episodes"].as_array().unwrap() {
        assert!(e["final_distance_m"].as_f64().unwrap() < 0.15, "{s}");
    }
}

/// `fly --guard heavy`: on a throw of the heavy SITL that the shipped
/// meta-policy crashes alone (seed 1045, as `metafly eval` has it), AUTO's
/// planner on the heavy model flies the recovery over MAVLink and the
/// flight reaches its target.
#[test]
fn a_guarded_policy_survives_over_mavlink_a_throw_it_crashes_alone() {
    let _machine = shared();
    let policy = root().join("policies/meta.json");
    let mut reasons = Vec::new();
    for guard in [&[][..], &["--guard", "heavy"][..]] {
        let port = free_udp_port();
        let connect = format!("udpin:127.0.0.1:{port}");
        let mut args = vec!["--connect", &connect, "--lockstep", "--json"];
        args.extend_from_slice(guard);
        let mut fly = fly_policy(&policy, &args);
        let mut sitl = sitl(&[
            "--connect",
            &format!("udpout:127.0.0.1:{port}"),
            "--lockstep",
            "--episodes",
            "1",
            "--scenario",
            "heavy",
            "--seed",
            "1045",
        ]);
        let status = fly.wait(LONG);
        assert!(status.success(), "{status}: {}", fly.stderr());
        let ep = json_lines(&mut sitl, 1, LONG).remove(0);
        assert!(sitl.wait(LONG).success(), "{}", sitl.stderr());
        let s = last_json(&mut fly);
        let named = s["guard"].as_str();
        assert_eq!(named, guard.get(1).copied(), "{s}");
        reasons.push((ep["reason"].clone(), ep["final_distance_m"].clone()));
    }
    assert_eq!(reasons[0].0, "crash", "{reasons:?}");
    assert_eq!(reasons[1].0, "time_limit", "{reasons:?}");
    assert!(reasons[1].1.as_f64().unwrap() <= 0.5, "{reasons:?}");
}
