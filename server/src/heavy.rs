//! Heavy work: calibration fits, re-estimates, exports, reads of whole runs,
//! run summaries and retention, all of which take CPU in proportion to a
//! run's length.
//!
//! None of it may run where it can delay the sample pipeline, the
//! controller, the link's heartbeats or a session's reads: a fit of a
//! paper-length capture on the runtime's thread starves the link until the
//! bridge's output watchdog vents the joint. `spawn_blocking` is not enough
//! either, since on a 2-core machine three heavy calls make three more
//! CPU-bound threads, and the OS then shares the cores between them and the
//! pipeline. So heavy work runs here:
//!
//! - on at most `cores − 1` threads (one on 2 cores), one job at a time per
//!   thread, the rest queued in order, so that one core is always free of it;
//! - at a background priority (nice 10, what `nice` gives by default), so
//!   that where the pipeline, a session's thread or the mock's simulation
//!   need that core too, the kernel gives it to them first. Not nice 19:
//!   the scheduler weighs nice 19 at 15 against nice 0's 1024, so beside two
//!   CPU burners a job would get next to nothing and a fit would take an
//!   hour; nice 10's weight of 110 keeps it about a tenth of a core;
//! - on each thread's own current-thread runtime, so that a job can await
//!   the store (whose SQLite connections have threads of their own) without
//!   touching the server's runtime. That runtime keeps running between jobs:
//!   the store's pool hands a connection back through a task spawned where
//!   it is dropped, and a runtime that only ran during jobs would leak it.
//!
//! A streaming call (ReadRun, ExportRun) submits one job per page rather
//! than one for the whole run: a client that reads slowly then holds no
//! thread while it reads, and a fit queued behind a long export waits for
//! one page, not for the export.

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use tokio::sync::oneshot;
use tracing::{debug, info, warn};

use crate::error::ServerError;

/// A job as the pool's threads run it: a future to drive to its end.
type Job = Pin<Box<dyn Future<Output = ()> + Send>>;

/// The nice value of the pool's threads: a tenth of a nice-0 thread's CPU
/// weight, so that any runnable thread of the sample path wins a core from
/// them, and they still progress on a machine loaded by others.
const NICE: i32 = 10;

/// A job longer than this is logged at info level, with what it was.
const LONG_JOB: Duration = Duration::from_secs(1);

/// The pool of threads for heavy work. Cheap to clone.
#[derive(Clone)]
pub struct HeavyWork {
    inner: Arc<Inner>,
}

