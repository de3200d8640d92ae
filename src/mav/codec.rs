//! MAVLink framing without I/O: an [`Encoder`] that turns profile messages
//! into MAVLink 2 (or 1) frames with our system/component id and a sequence
//! counter, and an incremental [`Decoder`] that turns received bytes back
//! into [`Envelope`]s, counting everything it refuses in [`LinkStats`].
//!
//! The decoder accepts MAVLink 1 and 2 frames from byte chunks split anywhere
//! ([`Decoder::push`], for TCP and serial) or from self-contained datagrams
//! ([`Decoder::push_datagram`], for UDP: a frame cut off at the end of a
//! datagram is counted as truncated at once instead of stalling the frames of
//! the next datagram). It finds frame boundaries from the marker, length and
//! incompatibility-flag bytes; the header fields, the CRC check, the payload
//! parsing and the serialisation are rust-mavlink's (`MAVLinkV1MessageRaw`,
//! `MAVLinkV2MessageRaw`, `Message::parse`). Its own buffered reader would
//! serve as well, but it drops bad candidates silently, and the link
//! statistics must count them.
//!
//! Resynchronisation follows rust-mavlink's reader: a rejected candidate is
//! retried from its second byte, so a valid frame hidden behind garbage or a
//! truncated frame is never lost.
//!
//! MAVLink 2 signing ([`super::signing`]) is optional on both sides: an
//! encoder with a [`Signer`] signs every frame; a decoder with a
//! [`Verifier`] refuses every CRC-valid frame that is unsigned (MAVLink 1
//! included), wrongly signed or replayed, consuming it whole (it is a real
//! frame, only not ours to trust) and counting it in [`LinkStats::unsigned`],
//! [`LinkStats::bad_signature`] or [`LinkStats::replayed`]. Without a
//! verifier signed frames are accepted unverified, as MAVLink allows.

use std::collections::{HashMap, VecDeque};
use std::marker::PhantomData;

use mavlink::consts;
use mavlink::{
    MAVLinkV1MessageRaw, MAVLinkV2MessageRaw, MavHeader, MavlinkVersion, MAV_STX, MAV_STX_V2,
};

use super::map::{
    self, EncodeError, Inbound, MapFault, Outbound, ParseFault, Refusal, WireMessage,
};
use super::proto::Envelope;
use super::signing::{AuthFault, Signer, Verifier};

/// MAVLink protocol version of a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Version {
    /// MAVLink 1 (marker 0xFE).
    V1,
    /// MAVLink 2 (marker 0xFD).
    V2,
}

impl Version {
    fn mavlink(self) -> MavlinkVersion {
        match self {
            Version::V1 => MavlinkVersion::V1,
            Version::V2 => MavlinkVersion::V2,
        }
    }
}

/// Header of an accepted frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FrameHeader {
    /// Protocol version.
    pub version: Version,
    /// Packet sequence number.
    pub seq: u8,
    /// Sender system id.
    pub sysid: u8,
    /// Sender component id.
    pub compid: u8,
    /// Message id.
    pub msgid: u32,
    /// The frame carries a MAVLink 2 signature (verified when the decoder has a key).
    pub signed: bool,
}

/// Where the frame starting at a marker ends, as far as the bytes tell.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Extent {
    /// A complete frame needs `need` bytes; fewer are here.
    Incomplete {
        /// Total frame length, or the header prefix length when even the
        /// length byte is missing.
        need: usize,
    },
    /// MAVLink 2 incompatibility flags this decoder does not support
    /// (anything but SIGNED; rust-mavlink's non-standard 32-bit system ids
    /// are refused too, our ids are u8).
    BadFlags(u8),
    /// A frame of this version and total length.
    Frame(Version, usize),
    /// The bytes do not start with a MAVLink marker.
    NoMarker,
}

