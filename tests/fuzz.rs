//! Bounded fuzzing (proptest, fixed seeds, a few seconds in release) of
//! everything that parses input: the MAVLink receive path (framing,
//! CRC, signing, message mapping) fed as a byte stream split at every chunk
//! size and as datagrams, and the policy, demo, scenario and reference file
//! parsers fed mutated copies of real files. Every property asserts "no
//! panic" plus what must hold of a well-formed answer: counters that add up,
//! identical results however the stream is cut, nothing forged delivered.
//! The number of inputs each property tries is its `cases` (see
//! docs/reliability.md for the totals).

use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed};

use metafly::learn::demos::{self, DemoHeader, DemoPair, DemoWriter};
use metafly::mav::codec::{DecodeError, Decoder, Encoder, LinkStats, Version};
use metafly::mav::proto::{CompanionMsg, Envelope, Mode, VehicleMsg};
use metafly::mav::signing::{Signer, SigningConfig, SigningKey, Verifier};
use metafly::policy::PolicyFile;
use metafly::sim::reference;
use metafly::sim::scenario::Scenario;

use crate::helpers::{fixture, read_gz, root, shared};

/// `cases` inputs from a fixed seed; `METAFLY_FUZZ_SCALE=N` multiplies the
/// cases and `METAFLY_FUZZ_SEED=S` shifts the seeds, for longer runs by hand.
fn fixed(cases: u32, seed: u64) -> Config {
    let env = |k: &str| std::env::var(k).ok().and_then(|v| v.parse::<u64>().ok());
    let scale = env("METAFLY_FUZZ_SCALE").unwrap_or(1).max(1) as u32;
    Config {
        cases: cases.saturating_mul(scale),
        rng_seed: RngSeed::Fixed(seed.wrapping_add(env("METAFLY_FUZZ_SEED").unwrap_or(0))),
        failure_persistence: None,
        ..Config::default()
    }
}

/// A mutation of a byte string.
#[derive(Clone, Debug)]
enum Mutation {
    Flip { at: usize, bit: u8 },
    Set { at: usize, byte: u8 },
    Insert { at: usize, bytes: Vec<u8> },
    Delete { at: usize, len: usize },
    Truncate { at: usize },
    Duplicate { at: usize, len: usize },
}

fn mutation() -> impl Strategy<Value = Mutation> {
    let at = any::<usize>();
    prop_oneof![
        4 => (at, 0u8..8).prop_map(|(at, bit)| Mutation::Flip { at, bit }),
        2 => (at, any::<u8>()).prop_map(|(at, byte)| Mutation::Set { at, byte }),
        1 => (at, proptest::collection::vec(any::<u8>(), 1..12))
            .prop_map(|(at, bytes)| Mutation::Insert { at, bytes }),
        1 => (at, 1usize..24).prop_map(|(at, len)| Mutation::Delete { at, len }),
        1 => at.prop_map(|at| Mutation::Truncate { at }),
        1 => (at, 1usize..40).prop_map(|(at, len)| Mutation::Duplicate { at, len }),
    ]
}

fn apply(mut b: Vec<u8>, muts: &[Mutation]) -> Vec<u8> {
    for m in muts {
        let n = b.len().max(1);
        match m {
            Mutation::Flip { at, bit } => {
                if !b.is_empty() {
                    b[at % n] ^= 1 << bit;
                }
            }
            Mutation::Set { at, byte } => {
                if !b.is_empty() {
                    b[at % n] = *byte;
                }
            }
            Mutation::Insert { at, bytes } => {
                let i = at % (b.len() + 1);
                b.splice(i..i, bytes.iter().copied());
            }
            Mutation::Delete { at, len } => {
                let i = at % n;
                let j = (i + len).min(b.len());
                if i < j {
                    b.drain(i..j);
                }
            }
            Mutation::Truncate { at } => b.truncate(at % n),
            Mutation::Duplicate { at, len } => {
                let i = at % n;
                let j = (i + len).min(b.len());
                if i < j {
                    let copy = b[i..j].to_vec();
                    b.splice(j..j, copy);
                }
            }
        }
    }
    b
}

// ---------------------------------------------------------------- MAVLink

