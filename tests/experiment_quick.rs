//! Runs one `--quick` experiment through the real binary: Fig. 9/10 (PCA of
//! visited states), with no expert file so that it also trains its own;
//! `experiment replot` on shipped CSV files; `experiment identify` and
//! `experiment adapt-guard`; `experiment fig4` (CartPole) and its refusal
//! of zero seeds.

use crate::helpers::{self, shared};

#[test]
fn quick_fig9_writes_its_figures_and_passes_its_check() {
    let _machine = shared();
    let dir = helpers::tempdir();
    let out = dir.path().join("results");
    let missing = dir.path().join("absent.json");
    let o = helpers::metafly()
        .args(["experiment", "fig9", "--quick", "--out"])
        .arg(&out)
        .arg("--expert")
        .arg(&missing)
        .arg("--policy")
        .arg(&missing)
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
        stdout.contains("[ok] the well-trained policy flies better"),
        "{stdout}"
    );
    assert!(stderr.contains("training a PPO expert"), "{stderr}");
    for f in ["fig9_good_pca.png", "fig10_poor_pca.png"] {
        let bytes = std::fs::read(out.join(f)).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{f}");
    }
    let csv = std::fs::read_to_string(out.join("fig9_pca.csv")).unwrap();
    assert!(csv.starts_with("policy,pc1,pc2,a_rear,a_front\n"));
    assert!(csv.lines().filter(|l| l.starts_with("good,")).count() > 50);
    assert!(csv.lines().filter(|l| l.starts_with("poor,")).count() > 10);
    assert!(out.join("expert-trained.json").exists());
}

