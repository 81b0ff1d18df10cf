-- Versioned calibrations per joint, and the history of which was active.

-- A calibration is immutable once stored: its document (the JSON of
-- docs/calibration.md) and content hash never change; a new fit is a new version.
CREATE TABLE calibrations (
    joint         TEXT    NOT NULL,
    version       INTEGER NOT NULL CHECK (version > 0),
    created_at_us INTEGER NOT NULL,
    author        TEXT    NOT NULL,
    method        TEXT    NOT NULL,
    content_hash  TEXT    NOT NULL,
    document      TEXT    NOT NULL,
    PRIMARY KEY (joint, version)
) WITHOUT ROWID;

CREATE TRIGGER calibrations_are_immutable BEFORE UPDATE ON calibrations
BEGIN
    SELECT RAISE(ABORT, 'calibrations are immutable; store a new version');
END;

-- Every activation, newest last; version 0 is the model-generated default.
-- The active calibration of a joint is its newest activation.
CREATE TABLE calibration_activations (
    activation_id  INTEGER PRIMARY KEY,
    joint          TEXT    NOT NULL,
    version        INTEGER NOT NULL CHECK (version >= 0),
    activated_at_us INTEGER NOT NULL,
    activated_by   TEXT    NOT NULL
);

CREATE INDEX calibration_activations_by_joint ON calibration_activations (joint, activation_id);
