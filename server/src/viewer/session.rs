//! One viewer's connection: the WebSocket upgrade, a [`Sink`] that the
//! SDK's [`Context`] routes the viewer's channels to, and the two loops
//! that read the viewer's requests and write its queue.
//!
//! Why not the SDK's own `WebSocketServer`: its client loop writes and
//! flushes every message on its own, so one viewer of a joint meant about
//! 1 100 loopback writes a second; and it has no connection cap or
//! handshake deadline, so bellowsd relayed every viewer through a front
//! port of its own, a second hop for every byte. The SDK's extension point
//! for this is the [`Sink`]: here the SDK still defines the protocol (every
//! message's encoding and parsing, in [`foxglove::ws_protocol`]) and still
//! routes each channel to the sinks subscribed to it, and bellows owns
//! only the socket. The feed logs a joint's messages in one burst a scene
//! period, and the writer sends what a burst queued in one write: about 60
//! writes a second at the default scene rate, whatever the message rate.
//! In alternating runs of `bellows-bench viewer`, this halved what a
//! viewer costs (docs/performance.md).

use std::borrow::Cow;
use std::collections::{HashMap, VecDeque};
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::{Arc, Mutex, PoisonError};
use std::task::{Context as TaskContext, Poll};
use std::time::Duration;

use foxglove::ws_protocol::BinaryMessage;
use foxglove::ws_protocol::client::{ClientMessage, Subscribe, Unsubscribe};
use foxglove::ws_protocol::server::advertise_schema_table::SchemaTable;
use foxglove::ws_protocol::server::{Advertise, MessageData, ServerInfo, Status, advertise};
use foxglove::{ChannelId, Context, FoxgloveError, Metadata, RawChannel, Sink, SinkId};
use futures_util::{SinkExt, StreamExt};
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, ReadBuf};
use tokio::net::TcpStream;
use tokio::sync::{Notify, OwnedSemaphorePermit};
use tokio_tungstenite::WebSocketStream;
use tokio_tungstenite::tungstenite::handshake::server::{ErrorResponse, Request, Response};
use tokio_tungstenite::tungstenite::http::{HeaderValue, StatusCode};
use tokio_tungstenite::tungstenite::protocol::WebSocketConfig;
use tokio_tungstenite::tungstenite::{Error as WsError, Message};
use tokio_util::sync::CancellationToken;
use tracing::debug;

/// The longest upgrade request accepted (a browser's is under 2 KiB).
const MAX_REQUEST_BYTES: usize = 16 * 1024;

/// The longest message a viewer may send: its requests are subscriptions,
/// a few hundred bytes.
const MAX_CLIENT_MESSAGE_BYTES: usize = 64 * 1024;

/// Control messages (statuses, the advertisement) a viewer may leave
/// unread before it is closed: only a viewer that sends requests far
/// faster than it reads their answers gets there.
const MAX_CONTROL_BACKLOG: usize = 256;

/// The subprotocols served, newest first; the newest a viewer offers is chosen.
///
/// `foxglove.sdk.v1.1` advertises schemas once each in a table, the SDK's
/// newest; `foxglove.sdk.v1` is the SDK's name for the protocol's first
/// version, and `foxglove.websocket.v1` that version's first name, which
/// `@foxglove/ws-protocol`'s client, foxglove_bridge before 3.x and
/// Lichtblick before its PR #819 offer. Foxglove states that the last two
/// are one protocol renamed (docs/foxglove.md has the sources).
const SUBPROTOCOLS: [&str; 3] = ["foxglove.sdk.v1.1", "foxglove.sdk.v1", "foxglove.websocket.v1"];

/// What every viewer is told at connection: made once when the view starts.
pub(super) struct Greeting {
    /// `serverInfo`, as JSON.
    server_info: String,
    /// `advertise` with every channel, schemas inline (the first version).
    advertise_inline: String,
    /// The same with a schema table (`foxglove.sdk.v1.1`).
    advertise_table: String,
    /// Every channel, by its id.
    channels: HashMap<ChannelId, Arc<RawChannel>>,
}

