//! `.tlog` telemetry logs as MAVProxy and pymavlink write and read them: a
//! sequence of records, each an 8-byte big-endian UNIX timestamp \[µs\]
//! followed by one raw MAVLink 1 or 2 frame.
//!
//! [`TlogWriter`] buffers and is flushed explicitly (and on drop, best
//! effort); [`TlogReader`] reads a log back, naming the byte offset of
//! whatever is wrong with a corrupt one.

use std::fs::File;
use std::io::{self, BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use super::codec::{extent, Extent};

/// Bytes of the timestamp in front of every frame.
pub const TIMESTAMP_LEN: usize = 8;

/// Something wrong with writing or reading a .tlog.
#[derive(Debug, thiserror::Error)]
pub enum TlogError {
    /// The file could not be created or opened.
    #[error("cannot open tlog {path}")]
    Open {
        /// The file.
        path: PathBuf,
        /// Why.
        source: io::Error,
    },
    /// Reading or writing failed.
    #[error("tlog I/O error")]
    Io(#[from] io::Error),
    /// `write` was given bytes that are not exactly whole MAVLink frames.
    #[error("not a whole MAVLink frame: {reason}")]
    NotAFrame {
        /// What is wrong.
        reason: String,
    },
    /// A record does not start a MAVLink frame after its timestamp.
    #[error("tlog record at byte {offset}: {reason}")]
    Corrupt {
        /// Byte offset of the record in the file.
        offset: u64,
        /// What is wrong.
        reason: String,
    },
    /// The log ends inside a record.
    #[error("tlog ends inside the record at byte {offset}")]
    Truncated {
        /// Byte offset of the record in the file.
        offset: u64,
    },
}

/// µs since the UNIX epoch (0 for times before it).
pub fn unix_micros(t: SystemTime) -> u64 {
    t.duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as u64)
}

/// Buffered .tlog writer.
pub struct TlogWriter<W: Write> {
    out: BufWriter<W>,
    records: u64,
}

impl TlogWriter<File> {
    /// Creates (truncates) the file at `path`.
    pub fn create(path: &Path) -> Result<Self, TlogError> {
        let f = File::create(path).map_err(|source| TlogError::Open {
            path: path.to_owned(),
            source,
        })?;
        Ok(Self::new(f))
    }
}

impl<W: Write> TlogWriter<W> {
    /// A writer onto `inner`.
    pub fn new(inner: W) -> Self {
        TlogWriter {
            out: BufWriter::with_capacity(64 * 1024, inner),
            records: 0,
        }
    }

    /// Records one frame received or sent at `unix_us` [µs since the UNIX epoch].
    pub fn write(&mut self, unix_us: u64, frame: &[u8]) -> Result<(), TlogError> {
        match extent(frame) {
            Extent::Frame(_, len) if len == frame.len() => {}
            Extent::Frame(_, len) => {
                return Err(TlogError::NotAFrame {
                    reason: format!("{} bytes where the header announces {len}", frame.len()),
                })
            }
            Extent::Incomplete { need } => {
                return Err(TlogError::NotAFrame {
                    reason: format!("{} of {need} bytes", frame.len()),
                })
            }
            Extent::BadFlags(f) => {
                return Err(TlogError::NotAFrame {
                    reason: format!("unsupported incompatibility flags {f:#04x}"),
                })
            }
            Extent::NoMarker => {
                return Err(TlogError::NotAFrame {
                    reason: "no MAVLink marker".into(),
                })
            }
        }
        self.out.write_all(&unix_us.to_be_bytes())?;
        self.out.write_all(frame)?;
        self.records += 1;
        Ok(())
    }

    /// Records every frame of `frames` (whole frames back to back, e.g. an
    /// encoder's output buffer) with the same time stamp.
    pub fn write_all(&mut self, unix_us: u64, mut frames: &[u8]) -> Result<(), TlogError> {
        while !frames.is_empty() {
            let len = match extent(frames) {
                Extent::Frame(_, len) => len,
                _ => frames.len(),
            };
            self.write(unix_us, &frames[..len])?;
            frames = &frames[len..];
        }
        Ok(())
    }

    /// Records written so far.
    pub fn records(&self) -> u64 {
        self.records
    }

    /// Pushes buffered records to the underlying writer.
    pub fn flush(&mut self) -> Result<(), TlogError> {
        self.out.flush()?;
        Ok(())
    }

    /// Flushes and returns the underlying writer.
    pub fn into_inner(self) -> Result<W, TlogError> {
        self.out
            .into_inner()
            .map_err(|e| TlogError::Io(e.into_error()))
    }
}

/// One record of a .tlog.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TlogRecord {
    /// Time stamp [µs since the UNIX epoch].
    pub unix_us: u64,
    /// The raw frame.
    pub frame: Vec<u8>,
}

