//! One transport under a MAVLink endpoint: a UDP socket, a TCP stream or a
//! serial port, polled by the driver loop without blocking it.
//!
//! A [`Link`] moves bytes only; the driver owns the decoder. What it
//! promises the driver:
//!
//! * [`Link::poll_recv`] yields whole datagrams (UDP) or stream chunks (TCP,
//!   serial) and connection changes, never blocking.
//! * [`Link::send`] never blocks: UDP datagrams go out at once or are
//!   counted as failed; stream bytes that the socket does not take at once
//!   wait in a bounded buffer that [`Link::poll_flush`] drains (and frames
//!   that do not fit are dropped and counted, so a stalled peer cannot grow
//!   memory).
//! * `udpin` answers the address that sent the first datagram holding a
//!   valid frame ([`Link::frames_from_last_source`]), and moves to another
//!   address only after the current peer has sent nothing valid for
//!   [`PEER_SWITCH_SILENCE`] — so valid traffic from a stranger cannot
//!   steal the stream while the vehicle talks.
//! * `tcpout` reconnects every [`TCP_RETRY`] until the peer listens;
//!   `tcpin` serves one client at a time and accepts the next when it leaves.
//! * Serial ports are read and written by two plain threads (the
//!   `serialport` crate is blocking); closing the link stops them.

use std::future::Future;
use std::io::{self, Read, Write};
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc as std_mpsc, Arc};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream, UdpSocket};
use tokio::sync::mpsc;

use super::url::Connection;
use super::IoError;

/// `udpin`: a new source replaces a peer silent for this long.
pub const PEER_SWITCH_SILENCE: Duration = Duration::from_secs(1);
/// `tcpout`: delay between connection attempts.
pub const TCP_RETRY: Duration = Duration::from_millis(500);
/// Largest stream backlog kept while the peer does not read \[bytes\].
pub const STREAM_BACKLOG: usize = 256 * 1024;
/// Serial reads wake at least this often to notice a closed link.
const SERIAL_POLL: Duration = Duration::from_millis(50);
/// Bytes per serial read.
const SERIAL_CHUNK: usize = 4096;

/// Counters of one transport (the MAVLink counters are the decoder's).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct TransportStats {
    /// Datagrams or stream chunks received.
    pub rx_chunks: u64,
    /// Bytes received.
    pub rx_bytes: u64,
    /// Frames handed to [`Link::send`].
    pub tx_frames: u64,
    /// Bytes accepted by the OS (or the serial writer).
    pub tx_bytes: u64,
    /// Frames not sent because there was no peer or connection yet.
    pub tx_no_peer: u64,
    /// Frames the OS refused or the stream backlog could not hold.
    pub tx_failed: u64,
    /// Receive errors (e.g. ICMP-reported refusals), after which reception went on.
    pub rx_errors: u64,
    /// Connections made or accepted (TCP), peers learned or switched (udpin).
    pub connects: u64,
    /// Stream connections lost.
    pub disconnects: u64,
}

/// What [`Link::poll_recv`] produced.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Recv {
    /// One UDP datagram of this many bytes, now at the start of the buffer.
    Datagram(usize),
    /// A stream chunk of this many bytes, now at the start of the buffer.
    Bytes(usize),
    /// A stream connection was made; the text names the peer.
    Connected(String),
    /// A stream connection ended; the text says why.
    Disconnected(String),
    /// A receive error that does not end the link (already counted).
    Transient(String),
}

type Connecting = Pin<Box<dyn Future<Output = io::Result<TcpStream>> + Send>>;

enum Transport {
    Udp {
        socket: UdpSocket,
        /// The same socket for sending: a plain non-blocking `sendto`, which
        /// (unlike tokio's `try_send_to`) does not wait for the reactor to
        /// have seen the socket writable once, so the first frames of a
        /// fresh socket are not dropped.
        tx: std::net::UdpSocket,
        /// udpout's fixed destination.
        fixed: Option<SocketAddr>,
        /// udpin's learned peer and when it last sent a valid frame.
        learned: Option<(SocketAddr, Instant)>,
        last_source: Option<SocketAddr>,
    },
    TcpOut {
        host: String,
        port: u16,
        stream: Option<TcpStream>,
        connecting: Option<Connecting>,
    },
    TcpIn {
        listener: TcpListener,
        stream: Option<TcpStream>,
    },
    Serial(SerialIo),
}

