//! Shutdown at the I/O edge: Ctrl-C (SIGINT) or SIGTERM, seen once for the
//! whole process and shared as a cancellation token, so a signal that
//! arrives between two driver runs (a session flies, computes and flies
//! again) is not lost; and a command's stop at a signal or after its
//! duration ([`stop_signal`]).

use tokio_util::sync::CancellationToken;

/// Resolves at Ctrl-C (SIGINT) or SIGTERM.
pub async fn interrupted() {
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = term => {}
    }
}

/// Why a command stopped before it was done.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stop {
    /// Ctrl-C or SIGTERM.
    Signal,
    /// Its duration elapsed.
    Duration,
}

/// Resolves on Ctrl-C, SIGTERM or after `duration`, recording which.
pub async fn stop_signal(
    duration: Option<std::time::Duration>,
    why: std::rc::Rc<std::cell::Cell<Option<Stop>>>,
) {
    let timer = async {
        match duration {
            Some(d) => tokio::time::sleep(d).await,
            None => std::future::pending().await,
        }
    };
    tokio::select! {
        _ = interrupted() => why.set(Some(Stop::Signal)),
        _ = timer => why.set(Some(Stop::Duration)),
    }
}

/// A process-wide shutdown request: cancelled on the first signal, and
/// from then on for good.
#[derive(Clone, Debug, Default)]
pub struct Shutdown {
    token: CancellationToken,
}

impl Shutdown {
    /// A shutdown that only [`Self::request`] fires (tests, embedding).
    pub fn new() -> Shutdown {
        Shutdown::default()
    }

    /// A shutdown fired by SIGINT or SIGTERM; must be called inside a
    /// tokio runtime (it spawns the listener).
    pub fn on_signals() -> Shutdown {
        let s = Shutdown::new();
        let token = s.token.clone();
        tokio::spawn(async move {
            interrupted().await;
            token.cancel();
        });
        s
    }

    /// Asks everything waiting on this shutdown to stop.
    pub fn request(&self) {
        self.token.cancel();
    }

    /// True once requested.
    pub fn fired(&self) -> bool {
        self.token.is_cancelled()
    }

    /// Resolves once requested (at once if it already was).
    pub async fn wait(&self) {
        self.token.cancelled().await
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test(flavor = "current_thread")]
    async fn a_request_before_the_wait_is_not_lost() {
        let s = Shutdown::new();
        let seen = s.clone();
        assert!(!seen.fired());
        s.request();
        assert!(seen.fired());
        tokio::time::timeout(std::time::Duration::from_secs(1), seen.wait())
            .await
            .expect("resolves at once");
    }
}
