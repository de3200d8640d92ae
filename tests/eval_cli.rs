//! Integration test of `metafly eval` and `metafly demos` through the real
//! binary: the JSON keys the issues name, the shipped policies and the
//! model-based expert scored on the same episodes, and clear refusals of
//! bad files and flags.

use crate::helpers::{self, metafly, root, shared};

fn eval_json(args: &[&str]) -> serde_json::Value {
    let out = metafly()
        .current_dir(root())
        .args(["eval", "--json"])
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn eval_reports_the_named_keys_for_files_and_for_auto() {
    let _machine = shared();
    for policy in ["policies/expert.json", "policies/meta.json", "auto"] {
        let v = eval_json(&["--policy", policy, "--episodes", "12", "--seed", "1000"]);
        for key in [
            "episodes",
            "mean_return",
            "median_return",
            "failure_rate",
            "mean_length",
            "arrival_rate",
            "mean_final_distance_m",
        ] {
            assert!(v[key].is_number(), "{policy}: {key} missing in {v}");
        }
        assert_eq!(v["episodes"], 12);
        for rate in ["failure_rate", "arrival_rate"] {
            let r = v[rate].as_f64().unwrap();
            assert!((0.0..=1.0).contains(&r), "{policy}: {rate} = {r}");
        }
        let failed = v["failed_seeds"].as_array().unwrap();
        let rate = v["failure_rate"].as_f64().unwrap();
        assert_eq!(failed.len() as f64, (rate * 12.0).round(), "{v}");
        // Every one of these flies far better than hovering (268).
        assert!(v["mean_return"].as_f64().unwrap() > 6000.0, "{policy}: {v}");
    }
    // AUTO knows the true dynamics of whichever scenario it flies.
    let heavy = eval_json(&["--policy", "auto", "--scenario", "heavy", "--episodes", "6"]);
    assert!(heavy["mean_return"].as_f64().unwrap() > 7000.0, "{heavy}");
}

#[test]
fn auto_demos_are_written_and_read_back() {
    let _machine = shared();
    let dir = helpers::tempdir();
    let out = dir.path().join("auto.jsonl");
    let st = metafly()
        .current_dir(root())
        .args([
            "demos",
            "--expert",
            "auto",
            "--scenario",
            "windy",
            "--pairs",
            "600",
        ])
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let d = metafly::learn::demos::read(&out).unwrap();
    assert_eq!(d.pairs.len(), 600);
    assert!(
        d.header.source.starts_with("auto on scenario windy"),
        "{:?}",
        d.header
    );
}

#[test]
fn bad_policy_files_and_flags_are_refused_clearly() {
    let dir = helpers::tempdir();
    let corrupt = dir.path().join("corrupt.json");
    std::fs::write(
        &corrupt,
        b"{\"format\": \"metafly-policy/1\", \"weights\": [",
    )
    .unwrap();
    let cases: [(Vec<String>, &str); 3] = [
        (
            vec!["--policy".into(), "no/such/file.json".into()],
            "no/such/file.json",
        ),
        (
            vec!["--policy".into(), corrupt.display().to_string()],
            "corrupt.json",
        ),
        (
            vec![
                "--policy".into(),
                "auto".into(),
                "--episodes".into(),
                "0".into(),
            ],
            "--episodes",
        ),
    ];
    for (args, needle) in cases {
        let out = metafly()
            .current_dir(root())
            .arg("eval")
            .args(&args)
            .output()
            .unwrap();
        assert!(!out.status.success(), "{args:?} should fail");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(needle), "{args:?}: {err}");
        assert!(!err.contains("panicked"), "{args:?}: {err}");
    }
}

/// Each cause of an error chain is printed once (a thiserror `source` that
/// the message also repeated showed twice under anyhow's `{:#}`), and so is
/// the file it is about.
#[test]
fn error_chains_print_each_cause_once() {
    let dir = helpers::tempdir();
    let bad = dir.path().join("bad.json");
    std::fs::write(&bad, b"{bad").unwrap();
    let policy = root().join("policies/expert.json");
    let policy = policy.to_str().unwrap();
    let missing = dir.path().join("missing.json");
    let missing = missing.to_str().unwrap();
    let tlog = dir.path().join("no/such/dir/x.tlog");
    // A label longer than DNS allows (63): the resolver refuses it without
    // sending a query, so the test stays off the network.
    let host = format!("{}.test", "a".repeat(70));
    let connect = format!("udpout:{host}:14540");
    let cases: Vec<(Vec<&str>, &str, &str)> = vec![
        (
            vec!["fly", "--policy", missing],
            missing,
            "No such file or directory",
        ),
        (
            vec!["eval", "--policy", missing],
            missing,
            "No such file or directory",
        ),
        (
            vec!["fly", "--policy", bad.to_str().unwrap()],
            "bad.json",
            "not valid JSON",
        ),
        (
            vec![
                "fly",
                "--policy",
                policy,
                "--connect",
                &connect,
                "--timeout",
                "1",
            ],
            &host,
            "cannot resolve",
        ),
        (
            vec![
                "fly",
                "--policy",
                policy,
                "--tlog",
                tlog.to_str().unwrap(),
                "--timeout",
                "1",
            ],
            "x.tlog",
            "No such file or directory",
        ),
    ];
    for (args, subject, cause) in cases {
        let out = metafly().current_dir(root()).args(&args).output().unwrap();
        assert!(!out.status.success(), "{args:?} should fail");
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(err.matches(subject).count(), 1, "{args:?}: {err}");
        assert_eq!(err.matches(cause).count(), 1, "{args:?}: {err}");
        assert!(!err.contains("panicked"), "{args:?}: {err}");
    }
}

