//! Runs one `--quick` experiment through the real binary: Fig. 9/10 (PCA of
//! visited states), with no expert file so that it also trains its own;
//! and `experiment replot` on shipped CSV files.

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
