//! MAVLink 2 signing at the I/O edge: the validated signing settings of a
//! command that talks MAVLink ([`LinkSigning`], from a key file or a
//! MAVProxy passphrase, a link id and an optional timestamp file), the
//! persisted signing timestamp ([`TimestampKeeper`], renewed beside a
//! driver's run) and the drivers that sign ([`enable`], [`signer_for`],
//! [`companion_driver`]). The signing policy itself is
//! [`crate::mav::signing`].
//!
//! Errors name the command-line flag a setting came from, so a command
//! reports them as they are.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, SystemTime};

use crate::companion::Companion;
use crate::io::{Driver, DriverOptions, Endpoint, Link};
use crate::mav::proto::COMPANION_COMPID;
use crate::mav::signing::{
    timestamp_from_unix_micros, Signer, SigningConfig, SigningError, SigningKey,
};
use crate::mav::tlog::{unix_micros, TlogWriter};
use crate::mav::Encoder;

/// How far ahead of the last used timestamp the file's reservation is put
/// (10 minutes in 10 µs units).
pub const RESERVATION: u64 = 10 * 60 * 100_000;
/// The reservation is renewed when less than this is left (5 minutes).
const RENEW_BELOW: u64 = 5 * 60 * 100_000;
/// How often the reservation is looked at.
const CHECK_EVERY: Duration = Duration::from_secs(1);

/// A signing timestamp file that could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum TimestampFileError {
    /// The file holds something other than a decimal number.
    #[error("expected a decimal signing timestamp, got {text:?}")]
    NotANumber {
        /// What the file holds (trimmed).
        text: String,
        /// Why it is not a number.
        source: std::num::ParseIntError,
    },
    /// The file exists but could not be read.
    #[error(transparent)]
    Read(std::io::Error),
    /// The file (or its temporary twin) could not be written.
    #[error("writing {path}")]
    Write {
        /// The file written.
        path: String,
        /// Why.
        source: std::io::Error,
    },
}