impl Greeting {
    /// The greeting for `channels`; a channel whose schema cannot be
    /// advertised is logged by the SDK and left out.
    pub(super) fn new(name: &str, session_id: String, channels: &[Arc<RawChannel>]) -> Self {
        let info = ServerInfo::new(name).with_session_id(session_id);
        let inline: Advertise<'_> = advertise::advertise_channels(channels);
        let table = SchemaTable::default().deduplicate(&inline);
        use foxglove::ws_protocol::JsonMessage as _;
        let advertised: std::collections::HashSet<u64> = inline.channels.iter().map(|c| c.id).collect();
        Greeting {
            server_info: info.to_string(),
            advertise_inline: inline.to_string(),
            advertise_table: table.to_string(),
            channels: channels.iter().filter(|c| advertised.contains(&u64::from(c.id()))).map(|c| (c.id(), Arc::clone(c))).collect(),
        }
    }
}

/// A viewer's limits.
#[derive(Clone, Debug)]
pub(super) struct Limits {
    /// Data messages queued for the viewer; past this the oldest is dropped.
    pub queue: usize,
    /// How long a burst may take to be written before the viewer is closed.
    pub write: Duration,
    /// Origins allowed to open the view (requests without one always are).
    pub origins: Arc<Vec<String>>,
    /// The whole upgrade (request read and answered) must fit in this.
    pub handshake: Duration,
}

/// Serves one viewer on `stream`, which holds `place` under the view's cap
/// while it is open, until it closes, errs or `stop`.
pub(super) async fn serve(
    stream: TcpStream,
    place: OwnedSemaphorePermit,
    peer: SocketAddr,
    ctx: Arc<Context>,
    greeting: Arc<Greeting>,
    limits: Limits,
    stop: CancellationToken,
) -> Result<(), WsError> {
    stream.set_nodelay(true)?;
    let (ws, protocol) = tokio::time::timeout(limits.handshake, upgrade(stream, place, &limits.origins))
        .await
        .map_err(|_| std::io::Error::new(std::io::ErrorKind::TimedOut, "no WebSocket upgrade in time"))??;
    let viewer = Arc::new(Viewer::new(peer, limits.queue, Arc::clone(&greeting)));
    viewer.control(Message::text(greeting.server_info.clone()));
    viewer.control(Message::text(if protocol == SUBPROTOCOLS[0] {
        greeting.advertise_table.clone()
    } else {
        greeting.advertise_inline.clone()
    }));
    ctx.add_sink(Arc::clone(&viewer) as Arc<dyn Sink>);
    debug!(%peer, protocol, "Foxglove viewer connected");
    let (tx, mut rx) = ws.split();
    // The writer is a task of its own: in one task with the reader, every
    // burst's wake would poll the reader too, and tungstenite zero-fills its
    // read buffer at every poll.
    let mut writer = tokio::spawn(write(tx, Arc::clone(&viewer), limits.write, stop));
    let reader = async {
        while let Some(m) = rx.next().await {
            match m? {
                Message::Close(_) => return Ok(()),
                m @ (Message::Text(_) | Message::Binary(_)) => viewer.request(&ctx, &m),
                _ => {}
            }
        }
        Ok(())
    };
    let end: Result<(), WsError> = tokio::select! {
        r = reader => {
            writer.abort();
            r
        }
        r = &mut writer => r.unwrap_or(Ok(())),
    };
    ctx.remove_sink(viewer.id);
    let dropped = viewer.outbox().dropped;
    if dropped > 0 {
        debug!(%peer, dropped, "the Foxglove viewer fell behind and lost messages");
    }
    end
}

/// The sending half of a viewer's WebSocket.
type Tx = futures_util::stream::SplitSink<WebSocketStream<Rewound>, Message>;

/// Writes what the viewer's outbox gains until the viewer is closed, or
/// `stop`: then a Close frame, unless the viewer has stopped reading.
async fn write(mut tx: Tx, viewer: Arc<Viewer>, deadline: Duration, stop: CancellationToken) -> Result<(), WsError> {
    tokio::select! {
        r = pump(&mut tx, &viewer, deadline) => return r,
        _ = stop.cancelled() => {}
    }
    let _ = tokio::time::timeout(Duration::from_secs(1), tx.send(Message::Close(None))).await;
    Ok(())
}

