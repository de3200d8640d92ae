//! `metafly experiment adapt --quick` through the real binary: offline
//! adaptation of the shipped meta-policy on the windy held-out scenario
//! must improve its return (the experiment's own check), and write its
//! table, CSV and plot.

use crate::helpers::{self, shared};

#[test]
fn quick_adapt_experiment_improves_the_return_on_a_shifted_scenario() {
    let _machine = shared();
    let dir = helpers::tempdir();
    let out = dir.path().join("results");
    let o = helpers::metafly()
        .current_dir(helpers::root())
        .args(["experiment", "adapt", "--quick", "--out"])
        .arg(&out)
        .args([
            "--policy",
            "policies/meta-default.json",
            "--expert",
            "policies/expert.json",
        ])
        .output()
        .expect("running metafly");
    let stdout = String::from_utf8_lossy(&o.stdout);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        o.status.success(),
        "exit {:?}\n{stdout}\n{stderr}",
        o.status
    );
    assert!(
        stdout.contains("[ok] windy: adaptation improves the meta-policy's return"),
        "{stdout}"
    );
    assert!(stdout.contains("| meta + adaptation | 5 |"), "{stdout}");
    let png = std::fs::read(out.join("adapt.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let csv = helpers::read(&out.join("adapt.csv"));
    assert!(csv.starts_with("scenario,method,seed,k,"), "{csv}");
    // 2 seeds × (unadapted, K = 1, 3, 5, keep-the-better, 2 baselines) + AUTO + PPO expert.
    assert_eq!(csv.lines().count(), 1 + 2 + 2 * 7, "{csv}");
    for line in csv.lines().skip(1) {
        assert_eq!(line.split(',').count(), 13, "{line}");
        let pct: f64 = line.split(',').nth(7).unwrap().parse().unwrap();
        assert!(pct.is_finite() && pct > 0.0, "{line}");
    }
}

#[test]
fn adapt_experiment_refuses_a_missing_policy_file() {
    let dir = helpers::tempdir();
    let o = helpers::metafly()
        .current_dir(helpers::root())
        .args(["experiment", "adapt", "--quick", "--out"])
        .arg(dir.path())
        .arg("--policy")
        .arg(dir.path().join("absent.json"))
        .output()
        .expect("running metafly");
    assert!(!o.status.success());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("absent.json"), "{stderr}");
}

#[test]
fn bench_adapt_runs_and_reports_the_budget() {
    let _machine = shared();
    let o = helpers::metafly()
        .current_dir(helpers::root())
        .args(["bench", "adapt", "--repeats", "1", "--scenario", "windy"])
        .output()
        .expect("running metafly");
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        stdout.contains("K = 5 inner steps of 720 rollout pairs"),
        "{stdout}"
    );
    assert!(
        stdout.contains("budget (issue 6): 10 s for K = 5"),
        "{stdout}"
    );
}
