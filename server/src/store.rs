//! Run logs in SQLite: one [`Store`] owns the pool; migrations from the
//! top-level `migrations/` are embedded and applied at start; WAL mode so
//! that readers never block the writer, and the writer commits small
//! transactions that survive a killed process.

mod calibrations;
pub mod record;
mod runs;
pub mod writer;

pub use calibrations::{DriveCalibration, DriveMethod, StoredCalibration};
pub use runs::{Run, RunFilter, RunState, RunSummary};

use std::path::Path;

use sqlx::SqlitePool;
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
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
}

#[cfg(test)]
impl Store {
    /// A store over a database `#[sqlx::test]` made and migrated: no file
    /// lock, since the test owns the database, and no start-up pass.
    pub(crate) fn of_test_pool(pool: SqlitePool) -> Store {
        Store {
            pool,
            lock: std::sync::Arc::default(),
            failure: std::sync::Arc::new(tokio::sync::watch::channel(None).0),
            clock: bellows_device::clock::real(),
        }
    }
}