/// Everything queued at each wake, in one flush. Cancelling it between
/// two messages is safe: tungstenite keeps what it has not yet written,
/// whole frames in order, in front of whatever comes next.
async fn pump(tx: &mut Tx, viewer: &Viewer, deadline: Duration) -> Result<(), WsError> {
    loop {
        viewer.wake.notified().await;
        let (batch, overrun) = viewer.take();
        // A viewer whose socket takes nothing for `deadline` has stopped
        // reading: it is closed, and its place under the cap freed, rather
        // than holding it with the writer blocked for ever.
        let stalled = || std::io::Error::new(std::io::ErrorKind::TimedOut, "the viewer read nothing within the write deadline");
        tokio::time::timeout(deadline, async {
            for m in batch {
                tx.feed(m).await?;
            }
            Ok::<(), WsError>(())
        })
        .await
        .map_err(|_| stalled())??;
        if overrun {
            tx.feed(Message::from(&Status::error("bellowsd closes this connection: it left too many of its requests' answers unread")))
                .await?;
            tx.send(Message::Close(None)).await.ok();
            return Ok(());
        }
        tokio::time::timeout(deadline, tx.flush()).await.map_err(|_| stalled())??;
    }
}

/// Reads the upgrade request (at most [`MAX_REQUEST_BYTES`]), then answers
/// it with tungstenite, choosing the newest of [`SUBPROTOCOLS`] offered.
/// A request that offers none is answered 400.
async fn upgrade(
    stream: TcpStream,
    place: OwnedSemaphorePermit,
    origins: &[String],
) -> Result<(WebSocketStream<Rewound>, &'static str), WsError> {
    // From here the place and the socket go together, whatever ends the connection.
    let mut conn = Rewound { head: Vec::new(), at: 0, _place: place, inner: stream };
    conn.head = read_head(&mut conn.inner).await?;
    let mut chosen = None;
    let choose = |req: &Request, mut res: Response| -> Result<Response, ErrorResponse> {
        // A browser says which page opens the socket; a page of another
        // origin must not read the joint through a port on this machine.
        if let Some(origin) = req.headers().get("origin") {
            let allowed = origin.to_str().is_ok_and(|o| origins.iter().any(|a| a.eq_ignore_ascii_case(o.trim())));
            if !allowed {
                let mut e = ErrorResponse::new(Some(format!(
                    "origin {:?} may not open this view (foxglove.allowed_origins)",
                    crate::limits::clip(&String::from_utf8_lossy(origin.as_bytes()))
                )));
                *e.status_mut() = StatusCode::FORBIDDEN;
                return Err(e);
            }
        }
        let offered: Vec<&str> = req
            .headers()
            .get_all("sec-websocket-protocol")
            .iter()
            .filter_map(|v| v.to_str().ok())
            .flat_map(|v| v.split(','))
            .map(str::trim)
            .collect();
        match choose_subprotocol(&offered) {
            Some(p) => {
                res.headers_mut().insert("sec-websocket-protocol", HeaderValue::from_static(p));
                chosen = Some(p);
                Ok(res)
            }
            None => {
                let mut e = ErrorResponse::new(Some(format!("offer one of the subprotocols {}", SUBPROTOCOLS.join(", "))));
                *e.status_mut() = StatusCode::BAD_REQUEST;
                Err(e)
            }
        }
    };
    // tungstenite zero-fills a read buffer's worth at every read; a viewer
    // sends a few hundred bytes at a time, so its 128 KiB default is waste.
    let config = WebSocketConfig::default()
        .read_buffer_size(4096)
        .max_message_size(Some(MAX_CLIENT_MESSAGE_BYTES))
        .max_frame_size(Some(MAX_CLIENT_MESSAGE_BYTES));
    let ws = tokio_tungstenite::accept_hdr_async_with_config(conn, choose, Some(config)).await?;
    // The callback ran and accepted, or the upgrade failed above.
    let protocol = chosen.unwrap_or(SUBPROTOCOLS[2]);
    Ok((ws, protocol))
}

/// The newest of [`SUBPROTOCOLS`] in `offered`.
fn choose_subprotocol(offered: &[&str]) -> Option<&'static str> {
    SUBPROTOCOLS.into_iter().find(|p| offered.contains(p))
}