/// The extent of the frame at the start of `bytes` (which must start with a marker).
pub(crate) fn extent(bytes: &[u8]) -> Extent {
    let version = match bytes.first() {
        Some(&MAV_STX) => Version::V1,
        Some(&MAV_STX_V2) => Version::V2,
        _ => return Extent::NoMarker,
    };
    let prefix = match version {
        Version::V1 => consts::PAYLOAD_LEN_OFFSET + 1,
        Version::V2 => consts::v2::INCOMPAT_FLAGS_OFFSET + 1,
    };
    if bytes.len() < prefix {
        return Extent::Incomplete { need: prefix };
    }
    let payload = usize::from(bytes[consts::PAYLOAD_LEN_OFFSET]);
    let len = match version {
        Version::V1 => consts::STX_SIZE + consts::v1::HEADER_SIZE + payload + consts::CHECKSUM_SIZE,
        Version::V2 => {
            let flags = bytes[consts::v2::INCOMPAT_FLAGS_OFFSET];
            if flags & !consts::v2::IFLAG_SIGNED != 0 {
                return Extent::BadFlags(flags);
            }
            let signature = if flags & consts::v2::IFLAG_SIGNED != 0 {
                consts::v2::SIGNATURE_SIZE
            } else {
                0
            };
            consts::STX_SIZE
                + consts::v2::MIN_HEADER_SIZE
                + payload
                + consts::CHECKSUM_SIZE
                + signature
        }
    };
    if bytes.len() < len {
        Extent::Incomplete { need: len }
    } else {
        Extent::Frame(version, len)
    }
}

/// Why received bytes did not yield a profile message. Every candidate frame
/// the decoder looks at ends in exactly one `Ok` or one of these.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum DecodeError {
    /// A complete candidate of a known message whose checksum does not match.
    #[error("bad CRC on a candidate frame of message id {msgid}")]
    BadCrc {
        /// Message id in the candidate's header.
        msgid: u32,
    },
    /// A complete candidate whose message id the common dialect does not
    /// define (a foreign dialect, or garbage); its CRC cannot be checked.
    #[error("unknown message id {msgid}")]
    UnknownMessage {
        /// Message id in the candidate's header.
        msgid: u32,
    },
    /// MAVLink 2 incompatibility flags other than SIGNED.
    #[error("unsupported MAVLink 2 incompatibility flags {flags:#04x}")]
    UnsupportedFlags {
        /// The flags byte.
        flags: u8,
    },
    /// A frame cut off by the end of its datagram.
    #[error("truncated frame: {have} of {need} bytes")]
    Truncated {
        /// Bytes present.
        have: usize,
        /// Bytes the header asks for.
        need: usize,
    },
    /// A CRC-valid frame refused by the signing check.
    #[error("message id {msgid} from {sysid}:{compid} refused by signing: {fault}")]
    Unauthenticated {
        /// Sender system id (as claimed).
        sysid: u8,
        /// Sender component id (as claimed).
        compid: u8,
        /// Message id.
        msgid: u32,
        /// What is wrong with the signature.
        fault: AuthFault,
    },
    /// A CRC-valid frame whose payload rust-mavlink cannot parse.
    #[error("cannot parse message id {msgid}: {reason}")]
    Parse {
        /// Message id.
        msgid: u32,
        /// rust-mavlink's reason (e.g. an invalid enum value).
        reason: String,
    },
    /// A valid MAVLink message that this side of the profile does not use.
    #[error("{message} from {sysid}:{compid} is outside the planar profile")]
    OutsideProfile {
        /// Sender system id.
        sysid: u8,
        /// Sender component id.
        compid: u8,
        /// MAVLink message name.
        message: &'static str,
    },
    /// A profile message with a value that must not be applied.
    #[error("{message} from {sysid}:{compid} refused: {reason}")]
    Refused {
        /// Sender system id.
        sysid: u8,
        /// Sender component id.
        compid: u8,
        /// MAVLink message name.
        message: &'static str,
        /// What is wrong with it.
        reason: Refusal,
    },
}

