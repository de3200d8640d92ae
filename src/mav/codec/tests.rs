//! Encoder/decoder round trips and decoder robustness.

use super::*;
use crate::mav::map::testing;
use crate::mav::proto::{AckResult, CompanionMsg, Mode, VehicleMsg};
use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed};

/// Fixed seeds: the strict "every valid frame comes through" properties can in
/// principle be broken by garbage that happens to form a CRC-valid frame
/// (probability 2⁻¹⁶ per garbage candidate), so runs are made reproducible.
fn fixed(cases: u32, seed: u64) -> Config {
    Config {
        cases,
        rng_seed: RngSeed::Fixed(seed),
        failure_persistence: None,
        ..Config::default()
    }
}

fn small() -> impl Strategy<Value = f32> {
    -1.0e4f32..1.0e4f32
}

fn vehicle_msg() -> impl Strategy<Value = VehicleMsg> {
    let mode = prop_oneof![Just(Mode::Idle), Just(Mode::Offboard), Just(Mode::Auto)];
    prop_oneof![
        (any::<bool>(), mode).prop_map(|(armed, m)| VehicleMsg::Heartbeat {
            armed,
            mode: Some(m),
            custom_mode: m.custom_mode()
        }),
        (any::<bool>(), 3u32..).prop_map(|(armed, c)| VehicleMsg::Heartbeat {
            armed,
            mode: None,
            custom_mode: c
        }),
        (any::<u32>(), small(), small()).prop_map(|(t, p, q)| VehicleMsg::Attitude {
            time_boot_ms: t,
            pitch: p,
            pitch_rate: q
        }),
        (any::<u32>(), small(), small(), small(), small()).prop_map(|(t, x, z, vx, vz)| {
            VehicleMsg::LocalPosition {
                time_boot_ms: t,
                x,
                z,
                vx,
                vz,
            }
        }),
        (any::<u32>(), any::<u16>(), any::<u16>()).prop_map(|(t, a, b)| VehicleMsg::ServoOutput {
            time_usec: t,
            servo_raw: [a, b]
        }),
        (any::<u32>(), small(), small()).prop_map(|(t, x, z)| VehicleMsg::Target {
            time_boot_ms: t,
            x,
            z
        }),
        (
            prop_oneof![Just(400u16), Just(176), Just(21), Just(511)],
            prop_oneof![
                Just(AckResult::Accepted),
                Just(AckResult::Denied),
                Just(AckResult::Unsupported),
                (4u8..=6).prop_map(AckResult::Other)
            ]
        )
            .prop_map(|(command, result)| VehicleMsg::CommandAck { command, result }),
        (0u8..=7, "[ -~]{0,50}")
            .prop_map(|(severity, text)| VehicleMsg::StatusText { severity, text }),
    ]
}

fn companion_msg() -> impl Strategy<Value = CompanionMsg> {
    prop_oneof![
        Just(CompanionMsg::Heartbeat),
        (
            any::<u64>(),
            0.0f32..=1.0,
            0.0f32..=1.0,
            any::<bool>(),
            any::<bool>()
        )
            .prop_map(|(time_usec, a, b, armed, lockstep)| {
                CompanionMsg::ActuatorControls {
                    time_usec,
                    thrust_setpoint: [a, b],
                    armed,
                    lockstep,
                }
            }),
        (any::<u8>(), small(), small()).prop_map(|(target_system, x, z)| CompanionMsg::SetTarget {
            target_system,
            x,
            z
        }),
        (
            any::<u8>(),
            prop_oneof![Just(400u16), Just(176)],
            proptest::array::uniform7(small())
        )
            .prop_map(|(target_system, command, params)| CompanionMsg::Command {
                target_system,
                command,
                params
            }),
    ]
}

fn version() -> impl Strategy<Value = Version> {
    prop_oneof![Just(Version::V1), Just(Version::V2)]
}

