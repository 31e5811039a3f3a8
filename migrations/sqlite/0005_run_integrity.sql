-- Safety and integrity (service-contract.md "One station per database; storage faults
-- end cleanly and recover").
-- Samples logged for the run, every attempt: kept by the writer in the transaction that
-- inserts them, so reading a run never counts its rows.
ALTER TABLE runs ADD COLUMN samples_logged INTEGER NOT NULL DEFAULT 0;
UPDATE runs SET samples_logged = (SELECT COUNT(*) FROM samples WHERE samples.run_id = runs.id);
-- The run's current attempt: 1 when created, one more on every resume (the sample clock
-- may restart with the station or the IMU, so a sample is identified by run, step,
-- index and attempt). Rows logged before this migration are attempt 1.
ALTER TABLE runs ADD COLUMN attempt INTEGER NOT NULL DEFAULT 1;
ALTER TABLE samples ADD COLUMN attempt INTEGER NOT NULL DEFAULT 1;
-- The attempt whose sample clock a finished step's window (first/last index) is on.
ALTER TABLE steps ADD COLUMN attempt INTEGER;
