//! Calibrations: the versions of each joint's, their activations and the
//! runs their provenance names, and each joint's drive-current calibration.

use sqlx::sqlite::SqliteRow;
use sqlx::{FromRow, Row};

use super::{Store, StoreError};

/// A query of stored calibrations with the runs each references and its
/// verified holdout figure, `WHERE …` appended (sqlx takes only static SQL).
macro_rules! calibrations {
    ($where:literal) => {
        concat!(
            "SELECT c.*, \
             (SELECT json_group_array(cr.run_id) FROM calibration_runs cr WHERE cr.joint = c.joint AND cr.version = c.version) AS referenced, \
             (SELECT v.rmse_deg FROM calibration_verifications v WHERE v.joint = c.joint AND v.version = c.version) AS verified_holdout_rmse_deg \
             FROM calibrations c ",
            $where
        )
    };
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

impl<'r> FromRow<'r, SqliteRow> for StoredCalibration {
    fn from_row(r: &'r SqliteRow) -> Result<Self, sqlx::Error> {
        let v: i64 = r.try_get("version")?;
        Ok(StoredCalibration {
            joint: r.try_get("joint")?,
            version: u32::try_from(v).map_err(|e| sqlx::Error::ColumnDecode { index: "version".into(), source: e.into() })?,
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
}

impl Store {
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
        let c = sqlx::query_as(calibrations!("WHERE c.joint = ? AND c.version = ?"))
            .bind(joint)
            .bind(i64::from(version))
            .fetch_optional(&self.pool)
            .await?;
        c.ok_or_else(|| StoreError::UnknownCalibration(joint.into(), version))
    }

    /// The version of `joint` whose content hash is `hash`, if one was stored.
    pub async fn calibration_by_hash(&self, joint: &str, hash: &str) -> Result<Option<StoredCalibration>, StoreError> {
        Ok(sqlx::query_as(calibrations!("WHERE c.joint = ? AND c.content_hash = ? ORDER BY c.version LIMIT 1"))
            .bind(joint)
            .bind(hash)
            .fetch_optional(&self.pool)
            .await?)
    }

    /// Every version of `joint`'s calibrations, oldest first.
    pub async fn list_calibrations(&self, joint: &str) -> Result<Vec<StoredCalibration>, StoreError> {
        Ok(sqlx::query_as(calibrations!("WHERE c.joint = ? ORDER BY c.version")).bind(joint).fetch_all(&self.pool).await?)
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

#[cfg(test)]
mod tests {
    use sqlx::SqlitePool;

    use super::*;
    use crate::store::RunState;

    /// Ids a calibration names that are not runs of its joint here (another
    /// joint's, or not yet issued) are provenance only: they pin nothing.
    /// Before, 200 000 such ids exempted every future run from retention.
    #[sqlx::test(migrator = "crate::store::MIGRATOR")]
    async fn foreign_provenance_runs_pin_nothing(pool: SqlitePool) {
        let store = Store::of_test_pool(pool);
        let own = store.start_run("joint0", "capture", "", "ada", 0, "{}").await.expect("run");
        let other = store.start_run("joint1", "other", "", "ada", 0, "{}").await.expect("run");
        for r in [own, other] {
            store.end_run(r, RunState::Completed).await.expect("ended");
        }
        let future = other + 1;
        let doc = format!(r#"{{"provenance": {{"source_runs": [{own}, {other}, {future}], "holdout_runs": [{future}]}}}}"#);
        let stored = store.insert_calibration("joint0", "ada", "fit", "h", |_, _| doc.clone()).await.expect("stored");
        assert_eq!(stored.referenced_runs, vec![own], "only this joint's existing run is pinned");
        let again = store.get_calibration("joint0", stored.version).await.expect("reads");
        assert_eq!(again.referenced_runs, vec![own]);
        // The id that was not yet issued is not kept from retention once it is.
        let next = store.start_run("joint0", "later", "", "ada", 0, "{}").await.expect("run");
        assert_eq!(next, future);
        store.end_run(next, RunState::Completed).await.expect("ended");
        let deleted = store.apply_retention("joint0", Some(-1_000_000), None).await.expect("retention");
        assert!(deleted.contains(&future) && !deleted.contains(&own), "{deleted:?}");
    }

    #[sqlx::test(migrator = "crate::store::MIGRATOR")]
    async fn versions_are_numbered_per_joint_found_by_hash_and_listed_in_order(pool: SqlitePool) {
        let store = Store::of_test_pool(pool);
        let doc = |v: u32, _| format!(r#"{{"version": {v}}}"#);
        let a = store.insert_calibration("joint0", "ada", "fit", "ha", doc).await.expect("stored");
        let b = store.insert_calibration("joint0", "ada", "upload", "hb", doc).await.expect("stored");
        let c = store.insert_calibration("joint1", "otto", "fit", "ha", doc).await.expect("stored");
        assert_eq!((a.version, b.version, c.version), (1, 2, 1), "each joint numbers its own");
        assert_eq!(b.document, r#"{"version": 2}"#, "the document is written with its number");
        let by_hash = store.calibration_by_hash("joint0", "hb").await.expect("reads").expect("found");
        assert_eq!(by_hash, b);
        assert_eq!(store.calibration_by_hash("joint0", "none").await.expect("reads"), None);
        let listed: Vec<u32> = store.list_calibrations("joint0").await.expect("lists").iter().map(|c| c.version).collect();
        assert_eq!(listed, vec![1, 2]);
        let e = store.get_calibration("joint0", 9).await.expect_err("no version 9");
        assert!(matches!(e, StoreError::UnknownCalibration(ref j, 9) if j == "joint0"), "{e}");
        store.record_activation("joint0", 2, "ada").await.expect("records");
        store.record_activation("joint0", 0, "ada").await.expect("records");
        let acts: Vec<u32> = store.activations("joint0").await.expect("lists").iter().map(|a| a.0).collect();
        assert_eq!(acts, vec![0, 2], "newest first");
    }
}
