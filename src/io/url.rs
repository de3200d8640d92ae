//! Connection strings as rust-mavlink and pymavlink spell them.
//!
//! | string | meaning |
//! | --- | --- |
//! | `udpin:HOST:PORT` (also `udp:`) | bind there; send to the peer learned from the first valid frame |
//! | `udpout:HOST:PORT` | send to that address from an ephemeral port; receive whatever comes back |
//! | `tcpout:HOST:PORT` (also `tcp:`) | connect there (retrying until it listens) |
//! | `tcpin:HOST:PORT` | listen there and serve one client at a time |
//! | `serial:PATH[:BAUD]` | a serial device, 8N1, no flow control; BAUD defaults to 115200 like pymavlink |
//!
//! HOST may be a name, an IPv4 address or a bracketed IPv6 address
//! (`udpin:[::]:14540`). Names are resolved when the link opens, not here.

use std::fmt;
use std::str::FromStr;

/// Baud rate of `serial:PATH` without one (pymavlink's default).
pub const DEFAULT_BAUD: u32 = 115_200;

/// The companion's default connection: listen where PX4-style companions do.
pub const DEFAULT_COMPANION: &str = "udpin:0.0.0.0:14540";

/// A parsed connection string.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub enum Connection {
    /// Bind to `host:port`, answer the peer learned from the first valid frame.
    UdpIn {
        /// Host name or address (brackets removed).
        host: String,
        /// UDP port (0 = any).
        port: u16,
    },
    /// Send to `host:port`.
    UdpOut {
        /// Host name or address (brackets removed).
        host: String,
        /// UDP port.
        port: u16,
    },
    /// Connect to `host:port`.
    TcpOut {
        /// Host name or address (brackets removed).
        host: String,
        /// TCP port.
        port: u16,
    },
    /// Listen on `host:port`.
    TcpIn {
        /// Host name or address (brackets removed).
        host: String,
        /// TCP port (0 = any).
        port: u16,
    },
    /// A serial device.
    Serial {
        /// Device path, e.g. `/dev/ttyUSB0`.
        path: String,
        /// Baud rate [bit/s].
        baud: u32,
    },
}

/// A connection string that does not parse.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum ConnectionError {
    /// No `kind:` prefix this runtime knows.
    #[error("connection {0:?}: unknown kind (use udpin:, udpout:, tcpin:, tcpout: or serial:)")]
    UnknownKind(String),
    /// `kind:HOST:PORT` without a port, or a port that is not a number in 0..=65535.
    #[error("connection {url:?}: {reason}")]
    BadAddress {
        /// The string.
        url: String,
        /// What is wrong.
        reason: String,
    },
    /// `serial:` without a path or with a bad baud rate.
    #[error("connection {url:?}: {reason}")]
    BadSerial {
        /// The string.
        url: String,
        /// What is wrong.
        reason: String,
    },
}

impl Connection {
    /// True for the stream kinds (TCP, serial), whose bytes carry no datagram boundaries.
    pub fn is_stream(&self) -> bool {
        !matches!(self, Connection::UdpIn { .. } | Connection::UdpOut { .. })
    }
}

fn host_port(url: &str, rest: &str, zero_ok: bool) -> Result<(String, u16), ConnectionError> {
    let bad = |reason: String| ConnectionError::BadAddress {
        url: url.to_string(),
        reason,
    };
    let (host, port) = rest
        .rsplit_once(':')
        .ok_or_else(|| bad("expected HOST:PORT".into()))?;
    let host = host
        .strip_prefix('[')
        .and_then(|h| h.strip_suffix(']'))
        .unwrap_or(host);
    if host.is_empty() {
        return Err(bad("empty host".into()));
    }
    let port: u16 = port
        .parse()
        .map_err(|_| bad(format!("port {port:?} is not a number in 0..=65535")))?;
    if port == 0 && !zero_ok {
        return Err(bad("port 0 cannot be sent to".into()));
    }
    Ok((host.to_string(), port))
}

impl FromStr for Connection {
    type Err = ConnectionError;

