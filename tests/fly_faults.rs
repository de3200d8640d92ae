//! `metafly fly` under bad input and faults, against `sitl/pymavlink_sim.py`
//! over UDP on 127.0.0.1: hostile traffic injected at the companion is
//! counted and never applied; a link loss stops the setpoints, the vehicle
//! falls back to AUTO and the pair recovers; a corrupt policy file or a
//! silent vehicle give clear errors.

use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::helpers::*;
use metafly::mav::codec::{Decoder, Encoder, Version};
use metafly::mav::proto::{CompanionMsg, Mode, VehicleMsg, CMD_DO_SET_MODE};

fn frame(enc: &mut Encoder, msg: &VehicleMsg) -> Vec<u8> {
    let mut b = Vec::new();
    enc.encode_unchecked(msg, &mut b).unwrap();
    b
}

/// One round of hostile datagrams.
fn hostile_round(k: u32) -> Vec<Vec<u8>> {
    let mut impostor = Encoder::new(1, 1);
    let mut impostor_v1 = Encoder::with_version(1, 1, Version::V1);
    let mut stranger = Encoder::new(42, 1);
    let mut stranger_v1 = Encoder::with_version(42, 1, Version::V1);
    let position = VehicleMsg::LocalPosition {
        time_boot_ms: 1,
        x: 1.0,
        z: -1.0,
        vx: 0.0,
        vz: 0.0,
    };
    let mut out = Vec::new();
    // Garbage, with markers in it so candidates are tried and refused.
    out.push(
        (0..200u32)
            .map(|i| (i.wrapping_mul(2_654_435_761).wrapping_add(k) >> 13) as u8 | 0x01)
            .chain([0xFD, 0x09, 0x00, 0xFE, 0x05])
            .collect(),
    );
    // A bad CRC.
    let mut bad = frame(&mut impostor, &position);
    let last = bad.len() - 1;
    bad[last] ^= 0x5A;
    out.push(bad);
    // A truncated frame.
    let whole = frame(&mut impostor, &position);
    out.push(whole[..whole.len() / 2].to_vec());
    // NaN fields from the vehicle's own system id.
    out.push(frame(
        &mut impostor,
        &VehicleMsg::Attitude {
            time_boot_ms: 2,
            pitch: f32::NAN,
            pitch_rate: 0.0,
        },
    ));
    // MAVLink 1, old (reordered) state parts from the vehicle's system id.
    out.push(frame(
        &mut impostor_v1,
        &VehicleMsg::Attitude {
            time_boot_ms: 1,
            pitch: 1.0,
            pitch_rate: 0.0,
        },
    ));
    // Another system, in both versions, claiming a wild state and a disarm.
    out.push(frame(
        &mut stranger,
        &VehicleMsg::LocalPosition {
            time_boot_ms: 4_000_000_000,
            x: 7.9,
            z: -0.1,
            vx: 50.0,
            vz: 0.0,
        },
    ));
    out.push(frame(
        &mut stranger_v1,
        &VehicleMsg::Heartbeat {
            armed: false,
            mode: Some(Mode::Idle),
            custom_mode: 0,
        },
    ));
    out
}

