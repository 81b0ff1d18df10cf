//! Run logs in SQLite: one [`Store`] owns the pool; migrations from the
//! top-level `migrations/` are embedded and applied at start; WAL mode so
//! that readers never block the writer, and the writer commits small
//! transactions that survive a killed process.

pub mod record;
pub mod writer;

use std::path::Path;
use std::str::FromStr;

use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use sqlx::{Row, SqlitePool};
use thiserror::Error;

/// What can go wrong with the database.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum StoreError {
    /// SQLite or the pool failed.
    #[error("database: {0}")]
    Sql(#[from] sqlx::Error),
    /// The file failed SQLite's integrity check.
    #[error(
        "database {db} failed its integrity check (PRAGMA quick_check: {findings}); bellowsd will not use it: restore it from a backup, or move it aside to start a new one"
    )]
    Corrupt {
        /// The database.
        db: String,
        /// What the check found (its first five findings).
        findings: String,
    },
    /// A migration failed.
    #[error("database migration: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// The file was written by a newer bellowsd.
    #[error("database schema version {found} is newer than this bellowsd knows ({known}); refusing to touch it")]
    NewerSchema {
        /// Version in the file.
        found: i64,
        /// Newest version embedded here.
        known: i64,
    },
    /// Another bellowsd holds the database.
    #[error("database {db} is in use by another bellowsd (process {holder}, lock file {lock}); stop it or give this one another database")]
    Locked {
        /// The database.
        db: String,
        /// The lock file beside it.
        lock: String,
        /// The PID the holder wrote into the lock file ("unknown" if unreadable).
        holder: String,
    },
    /// The lock file could not be made or taken.
    #[error("database lock file {lock}: {source}")]
    LockFile {
        /// The lock file.
        lock: String,
        /// Why.
        source: std::io::Error,
    },
    /// No run with that id.
    #[error("no run {0}")]
    UnknownRun(i64),
    /// A run that stored calibrations were made from.
    #[error(
        "run {run} is the data of {by}; deleting it would leave their provenance naming a run that is gone (force to delete it anyway)"
    )]
    Referenced {
        /// The run.
        run: i64,
        /// The calibrations, in words.
        by: String,
    },
    /// A query argument is wrong.
    #[error("{0}")]
    InvalidArgument(String),
    /// No such calibration version.
    #[error("joint {0} has no calibration version {1}")]
    UnknownCalibration(String, u32),
    /// The run writer could not commit (or has stopped): the server's fault,
    /// never the request's.
    #[error("the run writer could not commit: {detail}")]
    Write {
        /// Whether the disk or the database is full.
        full: bool,
        /// Why, in words.
        detail: String,
    },
    /// A stored value that no longer decodes: the database's fault.
    #[error("stored data: {0}")]
    Damaged(String),
}

impl StoreError {
    /// Whether this is the disk or the database being full (SQLITE_FULL,
    /// ENOSPC), which the client can wait out, unlike other storage faults.
    pub fn is_full(&self) -> bool {
        match self {
            StoreError::Write { full, .. } => *full,
            StoreError::Sql(e) => sql_is_full(e),
            StoreError::LockFile { source, .. } => io_is_full(source),
            _ => false,
        }
    }
}

fn io_is_full(e: &std::io::Error) -> bool {
    e.kind() == std::io::ErrorKind::StorageFull || e.raw_os_error() == Some(28)
}

/// SQLITE_FULL (13, and its extended codes) or an I/O error of a full disk.
fn sql_is_full(e: &sqlx::Error) -> bool {
    match e {
        sqlx::Error::Database(d) => d.code().and_then(|c| c.parse::<i64>().ok()).is_some_and(|c| c & 0xFF == 13),
        sqlx::Error::Io(io) => io_is_full(io),
        _ => false,
    }
}

/// The migrations, embedded at compile time (see build.rs).
pub static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../migrations");

/// State of a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum RunState {
    /// Recording.
    Running,
    /// Stopped normally.
    Completed,
    /// The server died while it ran.
    Interrupted,
    /// Ended by a fault.
    Failed,
}

impl RunState {
    /// As stored.
    pub fn as_str(&self) -> &'static str {
        match self {
            RunState::Running => "running",
            RunState::Completed => "completed",
            RunState::Interrupted => "interrupted",
            RunState::Failed => "failed",
        }
    }
}

impl FromStr for RunState {
    type Err = StoreError;
    fn from_str(s: &str) -> Result<Self, StoreError> {
        Ok(match s {
            "running" => RunState::Running,
            "completed" => RunState::Completed,
            "interrupted" => RunState::Interrupted,
            "failed" => RunState::Failed,
            other => return Err(StoreError::Damaged(format!("unknown run state {other:?}"))),
        })
    }
}

