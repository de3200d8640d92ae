//! MAVLink 2 message signing without I/O: the key ([`SigningKey`], raw or
//! from a MAVProxy-style passphrase), the [`Signer`] that stamps outgoing
//! frames and the [`Verifier`] that refuses unsigned, wrongly-signed and
//! replayed incoming ones.
//!
//! The signature itself is rust-mavlink's: `MAVLinkV2MessageRaw::
//! calculate_signature` (SHA-256 over key, header, payload, CRC, link id
//! and timestamp, first 6 bytes) on frames laid out by
//! `serialize_message_for_signing`. rust-mavlink's own `SigningData` is not
//! used because it reads the system clock itself (this crate passes time
//! in), cannot be seeded with a persisted timestamp (needed for the
//! restart policy below), and answers a bare `bool`, while the link
//! statistics count unsigned, bad and replayed frames apart.
//!
//! # Timestamp policy
//!
//! A signing timestamp counts 10 µs since 2015-01-01 00:00:00 UTC (48 bits
//! on the wire). Every frame a [`Signer`] signs carries
//! `max(now, floor, last + 1)`: the wall clock when it is sane, never less
//! than the `floor` it was started with, and strictly increasing even when
//! the clock steps back or many frames go out within 10 µs. Across restarts
//! the CLI persists a **reservation** (`--sign-timestamp-file`): at start
//! it reads the file, starts at `floor = stored + 1` and at once writes a
//! value 10 minutes of timestamps ahead, renewing it before it is used up
//! and writing the exact last timestamp at a clean exit. A crash therefore
//! leaves a value at least as large as anything signed, and the next run
//! starts above it even on a machine whose clock came back from a reboot
//! in the past (a companion computer without a real-time clock). Without a
//! file the wall clock alone carries the order across restarts, as in
//! pymavlink and MAVProxy.
//!
//! # Acceptance rule
//!
//! [`Verifier::check`] accepts a frame when it is MAVLink 2, signed, its
//! signature matches the key, and its timestamp is newer than the last one
//! accepted on its stream (link id, system id, component id). A stream
//! seen for the first time must not be more than one minute older than the
//! newest timestamp accepted so far, as the MAVLink guide and pymavlink
//! require. Streams are created only by correctly signed frames, so a
//! flood of forgeries cannot grow the table.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use mavlink::consts::v2::{IFLAG_SIGNED, SIGNATURE_VALUE_SIZE};
use mavlink::MAVLinkV2MessageRaw;

/// 2015-01-01 00:00:00 UTC as UNIX time \[s\]: the signing timestamps' origin.
pub const SIGNING_EPOCH_UNIX_S: u64 = 1_420_070_400;
/// Largest value of the 48-bit timestamp field.
pub const TIMESTAMP_MAX: u64 = (1 << 48) - 1;
/// One minute in timestamp units (10 µs): how much older than the newest
/// accepted timestamp a new stream may start.
pub const NEW_STREAM_WINDOW: u64 = 60 * 100_000;
/// Key length \[bytes\].
pub const KEY_LEN: usize = 32;

/// The signing timestamp of a UNIX time \[µs\]: 10 µs units since 2015 (0 before).
pub fn timestamp_from_unix_micros(unix_us: u64) -> u64 {
    (unix_us.saturating_sub(SIGNING_EPOCH_UNIX_S * 1_000_000) / 10).min(TIMESTAMP_MAX)
}

/// Why a key could not be made.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum SigningError {
    /// A raw key must be exactly 32 bytes.
    #[error("a MAVLink signing key is {KEY_LEN} raw bytes, this one has {len}")]
    KeyLength {
        /// Bytes given.
        len: usize,
    },
    /// An empty passphrase.
    #[error("the signing passphrase is empty")]
    EmptyPassphrase,
    /// MAVProxy hashes the passphrase's ASCII bytes; others would not interoperate.
    #[error("the signing passphrase must be ASCII (MAVProxy hashes its ASCII bytes)")]
    NonAsciiPassphrase,
    /// An all-zero key means "signing disabled" in MAVLink's SETUP_SIGNING.
    #[error("an all-zero signing key means \"signing disabled\" in MAVLink; use a real key")]
    ZeroKey,
}

