//! `metafly demo --fast` end to end: the in-process SITL and companion over
//! loopback UDP fly the shipped policy; the summary, the .tlog (read back
//! with pymavlink's `mavutil`) and the PNG plot are checked.

mod fly_support;

use fly_support::*;

#[test]
fn demo_fast_flies_and_writes_the_summary_tlog_and_plot() {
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