/// A run's metadata.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Run {
    /// Id.
    pub run_id: i64,
    /// Joint.
    pub joint: String,
    /// Label.
    pub label: String,
    /// Notes.
    pub notes: String,
    /// Who started it.
    pub started_by: String,
    /// Start, µs since 1970.
    pub started_at_us: i64,
    /// End, µs since 1970.
    pub ended_at_us: Option<i64>,
    /// State.
    pub state: RunState,
    /// Calibration versions in effect (a JSON array of numbers; read with [`Run::calibrations`]).
    pub calibration_versions: String,
    /// Configuration snapshot (JSON).
    pub config_snapshot: String,
    /// Samples stored.
    pub sample_count: i64,
    /// Samples lost on the link.
    pub samples_lost: i64,
    /// Samples the writer could not keep.
    pub writer_lost: i64,
    /// The error summaries kept for the run, if they cover its present
    /// sample count (see [`Store::save_run_summary`]).
    pub summary: Option<RunSummary>,
}

impl Run {
    /// The calibration versions in effect during the run, in order (0: the
    /// model default); a list that does not parse reads as none.
    pub fn calibrations(&self) -> Vec<u32> {
        serde_json::from_str(&self.calibration_versions).unwrap_or_default()
    }
}

impl Run {
    /// The cable length h the run was recorded with, from its configuration snapshot.
    pub fn cable_length_m(&self) -> Option<f64> {
        serde_json::from_str::<serde_json::Value>(&self.config_snapshot).ok()?["geometry"]["cable_length_m"].as_f64()
    }
}

fn run_from_row(r: &sqlx::sqlite::SqliteRow) -> Result<Run, StoreError> {
    Ok(Run {
        run_id: r.try_get("run_id")?,
        joint: r.try_get("joint")?,
        label: r.try_get("label")?,
        notes: r.try_get("notes")?,
        started_by: r.try_get("started_by")?,
        started_at_us: r.try_get("started_at_us")?,
        ended_at_us: r.try_get("ended_at_us")?,
        state: r.try_get::<String, _>("state")?.parse()?,
        calibration_versions: r.try_get("calibration_versions")?,
        config_snapshot: r.try_get("config_snapshot")?,
        sample_count: r.try_get("sample_count")?,
        samples_lost: r.try_get("samples_lost")?,
        writer_lost: r.try_get("writer_lost")?,
        summary: kept_summary(r)?,
    })
}

/// A row's kept summaries, unless samples were committed after they were computed.
fn kept_summary(r: &sqlx::sqlite::SqliteRow) -> Result<Option<RunSummary>, StoreError> {
    let covers: Option<i64> = r.try_get("summary_sample_count")?;
    if covers != Some(r.try_get("sample_count")?) {
        return Ok(None);
    }
    Ok(Some(RunSummary {
        imu_rms_deg: r.try_get("summary_imu_rms_deg")?,
        imu_samples: r.try_get::<Option<i64>, _>("summary_imu_samples")?.unwrap_or(0),
        tracking_rms_deg: r.try_get("summary_tracking_rms_deg")?,
        controlled_samples: r.try_get::<Option<i64>, _>("summary_controlled_samples")?.unwrap_or(0),
    }))
}

/// A run's error summaries over its samples (GetRun's `rms_imu_error_deg`
/// and `rms_tracking_error_deg`, with the samples each covers).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct RunSummary {
    /// RMS angle between the estimate's tip axis and the IMU's, degrees.
    pub imu_rms_deg: Option<f64>,
    /// Samples with a fresh IMU reading.
    pub imu_samples: i64,
    /// RMS angle between the setpoint's tip axis and the estimate's, degrees.
    pub tracking_rms_deg: Option<f64>,
    /// Samples recorded under closed-loop control.
    pub controlled_samples: i64,
}

/// A filter for [`Store::list_runs`].
#[derive(Debug, Clone, Default)]
pub struct RunFilter {
    /// Only this joint.
    pub joint: Option<String>,
    /// Only this label.
    pub label: Option<String>,
    /// Only this state.
    pub state: Option<RunState>,
    /// Started at or after, µs.
    pub from_us: Option<i64>,
    /// Started before, µs.
    pub to_us: Option<i64>,
}

/// The database.
#[derive(Debug, Clone)]
pub struct Store {
    pool: SqlitePool,
    /// The exclusive `flock` on the database file, held until [`Store::close`]
    /// or until the last clone is dropped (and released by the kernel if the
    /// process dies).
    lock: std::sync::Arc<std::sync::Mutex<Option<std::fs::File>>>,
    /// The last write's outcome: `None` while writes succeed, or why the last one failed.
    failure: std::sync::Arc<tokio::sync::watch::Sender<Option<String>>>,
    /// Stamps new rows and dates retention: the server's clock.
    clock: bellows_device::clock::SharedClock,
}

