//! Flood: `metafly fly` flies `metafly sitl` in real time over loopback UDP
//! while this test sends it 10,000 datagrams/s of mixed valid (another
//! system's) and invalid traffic for 5 s. The companion's .tlog gives every
//! state's reception time and its setpoint's send time (the control
//! latency); `/proc/PID/status` gives its resident memory. Compared: the
//! windows before, at the start and at the end of the flood. The bounds
//! are generous (a busy shared machine must not fail it), yet a real leak
//! (memory growing with the traffic) or a receive path that falls behind
//! (latency growing over the flood) fails it.

use std::collections::HashMap;
use std::net::UdpSocket;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime};

use crate::helpers::*;
use metafly::mav::codec::{Decoder, Encoder, Version};
use metafly::mav::proto::{CompanionMsg, Mode, VehicleMsg, COMPANION_COMPID};
use metafly::mav::tlog::{unix_micros, TlogReader};

const RATE_PER_MS: u64 = 10;
const FLOOD: Duration = Duration::from_secs(5);

/// One batch of mixed traffic (`k` varies the garbage).
fn batch(k: u64, enc: &mut Encoder, v1: &mut Encoder) -> Vec<Vec<u8>> {
    let one = |e: &mut Encoder, m: &VehicleMsg| {
        let mut b = Vec::new();
        e.encode_unchecked(m, &mut b).unwrap();
        b
    };
    let pos = VehicleMsg::LocalPosition {
        time_boot_ms: k as u32,
        x: 7.5,
        z: -0.5,
        vx: 40.0,
        vz: 0.0,
    };
    let hb = VehicleMsg::Heartbeat {
        armed: false,
        mode: Some(Mode::Idle),
        custom_mode: 0,
    };
    let nan = VehicleMsg::Attitude {
        time_boot_ms: k as u32,
        pitch: f32::NAN,
        pitch_rate: 0.0,
    };
    let mut bad = one(enc, &pos);
    let l = bad.len() - 1;
    bad[l] ^= 0x5A;
    let whole = one(enc, &pos);
    let garbage: Vec<u8> = (0..64u64)
        .map(|i| ((i ^ k).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 56) as u8)
        .chain([0xFD, 0x1C, 0x00])
        .collect();
    vec![
        // Valid frames of another system (CRC-valid, counted as foreign).
        one(enc, &pos),
        one(enc, &hb),
        one(v1, &hb),
        one(enc, &nan),
        // Invalid: bad CRC, truncated, garbage.
        bad,
        whole[..whole.len() / 2].to_vec(),
        garbage,
        one(enc, &pos),
        one(v1, &pos),
        one(enc, &hb),
    ]
}