/// Every item the decoder yields now, with the invariants checked.
fn drain<M: Inbound>(d: &mut Decoder<M>) -> Vec<Result<Envelope<M>, DecodeError>> {
    let mut out = Vec::new();
    while let Some(item) = d.next() {
        out.push(item);
    }
    check_invariants(d, &out);
    out
}

fn check_invariants<M: Inbound>(d: &Decoder<M>, items: &[Result<Envelope<M>, DecodeError>]) {
    let s = d.stats();
    assert_eq!(
        s.frames,
        s.decoded + s.parse_errors + s.outside_profile + s.refused,
        "{s:?}"
    );
    assert_eq!(
        s.bytes,
        s.skipped_bytes + s.framed_bytes + d.pending() as u64,
        "{s:?}"
    );
    assert!(s.v1_frames + s.signed_frames <= s.frames);
    let ok = items.iter().filter(|i| i.is_ok()).count() as u64;
    assert!(ok <= s.decoded);
}

/// Items decoded so far must match the stats exactly when the decoder was drained from the start.
fn check_counts<M: Inbound>(d: &Decoder<M>, items: &[Result<Envelope<M>, DecodeError>]) {
    let s = d.stats();
    let count = |f: &dyn Fn(&DecodeError) -> bool| {
        items
            .iter()
            .filter(|i| i.as_ref().err().is_some_and(f))
            .count() as u64
    };
    assert_eq!(items.len() as u64, s.candidates(), "{s:?}");
    assert_eq!(items.iter().filter(|i| i.is_ok()).count() as u64, s.decoded);
    assert_eq!(
        count(&|e| matches!(e, DecodeError::BadCrc { .. })),
        s.bad_crc
    );
    assert_eq!(
        count(&|e| matches!(e, DecodeError::UnknownMessage { .. })),
        s.unknown_id
    );
    assert_eq!(
        count(&|e| matches!(e, DecodeError::UnsupportedFlags { .. })),
        s.bad_flags
    );
    assert_eq!(
        count(&|e| matches!(e, DecodeError::Truncated { .. })),
        s.truncated
    );
    assert_eq!(
        count(&|e| matches!(e, DecodeError::Parse { .. })),
        s.parse_errors
    );
    assert_eq!(
        count(&|e| matches!(e, DecodeError::OutsideProfile { .. })),
        s.outside_profile
    );
    assert_eq!(
        count(&|e| matches!(e, DecodeError::Refused { .. })),
        s.refused
    );
}

fn msgs<M>(items: Vec<Result<Envelope<M>, DecodeError>>) -> Vec<M> {
    items
        .into_iter()
        .filter_map(|i| i.ok())
        .map(|e| e.msg)
        .collect()
}

fn encode_all<M: Outbound>(enc: &mut Encoder, ms: &[M]) -> (Vec<u8>, Vec<std::ops::Range<usize>>) {
    let mut out = Vec::new();
    let mut ranges = Vec::new();
    for m in ms {
        let start = out.len();
        enc.encode(m, &mut out).expect("encodes");
        ranges.push(start..out.len());
    }
    (out, ranges)
}

/// A raw MAVLink 2 frame of any generated message.
fn wire_frame(w: &WireMessage, sysid: u8, seq: u8) -> Vec<u8> {
    let mut raw = MAVLinkV2MessageRaw::new();
    w.serialize_v2(
        MavHeader {
            system_id: sysid.into(),
            component_id: 1,
            sequence: seq,
        },
        &mut raw,
    );
    raw.raw_bytes().to_vec()
}

/// Pushes `bytes` as a stream, then enough non-marker bytes to complete any
/// candidate still waiting, so every frame inside `bytes` gets judged.
fn push_and_flush<M: Inbound>(d: &mut Decoder<M>, bytes: &[u8]) {
    d.push(bytes);
    d.push(&[0u8; consts::MAX_FRAME_SIZE]);
}