/// Counters of one receiving link. Invariants (checked by the tests):
/// `candidates() == frames + bad_crc + unknown_id + bad_flags + truncated + auth_refused()`,
/// `frames == decoded + parse_errors + outside_profile + refused`,
/// `bytes == skipped_bytes + framed_bytes + pending` (see [`Decoder::pending`]).
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct LinkStats {
    /// Bytes pushed into the decoder.
    pub bytes: u64,
    /// Bytes outside any accepted frame (garbage, and the marker byte of every rejected candidate).
    pub skipped_bytes: u64,
    /// Bytes of accepted frames.
    pub framed_bytes: u64,
    /// CRC-valid frames ("received").
    pub frames: u64,
    /// Of those, MAVLink 1.
    pub v1_frames: u64,
    /// Of those, signed MAVLink 2 (signature verified when the decoder has a key).
    pub signed_frames: u64,
    /// Frames delivered as profile messages.
    pub decoded: u64,
    /// Candidates of known messages with a wrong checksum.
    pub bad_crc: u64,
    /// Candidates with a message id the dialect does not define.
    pub unknown_id: u64,
    /// Candidates with unsupported incompatibility flags.
    pub bad_flags: u64,
    /// Candidates cut off by the end of a datagram.
    pub truncated: u64,
    /// CRC-valid frames whose payload did not parse.
    pub parse_errors: u64,
    /// Valid messages outside this side's profile.
    pub outside_profile: u64,
    /// Profile messages refused for non-finite or out-of-range values.
    pub refused: u64,
    /// With a key: CRC-valid frames refused for carrying no signature (MAVLink 1 included).
    pub unsigned: u64,
    /// With a key: CRC-valid frames whose signature does not match it.
    pub bad_signature: u64,
    /// With a key: correctly signed frames with an old timestamp (replays, stale streams).
    pub replayed: u64,
    /// Frames lost according to sequence-number gaps (per sender).
    pub dropped: u64,
    /// Frames repeating the previous sequence number of their sender.
    pub duplicate_seq: u64,
    /// Frames arriving with an older sequence number than their sender's last.
    pub reordered_seq: u64,
}

impl LinkStats {
    /// Candidate frames looked at.
    pub fn candidates(&self) -> u64 {
        self.frames
            + self.bad_crc
            + self.unknown_id
            + self.bad_flags
            + self.truncated
            + self.auth_refused()
    }

    /// CRC-valid frames the signing check refused.
    pub fn auth_refused(&self) -> u64 {
        self.unsigned + self.bad_signature + self.replayed
    }

    /// Everything counted as a reception error: rejected candidates and unparsable payloads.
    pub fn errors(&self) -> u64 {
        self.bad_crc + self.unknown_id + self.bad_flags + self.truncated + self.parse_errors
    }
}

/// Sequence tracking of one (system, component).
#[derive(Clone, Copy, Debug)]
struct SeqTrack {
    last: u8,
    /// Consecutive frames that looked older than `last`.
    behind: u8,
}

/// After this many consecutive "older" sequence numbers the sender is taken
/// to have restarted (or more than half the sequence space was lost), and
/// tracking resynchronises instead of calling every later frame reordered.
const SEQ_RESYNC: u8 = 4;

/// Incremental MAVLink decoder for profile messages of type `M`
/// ([`super::proto::VehicleMsg`] on the companion, [`super::proto::CompanionMsg`] on the vehicle).
pub struct Decoder<M> {
    buf: Vec<u8>,
    pos: usize,
    /// Offsets in `buf` where pushed datagrams end, oldest first.
    ends: VecDeque<usize>,
    last: Option<(usize, usize)>,
    last_header: Option<FrameHeader>,
    raw1: MAVLinkV1MessageRaw,
    raw2: MAVLinkV2MessageRaw,
    seqs: HashMap<(u8, u8), SeqTrack>,
    verifier: Option<Verifier>,
    stats: LinkStats,
    _msg: PhantomData<fn() -> M>,
}

impl<M: Inbound> Default for Decoder<M> {
    fn default() -> Self {
        Self::new()
    }
}

impl<M: Inbound> Decoder<M> {
    /// An empty decoder.
    pub fn new() -> Self {
        Decoder {
            buf: Vec::with_capacity(2 * consts::MAX_FRAME_SIZE),
            pos: 0,
            ends: VecDeque::new(),
            last: None,
            last_header: None,
            raw1: MAVLinkV1MessageRaw::new(),
            raw2: MAVLinkV2MessageRaw::new(),
            seqs: HashMap::new(),
            verifier: None,
            stats: LinkStats::default(),
            _msg: PhantomData,
        }
    }

    /// Requires every frame from now on to be signed with the verifier's key
    /// (`None`: accept unsigned frames again).
    pub fn set_verifier(&mut self, verifier: Option<Verifier>) {
        self.verifier = verifier;
    }

    /// The signing check, if any.
    pub fn verifier(&self) -> Option<&Verifier> {
        self.verifier.as_ref()
    }