fn vehicle_msgs() -> Vec<VehicleMsg> {
    vec![
        VehicleMsg::Heartbeat {
            armed: true,
            mode: Some(Mode::Offboard),
            custom_mode: 1,
        },
        VehicleMsg::Attitude {
            time_boot_ms: 1000,
            pitch: 0.1,
            pitch_rate: -0.2,
        },
        VehicleMsg::LocalPosition {
            time_boot_ms: 1000,
            x: 4.0,
            z: -5.0,
            vx: 0.5,
            vz: -0.1,
        },
        VehicleMsg::ServoOutput {
            time_usec: 1_000_000,
            servo_raw: [1500, 1510],
        },
        VehicleMsg::Target {
            time_boot_ms: 1000,
            x: 4.0,
            z: -5.0,
        },
    ]
}

fn companion_msgs() -> Vec<CompanionMsg> {
    vec![
        CompanionMsg::Heartbeat,
        CompanionMsg::ActuatorControls {
            time_usec: 1_000_000,
            thrust_setpoint: [0.5, 0.55],
            armed: true,
            lockstep: false,
        },
        CompanionMsg::arm(1, true),
        CompanionMsg::set_mode(1, Mode::Offboard),
    ]
}

fn key() -> SigningKey {
    SigningKey::from_passphrase("fuzz").unwrap()
}

/// A stream of valid frames (MAVLink 1, 2 and signed 2 mixed) and the
/// ranges of each; `signed_only` makes every frame signed MAVLink 2.
fn frames<M: metafly::mav::map::Outbound>(
    msgs: &[M],
    picks: &[(u8, u8)],
    signed_only: bool,
) -> (Vec<u8>, usize) {
    let mut plain = Encoder::new(1, 1);
    let mut v1 = Encoder::with_version(1, 1, Version::V1);
    let mut signed = Encoder::new(1, 1);
    signed.set_signer(Some(Signer::new(&SigningConfig {
        key: key(),
        link_id: 0,
        floor: 1,
    })));
    let mut out = Vec::new();
    for &(m, kind) in picks {
        let msg = &msgs[m as usize % msgs.len()];
        let enc = match (signed_only, kind % 3) {
            (true, _) | (false, 2) => &mut signed,
            (false, 0) => &mut plain,
            _ => &mut v1,
        };
        enc.encode(msg, &mut out).unwrap();
    }
    (out, picks.len())
}

fn check_invariants<M: metafly::mav::map::Inbound>(d: &Decoder<M>, items: usize) {
    let s: &LinkStats = d.stats();
    assert_eq!(s.candidates(), items as u64, "{s:?}");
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
    assert!(s.v1_frames + s.signed_frames <= s.frames, "{s:?}");
}

type Item<M> = Result<Envelope<M>, DecodeError>;

/// Decodes `bytes` as a stream in chunks of `chunk`, then a flush of
/// non-marker bytes so that every candidate is judged.
fn decode_stream<M: metafly::mav::map::Inbound>(
    bytes: &[u8],
    chunk: usize,
    verify: bool,
) -> (Vec<Item<M>>, LinkStats) {
    let mut d = Decoder::<M>::new();
    if verify {
        d.set_verifier(Some(Verifier::new(key())));
    }
    let mut items = Vec::new();
    for c in bytes.chunks(chunk).chain(std::iter::once(&[0u8; 300][..])) {
        d.push(c);
        while let Some(i) = d.next() {
            items.push(i);
        }
        check_invariants(&d, items.len());
    }
    assert_eq!(d.pending(), 0);
    let stats = d.stats().clone();
    (items, stats)
}

fn same_stats_but_bytes(a: &LinkStats, b: &LinkStats) {
    // `bytes` differ only by the flush each run adds, which is the same; so all equal.
    assert_eq!(a, b);
}

fn stream_property<M>(bytes: &[u8], verify: bool)
where
    M: metafly::mav::map::Inbound + PartialEq + std::fmt::Debug,
{
    let (whole, ws) = decode_stream::<M>(bytes, bytes.len().max(1), verify);
    // Every chunk size up to 64, then a spread of larger ones.
    let sizes = (1..=64usize).chain((65..bytes.len().max(65)).step_by(37));
    for k in sizes {
        let (items, s) = decode_stream::<M>(bytes, k, verify);
        assert_eq!(items, whole, "chunk size {k}");
        same_stats_but_bytes(&s, &ws);
    }
}

