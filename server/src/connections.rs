//! The gRPC listener's accept loop: a cap on open connections, a handshake deadline, and accept
//! errors that back off instead of spinning. tonic's own loop retries a failed `accept` at once
//! (at the descriptor limit that is a busy loop that logs nothing) and waits forever for a
//! client that connects and then sends nothing (slow-loris); both are handled here, each with a
//! metric and a rate-limited log line.

use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::mpsc;
use tokio_stream::wrappers::UnboundedReceiverStream;
use tonic::transport::server::{Connected, TcpConnectInfo};

use crate::metrics as m;

/// Bytes a client must send within the handshake deadline: the HTTP/2 connection preface (24)
/// and one frame header (9). A TLS ClientHello is longer.
const HANDSHAKE_BYTES: usize = 33;

/// Descriptors kept free for everything else (metrics, checkpoint files, logs).
const RESERVED_FDS: u64 = 64;

/// Accepts until `accept` yields None; after a failed accept, pauses for the next delay of a
/// [`Backoff`] before trying again, so that a persistent error cannot spin.
/// Failures count in `lmap_accept_errors_total{listener}` and are logged once per streak.
pub(crate) async fn accept_loop<S, A, AF, P, PF>(
    listener: &'static str,
    mut accept: A,
    mut pause: P,
    mut serve: impl FnMut(S),
) where
    A: FnMut() -> AF,
    AF: Future<Output = Option<std::io::Result<S>>>,
    P: FnMut(Duration) -> PF,
    PF: Future<Output = ()>,
{
    let mut backoff = Backoff::default();
    while let Some(r) = accept().await {
        match r {
            Ok(sock) => {
                if backoff.succeeded() {
                    tracing::info!(listener, "accepting again");
                }
                serve(sock);
            }
            Err(e) => {
                metrics::counter!(m::ACCEPT_ERRORS, "listener" => listener).increment(1);
                let (delay, first) = backoff.failed();
                if first {
                    tracing::warn!(
                        listener,
                        error = %e,
                        "accept failed; retrying with backoff (logged once until it recovers)"
                    );
                }
                pause(delay).await;
            }
        }
    }
}

/// Pause after the n-th consecutive failure: 5 ms, doubling, at most 1 s.
#[derive(Debug, Default)]
struct Backoff {
    failures: u32,
}

impl Backoff {
    const FIRST: Duration = Duration::from_millis(5);
    const MAX: Duration = Duration::from_secs(1);

    /// Records a failure: the pause before the next try, and whether it starts a streak.
    fn failed(&mut self) -> (Duration, bool) {
        let delay = Self::FIRST
            .saturating_mul(1u32 << self.failures.min(16))
            .min(Self::MAX);
        self.failures = self.failures.saturating_add(1);
        (delay, self.failures == 1)
    }

    /// Records a success; true if it ends a streak of failures.
    fn succeeded(&mut self) -> bool {
        std::mem::take(&mut self.failures) > 0
    }
}

/// How the listener admits connections.
#[derive(Debug, Clone, Copy)]
pub struct ConnectionLimits {
    /// Open connections at most; a connection beyond it is closed at once.
    pub max_connections: usize,
    /// A connection that has not sent [`HANDSHAKE_BYTES`] by then is closed.
    pub handshake_timeout: Duration,
}

impl ConnectionLimits {
    /// `max_connections` lowered, if needed, to what the process's descriptor limit allows.
    pub fn within_fd_limit(self) -> ConnectionLimits {
        let mut l = self;
        if let Some(fds) = fd_limit() {
            let allowed = fds.saturating_sub(RESERVED_FDS).max(1) as usize;
            if allowed < l.max_connections {
                tracing::warn!(
                    max_connections = l.max_connections,
                    allowed,
                    fd_limit = fds,
                    "limits.max_connections lowered to the descriptor limit (ulimit -n) less a reserve"
                );
                l.max_connections = allowed;
            }
        }
        l
    }
}

fn fd_limit() -> Option<u64> {
    let mut r = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit writes into the struct we own.
    let ok = unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut r) } == 0;
    (ok && r.rlim_cur != libc::RLIM_INFINITY).then_some(r.rlim_cur)
}

/// A stream of admitted connections for `serve_with_incoming`. The accept loop runs until the
/// stream is dropped (tonic drops it when it stops accepting, which closes the listener).
pub fn incoming(
    listener: TcpListener,
    limits: ConnectionLimits,
) -> UnboundedReceiverStream<io::Result<Conn>> {
    // Unbounded: only admitted connections are queued, at most `max_connections` of them.
    let (tx, rx) = mpsc::unbounded_channel();
    let open = Arc::new(AtomicUsize::new(0));
    metrics::gauge!(m::CONNECTIONS_MAX).set(limits.max_connections as f64);
    tokio::spawn(async move {
        let tx = &tx;
        accept_loop(
            "grpc",
            || async {
                tokio::select! {
                    r = listener.accept() => Some(r.map(|(s, _)| s)),
                    _ = tx.closed() => None,
                }
            },
            tokio::time::sleep,
            |stream: TcpStream| {
                if open.load(Ordering::Relaxed) >= limits.max_connections {
                    metrics::counter!(m::CONNECTIONS_DROPPED, "reason" => "limit").increment(1);
                    LIMIT_LOG.warn(|n| {
                        tracing::warn!(
                            max_connections = limits.max_connections,
                            dropped = n,
                            "connection limit reached: new connections are closed"
                        );
                    });
                    return;
                }
                let _ = stream.set_nodelay(true);
                let _ = tx.send(Ok(Conn::new(
                    stream,
                    open.clone(),
                    limits.handshake_timeout,
                )));
            },
        )
        .await;
    });
    UnboundedReceiverStream::new(rx)
}

