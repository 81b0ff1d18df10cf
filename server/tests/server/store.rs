//! The run store against real SQLite files.

use bellows_server::store::record::{decode_block, example as record};
use bellows_server::store::writer::Writer;
use bellows_server::store::{RunFilter, RunState, Store, StoreError};

fn temp_db(tag: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!(
        "bellows-store-{tag}-{}-{}",
        std::process::id(),
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos())
    ));
    std::fs::create_dir_all(&dir).expect("dir");
    dir.join("bellows.db")
}

#[tokio::test]
async fn record_flush_read_and_filter() {
    let path = temp_db("rw");
    let store = Store::open(&path).await.expect("opens");
    assert_eq!(store.schema_version().await.expect("version"), 7);
    let a = store.start_run("joint0", "sweep", "", "ada", 0, "{}").await.expect("run");
    let b = store.start_run("joint1", "hold", "", "otto", 0, "{}").await.expect("run");
    let (w, stats) = Writer::spawn(store.clone());
    for s in 1..=1000 {
        w.sample(a, record(s), if s == 500 { 3 } else { 0 });
    }
    w.flush().await.expect("commits");
    assert_eq!(stats.committed.load(std::sync::atomic::Ordering::Relaxed), 1000);
    let run = store.get_run(a).await.expect("exists");
    assert_eq!((run.sample_count, run.samples_lost, run.writer_lost), (1000, 3, 0));
    // Read back in pages of blocks, in order.
    let mut seqs = Vec::new();
    let mut after = 0;
    loop {
        let blocks = store.read_blocks(a, 0, i64::MAX, after, 2).await.expect("reads");
        if blocks.is_empty() {
            break;
        }
        for (first, format, data) in blocks {
            after = first;
            seqs.extend(decode_block(&data, format).map(|r| r.sequence));
        }
    }
    assert_eq!(seqs, (1..=1000).collect::<Vec<u64>>());
    // Filters and pages.
    store.end_run(b, RunState::Completed).await.expect("ends");
    let only = store.list_runs(&RunFilter { joint: Some("joint1".into()), ..Default::default() }, 10, None).await.expect("lists");
    assert_eq!(only.iter().map(|r| r.run_id).collect::<Vec<_>>(), vec![b]);
    let running = store.list_runs(&RunFilter { state: Some(RunState::Running), ..Default::default() }, 10, None).await.expect("lists");
    assert_eq!(running.iter().map(|r| r.run_id).collect::<Vec<_>>(), vec![a]);
    let page1 = store.list_runs(&RunFilter::default(), 1, None).await.expect("lists");
    let page2 = store.list_runs(&RunFilter::default(), 1, Some(page1[0].run_id)).await.expect("lists");
    assert_eq!((page1[0].run_id, page2[0].run_id), (b, a));
    let bad = store.list_runs(&RunFilter { from_us: Some(10), to_us: Some(5), ..Default::default() }, 10, None).await;
    assert!(matches!(bad, Err(StoreError::InvalidArgument(m)) if m.contains("reversed")));
    assert!(matches!(store.get_run(999).await, Err(StoreError::UnknownRun(999))));
    assert!(store.delete_run(a, false).await.is_err(), "a running run cannot be deleted");
    store.delete_run(b, false).await.expect("deletes");
    assert!(matches!(store.get_run(b).await, Err(StoreError::UnknownRun(_))));
}

