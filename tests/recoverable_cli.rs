//! Integration test of the recoverability labels through the real binary:
//! `metafly experiment recoverable` writes a labels CSV, `metafly eval
//! --json` reads it for `excess_failure_rate`, and bad labels files are
//! refused naming the file.

use crate::helpers::{self, metafly, root, shared};

fn run(args: &[&str], dir: &std::path::Path) -> std::process::Output {
    metafly().current_dir(dir).args(args).output().unwrap()
}

fn ok(out: &std::process::Output) -> String {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

#[test]
fn labels_are_written_and_eval_reports_the_excess() {
    let _machine = shared();
    let dir = helpers::tempdir();
    let out_dir = dir.path().join("results");
    // Seeds 1038–1040 of default: 1038 and 1040 AUTO survives, 1039 is a
    // throw no search has saved; a small budget keeps this quick.
    let stdout = ok(&run(
        &[
            "experiment",
            "recoverable",
            "--scenario",
            "default",
            "--episodes",
            "3",
            "--seed",
            "1038",
            "--restarts",
            "1",
            "--iterations",
            "2",
            "--samples",
            "16",
            "--elites",
            "4",
            "--out",
            out_dir.to_str().unwrap(),
        ],
        &root(),
    ));
    assert!(stdout.contains("unsurvivable seeds [1039]"), "{stdout}");
    assert!(stdout.contains("step_cap="), "{stdout}");
    let csv_path = out_dir.join("recoverable_default.csv");
    let csv = std::fs::read_to_string(&csv_path).unwrap();
    assert!(csv.starts_with("# scenario: default\n"), "{csv}");
    assert!(csv.contains("\n1038,true,auto,"), "{csv}");
    assert!(csv.contains("\n1039,false,exhausted,"), "{csv}");
    assert!(csv.contains("# code_revision: "), "{csv}");

    // AUTO on the same seeds: it fails only 1039, which is unsurvivable,
    // so no failure is in excess.
    let labels = csv_path.to_str().unwrap();
    let v: serde_json::Value = serde_json::from_str(&ok(&run(
        &[
            "eval",
            "--json",
            "--policy",
            "auto",
            "--episodes",
            "3",
            "--seed",
            "1038",
            "--labels",
            labels,
        ],
        &root(),
    )))
    .unwrap();
    assert_eq!(v["failed_seeds"], serde_json::json!([1039]), "{v}");
    assert_eq!(v["failure_rate"].as_f64().unwrap(), 1.0 / 3.0, "{v}");
    assert_eq!(v["excess_failure_rate"].as_f64(), Some(0.0), "{v}");
    assert_eq!(v["labelled_episodes"], 3, "{v}");
    assert_eq!(v["unsurvivable_seeds"], serde_json::json!([1039]), "{v}");
    assert_eq!(v["label_bugs"], serde_json::json!([]), "{v}");

    // The PPO expert: its failures on 1038 and 1040 (if any) are excess;
    // a seed past the labels is noted and left out.
    let out = run(
        &[
            "eval",
            "--json",
            "--policy",
            "policies/expert.json",
            "--episodes",
            "4",
            "--seed",
            "1038",
            "--labels",
            labels,
        ],
        &root(),
    );
    let v: serde_json::Value = serde_json::from_str(&ok(&out)).unwrap();
    assert_eq!(v["labelled_episodes"], 3, "{v}");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("1 of 4 evaluated seeds have no label"),
        "{stderr}"
    );
    let failed: Vec<u64> = serde_json::from_value(v["failed_seeds"].clone()).unwrap();
    let excess = failed.iter().filter(|s| [1038, 1040].contains(*s)).count();
    assert_eq!(
        v["excess_failures"].as_u64().unwrap() as usize,
        excess,
        "{v}"
    );
}

#[test]
fn eval_without_labels_says_so_and_bad_labels_are_refused() {
    let dir = helpers::tempdir();
    // No docs/results here: the excess keys are null and stderr says why.
    let out = run(
        &[
            "eval",
            "--json",
            "--policy",
            "auto",
            "--episodes",
            "2",
            "--scenario",
            root().join("sitl/scenarios/heavy.toml").to_str().unwrap(),
        ],
        dir.path(),
    );
    let v: serde_json::Value = serde_json::from_str(&ok(&out)).unwrap();
    assert!(v["excess_failure_rate"].is_null(), "{v}");
    assert!(v["mean_return"].is_number(), "{v}");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("no recoverability labels"), "{stderr}");

    let bad = dir.path().join("bad.csv");
    std::fs::write(&bad, "# scenario: default\nseed,label\n1,yes\n").unwrap();
    let missing = dir.path().join("missing.csv");
    let other = dir.path().join("other.csv");
    std::fs::write(
        &other,
        "# scenario: windy\nseed,survivable,proof,sim_steps,best_steps,floor_clearance_px,box_clearance_px\n",
    )
    .unwrap();
    for (file, want) in [
        (&bad, "header"),
        (&missing, "missing.csv"),
        (&other, "windy"),
    ] {
        let out = run(
            &[
                "eval",
                "--policy",
                "auto",
                "--episodes",
                "1",
                "--labels",
                file.to_str().unwrap(),
            ],
            &root(),
        );
        assert!(!out.status.success());
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            stderr.contains(file.file_name().unwrap().to_str().unwrap()) && stderr.contains(want),
            "{stderr}"
        );
        assert!(!stderr.contains("panicked"), "{stderr}");
    }
}