    /// Appends a chunk of a byte stream (TCP, serial): frames may be split
    /// anywhere across chunks.
    pub fn push(&mut self, bytes: &[u8]) {
        self.compact();
        self.buf.extend_from_slice(bytes);
        self.stats.bytes += bytes.len() as u64;
    }

    /// Appends one datagram (UDP). A frame is never continued across
    /// datagrams: a frame cut off at its end is reported as truncated.
    pub fn push_datagram(&mut self, bytes: &[u8]) {
        self.push(bytes);
        self.ends.push_back(self.buf.len());
    }

    /// Bytes received but not yet judged (part of a frame still arriving).
    pub fn pending(&self) -> usize {
        self.buf.len() - self.pos
    }

    /// The counters.
    pub fn stats(&self) -> &LinkStats {
        &self.stats
    }

    /// The raw bytes of the frame behind the last item [`Self::next`]
    /// returned, when that item came from a CRC-valid frame (delivered or
    /// not): what a .tlog records.
    pub fn last_frame(&self) -> Option<&[u8]> {
        self.last.map(|(a, b)| &self.buf[a..b])
    }

    /// The header of that frame.
    pub fn last_header(&self) -> Option<FrameHeader> {
        self.last.and(self.last_header)
    }

    /// The next message or decoding error, or `None` until more bytes are pushed.
    #[allow(clippy::should_implement_trait)] // `next` borrows `self` for `last_frame`, like a lending iterator
    pub fn next(&mut self) -> Option<Result<Envelope<M>, DecodeError>> {
        self.last = None;
        loop {
            while self.ends.front().is_some_and(|&e| e <= self.pos) {
                self.ends.pop_front();
            }
            let (limit, datagram) = match self.ends.front() {
                Some(&e) => (e, true),
                None => (self.buf.len(), false),
            };
            let window = &self.buf[self.pos..limit];
            let Some(skip) = window.iter().position(|&b| b == MAV_STX || b == MAV_STX_V2) else {
                self.stats.skipped_bytes += window.len() as u64;
                self.pos = limit;
                if datagram {
                    continue;
                }
                return None;
            };
            self.stats.skipped_bytes += skip as u64;
            self.pos += skip;
            match extent(&self.buf[self.pos..limit]) {
                Extent::Incomplete { need } => {
                    if !datagram {
                        return None;
                    }
                    let have = limit - self.pos;
                    self.reject();
                    self.stats.truncated += 1;
                    return Some(Err(DecodeError::Truncated { have, need }));
                }
                Extent::BadFlags(flags) => {
                    self.reject();
                    self.stats.bad_flags += 1;
                    return Some(Err(DecodeError::UnsupportedFlags { flags }));
                }
                Extent::Frame(version, len) => return Some(self.accept(version, len)),
                // The scan stopped at a marker, so this cannot happen; skipping
                // the byte keeps the decoder total anyway.
                Extent::NoMarker => self.reject(),
            }
        }
    }

    /// Skips the marker of a rejected candidate.
    fn reject(&mut self) {
        self.pos += 1;
        self.stats.skipped_bytes += 1;
    }

    fn compact(&mut self) {
        self.last = None;
        if self.pos == 0 {
            return;
        }
        self.buf.drain(..self.pos);
        for e in self.ends.iter_mut() {
            *e = e.saturating_sub(self.pos);
        }
        self.pos = 0;
    }