/// `metafly experiment replot` draws a figure from shipped CSV files alone
/// (no training), skips figures whose CSVs are absent, and names the file
/// when one is malformed.
#[test]
fn replot_draws_from_the_shipped_csvs_and_names_a_bad_file() {
    let dir = helpers::tempdir();
    let out = dir.path().join("results");
    std::fs::create_dir_all(&out).unwrap();
    for f in ["fig13_steps.csv", "fig13_runs.csv"] {
        std::fs::copy(helpers::root().join("docs/results").join(f), out.join(f)).unwrap();
    }
    let o = helpers::metafly()
        .args(["experiment", "replot", "--out"])
        .arg(&out)
        .output()
        .expect("running metafly");
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(stdout.contains("fig13_steps.png"), "{stdout}");
    assert!(stdout.contains("skipped adapt.png"), "{stdout}");
    let png = std::fs::read(out.join("fig13_steps.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");

    std::fs::write(out.join("fig13_runs.csv"), "label,seed\nx,1\n").unwrap();
    let o = helpers::metafly()
        .args(["experiment", "replot", "--out"])
        .arg(&out)
        .output()
        .expect("running metafly");
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(stderr.contains("fig13_runs.csv"), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
}

/// Runs `metafly experiment NAME --quick` into a fresh directory, checks
/// it succeeded and printed `ok_line`, and returns `csv`'s header and rows.
fn quick_csv(name: &str, ok_line: &str, csv: &str) -> (Vec<String>, Vec<Vec<String>>) {
    let dir = helpers::tempdir();
    let o = helpers::metafly()
        .args(["experiment", name, "--quick", "--out"])
        .arg(dir.path())
        .output()
        .expect("running metafly");
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(stdout.contains(ok_line), "{stdout}");
    let text = std::fs::read_to_string(dir.path().join(csv)).unwrap();
    let split = |l: &str| l.split(',').map(String::from).collect::<Vec<_>>();
    let mut lines = text.lines();
    let header = split(lines.next().unwrap());
    (header, lines.map(split).collect())
}

/// `metafly experiment fig4 --quick` through the binary: its checks pass,
/// the CSV has a row per seed × learner × epoch with its provenance, the
/// figure is drawn, and `replot` redraws it from the CSV alone.
#[test]
fn quick_fig4_learns_cartpole_and_replots_from_its_csv() {
    let _machine = shared();
    let (header, rows) = quick_csv("fig4", "[ok] GAIL learns", "fig4.csv");
    assert_eq!(
        header.join(","),
        "learner,seed,epoch,env_steps,train_return,eval_return,eval_min,eval_episodes,expert_return,demo_pairs,epoch_steps,config_hash,code_revision"
    );
    // 2 seeds × 3 learners × (60 epochs + the start).
    assert_eq!(rows.len(), 2 * 3 * 61);
    for l in ["DQN", "GAIL", "BC"] {
        let last = rows.iter().rfind(|r| r[0] == l && r[1] == "2").unwrap();
        assert_eq!(last[2], "60");
        assert_eq!(cell(&header, last, "demo_pairs"), 30.0);
        let steps = cell(&header, last, "env_steps");
        assert_eq!(steps, if l == "BC" { 0.0 } else { 60.0 * 512.0 }, "{l}");
        assert!(!last[12].is_empty());
    }

    let dir = helpers::tempdir();
    std::fs::write(
        dir.path().join("fig4.csv"),
        std::iter::once(header.join(","))
            .chain(rows.iter().map(|r| r.join(",")))
            .collect::<Vec<_>>()
            .join("\n")
            + "\n",
    )
    .unwrap();
    let o = helpers::metafly()
        .args(["experiment", "replot", "--out"])
        .arg(dir.path())
        .output()
        .expect("running metafly");
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{stdout}");
    assert!(stdout.contains("fig4.png"), "{stdout}");
    let png = std::fs::read(dir.path().join("fig4.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
}

/// Zero seeds is refused before anything runs, naming the option.
#[test]
fn fig4_refuses_zero_seeds() {
    let dir = helpers::tempdir();
    let out = dir.path().join("results");
    let o = helpers::metafly()
        .args(["experiment", "fig4", "--seeds", "0", "--out"])
        .arg(&out)
        .output()
        .expect("running metafly");
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(stderr.contains("--seeds must be at least 1"), "{stderr}");
    assert!(!out.exists());
}

/// The value of column `name` in `row` under `header`.
fn cell(header: &[String], row: &[String], name: &str) -> f64 {
    let i = header.iter().position(|h| h == name).unwrap();
    row[i].parse().unwrap()
}

/// `metafly experiment identify --quick` through the binary: the shipped
/// meta-policy's flight identifies the heavy drone, and AUTO on the
/// identified model and the guarded policy are reported beside AUTO on the
/// true and on the nominal dynamics; `eval --policy auto-nominal` is the
/// nominal column's controller.
#[test]
fn quick_identify_learns_the_heavy_drone_from_the_policys_flight() {
    let _machine = shared();
    let (header, rows) = quick_csv(
        "identify",
        "[ok] heavy: 60 s of flight identify",
        "identify.csv",
    );
    assert_eq!(rows.len(), 2, "12 s and 60 s of flight");
    for r in &rows {
        assert_eq!(r[0], "heavy");
        let id = cell(&header, r, "id_thrust0_per_mass");
        assert!((id - 1.0 / 1.3).abs() < 0.02, "{id}");
    }
    // The nominal column is what `eval --policy auto-nominal` flies.
    let nominal = helpers::metafly()
        .args(["eval", "--policy", "auto-nominal", "--scenario", "heavy"])
        .args(["--episodes", "20", "--seed", "1000", "--json"])
        .output()
        .expect("running metafly");
    let v: serde_json::Value = serde_json::from_slice(&nominal.stdout).unwrap();
    let csv_mean = cell(&header, &rows[0], "auto_nominal_mean_return");
    assert!((v["mean_return"].as_f64().unwrap() - csv_mean).abs() < 1e-3);
    assert_eq!(v["policy"], "auto-nominal");
}

/// `metafly experiment adapt-guard --quick` through the binary: the
/// meta-policy adapted on heavy, the vehicle identified from the same
/// flight, and the guarded file scored beside AUTO, the unadapted policy and
/// the adapted network alone.
#[test]
fn quick_adapt_guard_identifies_and_guards_the_adapted_policy() {
    let _machine = shared();
    let (header, rows) = quick_csv(
        "adapt-guard",
        "[ok] heavy: after K = 5, adapted + guard fails",
        "adapt_guard.csv",
    );
    let ks: Vec<f64> = rows
        .iter()
        .map(|r| cell(&header, r, "inner_steps"))
        .collect();
    assert_eq!(ks, [1.0, 3.0, 5.0]);
    let row = &rows[2];
    // Heavy's thrust per unit mass is 1/1.3 (nominal 1). The meta-policy
    // hovers steadily, which leaves the fit free to trade a few percent of
    // thrust scale against a small vertical force (docs/adaptation.md):
    // within 6 % of the truth, far from the nominal 30 % off.
    assert!((cell(&header, row, "id_thrust0_per_mass") * 1.3 - 1.0).abs() < 0.06);
    for c in ["auto", "policy", "adapted", "adapted_guarded"] {
        let f = cell(&header, row, &format!("{c}_failure_rate"));
        assert!((0.0..=1.0).contains(&f), "{c}: {f}");
    }
    assert!(cell(&header, row, "guarded_planner_share") > 0.0);
    assert_eq!(cell(&header, row, "first_eval_seed"), 1000.0);
}