fn attitude(t: u32) -> VehicleMsg {
    VehicleMsg::Attitude {
        time_boot_ms: t,
        pitch: 0.25,
        pitch_rate: -0.5,
    }
}

/// Random seeds, but no regression files outside `src/mav` (failures print their input).
fn random(cases: u32) -> Config {
    Config {
        cases,
        failure_persistence: None,
        ..Config::default()
    }
}

proptest! {
    #![proptest_config(random(256))]

    #[test]
    fn vehicle_messages_round_trip(m in vehicle_msg(), v in version(), sysid in any::<u8>(), compid in any::<u8>(), seq in any::<u8>()) {
        let mut enc = Encoder::with_version(sysid, compid, v);
        for _ in 0..seq { enc.encode(&VehicleMsg::Heartbeat { armed: false, mode: Some(Mode::Idle), custom_mode: 0 }, &mut Vec::new()).unwrap(); }
        let mut bytes = Vec::new();
        let n = enc.encode(&m, &mut bytes).unwrap();
        prop_assert_eq!(n, bytes.len());
        let mut dec = Decoder::<VehicleMsg>::new();
        dec.push(&bytes);
        let item = dec.next().expect("one item");
        prop_assert_eq!(item, Ok(Envelope { sysid, compid, msg: m }));
        let h = dec.last_header().unwrap();
        prop_assert_eq!((h.version, h.seq, h.signed), (v, seq, false));
        prop_assert_eq!(dec.last_frame(), Some(&bytes[..]));
        prop_assert!(dec.next().is_none());
    }

    #[test]
    fn companion_messages_round_trip(m in companion_msg(), v in version(), sysid in any::<u8>(), compid in any::<u8>()) {
        let mut enc = Encoder::with_version(sysid, compid, v);
        let mut bytes = Vec::new();
        enc.encode(&m, &mut bytes).unwrap();
        let mut dec = Decoder::<CompanionMsg>::new();
        dec.push_datagram(&bytes);
        prop_assert_eq!(dec.next().expect("one item"), Ok(Envelope { sysid, compid, msg: m }));
        prop_assert!(dec.next().is_none());
        prop_assert_eq!(dec.stats().v1_frames, u64::from(v == Version::V1));
    }

    #[test]
    fn random_garbage_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..600), chunk in 1usize..64) {
        let mut stream = Decoder::<VehicleMsg>::new();
        let mut all = Vec::new();
        for c in bytes.chunks(chunk) {
            stream.push(c);
            all.extend(drain(&mut stream));
        }
        check_counts(&stream, &all);
        let mut dgram = Decoder::<CompanionMsg>::new();
        let mut all = Vec::new();
        for c in bytes.chunks(chunk) {
            dgram.push_datagram(c);
            all.extend(drain(&mut dgram));
        }
        check_counts(&dgram, &all);
        prop_assert_eq!(dgram.pending(), 0);
    }

    #[test]
    fn garbage_that_starts_like_frames_never_panics(
        parts in proptest::collection::vec((prop_oneof![Just(0xFDu8), Just(0xFE)], any::<u8>(), any::<u8>(), proptest::collection::vec(any::<u8>(), 0..40)), 0..20)
    ) {
        let mut bytes = Vec::new();
        for (m, len, flags, tail) in parts { bytes.push(m); bytes.push(len); bytes.push(flags); bytes.extend(tail); }
        let mut d = Decoder::<VehicleMsg>::new();
        d.push_datagram(&bytes);
        let items = drain(&mut d);
        check_counts(&d, &items);
        prop_assert_eq!(d.pending(), 0);
    }
}

