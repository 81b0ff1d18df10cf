-- Run ids are never reused. SQLite gives a rowid table the largest id + 1, so
-- deleting the newest run handed its id to the next one, and a calibration
-- "fitted on run 6" then named a different run. AUTOINCREMENT would need the
-- runs table rebuilt (its samples and events cascade from it), so a
-- high-water mark is kept instead: new runs take it + 1, and every insert
-- raises it.
CREATE TABLE run_id_high_water (id INTEGER NOT NULL);
INSERT INTO run_id_high_water (id) SELECT COALESCE(MAX(run_id), 0) FROM runs;

CREATE TRIGGER runs_raise_the_high_water AFTER INSERT ON runs
BEGIN
    UPDATE run_id_high_water SET id = MAX(id, NEW.run_id);
END;

-- The runs each stored calibration was fitted ('source') or verified
-- ('holdout') on, from its document's provenance: a run a calibration
-- refers to is not deleted (unless forced) and retention skips it. No
-- foreign key: after a forced delete the reference stays, as history.
CREATE TABLE calibration_runs (
    joint   TEXT    NOT NULL,
    version INTEGER NOT NULL,
    run_id  INTEGER NOT NULL,
    role    TEXT    NOT NULL CHECK (role IN ('source', 'holdout')),
    PRIMARY KEY (joint, version, run_id, role)
) WITHOUT ROWID;

CREATE INDEX calibration_runs_by_run ON calibration_runs (run_id);

INSERT OR IGNORE INTO calibration_runs (joint, version, run_id, role)
    SELECT c.joint, c.version, r.value, 'source'
    FROM calibrations c, json_each(c.document, '$.provenance.source_runs') r;
INSERT OR IGNORE INTO calibration_runs (joint, version, run_id, role)
    SELECT c.joint, c.version, r.value, 'holdout'
    FROM calibrations c, json_each(c.document, '$.provenance.holdout_runs') r;
