//! The driver on real loopback sockets: a SITL vehicle and a companion in
//! one runtime, over UDP and TCP; the .tlog read back; udpin peer learning;
//! the start-up watchdog.

use std::time::Duration;

use tokio::sync::oneshot;

use super::*;
use crate::companion::CompanionConfig;
use crate::control::ObsPilot;
use crate::mav::tlog::TlogReader;
use crate::sim::params::TaskParams;
use crate::vehicle::{EndReason, EpisodeReport, TaskSource, VehicleConfig};

use super::super::url::Connection;

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

fn short_task() -> TaskParams {
    let mut p = TaskParams::default();
    p.mdp.initial_throw = false;
    p.mdp.max_steps = 120;
    p
}

fn conn(s: &str) -> Connection {
    s.parse().unwrap()
}

/// Flies `episodes` lockstep episodes between a vehicle on `vehicle_conn`
/// and a companion on the connection `companion_conn` gives for the
/// vehicle's bound address; returns the vehicle's reports and both driver reports.
async fn fly_pair(
    vehicle_conn: &str,
    companion_conn: impl FnOnce(std::net::SocketAddr) -> String,
    episodes: u32,
    tlog: Option<&std::path::Path>,
) -> (Vec<EpisodeReport>, DriverReport, DriverReport) {
    let params = short_task();
    let vcfg = VehicleConfig {
        lockstep: true,
        first_seed: 7,
        tasks: TaskSource::Fixed(params),
        ..VehicleConfig::default()
    };
    let vlink = Link::open(&conn(vehicle_conn)).await.unwrap();
    let addr = vlink.local_addr().unwrap();
    let mut vd = Driver::new(
        Vehicle::new(vcfg, Instant::now()),
        Encoder::new(1, 1),
        vec![vlink],
        None,
        DriverOptions::default(),
    );
    let ccfg = CompanionConfig {
        lockstep: true,
        episodes,
        ..CompanionConfig::default()
    };
    let companion = Companion::new(ccfg, Box::new(ObsPilot::new(&params))).unwrap();
    let clink = Link::open(&conn(&companion_conn(addr))).await.unwrap();
    let tlog = tlog.map(|p| TlogWriter::create(p).unwrap());
    let mut cd = Driver::new(
        companion,
        Encoder::new(1, crate::mav::proto::COMPANION_COMPID),
        vec![clink],
        tlog,
        DriverOptions {
            peer_timeout: Some(Duration::from_secs(5)),
            silence_timeout: Some(Duration::from_secs(5)),
            latency_samples: 0,
        },
    );
    let (stop_tx, stop_rx) = oneshot::channel::<()>();
    let mut reports = Vec::new();
    let vehicle = vd.run(
        async {
            let _ = stop_rx.await;
        },
        |n, _| {
            if let Note::Event(VehicleEvent::EpisodeEnded(r)) = n {
                reports.push(r);
            }
        },
    );
    let companion = async {
        let r = cd.run(std::future::pending(), |_, _| {}).await;
        let _ = stop_tx.send(());
        r
    };
    let (v, c) = tokio::join!(vehicle, companion);
    (reports, v.unwrap(), c.unwrap())
}

fn assert_flown(reports: &[EpisodeReport], episodes: usize) {
    assert_eq!(reports.len(), episodes, "{reports:?}");
    for r in reports {
        assert_eq!(r.end, EndReason::TimeLimit, "{r:?}");
        assert_eq!(r.auto_steps, 0, "{r:?}");
        assert!(r.offboard_steps > 0, "{r:?}");
    }
}

#[test]
fn udp_pair_flies_lockstep_episodes_and_the_tlog_reads_back() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("fly.tlog");
    let (reports, v, c) = rt().block_on(fly_pair(
        "udpin:127.0.0.1:0",
        |a| format!("udpout:127.0.0.1:{}", a.port()),
        2,
        Some(&path),
    ));
    assert_flown(&reports, 2);
    assert_eq!(c.link.errors(), 0);
    assert_eq!(v.link.errors(), 0);
    assert!(c.link.frames > 0 && c.frames_sent > 0);

    // Every frame both ways, in order of time, each a valid MAVLink frame.
    let records: Vec<_> = TlogReader::open(&path)
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap();
    assert_eq!(records.len() as u64, c.tlog_records);
    assert_eq!(c.tlog_records, c.link.frames + c.frames_sent);
    assert!(records.windows(2).all(|w| w[0].unix_us <= w[1].unix_us));
    let mut from_vehicle = Decoder::<VehicleMsg>::new();
    let mut from_companion = Decoder::<CompanionMsg>::new();
    for r in &records {
        // The third header byte of MAVLink 2 after marker, len, flags... is
        // easier read by the decoder: a frame decodes on exactly one side.
        from_vehicle.push_datagram(&r.frame);
        from_companion.push_datagram(&r.frame);
        while from_vehicle.next().is_some() {}
        while from_companion.next().is_some() {}
    }
    assert_eq!(from_vehicle.stats().frames, records.len() as u64);
    assert_eq!(from_vehicle.stats().decoded, c.link.decoded);
    assert_eq!(from_companion.stats().decoded, c.frames_sent);
}