/// Signing settings that cannot be used; each names its flag.
#[derive(Debug, thiserror::Error)]
pub enum SigningSetupError {
    /// The key file could not be read.
    #[error("--sign-key {path}")]
    KeyFile {
        /// The key file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// The key file holds no usable key.
    #[error("--sign-key {path}")]
    Key {
        /// The key file.
        path: String,
        /// Why.
        source: SigningError,
    },
    /// The passphrase makes no usable key.
    #[error("--sign-passphrase")]
    Passphrase(#[source] SigningError),
    /// A timestamp file without a key.
    #[error("--sign-timestamp-file needs --sign-key or --sign-passphrase")]
    TimestampWithoutKey,
    /// The timestamp file could not be read or reserved.
    #[error("--sign-timestamp-file {path}")]
    TimestampFile {
        /// The timestamp file.
        path: String,
        /// Why.
        source: TimestampFileError,
    },
    /// The driver's encoder does not sign.
    #[error("the driver's encoder has no signer: build it with signer_for")]
    NoSigner,
}

/// Where the signing key comes from.
#[derive(Clone, Debug)]
pub enum KeySource {
    /// A file holding the 32-byte raw key.
    File(PathBuf),
    /// MAVProxy's `signing setup TEXT` (SHA-256 of the passphrase).
    Passphrase(String),
}

/// Validated signing settings of one command.
#[derive(Debug, Clone)]
pub struct LinkSigning {
    /// The key, our link id and the floor of our first timestamp.
    pub config: SigningConfig,
    /// Where the timestamp is kept across restarts, if anywhere.
    pub timestamp_file: Option<PathBuf>,
}

impl LinkSigning {
    /// The settings, `None` without a key. Reads the key and the timestamp
    /// file (whose reservation + 1 becomes the floor); writes nothing.
    pub fn load(
        key: Option<&KeySource>,
        link_id: u8,
        timestamp_file: Option<&Path>,
    ) -> Result<Option<LinkSigning>, SigningSetupError> {
        let key = match key {
            Some(KeySource::File(p)) => {
                let path = p.display().to_string();
                let bytes = std::fs::read(p).map_err(|source| SigningSetupError::KeyFile {
                    path: path.clone(),
                    source,
                })?;
                SigningKey::from_bytes(&bytes)
                    .map_err(|source| SigningSetupError::Key { path, source })?
            }
            Some(KeySource::Passphrase(text)) => {
                SigningKey::from_passphrase(text).map_err(SigningSetupError::Passphrase)?
            }
            None if timestamp_file.is_some() => return Err(SigningSetupError::TimestampWithoutKey),
            None => return Ok(None),
        };
        let floor = match timestamp_file {
            Some(p) => read_timestamp(p)
                .map_err(|source| SigningSetupError::TimestampFile {
                    path: p.display().to_string(),
                    source,
                })?
                .map_or(0, |t| t.saturating_add(1)),
            None => 0,
        };
        Ok(Some(LinkSigning {
            config: SigningConfig {
                key,
                link_id,
                floor,
            },
            timestamp_file: timestamp_file.map(Path::to_path_buf),
        }))
    }

    /// `, MAVLink 2 signing on (link id N), ...` for a start-up line, or
    /// nothing without signing.
    pub fn describe(s: Option<&LinkSigning>) -> String {
        s.map_or(String::new(), |s| {
            format!(
                ", MAVLink 2 signing on (link id {}), unsigned frames refused",
                s.config.link_id
            )
        })
    }
}

/// The timestamp stored in `path` (a decimal number), `None` when the file
/// does not exist yet.
pub fn read_timestamp(path: &Path) -> Result<Option<u64>, TimestampFileError> {
    match std::fs::read_to_string(path) {
        Ok(s) => {
            let text = s.trim();
            let t = text
                .parse::<u64>()
                .map_err(|source| TimestampFileError::NotANumber {
                    text: text.to_string(),
                    source,
                })?;
            Ok(Some(t))
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(TimestampFileError::Read(e)),
    }
}

/// Writes `t` to `path` atomically (a temporary file renamed over it).
pub fn write_timestamp(path: &Path, t: u64) -> Result<(), TimestampFileError> {
    let tmp = path.with_extension("tmp");
    let failed = |p: &Path| {
        let path = p.display().to_string();
        move |source| TimestampFileError::Write { path, source }
    };
    std::fs::write(&tmp, format!("{t}\n")).map_err(failed(&tmp))?;
    std::fs::rename(&tmp, path).map_err(failed(path))?;
    Ok(())
}

/// Keeps the persisted reservation ahead of the signer while a command runs.
pub struct TimestampKeeper {
    path: PathBuf,
    last: Arc<AtomicU64>,
    reserved: u64,
}

impl TimestampKeeper {
    /// Reserves [`RESERVATION`] past the first timestamp the signer can use
    /// and writes it, before any frame is signed.
    pub fn start(path: PathBuf, signer: &Signer, floor: u64) -> Result<Self, TimestampFileError> {
        let first = timestamp_from_unix_micros(unix_micros(SystemTime::now())).max(floor);
        let reserved = first.saturating_add(RESERVATION);
        write_timestamp(&path, reserved)?;
        Ok(TimestampKeeper {
            path,
            last: signer.watch(),
            reserved,
        })
    }

    /// Renews the reservation when less than 5 minutes of it are left.
    fn renew(&mut self) -> Result<(), TimestampFileError> {
        let last = self.last.load(Ordering::Relaxed);
        let now = timestamp_from_unix_micros(unix_micros(SystemTime::now()));
        let ahead = last.max(now);
        if ahead.saturating_add(RENEW_BELOW) > self.reserved {
            let r = ahead.saturating_add(RESERVATION);
            write_timestamp(&self.path, r)?;
            self.reserved = r;
        }
        Ok(())
    }

    /// Runs beside the driver; never returns. Only the first failed write
    /// goes to `warn`: a full disk would otherwise repeat it every second.
    pub async fn keep(&mut self, warn: fn(TimestampFileError)) {
        let mut warned = false;
        loop {
            tokio::time::sleep(CHECK_EVERY).await;
            if let Err(e) = self.renew() {
                if !warned {
                    warn(e);
                    warned = true;
                }
            }
        }
    }

    /// At a clean exit: stores the last timestamp actually used (or keeps
    /// the reservation when nothing was signed).
    pub fn finish(self) -> Result<(), TimestampFileError> {
        let last = self.last.load(Ordering::Relaxed);
        if last > 0 {
            write_timestamp(&self.path, last)?;
        }
        Ok(())
    }
}

/// Turns signing on for a driver (its encoder signs, its links verify) and
/// starts the timestamp file's reservation. Call before `run`.
pub fn enable<E: Endpoint>(
    driver: &mut Driver<E>,
    signing: Option<&LinkSigning>,
) -> Result<Option<TimestampKeeper>, SigningSetupError> {
    let Some(s) = signing else {
        return Ok(None);
    };
    driver.require_signatures(&s.config.key);
    let signer = driver
        .encoder()
        .signer()
        .ok_or(SigningSetupError::NoSigner)?;
    match &s.timestamp_file {
        Some(p) => Ok(Some(
            TimestampKeeper::start(p.clone(), signer, s.config.floor).map_err(|source| {
                SigningSetupError::TimestampFile {
                    path: p.display().to_string(),
                    source,
                }
            })?,
        )),
        None => Ok(None),
    }
}

/// An encoder for `sysid:compid` that signs when `signing` is set.
pub fn signer_for(sysid: u8, compid: u8, signing: Option<&LinkSigning>) -> Encoder {
    let mut e = Encoder::new(sysid, compid);
    if let Some(s) = signing {
        e.set_signer(Some(Signer::new(&s.config)));
    }
    e
}

/// The driver of a companion command (`fly`, `record`, `adapt`): one link,
/// the companion's encoder (signing when asked), `timeout` for a vehicle
/// that is never heard or goes silent; signing enabled as [`enable`] does.
pub fn companion_driver(
    companion: Companion,
    sysid: u8,
    signing: Option<&LinkSigning>,
    link: Link,
    tlog: Option<TlogWriter<std::fs::File>>,
    timeout: Duration,
) -> Result<(Driver<Companion>, Option<TimestampKeeper>), SigningSetupError> {
    let mut driver = Driver::new(
        companion,
        signer_for(sysid, COMPANION_COMPID, signing),
        vec![link],
        tlog,
        DriverOptions {
            peer_timeout: Some(timeout),
            silence_timeout: Some(timeout),
            latency_samples: 0,
        },
    );
    let keeper = enable(&mut driver, signing)?;
    Ok((driver, keeper))
}

/// Runs `fut` (a driver's run) with the keeper renewing the reservation
/// beside it (its first failure to `warn`), then stores the final timestamp.
pub async fn with_keeper<T>(
    keeper: Option<TimestampKeeper>,
    warn: fn(TimestampFileError),
    fut: impl std::future::Future<Output = T>,
) -> Result<T, TimestampFileError> {
    match keeper {
        None => Ok(fut.await),
        Some(mut k) => {
            let out = tokio::select! {
                out = fut => out,
                _ = k.keep(warn) => unreachable!("keep never returns"),
            };
            k.finish()?;
            Ok(out)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `{:#}` as a command prints it: each cause once.
    fn chain(e: &dyn std::error::Error) -> String {
        let mut s = e.to_string();
        let mut cur = e.source();
        while let Some(c) = cur {
            s += &format!(": {c}");
            cur = c.source();
        }
        s
    }

    #[test]
    fn settings_become_keys_and_floors() {
        let dir = tempfile::tempdir().unwrap();
        assert!(LinkSigning::load(None, 0, None).unwrap().is_none());
        let key = dir.path().join("key");
        std::fs::write(&key, [5u8; 32]).unwrap();
        let ts = dir.path().join("ts");
        let src = KeySource::File(key.clone());
        let load = || LinkSigning::load(Some(&src), 4, Some(&ts));
        let c = load().unwrap().unwrap();
        assert_eq!(c.config.key.bytes(), &[5u8; 32]);
        assert_eq!((c.config.link_id, c.config.floor), (4, 0));
        write_timestamp(&ts, 777).unwrap();
        assert_eq!(load().unwrap().unwrap().config.floor, 778);
        std::fs::write(&ts, "garbage").unwrap();
        let e = chain(&load().unwrap_err());
        assert!(
            e.contains("--sign-timestamp-file") && e.contains("garbage"),
            "{e}"
        );
        std::fs::write(&key, [5u8; 31]).unwrap();
        let e = chain(&load().unwrap_err());
        assert!(e.contains("--sign-key") && e.contains("31"), "{e}");
        let p = KeySource::Passphrase("abc".into());
        let k = LinkSigning::load(Some(&p), 0, None).unwrap().unwrap();
        assert_eq!(k.config.key, SigningKey::from_passphrase("abc").unwrap());
        assert!(LinkSigning::load(None, 0, Some(&ts)).is_err());
    }

    #[test]
    fn the_reservation_covers_every_timestamp_used_and_the_exit_stores_the_last() {
        let dir = tempfile::tempdir().unwrap();
        let ts = dir.path().join("ts");
        let cfg = SigningConfig {
            key: SigningKey::from_bytes(&[3; 32]).unwrap(),
            link_id: 0,
            floor: 0,
        };
        let mut signer = Signer::new(&cfg);
        let mut k = TimestampKeeper::start(ts.clone(), &signer, 0).unwrap();
        let reserved = read_timestamp(&ts).unwrap().unwrap();
        let used = signer.next_timestamp(unix_micros(SystemTime::now()));
        assert!(used < reserved && reserved - used <= RESERVATION + 100_000);
        // A signer that ran far ahead (e.g. a clock jump) is re-reserved.
        signer.next_timestamp(unix_micros(SystemTime::now()) + 3_600_000_000);
        k.renew().unwrap();
        let r2 = read_timestamp(&ts).unwrap().unwrap();
        assert!(r2 > signer.last_timestamp());
        // A restart from the file starts above everything used so far.
        let floor = r2 + 1;
        let mut next = Signer::new(&SigningConfig { floor, ..cfg });
        assert!(next.next_timestamp(0) > signer.last_timestamp());
        k.finish().unwrap();
        assert_eq!(read_timestamp(&ts).unwrap(), Some(signer.last_timestamp()));
    }
}
