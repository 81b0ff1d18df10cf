//! Accepted connections, as the HTTP/2 layer sees them.

use std::io;
use std::pin::Pin;
use std::task::{Context, Poll};

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::TcpStream;
use tonic::transport::server::{Connected, TcpConnectInfo};

/// An accepted TCP connection that tells h2 it takes no vectored writes,
/// so that the small frames of many streams share one write.
///
/// Why: h2 sends a DATA frame of 256 bytes or more as a write of its own
/// when the socket takes vectored writes, and a pose message is about
/// 320 bytes. Told there are none, h2 copies frames of up to 1 KiB into its
/// 16 KiB buffer instead, so the poses of all the streams on one connection
/// go out in one write per sample rather than one each (each write is a
/// trip through the TCP stack, about 6 µs of bellowsd's CPU on loopback
/// here). A connection with one stream writes the same bytes either way;
/// the copy costs far less than the write it saves.
#[derive(Debug)]
pub struct CoalescingIo(TcpStream);

impl CoalescingIo {
    /// Wraps an accepted connection.
    pub fn new(stream: TcpStream) -> Self {
        CoalescingIo(stream)
    }
}

impl AsyncRead for CoalescingIo {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.0).poll_read(cx, buf)
    }
}

impl AsyncWrite for CoalescingIo {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.0).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.0).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.0).poll_shutdown(cx)
    }

    fn is_write_vectored(&self) -> bool {
        false
    }
}

impl Connected for CoalescingIo {
    type ConnectInfo = TcpConnectInfo;

    fn connect_info(&self) -> TcpConnectInfo {
        self.0.connect_info()
    }
}

#[cfg(test)]
mod tests {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    use super::*;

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
        let mut got = [0u8; 4];
        io.read_exact(&mut got).await.expect("read");
        assert_eq!(&got, b"ping");
        io.write_all(b"pong").await.expect("write");
        io.flush().await.expect("flush");
        let (reply, client_addr) = client.await.expect("client");
        assert_eq!(&reply, b"pong");
        assert_eq!(io.connect_info().remote_addr(), Some(client_addr));
    }
}