    /// Judges the complete candidate of `len` bytes at `pos`.
    fn accept(&mut self, version: Version, len: usize) -> Result<Envelope<M>, DecodeError> {
        let frame = &self.buf[self.pos..self.pos + len];
        let (header, crc_ok) = match version {
            Version::V1 => {
                self.raw1.as_mut_slice()[..len].copy_from_slice(frame);
                let r = &self.raw1;
                let msgid = u32::from(r.message_id());
                let header = FrameHeader {
                    version,
                    seq: r.sequence(),
                    sysid: r.system_id(),
                    compid: r.component_id(),
                    msgid,
                    signed: false,
                };
                (
                    header,
                    r.has_valid_crc_with_extra_crc(map::extra_crc(msgid)),
                )
            }
            Version::V2 => {
                self.raw2.as_mut_slice()[..len].copy_from_slice(frame);
                let r = &self.raw2;
                let msgid = r.message_id();
                let header = FrameHeader {
                    version,
                    seq: r.sequence(),
                    // `extent` refused 32-bit system ids, so this is the u8 header byte.
                    sysid: r.system_id() as u8,
                    compid: r.component_id(),
                    msgid,
                    signed: r.incompatibility_flags() & consts::v2::IFLAG_SIGNED != 0,
                };
                (
                    header,
                    r.has_valid_crc_with_extra_crc(map::extra_crc(msgid)),
                )
            }
        };
        if !crc_ok {
            self.reject();
            return Err(if map::is_known(header.msgid) {
                self.stats.bad_crc += 1;
                DecodeError::BadCrc {
                    msgid: header.msgid,
                }
            } else {
                self.stats.unknown_id += 1;
                DecodeError::UnknownMessage {
                    msgid: header.msgid,
                }
            });
        }

        self.last = Some((self.pos, self.pos + len));
        self.last_header = Some(header);
        if let Some(v) = &mut self.verifier {
            let raw = match version {
                Version::V1 => None,
                Version::V2 => Some(&self.raw2),
            };
            if let Err(fault) = v.check(raw) {
                // A whole, CRC-valid frame: skipped as one, never rescanned.
                self.pos += len;
                self.stats.skipped_bytes += len as u64;
                match fault {
                    AuthFault::Unsigned => self.stats.unsigned += 1,
                    AuthFault::BadSignature => self.stats.bad_signature += 1,
                    AuthFault::Replayed { .. } | AuthFault::StaleStream { .. } => {
                        self.stats.replayed += 1
                    }
                }
                return Err(DecodeError::Unauthenticated {
                    sysid: header.sysid,
                    compid: header.compid,
                    msgid: header.msgid,
                    fault,
                });
            }
        }
        self.pos += len;
        self.stats.frames += 1;
        self.stats.framed_bytes += len as u64;
        match version {
            Version::V1 => self.stats.v1_frames += 1,
            Version::V2 if header.signed => self.stats.signed_frames += 1,
            Version::V2 => {}
        }
        self.track_sequence(&header);

        let payload = match version {
            Version::V1 => self.raw1.payload(),
            Version::V2 => self.raw2.payload(),
        };
        let wire = match WireMessage::parse(version.mavlink(), header.msgid, payload) {
            Ok(w) => w,
            Err(fault) => {
                self.stats.parse_errors += 1;
                let reason = match fault {
                    ParseFault::Unknown => "not in the common dialect".to_string(),
                    ParseFault::Invalid(r) => r,
                };
                return Err(DecodeError::Parse {
                    msgid: header.msgid,
                    reason,
                });
            }
        };
        let message = wire.name();
        match M::from_wire(wire) {
            Ok(msg) => {
                self.stats.decoded += 1;
                Ok(Envelope {
                    sysid: header.sysid,
                    compid: header.compid,
                    msg,
                })
            }
            Err(MapFault::OutsideProfile) => {
                self.stats.outside_profile += 1;
                Err(DecodeError::OutsideProfile {
                    sysid: header.sysid,
                    compid: header.compid,
                    message,
                })
            }
            Err(MapFault::Refused(reason)) => {
                self.stats.refused += 1;
                Err(DecodeError::Refused {
                    sysid: header.sysid,
                    compid: header.compid,
                    message,
                    reason,
                })
            }
        }
    }

    fn track_sequence(&mut self, h: &FrameHeader) {
        let key = (h.sysid, h.compid);
        let Some(t) = self.seqs.get_mut(&key) else {
            self.seqs.insert(
                key,
                SeqTrack {
                    last: h.seq,
                    behind: 0,
                },
            );
            return;
        };
        let step = h.seq.wrapping_sub(t.last);
        if step == 0 {
            self.stats.duplicate_seq += 1;
        } else if step < 128 {
            self.stats.dropped += u64::from(step - 1);
            *t = SeqTrack {
                last: h.seq,
                behind: 0,
            };
        } else {
            t.behind += 1;
            if t.behind >= SEQ_RESYNC {
                *t = SeqTrack {
                    last: h.seq,
                    behind: 0,
                };
            } else {
                self.stats.reordered_seq += 1;
            }
        }
    }
}

/// Turns profile messages into MAVLink frames from one (system, component),
/// numbering them with a wrapping sequence counter.
pub struct Encoder {
    sysid: u8,
    compid: u8,
    seq: u8,
    version: Version,
    frames: u64,
    signer: Option<Signer>,
    raw1: MAVLinkV1MessageRaw,
    raw2: MAVLinkV2MessageRaw,
}