struct Inner {
    queue: tokio::sync::mpsc::Sender<(&'static str, Job)>,
    threads: usize,
    queue_max: usize,
    /// Jobs submitted and not yet finished (queued or running).
    pending: AtomicUsize,
    /// Jobs finished.
    done: AtomicU64,
    /// Whether the threads could lower their priority (false where the OS refused).
    niced: AtomicUsize,
}

impl HeavyWork {
    /// Starts `threads` worker threads with room for `queue_max` jobs waiting.
    /// The threads end once every clone of the pool is dropped.
    pub fn start(threads: usize, queue_max: usize) -> Result<HeavyWork, ServerError> {
        let (tx, rx) = tokio::sync::mpsc::channel::<(&'static str, Job)>(queue_max.max(1));
        let rx = Arc::new(tokio::sync::Mutex::new(rx));
        let inner = Arc::new(Inner {
            queue: tx,
            threads,
            queue_max,
            pending: AtomicUsize::new(0),
            done: AtomicU64::new(0),
            niced: AtomicUsize::new(0),
        });
        for k in 0..threads {
            let rx = Arc::clone(&rx);
            let pool = Arc::downgrade(&inner);
            std::thread::Builder::new()
                .name(format!("bellows-heavy-{k}"))
                .spawn(move || worker(&rx, &pool))
                .map_err(|e| ServerError::Io { context: "starting a heavy-work thread".into(), source: e })?;
        }
        info!(threads, queue_max, "heavy-work pool started");
        Ok(HeavyWork { inner })
    }

    /// Runs `job` on the pool and returns its output. `what` names it in the
    /// log. A full queue is RESOURCE_EXHAUSTED, naming `heavy_queue_max`; a
    /// caller that goes away before its job starts takes the job with it.
    pub async fn run<T, F>(&self, what: &'static str, job: F) -> Result<T, ServerError>
    where
        T: Send + 'static,
        F: Future<Output = T> + Send + 'static,
    {
        let (tx, rx) = oneshot::channel();
        let inner = Arc::clone(&self.inner);
        let wrapped: Job = Box::pin(async move {
            // Counted as finished before the answer goes out (or while a panic unwinds).
            let finished = Finished(inner);
            if tx.is_closed() {
                debug!(what, "heavy job dropped: its caller left before it started");
                return;
            }
            let started = Instant::now();
            let out = job.await;
            let took = started.elapsed();
            if took >= LONG_JOB {
                info!(what, took_ms = took.as_millis() as u64, "heavy job done");
            } else {
                debug!(what, took_us = took.as_micros() as u64, "heavy job done");
            }
            drop(finished);
            let _ = tx.send(out);
        });
        self.inner.pending.fetch_add(1, Ordering::Relaxed);
        if let Err(e) = self.inner.queue.try_send((what, wrapped)) {
            self.inner.pending.fetch_sub(1, Ordering::Relaxed);
            return Err(match e {
                tokio::sync::mpsc::error::TrySendError::Full(_) => ServerError::Exhausted(format!(
                    "the server's heavy-work queue is full ({} jobs waiting, heavy_queue_max); try again when the running fits, \
                     exports and reads have finished",
                    self.inner.queue_max
                )),
                tokio::sync::mpsc::error::TrySendError::Closed(_) => {
                    ServerError::Unavailable("the server's heavy-work threads have stopped".into())
                }
            });
        }
        rx.await.map_err(|_| ServerError::Unavailable(format!("the heavy-work thread running {what} stopped before it finished")))
    }

    /// Threads in the pool.
    pub fn threads(&self) -> usize {
        self.inner.threads
    }

    /// Jobs submitted and not yet finished.
    pub fn pending(&self) -> usize {
        self.inner.pending.load(Ordering::Relaxed)
    }

    /// Jobs finished since start.
    pub fn done(&self) -> u64 {
        self.inner.done.load(Ordering::Relaxed)
    }

    /// How many of the threads run at the lowest priority.
    pub fn niced_threads(&self) -> usize {
        self.inner.niced.load(Ordering::Relaxed)
    }
}

/// One worker: lowers its own priority, then runs jobs one at a time on a
/// runtime of its own until the pool is gone.
fn worker(rx: &tokio::sync::Mutex<tokio::sync::mpsc::Receiver<(&'static str, Job)>>, pool: &std::sync::Weak<Inner>) {
    use futures_util::FutureExt;
    let niced = lower_priority();
    if let Some(p) = pool.upgrade() {
        p.niced.fetch_add(usize::from(niced), Ordering::Relaxed);
    }
    let rt = match tokio::runtime::Builder::new_current_thread().enable_all().build() {
        Ok(rt) => rt,
        Err(e) => {
            warn!(error = %e, "a heavy-work thread could not build its runtime; the pool has one thread fewer");
            return;
        }
    };
    rt.block_on(async {
        loop {
            // The lock is held only while waiting for the next job, never while running one.
            let next = rx.lock().await.recv().await;
            let Some((what, job)) = next else { return };
            // A job that panics loses its caller's answer (who gets
            // UNAVAILABLE), not the thread: the pool keeps its size.
            if std::panic::AssertUnwindSafe(job).catch_unwind().await.is_err() {
                warn!(what, "a heavy job panicked");
            }
        }
    });
}

/// Counts a job as finished when dropped: at its end, or as a panic unwinds.
struct Finished(Arc<Inner>);

impl Drop for Finished {
    fn drop(&mut self) {
        self.0.pending.fetch_sub(1, Ordering::Relaxed);
        self.0.done.fetch_add(1, Ordering::Relaxed);
    }
}

/// Lowers the calling thread to nice [`NICE`]. On Linux the nice value is a
/// thread's own (setpriority(2) on a thread id); raising it needs no privilege.
fn lower_priority() -> bool {
    #[cfg(target_os = "linux")]
    {
        match rustix::process::setpriority_process(Some(rustix::thread::gettid()), NICE) {
            Ok(()) => true,
            Err(e) => {
                warn!(error = %e, "could not lower a heavy-work thread's priority; it competes with the sample path as an equal");
                false
            }
        }
    }
    #[cfg(not(target_os = "linux"))]
    {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Mutex;

    #[tokio::test]
    async fn jobs_run_one_at_a_time_in_order_and_return_their_output() {
        let pool = HeavyWork::start(1, 8).expect("starts");
        let log = Arc::new(Mutex::new(Vec::new()));
        let mut handles = Vec::new();
        for k in 0..5 {
            let (job_pool, log) = (pool.clone(), Arc::clone(&log));
            handles.push(tokio::spawn(async move {
                job_pool
                    .run("test", async move {
                        log.lock().expect("not poisoned").push((k, "start"));
                        // Yield inside the job: a second job must still not start on this thread.
                        tokio::task::yield_now().await;
                        log.lock().expect("not poisoned").push((k, "end"));
                        k * 10
                    })
                    .await
            }));
            // Each is submitted before the next, so the queue holds them in order.
            while pool.pending() + (pool.done() as usize) < k + 1 {
                tokio::task::yield_now().await;
            }
        }
        for (k, h) in handles.into_iter().enumerate() {
            assert_eq!(h.await.expect("joins").expect("runs"), k * 10);
        }
        let log = log.lock().expect("not poisoned").clone();
        let expected: Vec<_> = (0..5).flat_map(|k| [(k, "start"), (k, "end")]).collect();
        assert_eq!(log, expected, "jobs overlapped or ran out of order");
        assert_eq!(pool.pending(), 0);
    }

    #[tokio::test]
    async fn a_full_queue_is_refused_by_name_and_a_panic_keeps_the_thread() {
        let pool = HeavyWork::start(1, 1).expect("starts");
        // Hold the one thread until released.
        let (release, hold) = tokio::sync::oneshot::channel::<()>();
        let (started_tx, started) = tokio::sync::oneshot::channel::<()>();
        let busy = {
            let pool = pool.clone();
            tokio::spawn(async move {
                pool.run("hold", async move {
                    let _ = started_tx.send(());
                    let _ = hold.await;
                })
                .await
            })
        };
        started.await.expect("the first job starts");
        // One waits in the queue; the next is refused.
        let queued = {
            let pool = pool.clone();
            tokio::spawn(async move { pool.run("queued", async { 1 }).await })
        };
        while pool.pending() < 2 {
            tokio::task::yield_now().await;
        }
        let refused = pool.run("refused", async { 2 }).await.expect_err("the queue is full");
        assert!(matches!(refused, ServerError::Exhausted(_)), "{refused:?}");
        assert!(refused.to_string().contains("heavy_queue_max"), "{refused}");
        assert_eq!(tonic::Status::from(refused).code(), tonic::Code::ResourceExhausted);
        release.send(()).expect("the job waits");
        busy.await.expect("joins").expect("runs");
        assert_eq!(queued.await.expect("joins").expect("runs"), 1);
        // A panicking job answers UNAVAILABLE, and the thread goes on.
        let e = pool.run::<(), _>("panics", async { panic!("on purpose") }).await.expect_err("it panicked");
        assert!(matches!(e, ServerError::Unavailable(_)), "{e:?}");
        assert_eq!(pool.run("after", async { 3 }).await.expect("the thread survived"), 3);
    }

    #[test]
    fn the_threads_run_at_the_lowest_priority() {
        let pool = HeavyWork::start(2, 4).expect("starts");
        // Each thread counts itself once it has lowered its priority.
        let since = Instant::now();
        while pool.niced_threads() < 2 && since.elapsed() < Duration::from_secs(30) {
            std::thread::yield_now();
        }
        let rt = tokio::runtime::Builder::new_current_thread().build().expect("builds");
        let nice = rt
            .block_on(pool.run("nice", async { rustix::process::getpriority_process(Some(rustix::thread::gettid())) }))
            .expect("runs")
            .expect("reads its priority");
        assert_eq!(nice, NICE);
        assert_eq!(pool.niced_threads(), 2);
    }

    #[test]
    fn default_threads_leave_a_core_free() {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        assert_eq!(crate::config::default_heavy_threads(), cores.saturating_sub(1).max(1));
    }
}
