//! The run writer: batches samples into blocks and blocks into transactions,
//! on its own task, never blocking the pipeline.
//!
//! The pipeline hands records over with `try_send` on a bounded channel; if
//! the writer falls behind and the channel is full, the sample is counted in
//! the run's `writer_lost` — never lost silently. Blocks are flushed when they
//! hold [`BLOCK_SAMPLES`] samples or every [`FLUSH_INTERVAL`], whichever is
//! first, so at most that much is at risk if the process is killed.

use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use tokio::sync::{mpsc, oneshot};

use super::record::{FORMAT, SampleRecord};
use super::{Store, StoreError};

/// Samples per stored block.
pub const BLOCK_SAMPLES: usize = 256;
/// Longest a sample waits in memory before it is committed.
pub const FLUSH_INTERVAL: Duration = Duration::from_millis(100);
/// Records the writer may hold before the pipeline's hand-over fails.
pub const QUEUE: usize = 65_536;

// Samples are nearly every message: boxing them would allocate once per
// sample to shrink the rare events and flushes.
#[allow(clippy::large_enum_variant)]
enum Msg {
    Sample(i64, SampleRecord, u64),
    Event(i64, i64, String, String),
    Flush(oneshot::Sender<Result<(), StoreError>>),
}

/// Handle to the writer task.
#[derive(Clone)]
pub struct Writer {
    tx: mpsc::Sender<Msg>,
    lost: Arc<Refused>,
}

/// Samples refused per run because the queue was full.
#[derive(Default)]
struct Refused(std::sync::Mutex<HashMap<i64, u64>>);

/// Counters of the writer.
#[derive(Debug, Default)]
pub struct WriterStats {
    /// Samples committed.
    pub committed: AtomicU64,
    /// Transactions committed.
    pub transactions: AtomicU64,
}

impl Writer {
    /// Starts the writer on `store`.
    pub fn spawn(store: Store) -> (Writer, Arc<WriterStats>) {
        let (tx, rx) = mpsc::channel(QUEUE);
        let stats = Arc::new(WriterStats::default());
        let lost = Arc::new(Refused::default());
        tokio::spawn(run(store, rx, Arc::clone(&stats), Arc::clone(&lost)));
        (Writer { tx, lost }, stats)
    }

    /// Hands a sample over (never waits). `link_lost` is the samples lost on the link before it.
    pub fn sample(&self, run_id: i64, r: SampleRecord, link_lost: u64) {
        if self.tx.try_send(Msg::Sample(run_id, r, link_lost)).is_err()
            && let Ok(mut m) = self.lost.0.lock()
        {
            *m.entry(run_id).or_default() += 1;
        }
    }

    /// Records an event on a run (waits for room: events are rare and must not be lost).
    pub async fn event(&self, run_id: i64, t_us: i64, kind: &str, detail: &str) {
        let _ = self.tx.send(Msg::Event(run_id, t_us, kind.into(), detail.into())).await;
    }

    /// Commits everything handed over so far.
    pub async fn flush(&self) -> Result<(), StoreError> {
        let (tx, rx) = oneshot::channel();
        let stopped = || StoreError::Write { full: false, detail: "the writer has stopped".into() };
        self.tx.send(Msg::Flush(tx)).await.map_err(|_| stopped())?;
        rx.await.map_err(|_| stopped())?
    }
}

#[derive(Default)]
struct Pending {
    blocks: Vec<(i64, Vec<SampleRecord>)>,
    open: HashMap<i64, Vec<SampleRecord>>,
    link_lost: HashMap<i64, u64>,
    events: Vec<(i64, i64, String, String)>,
}

async fn run(store: Store, mut rx: mpsc::Receiver<Msg>, stats: Arc<WriterStats>, lost: Arc<Refused>) {
    let mut p = Pending::default();
    let clock = std::sync::Arc::clone(store.clock());
    let mut tick = clock.sleep(FLUSH_INTERVAL);
    loop {
        tokio::select! {
            m = rx.recv() => match m {
                None => {
                    let _ = commit(&store, &mut p, &stats, &lost).await;
                    return;
                }
                Some(Msg::Sample(run, r, l)) => {
                    let open = p.open.entry(run).or_default();
                    open.push(r);
                    *p.link_lost.entry(run).or_default() += l;
                    if open.len() >= BLOCK_SAMPLES {
                        let full = std::mem::take(open);
                        p.blocks.push((run, full));
                    }
                }
                Some(Msg::Event(run, t, k, d)) => p.events.push((run, t, k, d)),
                Some(Msg::Flush(reply)) => {
                    let r = commit(&store, &mut p, &stats, &lost).await;
                    store.report_write(&r);
                    let _ = reply.send(r.map_err(|e| StoreError::Write { full: e.is_full(), detail: e.to_string() }));
                }
            },
            () = &mut tick => {
                // The next flush an interval after this one ends, as a missed tick is delayed.
                let r = commit(&store, &mut p, &stats, &lost).await;
                tick = clock.sleep(FLUSH_INTERVAL);
                store.report_write(&r);
                if let Err(e) = r {
                    tracing::error!(error = %e, "run writer could not commit; retrying at the next flush");
                }
            }
        }
    }
}

