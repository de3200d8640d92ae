//! `metafly demo --fast` end to end: the in-process SITL and companion over
//! loopback UDP fly the shipped policy; the summary, the .tlog (read back
//! with pymavlink's `mavutil`) and the PNG plot are checked.

use crate::helpers::*;

#[test]
fn demo_fast_flies_and_writes_the_summary_tlog_and_plot() {
    let _machine = shared();
    let dir = tempdir();
    let out = metafly()
        .current_dir(root())
        .args(["demo", "--fast", "--episodes", "2", "--out"])
        .arg(dir.path())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // The shipped policy was found and flown.
    assert!(stdout.contains("policies/"), "{stdout}");
    // A live line per episode, then the table and its summary.
    let live: Vec<&str> = stdout
        .lines()
        .filter(|l| l.starts_with("episode ") && l.contains("final distance"))
        .collect();
    assert_eq!(live.len(), 2, "{stdout}");
    assert!(stdout.contains(" ep   seed"), "{stdout}");
    assert!(stdout.contains("arrived 2/2"), "{stdout}");

    let png = std::fs::read(dir.path().join("demo.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    // Not blank: the plot has more than the background and the grid.
    assert!(png.len() > 5_000, "{} bytes", png.len());

    let tlog = dir.path().join("demo.tlog");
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
    counts[msg.get_type()] = counts.get(msg.get_type(), 0) + 1
print(json.dumps(counts))
"#;
    let c: serde_json::Value =
        serde_json::from_str(python_snippet(code, &[tlog.to_str().unwrap()]).trim()).unwrap();
    let n = |k: &str| c[k].as_u64().unwrap_or(0);
    assert!(n("ATTITUDE") >= 1000, "{c}");
    assert!(n("HIL_ACTUATOR_CONTROLS") >= 1000, "{c}");
    assert_eq!(n("BAD_DATA"), 0, "{c}");
    let records = stdout
        .lines()
        .find_map(|l| l.strip_prefix("tlog "))
        .and_then(|l| l.split('(').nth(1))
        .and_then(|l| l.split_whitespace().next())
        .and_then(|n| n.parse::<u64>().ok())
        .unwrap_or_else(|| panic!("no tlog line: {stdout}"));
    let total: u64 = c
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_u64().unwrap())
        .sum();
    assert_eq!(total, records, "{c}");
}

/// A lockstep episode starts without a pause: the vehicle re-sends the state
/// the companion answered before the switch to OFFBOARD (its reading 7), and
/// that copy is answered at once, not after the vehicle's 100 ms re-send,
/// which also showed as a false "link lost" at every episode start.
#[test]
fn lockstep_episodes_start_without_a_pause_or_a_link_loss() {
    let _machine = exclusive();
    use metafly::mav::codec::Decoder;
    use metafly::mav::proto::{CompanionMsg, Mode, VehicleMsg, COMPANION_COMPID};
    use metafly::mav::tlog::TlogReader;

    let dir = tempdir();
    let out = metafly()
        .current_dir(root())
        .args(["demo", "--fast", "--episodes", "3", "--out"])
        .arg(dir.path())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}");
    assert!(!stdout.contains("link lost"), "{stdout}");

    // From the companion's .tlog: the first LOCAL_POSITION_NED received after
    // each HEARTBEAT that shows the vehicle newly armed in OFFBOARD, and the
    // first setpoint sent after it.
    let (mut dv, mut dc) = (Decoder::<VehicleMsg>::new(), Decoder::<CompanionMsg>::new());
    let mut offboard = false;
    let mut waiting = false;
    let mut state_rx: Option<u64> = None;
    let mut starts: Vec<u64> = Vec::new();
    for r in TlogReader::open(&dir.path().join("demo.tlog")).unwrap() {
        let r = r.unwrap();
        if r.frame.get(6) == Some(&COMPANION_COMPID) {
            dc.push_datagram(&r.frame);
            while let Some(m) = dc.next() {
                if let Ok(CompanionMsg::ActuatorControls { .. }) = m.map(|e| e.msg) {
                    if let Some(at) = state_rx.take() {
                        starts.push(r.unix_us - at);
                    }
                }
            }
            continue;
        }
        dv.push_datagram(&r.frame);
        while let Some(m) = dv.next() {
            match m.map(|e| e.msg) {
                Ok(VehicleMsg::Heartbeat { armed, mode, .. }) => {
                    let now = armed && mode == Some(Mode::Offboard);
                    if now && !offboard {
                        waiting = true;
                    }
                    offboard = now;
                }
                Ok(VehicleMsg::LocalPosition { .. }) if waiting => {
                    waiting = false;
                    state_rx = Some(r.unix_us);
                }
                _ => {}
            }
        }
    }
    println!("first setpoint after the first lockstep state, per episode [µs]: {starts:?}");
    assert_eq!(starts.len(), 3, "{starts:?}");
    // Generous for a shared machine, far below the 100 ms re-send.
    assert!(starts.iter().all(|&us| us < 30_000), "{starts:?}");
}

/// The shipped policy and scenarios are compiled in: the demo flies from a
/// directory without `policies/` (as after `cargo install --path .`).
#[test]
fn demo_flies_from_any_directory_with_the_built_in_policy() {
    let _machine = shared();
    let dir = tempdir();
    let out = metafly()
        .current_dir(dir.path())
        .args([
            "demo",
            "--fast",
            "--episodes",
            "1",
            "--scenario",
            "heavy",
            "--out",
            "out",
        ])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("policies/meta.json (built in)"), "{stdout}");
    assert!(stdout.contains("scenario heavy"), "{stdout}");
    assert!(dir.path().join("out/demo.tlog").exists());
}