/// A 32-byte MAVLink 2 signing secret. Its `Debug` never shows the bytes.
#[derive(Clone, PartialEq, Eq)]
pub struct SigningKey([u8; KEY_LEN]);

impl std::fmt::Debug for SigningKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("SigningKey(..)")
    }
}

impl SigningKey {
    /// A raw key: exactly 32 bytes, not all zero.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, SigningError> {
        let key: [u8; KEY_LEN] = bytes
            .try_into()
            .map_err(|_| SigningError::KeyLength { len: bytes.len() })?;
        if key.iter().all(|&b| b == 0) {
            return Err(SigningError::ZeroKey);
        }
        Ok(SigningKey(key))
    }

    /// The key MAVProxy's `signing setup PASSPHRASE` makes: SHA-256 of the
    /// passphrase's ASCII bytes.
    pub fn from_passphrase(passphrase: &str) -> Result<Self, SigningError> {
        if passphrase.is_empty() {
            return Err(SigningError::EmptyPassphrase);
        }
        if !passphrase.is_ascii() {
            return Err(SigningError::NonAsciiPassphrase);
        }
        use sha2::Digest;
        let digest = sha2::Sha256::digest(passphrase.as_bytes());
        Ok(SigningKey(digest.into()))
    }

    /// The secret bytes.
    pub fn bytes(&self) -> &[u8; KEY_LEN] {
        &self.0
    }
}

/// Everything a link needs to sign and verify.
#[derive(Clone, Debug)]
pub struct SigningConfig {
    /// The shared secret.
    pub key: SigningKey,
    /// Link id written into our signatures.
    pub link_id: u8,
    /// Lowest timestamp our first signed frame may carry (the persisted
    /// reservation + 1; 0 without one).
    pub floor: u64,
}

/// Signs outgoing MAVLink 2 frames with strictly increasing timestamps.
#[derive(Debug)]
pub struct Signer {
    key: SigningKey,
    link_id: u8,
    /// Next timestamp at least this.
    next_min: u64,
    /// The last timestamp used, shared with whoever persists it (0: none yet).
    last: Arc<AtomicU64>,
}

impl Signer {
    /// A signer starting at `cfg.floor` or later.
    pub fn new(cfg: &SigningConfig) -> Self {
        Signer {
            key: cfg.key.clone(),
            link_id: cfg.link_id,
            next_min: cfg.floor.min(TIMESTAMP_MAX),
            last: Arc::new(AtomicU64::new(0)),
        }
    }

    /// The timestamp of the next frame at UNIX time `unix_us` \[µs\]:
    /// `max(now, floor, last + 1)`. Pass 0 when no clock is at hand: the
    /// count then simply goes on from the last one.
    pub fn next_timestamp(&mut self, unix_us: u64) -> u64 {
        let t = timestamp_from_unix_micros(unix_us)
            .max(self.next_min)
            .min(TIMESTAMP_MAX);
        self.next_min = (t + 1).min(TIMESTAMP_MAX);
        self.last.store(t, Ordering::Relaxed);
        t
    }

    /// The last timestamp used (0 before the first frame).
    pub fn last_timestamp(&self) -> u64 {
        self.last.load(Ordering::Relaxed)
    }

    /// A shared view of [`Self::last_timestamp`], for persisting it from
    /// the I/O edge while the signer runs inside a driver.
    pub fn watch(&self) -> Arc<AtomicU64> {
        self.last.clone()
    }

    /// Writes link id, timestamp and signature into a frame laid out by
    /// `serialize_message_for_signing` (SIGNED flag set).
    pub(crate) fn sign(&mut self, unix_us: u64, raw: &mut MAVLinkV2MessageRaw) {
        debug_assert!(raw.incompatibility_flags() & IFLAG_SIGNED != 0);
        let t = self.next_timestamp(unix_us);
        *raw.signature_link_id_mut() = self.link_id;
        raw.signature_timestamp_bytes_mut()
            .copy_from_slice(&t.to_le_bytes()[..6]);
        let mut sig = [0u8; SIGNATURE_VALUE_SIZE];
        raw.calculate_signature(self.key.bytes(), &mut sig);
        raw.signature_value_mut().copy_from_slice(&sig);
    }
}