/// The bytes up to and including the blank line that ends an HTTP header
/// (and whatever came with them).
async fn read_head(from: &mut TcpStream) -> std::io::Result<Vec<u8>> {
    let mut head = Vec::with_capacity(1024);
    let mut buf = [0u8; 2048];
    loop {
        let n = from.read(&mut buf).await?;
        if n == 0 {
            return Err(std::io::Error::new(std::io::ErrorKind::UnexpectedEof, "closed before the HTTP header ended"));
        }
        head.extend_from_slice(&buf[..n]);
        if head.windows(4).any(|w| w == b"\r\n\r\n") {
            return Ok(head);
        }
        if head.len() > MAX_REQUEST_BYTES {
            return Err(std::io::Error::new(std::io::ErrorKind::InvalidData, "HTTP header longer than 16 KiB"));
        }
    }
}

/// The connection with the bytes already read from it in front: the
/// request header, read here under a size limit, then read again by
/// tungstenite's handshake.
///
/// It also holds the connection's place under the view's cap, declared
/// before the socket so that it is given back before the socket closes:
/// a viewer that sees the close and connects again finds the place free.
struct Rewound {
    head: Vec<u8>,
    at: usize,
    _place: OwnedSemaphorePermit,
    inner: TcpStream,
}

impl AsyncRead for Rewound {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut TaskContext<'_>, buf: &mut ReadBuf<'_>) -> Poll<std::io::Result<()>> {
        let this = &mut *self;
        if this.at < this.head.len() {
            let n = buf.remaining().min(this.head.len() - this.at);
            buf.put_slice(&this.head[this.at..this.at + n]);
            this.at += n;
            if this.at == this.head.len() {
                this.head = Vec::new();
                this.at = 0;
            }
            return Poll::Ready(Ok(()));
        }
        Pin::new(&mut this.inner).poll_read(cx, buf)
    }
}

impl AsyncWrite for Rewound {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut TaskContext<'_>, buf: &[u8]) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write(cx, buf)
    }
    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut TaskContext<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write_vectored(cx, bufs)
    }
    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }
    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut TaskContext<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }
    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut TaskContext<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}

/// What waits to be written to a viewer.
#[derive(Default)]
struct Outbox {
    /// Answers and the greeting, never dropped.
    control: Vec<Message>,
    /// Channel messages, the oldest dropped past the queue's bound.
    data: VecDeque<Message>,
    /// Data messages dropped for a full queue.
    dropped: u64,
    /// The control backlog passed [`MAX_CONTROL_BACKLOG`].
    overrun: bool,
}

/// The viewer's subscriptions, both ways.
#[derive(Default)]
struct Subscriptions {
    by_channel: HashMap<ChannelId, u32>,
    by_id: HashMap<u32, ChannelId>,
}

/// One viewer as the SDK sees it: a sink that subscribes to channels as the
/// viewer asks.
struct Viewer {
    id: SinkId,
    peer: SocketAddr,
    queue: usize,
    greeting: Arc<Greeting>,
    subscriptions: Mutex<Subscriptions>,
    outbox: Mutex<Outbox>,
    /// Set when the outbox gains something; the writer waits on it.
    wake: Notify,
}

impl Viewer {
    fn new(peer: SocketAddr, queue: usize, greeting: Arc<Greeting>) -> Self {
        Viewer {
            id: SinkId::next(),
            peer,
            queue,
            greeting,
            subscriptions: Mutex::default(),
            outbox: Mutex::new(Outbox::default()),
            wake: Notify::new(),
        }
    }

