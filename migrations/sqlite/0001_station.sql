-- The station's schema: runs, their steps, every logged IMU sample, results, events.
-- Timestamps are UTC RFC 3339 text written by SQLite itself.

CREATE TABLE runs (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    label TEXT,
    state TEXT NOT NULL
        CHECK (state IN ('pending', 'running', 'solving', 'completed', 'failed', 'aborted', 'interrupted')),
    error TEXT,
    -- The request as accepted (calib-solver Plan and ImuLayout), JSON.
    plan_json TEXT NOT NULL,
    imu_json TEXT NOT NULL,
    -- Station settings the run was made with (IMU format, rate, devices), JSON.
    station_json TEXT NOT NULL,
    warmup_s REAL NOT NULL DEFAULT 0,
    created_at TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    started_at TEXT,
    finished_at TEXT
);

-- The procedure's steps: per position, one static window per azimuth then one rotation.
CREATE TABLE steps (
    run_id INTEGER NOT NULL REFERENCES runs (id) ON DELETE CASCADE,
    idx INTEGER NOT NULL,
    position INTEGER NOT NULL,
    gamma_deg REAL NOT NULL,
    beta_deg REAL NOT NULL,
    kind TEXT NOT NULL CHECK (kind IN ('static', 'rotation')),
    azimuth_deg REAL,
    state TEXT NOT NULL CHECK (state IN ('pending', 'running', 'done')),
    -- The recorded window on the sample clock (after settling), inclusive.
    first_index INTEGER,
    last_index INTEGER,
    samples INTEGER NOT NULL DEFAULT 0,
    lost INTEGER NOT NULL DEFAULT 0,
    -- The finished accumulator statistics (calib-solver, JSON) so a resume reuses them.
    stats_json TEXT,
    finished_at TEXT,
    PRIMARY KEY (run_id, idx)
);

-- Every sample received while a run was active. `step` is the step being worked on
-- (moves and settling included), NULL during warm-up. Ordered by rowid = arrival.
CREATE TABLE samples (
    run_id INTEGER NOT NULL,
    step INTEGER,
    idx INTEGER NOT NULL,
    ax REAL NOT NULL,
    ay REAL NOT NULL,
    az REAL NOT NULL,
    gx REAL NOT NULL,
    gy REAL NOT NULL,
    gz REAL NOT NULL,
    temp_c REAL NOT NULL
);
CREATE INDEX samples_by_run ON samples (run_id);

CREATE TABLE results (
    run_id INTEGER PRIMARY KEY REFERENCES runs (id) ON DELETE CASCADE,
    -- calib-solver Calibration, JSON (the contract's result body and more).
    result_json TEXT NOT NULL,
    created_at TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);

CREATE TABLE events (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    run_id INTEGER NOT NULL REFERENCES runs (id) ON DELETE CASCADE,
    at TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    kind TEXT NOT NULL,
    message TEXT NOT NULL,
    data_json TEXT
);
CREATE INDEX events_by_run ON events (run_id, id);
