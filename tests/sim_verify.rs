//! Runs the real `metafly sim verify` binary on the shipped reference files
//! and on corrupted copies.

use std::path::Path;

use crate::helpers::{fixture, metafly, read_gz, root};

fn verify(path: &Path) -> (bool, String, String) {
    let out = metafly()
        .args(["sim", "verify", "--reference"])
        .arg(path)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn verifies_both_reference_files() {
    for (name, n) in [("trajectories.jsonl.gz", 20), ("expert_demos.jsonl.gz", 20)] {
        let (ok, stdout, stderr) = verify(&fixture(name));
        assert!(ok, "{name}: {stdout}{stderr}");
        let last = stdout.trim_end().lines().last().unwrap();
        assert_eq!(last, format!("verified {n}/{n} episodes"));
        assert!(stdout.contains("position [px]") && stdout.contains("reward"));
    }
}

#[test]
fn verifies_the_shared_originals_when_present() {
    // A developer checkout has ../shared; a user's clone does not.
    let shared = root().join("../shared/reference/drone2d");
    for name in ["trajectories.jsonl", "expert_demos.jsonl"] {
        let p = shared.join(name);
        if p.exists() {
            let (ok, stdout, _) = verify(&p);
            assert!(ok, "{stdout}");
        }
    }
}

#[test]
fn a_perturbed_file_fails_verification() {
    let text = read_gz(&fixture("trajectories.jsonl.gz"));
    let first = text.lines().next().unwrap();
    // Move the recorded reward of step 0 (seed 0) by 1e-6, ten times the bound.
    let bad = first.replacen("4.4287491391451175", "4.4287501391451175", 1);
    assert_ne!(bad, first);
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad.jsonl");
    std::fs::write(&p, format!("{bad}\n")).unwrap();
    let (ok, stdout, _) = verify(&p);
    assert!(!ok);
    assert!(
        stdout.trim_end().ends_with("verified 0/1 episodes"),
        "{stdout}"
    );
}

#[test]
fn malformed_and_missing_files_get_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let text = read_gz(&fixture("expert_demos.jsonl.gz"));
    let first = text.lines().next().unwrap();
    let p = dir.path().join("truncated.jsonl");
    std::fs::write(&p, format!("{first}\n{}", &first[..1000])).unwrap();
    let (ok, _, stderr) = verify(&p);
    assert!(!ok);
    assert!(stderr.contains("truncated.jsonl:2:"), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");

    let (ok, _, stderr) = verify(&dir.path().join("nope.jsonl"));
    assert!(!ok && stderr.contains("nope.jsonl"), "{stderr}");
}
