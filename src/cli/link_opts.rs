//! Link options shared by every command that talks MAVLink (`fly`, `sitl`,
//! and whatever flattens [`SigningArgs`]): MAVLink 2 signing with a key
//! file or a MAVProxy passphrase, the link id, and the persisted signing
//! timestamp (the policy is in [`metafly::mav::signing`]).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, SystemTime};

use anyhow::{Context, Result};
use clap::Args;

use metafly::companion::Companion;
use metafly::io::{Driver, DriverOptions, Endpoint, Link};
use metafly::mav::signing::{timestamp_from_unix_micros, Signer, SigningConfig, SigningKey};
use metafly::mav::tlog::{unix_micros, TlogWriter};
use metafly::mav::Encoder;

/// How far ahead of the last used timestamp the file's reservation is put
/// (10 minutes in 10 µs units).
pub const RESERVATION: u64 = 10 * 60 * 100_000;
/// The reservation is renewed when less than this is left (5 minutes).
const RENEW_BELOW: u64 = 5 * 60 * 100_000;
/// How often the reservation is looked at.
const CHECK_EVERY: Duration = Duration::from_secs(1);

/// MAVLink 2 signing options (flatten into a command's `Args`).
#[derive(Args, Debug, Clone, Default)]
pub struct SigningArgs {
    /// Sign every frame and refuse unsigned or wrongly signed ones, with the
    /// 32-byte raw key in this file.
    #[arg(long, value_name = "FILE", conflicts_with = "sign_passphrase")]
    pub sign_key: Option<PathBuf>,
    /// Like --sign-key with the key MAVProxy's `signing setup TEXT` makes
    /// (SHA-256 of the ASCII passphrase).
    #[arg(long, value_name = "TEXT")]
    pub sign_passphrase: Option<String>,
    /// Link id written into our signatures.
    #[arg(long, value_name = "ID", default_value_t = 0)]
    pub sign_link_id: u8,
    /// Keep the signing timestamp in this file across restarts, so it never
    /// goes backwards even when the clock does (created if missing).
    #[arg(long, value_name = "FILE")]
    pub sign_timestamp_file: Option<PathBuf>,
}

/// Validated signing settings of one command.
#[derive(Debug, Clone)]
pub struct LinkSigning {
    pub config: SigningConfig,
    pub timestamp_file: Option<PathBuf>,
}

impl SigningArgs {
    /// The key and settings, `None` without --sign-key / --sign-passphrase.
    /// Reads the key and the timestamp file; writes nothing.
    pub fn to_config(&self) -> Result<Option<LinkSigning>> {
        let key = match (&self.sign_key, &self.sign_passphrase) {
            (Some(p), _) => {
                let bytes =
                    std::fs::read(p).with_context(|| format!("--sign-key {}", p.display()))?;
                SigningKey::from_bytes(&bytes)
                    .with_context(|| format!("--sign-key {}", p.display()))?
            }
            (None, Some(text)) => SigningKey::from_passphrase(text).context("--sign-passphrase")?,
            (None, None) => {
                anyhow::ensure!(
                    self.sign_timestamp_file.is_none(),
                    "--sign-timestamp-file needs --sign-key or --sign-passphrase"
                );
                return Ok(None);
            }
        };
        let floor = match &self.sign_timestamp_file {
            Some(p) => read_timestamp(p)
                .with_context(|| format!("--sign-timestamp-file {}", p.display()))?
                .map_or(0, |t| t.saturating_add(1)),
            None => 0,
        };
        Ok(Some(LinkSigning {
            config: SigningConfig {
                key,
                link_id: self.sign_link_id,
                floor,
            },
            timestamp_file: self.sign_timestamp_file.clone(),
        }))
    }
}

/// The timestamp stored in `path` (a decimal number), `None` when the file
/// does not exist yet.
pub fn read_timestamp(path: &Path) -> Result<Option<u64>> {
    match std::fs::read_to_string(path) {
        Ok(s) => {
            let t = s.trim().parse::<u64>().with_context(|| {
                format!("expected a decimal signing timestamp, got {:?}", s.trim())
            })?;
            Ok(Some(t))
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e.into()),
    }
}