/// `eval --guard`: the guarded policy flies the same episodes with AUTO's
/// planner on the model flying its recoveries (seed 1045 of heavy is a
/// throw the meta-policy crashes alone and survives guarded); a guard on a
/// randomized scenario, on AUTO itself or on an unknown scenario is refused
/// by `eval` and `fly` alike, before anything flies.
#[test]
fn a_guard_saves_a_throw_and_bad_guards_are_refused() {
    let _machine = shared();
    let args = ["--scenario", "heavy", "--episodes", "1", "--seed", "1045"];
    let mut alone = vec!["--policy", "policies/meta.json"];
    alone.extend_from_slice(&args);
    let a = eval_json(&alone);
    let mut guarded = alone.clone();
    guarded.extend_from_slice(&["--guard", "heavy"]);
    let g = eval_json(&guarded);
    assert_eq!(a["failed_seeds"], serde_json::json!([1045]), "{a}");
    assert_eq!(g["failed_seeds"], serde_json::json!([]), "{g}");
    assert_eq!(g["guard"], "heavy");
    assert!(a["guard"].is_null(), "{a}");

    for (cmd, guard, policy, needle) in [
        ("eval", "randomized", "policies/meta.json", "one vehicle"),
        ("eval", "heavy", "auto", "guards a policy file"),
        (
            "eval",
            "no-such-scenario",
            "policies/meta.json",
            "no-such-scenario",
        ),
        ("fly", "randomized", "policies/meta.json", "one vehicle"),
    ] {
        let out = metafly()
            .current_dir(root())
            .args([cmd, "--policy", policy, "--guard", guard])
            .args(
                ["--connect", "udpout:127.0.0.1:9"]
                    .iter()
                    .filter(|_| cmd == "fly"),
            )
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{cmd} --guard {guard}: {err}");
        assert!(
            err.contains("--guard") || cmd == "eval" && guard == "heavy",
            "{err}"
        );
        assert!(err.contains(needle), "{cmd} --guard {guard}: {err}");
        assert!(!err.contains("panicked"), "{err}");
    }
}

/// A file `metafly adapt` guarded flies guarded in `eval` (as in `fly`),
/// alone with `--no-guard`; `--guard` and `--no-guard` together are refused.
#[test]
fn an_adapted_file_flies_with_its_guard_unless_told_not_to() {
    let _machine = shared();
    let dir = helpers::tempdir();
    let demos = dir.path().join("heavy.jsonl");
    let adapted = dir.path().join("adapted.json");
    let run = |args: &[&str]| {
        let out = metafly().current_dir(root()).args(args).output().unwrap();
        assert!(
            out.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        out
    };
    let d = demos.to_str().unwrap();
    run(&[
        "demos",
        "--expert",
        "auto",
        "--scenario",
        "heavy",
        "--pairs",
        "1500",
        "--seed",
        "700000",
        "--out",
        d,
    ]);
    let out = run(&[
        "adapt",
        "--offline",
        "--scenario",
        "heavy",
        "--policy",
        "policies/meta.json",
        "--demos",
        d,
        "--steps",
        "2",
        "--flight-seconds-per-step",
        "10",
        "--eval-flights",
        "2",
        "--out",
        adapted.to_str().unwrap(),
        "--json",
        "-q",
    ]);
    let s: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(s["guard"]["dynamics"]["motor_gain"].is_array(), "{s}");
    let p = adapted.to_str().unwrap();
    let base = [
        "--policy",
        p,
        "--scenario",
        "heavy",
        "--episodes",
        "3",
        "--seed",
        "1009",
    ];
    assert_eq!(eval_json(&base)["guard"], "policy file");
    let mut alone = base.to_vec();
    alone.push("--no-guard");
    assert!(eval_json(&alone)["guard"].is_null());
    let mut both = alone.clone();
    both.extend_from_slice(&["--guard", "heavy"]);
    let out = metafly()
        .current_dir(root())
        .arg("eval")
        .args(&both)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--no-guard"));
}
