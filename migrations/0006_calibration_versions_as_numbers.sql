-- A run's calibration versions become numbers: 0 is the model-generated
-- default, which runs before this recorded as the string "model-default",
-- and the stored versions were strings of digits. '["model-default","3"]'
-- becomes '[0,3]'.
UPDATE runs
SET calibration_versions = replace(replace(calibration_versions, '"model-default"', '0'), '"', '');
