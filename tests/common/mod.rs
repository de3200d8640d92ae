//! Shared helpers for the integration tests: the real binary, fixtures and
//! the pinned pymavlink virtual environment.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;

/// The project root.
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A command running the real `metafly` binary.
pub fn metafly() -> Command {
    Command::new(env!("CARGO_BIN_EXE_metafly"))
}

/// A shipped test fixture.
pub fn fixture(name: &str) -> PathBuf {
    root().join("tests/fixtures").join(name)
}

/// The venv's Python with the pinned pymavlink, created on first use (a
/// fresh clone has none; CI creates it up front). Creation is serialised
/// across test processes with a lock directory.
pub fn python() -> PathBuf {
    let venv = root().join(".venv");
    let py = venv.join("bin/python");
    let stamp = venv.join(".metafly-ready");
    if stamp.exists() {
        return py;
    }
    let lock = root().join(".venv.lock");
    loop {
        match std::fs::create_dir(&lock) {
            Ok(()) => break,
            Err(_) => {
                if stamp.exists() {
                    return py;
                }
                std::thread::sleep(std::time::Duration::from_millis(200));
            }
        }
    }
    let result = (|| {
        if !stamp.exists() {
            run(Command::new("python3").args(["-m", "venv"]).arg(&venv))?;
            run(Command::new(&py)
                .args(["-m", "pip", "install", "-q", "-r"])
                .arg(root().join("sitl/requirements.txt")))?;
            std::fs::write(&stamp, b"ok").map_err(|e| e.to_string())?;
        }
        Ok::<(), String>(())
    })();
    let _ = std::fs::remove_dir(&lock);
    if let Err(e) = result {
        panic!(
            "could not set up the pymavlink venv in {}: {e}",
            venv.display()
        );
    }
    py
}

/// Runs `cmd` to its end; a failure carries its status and output.
pub fn run(cmd: &mut Command) -> Result<(), String> {
    let out = cmd.output().map_err(|e| format!("{cmd:?}: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "{cmd:?} failed ({}):\n{}{}",
            out.status,
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ))
    }
}

/// A free UDP port on 127.0.0.1 (bound then released).
pub fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A temporary directory for a test's files.
pub fn tempdir() -> tempfile::TempDir {
    tempfile::tempdir().unwrap()
}

/// Reads a file to a string, with the path in the panic message.
pub fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}