/// The two threads of a serial port.
struct SerialIo {
    rx: mpsc::Receiver<io::Result<Vec<u8>>>,
    tx: Option<std_mpsc::Sender<Vec<u8>>>,
    stop: Arc<AtomicBool>,
    /// A chunk larger than the driver's buffer, being handed out in parts.
    rest: Vec<u8>,
    failed: bool,
}

impl Drop for SerialIo {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // Dropping the sender ends the writer thread once its queue is written.
        self.tx = None;
    }
}

/// An open transport.
pub struct Link {
    conn: Connection,
    transport: Transport,
    /// Stream bytes waiting for the socket.
    backlog: Vec<u8>,
    stats: TransportStats,
}

async fn resolve(host: &str, port: u16) -> Result<SocketAddr, IoError> {
    let mut addrs = tokio::net::lookup_host((host, port))
        .await
        .map_err(|source| IoError::Resolve {
            host: host.to_string(),
            source,
        })?;
    addrs.next().ok_or_else(|| IoError::Resolve {
        host: host.to_string(),
        source: io::Error::new(io::ErrorKind::NotFound, "no address"),
    })
}

/// A UDP socket bound to `addr`: the tokio half receives, the std half sends.
fn udp_bind(addr: SocketAddr) -> io::Result<(UdpSocket, std::net::UdpSocket)> {
    let std = std::net::UdpSocket::bind(addr)?;
    std.set_nonblocking(true)?;
    let tx = std.try_clone()?;
    Ok((UdpSocket::from_std(std)?, tx))
}

fn tcp_connect(host: String, port: u16, delay: Duration) -> Connecting {
    Box::pin(async move {
        if !delay.is_zero() {
            tokio::time::sleep(delay).await;
        }
        let s = TcpStream::connect((host.as_str(), port)).await?;
        // MAVLink frames are small and latency-bound.
        s.set_nodelay(true)?;
        Ok(s)
    })
}

impl Link {
    /// Opens `conn` (must be called inside a tokio runtime). Binding,
    /// listening and opening a serial device happen here, so their errors
    /// come before anything runs; `tcpout` only starts connecting.
    pub async fn open(conn: &Connection) -> Result<Link, IoError> {
        let open_err = |source: io::Error| IoError::Open {
            conn: conn.to_string(),
            source,
        };
        let transport = match conn {
            Connection::UdpIn { host, port } => {
                let addr = resolve(host, *port).await?;
                let (socket, tx) = udp_bind(addr).map_err(open_err)?;
                Transport::Udp {
                    socket,
                    tx,
                    fixed: None,
                    learned: None,
                    last_source: None,
                }
            }
            Connection::UdpOut { host, port } => {
                let dest = resolve(host, *port).await?;
                let any: SocketAddr = if dest.is_ipv4() {
                    ([0, 0, 0, 0], 0).into()
                } else {
                    ([0u16; 8], 0).into()
                };
                let (socket, tx) = udp_bind(any).map_err(open_err)?;
                Transport::Udp {
                    socket,
                    tx,
                    fixed: Some(dest),
                    learned: None,
                    last_source: None,
                }
            }
            Connection::TcpOut { host, port } => Transport::TcpOut {
                host: host.clone(),
                port: *port,
                stream: None,
                connecting: Some(tcp_connect(host.clone(), *port, Duration::ZERO)),
            },
            Connection::TcpIn { host, port } => {
                let addr = resolve(host, *port).await?;
                let listener = TcpListener::bind(addr).await.map_err(open_err)?;
                Transport::TcpIn {
                    listener,
                    stream: None,
                }
            }
            Connection::Serial { path, baud } => Transport::Serial(open_serial(conn, path, *baud)?),
        };
        Ok(Link {
            conn: conn.clone(),
            transport,
            backlog: Vec::new(),
            stats: TransportStats::default(),
        })
    }

    /// The connection this link was opened from.
    pub fn connection(&self) -> &Connection {
        &self.conn
    }

