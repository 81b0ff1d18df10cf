//! Accepted connections, as the HTTP/2 layer sees them: the accept loop,
//! TLS, and the coalescing of small frames into one write.

use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::mpsc;
use tokio_rustls::TlsAcceptor;
use tokio_rustls::rustls;
use tokio_rustls::rustls::pki_types::pem::PemObject as _;
use tokio_rustls::rustls::pki_types::{CertificateDer, PrivateKeyDer};
use tokio_rustls::server::TlsStream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::server::{Connected, TcpConnectInfo};
use tracing::{debug, info, warn};

use crate::error::ServerError;

/// How long a plain-text client has to send the HTTP/2 connection preface.
/// Until it does, the connection is not handed to the HTTP/2 layer: 400
/// silent connections once held their sockets forever, before any
/// authentication could run, and starved the server of file descriptors.
pub const PREFACE_TIMEOUT: Duration = Duration::from_secs(10);

/// The HTTP/2 client connection preface (RFC 9113 §3.4).
const PREFACE: &[u8; 24] = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n";

/// Bounds on the connections one listener holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConnectionLimits {
    /// Connections open at once (being set up or served); one more is closed at accept.
    pub max_connections: usize,
    /// Time to complete the TLS handshake, or to send the HTTP/2 preface in plain text.
    pub setup_timeout: Duration,
}

impl Default for ConnectionLimits {
    fn default() -> Self {
        ConnectionLimits { max_connections: 256, setup_timeout: PREFACE_TIMEOUT }
    }
}

/// The pause after an accept error that is not the peer's (a full file
/// descriptor table, say), so that the loop does not spin while it lasts.
const ACCEPT_BACKOFF: Duration = Duration::from_millis(50);

/// An accepted connection, plain or TLS, that tells h2 it takes no vectored
/// writes, so that the small frames of many streams share one write.
///
/// Why: h2 sends a DATA frame of 256 bytes or more as a write of its own
/// when the socket takes vectored writes, and a pose message is about
/// 320 bytes. Told there are none, h2 copies frames of up to 1 KiB into its
/// 16 KiB buffer instead, so the poses of all the streams on one connection
/// go out in one write per sample rather than one each (each write is a
/// trip through the TCP stack; `bellows-bench stream` measures the
/// difference, docs/performance.md). A connection with one stream writes the same bytes either way;
/// the copy costs far less than the write it saves.
///
/// Under TLS the same holds one layer up: tokio-rustls takes vectored
/// writes, so with tonic's own TLS every pose of every stream became a TLS
/// record and a socket write of its own. Here h2 hands rustls one buffer
/// per sample, which becomes one write of a few records of up to 16 KiB.
#[derive(Debug)]
pub struct CoalescingIo(Transport, Option<tokio::sync::OwnedSemaphorePermit>);

#[derive(Debug)]
enum Transport {
    Tcp(TcpStream),
    // Boxed: a rustls connection is a few hundred bytes beside a TcpStream's few.
    Tls(Box<TlsStream<TcpStream>>),
}

impl CoalescingIo {
    /// Wraps an accepted plain-text connection.
    pub fn new(stream: TcpStream) -> Self {
        CoalescingIo(Transport::Tcp(stream), None)
    }

    /// Wraps a connection whose TLS handshake has completed.
    pub fn tls(stream: TlsStream<TcpStream>) -> Self {
        CoalescingIo(Transport::Tls(Box::new(stream)), None)
    }

    /// Holds `permit` for as long as the connection lives (the connection cap).
    fn holding(mut self, permit: tokio::sync::OwnedSemaphorePermit) -> Self {
        self.1 = Some(permit);
        self
    }

    /// Whether the connection is TLS.
    pub fn is_tls(&self) -> bool {
        matches!(self.0, Transport::Tls(_))
    }
}

impl AsyncRead for CoalescingIo {
    fn poll_read(self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        match &mut self.get_mut().0 {
            Transport::Tcp(s) => Pin::new(s).poll_read(cx, buf),
            Transport::Tls(s) => Pin::new(s.as_mut()).poll_read(cx, buf),
        }
    }
}