fn rss_kib(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    s.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

fn percentile(v: &mut [u64], p: f64) -> u64 {
    v.sort_unstable();
    if v.is_empty() {
        return 0;
    }
    let rank = ((p / 100.0) * v.len() as f64).ceil().max(1.0) as usize;
    v[rank.min(v.len()) - 1]
}

#[test]
fn ten_thousand_messages_a_second_leave_latency_and_memory_flat() {
    let _machine = exclusive();
    let dir = tempdir();
    let tlog = dir.path().join("fly.tlog");
    let port = free_udp_port();
    let mut sitl = sitl(&[
        "--connect",
        &format!("udpout:127.0.0.1:{port}"),
        "--seed",
        "1000",
        "--duration",
        "16",
    ]);
    let mut fly = fly(&[
        "--connect",
        &format!("udpin:127.0.0.1:{port}"),
        "--episodes",
        "3",
        "--duration",
        "11",
        "--json",
        "--tlog",
        tlog.to_str().unwrap(),
    ]);
    let pid = fly.child.id();
    let end = Instant::now() + LONG;
    while !fly.stderr().contains("vehicle: OFFBOARD ARMED") {
        assert!(Instant::now() < end, "never flying:\n{}", fly.stderr());
        assert!(fly.child.try_wait().unwrap().is_none(), "{}", fly.stderr());
        std::thread::sleep(Duration::from_millis(10));
    }
    // A baseline of normal flight first.
    std::thread::sleep(Duration::from_secs(2));

    let stop = Arc::new(AtomicBool::new(false));
    let sent = Arc::new(AtomicU64::new(0));
    let (stop2, sent2) = (stop.clone(), sent.clone());
    let flood_start_us = unix_micros(SystemTime::now());
    let flooder = std::thread::spawn(move || {
        let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
        let mut enc = Encoder::new(42, 1);
        let mut v1 = Encoder::with_version(42, 1, Version::V1);
        let start = Instant::now();
        let mut done = 0u64;
        while !stop2.load(Ordering::Relaxed) && start.elapsed() < FLOOD {
            // Catch up to 10 per elapsed millisecond.
            let due = (start.elapsed().as_micros() as u64 / 1000 + 1) * RATE_PER_MS;
            while done < due {
                for d in batch(done, &mut enc, &mut v1) {
                    let _ = sock.send_to(&d, ("127.0.0.1", port));
                    done += 1;
                }
            }
            std::thread::sleep(Duration::from_micros(500));
        }
        sent2.store(done, Ordering::Relaxed);
    });
    // Memory of the companion over the flood, every 100 ms.
    let mut rss: Vec<(Duration, u64)> = Vec::new();
    let t0 = Instant::now();
    while t0.elapsed() < FLOOD {
        if let Some(r) = rss_kib(pid) {
            rss.push((t0.elapsed(), r));
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    stop.store(true, Ordering::Relaxed);
    flooder.join().unwrap();
    let flood_end_us = unix_micros(SystemTime::now());
    let sent = sent.load(Ordering::Relaxed);

    let status = fly.wait(LONG);
    assert!(status.success(), "{status}: {}", fly.stderr());
    let s = last_json(&mut fly);
    let _ = sitl.wait(LONG);

    // Control latency per window, from the .tlog: a state's LOCAL_POSITION_NED
    // (received, from 1:1) to the HIL_ACTUATOR_CONTROLS answering it (sent, 1:191).
    let mut rx: HashMap<u32, u64> = HashMap::new();
    let mut lat: Vec<(u64, u64)> = Vec::new(); // (sent at, latency µs)
    let mut states_by_time: Vec<u64> = Vec::new();
    let mut dv = Decoder::<VehicleMsg>::new();
    let mut dc = Decoder::<CompanionMsg>::new();
    for r in TlogReader::open(&tlog).unwrap() {
        let r = r.unwrap();
        let compid = r.frame.get(6).copied();
        let sysid = r.frame.get(5).copied();
        if r.frame[0] == 0xFD && sysid == Some(1) && compid == Some(COMPANION_COMPID) {
            dc.push_datagram(&r.frame);
            while let Some(m) = dc.next() {
                if let Ok(e) = m {
                    if let CompanionMsg::ActuatorControls { time_usec, .. } = e.msg {
                        if let Some(&at) = rx.get(&((time_usec / 1000) as u32)) {
                            lat.push((r.unix_us, r.unix_us.saturating_sub(at)));
                        }
                    }
                }
            }
        } else {
            dv.push_datagram(&r.frame);
            while let Some(m) = dv.next() {
                if let Ok(e) = m {
                    if let (1, VehicleMsg::LocalPosition { time_boot_ms, .. }) = (e.sysid, e.msg) {
                        rx.entry(time_boot_ms).or_insert(r.unix_us);
                        states_by_time.push(r.unix_us);
                    }
                }
            }
        }
    }
    let window = |a: u64, b: u64| -> (usize, u64, u64) {
        let mut v: Vec<u64> = lat
            .iter()
            .filter(|(t, _)| (a..b).contains(t))
            .map(|x| x.1)
            .collect();
        let n = v.len();
        (n, percentile(&mut v, 50.0), percentile(&mut v, 99.0))
    };
    let sec = 1_000_000;
    let before = window(flood_start_us - 2 * sec, flood_start_us);
    let first = window(flood_start_us, flood_start_us + sec);
    let last = window(flood_end_us - sec, flood_end_us);
    let states_in_flood = states_by_time
        .iter()
        .filter(|t| (flood_start_us..flood_end_us).contains(t))
        .count();
    let answered_in_flood = window(flood_start_us, flood_end_us).0;
    let states_before = states_by_time
        .iter()
        .filter(|t| (flood_start_us - 2 * sec..flood_start_us).contains(t))
        .count();
    let (rss_first, rss_last) = {
        let w = |a: f64, b: f64| {
            rss.iter()
                .filter(|(t, _)| (a..b).contains(&t.as_secs_f64()))
                .map(|x| x.1)
                .max()
                .unwrap_or(0)
        };
        (
            w(0.0, 1.0),
            w(FLOOD.as_secs_f64() - 1.0, FLOOD.as_secs_f64()),
        )
    };
    let link = &s["link"];
    println!(
        "flood: {sent} datagrams in {:.2} s ({:.0}/s); companion link: {} bytes, {} CRC-valid frames, {} rejected candidates (bad_crc {}, truncated {}), foreign {}",
        (flood_end_us - flood_start_us) as f64 / 1e6,
        sent as f64 * 1e6 / (flood_end_us - flood_start_us) as f64,
        link["bytes"],
        link["frames"],
        link["bad_crc"].as_u64().unwrap()
            + link["truncated"].as_u64().unwrap()
            + link["unknown_id"].as_u64().unwrap()
            + link["bad_flags"].as_u64().unwrap(),
        link["bad_crc"],
        link["truncated"],
        s["companion"]["foreign"]
    );
    println!(
        "control latency (state received -> setpoint sent) n/p50/p99 [µs]: before {before:?}, first flood second {first:?}, last flood second {last:?}"
    );
    println!(
        "states in the 2 s before the flood {states_before}, answered {}; states in the flood {states_in_flood}, answered {answered_in_flood}; rss first flood second {rss_first} KiB, last {rss_last} KiB",
        before.0
    );

    // The flood reached the companion and was refused, not applied.
    assert!(sent >= 10_000, "only {sent} datagrams sent");
    assert!(s["companion"]["foreign"].as_u64().unwrap() > 1_000, "{s}");
    assert!(link["bad_crc"].as_u64().unwrap() > 100, "{s}");
    assert!(link["truncated"].as_u64().unwrap() > 100, "{s}");
    // Normal flight before the flood answered every state too (the 2 s
    // after OFFBOARD ARMED once answered 66 of 120: the companion armed
    // before it knew the target, so the episode's first second went
    // unanswered; arming now waits for the target).
    assert!(
        before.0 * 100 >= states_before * 95,
        "{} of {states_before} before the flood",
        before.0
    );
    // Every state of the vehicle in the flood was still answered.
    assert!(states_in_flood > 100, "{states_in_flood}");
    assert!(
        answered_in_flood * 100 >= states_in_flood * 95,
        "{answered_in_flood} of {states_in_flood}"
    );
    // Latency did not grow over the flood: the median of its last second
    // is within 10x (and 5 ms) of the median before it.
    assert!(before.0 > 30 && last.0 > 30, "{before:?} {last:?}");
    assert!(
        last.1 <= (10 * before.1).max(5_000),
        "median latency {} µs at the end of the flood vs {} µs before",
        last.1,
        before.1
    );
    // Memory did not grow with the traffic (50,000 datagrams would leave
    // megabytes behind if any of them were kept).
    assert!(rss_first > 0 && rss_last > 0);
    assert!(
        rss_last <= rss_first + 1024,
        "rss grew from {rss_first} KiB to {rss_last} KiB during the flood"
    );
}