/// Takes an exclusive `flock` on the database file itself and writes this
/// process's PID into `DB.lock` beside its real path. One server per
/// database: a second one would mark the first one's live run interrupted
/// while the first still writes into it.
///
/// The lock is on the file, not on a name beside the path as typed, so a
/// symlink or a hard link to the same file finds it taken. `flock` (what
/// std's `File::try_lock` takes on Linux) does not interact with SQLite's
/// own POSIX record locks on a local file system; an OFD or POSIX lock
/// would. SQLite's exclusive locking mode is no answer either: it would
/// lock the server's own connection pool out of the file. The refusal names
/// the holder's PID from the kernel's lock table where it can, and from the
/// PID file otherwise.
fn lock_database(db: &Path) -> Result<std::fs::File, StoreError> {
    use std::io::Write;
    let name = db.display().to_string();
    let err = |source| StoreError::LockFile { lock: name.clone(), source };
    let file = std::fs::OpenOptions::new().read(true).write(true).create(true).truncate(false).open(db).map_err(err)?;
    let real = std::fs::canonicalize(db).unwrap_or_else(|_| db.to_path_buf());
    let pid_file = std::path::PathBuf::from(format!("{}.lock", real.display()));
    match file.try_lock() {
        Ok(()) => {}
        Err(std::fs::TryLockError::WouldBlock) => {
            let holder = flock_holder(&file)
                .or_else(|| std::fs::read_to_string(&pid_file).ok().map(|p| p.trim().chars().take(20).collect::<String>()))
                .filter(|h| !h.is_empty());
            return Err(StoreError::Locked {
                db: db.display().to_string(),
                lock: pid_file.display().to_string(),
                holder: holder.unwrap_or_else(|| "unknown".into()),
            });
        }
        Err(std::fs::TryLockError::Error(e)) => return Err(err(e)),
    }
    let pid_err = |source| StoreError::LockFile { lock: pid_file.display().to_string(), source };
    let mut pid = std::fs::File::create(&pid_file).map_err(pid_err)?;
    writeln!(pid, "{}", std::process::id()).map_err(pid_err)?;
    Ok(file)
}

/// The PID that holds a `flock` on `file`'s inode, from `/proc/locks`
/// (Linux: `N: FLOCK ADVISORY WRITE PID MAJ:MIN:INODE START END`).
fn flock_holder(file: &std::fs::File) -> Option<String> {
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::fs::MetadataExt;
        let meta = file.metadata().ok()?;
        let ino = meta.ino().to_string();
        let locks = std::fs::read_to_string("/proc/locks").ok()?;
        locks.lines().find_map(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            let (kind, pid, id) = (f.get(1)?, f.get(4)?, f.get(5)?);
            (*kind == "FLOCK" && id.rsplit(':').next() == Some(ino.as_str())).then(|| (*pid).to_string())
        })
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = file;
        None
    }
}

impl Store {
    /// Takes the database's lock file, opens (creating if missing) and
    /// migrates the database at `path`, and marks runs left `running` by a
    /// previous process as interrupted.
    pub async fn open(path: &Path) -> Result<Store, StoreError> {
        /// How much of the database file SQLite maps (a 64-bit address
        /// space takes it whole; pages are the kernel's to keep or drop).
        const MMAP_BYTES: u64 = 1 << 30;
        let lock = lock_database(path)?;
        let opts = SqliteConnectOptions::new()
            .filename(path)
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            // NORMAL in WAL mode: a commit survives the process being killed
            // (only a power loss can undo the last transactions).
            .synchronous(SqliteSynchronous::Normal)
            .foreign_keys(true)
            // Reading a run reads every page of its blocks: mapped, SQLite
            // reads them where they lie instead of a pread and a copy each.
            .pragma("mmap_size", MMAP_BYTES.to_string())
            .busy_timeout(std::time::Duration::from_secs(5));
        let pool = SqlitePoolOptions::new().max_connections(4).connect_with(opts).await?;
        // A damaged file must not start a server that then fails every run
        // call with a bare "internal error": check it first, and say so.
        let check: Vec<String> = match sqlx::query_scalar("PRAGMA quick_check(5)").fetch_all(&pool).await {
            Ok(rows) => rows,
            Err(e) => vec![e.to_string()],
        };
        if check != ["ok"] {
            return Err(StoreError::Corrupt { db: path.display().to_string(), findings: check.join("; ") });
        }
        let known = MIGRATOR.iter().map(|m| m.version).max().unwrap_or(0);
        let has_table: bool =
            sqlx::query_scalar("SELECT COUNT(*) > 0 FROM sqlite_master WHERE type = 'table' AND name = '_sqlx_migrations'")
                .fetch_one(&pool)
                .await?;
        if has_table {
            let found: Option<i64> = sqlx::query_scalar("SELECT MAX(version) FROM _sqlx_migrations").fetch_one(&pool).await?;
            if let Some(found) = found
                && found > known
            {
                return Err(StoreError::NewerSchema { found, known });
            }
        }
        MIGRATOR.run(&pool).await?;
        // A run left running ended with its last committed sample (or, with
        // none, where it started), not now: the process may have died long ago.
        let n = sqlx::query(
            "UPDATE runs SET state = 'interrupted', ended_at_us = COALESCE(ended_at_us, \
             (SELECT MAX(t_last_us) FROM sample_blocks b WHERE b.run_id = runs.run_id), started_at_us) WHERE state = 'running'",
        )
        .execute(&pool)
        .await?
        .rows_affected();
        if n > 0 {
            tracing::warn!(runs = n, "runs left running by a previous process marked interrupted");
        }
        Ok(Store {
            pool,
            lock: std::sync::Arc::new(std::sync::Mutex::new(Some(lock))),
            failure: std::sync::Arc::new(tokio::sync::watch::channel(None).0),
            clock: bellows_device::clock::real(),
        })
    }

