//! Time, for everything in bellows that waits or stamps.
//!
//! The link task, the sample pipeline, a control session's loop, the run
//! writer and the mock device all read one [`Clock`]: [`RealClock`] in
//! service, or a [`MockClock`] that a test moves by hand. A test that only
//! needs time to pass (a deadman's silence, a reconnection's backoff, a
//! writer's flush, a ring that outgrows itself) then takes as long as the
//! work takes, not as long as the time it simulates, and passes on a machine
//! busy enough to stretch every real sleep.
//!
//! tokio's paused time would not do: it needs a current-thread runtime,
//! leaves `std::time` alone, does not reach the mock device's or a session's
//! own thread, and moves on by itself whenever the runtime waits on a pty, a
//! socket or SQLite, which is when a test most needs it to stand still.
//!
//! [`ClockSync`] is the other kind of clock: it maps the bridge's microsecond
//! counter onto this one.

mod mock;
mod sync;

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime};

pub use mock::MockClock;
pub use sync::ClockSync;

/// A wait on a [`Clock`]: resolves once the clock reads its deadline.
pub type Sleep = Pin<Box<dyn Future<Output = ()> + Send + 'static>>;

/// The clock every part of bellows shares, cheap to clone.
pub type SharedClock = Arc<dyn Clock>;

/// Monotonic and wall time, and waits on them.
///
/// Instants from one clock are only compared with instants from the same
/// clock. A mock clock's instants are real `Instant`s offset from the moment
/// it was made, so they order and subtract like any other.
pub trait Clock: Send + Sync + std::fmt::Debug + 'static {
    /// Monotonic time now.
    fn now(&self) -> Instant;

    /// Wall time now: what is written into run logs and sent to clients.
    fn wall(&self) -> SystemTime;

    /// A future that resolves once [`Clock::now`] reaches `deadline`.
    fn sleep_until(&self, deadline: Instant) -> Sleep;

    /// Blocks the calling thread until [`Clock::now`] reaches `deadline`.
    /// For the threads that are not tokio's: a session's fine wait for its
    /// tick, and the mock device.
    fn block_until(&self, deadline: Instant);

    /// For a thread that must wait on file descriptors and on this clock at
    /// once (the mock device polls its ptys): a socket that becomes readable
    /// whenever the clock moves, and a way to say when the thread is next
    /// due. `None` for a clock that moves by itself.
    fn moves(&self) -> Option<Box<dyn Moves>> {
        None
    }

    /// `bytes` were written to a link between two parts that run on this
    /// clock (the mock device and the host's link), and are not yet read.
    /// A clock moved by hand counts them, so that a test moves it on only
    /// once every byte sent at the last reading has been read
    /// ([`MockClock::in_flight`]); the real clock ignores them.
    fn sent(&self, _bytes: usize) {}

    /// `bytes` counted by [`Clock::sent`] were read.
    fn read(&self, _bytes: usize) {}

    /// The link that carried counted bytes closed: what was in flight on it
    /// will never be read.
    fn link_closed(&self) {}
}

impl dyn Clock {
    /// A future that resolves `d` from now.
    pub fn sleep(&self, d: Duration) -> Sleep {
        self.sleep_until(self.now() + d)
    }

    /// Wall time now as microseconds since the Unix epoch, the run log's unit.
    pub fn now_us(&self) -> i64 {
        unix_us(self.wall()) as i64
    }

    /// Time since `earlier` by this clock, zero if `earlier` is later.
    pub fn since(&self, earlier: Instant) -> Duration {
        self.now().saturating_duration_since(earlier)
    }

    /// `fut`'s output, or `Err(Elapsed)` if the clock reaches `deadline` first.
    pub async fn timeout_at<F: Future>(&self, deadline: Instant, fut: F) -> Result<F::Output, Elapsed> {
        tokio::select! {
            biased;
            out = fut => Ok(out),
            () = self.sleep_until(deadline) => Err(Elapsed),
        }
    }

    /// `fut`'s output, or `Err(Elapsed)` if `d` passes first.
    pub async fn timeout<F: Future>(&self, d: Duration, fut: F) -> Result<F::Output, Elapsed> {
        let deadline = self.now() + d;
        self.timeout_at(deadline, fut).await
    }
}

/// A thread's hold on a clock moved by hand ([`Clock::moves`]).
pub trait Moves: Send {
    /// Readable once the clock has moved since the last [`Moves::drain`].
    fn socket(&self) -> &std::os::unix::net::UnixStream;

    /// Reads away the moves the socket has announced.
    fn drain(&mut self);

    /// The thread has done its work at the clock's present reading and is
    /// next due at `deadline`: until a move passes it again, the clock does
    /// not wait on this thread to settle.
    fn due_at(&mut self, deadline: Instant);
}

/// A [`timeout`](dyn Clock::timeout) ran out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("deadline elapsed")]
pub struct Elapsed;

/// The machine's clocks: `Instant::now`, `SystemTime::now` and tokio's timer.
#[derive(Debug, Clone, Copy, Default)]
pub struct RealClock;

impl Clock for RealClock {
    fn now(&self) -> Instant {
        Instant::now()
    }

    fn wall(&self) -> SystemTime {
        SystemTime::now()
    }

    fn sleep_until(&self, deadline: Instant) -> Sleep {
        Box::pin(tokio::time::sleep_until(deadline.into()))
    }

    fn block_until(&self, deadline: Instant) {
        let wait = deadline.saturating_duration_since(Instant::now());
        if !wait.is_zero() {
            std::thread::sleep(wait);
        }
    }
}

/// The real clock, shared.
pub fn real() -> SharedClock {
    Arc::new(RealClock)
}

/// `at` as microseconds since the Unix epoch, the run log's unit; 0 before 1970.
pub fn unix_us(at: SystemTime) -> u64 {
    at.duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_micros() as u64)
}
