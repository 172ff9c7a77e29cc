//! Accepting and serving connections, plain or TLS, within limits a hostile client cannot
//! stretch: at most [`MAX_CONNECTIONS`] at once (past it the server stops accepting until one
//! closes, so a flood waits in the kernel's backlog instead of costing tasks and descriptors), a
//! TLS handshake within [`HANDSHAKE_TIMEOUT`], and every request's headers within
//! [`HEADER_READ_TIMEOUT`] of the connection's last answer (a keep-alive connection that says
//! nothing is closed then too, and so is a client that trickles its headers a byte at a time),
//! at most [`MAX_CONNECTIONS_PER_ADDRESS`] from one address (beyond it a connection is closed at
//! once), and a write the client does not take within [`WRITE_STALL_TIMEOUT`] ends the
//! connection (a client that stopped reading a large answer). Bodies are bounded by the router
//! (`app::BODY_LIMIT_BYTES`) and every request's handling by its timeout
//! (`app::REQUEST_TIMEOUT`), WebSocket messages by their handlers.

use std::collections::HashMap;
use std::convert::Infallible;
use std::future::Future;
use std::net::{IpAddr, SocketAddr};
use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use axum::extract::ConnectInfo;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::service::TowerToHyperService;
use tokio::net::TcpListener;
use tokio::sync::{Semaphore, watch};

/// Connections served at once (128 WebSockets and the consoles' REST connections fit).
pub const MAX_CONNECTIONS: usize = 512;
/// A client gets this long to finish its TLS handshake.
pub const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);
/// A request's headers must arrive within this (measured from when the server waits for them).
pub const HEADER_READ_TIMEOUT: Duration = Duration::from_secs(10);
/// Connections from one address at once: one host cannot take every place.
pub const MAX_CONNECTIONS_PER_ADDRESS: usize = 64;
/// A write the client does not take for this long (it stopped reading) ends the connection.
pub const WRITE_STALL_TIMEOUT: Duration = Duration::from_secs(30);
/// At shutdown, open connections get this long to finish their requests.
pub const DRAIN_TIMEOUT: Duration = Duration::from_secs(10);

/// The limits of [`serve`]; the server runs with the defaults (the constants above).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConnectionLimits {
    pub max_connections: usize,
    pub max_per_address: usize,
    pub handshake_timeout: Duration,
    pub header_read_timeout: Duration,
    pub write_stall_timeout: Duration,
}

impl Default for ConnectionLimits {
    fn default() -> Self {
        ConnectionLimits {
            max_connections: MAX_CONNECTIONS,
            max_per_address: MAX_CONNECTIONS_PER_ADDRESS,
            handshake_timeout: HANDSHAKE_TIMEOUT,
            header_read_timeout: HEADER_READ_TIMEOUT,
            write_stall_timeout: WRITE_STALL_TIMEOUT,
        }
    }
}

/// The kernel's send buffer per connection. Linux grows it to megabytes for a reader that
/// stalls, which would hold seconds of video before the hub's newest-frame-wins could drop any;
/// bounded, a slow viewer falls behind in frames the hub skips, not in stale frames queued.
pub const SEND_BUFFER_BYTES: usize = 256 * 1024;

/// Socket options of an accepted connection: no Nagle delay (deadman heartbeats and their
/// answers are small) and a bounded send buffer.
pub fn tune_connection(tcp: &tokio::net::TcpStream) {
    if let Err(error) = tcp.set_nodelay(true) {
        tracing::debug!(%error, "cannot set TCP_NODELAY");
    }
    if let Err(error) = socket2::SockRef::from(tcp).set_send_buffer_size(SEND_BUFFER_BYTES) {
        tracing::debug!(%error, "cannot bound the send buffer");
    }
}