/// An admitted connection: counted while open, closed with an error if its handshake does not
/// arrive in time.
pub struct Conn {
    io: TcpStream,
    open: Arc<AtomicUsize>,
    /// Until the handshake bytes arrived.
    handshake: Option<Pin<Box<tokio::time::Sleep>>>,
    received: usize,
}

impl Conn {
    fn new(io: TcpStream, open: Arc<AtomicUsize>, timeout: Duration) -> Conn {
        let n = open.fetch_add(1, Ordering::Relaxed) + 1;
        metrics::gauge!(m::CONNECTIONS_OPEN).set(n as f64);
        Conn {
            io,
            open,
            handshake: Some(Box::pin(tokio::time::sleep(timeout))),
            received: 0,
        }
    }
}

impl Drop for Conn {
    fn drop(&mut self) {
        let n = self.open.fetch_sub(1, Ordering::Relaxed) - 1;
        metrics::gauge!(m::CONNECTIONS_OPEN).set(n as f64);
    }
}

impl Connected for Conn {
    type ConnectInfo = TcpConnectInfo;
    fn connect_info(&self) -> TcpConnectInfo {
        self.io.connect_info()
    }
}

impl AsyncRead for Conn {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = &mut *self;
        let before = buf.filled().len();
        let r = Pin::new(&mut this.io).poll_read(cx, buf);
        if this.handshake.is_none() {
            return r;
        }
        match r {
            Poll::Ready(Ok(())) => {
                this.received += buf.filled().len() - before;
                if this.received >= HANDSHAKE_BYTES {
                    this.handshake = None;
                }
                Poll::Ready(Ok(()))
            }
            Poll::Pending => match this.handshake.as_mut().map(|t| t.as_mut().poll(cx)) {
                Some(Poll::Ready(())) => {
                    this.handshake = None;
                    metrics::counter!(m::CONNECTIONS_DROPPED, "reason" => "handshake_timeout")
                        .increment(1);
                    let peer = this.io.peer_addr().ok();
                    HANDSHAKE_LOG.warn(|n| {
                        tracing::warn!(
                            peer = ?peer,
                            received = this.received,
                            timed_out = n,
                            "connection closed: no HTTP/2 handshake within the handshake timeout"
                        );
                    });
                    Poll::Ready(Err(io::Error::new(
                        io::ErrorKind::TimedOut,
                        "no HTTP/2 handshake within limits.handshake_timeout_ms",
                    )))
                }
                _ => Poll::Pending,
            },
            other => other,
        }
    }
}

impl AsyncWrite for Conn {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.io).poll_write(cx, buf)
    }
    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.io).poll_flush(cx)
    }
    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.io).poll_shutdown(cx)
    }
    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.io).poll_write_vectored(cx, bufs)
    }
    fn is_write_vectored(&self) -> bool {
        self.io.is_write_vectored()
    }
}

/// At most one log line per second for an event that a hostile client can repeat thousands of
/// times a second; the line carries how many events happened in all.
struct RateLimitedLog {
    events: AtomicU64,
    last_ms: AtomicU64,
}

static LIMIT_LOG: RateLimitedLog = RateLimitedLog::new();
static HANDSHAKE_LOG: RateLimitedLog = RateLimitedLog::new();

impl RateLimitedLog {
    const fn new() -> Self {
        RateLimitedLog {
            events: AtomicU64::new(0),
            last_ms: AtomicU64::new(0),
        }
    }

    fn warn(&self, log: impl FnOnce(u64)) {
        let n = self.events.fetch_add(1, Ordering::Relaxed) + 1;
        let now = process_ms();
        let last = self.last_ms.load(Ordering::Relaxed);
        if (last == 0 || now >= last + 1000)
            && self
                .last_ms
                .compare_exchange(last, now.max(1), Ordering::Relaxed, Ordering::Relaxed)
                .is_ok()
        {
            log(n);
        }
    }
}

fn process_ms() -> u64 {
    static START: std::sync::OnceLock<Instant> = std::sync::OnceLock::new();
    START.get_or_init(Instant::now).elapsed().as_millis() as u64
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::VecDeque;
    use std::io::Error;

    #[test]
    fn the_pause_doubles_to_a_cap_and_a_success_resets_it() {
        let mut b = Backoff::default();
        let ms = |d: Duration| d.as_millis();
        let first: Vec<(u128, bool)> = (0..10)
            .map(|_| b.failed())
            .map(|(d, f)| (ms(d), f))
            .collect();
        assert_eq!(
            first,
            vec![
                (5, true),
                (10, false),
                (20, false),
                (40, false),
                (80, false),
                (160, false),
                (320, false),
                (640, false),
                (1000, false),
                (1000, false)
            ]
        );
        assert!(b.succeeded());
        assert!(!b.succeeded());
        assert_eq!(b.failed(), (Backoff::FIRST, true));
    }

    #[tokio::test]
    async fn a_failing_accept_pauses_before_every_retry() {
        let fail = || Err(Error::other("too many open files"));
        let mut script: VecDeque<std::io::Result<u32>> =
            VecDeque::from([fail(), fail(), fail(), Ok(1), fail(), Ok(2), Ok(3)]);
        let (mut pauses, mut served) = (Vec::new(), Vec::new());
        accept_loop(
            "test",
            || std::future::ready(script.pop_front()),
            |d| {
                pauses.push(d.as_millis());
                std::future::ready(())
            },
            |s| served.push(s),
        )
        .await;
        assert_eq!(pauses, vec![5, 10, 20, 5]);
        assert_eq!(served, vec![1, 2, 3]);
    }
}
