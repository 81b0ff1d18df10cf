//! A clock that moves only when it is told to.

use std::collections::BTreeMap;
use std::future::Future;
use std::io::Write;
use std::os::unix::net::UnixStream;
use std::pin::Pin;
use std::sync::{Arc, Condvar, Mutex, MutexGuard, PoisonError};
use std::task::{Context, Poll, Waker};
use std::time::{Duration, Instant, SystemTime};

use super::{Clock, Sleep};

/// A clock for tests: it stands still until [`MockClock::advance`] moves it,
/// and every wait on it, async or blocking, ends when it is moved past that
/// wait's deadline. Its wall time starts at 2000-01-01T00:00:00Z, the date
/// the docs' example outputs use, so that no test output depends on today.
#[derive(Debug, Clone)]
pub struct MockClock {
    inner: Arc<Inner>,
}

#[derive(Debug)]
struct Inner {
    base: Instant,
    state: Mutex<State>,
    moved: Condvar,
    /// Told whenever the clock may have become settled.
    settling: tokio::sync::Notify,
}

#[derive(Debug, Default)]
struct State {
    offset: Duration,
    next_id: u64,
    /// Pending async waits: id → (deadline, waker).
    sleepers: BTreeMap<u64, (Instant, Waker)>,
    /// Threads' sockets, written to on every move.
    movers: Vec<UnixStream>,
    /// Bytes sent between parts on this clock and not yet read.
    in_flight: i64,
    /// Waits (async or blocking) the last move made due that have not yet
    /// seen it: the tasks and threads still to run at this reading.
    woken: std::collections::BTreeSet<u64>,
    /// Blocked threads' waits: id → deadline.
    blocked: BTreeMap<u64, Instant>,
}

/// 2000-01-01T00:00:00Z.
const WALL_BASE_S: u64 = 946_684_800;

/// Real time [`MockClock::settle`] waits before it goes on anyway: only a
/// bound, long enough for any task on a busy machine to have run.
pub const SETTLE_BOUND: Duration = Duration::from_secs(2);

impl Default for MockClock {
    fn default() -> Self {
        Self::new()
    }
}

impl MockClock {
    /// A clock reading zero: [`Clock::now`] is the `Instant` it was made at.
    pub fn new() -> Self {
        MockClock {
            inner: Arc::new(Inner {
                base: Instant::now(),
                state: Mutex::default(),
                moved: Condvar::new(),
                settling: tokio::sync::Notify::new(),
            }),
        }
    }

    /// The instant this clock started at.
    pub fn start(&self) -> Instant {
        self.inner.base
    }

    /// How far the clock has been moved.
    pub fn elapsed(&self) -> Duration {
        self.inner.lock().offset
    }

    /// Moves the clock on by `d` and wakes every wait that is now due.
    pub fn advance(&self, d: Duration) {
        let mut st = self.inner.lock();
        st.offset += d;
        let now = self.inner.base + st.offset;
        let due: Vec<u64> = st.sleepers.iter().filter(|(_, (at, _))| *at <= now).map(|(id, _)| *id).collect();
        let wakers: Vec<Waker> = due.iter().filter_map(|id| st.sleepers.remove(id)).map(|(_, w)| w).collect();
        let blocked: Vec<u64> = st.blocked.iter().filter(|(_, at)| **at <= now).map(|(id, _)| *id).collect();
        for id in blocked {
            st.blocked.remove(&id);
            st.woken.insert(id);
        }
        st.woken.extend(due);
        // A full socket already says the clock moved; a closed one has no reader left.
        st.movers.retain_mut(|s| match s.write(&[1]) {
            Ok(_) => true,
            Err(e) => e.kind() == std::io::ErrorKind::WouldBlock,
        });
        drop(st);
        self.inner.moved.notify_all();
        for w in wakers {
            w.wake();
        }
    }

    /// Bytes sent between two parts on this clock and not yet read
    /// ([`Clock::sent`]): zero once the mock device and the link have each
    /// read what the other wrote.
    pub fn in_flight(&self) -> i64 {
        self.inner.lock().in_flight
    }

    /// Whether everything this clock's last move made due has run, and
    /// nothing is in flight between the mock device and the link: the
    /// moment a test may move the clock again without leaving a task behind.
    pub fn settled(&self) -> bool {
        let st = self.inner.lock();
        st.woken.is_empty() && st.in_flight <= 0
    }

    /// Resolves once [`MockClock::settled`] holds, or at `bound` of real
    /// time, whichever is first; says which.
    pub async fn wait_settled(&self, bound: std::time::Duration) -> bool {
        let until = tokio::time::Instant::now() + bound;
        loop {
            let told = self.inner.settling.notified();
            tokio::pin!(told);
            told.as_mut().enable();
            if self.settled() {
                return true;
            }
            if tokio::time::timeout_at(until, told).await.is_err() {
                return self.settled();
            }
        }
    }

