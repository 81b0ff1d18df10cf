//! `ingest` and `export`: the run log's writer, reads and exports.

use super::*;

fn sample(seq: u64) -> bellows_server::store::record::SampleRecord {
    bellows_server::store::record::SampleRecord {
        sequence: seq,
        acquired_us: 1_800_000_000_000_000 + seq as i64 * 1000,
        host_us: 1_800_000_000_000_000 + seq as i64 * 1000 + 400,
        status: 0x004F,
        raw: [0x0209_2C4C + seq as u32; 4],
        quality: [0; 4],
        inductance_h: [1.24e-5, 1.27e-5, 1.20e-5, 1.23e-5],
        bends_rad: [-0.24, 0.17, 0.15, -0.07],
        setpoint_rad: [f64::NAN; 2],
        pressures_pa: [f64::NAN; 4],
        imu: [f64::NAN; 4],
        frequency_hz: [4.42e6, 4.37e6, 4.50e6, 4.44e6],
        pressures_ack_pa: [f64::NAN; 4],
        calibration_version: 0,
        pose_flags: bellows_server::store::record::pose_flags::VALID | bellows_server::store::record::pose_flags::ESTIMATED,
    }
}

/// Feeds the writer at `rate` samples/s for `seconds`; returns (committed per second, lost).
async fn feed(store: &bellows_server::store::Store, rate: f64, seconds: f64) -> Result<(f64, i64)> {
    use bellows_server::store::writer::Writer;
    let run = store.start_run("bench", "ingest", "", "bench", 1, "{}").await?;
    let (w, _) = Writer::spawn(store.clone());
    let per_ms = (rate / 1000.0).ceil() as u64;
    let start = Instant::now();
    let mut seq = 0u64;
    let mut iv = tokio::time::interval(Duration::from_millis(1));
    while start.elapsed().as_secs_f64() < seconds {
        iv.tick().await;
        let due = (start.elapsed().as_secs_f64() * rate) as u64;
        while seq < due.min(seq + per_ms * 20) {
            seq += 1;
            w.sample(run, sample(seq), 0);
        }
    }
    w.flush().await?;
    let wall = start.elapsed().as_secs_f64();
    let r = store.get_run(run).await?;
    store.end_run(run, bellows_server::store::RunState::Completed).await?;
    Ok((r.sample_count as f64 / wall, r.writer_lost))
}

/// The run service of a bellowsd (simulated joint) serving the database `db`
/// on a port-0 listener, with what stops it.
async fn serve_database(
    db: &std::path::Path,
) -> Result<(
    bellows_client::RunClient,
    tokio_util::sync::CancellationToken,
    tokio::task::JoinHandle<Result<(), bellows_server::error::ServerError>>,
)> {
    let mut cfg = bellows_server::config::Config::default_mock();
    cfg.db = db.to_path_buf();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let addr = listener.local_addr()?;
    cfg.listen = addr;
    let joint = cfg.joints[0].name.clone();
    let shutdown = tokio_util::sync::CancellationToken::new();
    let server = tokio::spawn(bellows_server::run(listener, cfg, shutdown.clone()));
    let c = connect_when_up(&format!("http://{addr}"), &Default::default()).await;
    // Timed from the simulated joint's first pose: until then its start
    // (the plant's coupling tables, a third of a core-second) shares the
    // read's two cores.
    bellows_e2e::first_pose(&c, &joint, 20).await;
    Ok((c.runs(), shutdown, server))
}

/// A run of about `samples` written through the store's writer into a new
/// database at `db` (at 100 000 samples/s: well inside what the writer
/// sustains without loss on 2 cores): its id and how many samples it holds.
pub(crate) async fn build_run(db: &std::path::Path, samples: u64) -> Result<(i64, u64)> {
    let store = bellows_server::store::Store::open(db).await?;
    let (_, lost) = feed(&store, 100_000f64.min(samples as f64), (samples as f64 / 100_000.0).max(1.0)).await?;
    anyhow::ensure!(lost == 0, "the writer lost {lost} samples while building the run");
    let run: i64 = sqlx::query_scalar("SELECT MAX(run_id) FROM runs").fetch_one(store.pool()).await?;
    let stored = store.get_run(run).await?.sample_count as u64;
    store.close().await;
    Ok((run, stored))
}

/// Reads of the run, each way, in `ingest`.
const READS: usize = 3;

/// The middle value of `v`.
fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    percentile(&v, 0.5)
}