    /// The counters.
    pub fn stats(&self) -> &TransportStats {
        &self.stats
    }

    /// True when bytes arrive without datagram boundaries.
    pub fn is_stream(&self) -> bool {
        !matches!(self.transport, Transport::Udp { .. })
    }

    /// The local socket address (UDP and TCP listeners), e.g. to learn a port 0 binding.
    pub fn local_addr(&self) -> Option<SocketAddr> {
        match &self.transport {
            Transport::Udp { socket, .. } => socket.local_addr().ok(),
            Transport::TcpIn { listener, .. } => listener.local_addr().ok(),
            Transport::TcpOut { stream, .. } => stream.as_ref().and_then(|s| s.local_addr().ok()),
            Transport::Serial(_) => None,
        }
    }

    /// Where frames go now, if anywhere.
    pub fn peer(&self) -> Option<String> {
        match &self.transport {
            Transport::Udp { fixed, learned, .. } => {
                fixed.or(learned.map(|(a, _)| a)).map(|a| a.to_string())
            }
            Transport::TcpOut { stream, .. } | Transport::TcpIn { stream, .. } => stream
                .as_ref()
                .and_then(|s| s.peer_addr().ok())
                .map(|a| a.to_string()),
            Transport::Serial(s) => (!s.failed).then(|| self.conn.to_string()),
        }
    }

    /// Tells a `udpin` link that the last datagram held a valid frame, so
    /// its source may become (or stay) the peer. Returns true when the peer
    /// changed.
    pub fn frames_from_last_source(&mut self, now: Instant) -> bool {
        let Transport::Udp {
            fixed: None,
            learned,
            last_source: Some(src),
            ..
        } = &mut self.transport
        else {
            return false;
        };
        match learned {
            Some((peer, at)) if peer == src => {
                *at = now;
                false
            }
            Some((_, at)) if now.saturating_duration_since(*at) < PEER_SWITCH_SILENCE => false,
            _ => {
                *learned = Some((*src, now));
                self.stats.connects += 1;
                true
            }
        }
    }

    /// Polls for the next datagram, chunk or connection change; data is
    /// written to the start of `buf`.
    pub fn poll_recv(&mut self, cx: &mut Context<'_>, buf: &mut [u8]) -> Poll<Recv> {
        let stats = &mut self.stats;
        match &mut self.transport {
            Transport::Udp {
                socket,
                last_source,
                ..
            } => {
                let mut rb = ReadBuf::new(buf);
                match socket.poll_recv_from(cx, &mut rb) {
                    Poll::Pending => Poll::Pending,
                    Poll::Ready(Ok(src)) => {
                        let n = rb.filled().len();
                        *last_source = Some(src);
                        stats.rx_chunks += 1;
                        stats.rx_bytes += n as u64;
                        Poll::Ready(Recv::Datagram(n))
                    }
                    Poll::Ready(Err(e)) => {
                        stats.rx_errors += 1;
                        Poll::Ready(Recv::Transient(format!("UDP receive: {e}")))
                    }
                }
            }
            Transport::TcpOut {
                host,
                port,
                stream,
                connecting,
            } => {
                if stream.is_none() {
                    let c = connecting
                        .get_or_insert_with(|| tcp_connect(host.clone(), *port, TCP_RETRY));
                    return match c.as_mut().poll(cx) {
                        Poll::Pending => Poll::Pending,
                        Poll::Ready(Ok(s)) => {
                            *connecting = None;
                            let peer = s
                                .peer_addr()
                                .map_or_else(|_| "?".to_string(), |a| a.to_string());
                            *stream = Some(s);
                            stats.connects += 1;
                            Poll::Ready(Recv::Connected(peer))
                        }
                        Poll::Ready(Err(_)) => {
                            // Not listening yet: try again after TCP_RETRY.
                            *connecting = Some(tcp_connect(host.clone(), *port, TCP_RETRY));
                            cx.waker().wake_by_ref();
                            Poll::Pending
                        }
                    };
                }
                poll_stream_read(stream, &mut self.backlog, stats, cx, buf)
            }
            Transport::TcpIn { listener, stream } => {
                if stream.is_none() {
                    return match listener.poll_accept(cx) {
                        Poll::Pending => Poll::Pending,
                        Poll::Ready(Ok((s, peer))) => {
                            let _ = s.set_nodelay(true);
                            *stream = Some(s);
                            stats.connects += 1;
                            Poll::Ready(Recv::Connected(peer.to_string()))
                        }
                        Poll::Ready(Err(e)) => {
                            stats.rx_errors += 1;
                            Poll::Ready(Recv::Transient(format!("TCP accept: {e}")))
                        }
                    };
                }
                poll_stream_read(stream, &mut self.backlog, stats, cx, buf)
            }
            Transport::Serial(s) => {
                if !s.rest.is_empty() {
                    let n = s.rest.len().min(buf.len());
                    buf[..n].copy_from_slice(&s.rest[..n]);
                    s.rest.drain(..n);
                    return Poll::Ready(Recv::Bytes(n));
                }
                if s.failed {
                    return Poll::Pending;
                }
                match s.rx.poll_recv(cx) {
                    Poll::Pending => Poll::Pending,
                    Poll::Ready(Some(Ok(chunk))) => {
                        stats.rx_chunks += 1;
                        stats.rx_bytes += chunk.len() as u64;
                        let n = chunk.len().min(buf.len());
                        buf[..n].copy_from_slice(&chunk[..n]);
                        s.rest.extend_from_slice(&chunk[n..]);
                        Poll::Ready(Recv::Bytes(n))
                    }
                    Poll::Ready(Some(Err(e))) => {
                        s.failed = true;
                        stats.disconnects += 1;
                        Poll::Ready(Recv::Disconnected(format!("serial read: {e}")))
                    }
                    Poll::Ready(None) => {
                        s.failed = true;
                        stats.disconnects += 1;
                        Poll::Ready(Recv::Disconnected("serial reader stopped".into()))
                    }
                }
            }
        }
    }