/// Writes the pending blocks, the open ones too, in one transaction.
async fn commit(store: &Store, p: &mut Pending, stats: &WriterStats, lost: &Refused) -> Result<(), StoreError> {
    for (run, open) in p.open.iter_mut() {
        if !open.is_empty() {
            p.blocks.push((*run, std::mem::take(open)));
        }
    }
    let refused: HashMap<i64, u64> = lost.0.lock().map(|mut m| std::mem::take(&mut *m)).unwrap_or_default();
    if p.blocks.is_empty() && p.events.is_empty() && refused.is_empty() && p.link_lost.values().all(|v| *v == 0) {
        return Ok(());
    }
    // IMMEDIATE: the write lock first, through the busy timeout.
    let mut tx = store.pool().begin_with("BEGIN IMMEDIATE").await?;
    let mut counts: HashMap<i64, i64> = HashMap::new();
    for (run, recs) in &p.blocks {
        let (Some(first), Some(last)) = (recs.first(), recs.last()) else { continue };
        let mut data = Vec::with_capacity(recs.len() * super::record::LEN);
        for r in recs {
            r.encode(&mut data);
        }
        sqlx::query(
            "INSERT OR REPLACE INTO sample_blocks (run_id, first_sequence, last_sequence, t_first_us, t_last_us, sample_count, format, data) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(run)
        .bind(first.sequence as i64)
        .bind(last.sequence as i64)
        .bind(first.acquired_us)
        .bind(last.acquired_us)
        .bind(recs.len() as i64)
        .bind(FORMAT)
        .bind(data)
        .execute(&mut *tx)
        .await?;
        *counts.entry(*run).or_default() += recs.len() as i64;
    }
    for (run, t, k, d) in &p.events {
        sqlx::query("INSERT INTO events (run_id, t_us, kind, detail) VALUES (?, ?, ?, ?)")
            .bind(run)
            .bind(t)
            .bind(k)
            .bind(d)
            .execute(&mut *tx)
            .await?;
    }
    let runs: std::collections::HashSet<i64> = counts.keys().chain(refused.keys()).chain(p.link_lost.keys()).copied().collect();
    for run in runs {
        sqlx::query("UPDATE runs SET sample_count = sample_count + ?, samples_lost = samples_lost + ?, writer_lost = writer_lost + ? WHERE run_id = ?")
            .bind(counts.get(&run).copied().unwrap_or(0))
            .bind(p.link_lost.get(&run).copied().unwrap_or(0) as i64)
            .bind(refused.get(&run).copied().unwrap_or(0) as i64)
            .bind(run)
            .execute(&mut *tx)
            .await?;
    }
    tx.commit().await?;
    let n: i64 = counts.values().sum();
    stats.committed.fetch_add(n as u64, Ordering::Relaxed);
    stats.transactions.fetch_add(1, Ordering::Relaxed);
    p.blocks.clear();
    p.events.clear();
    p.link_lost.clear();
    Ok(())
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::Ordering;

    use bellows_device::clock::MockClock;
    use sqlx::SqlitePool;

    use super::*;
    use crate::store::record::example;

    /// Waits, on real time but bounded, for what another task does without
    /// the clock: a channel drained, an SQLite commit.
    async fn until(what: &str, mut done: impl FnMut() -> bool) {
        let give_up = tokio::time::Instant::now() + Duration::from_secs(10);
        while !done() {
            assert!(tokio::time::Instant::now() < give_up, "{what} did not happen in 10 s");
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
    }

    /// On the mock clock: samples short of a block wait in memory until the
    /// flush interval has passed on the store's clock, and no longer.
    #[sqlx::test(migrator = "crate::store::MIGRATOR")]
    async fn samples_short_of_a_block_are_committed_when_the_flush_interval_passes(pool: SqlitePool) {
        let clock = MockClock::new();
        let store = Store::of_test_pool(pool).with_clock(Arc::new(clock.clone()));
        let run = store.start_run("joint0", "flush", "", "ada", 0, "{}").await.expect("run");
        let (w, stats) = Writer::spawn(store.clone());
        until("the writer's first wait", || clock.next_deadline().is_some()).await;
        for s in 1..=10 {
            w.sample(run, example(s), 0);
        }
        until("the writer taking the samples", || w.tx.capacity() == QUEUE).await;
        // Twice the interval of real time, and nothing commits: the writer
        // goes by the store's clock, not the wall's.
        tokio::time::sleep(2 * FLUSH_INTERVAL).await;
        assert_eq!(stats.committed.load(Ordering::Relaxed), 0, "committed on the wall clock");
        clock.advance(FLUSH_INTERVAL - Duration::from_millis(1));
        clock.settle().await;
        tokio::task::yield_now().await;
        assert_eq!(stats.committed.load(Ordering::Relaxed), 0, "committed before the interval");
        clock.advance(Duration::from_millis(1));
        until("the commit at the interval", || stats.committed.load(Ordering::Relaxed) == 10).await;
        assert_eq!(store.get_run(run).await.expect("reads").sample_count, 10);
        assert_eq!(clock.elapsed(), FLUSH_INTERVAL, "the clock did not move while the commit ran");
    }
}