    /// The outbox. A panic while it was held cannot leave it half-written
    /// (each change is one push or pop), so a poisoned lock is used as is.
    fn outbox(&self) -> std::sync::MutexGuard<'_, Outbox> {
        self.outbox.lock().unwrap_or_else(PoisonError::into_inner)
    }

    fn subscriptions(&self) -> std::sync::MutexGuard<'_, Subscriptions> {
        self.subscriptions.lock().unwrap_or_else(PoisonError::into_inner)
    }

    fn control(&self, m: Message) {
        {
            let mut o = self.outbox();
            if o.control.len() >= MAX_CONTROL_BACKLOG {
                o.overrun = true;
            } else {
                o.control.push(m);
            }
        }
        self.wake.notify_one();
    }

    fn status(&self, s: &Status) {
        self.control(Message::from(s));
    }

    /// Everything queued, answers first; and whether the viewer must be closed.
    fn take(&self) -> (Vec<Message>, bool) {
        let mut o = self.outbox();
        let mut batch = std::mem::take(&mut o.control);
        batch.extend(o.data.drain(..));
        (batch, o.overrun)
    }

    /// A request from the viewer. The view is read-only: it answers
    /// subscriptions, and every other operation with an error status.
    fn request(&self, ctx: &Context, m: &Message) {
        match ClientMessage::try_from(m) {
            Ok(ClientMessage::Subscribe(s)) => self.subscribe(ctx, s),
            Ok(ClientMessage::Unsubscribe(u)) => self.unsubscribe(ctx, u),
            Ok(other) => self.status(&Status::error(format!(
                "bellowsd's live view is read-only: it serves subscriptions only, not {}",
                operation(&other)
            ))),
            Err(e) => {
                debug!(peer = %self.peer, error = %e, "a Foxglove viewer sent an invalid message");
                self.status(&Status::error(format!("Invalid message: {e}")));
            }
        }
    }

    fn subscribe(&self, ctx: &Context, s: Subscribe) {
        let mut added = Vec::with_capacity(s.subscriptions.len());
        let mut problems = Vec::new();
        {
            let mut subs = self.subscriptions();
            for sub in s.subscriptions {
                let channel = ChannelId::new(sub.channel_id);
                if !self.greeting.channels.contains_key(&channel) {
                    problems.push(Status::error(format!("Unknown channel ID: {}", sub.channel_id)));
                } else if subs.by_channel.contains_key(&channel) {
                    problems.push(Status::warning(format!(
                        "Client is already subscribed to channel: {}; ignoring subscription",
                        sub.channel_id
                    )));
                } else if subs.by_id.contains_key(&sub.id) {
                    problems.push(Status::error(format!("Subscription ID was already used: {}; ignoring subscription", sub.id)));
                } else {
                    subs.by_channel.insert(channel, sub.id);
                    subs.by_id.insert(sub.id, channel);
                    added.push(channel);
                }
            }
        }
        for p in &problems {
            self.status(p);
        }
        if !added.is_empty() {
            ctx.subscribe_channels(self.id, &added);
        }
    }

    fn unsubscribe(&self, ctx: &Context, u: Unsubscribe) {
        let removed: Vec<ChannelId> = {
            let mut subs = self.subscriptions();
            let removed: Vec<ChannelId> = u.subscription_ids.iter().filter_map(|id| subs.by_id.remove(id)).collect();
            for c in &removed {
                subs.by_channel.remove(c);
            }
            removed
        };
        if !removed.is_empty() {
            ctx.unsubscribe_channels(self.id, &removed);
        }
    }
}