proptest! {
    #![proptest_config(fixed(64, 0x6d61_766c_696e_6b31))]

    #[test]
    fn frames_split_at_every_chunk_size_decode_identically(
        ms in proptest::collection::vec((vehicle_msg(), version()), 1..6)
    ) {
        let mut bytes = Vec::new();
        let mut enc2 = Encoder::new(1, 1);
        let mut enc1 = Encoder::with_version(1, 1, Version::V1);
        for (m, v) in &ms {
            match v { Version::V1 => enc1.encode(m, &mut bytes), Version::V2 => enc2.encode(m, &mut bytes) }.unwrap();
        }
        let want: Vec<VehicleMsg> = ms.iter().map(|(m, _)| m.clone()).collect();
        for chunk in 1..=bytes.len() {
            let mut d = Decoder::<VehicleMsg>::new();
            let mut items = Vec::new();
            for c in bytes.chunks(chunk) {
                d.push(c);
                items.extend(drain(&mut d));
            }
            check_counts(&d, &items);
            prop_assert_eq!(d.stats().skipped_bytes, 0);
            prop_assert_eq!(d.pending(), 0);
            prop_assert_eq!(msgs(items), want.clone());
        }
    }

    #[test]
    fn interleaved_garbage_loses_no_frame(
        parts in proptest::collection::vec((vehicle_msg(), proptest::collection::vec(any::<u8>(), 0..48)), 1..8),
        chunk in 1usize..80,
    ) {
        let mut enc = Encoder::new(1, 1);
        let mut bytes = Vec::new();
        let mut want = Vec::new();
        for (m, garbage) in &parts {
            bytes.extend_from_slice(garbage);
            enc.encode(m, &mut bytes).unwrap();
            want.push(m.clone());
        }
        let mut d = Decoder::<VehicleMsg>::new();
        let mut items = Vec::new();
        for c in bytes.chunks(chunk) {
            d.push(c);
            items.extend(drain(&mut d));
        }
        push_and_flush(&mut d, &[]);
        items.extend(drain(&mut d));
        check_counts(&d, &items);
        prop_assert_eq!(d.pending(), 0);
        prop_assert_eq!(msgs(items), want);
    }

    #[test]
    fn a_bad_crc_loses_only_its_frame(
        ms in proptest::collection::vec(vehicle_msg(), 2..8),
        victim in any::<prop::sample::Index>(),
        flip in 1u8..=255,
        which in 0usize..2,
    ) {
        let mut enc = Encoder::new(1, 1);
        let (mut bytes, ranges) = encode_all(&mut enc, &ms);
        let v = victim.index(ms.len());
        let crc_at = ranges[v].end - 2 + which;
        bytes[crc_at] ^= flip;
        let mut d = Decoder::<VehicleMsg>::new();
        push_and_flush(&mut d, &bytes);
        let items = drain(&mut d);
        check_counts(&d, &items);
        let mut want = ms.clone();
        want.remove(v);
        prop_assert_eq!(msgs(items), want);
        prop_assert!(d.stats().bad_crc >= 1);
        // A gap shows only between two frames that arrived.
        prop_assert_eq!(d.stats().dropped, u64::from(v > 0 && v + 1 < ms.len()));
    }

    #[test]
    fn a_truncated_frame_loses_only_itself(
        ms in proptest::collection::vec(vehicle_msg(), 2..8),
        victim in any::<prop::sample::Index>(),
        cut in any::<prop::sample::Index>(),
        datagrams in any::<bool>(),
    ) {
        let mut enc = Encoder::new(1, 1);
        let (bytes, ranges) = encode_all(&mut enc, &ms);
        let v = victim.index(ms.len());
        let r = ranges[v].clone();
        let keep = 1 + cut.index(r.len() - 1); // 1..len-1 bytes of the victim survive
        let mut d = Decoder::<VehicleMsg>::new();
        let mut items = Vec::new();
        for (i, ri) in ranges.iter().enumerate() {
            let frame = if i == v { &bytes[r.start..r.start + keep] } else { &bytes[ri.clone()] };
            if datagrams { d.push_datagram(frame) } else { d.push(frame) }
            items.extend(drain(&mut d));
        }
        let mut want = ms.clone();
        want.remove(v);
        if datagrams {
            check_counts(&d, &items);
            prop_assert!(d.stats().truncated >= 1);
            prop_assert_eq!(d.pending(), 0);
        } else {
            // On a stream the cut frame's candidate takes bytes of the frames
            // after it until it is complete, fails its CRC, and the decoder
            // resynchronises on the next marker.
            if v + 1 == ms.len() {
                prop_assert_eq!(d.pending(), keep, "a stream that ends inside a frame waits");
            }
            push_and_flush(&mut d, &[]);
            items.extend(drain(&mut d));
            check_counts(&d, &items);
            prop_assert_eq!(d.pending(), 0);
        }
        prop_assert_eq!(msgs(items), want);
    }
}

