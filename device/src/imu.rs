//! The host's reader of a Yost 3-Space IMU (see [`crate::yost`]).
//!
//! One task owns the port: it sets the streaming slots to the tared
//! quaternion, streams at 100 Hz without a response header, and publishes
//! each reading on a `watch`. Without a header the only framing is the
//! packet length, so a packet is accepted only if it decodes to a unit
//! quaternion; otherwise one byte is dropped and the search goes on, which
//! resynchronises after lost or corrupted bytes. The port is reopened with
//! backoff after any error or a second of silence.

use std::path::PathBuf;
use std::time::{Duration, SystemTime};

use nalgebra::UnitQuaternion;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::watch;
use tokio_serial::SerialStream;
use tokio_util::sync::CancellationToken;
use tracing::{debug, info};

use crate::clock::SharedClock;
use crate::yost::{self, cmd};

/// One orientation reading.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuReading {
    /// Tared orientation of the distal plate relative to the base.
    pub orientation: UnitQuaternion<f64>,
    /// When it arrived.
    pub received: SystemTime,
}

/// Streaming interval asked of the IMU.
const INTERVAL: Duration = Duration::from_millis(10);

/// Starts the reader; readings appear on the returned `watch`.
pub fn spawn(path: PathBuf, baud: u32, clock: SharedClock, cancel: CancellationToken) -> watch::Receiver<Option<ImuReading>> {
    let (tx, rx) = watch::channel(None);
    tokio::spawn(async move {
        let mut backoff = Duration::from_millis(100);
        while !cancel.is_cancelled() {
            match session(&path, baud, &clock, &tx, &cancel).await {
                Ok(()) => return,
                Err(e) => {
                    debug!(port = %path.display(), error = %e, "IMU link down");
                    tokio::select! {
                        _ = cancel.cancelled() => return,
                        () = clock.sleep(backoff) => {}
                    }
                    backoff = (backoff * 2).min(Duration::from_secs(2));
                }
            }
        }
    });
    rx
}

async fn session(
    path: &std::path::Path,
    baud: u32,
    clock: &SharedClock,
    tx: &watch::Sender<Option<ImuReading>>,
    cancel: &CancellationToken,
) -> std::io::Result<()> {
    let mut port = SerialStream::open(&tokio_serial::new(path.display().to_string(), baud)).map_err(std::io::Error::other)?;
    // Stop, no header, slots = [tared quaternion], 100 Hz forever, start.
    let mut slots = [0xFFu8; 8];
    slots[0] = cmd::TARED_QUATERNION;
    let timing: Vec<u8> = [INTERVAL.as_micros() as u32, u32::MAX, 0].iter().flat_map(|v| v.to_be_bytes()).collect();
    for packet in [
        yost::encode_command(yost::START, cmd::STOP_STREAMING, &[]),
        yost::encode_command(yost::START, cmd::SET_HEADER, &0u32.to_be_bytes()),
        yost::encode_command(yost::START, cmd::SET_STREAMING_SLOTS, &slots),
        yost::encode_command(yost::START, cmd::SET_STREAMING_TIMING, &timing),
        yost::encode_command(yost::START, cmd::START_STREAMING, &[]),
    ] {
        port.write_all(&packet).await?;
    }
    info!(port = %path.display(), "IMU streaming");
    let mut buf = Vec::with_capacity(256);
    let mut chunk = [0u8; 256];
    loop {
        let n = tokio::select! {
            _ = cancel.cancelled() => {
                let _ = port.write_all(&yost::encode_command(yost::START, cmd::STOP_STREAMING, &[])).await;
                return Ok(());
            }
            r = clock.timeout(Duration::from_secs(1), port.read(&mut chunk)) => match r {
                Err(_) => return Err(std::io::Error::new(std::io::ErrorKind::TimedOut, "IMU silent for 1 s")),
                Ok(r) => r?,
            },
        };
        if n == 0 {
            return Err(std::io::ErrorKind::UnexpectedEof.into());
        }
        clock.read(n);
        buf.extend_from_slice(&chunk[..n]);
        // The reply to the streamed command: four big-endian floats.
        let len = yost::reply_len(yost::cmd::TARED_QUATERNION);
        while buf.len() >= len {
            match yost::quaternion_from_bytes(&buf[..len]) {
                Some(q) => {
                    tx.send_replace(Some(ImuReading { orientation: q, received: clock.wall() }));
                    buf.drain(..len);
                }
                None => {
                    buf.remove(0);
                }
            }
        }
    }
}