    /// Sends one frame (never blocks; see the module docs).
    pub fn send(&mut self, frame: &[u8]) {
        self.stats.tx_frames += 1;
        let stats = &mut self.stats;
        match &mut self.transport {
            Transport::Udp {
                tx, fixed, learned, ..
            } => {
                let Some(dest) = fixed.or(learned.map(|(a, _)| a)) else {
                    stats.tx_no_peer += 1;
                    return;
                };
                match tx.send_to(frame, dest) {
                    Ok(n) => stats.tx_bytes += n as u64,
                    Err(_) => stats.tx_failed += 1,
                }
            }
            Transport::TcpOut { stream, .. } | Transport::TcpIn { stream, .. } => {
                let Some(s) = stream else {
                    stats.tx_no_peer += 1;
                    return;
                };
                let mut written = 0;
                if self.backlog.is_empty() {
                    match s.try_write(frame) {
                        Ok(n) => written = n,
                        Err(e) if e.kind() == io::ErrorKind::WouldBlock => {}
                        // The read side reports the loss; drop the frame.
                        Err(_) => {
                            stats.tx_failed += 1;
                            return;
                        }
                    }
                }
                stats.tx_bytes += written as u64;
                let rest = &frame[written..];
                if rest.is_empty() {
                    return;
                }
                if written == 0 && self.backlog.len() + rest.len() > STREAM_BACKLOG {
                    stats.tx_failed += 1;
                    return;
                }
                // A partly written frame is always completed, or the stream
                // would lose its framing.
                self.backlog.extend_from_slice(rest);
            }
            Transport::Serial(s) => {
                let sent =
                    s.tx.as_ref()
                        .is_some_and(|tx| tx.send(frame.to_vec()).is_ok());
                if sent {
                    stats.tx_bytes += frame.len() as u64;
                } else {
                    stats.tx_failed += 1;
                }
            }
        }
    }

