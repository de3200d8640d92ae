//! The short CI version of the soak: `metafly demo --soak 20s` flies the
//! in-process SITL in real time, episode after episode, and reports per
//! 5 s window. Checked: the windows and their CSV agree with the summary,
//! episodes were flown and arrived, and resident memory stayed flat. The
//! jitter and missed-tick figures are printed, not asserted (they measure
//! the machine's scheduler as much as the program).

mod fly_support;

use fly_support::*;

#[test]
fn a_short_soak_reports_windows_and_keeps_memory_flat() {
    let dir = tempdir();
    let out = metafly()
        .current_dir(root())
        .args(["demo", "--soak", "20s", "--soak-window", "5s", "--out"])
        .arg(dir.path())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    println!("{stdout}");
    let csv = std::fs::read_to_string(dir.path().join("soak.csv"))
        .unwrap_or_else(|e| panic!("no soak.csv ({e}): {stdout}{stderr}"));
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let rows: Vec<Vec<f64>> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(|v| v.parse::<f64>().unwrap()).collect())
        .collect();
    // 20 s in 5 s windows.
    assert!((3..=4).contains(&rows.len()), "{csv}");
    for (i, r) in rows.iter().enumerate() {
        assert_eq!(r.len(), header.len(), "{csv}");
        assert_eq!(r[col("window")], (i + 1) as f64, "{csv}");
        assert!(r[col("setpoints")] > 0.0, "{csv}");
        assert!(r[col("jitter_p50_ms")] <= r[col("jitter_p99_ms")], "{csv}");
        assert!(r[col("jitter_p99_ms")] <= r[col("jitter_max_ms")], "{csv}");
        assert!(r[col("rss_kib")] > 0.0, "{csv}");
    }
    let total: f64 = rows.iter().map(|r| r[col("setpoints")]).sum();
    let summary = stdout
        .lines()
        .find(|l| l.starts_with("soak: "))
        .unwrap_or_else(|| panic!("no summary: {stdout}{stderr}"));
    // The summary counts the same setpoints as the windows (plus at most the
    // part-window after the last one, which the summary leaves out too).
    assert!(
        summary.contains(&format!("{} setpoints", total as u64)),
        "{summary} vs {total}"
    );
    let episodes: u64 = summary
        .split(" episodes")
        .next()
        .and_then(|s| s.rsplit(' ').next())
        .and_then(|s| s.parse().ok())
        .unwrap();
    assert!(episodes >= 1, "{summary}");
    assert!(
        summary.contains(&format!("({episodes} arrived")),
        "{summary}"
    );
    assert!(stdout.contains("setpoint jitter"), "{stdout}");
    assert!(stdout.contains("missed control ticks"), "{stdout}");
    // Flat memory: the last window within 1 MiB of the first.
    let rss: Vec<f64> = rows.iter().map(|r| r[col("rss_kib")]).collect();
    assert!(
        rss[rss.len() - 1] <= rss[0] + 1024.0,
        "rss grew: {rss:?} KiB"
    );
}