/// Serves `router` on `listener` (TLS with `tls`) until `shutdown`, then lets the open
/// connections finish their requests.
pub async fn serve(
    listener: TcpListener,
    tls: Option<Arc<rustls::ServerConfig>>,
    router: Router,
    limits: ConnectionLimits,
    shutdown: impl Future<Output = ()> + Send + 'static,
) {
    let slots = Arc::new(Semaphore::new(limits.max_connections));
    let per_address = Arc::new(std::sync::Mutex::new(HashMap::<IpAddr, usize>::new()));
    let acceptor = tls.map(tokio_rustls::TlsAcceptor::from);
    // Each connection holds a receiver: sending tells them to finish, and the channel closing
    // (the last receiver dropped) says the last one has.
    let (stop, stopping) = watch::channel(());
    let mut shutdown = std::pin::pin!(shutdown);
    loop {
        let slot = tokio::select! {
            slot = Arc::clone(&slots).acquire_owned() => slot,
            () = &mut shutdown => break,
        };
        let Ok(slot) = slot else { break };
        let (tcp, peer) = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok(accepted) => accepted,
                Err(error) => {
                    // Out of file descriptors and the like: back off, keep serving.
                    tracing::warn!(%error, "cannot accept a connection");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            () = &mut shutdown => break,
        };
        let Some(address_slot) = AddressSlot::take(&per_address, peer.ip(), limits.max_per_address)
        else {
            tracing::debug!(%peer, "too many connections from this address; closed");
            continue;
        };
        tune_connection(&tcp);
        let tcp = StallGuard::new(tcp, limits.write_stall_timeout);
        let (router, acceptor, stopping) = (router.clone(), acceptor.clone(), stopping.clone());
        tokio::spawn(async move {
            let _slots = (slot, address_slot);
            match acceptor {
                Some(acceptor) => {
                    match tokio::time::timeout(limits.handshake_timeout, acceptor.accept(tcp)).await
                    {
                        Ok(Ok(tls)) => serve_connection(tls, peer, router, limits, stopping).await,
                        Ok(Err(error)) => tracing::debug!(%peer, %error, "TLS handshake failed"),
                        Err(_) => tracing::debug!(%peer, "TLS handshake timed out"),
                    }
                }
                None => serve_connection(tcp, peer, router, limits, stopping).await,
            }
        });
    }
    drop(listener);
    drop(stopping);
    let _ = stop.send(());
    // Bounded: a connection that never finishes must not keep the server (and its stop: the
    // arm's hold, the audit's flush) from ending.
    if tokio::time::timeout(DRAIN_TIMEOUT, stop.closed())
        .await
        .is_err()
    {
        tracing::warn!("connections still open {DRAIN_TIMEOUT:?} after shutdown; closing them");
    }
}

/// One connection's place in its address's count, given back on drop.
struct AddressSlot {
    counts: Arc<std::sync::Mutex<HashMap<IpAddr, usize>>>,
    address: IpAddr,
}

impl AddressSlot {
    fn take(
        counts: &Arc<std::sync::Mutex<HashMap<IpAddr, usize>>>,
        address: IpAddr,
        max: usize,
    ) -> Option<AddressSlot> {
        let mut map = counts
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let count = map.entry(address).or_insert(0);
        if *count >= max {
            return None;
        }
        *count += 1;
        Some(AddressSlot {
            counts: Arc::clone(counts),
            address,
        })
    }
}

impl Drop for AddressSlot {
    fn drop(&mut self) {
        let mut map = self
            .counts
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if let Some(count) = map.get_mut(&self.address) {
            *count -= 1;
            if *count == 0 {
                map.remove(&self.address);
            }
        }
    }
}

/// A connection whose writes must make progress: one the client has not taken for `limit` (it
/// stopped reading, so the kernel's buffer is full) fails, and the connection ends. Reads are
/// untouched (a WebSocket viewer says nothing for hours).
struct StallGuard<I> {
    io: I,
    limit: Duration,
    stalled: Option<std::pin::Pin<Box<tokio::time::Sleep>>>,
}

impl<I> StallGuard<I> {
    fn new(io: I, limit: Duration) -> StallGuard<I> {
        StallGuard {
            io,
            limit,
            stalled: None,
        }
    }

