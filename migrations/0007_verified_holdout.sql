-- The holdout RMSE this server computed itself for a calibration: by the fit
-- or capture that made it, or by re-estimating the holdout runs an uploaded
-- document names. A calibration without a row is unverified: its document's
-- figure is a claim, and activating it needs force. A table beside the
-- calibrations, which stay immutable. Calibrations stored before it existed
-- are unverified.
CREATE TABLE calibration_verifications (
    joint    TEXT    NOT NULL,
    version  INTEGER NOT NULL,
    rmse_deg REAL    NOT NULL,
    PRIMARY KEY (joint, version)
) WITHOUT ROWID;
