//! The short CI version of the soak: `metafly demo --soak 20s` flies the
//! in-process SITL in real time, episode after episode, and reports per
//! 5 s window. Checked: the windows and their CSV agree with the summary,
//! episodes were flown and arrived, and resident memory stayed flat. The
//! jitter and missed-tick figures are printed, not asserted (they measure
//! the machine's scheduler as much as the program).

use crate::helpers::*;

#[test]
fn a_short_soak_reports_windows_and_keeps_memory_flat() {
    let _machine = exclusive();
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

/// The soak's vehicle and companion each run on a thread of their own (a
/// stall of one no longer starves the other), and `--realtime` puts both
/// under SCHED_FIFO, or says on stderr that the system refused.
#[test]
fn the_soak_runs_each_side_on_its_own_thread_and_realtime_sets_fifo() {
    let _machine = exclusive();
    use std::process::Stdio;
    use std::time::{Duration, Instant};
    let dir = tempdir();
    let child = metafly()
        .current_dir(root())
        .args([
            "demo",
            "--soak",
            "4s",
            "--soak-window",
            "2s",
            "--realtime",
            "--out",
        ])
        .arg(dir.path())
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let pid = child.id();
    // (thread name, scheduling policy: 0 normal, 1 FIFO) of every thread.
    let threads = || -> Vec<(String, u32)> {
        let Ok(dir) = std::fs::read_dir(format!("/proc/{pid}/task")) else {
            return Vec::new();
        };
        dir.flatten()
            .filter_map(|t| {
                let comm = std::fs::read_to_string(t.path().join("comm")).ok()?;
                let sched = std::fs::read_to_string(t.path().join("sched")).ok()?;
                let policy = sched
                    .lines()
                    .find(|l| l.starts_with("policy"))?
                    .rsplit(' ')
                    .next()?
                    .trim()
                    .parse()
                    .ok()?;
                Some((comm.trim().to_string(), policy))
            })
            .collect()
    };
    let end = Instant::now() + Duration::from_secs(20);
    let mut seen = Vec::new();
    while Instant::now() < end {
        seen = threads();
        if seen.iter().any(|(n, _)| n == "vehicle") {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    // Give the companion's thread time to set its policy too.
    std::thread::sleep(Duration::from_millis(500));
    let later = threads();
    if !later.is_empty() {
        seen = later;
    }
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        seen.iter().any(|(n, _)| n == "vehicle"),
        "no vehicle thread: {seen:?}\n{stderr}"
    );
    let vehicle = seen.iter().find(|(n, _)| n == "vehicle").unwrap().1;
    let companion = seen.iter().find(|(n, _)| n == "metafly").map(|t| t.1);
    if stderr.contains("SCHED_FIFO refused") {
        assert_eq!(vehicle, 0, "{seen:?}");
    } else {
        assert!(
            stderr.contains("vehicle thread SCHED_FIFO priority 20"),
            "{stderr}"
        );
        assert!(
            stderr.contains("companion thread SCHED_FIFO priority 20"),
            "{stderr}"
        );
        assert_eq!(vehicle, 1, "{seen:?}");
        assert_eq!(companion, Some(1), "{seen:?}");
    }
}