impl AsyncWrite for CoalescingIo {
    fn poll_write(self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<io::Result<usize>> {
        match &mut self.get_mut().0 {
            Transport::Tcp(s) => Pin::new(s).poll_write(cx, buf),
            Transport::Tls(s) => Pin::new(s.as_mut()).poll_write(cx, buf),
        }
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        match &mut self.get_mut().0 {
            Transport::Tcp(s) => Pin::new(s).poll_flush(cx),
            Transport::Tls(s) => Pin::new(s.as_mut()).poll_flush(cx),
        }
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        match &mut self.get_mut().0 {
            Transport::Tcp(s) => Pin::new(s).poll_shutdown(cx),
            Transport::Tls(s) => Pin::new(s.as_mut()).poll_shutdown(cx),
        }
    }

    fn is_write_vectored(&self) -> bool {
        false
    }
}

impl Connected for CoalescingIo {
    type ConnectInfo = TcpConnectInfo;

    fn connect_info(&self) -> TcpConnectInfo {
        match &self.0 {
            Transport::Tcp(s) => s.connect_info(),
            Transport::Tls(s) => s.get_ref().0.connect_info(),
        }
    }
}

/// A TLS acceptor for `cert_pem` (the chain, leaf first) and `key_pem`
/// (PKCS#8, PKCS#1 or SEC1), offering HTTP/2 only, as gRPC needs.
///
/// The crypto provider is named (ring, the one tonic is built with) rather
/// than taken from the process default, which is ambiguous, and a panic,
/// when more than one provider is compiled in.
// rustls 0.23.48 deprecates ring's provider for its lack of post-quantum key
// exchange; that needs aws-lc-rs, a C and CMake build, and tonic's clients
// here speak ring's suites (X25519, P-256, P-384).
#[allow(deprecated)]
pub fn tls_acceptor(cert_pem: &[u8], key_pem: &[u8]) -> Result<TlsAcceptor, ServerError> {
    let tls = |m: String| ServerError::Config(format!("TLS: {m}"));
    let chain =
        CertificateDer::pem_slice_iter(cert_pem).collect::<Result<Vec<_>, _>>().map_err(|e| tls(format!("the certificate file: {e}")))?;
    if chain.is_empty() {
        return Err(tls("the certificate file holds no PEM certificate".into()));
    }
    let key = PrivateKeyDer::from_pem_slice(key_pem).map_err(|e| tls(format!("the key file: {e}")))?;
    let mut config = rustls::ServerConfig::builder_with_provider(Arc::new(rustls::crypto::ring::default_provider()))
        .with_safe_default_protocol_versions()
        .map_err(|e| tls(e.to_string()))?
        .with_no_client_auth()
        .with_single_cert(chain, key)
        .map_err(|e| tls(format!("the certificate and key: {e}")))?;
    config.alpn_protocols = vec![b"h2".to_vec()];
    Ok(TlsAcceptor::from(Arc::new(config)))
}

/// The connections accepted on `listener`, with TCP_NODELAY set and, given
/// an acceptor, their TLS handshakes done, as a stream for tonic's
/// `serve_with_incoming`.
///
/// Why not tonic's own accept loop: its connections cannot be wrapped after
/// its TLS layer (see [`CoalescingIo`]), and on an accept error such as a
/// full file descriptor table it retries at once, spinning for as long as
/// the error lasts; this loop logs it and pauses. The stream never yields
/// an error. The loop ends when the stream is dropped (tonic drops it when
/// shutdown begins), which closes the listener.
///
/// Every connection counts against `limits.max_connections` from its accept
/// until it closes; one over the cap is closed at once. A connection is handed
/// on only once it has set itself up within `limits.setup_timeout`: the TLS
/// handshake, or in plain text the HTTP/2 preface (anything else is closed).
pub fn incoming(listener: TcpListener, tls: Option<TlsAcceptor>, limits: ConnectionLimits) -> ReceiverStream<io::Result<CoalescingIo>> {
    let (tx, rx) = mpsc::channel(16);
    tokio::spawn(accept_loop(listener, tls, limits, tx));
    ReceiverStream::new(rx)
}

/// Waits until the first bytes of `tcp` are the HTTP/2 preface, without consuming them.
async fn preface(tcp: &TcpStream) -> io::Result<bool> {
    let mut buf = [0u8; PREFACE.len()];
    loop {
        let n = tcp.peek(&mut buf).await?;
        if n == 0 || buf[..n] != PREFACE[..n] {
            return Ok(false);
        }
        if n == PREFACE.len() {
            return Ok(true);
        }
        // A partial preface: wait for more to arrive, not for the same bytes again.
        tcp.readable().await?;
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

async fn accept_loop(
    listener: TcpListener,
    tls: Option<TlsAcceptor>,
    limits: ConnectionLimits,
    tx: mpsc::Sender<io::Result<CoalescingIo>>,
) {
    let slots = Arc::new(tokio::sync::Semaphore::new(limits.max_connections));
    // Whether accepting is failing: warned once when it starts, not every retry.
    let mut failing = false;
    // Whether connections are being refused at the cap: warned once per episode.
    let mut full = false;
    loop {
        let accepted = tokio::select! {
            () = tx.closed() => return,
            a = listener.accept() => a,
        };
        let (tcp, peer) = match accepted {
            Ok(a) => a,
            Err(e) if is_the_peers(&e) => {
                debug!(error = %e, "a connection was lost before it was accepted");
                continue;
            }
            Err(e) => {
                if !failing {
                    warn!(error = %e, every = ?ACCEPT_BACKOFF, "could not accept a connection; retrying");
                }
                failing = true;
                tokio::select! {
                    () = tx.closed() => return,
                    () = tokio::time::sleep(ACCEPT_BACKOFF) => continue,
                }
            }
        };
        if std::mem::take(&mut failing) {
            info!(%peer, "accepting connections again");
        }
        // TCP_NODELAY on every connection: with Nagle's algorithm, a small
        // pose message waits for the peer's delayed ACK.
        if let Err(e) = tcp.set_nodelay(true) {
            debug!(%peer, error = %e, "could not set TCP_NODELAY");
        }
        let Ok(permit) = Arc::clone(&slots).try_acquire_owned() else {
            if !std::mem::replace(&mut full, true) {
                warn!(%peer, max = limits.max_connections, "connection cap reached: closing new connections until one ends");
            }
            drop(tcp);
            continue;
        };
        full = false;
        let (tls, tx, timeout) = (tls.clone(), tx.clone(), limits.setup_timeout);
        tokio::spawn(async move {
            let io = match tls {
                None => match tokio::time::timeout(timeout, preface(&tcp)).await {
                    Ok(Ok(true)) => CoalescingIo::new(tcp),
                    Ok(Ok(false)) => return debug!(%peer, "not an HTTP/2 client: closed"),
                    Ok(Err(e)) => return debug!(%peer, error = %e, "connection lost before its preface"),
                    Err(_) => return debug!(%peer, after = ?timeout, "no HTTP/2 preface in time: closed"),
                },
                Some(acceptor) => match tokio::time::timeout(timeout, acceptor.accept(tcp)).await {
                    Ok(Ok(stream)) => CoalescingIo::tls(stream),
                    Ok(Err(e)) => return debug!(%peer, error = %e, "TLS handshake failed"),
                    Err(_) => return debug!(%peer, after = ?timeout, "TLS handshake timed out"),
                },
            };
            // A send error means serving has ended; the connection is dropped.
            let _ = tx.send(Ok(io.holding(permit))).await;
        });
    }
}

/// Accept errors that concern one connection only.
fn is_the_peers(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::ConnectionAborted | io::ErrorKind::ConnectionReset | io::ErrorKind::Interrupted | io::ErrorKind::WouldBlock
    )
}

#[cfg(test)]
mod tests {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    use super::*;

    /// Reads the client's "ping" through `io` and answers "pong".
    async fn answer_ping(io: &mut CoalescingIo) {
        let mut got = [0u8; 4];
        io.read_exact(&mut got).await.expect("read");
        assert_eq!(&got, b"ping");
        io.write_all(b"pong").await.expect("write");
        io.flush().await.expect("flush");
    }

    #[tokio::test]
    async fn bytes_pass_both_ways_and_the_peer_is_known() {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.expect("bind");
        let addr = listener.local_addr().expect("addr");
        let client = tokio::spawn(async move {
            let mut c = TcpStream::connect(addr).await.expect("connect");
            c.write_all(b"ping").await.expect("write");
            let mut got = [0u8; 4];
            c.read_exact(&mut got).await.expect("read");
            (got, c.local_addr().expect("local"))
        });
        let (s, _) = listener.accept().await.expect("accept");
        let mut io = CoalescingIo::new(s);
        assert!(!io.is_write_vectored(), "h2 must see no vectored writes to coalesce frames");
        answer_ping(&mut io).await;
        let (reply, client_addr) = client.await.expect("client");
        assert_eq!(&reply, b"pong");
        assert_eq!(io.connect_info().remote_addr(), Some(client_addr));
    }

    fn certificate() -> (String, String) {
        let c = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).expect("self-signed certificate");
        (c.cert.pem(), c.signing_key.serialize_pem())
    }

    #[allow(deprecated)] // ring's provider: see tls_acceptor
    fn connector(cert_pem: &str) -> tokio_rustls::TlsConnector {
        let mut roots = rustls::RootCertStore::empty();
        for c in CertificateDer::pem_slice_iter(cert_pem.as_bytes()) {
            roots.add(c.expect("certificate")).expect("root");
        }
        let mut config = rustls::ClientConfig::builder_with_provider(Arc::new(rustls::crypto::ring::default_provider()))
            .with_safe_default_protocol_versions()
            .expect("versions")
            .with_root_certificates(roots)
            .with_no_client_auth();
        config.alpn_protocols = vec![b"h2".to_vec()];
        tokio_rustls::TlsConnector::from(Arc::new(config))
    }

    /// A TLS accept loop on a port of its own: its certificate, address and connections.
    async fn tls_incoming() -> (String, std::net::SocketAddr, ReceiverStream<io::Result<CoalescingIo>>) {
        let (cert, key) = certificate();
        let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
        let addr = listener.local_addr().expect("addr");
        let acceptor = tls_acceptor(cert.as_bytes(), key.as_bytes()).expect("acceptor");
        (cert.clone(), addr, incoming(listener, Some(acceptor), ConnectionLimits::default()))
    }

    /// A client's completed handshake with `addr`, trusting `cert`.
    async fn tls_connect(addr: std::net::SocketAddr, cert: &str) -> tokio_rustls::client::TlsStream<TcpStream> {
        let tcp = TcpStream::connect(addr).await.expect("connect");
        let name = rustls::pki_types::ServerName::try_from("localhost").expect("name");
        connector(cert).connect(name, tcp).await.expect("handshake")
    }

    #[tokio::test]
    async fn a_stalled_tls_handshake_does_not_hold_up_the_next_client() {
        use tokio_stream::StreamExt as _;
        let (cert, addr, mut conns) = tls_incoming().await;
        // Connects and never says a word: its handshake waits for the setup timeout.
        let _stalled = TcpStream::connect(addr).await.expect("connect");
        let client = tokio::spawn(async move {
            let mut tls = tls_connect(addr, &cert).await;
            assert_eq!(tls.get_ref().1.alpn_protocol(), Some(&b"h2"[..]), "gRPC needs HTTP/2 negotiated");
            tls.write_all(b"ping").await.expect("write");
            let mut got = [0u8; 4];
            tls.read_exact(&mut got).await.expect("read");
            got
        });
        let next = tokio::time::timeout(Duration::from_secs(5), conns.next()).await.expect("the second client is not held up");
        let mut io = next.expect("a connection").expect("no error is ever yielded");
        assert!(io.is_tls());
        assert!(!io.is_write_vectored(), "h2 must see no vectored writes under TLS either");
        answer_ping(&mut io).await;
        assert_eq!(&client.await.expect("client"), b"pong");
    }

    #[tokio::test]
    async fn a_failed_handshake_is_dropped_and_serving_goes_on() {
        use tokio_stream::StreamExt as _;
        let (cert, addr, mut conns) = tls_incoming().await;
        // Plain HTTP/2 against the TLS port: the handshake fails and nothing is yielded for it.
        let mut plain = TcpStream::connect(addr).await.expect("connect");
        plain.write_all(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n").await.expect("write");
        let mut rest = Vec::new();
        let _ = tokio::time::timeout(Duration::from_secs(5), plain.read_to_end(&mut rest)).await.expect("the server hangs up");
        let _tls = tls_connect(addr, &cert).await;
        let io = tokio::time::timeout(Duration::from_secs(5), conns.next()).await.expect("served").expect("a connection").expect("ok");
        assert!(io.is_tls());
    }

    #[tokio::test]
    async fn the_listener_closes_when_serving_drops_the_stream() {
        let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
        let addr = listener.local_addr().expect("addr");
        drop(incoming(listener, None, ConnectionLimits::default()));
        let deadline = tokio::time::Instant::now() + Duration::from_secs(5);
        while TcpStream::connect(addr).await.is_ok() {
            assert!(tokio::time::Instant::now() < deadline, "the listener is still open");
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    }

    /// Connects, sends `bytes`, and says whether the server closed the connection within `secs`.
    async fn closed_after(addr: std::net::SocketAddr, bytes: &[u8], secs: f64) -> (TcpStream, bool) {
        let mut c = TcpStream::connect(addr).await.expect("connect");
        c.write_all(bytes).await.expect("write");
        let mut buf = [0u8; 64];
        let closed = matches!(tokio::time::timeout(Duration::from_secs_f64(secs), c.read(&mut buf)).await, Ok(Ok(0)) | Ok(Err(_)));
        (c, closed)
    }

    #[tokio::test]
    async fn plain_text_connections_are_handed_on_only_after_the_http2_preface() {
        use tokio_stream::StreamExt as _;
        let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
        let addr = listener.local_addr().expect("addr");
        let limits = ConnectionLimits { max_connections: 8, setup_timeout: Duration::from_millis(300) };
        let mut conns = incoming(listener, None, limits);
        // Silent: closed at the timeout, never handed to HTTP/2.
        let (_silent, closed) = closed_after(addr, b"", 2.0).await;
        assert!(closed, "a silent connection must be closed at the setup timeout");
        // Half a preface, then nothing: the same.
        let (_half, closed) = closed_after(addr, &PREFACE[..10], 2.0).await;
        assert!(closed);
        // Not HTTP/2 at all: closed at once.
        let (_http1, closed) = closed_after(addr, b"GET / HTTP/1.1\r\n\r\n", 2.0).await;
        assert!(closed);
        // The preface in two pieces: handed on, with its bytes unread.
        let mut ok = TcpStream::connect(addr).await.expect("connect");
        ok.write_all(&PREFACE[..7]).await.expect("write");
        tokio::time::sleep(Duration::from_millis(50)).await;
        ok.write_all(&PREFACE[7..]).await.expect("write");
        let mut io = tokio::time::timeout(Duration::from_secs(2), conns.next()).await.expect("handed on").expect("one").expect("ok");
        let mut got = [0u8; 24];
        io.read_exact(&mut got).await.expect("the preface is still there for h2");
        assert_eq!(&got, PREFACE);
    }

    #[tokio::test]
    async fn connections_over_the_cap_are_closed_and_a_slot_frees_when_one_ends() {
        use tokio_stream::StreamExt as _;
        let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
        let addr = listener.local_addr().expect("addr");
        let mut conns = incoming(listener, None, ConnectionLimits { max_connections: 2, setup_timeout: Duration::from_secs(5) });
        let mut held = Vec::new();
        for _ in 0..2 {
            let mut c = TcpStream::connect(addr).await.expect("connect");
            c.write_all(PREFACE).await.expect("write");
            held.push(tokio::time::timeout(Duration::from_secs(2), conns.next()).await.expect("served").expect("one").expect("ok"));
        }
        let (_third, closed) = closed_after(addr, PREFACE, 2.0).await;
        assert!(closed, "a third connection over a cap of two must be closed");
        drop(held.pop());
        let mut fourth = TcpStream::connect(addr).await.expect("connect");
        fourth.write_all(PREFACE).await.expect("write");
        tokio::time::timeout(Duration::from_secs(2), conns.next()).await.expect("a freed slot is used").expect("one").expect("ok");
    }

    #[test]
    fn bad_tls_files_are_named() {
        let (cert, key) = certificate();
        let err = |c: &str, k: &str| tls_acceptor(c.as_bytes(), k.as_bytes()).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(err("", &key).contains("holds no PEM certificate"), "{}", err("", &key));
        assert!(err(&cert, "not a key").contains("the key file"), "{}", err(&cert, "not a key"));
        assert!(err(&cert, &cert).contains("the key file"), "{}", err(&cert, &cert));
        let other = certificate().1;
        assert!(err(&cert, &other).contains("the certificate and key"), "{}", err(&cert, &other));
        assert!(tls_acceptor(cert.as_bytes(), key.as_bytes()).is_ok());
    }
}