/// Why a CRC-valid frame was refused by the [`Verifier`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum AuthFault {
    /// Not signed (or MAVLink 1, which cannot be).
    #[error("not signed")]
    Unsigned,
    /// The signature does not match the key.
    #[error("wrong signature")]
    BadSignature,
    /// The timestamp is not newer than the last accepted on its stream.
    #[error("replayed: timestamp {timestamp} not after {last} on link {link_id}")]
    Replayed {
        /// The frame's signature link id.
        link_id: u8,
        /// The frame's timestamp.
        timestamp: u64,
        /// The stream's last accepted timestamp.
        last: u64,
    },
    /// A new stream more than a minute older than the newest accepted timestamp.
    #[error("stale new stream: timestamp {timestamp} is over a minute before {newest}")]
    StaleStream {
        /// The frame's timestamp.
        timestamp: u64,
        /// The newest accepted timestamp.
        newest: u64,
    },
}

/// Checks incoming frames against a key (see the module's acceptance rule).
#[derive(Debug)]
pub struct Verifier {
    key: SigningKey,
    /// Last accepted timestamp per (link id, system id, component id).
    streams: HashMap<(u8, u8, u8), u64>,
    newest: u64,
}

impl Verifier {
    /// A verifier for `key`.
    pub fn new(key: SigningKey) -> Self {
        Verifier {
            key,
            streams: HashMap::new(),
            newest: 0,
        }
    }

    /// Streams seen with a valid signature.
    pub fn streams(&self) -> usize {
        self.streams.len()
    }

