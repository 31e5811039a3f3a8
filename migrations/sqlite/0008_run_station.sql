-- A lab of stations (service-contract.md "A lab of stations: PostgreSQL"): the station
-- (`--station-id`) that made each run, written when the run is created. A run stored
-- before this migration has none here: a SQLite file belongs to one station, so the
-- station that opens the file next names them as its own (Store::adopt_unnamed_runs, at
-- start-up, before any run is made).
ALTER TABLE runs ADD COLUMN station TEXT;
CREATE INDEX runs_by_station ON runs (station, id);