#[test]
fn hostile_traffic_is_counted_and_never_applied() {
    let _machine = exclusive();
    let port = free_udp_port();
    let mut sim = python_sim(&[
        "--connect",
        &format!("udpout:127.0.0.1:{port}"),
        "--episodes",
        "1",
        "--seed",
        "1004",
        "--throw",
        "off",
        "--episode-seconds",
        "5",
    ]);
    let mut fly = fly(&["--connect", &format!("udpin:127.0.0.1:{port}"), "--json"]);
    fly.wait_for_stderr("first state", LONG);
    let inj = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut rounds = 0u32;
    while fly.child.try_wait().unwrap().is_none() && rounds < 2000 {
        for d in hostile_round(rounds) {
            let _ = inj.send_to(&d, ("127.0.0.1", port));
        }
        rounds += 1;
        std::thread::sleep(Duration::from_millis(10));
    }
    let status = fly.wait(LONG);
    assert!(status.success(), "{status}: {}", fly.stderr());
    assert!(rounds >= 50, "only {rounds} rounds injected");
    let ep = &json_lines(&mut sim, 1, LONG)[0];
    // The flight was not disturbed...
    assert_reached(ep);
    assert_eq!(ep["fallbacks"], 0, "{ep}");
    // ... and everything hostile was counted.
    let s = last_json(&mut fly);
    let (l, c) = (&s["link"], &s["companion"]);
    let n = |v: &serde_json::Value, k: &str| v[k].as_u64().unwrap();
    assert!(n(l, "skipped_bytes") > 0, "{s}");
    assert!(n(l, "bad_crc") > 0, "{s}");
    assert!(n(l, "truncated") > 0, "{s}");
    assert!(n(l, "v1_frames") > 0, "{s}");
    assert!(n(l, "refused") > 0, "{s}"); // NaN
    assert!(n(c, "foreign") > 0, "{s}"); // system 42
    assert!(n(c, "reordered") > 0, "{s}"); // old state parts
                                           // The stranger's disarm heartbeat did not end the episode early.
    assert_eq!(n(&s, "episodes_flown"), 1, "{s}");
    assert!(sim.wait(LONG).success());
}

#[derive(Clone, Debug)]
enum Seen {
    /// Vehicle → companion state (LOCAL_POSITION_NED), forwarded or not.
    State { forwarded: bool },
    /// Vehicle heartbeat.
    Heartbeat { armed: bool, mode: Option<Mode> },
    /// Companion → vehicle setpoint.
    Setpoint,
    /// Companion → vehicle DO_SET_MODE to this custom mode.
    SetMode(u32),
    /// Another companion command.
    Command,
}

/// A UDP relay between the Python vehicle and the companion that can drop
/// the vehicle's traffic, logging what passes in both directions.
struct Relay {
    vehicle_port: u16,
    down: Arc<AtomicBool>,
    log: Arc<Mutex<Vec<(Instant, Seen)>>>,
    stop: Arc<AtomicBool>,
}

impl Relay {
    fn new(companion_port: u16) -> Relay {
        let vs = UdpSocket::bind("127.0.0.1:0").unwrap();
        let cs = UdpSocket::bind("127.0.0.1:0").unwrap();
        for s in [&vs, &cs] {
            s.set_read_timeout(Some(Duration::from_millis(20))).unwrap();
        }
        let vehicle_port = vs.local_addr().unwrap().port();
        let (vs2, cs2) = (vs.try_clone().unwrap(), cs.try_clone().unwrap());
        let down = Arc::new(AtomicBool::new(false));
        let stop = Arc::new(AtomicBool::new(false));
        let log = Arc::new(Mutex::new(Vec::new()));
        let vehicle: Arc<Mutex<Option<SocketAddr>>> = Arc::new(Mutex::new(None));
        let companion: SocketAddr = ([127, 0, 0, 1], companion_port).into();
        {
            let (down, stop, log, vehicle) =
                (down.clone(), stop.clone(), log.clone(), vehicle.clone());
            std::thread::spawn(move || {
                let mut dec = Decoder::<VehicleMsg>::new();
                let mut buf = [0u8; 2048];
                while !stop.load(Ordering::Relaxed) {
                    let Ok((n, from)) = vs.recv_from(&mut buf) else {
                        continue;
                    };
                    *vehicle.lock().unwrap() = Some(from);
                    let now = Instant::now();
                    let forwarded = !down.load(Ordering::Relaxed);
                    dec.push_datagram(&buf[..n]);
                    while let Some(r) = dec.next() {
                        let seen = match r.map(|e| e.msg) {
                            Ok(VehicleMsg::LocalPosition { .. }) => Seen::State { forwarded },
                            Ok(VehicleMsg::Heartbeat { armed, mode, .. }) => {
                                Seen::Heartbeat { armed, mode }
                            }
                            _ => continue,
                        };
                        log.lock().unwrap().push((now, seen));
                    }
                    if forwarded {
                        let _ = cs.send_to(&buf[..n], companion);
                    }
                }
            });
        }
        {
            let (stop, log) = (stop.clone(), log.clone());
            std::thread::spawn(move || {
                let mut dec = Decoder::<CompanionMsg>::new();
                let mut buf = [0u8; 2048];
                while !stop.load(Ordering::Relaxed) {
                    let Ok((n, _)) = cs2.recv_from(&mut buf) else {
                        continue;
                    };
                    let now = Instant::now();
                    dec.push_datagram(&buf[..n]);
                    while let Some(r) = dec.next() {
                        let seen = match r.map(|e| e.msg) {
                            Ok(CompanionMsg::ActuatorControls { .. }) => Seen::Setpoint,
                            Ok(CompanionMsg::Command {
                                command: CMD_DO_SET_MODE,
                                params,
                                ..
                            }) => Seen::SetMode(params[1] as u32),
                            Ok(CompanionMsg::Command { .. }) => Seen::Command,
                            _ => continue,
                        };
                        log.lock().unwrap().push((now, seen));
                    }
                    if let Some(v) = *vehicle.lock().unwrap() {
                        let _ = vs2.send_to(&buf[..n], v);
                    }
                }
            });
        }
        Relay {
            vehicle_port,
            down,
            log,
            stop,
        }
    }
}