    /// Judges a CRC-valid MAVLink 2 frame; `None` stands for MAVLink 1
    /// (never signed). Remembers the timestamp of accepted frames only.
    pub fn check(&mut self, raw: Option<&MAVLinkV2MessageRaw>) -> Result<(), AuthFault> {
        let Some(raw) = raw else {
            return Err(AuthFault::Unsigned);
        };
        if raw.incompatibility_flags() & IFLAG_SIGNED == 0 {
            return Err(AuthFault::Unsigned);
        }
        let mut sig = [0u8; SIGNATURE_VALUE_SIZE];
        raw.calculate_signature(self.key.bytes(), &mut sig);
        if sig != raw.signature_value() {
            return Err(AuthFault::BadSignature);
        }
        let timestamp = raw.signature_timestamp();
        let link_id = raw.signature_link_id();
        // The decoder refuses 32-bit system ids, so this is the header byte.
        let key = (link_id, raw.system_id() as u8, raw.component_id());
        match self.streams.get(&key) {
            Some(&last) if timestamp <= last => {
                return Err(AuthFault::Replayed {
                    link_id,
                    timestamp,
                    last,
                })
            }
            None if timestamp + NEW_STREAM_WINDOW < self.newest => {
                return Err(AuthFault::StaleStream {
                    timestamp,
                    newest: self.newest,
                })
            }
            _ => {}
        }
        self.streams.insert(key, timestamp);
        self.newest = self.newest.max(timestamp);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::MavHeader;

    fn key(b: u8) -> SigningKey {
        SigningKey::from_bytes(&[b; 32]).unwrap()
    }

    fn frame(signer: Option<&mut Signer>, unix_us: u64, sysid: u8) -> MAVLinkV2MessageRaw {
        let msg = mavlink::dialects::common::MavMessage::HEARTBEAT(
            mavlink::dialects::common::HEARTBEAT_DATA::default(),
        );
        let header = MavHeader {
            system_id: u32::from(sysid),
            component_id: crate::mav::proto::COMPANION_COMPID,
            sequence: 0,
        };
        let mut raw = MAVLinkV2MessageRaw::new();
        match signer {
            Some(s) => {
                raw.serialize_message_for_signing(header, &msg);
                s.sign(unix_us, &mut raw);
            }
            None => raw.serialize_message(header, &msg),
        }
        raw
    }

    #[test]
    fn keys_from_bytes_and_passphrases() {
        assert_eq!(
            SigningKey::from_bytes(&[1; 31]),
            Err(SigningError::KeyLength { len: 31 })
        );
        assert_eq!(SigningKey::from_bytes(&[0; 32]), Err(SigningError::ZeroKey));
        // sha256("abc"), the FIPS 180-2 test vector: what MAVProxy derives.
        let k = SigningKey::from_passphrase("abc").unwrap();
        assert_eq!(
            k.bytes()[..8],
            [0xba, 0x78, 0x16, 0xbf, 0x8f, 0x01, 0xcf, 0xea]
        );
        assert_eq!(
            SigningKey::from_passphrase(""),
            Err(SigningError::EmptyPassphrase)
        );
        assert_eq!(
            SigningKey::from_passphrase("clé"),
            Err(SigningError::NonAsciiPassphrase)
        );
        assert_eq!(format!("{k:?}"), "SigningKey(..)");
    }

    #[test]
    fn timestamps_follow_the_clock_never_go_back_and_respect_the_floor() {
        let epoch_us = SIGNING_EPOCH_UNIX_S * 1_000_000;
        assert_eq!(timestamp_from_unix_micros(epoch_us + 1_000), 100);
        assert_eq!(timestamp_from_unix_micros(5), 0);
        let mut s = Signer::new(&SigningConfig {
            key: key(7),
            link_id: 3,
            floor: 0,
        });
        assert_eq!(s.next_timestamp(epoch_us + 1_000), 100);
        // Many frames within 10 µs, then a clock stepping back: still increasing.
        assert_eq!(s.next_timestamp(epoch_us + 1_000), 101);
        assert_eq!(s.next_timestamp(epoch_us + 500), 102);
        assert_eq!(s.next_timestamp(0), 103);
        assert_eq!(s.last_timestamp(), 103);
        assert_eq!(s.watch().load(Ordering::Relaxed), 103);
        // A restart with a persisted reservation starts above it even when
        // the clock is behind.
        let mut r = Signer::new(&SigningConfig {
            key: key(7),
            link_id: 3,
            floor: 5_000,
        });
        assert_eq!(r.last_timestamp(), 0);
        assert_eq!(r.next_timestamp(epoch_us + 1_000), 5_000);
        assert_eq!(r.next_timestamp(epoch_us + 1_000_000), 100_000);
        // Saturates at the 48-bit limit instead of wrapping.
        let mut m = Signer::new(&SigningConfig {
            key: key(7),
            link_id: 0,
            floor: u64::MAX,
        });
        assert_eq!(m.next_timestamp(0), TIMESTAMP_MAX);
    }

    #[test]
    fn verifier_accepts_the_key_and_refuses_unsigned_wrong_and_replayed() {
        let cfg = SigningConfig {
            key: key(9),
            link_id: 1,
            floor: 0,
        };
        let mut s = Signer::new(&cfg);
        let mut v = Verifier::new(key(9));
        let t0 = (SIGNING_EPOCH_UNIX_S + 1000) * 1_000_000;
        let a = frame(Some(&mut s), t0, 1);
        assert_eq!(v.check(Some(&a)), Ok(()));
        assert_eq!(v.streams(), 1);
        // The same frame again is a replay.
        assert!(matches!(
            v.check(Some(&a)),
            Err(AuthFault::Replayed { link_id: 1, .. })
        ));
        let b = frame(Some(&mut s), t0, 1);
        assert_eq!(v.check(Some(&b)), Ok(()));
        assert_eq!(v.check(Some(&frame(None, t0, 1))), Err(AuthFault::Unsigned));
        assert_eq!(v.check(None), Err(AuthFault::Unsigned));
        // Another key: refused, and it does not create a stream.
        let mut other = Signer::new(&SigningConfig {
            key: key(10),
            ..cfg.clone()
        });
        let c = frame(Some(&mut other), t0 + 10_000_000, 2);
        assert_eq!(v.check(Some(&c)), Err(AuthFault::BadSignature));
        assert_eq!(v.streams(), 1);
        // A flipped payload bit breaks the signature (the CRC is not checked here).
        let mut d = frame(Some(&mut s), t0, 1);
        d.as_mut_slice()[10] ^= 1;
        assert_eq!(v.check(Some(&d)), Err(AuthFault::BadSignature));
        // A new stream a minute and more in the past is refused; within it, accepted.
        let mut late = Signer::new(&cfg);
        let old = frame(Some(&mut late), t0 - 61_000_000, 3);
        assert!(matches!(
            v.check(Some(&old)),
            Err(AuthFault::StaleStream { .. })
        ));
        let mut recent = Signer::new(&cfg);
        let ok = frame(Some(&mut recent), t0 - 59_000_000, 4);
        assert_eq!(v.check(Some(&ok)), Ok(()));
        assert_eq!(v.streams(), 2);
    }
}