#[tokio::test]
async fn reopening_keeps_data_and_marks_running_runs_interrupted() {
    let path = temp_db("reopen");
    let id = {
        let store = Store::open(&path).await.expect("opens");
        let id = store.start_run("joint0", "crash", "", "ada", 1, "{}").await.expect("run");
        let (w, _) = Writer::spawn(store.clone());
        for s in 1..=10 {
            w.sample(id, record(s), 0);
        }
        w.flush().await.expect("commits");
        id
    };
    // The writer's task holds a clone of the store, and with it the
    // database's lock, until it sees its channel closed: wait for that.
    let mut reopened = Store::open(&path).await;
    for _ in 0..100 {
        if !matches!(reopened, Err(StoreError::Locked { .. })) {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
        reopened = Store::open(&path).await;
    }
    let store = reopened.expect("reopens: migrations already applied");
    let run = store.get_run(id).await.expect("kept");
    assert_eq!(run.state, RunState::Interrupted);
    assert_eq!(run.sample_count, 10);
    // It ended with its last committed sample (1 010 000 µs), not at the reopening.
    assert_eq!(run.ended_at_us, Some(record(10).acquired_us));
    let integrity: String = sqlx::query_scalar("PRAGMA integrity_check").fetch_one(store.pool()).await.expect("pragma");
    assert_eq!(integrity, "ok");
}

#[tokio::test]
async fn a_database_from_a_newer_schema_is_refused() {
    let path = temp_db("newer");
    {
        let store = Store::open(&path).await.expect("opens");
        sqlx::query("INSERT INTO _sqlx_migrations (version, description, installed_on, success, checksum, execution_time) VALUES (99, 'future', CURRENT_TIMESTAMP, 1, x'00', 0)")
            .execute(store.pool())
            .await
            .expect("pretend a newer binary migrated it");
    }
    match Store::open(&path).await {
        Err(StoreError::NewerSchema { found: 99, known: 7 }) => {}
        other => panic!("{other:?}"),
    }
}

#[tokio::test]
async fn migrating_an_existing_database_keeps_its_runs() {
    use bellows_server::store::MIGRATOR;
    let path = temp_db("migrate");
    {
        // A database as the first schema left it, with a run in it.
        let opts = sqlx::sqlite::SqliteConnectOptions::new().filename(&path).create_if_missing(true);
        let pool = sqlx::SqlitePool::connect_with(opts).await.expect("pool");
        let first = sqlx::migrate::Migrator {
            migrations: std::borrow::Cow::Owned(MIGRATOR.migrations[..1].to_vec()),
            ..sqlx::migrate::Migrator::DEFAULT
        };
        first.run(&pool).await.expect("schema 1");
        sqlx::query("INSERT INTO runs (joint, label, started_by, started_at_us, state, calibration_versions, config_snapshot) VALUES ('joint0', 'old', 'ada', 5, 'completed', '[\"model-default\",\"3\"]', '{}')")
            .execute(&pool)
            .await
            .expect("a run");
        pool.close().await;
    }
    let store = Store::open(&path).await.expect("migrates");
    assert_eq!(store.schema_version().await.expect("version"), 7);
    let runs = store.list_runs(&RunFilter::default(), 10, None).await.expect("lists");
    assert_eq!(runs.iter().map(|r| r.label.as_str()).collect::<Vec<_>>(), vec!["old"]);
    // Migration 6: the versions in effect, once strings, are numbers, 0 the model default.
    assert_eq!(runs[0].calibrations(), vec![0, 3]);
    // The new table is there, and what it stores cannot be changed.
    let c = store.insert_calibration("joint0", "ada", "test", "abc", |v, _| format!("{{\"v\": {v}}}")).await.expect("stores");
    assert_eq!(c.version, 1);
    let e = sqlx::query("UPDATE calibrations SET document = 'tampered' WHERE joint = 'joint0'").execute(store.pool()).await.unwrap_err();
    assert!(e.to_string().contains("immutable"), "{e}");
    assert_eq!(store.get_calibration("joint0", 1).await.expect("still there").document, "{\"v\": 1}");
    // The old run has no kept summaries until they are computed.
    let old = runs[0].run_id;
    assert_eq!(store.get_run(old).await.expect("reads").summary, None);
}

/// One server per database: a second open while the first lives is refused
/// with the holder's PID, and the lock goes with the first store.
#[tokio::test]
async fn a_second_store_on_one_database_is_refused_with_the_holders_pid() {
    let path = temp_db("lock");
    let first = Store::open(&path).await.expect("opens");
    let lock = std::path::PathBuf::from(format!("{}.lock", path.display()));
    assert_eq!(std::fs::read_to_string(&lock).expect("lock file").trim(), std::process::id().to_string());
    let e = Store::open(&path).await.expect_err("the database is held");
    assert!(matches!(&e, StoreError::Locked { holder, .. } if *holder == std::process::id().to_string()), "{e}");
    assert!(e.to_string().contains(&format!("process {}", std::process::id())), "{e}");
    // The first store's runs are untouched by the refused second one.
    let run = first.start_run("joint0", "live", "", "ada", 0, "{}").await.expect("run");
    drop(first);
    let again = Store::open(&path).await.expect("free once the holder is gone");
    let r = again.get_run(run).await.expect("run");
    assert_eq!(r.state, RunState::Interrupted, "a run left running by a dead holder is marked interrupted: {r:?}");
    // close() frees the database for the next server whatever clones remain (bellowsd's last step).
    let clone = again.clone();
    again.close().await;
    let third = Store::open(&path).await.expect("free once closed");
    assert!(clone.get_run(run).await.is_err(), "a closed store's clones refuse work");
    assert_eq!(third.get_run(run).await.expect("run").run_id, run);
}

/// The lock follows the file, not the path as typed: a symlink, and a hard
/// link in another directory, to a held database are refused, naming the
/// holder's PID; before, each took a lock of its own and marked the first
/// server's live run interrupted.
#[tokio::test]
async fn a_link_to_a_held_database_is_refused_with_the_holders_pid() {
    let path = temp_db("lock-links");
    let first = Store::open(&path).await.expect("opens");
    let run = first.start_run("joint0", "live", "", "ada", 0, "{}").await.expect("run");
    let elsewhere = temp_db("lock-links-other");
    let dir = elsewhere.parent().expect("a directory");
    let symlink = dir.join("symlink.db");
    let hard = dir.join("hard.db");
    std::os::unix::fs::symlink(&path, &symlink).expect("a symlink");
    std::fs::hard_link(&path, &hard).expect("a hard link");
    for other in [&symlink, &hard] {
        let e = Store::open(other).await.expect_err("the database is held");
        assert!(matches!(&e, StoreError::Locked { holder, .. } if *holder == std::process::id().to_string()), "{}: {e}", other.display());
    }
    assert_eq!(first.get_run(run).await.expect("run").state, RunState::Running, "the live run was left alone");
    first.close().await;
}

#[tokio::test]
async fn drive_calibrations_are_kept_per_joint_and_the_newest_is_in_force() {
    use bellows_server::store::{DriveCalibration, DriveMethod};
    let path = temp_db("drive");
    let store = Store::open(&path).await.expect("opens");
    assert_eq!(store.drive_calibration("joint0").await.expect("reads"), None);
    let auto = DriveCalibration { idrive: [3, 3, 4, 3], rp_ohm: [6e4, 6e4, 5e4, 6e4], made_at_us: 10, method: DriveMethod::Auto };
    store.save_drive_calibration("joint0", &auto, "ada").await.expect("stores");
    let manual = DriveCalibration { idrive: [5; 4], rp_ohm: [4e4; 4], made_at_us: 20, method: DriveMethod::Manual };
    store.save_drive_calibration("joint0", &manual, "ada").await.expect("stores");
    store.save_drive_calibration("joint1", &auto, "otto").await.expect("stores");
    assert_eq!(store.drive_calibration("joint0").await.expect("reads"), Some(manual));
    assert_eq!(store.drive_calibration("joint1").await.expect("reads"), Some(auto));
    // A code the chip cannot take never reaches the table.
    let bad = DriveCalibration { idrive: [32, 0, 0, 0], ..auto };
    assert!(store.save_drive_calibration("joint0", &bad, "ada").await.is_err());
    drop(store);
    // Kept across a restart of the server.
    let store = Store::open(&path).await.expect("reopens");
    assert_eq!(store.drive_calibration("joint0").await.expect("reads"), Some(manual));
}

#[tokio::test]
async fn a_database_with_damaged_pages_is_refused_at_open_with_a_clear_message() {
    let path = temp_db("corrupt");
    {
        let store = Store::open(&path).await.expect("opens");
        let id = store.start_run("joint0", "big", "", "ada", 1, "{}").await.expect("run");
        let (w, _) = Writer::spawn(store.clone());
        for s in 1..=5000 {
            w.sample(id, record(s), 0);
        }
        w.flush().await.expect("commits");
        // Checkpoints the WAL into the file and releases the lock.
        store.close().await;
    }
    let mut bytes = std::fs::read(&path).expect("the file");
    let page = 4096;
    assert!(bytes.len() > 40 * page, "{} bytes: too few pages to damage inner ones", bytes.len());
    // Inner pages only: the header and the schema on page 1 stay intact, so the file still opens.
    for b in &mut bytes[20 * page..30 * page] {
        *b = 0xA5;
    }
    std::fs::write(&path, &bytes).expect("damaged");
    let e = Store::open(&path).await.expect_err("a damaged database must not open");
    assert!(matches!(e, StoreError::Corrupt { .. }), "{e}");
    let m = e.to_string();
    assert!(m.contains("integrity check") && m.contains("restore it from a backup"), "{m}");
}

/// Run ids are never reused, on a new database and on one migrated from
/// schema 4 with data in it; and a run that a calibration was made from is
/// kept (by delete unless forced, and by retention).
#[tokio::test]
async fn run_ids_are_never_reused_and_runs_behind_calibrations_are_kept() {
    use bellows_server::store::MIGRATOR;
    let path = temp_db("ids");
    {
        // A populated database as schema 4 left it: three runs with samples
        // and an event, and a calibration fitted on run 2 and verified on run 3.
        let opts = sqlx::sqlite::SqliteConnectOptions::new().filename(&path).create_if_missing(true).foreign_keys(true);
        let pool = sqlx::SqlitePool::connect_with(opts).await.expect("pool");
        let four = sqlx::migrate::Migrator {
            migrations: std::borrow::Cow::Owned(MIGRATOR.migrations[..4].to_vec()),
            ..sqlx::migrate::Migrator::DEFAULT
        };
        four.run(&pool).await.expect("schema 4");
        for label in ["a", "b", "c"] {
            sqlx::query("INSERT INTO runs (joint, label, started_by, started_at_us, ended_at_us, state, calibration_versions, config_snapshot) VALUES ('joint0', ?, 'ada', 5, 6, 'completed', '[]', '{}')")
                .bind(label)
                .execute(&pool)
                .await
                .expect("a run");
        }
        for run in 1..=3 {
            let mut data = Vec::new();
            record(1).encode(&mut data);
            sqlx::query("INSERT INTO sample_blocks (run_id, first_sequence, last_sequence, t_first_us, t_last_us, sample_count, format, data) VALUES (?, 1, 1, 5, 5, 1, 2, ?)")
                .bind(run)
                .bind(data)
                .execute(&pool)
                .await
                .expect("a block");
            sqlx::query("INSERT INTO events (run_id, t_us, kind, detail) VALUES (?, 5, 'note', 'x')")
                .bind(run)
                .execute(&pool)
                .await
                .expect("event");
        }
        let doc = r#"{"provenance": {"source_runs": [2], "holdout_runs": [3]}}"#;
        sqlx::query("INSERT INTO calibrations (joint, version, created_at_us, author, method, content_hash, document) VALUES ('joint0', 1, 5, 'ada', 'fit', 'h', ?)")
            .bind(doc)
            .execute(&pool)
            .await
            .expect("a calibration");
        pool.close().await;
    }
    let store = Store::open(&path).await.expect("migrates");
    assert_eq!(store.schema_version().await.expect("version"), 7);
    // Nothing was lost in the migration.
    let count = |sql: &'static str| {
        let pool = store.pool().clone();
        async move { sqlx::query_scalar::<_, i64>(sql).fetch_one(&pool).await.expect("count") }
    };
    assert_eq!(
        (
            count("SELECT COUNT(*) FROM runs").await,
            count("SELECT COUNT(*) FROM sample_blocks").await,
            count("SELECT COUNT(*) FROM events").await
        ),
        (3, 3, 3)
    );
    // Run 3 is the newest; a calibration was verified on it, so it is kept unless forced.
    let e = store.delete_run(3, false).await.expect_err("a calibration's run");
    assert!(matches!(&e, StoreError::Referenced { run: 3, by } if by.contains("joint0 version 1 (verified on it)")), "{e}");
    store.delete_run(3, true).await.expect("forced");
    // Its id is not given again.
    let next = store.start_run("joint0", "d", "", "ada", 1, "{}").await.expect("run");
    assert_eq!(next, 4, "the id of a deleted run must never be reused");
    store.end_run(next, RunState::Completed).await.expect("ends");
    store.delete_run(next, false).await.expect("an unreferenced run deletes");
    assert_eq!(store.start_run("joint0", "e", "", "ada", 1, "{}").await.expect("run"), 5);
    // A calibration stored now records its runs too.
    let doc = r#"{"provenance": {"source_runs": [1], "holdout_runs": []}}"#.to_string();
    store.insert_calibration("joint0", "ada", "fit", "h2", |_, _| doc.clone()).await.expect("stores");
    assert_eq!(store.calibrations_of_run(1).await.expect("refs"), vec![("joint0".to_string(), 2, "source".to_string())]);
    // Retention by age deletes what it may (nothing running, nothing a calibration needs).
    let gone = store.apply_retention("joint0", Some(0), None).await.expect("retention");
    assert!(!gone.contains(&1) && !gone.contains(&2), "retention deleted a calibration's run: {gone:?}");
    assert!(store.get_run(1).await.is_ok() && store.get_run(2).await.is_ok(), "the calibration's runs are kept");
}