/// `READS` reads of the run `req` names, rows or columns as it asks, each
/// checked whole: each read's samples per second.
async fn timed_reads(runs: &mut bellows_client::RunClient, req: pb::ReadRunRequest, stored: i64) -> Result<Vec<f64>> {
    let mut rates = Vec::with_capacity(READS);
    for _ in 0..READS {
        let t0 = Instant::now();
        let mut s = runs.read_run(req).await?.into_inner();
        let mut n = 0u64;
        while let Some(batch) = s.message().await? {
            n += batch.samples.len() as u64 + batch.columns.as_ref().map_or(0, |c| u64::from(c.rows));
        }
        rates.push(n as f64 / t0.elapsed().as_secs_f64());
        anyhow::ensure!(n as i64 == stored, "ReadRun (columnar: {}) returned {n} of {stored} samples", req.columnar);
    }
    Ok(rates)
}

pub(crate) fn export(samples: u64, json_out: bool) -> Result<()> {
    use bellows_client::export::{Exporter, Format};
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let dir = bellows_e2e::scratch_dir("export-bench");
    let report = rt.block_on(async {
        let db = dir.join("export.db");
        let (run, stored) = build_run(&db, samples).await?;
        let (mut runs, shutdown, server) = serve_database(&db).await?;
        let mut rates = serde_json::Map::new();
        let mut sizes = serde_json::Map::new();
        for (name, format) in
            [("read_only", None), ("csv", Some(Format::Csv)), ("parquet", Some(Format::Parquet)), ("jsonl", Some(Format::Jsonl))]
        {
            let path = dir.join(format!("run.{name}"));
            let t0 = Instant::now();
            let mut s = runs.read_run(pb::ReadRunRequest { run_id: run, ..Default::default() }).await?.into_inner();
            let mut n = 0u64;
            let mut e = match format {
                Some(f) => Some(Exporter::new(f, std::io::BufWriter::with_capacity(1 << 20, std::fs::File::create(&path)?))?),
                None => None,
            };
            while let Some(batch) = s.message().await? {
                n += batch.samples.len() as u64;
                if let Some(e) = e.as_mut() {
                    for x in &batch.samples {
                        e.push(x)?;
                    }
                }
            }
            if let Some(e) = e {
                e.finish()?;
                sizes.insert(format!("{name}_bytes_per_sample"), json!(std::fs::metadata(&path)?.len() as f64 / n as f64));
            }
            anyhow::ensure!(n == stored, "{name}: {n} of {stored} samples");
            rates.insert(format!("{name}_samples_per_s"), json!(n as f64 / t0.elapsed().as_secs_f64()));
        }
        // MCAP: made by the server (ExportRun), written here as the CLI does.
        let path = dir.join("run.mcap");
        let t0 = Instant::now();
        let req = pb::ExportRunRequest { run_id: run, format: pb::ExportFormat::Mcap as i32, scene_hz: 0.0 };
        let mut s = runs.export_run(req).await?.into_inner();
        let mut file = std::io::BufWriter::with_capacity(1 << 20, std::fs::File::create(&path)?);
        let mut summary = None;
        while let Some(m) = s.message().await? {
            std::io::Write::write_all(&mut file, &m.data)?;
            summary = m.summary.or(summary);
        }
        std::io::Write::flush(&mut file)?;
        let elapsed = t0.elapsed().as_secs_f64();
        let summary = summary.context("the MCAP export sent no summary")?;
        anyhow::ensure!(summary.samples == stored, "mcap: {} of {stored} samples", summary.samples);
        rates.insert("mcap_samples_per_s".into(), json!(summary.samples as f64 / elapsed));
        sizes.insert("mcap_bytes_per_sample".into(), json!(std::fs::metadata(&path)?.len() as f64 / summary.samples as f64));
        for (topic, n) in &summary.messages_per_topic {
            sizes.insert(format!("mcap_messages{}", topic.replace('/', "_")), json!(n));
        }
        shutdown.cancel();
        let _ = server.await;
        let mut out = serde_json::Map::new();
        out.insert("samples".into(), json!(stored));
        out.extend(rates);
        out.extend(sizes);
        anyhow::Ok(serde_json::Value::Object(out))
    })?;
    let _ = std::fs::remove_dir_all(&dir);
    print_report(&report, json_out)
}