proptest! {
    #![proptest_config(fixed(256, 0x6675_7a7a_0001))]

    /// Valid vehicle frames, mutated, split at every chunk size: the same
    /// items and counters every time, the invariants after every push.
    #[test]
    fn companion_receive_path_mutated_streams(
        picks in proptest::collection::vec((any::<u8>(), any::<u8>()), 1..12),
        muts in proptest::collection::vec(mutation(), 0..6),
        verify in any::<bool>(),
    ) {
        let _machine = shared();
        let (valid, _) = frames(&vehicle_msgs(), &picks, false);
        stream_property::<VehicleMsg>(&apply(valid, &muts), verify);
    }

    /// The vehicle side of the link, the same way.
    #[test]
    fn vehicle_receive_path_mutated_streams(
        picks in proptest::collection::vec((any::<u8>(), any::<u8>()), 1..12),
        muts in proptest::collection::vec(mutation(), 0..6),
        verify in any::<bool>(),
    ) {
        let _machine = shared();
        let (valid, _) = frames(&companion_msgs(), &picks, false);
        stream_property::<CompanionMsg>(&apply(valid, &muts), verify);
    }

    /// Pure garbage, with markers sprinkled in to make candidates.
    #[test]
    fn garbage_streams(
        mut bytes in proptest::collection::vec(any::<u8>(), 0..400),
        markers in proptest::collection::vec(any::<usize>(), 0..20),
    ) {
        let _machine = shared();
        let n = bytes.len().max(1);
        for (i, m) in markers.iter().enumerate() {
            if !bytes.is_empty() {
                bytes[m % n] = if i % 2 == 0 { 0xFD } else { 0xFE };
            }
        }
        stream_property::<VehicleMsg>(&bytes, false);
        stream_property::<CompanionMsg>(&bytes, true);
    }
}

proptest! {
    #![proptest_config(fixed(1024, 0x6675_7a7a_0002))]

    /// Datagrams: each mutated datagram judged alone; nothing stays pending.
    #[test]
    fn mutated_datagrams(
        grams in proptest::collection::vec(
            (proptest::collection::vec((any::<u8>(), any::<u8>()), 1..4),
             proptest::collection::vec(mutation(), 0..4)),
            1..8),
        verify in any::<bool>(),
    ) {
        let _machine = shared();
        let mut d = Decoder::<VehicleMsg>::new();
        if verify {
            d.set_verifier(Some(Verifier::new(key())));
        }
        let mut n = 0;
        for (picks, muts) in &grams {
            let (valid, _) = frames(&vehicle_msgs(), picks, false);
            d.push_datagram(&apply(valid, muts));
            while d.next().is_some() {
                n += 1;
            }
            check_invariants(&d, n);
            prop_assert_eq!(d.pending(), 0);
        }
    }

    /// With a key, a signed stream with bit flips delivers only messages
    /// that were sent: a flipped frame is refused (CRC or signature), never
    /// delivered altered, and unsigned frames never get through.
    #[test]
    fn nothing_forged_gets_through_a_verifier(
        picks in proptest::collection::vec((any::<u8>(), any::<u8>()), 1..10),
        flips in proptest::collection::vec((any::<usize>(), 0u8..8), 1..4),
        unsigned_too in any::<bool>(),
    ) {
        let _machine = shared();
        let msgs = vehicle_msgs();
        let (mut bytes, _) = frames(&msgs, &picks, !unsigned_too);
        let n = bytes.len();
        for (at, bit) in &flips {
            bytes[at % n] ^= 1 << bit;
        }
        let (items, s) = decode_stream::<VehicleMsg>(&bytes, 7, true);
        for env in items.iter().filter_map(|i| i.as_ref().ok()) {
            prop_assert!(msgs.contains(&env.msg), "forged {:?}", env.msg);
        }
        prop_assert!(s.v1_frames == 0, "{s:?}");
        prop_assert_eq!(s.signed_frames, s.frames);
    }
}

// ------------------------------------------------------------------ files

fn policy_text() -> Vec<u8> {
    std::fs::read(root().join("policies/expert.json")).unwrap()
}

