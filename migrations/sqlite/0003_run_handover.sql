-- What a run hands over (service-contract.md "What a run hands over"): the unit under
-- test, the operator and the acceptance criterion given with the run.
ALTER TABLE runs ADD COLUMN unit_model TEXT;
ALTER TABLE runs ADD COLUMN unit_serial TEXT;
ALTER TABLE runs ADD COLUMN operator TEXT;
-- {"nominal_rho_mm": [[x, y, z] per accelerometer], "tolerance_mm": t} as given, JSON.
ALTER TABLE runs ADD COLUMN acceptance_json TEXT;
CREATE INDEX runs_by_unit_serial ON runs (unit_serial, id);