#[test]
fn a_truncated_datagram_does_not_delay_the_next_one() {
    let mut enc = Encoder::new(1, 1);
    let mut first = Vec::new();
    enc.encode(&attitude(10), &mut first).unwrap();
    let mut second = Vec::new();
    enc.encode(&attitude(26), &mut second).unwrap();
    let mut d = Decoder::<VehicleMsg>::new();
    d.push_datagram(&first[..first.len() - 3]);
    let items = drain(&mut d);
    assert_eq!(items.len(), 1);
    assert!(matches!(items[0], Err(DecodeError::Truncated { .. })));
    assert_eq!(d.pending(), 0);
    d.push_datagram(&second);
    assert_eq!(d.next().unwrap().unwrap().msg, attitude(26));
    // With stream semantics the same bytes would wait for more input.
    let mut s = Decoder::<VehicleMsg>::new();
    s.push(&first[..first.len() - 3]);
    assert!(s.next().is_none());
    assert_eq!(s.pending(), first.len() - 3);
}

#[test]
fn undrained_datagrams_keep_their_boundaries() {
    let mut enc = Encoder::new(1, 1);
    let mut a = Vec::new();
    enc.encode(&attitude(1), &mut a).unwrap();
    let mut b = Vec::new();
    enc.encode(&attitude(2), &mut b).unwrap();
    let mut d = Decoder::<VehicleMsg>::new();
    d.push_datagram(&a[..5]);
    d.push_datagram(&b);
    let items = drain(&mut d);
    check_counts(&d, &items);
    assert_eq!(msgs(items), vec![attitude(2)]);
}

#[test]
fn nan_fields_are_refused_and_counted() {
    let mut enc = Encoder::new(1, 1);
    let mut bytes = Vec::new();
    let nan = VehicleMsg::Attitude {
        time_boot_ms: 5,
        pitch: f32::NAN,
        pitch_rate: 0.0,
    };
    assert!(enc.encode(&nan, &mut bytes).is_err());
    assert_eq!(
        enc.next_sequence(),
        0,
        "a refused message uses no sequence number"
    );
    enc.encode_unchecked(&nan, &mut bytes).unwrap();
    enc.encode_unchecked(
        &VehicleMsg::LocalPosition {
            time_boot_ms: 5,
            x: 1.0,
            z: -1.0,
            vx: f32::INFINITY,
            vz: 0.0,
        },
        &mut bytes,
    )
    .unwrap();
    enc.encode(&attitude(6), &mut bytes).unwrap();
    let mut d = Decoder::<VehicleMsg>::new();
    d.push(&bytes);
    let items = drain(&mut d);
    check_counts(&d, &items);
    assert!(matches!(
        &items[0],
        Err(DecodeError::Refused {
            sysid: 1,
            message: "ATTITUDE",
            reason: Refusal::NonFinite { field: "pitch", .. },
            ..
        })
    ));
    assert!(matches!(
        &items[1],
        Err(DecodeError::Refused {
            message: "LOCAL_POSITION_NED",
            ..
        })
    ));
    assert_eq!(d.stats().refused, 2);
    assert_eq!(msgs(items), vec![attitude(6)]);
    // Refused frames are still real frames: they are what a .tlog records.
    assert_eq!(d.stats().frames, 3);
}

