//! The signing flags of every command that talks MAVLink (`fly`, `sitl`,
//! and whatever flattens [`SigningArgs`]); what they become and the
//! timestamp file's keeper are [`metafly::io::signing`], which also says
//! the keeper's one warning through [`warn_unpersisted`].

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use metafly::io::signing::{KeySource, LinkSigning, TimestampFileError};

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

impl SigningArgs {
    /// The key and settings, `None` without --sign-key / --sign-passphrase.
    pub fn to_config(&self) -> Result<Option<LinkSigning>> {
        let key = match (&self.sign_key, &self.sign_passphrase) {
            (Some(p), _) => Some(KeySource::File(p.clone())),
            (None, Some(t)) => Some(KeySource::Passphrase(t.clone())),
            (None, None) => None,
        };
        let ts = self.sign_timestamp_file.as_deref();
        Ok(LinkSigning::load(key.as_ref(), self.sign_link_id, ts)?)
    }
}

/// The keeper's one warning when the reservation cannot be renewed.
pub fn warn_unpersisted(e: TimestampFileError) {
    let e = anyhow::Error::from(e);
    eprintln!("warning: signing timestamp not persisted: {e:#}");
}