/// Reads the records of a .tlog in order.
pub struct TlogReader<R: Read> {
    inner: BufReader<R>,
    offset: u64,
    failed: bool,
}

impl TlogReader<File> {
    /// Opens the file at `path`.
    pub fn open(path: &Path) -> Result<Self, TlogError> {
        let f = File::open(path).map_err(|source| TlogError::Open {
            path: path.to_owned(),
            source,
        })?;
        Ok(Self::new(f))
    }
}

impl<R: Read> TlogReader<R> {
    /// A reader over `inner`.
    pub fn new(inner: R) -> Self {
        TlogReader {
            inner: BufReader::new(inner),
            offset: 0,
            failed: false,
        }
    }

    /// Fills `buf`; `Ok(false)` on a clean end of input before the first byte.
    fn fill(&mut self, buf: &mut [u8], start: u64) -> Result<bool, TlogError> {
        let mut got = 0;
        while got < buf.len() {
            match self.inner.read(&mut buf[got..]) {
                Ok(0) if got == 0 => return Ok(false),
                Ok(0) => return Err(TlogError::Truncated { offset: start }),
                Ok(n) => got += n,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return Err(e.into()),
            }
        }
        Ok(true)
    }

    fn read_record(&mut self) -> Result<Option<TlogRecord>, TlogError> {
        let start = self.offset;
        let mut ts = [0u8; TIMESTAMP_LEN];
        if !self.fill(&mut ts, start)? {
            return Ok(None);
        }
        // Marker, length and (MAVLink 2) flags decide the frame length; every
        // frame is longer than these three bytes.
        let mut frame = vec![0u8; 3];
        if !self.fill(&mut frame, start)? {
            return Err(TlogError::Truncated { offset: start });
        }
        let len = match extent(&frame) {
            Extent::Incomplete { need } => need,
            Extent::Frame(_, len) => len,
            Extent::BadFlags(f) => {
                return Err(TlogError::Corrupt {
                    offset: start,
                    reason: format!("unsupported MAVLink 2 incompatibility flags {f:#04x}"),
                })
            }
            Extent::NoMarker => {
                return Err(TlogError::Corrupt {
                    offset: start,
                    reason: format!(
                        "byte {:#04x} where a MAVLink marker should follow the time stamp",
                        frame[0]
                    ),
                })
            }
        };
        frame.resize(len, 0);
        if !self.fill(&mut frame[3..], start)? {
            return Err(TlogError::Truncated { offset: start });
        }
        self.offset += (TIMESTAMP_LEN + len) as u64;
        Ok(Some(TlogRecord {
            unix_us: u64::from_be_bytes(ts),
            frame,
        }))
    }
}

impl<R: Read> Iterator for TlogReader<R> {
    type Item = Result<TlogRecord, TlogError>;