#[test]
fn out_of_range_controls_are_refused_on_the_vehicle_side() {
    let mut enc = Encoder::new(1, 191);
    let mut bytes = Vec::new();
    for u in [-0.1f32, 1.01, f32::NAN, 0.3] {
        let m = CompanionMsg::ActuatorControls {
            time_usec: 1,
            thrust_setpoint: [0.5, u],
            armed: true,
            lockstep: true,
        };
        enc.encode_unchecked(&m, &mut bytes).unwrap();
    }
    let mut d = Decoder::<CompanionMsg>::new();
    d.push(&bytes);
    let items = drain(&mut d);
    check_counts(&d, &items);
    assert_eq!(d.stats().refused, 3);
    assert_eq!(d.stats().decoded, 1);
}

#[test]
fn messages_outside_the_profile_are_counted() {
    let mut bytes = wire_frame(&testing::sys_status(), 1, 0);
    bytes.extend(wire_frame(&testing::gcs_heartbeat(), 255, 0));
    let mut d = Decoder::<VehicleMsg>::new();
    d.push(&bytes);
    let items = drain(&mut d);
    check_counts(&d, &items);
    assert_eq!(
        items[0],
        Err(DecodeError::OutsideProfile {
            sysid: 1,
            compid: 1,
            message: "SYS_STATUS"
        })
    );
    assert_eq!(d.stats().outside_profile, 2);
    // The vehicle side takes a ground station's heartbeat as a companion heartbeat.
    let mut v = Decoder::<CompanionMsg>::new();
    v.push(&bytes);
    let items = drain(&mut v);
    assert_eq!(msgs(items), vec![CompanionMsg::Heartbeat]);
}

#[test]
fn unknown_ids_and_unsupported_flags_are_counted() {
    let mut enc = Encoder::new(1, 1);
    let mut frame = Vec::new();
    enc.encode(&attitude(1), &mut frame).unwrap();
    let mut unknown = frame.clone();
    unknown[7..10].copy_from_slice(&[0x40, 0x42, 0x0F]); // id 1_000_000
    let mut sysid32 = frame.clone();
    sysid32[2] = 0x02;
    let mut d = Decoder::<VehicleMsg>::new();
    d.push(&unknown);
    d.push(&sysid32);
    push_and_flush(&mut d, &frame);
    let items = drain(&mut d);
    check_counts(&d, &items);
    assert_eq!(
        items[0],
        Err(DecodeError::UnknownMessage { msgid: 1_000_000 })
    );
    assert!(items.contains(&Err(DecodeError::UnsupportedFlags { flags: 0x02 })));
    assert_eq!(msgs(items), vec![attitude(1)]);
}

#[test]
fn signed_frames_are_accepted_and_counted() {
    let config = mavlink::SigningConfig::new([7u8; 32], 0, true, false);
    let signing = mavlink::SigningData::from_config(config);
    let wire = attitude(3).to_wire(true).unwrap();
    let mut raw = MAVLinkV2MessageRaw::new();
    wire.serialize_v2_for_signing(
        MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: 9,
        },
        &mut raw,
    );
    signing.sign_message(&mut raw);
    assert!(signing.verify_signature(&raw));
    let mut d = Decoder::<VehicleMsg>::new();
    d.push(raw.raw_bytes());
    let items = drain(&mut d);
    assert_eq!(msgs(items), vec![attitude(3)]);
    assert_eq!(d.stats().signed_frames, 1);
    assert!(d.last_header().is_none(), "cleared by the next call");
}