/// Writes `t` to `path` atomically (a temporary file renamed over it).
pub fn write_timestamp(path: &Path, t: u64) -> Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, format!("{t}\n")).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))?;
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
    pub fn start(path: PathBuf, signer: &Signer, floor: u64) -> Result<Self> {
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
    fn renew(&mut self) -> Result<()> {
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

    /// Runs beside the driver; never returns. A failed write is reported once.
    pub async fn keep(&mut self) {
        let mut warned = false;
        loop {
            tokio::time::sleep(CHECK_EVERY).await;
            if let Err(e) = self.renew() {
                if !warned {
                    eprintln!("warning: signing timestamp not persisted: {e:#}");
                    warned = true;
                }
            }
        }
    }

    /// At a clean exit: stores the last timestamp actually used (or keeps
    /// the reservation when nothing was signed).
    pub fn finish(self) -> Result<()> {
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
) -> Result<Option<TimestampKeeper>> {
    let Some(s) = signing else {
        return Ok(None);
    };
    driver.require_signatures(&s.config.key);
    let signer = driver
        .encoder()
        .signer()
        .context("the driver's encoder has no signer: build it with signer_for")?;
    match &s.timestamp_file {
        Some(p) => Ok(Some(
            TimestampKeeper::start(p.clone(), signer, s.config.floor)
                .with_context(|| format!("--sign-timestamp-file {}", p.display()))?,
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
) -> Result<(Driver<Companion>, Option<TimestampKeeper>)> {
    let mut driver = Driver::new(
        companion,
        signer_for(sysid, super::fly::COMPANION_COMPID, signing),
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
/// beside it, then stores the final timestamp.
pub async fn with_keeper<T>(
    keeper: Option<TimestampKeeper>,
    fut: impl std::future::Future<Output = T>,
) -> Result<T> {
    match keeper {
        None => Ok(fut.await),
        Some(mut k) => {
            let out = tokio::select! {
                out = fut => out,
                _ = k.keep() => unreachable!("keep never returns"),
            };
            k.finish()?;
            Ok(out)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn args_become_keys_and_floors() {
        let dir = tempfile::tempdir().unwrap();
        assert!(SigningArgs::default().to_config().unwrap().is_none());
        let key = dir.path().join("key");
        std::fs::write(&key, [5u8; 32]).unwrap();
        let ts = dir.path().join("ts");
        let a = SigningArgs {
            sign_key: Some(key.clone()),
            sign_timestamp_file: Some(ts.clone()),
            sign_link_id: 4,
            ..SigningArgs::default()
        };
        let c = a.to_config().unwrap().unwrap();
        assert_eq!(c.config.key.bytes(), &[5u8; 32]);
        assert_eq!((c.config.link_id, c.config.floor), (4, 0));
        write_timestamp(&ts, 777).unwrap();
        assert_eq!(a.to_config().unwrap().unwrap().config.floor, 778);
        std::fs::write(&ts, "garbage").unwrap();
        let e = format!("{:#}", a.to_config().unwrap_err());
        assert!(
            e.contains("--sign-timestamp-file") && e.contains("garbage"),
            "{e}"
        );
        std::fs::write(&key, [5u8; 31]).unwrap();
        let e = format!("{:#}", a.to_config().unwrap_err());
        assert!(e.contains("--sign-key") && e.contains("31"), "{e}");
        let p = SigningArgs {
            sign_passphrase: Some("abc".into()),
            ..SigningArgs::default()
        };
        let k = p.to_config().unwrap().unwrap().config.key;
        assert_eq!(k, SigningKey::from_passphrase("abc").unwrap());
        let orphan = SigningArgs {
            sign_timestamp_file: Some(ts),
            ..SigningArgs::default()
        };
        assert!(orphan.to_config().is_err());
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