proptest! {
    #![proptest_config(fixed(512, 0x6675_7a7a_0003))]

    /// Policy files: mutated shipped policies load or fail with an error; a
    /// loaded one has passed every refusal (shapes, finite numbers).
    #[test]
    fn policy_files(muts in proptest::collection::vec(mutation(), 1..5)) {
        let _machine = shared();
        let bytes = apply(policy_text(), &muts);
        match PolicyFile::from_json(&bytes) {
            Ok(p) => {
                let _ = p.policy();
            }
            Err(e) => prop_assert!(!e.to_string().is_empty()),
        }
    }

    /// Scenario files: mutated shipped scenarios parse or fail; a parsed one
    /// yields episode parameters.
    #[test]
    fn scenario_files(which in 0usize..6, muts in proptest::collection::vec(mutation(), 1..5), seed in any::<u64>()) {
        let _machine = shared();
        let names = ["default", "heavy", "laggy", "randomized", "weak-rear-motor", "windy"];
        let text = std::fs::read(root().join("sitl/scenarios").join(format!("{}.toml", names[which]))).unwrap();
        let bytes = apply(text, &muts);
        let Ok(s) = std::str::from_utf8(&bytes) else { return Ok(()); };
        match Scenario::from_toml_str(s, "fuzz.toml") {
            Ok(sc) => {
                let _ = sc.episode_params(seed);
            }
            Err(e) => prop_assert!(!e.to_string().is_empty()),
        }
    }

    /// Reference files: a mutated recorded episode line parses or fails.
    #[test]
    fn reference_lines(muts in proptest::collection::vec(mutation(), 1..5)) {
        let _machine = shared();
        let text = reference_line();
        let bytes = apply(text.into_bytes(), &muts);
        let s = String::from_utf8_lossy(&bytes);
        let _ = reference::parse_episode(&s, "fuzz.jsonl", 1);
        let _ = reference::read_lines(s.as_bytes(), "fuzz.jsonl");
    }
}

fn reference_line() -> String {
    thread_local! {
        static LINE: String = read_gz(&fixture("trajectories.jsonl.gz"))
            .lines()
            .next()
            .unwrap()
            .to_string();
    }
    LINE.with(|l| l.clone())
}

fn demos_file() -> Vec<u8> {
    thread_local! {
        static FILE: Vec<u8> = {
            let dir = tempfile::tempdir().unwrap();
            let p = dir.path().join("d.jsonl");
            let mut w = DemoWriter::create(&p, &DemoHeader::new("fuzz", "fuzz")).unwrap();
            for t in 0..4 {
                w.push(&DemoPair {
                    episode: 0,
                    t,
                    obs: [0.1 * f64::from(t); 8],
                    a: [0.25, -0.5],
                    done: t == 3,
                })
                .unwrap();
            }
            std::fs::read(w.finish().unwrap()).unwrap()
        };
    }
    FILE.with(|f| f.clone())
}

proptest! {
    #![proptest_config(fixed(256, 0x6675_7a7a_0004))]

    /// Demo files (metafly-demos/1 and a reference episode), mutated and
    /// read from disk: parsed or refused with an error.
    #[test]
    fn demo_files(muts in proptest::collection::vec(mutation(), 1..5), reference_form in any::<bool>()) {
        let _machine = shared();
        let base = if reference_form { reference_line().into_bytes() } else { demos_file() };
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("fuzz.jsonl");
        std::fs::write(&p, apply(base, &muts)).unwrap();
        match demos::read(&p) {
            Ok(d) => prop_assert!(!d.pairs.is_empty()),
            Err(e) => prop_assert!(!e.to_string().is_empty()),
        }
    }
}

#[test]
fn the_unmutated_inputs_are_accepted() {
    let _machine = shared();
    // The properties mutate real, valid inputs: check they are valid.
    assert!(PolicyFile::from_json(&policy_text()).is_ok());
    reference::parse_episode(&reference_line(), "ref", 1).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("d.jsonl");
    std::fs::write(&p, demos_file()).unwrap();
    assert_eq!(demos::read(&p).unwrap().pairs.len(), 4);
    let picks: Vec<(u8, u8)> = (0..15).map(|i| (i, i)).collect();
    let (bytes, n) = frames(&vehicle_msgs(), &picks, false);
    let (items, s) = decode_stream::<VehicleMsg>(&bytes, 5, false);
    assert_eq!(items.iter().filter(|i| i.is_ok()).count(), n, "{s:?}");
    // With a key only the signed third get through.
    let (items, s) = decode_stream::<VehicleMsg>(&bytes, 5, true);
    assert_eq!(items.iter().filter(|i| i.is_ok()).count(), n / 3, "{s:?}");
    assert_eq!(s.unsigned, (n - n / 3) as u64, "{s:?}");
}