    /// Writes stream backlog; ready when none is left (or there is no stream).
    pub fn poll_flush(&mut self, cx: &mut Context<'_>) -> Poll<()> {
        if self.backlog.is_empty() {
            return Poll::Ready(());
        }
        let stream = match &mut self.transport {
            Transport::TcpOut { stream, .. } | Transport::TcpIn { stream, .. } => stream,
            _ => return Poll::Ready(()),
        };
        let Some(s) = stream else {
            self.backlog.clear();
            return Poll::Ready(());
        };
        while !self.backlog.is_empty() {
            match Pin::new(&mut *s).poll_write(cx, &self.backlog) {
                Poll::Pending => return Poll::Pending,
                Poll::Ready(Ok(n)) => {
                    self.stats.tx_bytes += n as u64;
                    self.backlog.drain(..n);
                }
                Poll::Ready(Err(_)) => {
                    self.stats.tx_failed += 1;
                    self.backlog.clear();
                }
            }
        }
        Poll::Ready(())
    }
}

fn poll_stream_read(
    stream: &mut Option<TcpStream>,
    backlog: &mut Vec<u8>,
    stats: &mut TransportStats,
    cx: &mut Context<'_>,
    buf: &mut [u8],
) -> Poll<Recv> {
    let Some(s) = stream else {
        return Poll::Pending;
    };
    let mut rb = ReadBuf::new(buf);
    match Pin::new(&mut *s).poll_read(cx, &mut rb) {
        Poll::Pending => Poll::Pending,
        Poll::Ready(Ok(())) if rb.filled().is_empty() => {
            *stream = None;
            backlog.clear();
            stats.disconnects += 1;
            Poll::Ready(Recv::Disconnected("closed by the peer".into()))
        }
        Poll::Ready(Ok(())) => {
            let n = rb.filled().len();
            stats.rx_chunks += 1;
            stats.rx_bytes += n as u64;
            Poll::Ready(Recv::Bytes(n))
        }
        Poll::Ready(Err(e)) => {
            *stream = None;
            backlog.clear();
            stats.disconnects += 1;
            Poll::Ready(Recv::Disconnected(e.to_string()))
        }
    }
}

fn open_serial(conn: &Connection, path: &str, baud: u32) -> Result<SerialIo, IoError> {
    let to_io = |e: serialport::Error| IoError::Open {
        conn: conn.to_string(),
        source: io::Error::other(e.description),
    };
    let port = serialport::new(path, baud)
        .data_bits(serialport::DataBits::Eight)
        .parity(serialport::Parity::None)
        .stop_bits(serialport::StopBits::One)
        .flow_control(serialport::FlowControl::None)
        .timeout(SERIAL_POLL)
        .open()
        .map_err(to_io)?;
    let mut writer = port.try_clone().map_err(to_io)?;
    let mut reader = port;
    let stop = Arc::new(AtomicBool::new(false));
    let (rx_tx, rx) = mpsc::channel::<io::Result<Vec<u8>>>(64);
    let (tx, tx_rx) = std_mpsc::channel::<Vec<u8>>();
    let stop_r = stop.clone();
    std::thread::Builder::new()
        .name("serial-rx".into())
        .spawn(move || {
            let mut buf = vec![0u8; SERIAL_CHUNK];
            while !stop_r.load(Ordering::Relaxed) {
                match reader.read(&mut buf) {
                    Ok(0) => {}
                    Ok(n) => {
                        if rx_tx.blocking_send(Ok(buf[..n].to_vec())).is_err() {
                            return;
                        }
                    }
                    Err(e)
                        if matches!(
                            e.kind(),
                            io::ErrorKind::TimedOut
                                | io::ErrorKind::WouldBlock
                                | io::ErrorKind::Interrupted
                        ) => {}
                    Err(e) => {
                        let _ = rx_tx.blocking_send(Err(e));
                        return;
                    }
                }
            }
        })
        .map_err(|source| IoError::Open {
            conn: conn.to_string(),
            source,
        })?;
    std::thread::Builder::new()
        .name("serial-tx".into())
        .spawn(move || {
            for frame in tx_rx {
                if writer.write_all(&frame).is_err() {
                    return;
                }
            }
            let _ = writer.flush();
        })
        .map_err(|source| IoError::Open {
            conn: conn.to_string(),
            source,
        })?;
    Ok(SerialIo {
        rx,
        tx: Some(tx),
        stop,
        rest: Vec::new(),
        failed: false,
    })
}