    /// The same store, stamping with `clock` (the server's, which a test may move by hand).
    #[must_use]
    pub fn with_clock(mut self, clock: bellows_device::clock::SharedClock) -> Store {
        self.clock = clock;
        self
    }

    /// The clock this store stamps with.
    pub fn clock(&self) -> &bellows_device::clock::SharedClock {
        &self.clock
    }

    /// Microseconds since 1970 on this store's clock.
    pub fn now_us(&self) -> i64 {
        self.clock.now_us()
    }

    /// Records the outcome of a write the server depends on (the run
    /// writer's commits): health follows it.
    pub fn report_write<T>(&self, r: &Result<T, StoreError>) {
        let now = r.as_ref().err().map(ToString::to_string);
        self.failure.send_if_modified(|f| {
            let changed = *f != now;
            *f = now;
            changed
        });
    }

    /// Why the store is failing, if it is: `None` while writes succeed.
    pub fn failure(&self) -> tokio::sync::watch::Receiver<Option<String>> {
        self.failure.subscribe()
    }

    /// Closes the database for every clone: waits for the connections in use,
    /// then releases the lock, so that another server may open it at once
    /// (tasks still holding a clone get errors from then on).
    pub async fn close(&self) {
        self.pool.close().await;
        self.lock.lock().unwrap_or_else(|p| p.into_inner()).take();
    }

    /// The schema version (newest applied migration).
    pub async fn schema_version(&self) -> Result<i64, StoreError> {
        Ok(sqlx::query_scalar::<_, Option<i64>>("SELECT MAX(version) FROM _sqlx_migrations").fetch_one(&self.pool).await?.unwrap_or(0))
    }

    /// The pool (for the writer).
    pub fn pool(&self) -> &SqlitePool {
        &self.pool
    }

    /// Records a new run; returns its id.
    pub async fn start_run(
        &self,
        joint: &str,
        label: &str,
        notes: &str,
        started_by: &str,
        calibration: u32,
        config: &str,
    ) -> Result<i64, StoreError> {
        let versions = serde_json::to_string(&[calibration]).unwrap_or_else(|_| "[]".into());
        // The id after the highest ever given, never a deleted run's (migration 5).
        let id = sqlx::query(
            "INSERT INTO runs (run_id, joint, label, notes, started_by, started_at_us, state, calibration_versions, config_snapshot) \
             VALUES ((SELECT id + 1 FROM run_id_high_water), ?, ?, ?, ?, ?, 'running', ?, ?)",
        )
        .bind(joint)
        .bind(label)
        .bind(notes)
        .bind(started_by)
        .bind(self.now_us())
        .bind(versions)
        .bind(config)
        .execute(&self.pool)
        .await?
        .last_insert_rowid();
        Ok(id)
    }

    /// Ends a run.
    pub async fn end_run(&self, run_id: i64, state: RunState) -> Result<(), StoreError> {
        let n = sqlx::query("UPDATE runs SET state = ?, ended_at_us = ? WHERE run_id = ? AND state = 'running'")
            .bind(state.as_str())
            .bind(self.now_us())
            .bind(run_id)
            .execute(&self.pool)
            .await?
            .rows_affected();
        if n == 0 {
            self.get_run(run_id).await?;
        }
        Ok(())
    }

    /// One run.
    pub async fn get_run(&self, run_id: i64) -> Result<Run, StoreError> {
        let row = sqlx::query("SELECT * FROM runs WHERE run_id = ?").bind(run_id).fetch_optional(&self.pool).await?;
        row.as_ref().map(run_from_row).transpose()?.ok_or(StoreError::UnknownRun(run_id))
    }

