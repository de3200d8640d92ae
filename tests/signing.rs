//! MAVLink 2 signing end to end over UDP on 127.0.0.1: `metafly fly`
//! against `sitl/pymavlink_sim.py` signing with pymavlink's own
//! implementation (the same passphrase flies; a wrong key is refused by
//! either side), and against `metafly sitl` (a signing vehicle refuses an
//! unsigned companion; the persisted timestamp only moves forward), and
//! `record` / `adapt` signing against pymavlink.

use std::time::Duration;

use crate::helpers::*;

fn key_file(dir: &tempfile::TempDir, name: &str, fill: u8) -> String {
    let p = dir.path().join(name);
    let key: Vec<u8> = (0..32u8).map(|i| i.wrapping_mul(37) ^ fill).collect();
    std::fs::write(&p, key).unwrap();
    p.display().to_string()
}

#[test]
fn the_same_passphrase_flies_against_pymavlink_signing() {
    let _machine = shared();
    let port = free_udp_port();
    let pass = "metafly signing interop";
    let mut sim = python_sim(&[
        "--connect",
        &format!("udpout:127.0.0.1:{port}"),
        "--lockstep",
        "--episodes",
        "1",
        "--seed",
        "1000",
        "--throw",
        "off",
        "--sign-passphrase",
        pass,
    ]);
    let mut fly = fly(&[
        "--connect",
        &format!("udpin:127.0.0.1:{port}"),
        "--lockstep",
        "--json",
        "--sign-passphrase",
        pass,
    ]);
    let status = fly.wait(LONG);
    assert!(status.success(), "{status}: {}", fly.stderr());
    assert!(fly.stderr().contains("signing on"), "{}", fly.stderr());
    assert_reached(&json_lines(&mut sim, 1, LONG)[0]);
    let s = last_json(&mut fly);
    let l = &s["link"];
    assert_eq!(s["episodes_flown"], 1, "{s}");
    // Every frame pymavlink sent was signed and verified.
    assert!(l["frames"].as_u64().unwrap() > 500, "{s}");
    assert_eq!(l["signed_frames"], l["frames"], "{s}");
    for k in ["unsigned", "bad_signature", "replayed"] {
        assert_eq!(l[k], 0, "{k}: {s}");
    }
    assert!(sim.wait(LONG).success());
    // And pymavlink verified every one of ours.
    assert!(
        sim.stderr().contains(" 0 bad signatures"),
        "{}",
        sim.stderr()
    );
}

#[test]
fn metafly_refuses_a_pymavlink_vehicle_with_another_key() {
    let _machine = exclusive();
    let dir = tempdir();
    let ours = key_file(&dir, "ours", 1);
    let theirs = key_file(&dir, "theirs", 2);
    let port = free_udp_port();
    let _sim = python_sim(&[
        "--connect",
        &format!("udpout:127.0.0.1:{port}"),
        "--sign-key",
        &theirs,
    ]);
    let mut fly = fly(&[
        "--connect",
        &format!("udpin:127.0.0.1:{port}"),
        "--timeout",
        "3",
        "--verbose",
        "--sign-key",
        &ours,
    ]);
    let status = fly.wait(LONG);
    let err = fly.stderr();
    assert_eq!(status.code(), Some(1), "{err}");
    assert!(err.contains("refused by signing: wrong signature"), "{err}");
    // Nothing of theirs counted as valid: the peer was never learned.
    assert!(err.contains(" 0 valid frames"), "{err}");
}

