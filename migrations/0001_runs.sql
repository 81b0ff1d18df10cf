-- Run logs: a run, its samples (stored in blocks) and its events.

CREATE TABLE runs (
    run_id               INTEGER PRIMARY KEY,
    joint                TEXT    NOT NULL,
    label                TEXT    NOT NULL,
    notes                TEXT    NOT NULL DEFAULT '',
    started_by           TEXT    NOT NULL,
    started_at_us        INTEGER NOT NULL,
    ended_at_us          INTEGER,
    state                TEXT    NOT NULL CHECK (state IN ('running', 'completed', 'interrupted', 'failed')),
    -- JSON array of the calibration versions in effect during the run.
    calibration_versions TEXT    NOT NULL,
    -- JSON snapshot of the joint's full configuration at start.
    config_snapshot      TEXT    NOT NULL,
    sample_count         INTEGER NOT NULL DEFAULT 0,
    -- Samples lost on the serial link during the run.
    samples_lost         INTEGER NOT NULL DEFAULT 0,
    -- Samples the writer could not keep (its buffer was full): counted, never silent.
    writer_lost          INTEGER NOT NULL DEFAULT 0
);

CREATE INDEX runs_by_joint_time ON runs (joint, started_at_us);
CREATE INDEX runs_by_state ON runs (state);

-- Samples in blocks of up to a few hundred, packed little-endian (format in
-- server/src/store/record.rs), with their sequence and time bounds indexed,
-- as rosbag2 and MCAP chunk their messages.
CREATE TABLE sample_blocks (
    run_id         INTEGER NOT NULL REFERENCES runs (run_id) ON DELETE CASCADE,
    first_sequence INTEGER NOT NULL,
    last_sequence  INTEGER NOT NULL,
    t_first_us     INTEGER NOT NULL,
    t_last_us      INTEGER NOT NULL,
    sample_count   INTEGER NOT NULL,
    format         INTEGER NOT NULL,
    data           BLOB    NOT NULL,
    PRIMARY KEY (run_id, first_sequence)
) WITHOUT ROWID;

CREATE INDEX sample_blocks_by_time ON sample_blocks (run_id, t_first_us);

CREATE TABLE events (
    run_id INTEGER NOT NULL REFERENCES runs (run_id) ON DELETE CASCADE,
    t_us   INTEGER NOT NULL,
    kind   TEXT    NOT NULL,
    detail TEXT    NOT NULL
);

CREATE INDEX events_by_run_time ON events (run_id, t_us);