impl Encoder {
    /// A MAVLink 2 encoder.
    pub fn new(sysid: u8, compid: u8) -> Self {
        Self::with_version(sysid, compid, Version::V2)
    }

    /// An encoder for the given protocol version.
    pub fn with_version(sysid: u8, compid: u8, version: Version) -> Self {
        Encoder {
            sysid,
            compid,
            seq: 0,
            version,
            frames: 0,
            signer: None,
            raw1: MAVLinkV1MessageRaw::new(),
            raw2: MAVLinkV2MessageRaw::new(),
        }
    }

    /// Signs every MAVLink 2 frame from now on (`None`: unsigned again).
    pub fn set_signer(&mut self, signer: Option<Signer>) {
        self.signer = signer;
    }

    /// The signer, if frames are signed.
    pub fn signer(&self) -> Option<&Signer> {
        self.signer.as_ref()
    }

    /// Changes the sender identity (e.g. once the vehicle's system id is known).
    pub fn set_identity(&mut self, sysid: u8, compid: u8) {
        self.sysid = sysid;
        self.compid = compid;
    }

    /// Changes the protocol version of the frames that follow (the sequence
    /// counter is shared, as MAVLink requires of one sender).
    pub fn set_version(&mut self, version: Version) {
        self.version = version;
    }

    /// The protocol version of the frames written.
    pub fn version(&self) -> Version {
        self.version
    }

    /// (system id, component id) written into frames.
    pub fn identity(&self) -> (u8, u8) {
        (self.sysid, self.compid)
    }

    /// The sequence number the next frame will carry.
    pub fn next_sequence(&self) -> u8 {
        self.seq
    }

    /// Frames encoded so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Appends one frame for `msg` to `out` and returns its length.
    /// Non-finite or out-of-range fields are an error and consume no sequence number.
    /// A signed frame's timestamp goes on from the last one (see [`Self::encode_at`]).
    pub fn encode<M: Outbound>(
        &mut self,
        msg: &M,
        out: &mut Vec<u8>,
    ) -> Result<usize, EncodeError> {
        self.encode_inner(0, msg, true, out)
    }

    /// Like [`Self::encode`] at UNIX time `unix_us` \[µs\], which a signed
    /// frame's timestamp follows ([`Signer::next_timestamp`]).
    pub fn encode_at<M: Outbound>(
        &mut self,
        unix_us: u64,
        msg: &M,
        out: &mut Vec<u8>,
    ) -> Result<usize, EncodeError> {
        self.encode_inner(unix_us, msg, true, out)
    }

    /// Like [`Self::encode`] but puts non-finite and out-of-range values on
    /// the wire as they are. For fault-injection tests of receivers only.
    pub fn encode_unchecked<M: Outbound>(
        &mut self,
        msg: &M,
        out: &mut Vec<u8>,
    ) -> Result<usize, EncodeError> {
        self.encode_inner(0, msg, false, out)
    }

    fn encode_inner<M: Outbound>(
        &mut self,
        unix_us: u64,
        msg: &M,
        checked: bool,
        out: &mut Vec<u8>,
    ) -> Result<usize, EncodeError> {
        let wire = msg.to_wire(checked)?;
        let header = MavHeader {
            system_id: u32::from(self.sysid),
            component_id: self.compid,
            sequence: self.seq,
        };
        let bytes = match self.version {
            Version::V1 => {
                if self.signer.is_some() {
                    return Err(EncodeError::Unsignable {
                        message: wire.name(),
                    });
                }
                wire.serialize_v1(header, &mut self.raw1)?;
                self.raw1.raw_bytes()
            }
            Version::V2 => {
                match &mut self.signer {
                    Some(signer) => {
                        wire.serialize_v2_for_signing(header, &mut self.raw2);
                        signer.sign(unix_us, &mut self.raw2);
                    }
                    None => wire.serialize_v2(header, &mut self.raw2),
                }
                self.raw2.raw_bytes()
            }
        };
        out.extend_from_slice(bytes);
        self.seq = self.seq.wrapping_add(1);
        self.frames += 1;
        Ok(bytes.len())
    }
}

#[cfg(test)]
mod tests;