    /// A write's outcome, watched: progress clears the stall timer; `Pending` starts it, and
    /// once it has run `limit` the write fails.
    fn watch<T>(
        &mut self,
        cx: &mut std::task::Context<'_>,
        polled: std::task::Poll<std::io::Result<T>>,
    ) -> std::task::Poll<std::io::Result<T>> {
        if polled.is_ready() {
            self.stalled = None;
            return polled;
        }
        let limit = self.limit;
        let sleep = self
            .stalled
            .get_or_insert_with(|| Box::pin(tokio::time::sleep(limit)));
        if sleep.as_mut().poll(cx).is_ready() {
            return std::task::Poll::Ready(Err(std::io::Error::new(
                std::io::ErrorKind::TimedOut,
                "the client stopped reading",
            )));
        }
        std::task::Poll::Pending
    }
}

impl<I: tokio::io::AsyncRead + Unpin> tokio::io::AsyncRead for StallGuard<I> {
    fn poll_read(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &mut tokio::io::ReadBuf<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.io).poll_read(cx, buf)
    }
}

impl<I: tokio::io::AsyncWrite + Unpin> tokio::io::AsyncWrite for StallGuard<I> {
    fn poll_write(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &[u8],
    ) -> std::task::Poll<std::io::Result<usize>> {
        let polled = std::pin::Pin::new(&mut self.io).poll_write(cx, buf);
        self.watch(cx, polled)
    }

    fn poll_flush(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        let polled = std::pin::Pin::new(&mut self.io).poll_flush(cx);
        self.watch(cx, polled)
    }

    fn poll_shutdown(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.io).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> std::task::Poll<std::io::Result<usize>> {
        let polled = std::pin::Pin::new(&mut self.io).poll_write_vectored(cx, bufs);
        self.watch(cx, polled)
    }

    fn is_write_vectored(&self) -> bool {
        self.io.is_write_vectored()
    }
}

