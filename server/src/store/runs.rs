//! Runs: their metadata, sample blocks, events and retention.

use std::str::FromStr;

use sqlx::sqlite::SqliteRow;
use sqlx::{FromRow, Row};

use super::{Store, StoreError, record};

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

impl<'r> FromRow<'r, SqliteRow> for Run {
    fn from_row(r: &'r SqliteRow) -> Result<Self, sqlx::Error> {
        let state: String = r.try_get("state")?;
        Ok(Run {
            run_id: r.try_get("run_id")?,
            joint: r.try_get("joint")?,
            label: r.try_get("label")?,
            notes: r.try_get("notes")?,
            started_by: r.try_get("started_by")?,
            started_at_us: r.try_get("started_at_us")?,
            ended_at_us: r.try_get("ended_at_us")?,
            state: state.parse().map_err(|e: StoreError| sqlx::Error::ColumnDecode { index: "state".into(), source: e.into() })?,
            calibration_versions: r.try_get("calibration_versions")?,
            config_snapshot: r.try_get("config_snapshot")?,
            sample_count: r.try_get("sample_count")?,
            samples_lost: r.try_get("samples_lost")?,
            writer_lost: r.try_get("writer_lost")?,
            summary: kept_summary(r)?,
        })
    }
}

/// A row's kept summaries, unless samples were committed after they were computed.
fn kept_summary(r: &SqliteRow) -> Result<Option<RunSummary>, sqlx::Error> {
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

impl Store {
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
        let run = sqlx::query_as("SELECT * FROM runs WHERE run_id = ?").bind(run_id).fetch_optional(&self.pool).await?;
        run.ok_or(StoreError::UnknownRun(run_id))
    }

    /// Runs matching `filter`, newest first, `limit` at most, after run id `before` (paging).
    pub async fn list_runs(&self, filter: &RunFilter, limit: i64, before: Option<i64>) -> Result<Vec<Run>, StoreError> {
        if let (Some(a), Some(b)) = (filter.from_us, filter.to_us)
            && a > b
        {
            return Err(StoreError::InvalidArgument(format!("time range is reversed: from {a} µs is after to {b} µs")));
        }
        Ok(sqlx::query_as(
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
        .await?)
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
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;
    use std::time::Duration;

    use bellows_device::clock::MockClock;
    use sqlx::SqlitePool;

    use super::*;
    use crate::store::record::example;
    use crate::store::writer::Writer;

    const DAY: Duration = Duration::from_secs(86_400);

    /// On the mock clock: runs age because the clock moved two days, not
    /// because their start times were rewritten.
    #[sqlx::test(migrator = "crate::store::MIGRATOR")]
    async fn retention_removes_old_and_oversized_runs_but_never_a_running_one(pool: SqlitePool) {
        let clock = MockClock::new();
        let store = Store::of_test_pool(pool).with_clock(Arc::new(clock.clone()));
        let (w, _) = Writer::spawn(store.clone());
        let mut ids = Vec::new();
        for i in 0..4 {
            let id = store.start_run("joint0", &format!("r{i}"), "", "ada", 1, "{}").await.expect("run");
            for s in 1..=300 {
                w.sample(id, example(s + 1000 * i), 0);
            }
            w.flush().await.expect("commits");
            if i < 3 {
                store.end_run(id, RunState::Completed).await.expect("ends");
            }
            ids.push(id);
            if i == 1 {
                // The first two started two days before the rest.
                clock.advance(2 * DAY);
            }
        }
        let other = store.start_run("joint1", "keep", "", "ada", 1, "{}").await.expect("run");
        store.end_run(other, RunState::Completed).await.expect("ends");
        let max_age = i64::try_from(DAY.as_micros()).expect("a day fits");
        let gone = store.apply_retention("joint0", Some(max_age), None).await.expect("applies");
        assert_eq!(gone, ids[..2].to_vec());
        // A size limit smaller than one run leaves only the running run.
        let gone = store.apply_retention("joint0", None, Some(1000)).await.expect("applies");
        assert_eq!(gone, vec![ids[2]]);
        assert_eq!(store.get_run(ids[3]).await.expect("running run kept").state, RunState::Running);
        assert!(store.get_run(other).await.is_ok(), "another joint's runs are untouched");
    }

    #[sqlx::test(migrator = "crate::store::MIGRATOR")]
    async fn kept_run_summaries_hold_only_for_the_samples_they_cover(pool: SqlitePool) {
        let store = Store::of_test_pool(pool);
        let run = store.start_run("joint0", "hold", "", "ada", 0, "{}").await.expect("run");
        let sum = RunSummary { imu_rms_deg: Some(1.25), imu_samples: 900, tracking_rms_deg: None, controlled_samples: 0 };
        let other = store.start_run("joint0", "other", "", "ada", 0, "{}").await.expect("run");
        let present = store.get_run(run).await.expect("reads").sample_count;
        store.save_run_summary(run, present, &sum).await.expect("keeps");
        assert_eq!(store.get_run(run).await.expect("reads").summary, Some(sum));
        let listed = store.list_runs(&RunFilter::default(), 10, None).await.expect("lists");
        let summaries: Vec<_> = listed.iter().map(|r| (r.run_id, r.summary)).collect();
        assert_eq!(summaries, vec![(other, None), (run, Some(sum))], "listing has them too, and only for the run they belong to");
        // Computed over other samples than the run has now (samples committed since): stale, not returned.
        store.save_run_summary(run, present + 1000, &sum).await.expect("keeps");
        assert_eq!(store.get_run(run).await.expect("reads").summary, None);
    }

    /// The schema keeps a run's state to the four [`RunState`] reads, so a
    /// row never holds one that would fail to map.
    #[sqlx::test(migrator = "crate::store::MIGRATOR")]
    async fn the_schema_refuses_a_state_that_is_not_one_of_ours(pool: SqlitePool) {
        let store = Store::of_test_pool(pool);
        let run = store.start_run("joint0", "odd", "", "ada", 0, "{}").await.expect("run");
        let e =
            sqlx::query("UPDATE runs SET state = 'paused' WHERE run_id = ?").bind(run).execute(store.pool()).await.expect_err("refused");
        assert!(e.to_string().contains("CHECK constraint failed"), "{e}");
        for state in [RunState::Running, RunState::Completed, RunState::Interrupted, RunState::Failed] {
            assert_eq!(state.as_str().parse::<RunState>().expect("reads back"), state);
        }
    }
}