#[test]
fn tcp_pair_flies_a_lockstep_episode() {
    let (reports, v, c) = rt().block_on(fly_pair(
        "tcpin:127.0.0.1:0",
        |a| format!("tcpout:127.0.0.1:{}", a.port()),
        1,
        None,
    ));
    assert_flown(&reports, 1);
    assert_eq!(c.link.errors(), 0);
    assert_eq!(v.link.errors(), 0);
    assert_eq!(c.transports[0].connects, 1);
    assert_eq!(v.transports[0].connects, 1);
}

#[test]
fn a_companion_that_hears_nothing_fails_with_a_clear_error() {
    let err = rt().block_on(async {
        let link = Link::open(&conn("udpin:127.0.0.1:0")).await.unwrap();
        let c = Companion::new(
            CompanionConfig::default(),
            Box::new(ObsPilot::new(&short_task())),
        )
        .unwrap();
        let mut d = Driver::new(
            c,
            Encoder::new(1, crate::mav::proto::COMPANION_COMPID),
            vec![link],
            None,
            DriverOptions {
                peer_timeout: Some(Duration::from_millis(200)),
                ..DriverOptions::default()
            },
        );
        d.run(std::future::pending(), |_, _| {}).await.unwrap_err()
    });
    let msg = err.to_string();
    assert!(matches!(err, IoError::NoPeer { .. }), "{msg}");
    assert!(
        msg.contains("no vehicle heard on udpin:127.0.0.1:0"),
        "{msg}"
    );
    assert!(msg.contains("nothing received"), "{msg}");
}

#[test]
fn shutdown_stops_a_vehicle_at_once() {
    let report = rt().block_on(async {
        let link = Link::open(&conn("udpout:127.0.0.1:9")).await.unwrap();
        let mut d = Driver::new(
            Vehicle::new(VehicleConfig::default(), Instant::now()),
            Encoder::new(1, 1),
            vec![link],
            None,
            DriverOptions::default(),
        );
        d.run(tokio::time::sleep(Duration::from_millis(100)), |_, _| {})
            .await
            .unwrap()
    });
    assert!(report.interrupted);
    // Heartbeat, target and frozen states went out meanwhile.
    assert!(report.transports[0].tx_frames >= 4);
}

/// Sends `bytes` from `from` to the link and feeds what arrives to the
/// decoder like the driver does; returns the link's peer afterwards.
async fn deliver(
    link: &mut Link,
    dec: &mut Decoder<VehicleMsg>,
    from: &std::net::UdpSocket,
    bytes: &[u8],
) -> Option<String> {
    let port = link.local_addr().unwrap().port();
    from.send_to(bytes, ("127.0.0.1", port)).unwrap();
    let mut buf = vec![0u8; 2048];
    let n = match poll_fn(|cx| link.poll_recv(cx, &mut buf)).await {
        Recv::Datagram(n) => n,
        other => panic!("{other:?}"),
    };
    let before = dec.stats().frames;
    dec.push_datagram(&buf[..n]);
    while dec.next().is_some() {}
    if dec.stats().frames > before {
        link.frames_from_last_source(Instant::now());
    }
    link.peer()
}

#[test]
fn udpin_keeps_its_first_valid_peer_against_garbage_and_strangers() {
    rt().block_on(async {
        let mut link = Link::open(&conn("udpin:127.0.0.1:0")).await.unwrap();
        let vehicle = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let stranger = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let mut frame = Vec::new();
        Encoder::new(1, 1)
            .encode(
                &VehicleMsg::Heartbeat {
                    armed: false,
                    mode: None,
                    custom_mode: 0,
                },
                &mut frame,
            )
            .unwrap();
        let mut dec = Decoder::<VehicleMsg>::new();
        // Garbage teaches nothing; with no peer nothing can be sent.
        let peer = deliver(&mut link, &mut dec, &stranger, b"\xfd\x09garbage").await;
        assert_eq!(peer, None);
        link.send(&frame);
        assert_eq!(link.stats().tx_no_peer, 1);
        let v = vehicle.local_addr().unwrap().to_string();
        let peer = deliver(&mut link, &mut dec, &vehicle, &frame).await;
        assert_eq!(peer.as_deref(), Some(v.as_str()));
        // A stranger's valid frame does not steal a talking peer.
        let peer = deliver(&mut link, &mut dec, &stranger, &frame).await;
        assert_eq!(peer.as_deref(), Some(v.as_str()));
        assert_eq!(link.stats().connects, 1);
        // What is sent now goes to the vehicle.
        link.send(&frame);
        let mut buf = [0u8; 300];
        vehicle
            .set_read_timeout(Some(Duration::from_secs(2)))
            .unwrap();
        let n = vehicle.recv(&mut buf).unwrap();
        assert_eq!(&buf[..n], &frame[..]);
    });
}