    /// Runs matching `filter`, newest first, `limit` at most, after run id `before` (paging).
    pub async fn list_runs(&self, filter: &RunFilter, limit: i64, before: Option<i64>) -> Result<Vec<Run>, StoreError> {
        if let (Some(a), Some(b)) = (filter.from_us, filter.to_us)
            && a > b
        {
            return Err(StoreError::InvalidArgument(format!("time range is reversed: from {a} µs is after to {b} µs")));
        }
        let rows = sqlx::query(
            "SELECT * FROM runs WHERE (?1 IS NULL OR joint = ?1) AND (?2 IS NULL OR label = ?2) AND (?3 IS NULL OR state = ?3) \
             AND (?4 IS NULL OR started_at_us >= ?4) AND (?5 IS NULL OR started_at_us < ?5) AND (?6 IS NULL OR run_id < ?6) \
             ORDER BY run_id DESC LIMIT ?7",
        )
        .bind(&filter.joint)
        .bind(&filter.label)
        .bind(filter.state.map(|s| s.as_str()))
        .bind(filter.from_us)
        .bind(filter.to_us)
        .bind(before)
        .bind(limit)
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(run_from_row).collect()
    }

    /// Keeps a run's error summaries, computed over `sample_count` samples.
    /// [`Run::summary`] has them for as long as the run has that many.
    pub async fn save_run_summary(&self, run_id: i64, sample_count: i64, s: &RunSummary) -> Result<(), StoreError> {
        sqlx::query(
            "UPDATE runs SET summary_sample_count = ?, summary_imu_rms_deg = ?, summary_imu_samples = ?, \
             summary_tracking_rms_deg = ?, summary_controlled_samples = ? WHERE run_id = ?",
        )
        .bind(sample_count)
        .bind(s.imu_rms_deg)
        .bind(s.imu_samples)
        .bind(s.tracking_rms_deg)
        .bind(s.controlled_samples)
        .bind(run_id)
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    /// Deletes a run with its samples and events (not a running one).
    pub async fn delete_run(&self, run_id: i64, force: bool) -> Result<(), StoreError> {
        let run = self.get_run(run_id).await?;
        if run.state == RunState::Running {
            return Err(StoreError::InvalidArgument(format!("run {run_id} is still running; stop it first")));
        }
        let refs = self.calibrations_of_run(run_id).await?;
        if !refs.is_empty() && !force {
            let named: Vec<String> = refs
                .iter()
                .map(|(joint, v, role)| {
                    format!("{joint} version {v} ({})", if role == "source" { "fitted on it" } else { "verified on it" })
                })
                .collect();
            return Err(StoreError::Referenced { run: run_id, by: named.join(", ") });
        }
        sqlx::query("DELETE FROM runs WHERE run_id = ?").bind(run_id).execute(&self.pool).await?;
        Ok(())
    }

    /// The calibrations whose provenance names `run_id`: (joint, version, "source" or "holdout").
    pub async fn calibrations_of_run(&self, run_id: i64) -> Result<Vec<(String, u32, String)>, StoreError> {
        let rows = sqlx::query("SELECT joint, version, role FROM calibration_runs WHERE run_id = ? ORDER BY joint, version, role")
            .bind(run_id)
            .fetch_all(&self.pool)
            .await?;
        rows.iter()
            .map(|r| {
                let v: i64 = r.try_get("version")?;
                Ok((r.try_get("joint")?, u32::try_from(v).unwrap_or(0), r.try_get("role")?))
            })
            .collect()
    }

    /// Sample blocks of a run overlapping [from, to) µs, in order, a page at a time
    /// (after `after_sequence`), so that a long run never sits in memory whole:
    /// (first sequence, record format, data).
    pub async fn read_blocks(
        &self,
        run_id: i64,
        from_us: i64,
        to_us: i64,
        after_sequence: i64,
        limit: i64,
    ) -> Result<Vec<(i64, i64, Vec<u8>)>, StoreError> {
        let rows = sqlx::query(
            "SELECT first_sequence, format, data FROM sample_blocks WHERE run_id = ? AND t_last_us >= ? AND t_first_us < ? AND first_sequence > ? \
             ORDER BY first_sequence LIMIT ?",
        )
        .bind(run_id)
        .bind(from_us)
        .bind(to_us)
        .bind(after_sequence)
        .bind(limit)
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(|r| Ok((r.try_get("first_sequence")?, r.try_get("format")?, r.try_get("data")?))).collect()
    }

    /// The next page of a run's samples: the records of up to `blocks` blocks
    /// overlapping [from, to) µs after `after_sequence`, which it advances;
    /// `None` once no block is left. Records are not filtered by time: a
    /// block's records may lie either side of the range.
    pub async fn read_records(
        &self,
        run_id: i64,
        from_us: i64,
        to_us: i64,
        after_sequence: &mut i64,
        blocks: i64,
    ) -> Result<Option<Vec<record::SampleRecord>>, StoreError> {
        let page = self.read_blocks(run_id, from_us, to_us, *after_sequence, blocks).await?;
        let Some((last, _, _)) = page.last() else { return Ok(None) };
        *after_sequence = *last;
        Ok(Some(page.iter().flat_map(|(_, format, data)| record::decode_block(data, *format)).collect()))
    }

    /// Retention for one joint: deletes its runs (never a running one) that
    /// started before `max_age_us` ago, then its oldest runs while its samples
    /// take more than `max_bytes`. Returns the ids deleted.
    pub async fn apply_retention(&self, joint: &str, max_age_us: Option<i64>, max_bytes: Option<i64>) -> Result<Vec<i64>, StoreError> {
        let mut deleted = Vec::new();
        if let Some(age) = max_age_us {
            let cutoff = self.now_us() - age;
            let ids: Vec<i64> = sqlx::query_scalar(
                "SELECT run_id FROM runs WHERE joint = ? AND state != 'running' AND started_at_us < ? \
                     AND run_id NOT IN (SELECT run_id FROM calibration_runs) ORDER BY run_id",
            )
            .bind(joint)
            .bind(cutoff)
            .fetch_all(&self.pool)
            .await?;
            for id in ids {
                sqlx::query("DELETE FROM runs WHERE run_id = ? AND state != 'running'").bind(id).execute(&self.pool).await?;
                deleted.push(id);
            }
        }
        if let Some(limit) = max_bytes {
            loop {
                let used: i64 = sqlx::query_scalar(
                    "SELECT COALESCE(SUM(LENGTH(b.data)), 0) FROM sample_blocks b JOIN runs r ON r.run_id = b.run_id WHERE r.joint = ?",
                )
                .bind(joint)
                .fetch_one(&self.pool)
                .await?;
                if used <= limit {
                    break;
                }
                let oldest: Option<i64> = sqlx::query_scalar(
                    "SELECT run_id FROM runs WHERE joint = ? AND state != 'running' \
                         AND run_id NOT IN (SELECT run_id FROM calibration_runs) ORDER BY run_id LIMIT 1",
                )
                .bind(joint)
                .fetch_optional(&self.pool)
                .await?;
                let Some(id) = oldest else { break }; // only a running run, or runs calibrations need, are left: keep them
                sqlx::query("DELETE FROM runs WHERE run_id = ?").bind(id).execute(&self.pool).await?;
                deleted.push(id);
            }
        }
        Ok(deleted)
    }

    /// Events of a run.
    pub async fn events(&self, run_id: i64) -> Result<Vec<(i64, String, String)>, StoreError> {
        let rows =
            sqlx::query("SELECT t_us, kind, detail FROM events WHERE run_id = ? ORDER BY t_us").bind(run_id).fetch_all(&self.pool).await?;
        rows.iter().map(|r| Ok((r.try_get("t_us")?, r.try_get("kind")?, r.try_get("detail")?))).collect()
    }

    /// Adds a calibration version to a running run's list of versions in effect.
    pub async fn add_run_calibration(&self, run_id: i64, version: u32) -> Result<(), StoreError> {
        let run = self.get_run(run_id).await?;
        let mut v = run.calibrations();
        if !v.contains(&version) {
            v.push(version);
        }
        sqlx::query("UPDATE runs SET calibration_versions = ? WHERE run_id = ?")
            .bind(serde_json::to_string(&v).unwrap_or_else(|_| "[]".into()))
            .bind(run_id)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// Stores a new calibration version of `joint`; returns its number.
    /// The version is assigned inside the insert's transaction, so two
    /// uploads at once cannot take the same number.
    pub async fn insert_calibration(
        &self,
        joint: &str,
        author: &str,
        method: &str,
        content_hash: &str,
        document: impl Fn(u32, i64) -> String,
    ) -> Result<StoredCalibration, StoreError> {
        // IMMEDIATE: a transaction that reads and then writes would, begun
        // deferred, fail at once (SQLITE_BUSY, no busy wait) whenever the
        // run writer committed between its read and its write.
        let mut tx = self.pool.begin_with("BEGIN IMMEDIATE").await?;
        let next: i64 = sqlx::query_scalar("SELECT COALESCE(MAX(version), 0) + 1 FROM calibrations WHERE joint = ?")
            .bind(joint)
            .fetch_one(&mut *tx)
            .await?;
        let version = u32::try_from(next).map_err(|_| StoreError::Damaged("too many calibration versions".into()))?;
        let created = self.now_us();
        let doc = document(version, created);
        sqlx::query(
            "INSERT INTO calibrations (joint, version, created_at_us, author, method, content_hash, document) VALUES (?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(joint)
        .bind(next)
        .bind(created)
        .bind(author)
        .bind(method)
        .bind(content_hash)
        .bind(&doc)
        .execute(&mut *tx)
        .await?;
        // The runs its provenance names, so that they are kept while it is.
        for (role, path) in [("source", "$.provenance.source_runs"), ("holdout", "$.provenance.holdout_runs")] {
            sqlx::query(
                "INSERT OR IGNORE INTO calibration_runs (joint, version, run_id, role) \
                 SELECT ?, ?, r.value, ? FROM json_each(?, ?) r \
                 WHERE r.type = 'integer' AND r.value IN (SELECT run_id FROM runs WHERE joint = ?)",
            )
            .bind(joint)
            .bind(next)
            .bind(role)
            .bind(&doc)
            .bind(path)
            .bind(joint)
            .execute(&mut *tx)
            .await?;
        }
        let referenced: Vec<i64> =
            sqlx::query_scalar("SELECT DISTINCT run_id FROM calibration_runs WHERE joint = ? AND version = ? ORDER BY run_id")
                .bind(joint)
                .bind(next)
                .fetch_all(&mut *tx)
                .await?;
        tx.commit().await?;
        Ok(StoredCalibration {
            joint: joint.into(),
            version,
            created_at_us: created,
            author: author.into(),
            method: method.into(),
            content_hash: content_hash.into(),
            document: doc,
            verified_holdout_rmse_deg: None,
            referenced_runs: referenced,
        })
    }

    /// Records the holdout RMSE this server computed for a calibration (degrees).
    pub async fn set_verified_holdout(&self, joint: &str, version: u32, rmse_deg: f64) -> Result<(), StoreError> {
        sqlx::query("INSERT OR REPLACE INTO calibration_verifications (joint, version, rmse_deg) VALUES (?, ?, ?)")
            .bind(joint)
            .bind(i64::from(version))
            .bind(rmse_deg)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// One calibration version.
    pub async fn get_calibration(&self, joint: &str, version: u32) -> Result<StoredCalibration, StoreError> {
        let row = sqlx::query("SELECT c.*, (SELECT json_group_array(cr.run_id) FROM calibration_runs cr WHERE cr.joint = c.joint AND cr.version = c.version) AS referenced, (SELECT v.rmse_deg FROM calibration_verifications v WHERE v.joint = c.joint AND v.version = c.version) AS verified_holdout_rmse_deg FROM calibrations c WHERE c.joint = ? AND c.version = ?")
            .bind(joint)
            .bind(i64::from(version))
            .fetch_optional(&self.pool)
            .await?;
        row.as_ref().map(calibration_from_row).transpose()?.ok_or_else(|| StoreError::UnknownCalibration(joint.into(), version))
    }

    /// The version of `joint` whose content hash is `hash`, if one was stored.
    pub async fn calibration_by_hash(&self, joint: &str, hash: &str) -> Result<Option<StoredCalibration>, StoreError> {
        let row = sqlx::query("SELECT c.*, (SELECT json_group_array(cr.run_id) FROM calibration_runs cr WHERE cr.joint = c.joint AND cr.version = c.version) AS referenced, (SELECT v.rmse_deg FROM calibration_verifications v WHERE v.joint = c.joint AND v.version = c.version) AS verified_holdout_rmse_deg FROM calibrations c WHERE c.joint = ? AND c.content_hash = ? ORDER BY c.version LIMIT 1")
            .bind(joint)
            .bind(hash)
            .fetch_optional(&self.pool)
            .await?;
        row.as_ref().map(calibration_from_row).transpose()
    }

    /// Every version of `joint`'s calibrations, oldest first.
    pub async fn list_calibrations(&self, joint: &str) -> Result<Vec<StoredCalibration>, StoreError> {
        let rows = sqlx::query("SELECT c.*, (SELECT json_group_array(cr.run_id) FROM calibration_runs cr WHERE cr.joint = c.joint AND cr.version = c.version) AS referenced, (SELECT v.rmse_deg FROM calibration_verifications v WHERE v.joint = c.joint AND v.version = c.version) AS verified_holdout_rmse_deg FROM calibrations c WHERE c.joint = ? ORDER BY c.version").bind(joint).fetch_all(&self.pool).await?;
        rows.iter().map(calibration_from_row).collect()
    }

    /// Records that `version` (0: the model default) became active on `joint`.
    pub async fn record_activation(&self, joint: &str, version: u32, by: &str) -> Result<(), StoreError> {
        sqlx::query("INSERT INTO calibration_activations (joint, version, activated_at_us, activated_by) VALUES (?, ?, ?, ?)")
            .bind(joint)
            .bind(i64::from(version))
            .bind(self.now_us())
            .bind(by)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// Stores a drive calibration of `joint`; from now on it is the one in force.
    pub async fn save_drive_calibration(&self, joint: &str, d: &DriveCalibration, by: &str) -> Result<(), StoreError> {
        let mut q = sqlx::query(
            "INSERT INTO drive_calibrations (joint, made_at_us, method, made_by, idrive0, idrive1, idrive2, idrive3, \
             rp0_ohm, rp1_ohm, rp2_ohm, rp3_ohm) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(joint)
        .bind(d.made_at_us)
        .bind(d.method.as_str())
        .bind(by);
        for code in d.idrive {
            q = q.bind(i64::from(code));
        }
        for rp in d.rp_ohm {
            q = q.bind(rp);
        }
        q.execute(&self.pool).await?;
        Ok(())
    }

    /// The drive calibration in force on `joint` (its newest), if one was ever made.
    pub async fn drive_calibration(&self, joint: &str) -> Result<Option<DriveCalibration>, StoreError> {
        let Some(r) = sqlx::query("SELECT * FROM drive_calibrations WHERE joint = ? ORDER BY drive_calibration_id DESC LIMIT 1")
            .bind(joint)
            .fetch_optional(&self.pool)
            .await?
        else {
            return Ok(None);
        };
        let mut idrive = [0u16; 4];
        let mut rp_ohm = [0f64; 4];
        for ch in 0..4 {
            let code: i64 = r.try_get(format!("idrive{ch}").as_str())?;
            // The table's CHECK keeps codes in 0–31.
            idrive[ch] = u16::try_from(code).map_err(|_| StoreError::Damaged(format!("stored IDRIVE {code} is out of range")))?;
            rp_ohm[ch] = r.try_get(format!("rp{ch}_ohm").as_str())?;
        }
        let method = match r.try_get::<String, _>("method")?.as_str() {
            "manual" => DriveMethod::Manual,
            _ => DriveMethod::Auto,
        };
        Ok(Some(DriveCalibration { idrive, rp_ohm, made_at_us: r.try_get("made_at_us")?, method }))
    }

    /// The activation history of `joint`, newest first: (version, time µs, by).
    pub async fn activations(&self, joint: &str) -> Result<Vec<(u32, i64, String)>, StoreError> {
        let rows = sqlx::query(
            "SELECT version, activated_at_us, activated_by FROM calibration_activations WHERE joint = ? ORDER BY activation_id DESC",
        )
        .bind(joint)
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|r| {
                let v: i64 = r.try_get("version")?;
                Ok((u32::try_from(v).unwrap_or(0), r.try_get("activated_at_us")?, r.try_get("activated_by")?))
            })
            .collect()
    }
}

/// A joint's drive-current calibration as stored.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveCalibration {
    /// IDRIVE per channel (0–31).
    pub idrive: [u16; 4],
    /// The parallel resistance each code implies, ohms.
    pub rp_ohm: [f64; 4],
    /// When it was made, µs since 1970.
    pub made_at_us: i64,
    /// How.
    pub method: DriveMethod,
}

/// How a drive calibration was made.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DriveMethod {
    /// The chip's amplitude control found the codes (`bellows device calibrate-drive`).
    Auto,
    /// Someone set them (`bellows device config --idrive`).
    Manual,
}

impl DriveMethod {
    /// The name stored and shown: "auto" or "manual".
    pub fn as_str(self) -> &'static str {
        match self {
            DriveMethod::Auto => "auto",
            DriveMethod::Manual => "manual",
        }
    }
}

/// A stored calibration version.
#[derive(Debug, Clone, PartialEq)]
pub struct StoredCalibration {
    /// Its joint.
    pub joint: String,
    /// Its version on that joint.
    pub version: u32,
    /// When it was stored, µs.
    pub created_at_us: i64,
    /// Who stored it.
    pub author: String,
    /// How it was made.
    pub method: String,
    /// SHA-256 of its content.
    pub content_hash: String,
    /// The JSON document.
    pub document: String,
    /// The holdout RMSE this server computed itself, degrees; `None` if its
    /// figure is only the document's claim (unverified).
    pub verified_holdout_rmse_deg: Option<f64>,
    /// The runs of this joint its provenance names, which it keeps from
    /// deletion and retention (a run deleted by force stays named here).
    /// An id of its provenance that is not here is foreign: another joint's,
    /// another server's, or one never issued.
    pub referenced_runs: Vec<i64>,
}

fn calibration_from_row(r: &sqlx::sqlite::SqliteRow) -> Result<StoredCalibration, StoreError> {
    let v: i64 = r.try_get("version")?;
    Ok(StoredCalibration {
        joint: r.try_get("joint")?,
        version: u32::try_from(v).map_err(|_| StoreError::Damaged(format!("stored version {v} is out of range")))?,
        created_at_us: r.try_get("created_at_us")?,
        author: r.try_get("author")?,
        method: r.try_get("method")?,
        content_hash: r.try_get("content_hash")?,
        document: r.try_get("document")?,
        verified_holdout_rmse_deg: r.try_get("verified_holdout_rmse_deg")?,
        referenced_runs: r
            .try_get::<Option<String>, _>("referenced")
            .ok()
            .flatten()
            .and_then(|j| serde_json::from_str(&j).ok())
            .unwrap_or_default(),
    })
}

/// Microseconds since 1970 now.
pub fn now_us() -> i64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_micros() as i64).unwrap_or(0)
}