    /// The next record; after an error, `None`.
    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        match self.read_record() {
            Ok(r) => r.map(Ok),
            Err(e) => {
                self.failed = true;
                Some(Err(e))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mav::codec::{Decoder, Encoder, Version};
    use crate::mav::proto::{CompanionMsg, VehicleMsg};

    fn frames() -> Vec<Vec<u8>> {
        let mut v2 = Encoder::new(1, 1);
        let mut v1 = Encoder::with_version(1, crate::mav::proto::COMPANION_COMPID, Version::V1);
        let mut out = Vec::new();
        for i in 0..5u32 {
            let mut f = Vec::new();
            v2.encode(
                &VehicleMsg::Attitude {
                    time_boot_ms: i * 16,
                    pitch: 0.1,
                    pitch_rate: 0.0,
                },
                &mut f,
            )
            .unwrap();
            out.push(f);
            let mut f = Vec::new();
            v1.encode(&CompanionMsg::Heartbeat, &mut f).unwrap();
            out.push(f);
        }
        out
    }

    #[test]
    fn write_then_read_back() {
        let fs = frames();
        let mut w = TlogWriter::new(Vec::new());
        for (i, f) in fs.iter().enumerate() {
            w.write(1_700_000_000_000_000 + i as u64 * 1000, f).unwrap();
        }
        assert_eq!(w.records(), fs.len() as u64);
        let bytes = w.into_inner().unwrap();
        assert_eq!(&bytes[..8], &1_700_000_000_000_000u64.to_be_bytes());
        let back: Vec<TlogRecord> = TlogReader::new(&bytes[..])
            .collect::<Result<_, _>>()
            .unwrap();
        assert_eq!(back.len(), fs.len());
        for (i, (r, f)) in back.iter().zip(&fs).enumerate() {
            assert_eq!(r.unix_us, 1_700_000_000_000_000 + i as u64 * 1000);
            assert_eq!(&r.frame, f);
        }
        let mut d = Decoder::<VehicleMsg>::new();
        for r in &back {
            d.push(&r.frame);
        }
        let mut n = 0;
        while let Some(item) = d.next() {
            n += usize::from(item.is_ok());
        }
        assert_eq!(
            n, 5,
            "the vehicle messages decode; the companion heartbeats are outside its profile"
        );
    }

    #[test]
    fn write_all_splits_an_encoder_buffer() {
        let all: Vec<u8> = frames().concat();
        let mut w = TlogWriter::new(Vec::new());
        w.write_all(42, &all).unwrap();
        assert_eq!(w.records(), 10);
        let bytes = w.into_inner().unwrap();
        assert_eq!(bytes.len(), all.len() + 10 * TIMESTAMP_LEN);
    }

    #[test]
    fn files_round_trip_and_flush() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("flight.tlog");
        let mut w = TlogWriter::create(&path).unwrap();
        for f in frames() {
            w.write(7, &f).unwrap();
        }
        w.flush().unwrap();
        let back: Vec<TlogRecord> = TlogReader::open(&path)
            .unwrap()
            .collect::<Result<_, _>>()
            .unwrap();
        let n = back.len();
        assert_eq!(n, 10);
        assert!(matches!(
            TlogReader::open(&dir.path().join("missing.tlog")),
            Err(TlogError::Open { .. })
        ));
    }

    #[test]
    fn refuses_what_is_not_a_frame() {
        let f = &frames()[0];
        let mut w = TlogWriter::new(Vec::new());
        assert!(matches!(
            w.write(0, &f[..f.len() - 1]),
            Err(TlogError::NotAFrame { .. })
        ));
        let mut long = f.clone();
        long.push(0);
        assert!(matches!(
            w.write(0, &long),
            Err(TlogError::NotAFrame { .. })
        ));
        assert!(matches!(
            w.write(0, b"hello"),
            Err(TlogError::NotAFrame { .. })
        ));
        assert!(matches!(w.write(0, &[]), Err(TlogError::NotAFrame { .. })));
        assert_eq!(w.records(), 0);
    }

    #[test]
    fn corrupt_logs_name_the_offset() {
        let fs = frames();
        let mut w = TlogWriter::new(Vec::new());
        for f in &fs[..3] {
            w.write(1, f).unwrap();
        }
        let good = w.into_inner().unwrap();
        let second = (TIMESTAMP_LEN + fs[0].len()) as u64;

        let mut bad_marker = good.clone();
        bad_marker[second as usize + TIMESTAMP_LEN] = 0x00;
        let r: Vec<_> = TlogReader::new(&bad_marker[..]).collect();
        assert_eq!(r.len(), 2);
        assert!(matches!(r[1], Err(TlogError::Corrupt { offset, .. }) if offset == second));

        for cut in [
            good.len() - 1,
            second as usize + 3,
            second as usize + TIMESTAMP_LEN + 1,
        ] {
            let r: Vec<_> = TlogReader::new(&good[..cut]).collect();
            assert!(
                matches!(r.last(), Some(Err(TlogError::Truncated { .. }))),
                "cut at {cut}"
            );
        }
        assert_eq!(TlogReader::new(&[][..]).count(), 0);
    }
}
