-- The LDC1614's drive current per joint (DS-A §8.1.5): a bring-up step made
-- once, by the chip's amplitude control ('auto') or by hand ('manual'), and
-- applied at every connection. Changing IDRIVE shifts the output codes, so
-- the server never re-runs it by itself. Every result is kept; the newest
-- of a joint is the one in force.
CREATE TABLE drive_calibrations (
    drive_calibration_id INTEGER PRIMARY KEY,
    joint       TEXT    NOT NULL,
    made_at_us  INTEGER NOT NULL,
    method      TEXT    NOT NULL CHECK (method IN ('auto', 'manual')),
    made_by     TEXT    NOT NULL,
    idrive0     INTEGER NOT NULL CHECK (idrive0 BETWEEN 0 AND 31),
    idrive1     INTEGER NOT NULL CHECK (idrive1 BETWEEN 0 AND 31),
    idrive2     INTEGER NOT NULL CHECK (idrive2 BETWEEN 0 AND 31),
    idrive3     INTEGER NOT NULL CHECK (idrive3 BETWEEN 0 AND 31),
    -- The tank's parallel resistance each code implies: the RP on which it gives 1.5 V.
    rp0_ohm     REAL    NOT NULL,
    rp1_ohm     REAL    NOT NULL,
    rp2_ohm     REAL    NOT NULL,
    rp3_ohm     REAL    NOT NULL
);

CREATE INDEX drive_calibrations_by_joint ON drive_calibrations (joint, drive_calibration_id);
