//! Reading and exporting runs as the Python client does: every page of
//! ListRuns, a run's samples over the columnar read, and exports written to
//! `<file>.partial` and renamed once whole. The CLI uses these; so can any
//! Rust program.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::export::{Exporter, Format};
use crate::{ClientError, RunClient, pb};

/// Every run ListRuns has for `filter` (its `page_token` and `page_size`
/// are this function's), newest first, page after page.
pub async fn list_runs(runs: &mut RunClient, filter: pb::ListRunsRequest) -> Result<Vec<pb::Run>, ClientError> {
    let mut all = Vec::new();
    let mut token = String::new();
    loop {
        let req = pb::ListRunsRequest { page_size: 200, page_token: token.clone(), ..filter.clone() };
        let r = runs.list_runs(req).await?.into_inner();
        all.extend(r.runs);
        if r.next_page_token.is_empty() {
            return Ok(all);
        }
        token = r.next_page_token;
    }
}

/// The samples `req` asks for, read as columns (fewer, larger messages to
/// decode than rows) and handed back as samples, in order.
pub async fn read_samples(runs: &mut RunClient, req: pb::ReadRunRequest) -> Result<Vec<pb::RunSample>, ClientError> {
    let mut stream = runs.read_run(pb::ReadRunRequest { columnar: true, ..req }).await?.into_inner();
    let mut out = Vec::new();
    while let Some(batch) = stream.message().await? {
        out.extend(crate::batch_samples(batch)?);
    }
    Ok(out)
}

/// Where a file is written before it is whole: its own name with
/// `.partial` after it (`run.mcap.partial`).
pub fn partial_path(out: &Path) -> PathBuf {
    let mut name = out.as_os_str().to_owned();
    name.push(".partial");
    name.into()
}

/// What an export is written as.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ExportAs {
    /// MCAP, made by the server (ExportRun); the scene and transforms at
    /// `scene_hz` (None: the server's default).
    Mcap {
        /// The scene's rate, Hz.
        scene_hz: Option<f64>,
    },
    /// The export's columns in a file made here (CSV, JSON lines, Parquet).
    Columns(Format),
}

/// What an export wrote.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Exported {
    /// Samples written.
    pub samples: u64,
    /// The file's size, bytes.
    pub bytes: u64,
    /// Messages per MCAP topic (empty for the column formats).
    pub messages_per_topic: HashMap<String, u64>,
}

/// Writes run `run_id` to `out` as `what`: to `<out>.partial`, renamed to
/// `out` once whole, so a failed export leaves no file that looks complete
/// (and removes its partial file).
pub async fn export_run(runs: &mut RunClient, run_id: i64, what: ExportAs, out: &Path) -> Result<Exported, ClientError> {
    let partial = partial_path(out);
    let result = match what {
        ExportAs::Mcap { scene_hz } => export_mcap(runs, run_id, scene_hz, &partial).await,
        ExportAs::Columns(format) => export_columns(runs, run_id, format, &partial).await,
    };
    match result {
        Ok(mut done) => {
            std::fs::rename(&partial, out)
                .map_err(|e| ClientError::Local(format!("renaming {} to {}: {e}", partial.display(), out.display())))?;
            done.bytes = std::fs::metadata(out).map(|m| m.len()).unwrap_or(done.bytes);
            Ok(done)
        }
        Err(e) => {
            let _ = std::fs::remove_file(&partial);
            Err(e)
        }
    }
}

fn local(what: &str, path: &Path, e: std::io::Error) -> ClientError {
    ClientError::Local(format!("{what} {}: {e}", path.display()))
}

async fn export_mcap(runs: &mut RunClient, run_id: i64, scene_hz: Option<f64>, path: &Path) -> Result<Exported, ClientError> {
    let req = pb::ExportRunRequest { run_id, format: pb::ExportFormat::Mcap as i32, scene_hz: scene_hz.unwrap_or(0.0) };
    let mut stream = runs.export_run(req).await?.into_inner();
    let mut file = std::io::BufWriter::new(std::fs::File::create(path).map_err(|e| local("creating", path, e))?);
    let mut summary = None;
    while let Some(m) = stream.message().await? {
        file.write_all(&m.data).map_err(|e| local("writing", path, e))?;
        if m.summary.is_some() {
            summary = m.summary;
        }
    }
    file.flush().map_err(|e| local("writing", path, e))?;
    let s = summary.ok_or_else(|| ClientError::Local("the export ended without its summary".into()))?;
    Ok(Exported { samples: s.samples, bytes: s.bytes, messages_per_topic: s.messages_per_topic.into_iter().collect() })
}

async fn export_columns(runs: &mut RunClient, run_id: i64, format: Format, path: &Path) -> Result<Exported, ClientError> {
    let file = std::fs::File::create(path).map_err(|e| local("creating", path, e))?;
    let mut e = Exporter::new(format, std::io::BufWriter::with_capacity(1 << 20, file))?;
    let mut stream = runs.read_run(pb::ReadRunRequest { run_id, columnar: true, ..Default::default() }).await?.into_inner();
    while let Some(batch) = stream.message().await? {
        for s in &crate::batch_samples(batch)? {
            e.push(s)?;
        }
    }
    let samples = e.finish()?;
    Ok(Exported { samples, ..Exported::default() })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_partial_file_is_the_final_name_and_partial() {
        assert_eq!(partial_path(Path::new("out/run.mcap")), PathBuf::from("out/run.mcap.partial"));
        assert_eq!(partial_path(Path::new("run")), PathBuf::from("run.partial"));
    }
}
