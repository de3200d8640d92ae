//! Runs the Python package's pytest suite (`python/tests`) so that the
//! README's `cargo test --release` covers the bindings too.
//!
//! On first use it creates `.venv-python` with the pinned test requirements
//! (`python/requirements-test.txt`: maturin, numpy, gymnasium, ray,
//! pytest); every run then rebuilds and reinstalls the package from this
//! checkout (`pip install --no-build-isolation ./python`, the README's
//! install command without the isolated build environment), so the tests
//! always see the current sources. The wheel is built in its own target
//! directory (`target/python-pkg`): the outer `cargo test` may still hold
//! the lock of the main one. pytest's "no tests collected" (exit 5) fails
//! like any other failure.

use std::path::{Path, PathBuf};
use std::process::Command;

use crate::helpers::{root, run, set_up_once, shared};

/// The venv's python, with the pinned requirements installed (set up under
/// a lock directory; redone when the requirements file changes).
fn venv_python() -> PathBuf {
    let venv = root().join(".venv-python");
    let py = venv.join("bin/python");
    let reqs = root().join("python/requirements-test.txt");
    let want = std::fs::read(&reqs).expect("python/requirements-test.txt");
    let stamp = venv.join(".metafly-ready");
    set_up_once(
        &root().join(".venv-python.lock"),
        || std::fs::read(&stamp).is_ok_and(|s| s == want),
        || {
            if !py.exists() {
                run(Command::new("python3").args(["-m", "venv"]).arg(&venv))?;
            }
            run(Command::new(&py)
                .args(["-m", "pip", "install", "-q", "-r"])
                .arg(&reqs))?;
            std::fs::write(&stamp, &want).map_err(|e| e.to_string())
        },
    )
    .unwrap_or_else(|e| {
        panic!(
            "could not set up the Python test venv in {}: {e}",
            venv.display()
        )
    });
    py
}

fn install_package(py: &Path) {
    let target = root().join("target/python-pkg");
    // The build backend runs `maturin` from the venv.
    let bin = py.parent().expect("the venv's bin directory");
    let path = std::env::join_paths(std::iter::once(bin.to_path_buf()).chain(
        std::env::split_paths(&std::env::var_os("PATH").unwrap_or_default()),
    ))
    .expect("PATH");
    if let Err(e) = run(Command::new(py)
        .args([
            "-m",
            "pip",
            "install",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            "--force-reinstall",
        ])
        .arg(root().join("python"))
        .env("CARGO_TARGET_DIR", &target)
        .env("PATH", path)
        .current_dir(root()))
    {
        panic!("building and installing ./python failed: {e}");
    }
}

#[test]
fn the_python_package_test_suite_passes() {
    let _machine = shared();
    let py = venv_python();
    install_package(&py);
    let out = Command::new(&py)
        .args([
            "-m",
            "pytest",
            "-q",
            "-p",
            "no:cacheprovider",
            "python/tests",
        ])
        .env("METAFLY_BIN", env!("CARGO_BIN_EXE_metafly"))
        .env("METAFLY_ROOT", root())
        .current_dir(root())
        .output()
        .unwrap();
    let all = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    match out.status.code() {
        Some(0) => {}
        Some(5) => panic!("pytest collected no tests:\n{all}"),
        _ => panic!("pytest failed ({}):\n{all}", out.status),
    }
    let last = all
        .lines()
        .rev()
        .find(|l| l.contains(" passed"))
        .unwrap_or_else(|| panic!("no pytest summary line:\n{all}"));
    assert!(
        !last.contains("skipped"),
        "tests were skipped (every test must run here): {last}\n{all}"
    );
    eprintln!("python/tests: {last}");
}