    /// Waits until the clock has settled ([`MockClock::settled`]), at most
    /// [`SETTLE_BOUND`] of real time: bytes can stay counted when a port
    /// closes between a write and its read, and a test must not hang on them.
    pub async fn settle(&self) {
        // Lets the tasks the last move woke start before asking.
        tokio::task::yield_now().await;
        if !self.wait_settled(SETTLE_BOUND).await {
            let (woken, bytes) = self.unsettled();
            tracing::warn!(woken, bytes, "mock clock: going on unsettled after {SETTLE_BOUND:?}");
        }
    }

    /// Moves the clock on by `d`, `step` at a time, each once the clock has settled.
    pub async fn run_for(&self, d: Duration, step: Duration) {
        let end = self.elapsed() + d;
        while self.elapsed() < end {
            self.settle().await;
            self.advance(step.min(end - self.elapsed()));
        }
        self.settle().await;
    }

    /// Moves the clock `step` at a time, settling each, until `done` answers
    /// `Some`; `None` once `limit` of clock time has gone by without it.
    pub async fn run_until<T>(&self, limit: Duration, step: Duration, mut done: impl FnMut() -> Option<T>) -> Option<T> {
        let end = self.elapsed() + limit;
        loop {
            self.settle().await;
            if let Some(v) = done() {
                return Some(v);
            }
            if self.elapsed() >= end {
                return None;
            }
            self.advance(step);
        }
    }

    /// Waits the last move made due that have not yet run, and bytes in
    /// flight: what [`MockClock::settled`] waits for, to say what a test
    /// that waited too long was waiting on.
    pub fn unsettled(&self) -> (usize, i64) {
        let st = self.inner.lock();
        (st.woken.len(), st.in_flight)
    }

    /// The earliest deadline anything waits on asynchronously, if any.
    pub fn next_deadline(&self) -> Option<Instant> {
        self.inner.lock().sleepers.values().map(|(at, _)| *at).min()
    }
}

impl Inner {
    fn lock(&self) -> MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(PoisonError::into_inner)
    }

    fn now(&self) -> Instant {
        self.base + self.lock().offset
    }
}

impl Clock for MockClock {
    fn now(&self) -> Instant {
        self.inner.now()
    }

    fn wall(&self) -> SystemTime {
        SystemTime::UNIX_EPOCH + Duration::from_secs(WALL_BASE_S) + self.elapsed()
    }

    fn sleep_until(&self, deadline: Instant) -> Sleep {
        Box::pin(MockSleep { inner: Arc::clone(&self.inner), deadline, id: None })
    }

    fn block_until(&self, deadline: Instant) {
        let mut st = self.inner.lock();
        if self.inner.base + st.offset >= deadline {
            return;
        }
        st.next_id += 1;
        let id = st.next_id;
        st.blocked.insert(id, deadline);
        while self.inner.base + st.offset < deadline {
            st = self.inner.moved.wait(st).unwrap_or_else(PoisonError::into_inner);
        }
        st.blocked.remove(&id);
        st.woken.remove(&id);
        drop(st);
        self.inner.settling.notify_waiters();
    }

    fn sent(&self, bytes: usize) {
        self.inner.lock().in_flight += bytes as i64;
    }

    fn read(&self, bytes: usize) {
        self.inner.lock().in_flight -= bytes as i64;
        self.inner.settling.notify_waiters();
    }

    fn link_closed(&self) {
        self.inner.lock().in_flight = 0;
        self.inner.settling.notify_waiters();
    }

    fn moves(&self) -> Option<Box<dyn super::Moves>> {
        let (ours, theirs) = UnixStream::pair().ok()?;
        // Neither side blocks: the clock writes, the reader drains what is there.
        ours.set_nonblocking(true).ok()?;
        theirs.set_nonblocking(true).ok()?;
        let mut st = self.inner.lock();
        st.movers.push(ours);
        st.next_id += 1;
        let id = st.next_id;
        Some(Box::new(MockMoves { inner: Arc::clone(&self.inner), socket: theirs, id }))
    }
}

/// A thread's hold on a [`MockClock`]: while the clock has passed the
/// deadline it last gave, the clock is not settled.
struct MockMoves {
    inner: Arc<Inner>,
    socket: UnixStream,
    id: u64,
}

impl super::Moves for MockMoves {
    fn socket(&self) -> &UnixStream {
        &self.socket
    }