    fn from_str(url: &str) -> Result<Self, Self::Err> {
        let (kind, rest) = url
            .split_once(':')
            .ok_or_else(|| ConnectionError::UnknownKind(url.to_string()))?;
        match kind {
            "udpin" | "udp" => {
                let (host, port) = host_port(url, rest, true)?;
                Ok(Connection::UdpIn { host, port })
            }
            "udpout" => {
                let (host, port) = host_port(url, rest, false)?;
                Ok(Connection::UdpOut { host, port })
            }
            "tcpout" | "tcp" => {
                let (host, port) = host_port(url, rest, false)?;
                Ok(Connection::TcpOut { host, port })
            }
            "tcpin" => {
                let (host, port) = host_port(url, rest, true)?;
                Ok(Connection::TcpIn { host, port })
            }
            "serial" => {
                let bad = |reason: &str| ConnectionError::BadSerial {
                    url: url.to_string(),
                    reason: reason.to_string(),
                };
                // A trailing all-digit field is the baud rate; device paths
                // with a colon keep working when the rate is given.
                let (path, baud) = match rest.rsplit_once(':') {
                    Some((p, b)) if !b.is_empty() && b.bytes().all(|c| c.is_ascii_digit()) => {
                        let baud: u32 = b.parse().map_err(|_| bad("baud rate too large"))?;
                        (p, baud)
                    }
                    _ => (rest, DEFAULT_BAUD),
                };
                if path.is_empty() {
                    return Err(bad("empty device path"));
                }
                if baud == 0 {
                    return Err(bad("baud rate 0"));
                }
                Ok(Connection::Serial {
                    path: path.to_string(),
                    baud,
                })
            }
            _ => Err(ConnectionError::UnknownKind(url.to_string())),
        }
    }
}

fn fmt_host(host: &str) -> String {
    if host.contains(':') {
        format!("[{host}]")
    } else {
        host.to_string()
    }
}

impl fmt::Display for Connection {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Connection::UdpIn { host, port } => write!(f, "udpin:{}:{port}", fmt_host(host)),
            Connection::UdpOut { host, port } => write!(f, "udpout:{}:{port}", fmt_host(host)),
            Connection::TcpOut { host, port } => write!(f, "tcpout:{}:{port}", fmt_host(host)),
            Connection::TcpIn { host, port } => write!(f, "tcpin:{}:{port}", fmt_host(host)),
            Connection::Serial { path, baud } => write!(f, "serial:{path}:{baud}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(s: &str) -> Result<Connection, ConnectionError> {
        s.parse()
    }

    #[test]
    fn the_spellings_parse() {
        assert_eq!(
            p("udpin:0.0.0.0:14540").unwrap(),
            Connection::UdpIn {
                host: "0.0.0.0".into(),
                port: 14540
            }
        );
        assert_eq!(
            p("udp:127.0.0.1:0").unwrap(),
            Connection::UdpIn {
                host: "127.0.0.1".into(),
                port: 0
            }
        );
        assert_eq!(
            p("udpout:localhost:14550").unwrap(),
            Connection::UdpOut {
                host: "localhost".into(),
                port: 14550
            }
        );
        assert_eq!(
            p("tcp:127.0.0.1:5760").unwrap(),
            Connection::TcpOut {
                host: "127.0.0.1".into(),
                port: 5760
            }
        );
        assert_eq!(
            p("tcpin:[::1]:5760").unwrap(),
            Connection::TcpIn {
                host: "::1".into(),
                port: 5760
            }
        );
        assert_eq!(
            p("serial:/dev/ttyUSB0:921600").unwrap(),
            Connection::Serial {
                path: "/dev/ttyUSB0".into(),
                baud: 921600
            }
        );
        assert_eq!(
            p("serial:/dev/ttyACM0").unwrap(),
            Connection::Serial {
                path: "/dev/ttyACM0".into(),
                baud: DEFAULT_BAUD
            }
        );
    }

    #[test]
    fn display_round_trips() {
        for s in [
            "udpin:0.0.0.0:14540",
            "udpout:127.0.0.1:14550",
            "tcpout:[::1]:5760",
            "tcpin:0.0.0.0:5760",
            "serial:/dev/ttyUSB0:921600",
        ] {
            assert_eq!(p(s).unwrap().to_string(), s);
        }
    }

    #[test]
    fn bad_strings_name_the_problem() {
        for (s, want) in [
            ("ftp:host:1", "unknown kind"),
            ("udpin", "unknown kind"),
            ("udpin:14540", "expected HOST:PORT"),
            ("udpout:host:99999", "not a number"),
            ("udpout:host:0", "port 0"),
            ("tcpout::5760", "empty host"),
            ("serial:", "empty device path"),
            ("serial:/dev/ttyS0:0", "baud rate 0"),
            ("serial:/dev/ttyS0:99999999999", "too large"),
        ] {
            let e = p(s).unwrap_err().to_string();
            assert!(e.contains(want), "{s}: {e}");
            assert!(e.contains(s), "{s}: {e}");
        }
    }

    #[test]
    fn stream_kinds() {
        assert!(!p("udpin:0.0.0.0:1").unwrap().is_stream());
        assert!(p("tcpin:0.0.0.0:1").unwrap().is_stream());
        assert!(p("serial:/dev/x").unwrap().is_stream());
    }
}