#[allow(clippy::too_many_lines, reason = "a bench's procedure, read top to bottom as docs/performance.md describes it")]
pub(crate) fn ingest(samples: u64, json_out: bool) -> Result<()> {
    use bellows_server::store::Store;
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let dir = bellows_e2e::scratch_dir("ingest");
    let report = rt.block_on(async {
        // 1. The highest rate the writer sustains with zero loss (doubling until it loses).
        let store = Store::open(&dir.join("writer.db")).await?;
        let mut best = (0.0, 0i64);
        let mut rate = 20_000.0;
        while rate <= 1_280_000.0 {
            let (achieved, lost) = feed(&store, rate, 2.0).await?;
            if lost > 0 || achieved < rate * 0.95 {
                break;
            }
            best = (achieved, lost);
            rate *= 2.0;
        }
        // 2. The same rows as plain batched inserts: blocks of 256 in transactions of 100 blocks.
        let base = Store::open(&dir.join("baseline.db")).await?;
        let run = base.start_run("bench", "baseline", "", "bench", 1, "{}").await?;
        let n = 400_000u64;
        let t0 = Instant::now();
        let mut seq = 0;
        while seq < n {
            let mut tx = base.pool().begin().await?;
            for _ in 0..100 {
                let mut data = Vec::with_capacity(256 * bellows_server::store::record::LEN);
                let first = seq + 1;
                for _ in 0..256 {
                    seq += 1;
                    sample(seq).encode(&mut data);
                }
                sqlx::query("INSERT INTO sample_blocks (run_id, first_sequence, last_sequence, t_first_us, t_last_us, sample_count, format, data) VALUES (?, ?, ?, ?, ?, 256, ?, ?)")
                    .bind(run)
                    .bind(first as i64)
                    .bind(seq as i64)
                    .bind(sample(first).acquired_us)
                    .bind(sample(seq).acquired_us)
                    .bind(bellows_server::store::record::FORMAT)
                    .bind(data)
                    .execute(&mut *tx)
                    .await?;
            }
            tx.commit().await?;
        }
        let baseline = seq as f64 / t0.elapsed().as_secs_f64();
        // 3. A run of `samples` read back through bellowsd's ReadRun over gRPC,
        // written at what the writer was just seen to take (with a margin
        // for this machine's noise), halved again if it still loses some.
        let db = dir.join("read.db");
        let mut offered = (best.0 * 0.7).clamp(1000.0, 300_000.0);
        let rstore = loop {
            let _ = std::fs::remove_file(&db);
            let rstore = Store::open(&db).await?;
            let (_, lost) = feed(&rstore, offered, samples as f64 / offered).await?;
            if lost == 0 {
                break rstore;
            }
            anyhow::ensure!(offered > 2000.0, "the writer lost {lost} samples even at {offered:.0} samples/s");
            rstore.close().await;
            offered /= 2.0;
        };
        let read_run: i64 = sqlx::query_scalar("SELECT MAX(run_id) FROM runs").fetch_one(rstore.pool()).await?;
        let stored: i64 = rstore.get_run(read_run).await?.sample_count;
        sqlx::query("PRAGMA wal_checkpoint(TRUNCATE)").execute(rstore.pool()).await?;
        let bytes = std::fs::metadata(&db)?.len() as f64;
        drop(rstore);
        let (mut runs, shutdown, server) = serve_database(&db).await?;
        // Each read three times, the median reported: one read of a 2-vCPU
        // VM's is at the mercy of its neighbours.
        let rows = pb::ReadRunRequest { run_id: read_run, ..Default::default() };
        let read_rates = timed_reads(&mut runs, rows, stored).await?;
        // The same run as columns (numpy, pandas and Arrow read it so).
        let columns = pb::ReadRunRequest { columnar: true, ..rows };
        let columnar_rates = timed_reads(&mut runs, columns, stored).await?;
        // GetRun of that run, twice: its summaries (IMU and tracking errors) cover every sample.
        let mut get_ms = Vec::new();
        for _ in 0..2 {
            let t = Instant::now();
            runs.get_run(pb::GetRunRequest { run_id: read_run }).await?;
            get_ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
        shutdown.cancel();
        let _ = server.await;
        anyhow::Ok(json!({
            "samples_per_s": best.0,
            "lost": best.1,
            "read_run_offered_samples_per_s": offered,
            "baseline_samples_per_s": baseline,
            "read_samples_per_s": median(&read_rates),
            "read_samples_per_s_each": read_rates,
            "read_columnar_samples_per_s": median(&columnar_rates),
            "read_columnar_samples_per_s_each": columnar_rates,
            "read_samples": stored,
            "get_run_first_ms": get_ms[0],
            "get_run_again_ms": get_ms[1],
            "bytes_per_sample": bytes / stored as f64,
        }))
    })?;
    let _ = std::fs::remove_dir_all(&dir);
    print_report(&report, json_out)
}
