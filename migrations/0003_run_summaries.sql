-- A run's error summaries (what GetRun reports beside the run), kept once
-- computed so that GetRun of a long run does not read every sample again.
-- They are valid for the sample count they cover: samples the writer
-- commits later make them stale, and GetRun computes them again.
ALTER TABLE runs ADD COLUMN summary_sample_count INTEGER;
ALTER TABLE runs ADD COLUMN summary_imu_rms_deg REAL;
ALTER TABLE runs ADD COLUMN summary_imu_samples INTEGER;
ALTER TABLE runs ADD COLUMN summary_tracking_rms_deg REAL;
ALTER TABLE runs ADD COLUMN summary_controlled_samples INTEGER;
