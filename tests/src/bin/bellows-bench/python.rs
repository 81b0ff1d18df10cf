//! `python`: the Python client's figures (clients/python/tools/bench.py)
//! beside the Rust client's, in one run.
//!
//! A run of `--samples` is built through the store's writer (as `ingest`
//! does), then bellowsd serves that database and a simulated joint (the
//! mock in this process, in stress mode at `--rate`). ReadRun is timed from
//! Rust first, as rows and as columns, without building anything: the
//! ceiling for any client. Then the Python bench reads the run into a
//! DataFrame, decodes rows field by field for comparison, and follows the
//! pose stream at the joint's rate, measuring its own CPU.

use super::*;

async fn read_alone(runs: &mut bellows_client::RunClient, run: i64, columnar: bool) -> Result<f64> {
    let t0 = Instant::now();
    let mut s = runs.read_run(pb::ReadRunRequest { run_id: run, columnar, ..Default::default() }).await?.into_inner();
    let mut n = 0u64;
    while let Some(m) = s.message().await? {
        n += m.samples.len() as u64 + m.columns.map_or(0, |c| u64::from(c.rows));
    }
    Ok(n as f64 / t0.elapsed().as_secs_f64())
}

pub(crate) fn python(samples: u64, rate: f64, stream_s: f64, rounds: usize, json_out: bool) -> Result<()> {
    let bellowsd =
        bellows_e2e::workspace_bin("bellowsd").context("bellowsd not found beside this binary: cargo build --release -p bellows-server")?;
    let python = bellows_e2e::python_client().context("no Python with bellows-client (python3 -m venv failed?)")?;
    let dir = bellows_e2e::scratch_dir("python-bench");
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let (run, _) = rt.block_on(super::store::build_run(&dir.join("bench.db"), samples))?;
    let mock = MockDevice::spawn(MockOptions {
        link: Some(dir.join("bridge")),
        hardware: BridgeHardware { stress: true, ..Default::default() },
        ..Default::default()
    })?;
    let (server, port) = spawn_bellowsd(&bellowsd, 1, &dir, mock.link_path(), None, "off")?;
    let url = format!("http://127.0.0.1:{port}");
    let rust = rt.block_on(async {
        let c = connect_when_up(&url, &Default::default()).await;
        super::stream::configure_rate(&c, rate).await?;
        let mut runs = c.runs();
        let (mut rows, mut cols) = (Vec::new(), Vec::new());
        for _ in 0..rounds {
            rows.push(read_alone(&mut runs, run, false).await?);
            cols.push(read_alone(&mut runs, run, true).await?);
        }
        anyhow::Ok((rows, cols))
    })?;
    let out = Command::new(&python)
        .arg(bellows_e2e::repo_root().join("clients/python/tools/bench.py"))
        .args(["--address", &format!("127.0.0.1:{port}"), "--run", &run.to_string()])
        .args(["--rounds", &rounds.to_string(), "--stream-s", &stream_s.to_string()])
        .output()?;
    anyhow::ensure!(out.status.success(), "tools/bench.py failed: {}", String::from_utf8_lossy(&out.stderr));
    let mut report: serde_json::Value = serde_json::from_slice(&out.stdout).context("tools/bench.py's JSON")?;
    drop(server);
    drop(mock);
    let _ = std::fs::remove_dir_all(&dir);
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let py: Vec<f64> = report["read_samples_per_s"].as_array().into_iter().flatten().filter_map(|v| v.as_f64()).collect();
    let extra = json!({
        "samples": samples,
        "rate_hz": rate,
        "rust_read_rows_samples_per_s": rust.0,
        "rust_read_columns_samples_per_s": rust.1,
        "read_of_rust_columns": mean(&py) / mean(&rust.1),
        "read_over_rows": mean(&py) / report["rows_samples_per_s"].as_f64().unwrap_or(f64::NAN),
    });
    if let (Some(o), Some(e)) = (report.as_object_mut(), extra.as_object()) {
        o.extend(e.clone());
    }
    print_report(&report, json_out)
}