#[test]
fn sequence_gaps_are_counted_per_sender() {
    let mut a = Encoder::new(1, 1);
    let mut b = Encoder::new(2, 1);
    let mut bytes = Vec::new();
    let mut frames_a = Vec::new();
    for i in 0..10u32 {
        let mut f = Vec::new();
        a.encode(&attitude(i), &mut f).unwrap();
        frames_a.push(f);
        b.encode(&attitude(i), &mut bytes).unwrap();
    }
    // Sender 1: frames 0, 1, 4, 4 (duplicate), 3 (late), 5: 2 lost, 1 duplicate, 1 reordered.
    for i in [0usize, 1, 4, 4, 3, 5] {
        bytes.extend_from_slice(&frames_a[i]);
    }
    let mut d = Decoder::<VehicleMsg>::new();
    d.push(&bytes);
    let items = drain(&mut d);
    check_counts(&d, &items);
    let s = d.stats();
    assert_eq!((s.dropped, s.duplicate_seq, s.reordered_seq), (2, 1, 1));
}

#[test]
fn sequence_tracking_resynchronises_after_a_restart() {
    let mut d = Decoder::<VehicleMsg>::new();
    let mut enc = Encoder::new(1, 1);
    let mut bytes = Vec::new();
    // Seq 0..=100, then the sender restarts at 0: 0 - 100 looks 156 behind.
    for i in 0..=100 {
        enc.encode(&attitude(i), &mut bytes).unwrap();
    }
    let mut restarted = Encoder::new(1, 1);
    for i in 0..20 {
        restarted.encode(&attitude(i), &mut bytes).unwrap();
    }
    d.push(&bytes);
    drain(&mut d);
    let s = d.stats();
    assert_eq!(s.dropped, 0);
    assert_eq!(s.reordered_seq, u64::from(SEQ_RESYNC - 1));
}

#[test]
fn sequence_numbers_wrap() {
    let mut enc = Encoder::new(1, 191);
    let mut bytes = Vec::new();
    for _ in 0..300 {
        enc.encode(&CompanionMsg::Heartbeat, &mut bytes).unwrap();
    }
    assert_eq!(enc.next_sequence(), (300 % 256) as u8);
    assert_eq!(enc.frames(), 300);
    let mut d = Decoder::<CompanionMsg>::new();
    d.push(&bytes);
    let items = drain(&mut d);
    assert_eq!(items.len(), 300);
    assert_eq!((d.stats().dropped, d.stats().reordered_seq), (0, 0));
}

#[test]
fn mavlink1_and_2_frames_mix() {
    let mut v1 = Encoder::with_version(1, 1, Version::V1);
    let mut v2 = Encoder::new(1, 1);
    let mut bytes = Vec::new();
    v1.encode(&attitude(1), &mut bytes).unwrap();
    v2.encode(&attitude(2), &mut bytes).unwrap();
    assert_eq!(bytes[0], MAV_STX);
    let mut d = Decoder::<VehicleMsg>::new();
    d.push(&bytes);
    assert_eq!(msgs(drain(&mut d)), vec![attitude(1), attitude(2)]);
    assert_eq!(d.stats().v1_frames, 1);
}

#[test]
fn extent_of_prefixes() {
    assert_eq!(extent(&[]), Extent::NoMarker);
    assert_eq!(extent(&[0x00]), Extent::NoMarker);
    assert_eq!(extent(&[MAV_STX_V2, 10]), Extent::Incomplete { need: 3 });
    assert_eq!(
        extent(&[MAV_STX_V2, 10, 0]),
        Extent::Incomplete {
            need: 1 + 9 + 10 + 2
        }
    );
    assert_eq!(
        extent(&[MAV_STX_V2, 10, 1]),
        Extent::Incomplete {
            need: 1 + 9 + 10 + 2 + 13
        }
    );
    assert_eq!(extent(&[MAV_STX_V2, 10, 4]), Extent::BadFlags(4));
    assert_eq!(
        extent(&[MAV_STX, 0, 0, 0, 0, 0, 0, 0]),
        Extent::Frame(Version::V1, 8)
    );
}