#[test]
fn pymavlink_refuses_metafly_with_another_key() {
    let _machine = exclusive();
    let dir = tempdir();
    let ours = key_file(&dir, "ours", 1);
    let theirs = key_file(&dir, "theirs", 2);
    let port = free_udp_port();
    let mut sim = python_sim(&[
        "--connect",
        &format!("udpin:127.0.0.1:{port}"),
        "--sign-key",
        &theirs,
    ]);
    // The sim sends nothing until it accepts a frame from a companion.
    std::thread::sleep(Duration::from_millis(500));
    let mut fly = fly(&[
        "--connect",
        &format!("udpout:127.0.0.1:{port}"),
        "--timeout",
        "3",
        "--sign-key",
        &ours,
    ]);
    let status = fly.wait(LONG);
    assert_eq!(status.code(), Some(1), "{}", fly.stderr());
    assert!(
        fly.stderr().contains("nothing received"),
        "{}",
        fly.stderr()
    );
    sim.signal("TERM");
    sim.wait(LONG);
    let err = sim.stderr();
    let n: u64 = err
        .split(" bad signatures")
        .next()
        .and_then(|s| s.rsplit(' ').next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no bad-signature count: {err}"));
    // Our 1 Hz heartbeats for 3 s, each refused.
    assert!(n >= 2, "{err}");
}

#[test]
fn a_signing_sitl_refuses_an_unsigned_companion() {
    let _machine = shared();
    let dir = tempdir();
    let key = key_file(&dir, "key", 7);
    let port = free_udp_port();
    let mut sitl = sitl(&[
        "--lockstep",
        "--connect",
        &format!("udpout:127.0.0.1:{port}"),
        "--duration",
        "6",
        "--sign-key",
        &key,
    ]);
    let mut fly = fly(&[
        "--connect",
        &format!("udpin:127.0.0.1:{port}"),
        "--lockstep",
        "--duration",
        "3",
        "--json",
    ]);
    let status = fly.wait(LONG);
    assert!(status.success(), "{status}: {}", fly.stderr());
    let s = last_json(&mut fly);
    // It heard the (signed) vehicle, but its unsigned requests were refused.
    assert!(s["link"]["signed_frames"].as_u64().unwrap() > 0, "{s}");
    assert_eq!(s["episodes_flown"], 0, "{s}");
    assert!(s["companion"]["commands"].as_u64().unwrap() > 0, "{s}");
    assert!(
        !fly.stderr().contains("vehicle: OFFBOARD ARMED"),
        "{}",
        fly.stderr()
    );
    assert_eq!(sitl.wait(LONG).code(), Some(0));
    let err = sitl.stderr();
    let done = err.lines().find(|l| l.starts_with("done:")).unwrap_or("");
    let unauth: u64 = done
        .rsplit("unauth ")
        .next()
        .and_then(|s| s.trim().parse().ok())
        .unwrap_or_else(|| panic!("no unauth count: {err}"));
    assert!(unauth > 0, "{err}");
    assert!(done.contains(" 0 controls"), "{done}");
}

#[test]
fn signed_fly_against_signed_sitl_and_the_timestamp_file_moves_forward() {
    let _machine = shared();
    let dir = tempdir();
    let key = key_file(&dir, "key", 9);
    let ts = dir.path().join("fly.timestamp");
    // A reservation far ahead of the clock (as after a clock that stepped
    // back): the next run must start above it.
    let ahead: u64 = 1 << 46;
    std::fs::write(&ts, format!("{ahead}\n")).unwrap();
    let port = free_udp_port();
    let mut sitl = sitl(&[
        "--lockstep",
        "--episodes",
        "1",
        "--seed",
        "1000",
        "--connect",
        &format!("udpout:127.0.0.1:{port}"),
        "--sign-key",
        &key,
    ]);
    let mut fly = fly(&[
        "--connect",
        &format!("udpin:127.0.0.1:{port}"),
        "--lockstep",
        "--json",
        "--sign-key",
        &key,
        "--sign-timestamp-file",
        ts.to_str().unwrap(),
    ]);
    let status = fly.wait(LONG);
    assert!(status.success(), "{status}: {}", fly.stderr());
    let s = last_json(&mut fly);
    assert_eq!(s["episodes_flown"], 1, "{s}");
    assert_eq!(s["link"]["signed_frames"], s["link"]["frames"], "{s}");
    assert_eq!(s["link"]["bad_signature"], 0, "{s}");
    let ep = &json_lines(&mut sitl, 1, LONG)[0];
    assert_eq!(ep["reason"], "time_limit", "{ep}");
    assert!(sitl.wait(LONG).success());
    let err = sitl.stderr();
    assert!(err.contains("unauth 0"), "{err}");
    let after: u64 = std::fs::read_to_string(&ts)
        .unwrap()
        .trim()
        .parse()
        .unwrap();
    // One timestamp per frame sent, all above the stored one.
    let sent = s["frames_sent"].as_u64().unwrap();
    assert!(after >= ahead + sent, "{after} vs {ahead} + {sent}");
}

#[test]
fn record_and_adapt_sign_against_pymavlink_signing() {
    let _machine = exclusive();
    let dir = tempdir();
    let pass = "metafly record and adapt";
    // record: the vehicle's AUTO flies, every frame both ways signed.
    let out = dir.path().join("signed.jsonl");
    let port = free_udp_port();
    let mut rec = record(&[
        "--connect",
        &format!("udpin:127.0.0.1:{port}"),
        "--out",
        out.to_str().unwrap(),
        "--pairs",
        "120",
        "--json",
        "-q",
        "--sign-passphrase",
        pass,
    ]);
    let mut sim = python_sim(&[
        "--connect",
        &format!("udpout:127.0.0.1:{port}"),
        "--episodes",
        "1",
        "--seed",
        "1005",
        "--sign-passphrase",
        pass,
    ]);
    let status = rec.wait(LONG);
    assert!(status.success(), "{status}: {}", rec.stderr());
    let s = last_json(&mut rec);
    assert_eq!(s["pairs"], 120, "{s}");
    assert_eq!(s["link"]["signed_frames"], s["link"]["frames"], "{s}");
    assert_eq!(s["link"]["unsigned"], 0, "{s}");
    assert_eq!(metafly::learn::demos::read(&out).unwrap().pairs.len(), 120);
    assert!(sim.wait(LONG).success(), "{}", sim.stderr());
    // adapt with a wrong key hears nothing it accepts: it gives up, keeps
    // the input and writes nothing.
    let port = free_udp_port();
    let adapted = dir.path().join("adapted.json");
    let _sim = python_sim(&[
        "--connect",
        &format!("udpout:127.0.0.1:{port}"),
        "--lockstep",
        "--sign-passphrase",
        pass,
    ]);
    let mut ad = adapt(&[
        "--connect",
        &format!("udpin:127.0.0.1:{port}"),
        "--lockstep",
        "--steps",
        "1",
        "--timeout",
        "3",
        "-q",
        "--policy",
        root().join("policies/meta.json").to_str().unwrap(),
        "--demos",
        out.to_str().unwrap(),
        "--out",
        adapted.to_str().unwrap(),
        "--sign-passphrase",
        "another passphrase",
    ]);
    let status = ad.wait(LONG);
    let err = ad.stderr();
    assert!(!status.success(), "{err}");
    // The vehicle's frames arrived and every one was refused.
    assert!(err.contains(" 0 valid frames"), "{err}");
    assert!(!adapted.exists());
}