    fn drain(&mut self) {
        let mut b = [0u8; 64];
        while matches!(std::io::Read::read(&mut self.socket, &mut b), Ok(n) if n > 0) {}
    }

    fn due_at(&mut self, deadline: Instant) {
        let mut st = self.inner.lock();
        st.woken.remove(&self.id);
        if self.inner.base + st.offset >= deadline {
            // Due already: the thread runs again before the clock settles.
            st.woken.insert(self.id);
            st.blocked.remove(&self.id);
        } else {
            st.blocked.insert(self.id, deadline);
        }
        drop(st);
        self.inner.settling.notify_waiters();
    }
}

impl Drop for MockMoves {
    fn drop(&mut self) {
        let mut st = self.inner.lock();
        st.woken.remove(&self.id);
        st.blocked.remove(&self.id);
        drop(st);
        self.inner.settling.notify_waiters();
    }
}

struct MockSleep {
    inner: Arc<Inner>,
    deadline: Instant,
    id: Option<u64>,
}

impl Future for MockSleep {
    type Output = ();

    fn poll(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<()> {
        let this = self.get_mut();
        let mut st = this.inner.lock();
        if this.inner.base + st.offset >= this.deadline {
            if let Some(id) = this.id.take() {
                st.sleepers.remove(&id);
                st.woken.remove(&id);
                drop(st);
                this.inner.settling.notify_waiters();
            }
            return Poll::Ready(());
        }
        let id = *this.id.get_or_insert_with(|| {
            st.next_id += 1;
            st.next_id
        });
        st.sleepers.insert(id, (this.deadline, cx.waker().clone()));
        Poll::Pending
    }
}

impl Drop for MockSleep {
    fn drop(&mut self) {
        if let Some(id) = self.id {
            let mut st = self.inner.lock();
            st.sleepers.remove(&id);
            st.woken.remove(&id);
            drop(st);
            self.inner.settling.notify_waiters();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Read;

    #[tokio::test]
    async fn a_sleep_ends_when_the_clock_is_moved_past_it_and_not_before() {
        let clock = MockClock::new();
        let c: &dyn Clock = &clock;
        let t0 = c.now();
        let sleep = c.sleep_until(t0 + Duration::from_millis(10));
        let waiter = tokio::spawn(sleep);
        clock.advance(Duration::from_millis(9));
        tokio::task::yield_now().await;
        assert!(!waiter.is_finished(), "woke 1 ms early");
        clock.advance(Duration::from_millis(1));
        waiter.await.expect("the sleep ends");
        assert_eq!(c.now() - t0, Duration::from_millis(10));
        assert_eq!(clock.next_deadline(), None, "a finished sleep leaves nothing registered");
    }

    #[tokio::test]
    async fn a_dropped_sleep_unregisters_and_a_timeout_runs_out_on_the_clock() {
        let clock = MockClock::new();
        let c: &dyn Clock = &clock;
        {
            let mut s = c.sleep(Duration::from_secs(1));
            assert!(futures_poll_once(&mut s).is_pending());
            assert!(clock.next_deadline().is_some());
        }
        assert_eq!(clock.next_deadline(), None);
        let shared: super::super::SharedClock = Arc::new(clock.clone());
        let t = tokio::spawn(async move { shared.timeout(Duration::from_millis(5), std::future::pending::<()>()).await });
        while clock.next_deadline().is_none() {
            tokio::task::yield_now().await;
        }
        clock.advance(Duration::from_millis(5));
        assert_eq!(t.await.expect("joins"), Err(super::super::Elapsed));
    }

    #[test]
    fn a_blocked_thread_and_a_mover_socket_see_the_clock_move() {
        let clock = MockClock::new();
        let mut moves = clock.moves().expect("a socket pair");
        moves.due_at(clock.now() + Duration::from_millis(2));
        let deadline = clock.now() + Duration::from_millis(3);
        let c = clock.clone();
        let t = std::thread::spawn(move || c.block_until(deadline));
        clock.advance(Duration::from_millis(2));
        clock.advance(Duration::from_millis(1));
        t.join().expect("the thread wakes");
        let mut b = [0u8; 8];
        assert!(moves.socket().read(&mut b).expect("readable") >= 1);
        assert!(!clock.settled(), "the clock passed the mover's deadline: it waits for the mover");
        moves.due_at(clock.now() + Duration::from_millis(1));
        assert!(clock.settled());
        assert_eq!(clock.wall(), SystemTime::UNIX_EPOCH + Duration::from_secs(WALL_BASE_S) + Duration::from_millis(3));
    }

    fn futures_poll_once(s: &mut Sleep) -> Poll<()> {
        let waker = Waker::noop();
        s.as_mut().poll(&mut Context::from_waker(waker))
    }
}