/// One HTTP/1.1 connection (WebSockets upgrade it), its requests tagged with the peer's address.
async fn serve_connection<I>(
    io: I,
    peer: SocketAddr,
    router: Router,
    limits: ConnectionLimits,
    mut stopping: watch::Receiver<()>,
) where
    I: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send + 'static,
{
    let service = tower::service_fn(
        move |mut request: axum::extract::Request<hyper::body::Incoming>| {
            request.extensions_mut().insert(ConnectInfo(peer));
            let mut router = router.clone();
            async move {
                let response = tower::Service::call(&mut router, request).await;
                Ok::<_, Infallible>(response.unwrap_or_else(|never| match never {}))
            }
        },
    );
    let mut builder = hyper::server::conn::http1::Builder::new();
    builder
        .timer(TokioTimer::new())
        .header_read_timeout(limits.header_read_timeout);
    let connection = builder
        .serve_connection(TokioIo::new(io), TowerToHyperService::new(service))
        .with_upgrades();
    let mut connection = std::pin::pin!(connection);
    tokio::select! {
        result = connection.as_mut() => {
            if let Err(error) = result {
                tracing::debug!(%peer, %error, "connection ended");
            }
            return;
        }
        _ = stopping.changed() => {}
    }
    connection.as_mut().graceful_shutdown();
    if let Err(error) = connection.await {
        tracing::debug!(%peer, %error, "connection ended");
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};
    use tokio::net::TcpStream;

    const QUICK: ConnectionLimits = ConnectionLimits {
        max_connections: 2,
        max_per_address: 2,
        handshake_timeout: Duration::from_millis(300),
        header_read_timeout: Duration::from_millis(300),
        write_stall_timeout: Duration::from_millis(300),
    };

    async fn start(limits: ConnectionLimits) -> (SocketAddr, tokio::sync::oneshot::Sender<()>) {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let router = Router::new()
            .route(
                "/",
                axum::routing::get(|ConnectInfo(peer): ConnectInfo<SocketAddr>| async move {
                    format!("hello {}", peer.ip())
                }),
            )
            .route(
                "/big",
                axum::routing::get(|| async { vec![b'x'; 64 * 1024 * 1024] }),
            );
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        tokio::spawn(serve(listener, None, router, limits, async {
            let _ = stopped.await;
        }));
        (addr, stop)
    }

    /// Reads until the server closes the connection (or `within` passes: `None`).
    async fn closed_within(stream: &mut TcpStream, within: Duration) -> Option<String> {
        let mut answer = Vec::new();
        match tokio::time::timeout(within, stream.read_to_end(&mut answer)).await {
            Ok(_) => Some(String::from_utf8_lossy(&answer).into_owned()),
            Err(_) => None,
        }
    }

    const REQUEST: &[u8] = b"GET / HTTP/1.1\r\nhost: x\r\n\r\n";

    #[tokio::test]
    async fn a_client_that_trickles_its_headers_or_says_nothing_is_closed() {
        let (addr, _stop) = start(QUICK).await;
        // Half a request line, then silence (slowloris).
        let mut slow = TcpStream::connect(addr).await.unwrap();
        slow.write_all(b"GET / HT").await.unwrap();
        let answer = closed_within(&mut slow, Duration::from_secs(3)).await;
        assert!(
            answer.is_some(),
            "a connection sending half its headers is closed"
        );
        // A keep-alive connection: answered, then closed once it says nothing more.
        let mut idle = TcpStream::connect(addr).await.unwrap();
        idle.write_all(REQUEST).await.unwrap();
        let answer = closed_within(&mut idle, Duration::from_secs(3))
            .await
            .expect("an idle keep-alive connection is closed");
        assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");
        assert!(
            answer.contains("hello 127.0.0.1"),
            "the peer's address: {answer}"
        );
    }

    #[tokio::test]
    async fn past_the_connection_cap_the_server_answers_only_when_a_place_frees() {
        let limits = ConnectionLimits {
            header_read_timeout: Duration::from_secs(30),
            ..QUICK
        };
        let (addr, _stop) = start(limits).await;
        let mut first = TcpStream::connect(addr).await.unwrap();
        let second = TcpStream::connect(addr).await.unwrap();
        // The kernel completes the third connection, but the server does not take it.
        let mut third = TcpStream::connect(addr).await.unwrap();
        third
            .write_all(b"GET / HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n")
            .await
            .unwrap();
        assert_eq!(
            closed_within(&mut third, Duration::from_millis(500)).await,
            None,
            "answered past the cap"
        );
        // The cap's connections are served.
        first
            .write_all(b"GET / HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n")
            .await
            .unwrap();
        let answer = closed_within(&mut first, Duration::from_secs(3))
            .await
            .unwrap();
        assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");
        drop(first);
        // A place freed: the third is answered.
        let answer = closed_within(&mut third, Duration::from_secs(3))
            .await
            .expect("the waiting connection is served once a place frees");
        assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");
        drop(second);
    }

    #[tokio::test]
    async fn one_address_cannot_take_every_place() {
        let limits = ConnectionLimits {
            max_connections: 10,
            max_per_address: 1,
            header_read_timeout: Duration::from_secs(30),
            ..QUICK
        };
        let (addr, _stop) = start(limits).await;
        let _first = TcpStream::connect(addr).await.unwrap();
        tokio::time::sleep(Duration::from_millis(100)).await;
        let mut second = TcpStream::connect(addr).await.unwrap();
        let _ = second.write_all(REQUEST).await;
        let answer = closed_within(&mut second, Duration::from_secs(3))
            .await
            .expect("the second connection from the address is closed at once");
        assert!(!answer.starts_with("HTTP/1.1 200"), "{answer}");
    }

    #[tokio::test]
    async fn a_client_that_stops_reading_a_large_answer_loses_the_connection() {
        let (addr, _stop) = start(QUICK).await;
        let socket = tokio::net::TcpSocket::new_v4().unwrap();
        socket.set_recv_buffer_size(4096).unwrap();
        let mut client = socket.connect(addr).await.unwrap();
        client
            .write_all(b"GET /big HTTP/1.1\r\nhost: x\r\n\r\n")
            .await
            .unwrap();
        // Not read for well over the stall limit: the server gives up on the connection.
        tokio::time::sleep(Duration::from_secs(2)).await;
        let mut received = 0usize;
        let mut buf = vec![0u8; 1 << 16];
        let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
        loop {
            match tokio::time::timeout_at(deadline, client.read(&mut buf)).await {
                Ok(Ok(0) | Err(_)) => break,
                Ok(Ok(n)) => received += n,
                Err(_) => panic!("the stalled connection is still open after {received} bytes"),
            }
        }
        assert!(
            received < 64 * 1024 * 1024,
            "the whole answer arrived ({received} bytes): the stall did not end it"
        );
    }
}