/// Versions stored while the run writer commits, as a fit beside a
/// recording does: each is a read (the next number) and then a write, and
/// none may fail because a block was committed in between.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn calibrations_are_stored_while_the_writer_commits() {
    let store = Store::open(&temp_db("busy")).await.expect("opens");
    let run = store.start_run("joint0", "recording", "", "ada", 0, "{}").await.expect("run");
    let (w, _) = Writer::spawn(store.clone());
    let feeding = tokio::spawn({
        let w = w.clone();
        async move {
            for s in 1..=40_000u64 {
                w.sample(run, record(s), 0);
                if s % 256 == 0 {
                    // A block a millisecond, as a joint at 256 kHz would fill them: a commit between
                    // nearly any two statements of the versions below.
                    tokio::time::sleep(std::time::Duration::from_millis(1)).await;
                }
            }
        }
    });
    let mut versions = Vec::new();
    for k in 0..60 {
        let c = store.insert_calibration("joint0", "ada", "fit", &format!("h{k}"), |v, _| format!("{{\"v\": {v}}}")).await;
        versions.push(c.expect("a version stored beside the writer").version);
    }
    feeding.await.expect("fed");
    w.flush().await.expect("commits");
    assert_eq!(versions, (1..=60).collect::<Vec<u32>>());
}