/// The name of a client operation, for the answer that refuses it.
fn operation(m: &ClientMessage<'_>) -> &'static str {
    match m {
        ClientMessage::Subscribe(_) => "subscribe",
        ClientMessage::Unsubscribe(_) => "unsubscribe",
        ClientMessage::Advertise(_) => "advertise (client publishing)",
        ClientMessage::Unadvertise(_) => "unadvertise",
        ClientMessage::MessageData(_) => "messages from the client",
        ClientMessage::GetParameters(_) | ClientMessage::SetParameters(_) => "parameters",
        ClientMessage::SubscribeParameterUpdates(_) | ClientMessage::UnsubscribeParameterUpdates(_) => "parameter updates",
        ClientMessage::ServiceCallRequest(_) => "service calls",
        ClientMessage::SubscribeConnectionGraph | ClientMessage::UnsubscribeConnectionGraph => "the connection graph",
        ClientMessage::FetchAsset(_) => "assets",
        ClientMessage::PlaybackControlRequest(_) => "playback control",
    }
}

impl Sink for Viewer {
    fn id(&self) -> SinkId {
        self.id
    }

    /// Queues a message of a channel the viewer subscribes to, dropping the
    /// oldest past the queue's bound: this runs on the feed's task, which
    /// must never wait for a viewer.
    fn log(&self, channel: &RawChannel, msg: &[u8], metadata: &Metadata) -> Result<(), FoxgloveError> {
        let Some(sub) = self.subscriptions().by_channel.get(&channel.id()).copied() else {
            return Ok(());
        };
        let frame = Message::Binary(MessageData::new(sub, metadata.log_time, Cow::Borrowed(msg)).to_bytes().into());
        let first = {
            let mut o = self.outbox();
            while o.data.len() >= self.queue {
                o.data.pop_front();
                o.dropped += 1;
            }
            o.data.push_back(frame);
            o.data.len() == 1 && o.control.is_empty()
        };
        // One wake a burst: the writer takes everything queued at once.
        if first {
            self.wake.notify_one();
        }
        Ok(())
    }

    fn add_channels(&self, _channels: &[&Arc<RawChannel>]) -> Option<Vec<ChannelId>> {
        // The view's channels are made before any viewer connects, and the
        // viewer chooses its own.
        None
    }

    fn auto_subscribe(&self) -> bool {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A context with two channels, a greeting for them and a viewer of it.
    fn setup(queue: usize) -> (Arc<Context>, Vec<Arc<RawChannel>>, Arc<Viewer>) {
        let ctx = Context::new();
        let channels: Vec<Arc<RawChannel>> =
            ["/a", "/b"].iter().map(|t| ctx.channel_builder(*t).message_encoding("json").build_raw().expect("a channel")).collect();
        let greeting = Arc::new(Greeting::new("test", "1".into(), &channels));
        let viewer = Arc::new(Viewer::new(SocketAddr::from(([127, 0, 0, 1], 9)), queue, greeting));
        ctx.add_sink(Arc::clone(&viewer) as Arc<dyn Sink>);
        (ctx, channels, viewer)
    }

    fn text(v: serde_json::Value) -> Message {
        Message::text(v.to_string())
    }

    /// The statuses among `batch`, as (level, message).
    fn statuses(batch: &[Message]) -> Vec<(u64, String)> {
        batch
            .iter()
            .filter_map(|m| match m {
                Message::Text(t) => serde_json::from_str::<serde_json::Value>(t).ok(),
                _ => None,
            })
            .filter(|v| v["op"] == "status")
            .map(|v| (v["level"].as_u64().unwrap_or(9), v["message"].as_str().unwrap_or("").to_string()))
            .collect()
    }

    #[test]
    fn a_subscribed_channel_reaches_the_viewer_framed_with_its_subscription_id() {
        let (ctx, ch, viewer) = setup(16);
        assert!(!ch[0].has_sinks(), "nothing is logged to a viewer before it subscribes");
        let id = u64::from(ch[0].id());
        viewer.request(&ctx, &text(serde_json::json!({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": id}]})));
        assert!(ch[0].has_sinks() && !ch[1].has_sinks());
        ch[0].log_with_meta(b"{}", foxglove::PartialMetadata { log_time: Some(0x0102_0304_0506_0708) });
        ch[1].log(b"unsubscribed");
        let (batch, overrun) = viewer.take();
        assert!(!overrun);
        let [Message::Binary(b)] = batch.as_slice() else { panic!("one binary message: {batch:?}") };
        // opcode 1, the subscription id and log time little-endian, the payload.
        assert_eq!(b.as_ref(), [&[1u8, 7, 0, 0, 0, 8, 7, 6, 5, 4, 3, 2, 1][..], b"{}"].concat());

        viewer.request(&ctx, &text(serde_json::json!({"op": "unsubscribe", "subscriptionIds": [7]})));
        assert!(!ch[0].has_sinks(), "unsubscribing releases the channel");
        ch[0].log(b"{}");
        assert!(viewer.take().0.is_empty());
    }

    #[test]
    fn a_full_queue_drops_its_oldest_messages_and_keeps_the_answers() {
        let (ctx, ch, viewer) = setup(16);
        let id = u64::from(ch[0].id());
        viewer.request(&ctx, &text(serde_json::json!({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": id}]})));
        for i in 0..20u8 {
            ch[0].log(&[i]);
        }
        viewer.request(&ctx, &text(serde_json::json!({"op": "subscribe", "subscriptions": [{"id": 2, "channelId": 999_999}]})));
        let (batch, _) = viewer.take();
        let payloads: Vec<u8> = batch.iter().filter_map(|m| if let Message::Binary(b) = m { b.last().copied() } else { None }).collect();
        assert_eq!(payloads, (4..20).collect::<Vec<u8>>(), "the newest 16 are kept");
        assert_eq!(viewer.outbox().dropped, 4);
        assert_eq!(statuses(&batch), vec![(2, "Unknown channel ID: 999999".to_string())], "the answer is not dropped");
    }

    #[test]
    fn subscriptions_are_checked_and_everything_else_is_refused() {
        let (ctx, ch, viewer) = setup(16);
        let (a, b) = (u64::from(ch[0].id()), u64::from(ch[1].id()));
        viewer.request(&ctx, &text(serde_json::json!({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": a}]})));
        viewer.request(
            &ctx,
            &text(serde_json::json!({"op": "subscribe", "subscriptions": [{"id": 2, "channelId": a}, {"id": 1, "channelId": b}]})),
        );
        assert!(!ch[1].has_sinks(), "a reused subscription id subscribes to nothing");
        viewer.request(
            &ctx,
            &text(serde_json::json!({"op": "advertise", "channels": [{"id": 1, "topic": "/cmd", "encoding": "json", "schemaName": "x"}]})),
        );
        viewer.request(&ctx, &text(serde_json::json!({"op": "getParameters", "parameterNames": []})));
        // A service call: opcode 2, service and call ids, the encoding's length and name, the payload.
        viewer.request(&ctx, &Message::binary([&[2u8, 1, 0, 0, 0, 1, 0, 0, 0, 4, 0, 0, 0][..], b"json{}"].concat()));
        viewer.request(&ctx, &Message::text("not json"));
        let got = statuses(&viewer.take().0);
        assert_eq!(got.len(), 6, "{got:?}");
        assert_eq!(got[0].0, 1, "an existing subscription is a warning: {got:?}");
        assert!(got[1].1.starts_with("Subscription ID was already used: 1"), "{got:?}");
        assert!(got[2].1.contains("read-only") && got[2].1.contains("advertise"), "{got:?}");
        assert!(got[3].1.contains("parameters"), "{got:?}");
        assert!(got[4].1.contains("service calls"), "{got:?}");
        assert!(got[5].1.starts_with("Invalid message"), "{got:?}");
        assert!(got[1..].iter().all(|(level, _)| *level == 2), "{got:?}");
    }

    #[test]
    fn a_viewer_that_leaves_its_answers_unread_is_closed() {
        let (ctx, _, viewer) = setup(16);
        for _ in 0..MAX_CONTROL_BACKLOG + 1 {
            viewer.request(&ctx, &Message::text("{}"));
        }
        let (batch, overrun) = viewer.take();
        assert!(overrun);
        assert_eq!(batch.len(), MAX_CONTROL_BACKLOG);
    }

    #[test]
    fn the_greeting_advertises_every_channel_both_ways() {
        let (_, ch, viewer) = setup(16);
        let g = &viewer.greeting;
        let inline: serde_json::Value = serde_json::from_str(&g.advertise_inline).expect("json");
        let table: serde_json::Value = serde_json::from_str(&g.advertise_table).expect("json");
        let ids = |v: &serde_json::Value| v["channels"].as_array().map(|c| c.iter().map(|c| c["id"].as_u64()).collect::<Vec<_>>());
        let want: Vec<Option<u64>> = ch.iter().map(|c| Some(u64::from(c.id()))).collect();
        assert_eq!(ids(&inline), Some(want.clone()));
        assert_eq!(ids(&table), Some(want));
        assert_eq!(g.channels.len(), 2);
        let info: serde_json::Value = serde_json::from_str(&g.server_info).expect("json");
        assert_eq!(info["op"], "serverInfo");
        assert_eq!(info["capabilities"].as_array().map(Vec::len), Some(0), "read-only: no capabilities");
    }

    #[test]
    fn the_newest_offered_subprotocol_is_chosen() {
        assert_eq!(choose_subprotocol(&["foxglove.websocket.v1"]), Some("foxglove.websocket.v1"));
        assert_eq!(choose_subprotocol(&["foxglove.sdk.v1", "foxglove.websocket.v1"]), Some("foxglove.sdk.v1"));
        assert_eq!(choose_subprotocol(&["foxglove.sdk.v1", "foxglove.sdk.v1.1"]), Some("foxglove.sdk.v1.1"));
        assert_eq!(choose_subprotocol(&["foxglove.sdk.v2", "chat"]), None);
        assert_eq!(choose_subprotocol(&[]), None);
    }
}