impl Drop for Relay {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

#[test]
fn link_loss_stops_setpoints_the_vehicle_falls_back_and_the_pair_recovers() {
    let _machine = exclusive();
    let fly_port = free_udp_port();
    let relay = Relay::new(fly_port);
    let mut sim = python_sim(&[
        "--connect",
        &format!("udpout:127.0.0.1:{}", relay.vehicle_port),
        "--episodes",
        "1",
        "--seed",
        "1005",
        "--throw",
        "off",
    ]);
    let mut fly = fly(&[
        "--connect",
        &format!("udpin:127.0.0.1:{fly_port}"),
        "--json",
    ]);
    fly.wait_for_stderr("vehicle: OFFBOARD ARMED", LONG);
    std::thread::sleep(Duration::from_secs(1));
    let cut = Instant::now();
    relay.down.store(true, Ordering::Relaxed);
    std::thread::sleep(Duration::from_millis(1500));
    let back = Instant::now();
    relay.down.store(false, Ordering::Relaxed);

    let status = fly.wait(LONG);
    let err = fly.stderr();
    assert!(status.success(), "{status}: {err}");
    assert!(err.contains("link lost"), "{err}");
    assert!(err.contains("link restored"), "{err}");
    let ep = &json_lines(&mut sim, 1, LONG)[0];
    assert!(ep["fallbacks"].as_u64().unwrap() >= 1, "{ep}");
    assert_reached(ep);

    let log = relay.log.lock().unwrap().clone();
    let last_state = log
        .iter()
        .filter(|(t, s)| *t < cut && matches!(s, Seen::State { forwarded: true }))
        .map(|(t, _)| *t)
        .max()
        .unwrap();
    // Staleness threshold (100 ms) plus the 100 ms the contract allows.
    let quiet_from = last_state + Duration::from_millis(200);
    let during = |s: &Seen| {
        log.iter()
            .filter(|(t, x)| {
                *t > quiet_from
                    && *t < back
                    && std::mem::discriminant(x) == std::mem::discriminant(s)
            })
            .count()
    };
    assert_eq!(during(&Seen::Setpoint), 0, "setpoints kept streaming");
    assert_eq!(during(&Seen::SetMode(0)), 0, "commands during the loss");
    assert_eq!(during(&Seen::Command), 0, "commands during the loss");
    // The vehicle fell back to AUTO during the loss (its heartbeat was dropped).
    assert!(
        log.iter().any(|(t, s)| *t > cut
            && *t < back
            && matches!(
                s,
                Seen::Heartbeat {
                    armed: true,
                    mode: Some(Mode::Auto)
                }
            )),
        "no AUTO fallback seen"
    );
    // After the loss: OFFBOARD requested again, and the vehicle is back in it.
    let rerequest = log
        .iter()
        .find(|(t, s)| *t >= back && matches!(s, Seen::SetMode(1)))
        .map(|(t, _)| *t)
        .expect("no OFFBOARD re-request");
    assert!(log.iter().any(|(t, s)| *t >= rerequest
        && matches!(
            s,
            Seen::Heartbeat {
                armed: true,
                mode: Some(Mode::Offboard)
            }
        )));
    assert!(log
        .iter()
        .any(|(t, s)| *t > rerequest && matches!(s, Seen::Setpoint)));
    assert!(sim.wait(LONG).success());
}

/// A socket that must receive nothing from `metafly fly`.
fn listener() -> (UdpSocket, u16) {
    let s = UdpSocket::bind("127.0.0.1:0").unwrap();
    s.set_read_timeout(Some(Duration::from_millis(300)))
        .unwrap();
    let p = s.local_addr().unwrap().port();
    (s, p)
}

#[test]
fn a_corrupt_or_wrong_policy_is_a_clear_error_and_nothing_is_sent() {
    let dir = tempdir();
    let good = std::fs::read(policy()).unwrap();
    let truncated = dir.path().join("truncated.json");
    std::fs::write(&truncated, &good[..good.len() / 2]).unwrap();
    let wrong = dir.path().join("wrong.json");
    std::fs::write(&wrong, br#"{"format": "somebody-elses-policy/3"}"#).unwrap();
    let missing = dir.path().join("missing.json");
    for (path, want) in [
        (&truncated, "not valid JSON"),
        (&wrong, "unsupported policy format"),
        (&missing, "cannot read policy file"),
    ] {
        let (sock, port) = listener();
        let out = metafly()
            .args([
                "fly",
                "--connect",
                &format!("udpout:127.0.0.1:{port}"),
                "--policy",
            ])
            .arg(path)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{err}");
        // The option and the file, each named once.
        assert!(err.contains("--policy"), "{err}");
        assert_eq!(
            err.matches(&*path.display().to_string()).count(),
            1,
            "{err}"
        );
        assert!(err.contains(want), "{err}");
        let mut buf = [0u8; 512];
        assert!(
            sock.recv(&mut buf).is_err(),
            "something was sent for {path:?}"
        );
    }
}

#[test]
fn never_hearing_a_vehicle_exits_non_zero_with_a_message() {
    let port = free_udp_port();
    let out = metafly()
        .args([
            "fly",
            "--connect",
            &format!("udpin:127.0.0.1:{port}"),
            "--timeout",
            "0.5",
            "--policy",
        ])
        .arg(policy())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains(&format!(
            "error: no vehicle heard on udpin:127.0.0.1:{port} within 0.5 s (nothing received)"
        )),
        "{err}"
    );
}

#[test]
fn hearing_only_another_system_is_not_hearing_the_vehicle() {
    let _machine = shared();
    let port = free_udp_port();
    let mut fly = fly(&[
        "--connect",
        &format!("udpin:127.0.0.1:{port}"),
        "--timeout",
        "1",
    ]);
    let s = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut stranger = Encoder::new(42, 1);
    let hb = frame(
        &mut stranger,
        &VehicleMsg::Heartbeat {
            armed: false,
            mode: Some(Mode::Idle),
            custom_mode: 0,
        },
    );
    while fly.child.try_wait().unwrap().is_none() {
        let _ = s.send_to(&hb, ("127.0.0.1", port));
        std::thread::sleep(Duration::from_millis(50));
    }
    let status = fly.wait(LONG);
    let err = fly.stderr();
    assert_eq!(status.code(), Some(1), "{err}");
    assert!(err.contains("none from the vehicle system"), "{err}");
}
