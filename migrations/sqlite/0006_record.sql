-- The lab's record (service-contract.md "STOP is never refused; an issued certificate
-- never changes"): issued certificates and their amendments, the audit log, retired runs,
-- and the run fields a certificate states besides the handover's (migration 0003).

-- Every document the station issued: a run's certificate (or a noise run's noise
-- report) the first time it was fetched, and each numbered amendment after it. The PDF
-- bytes and their SHA-256 are those handed out, kept for ever: no row is ever updated.
-- `run_id` has no ON DELETE: a run with an issued document cannot be deleted.
CREATE TABLE certificates (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    run_id INTEGER NOT NULL REFERENCES runs (id),
    -- The issuing station (`--station-id`) and its own sequence: number = station-sequence.
    station TEXT NOT NULL,
    sequence INTEGER NOT NULL,
    number TEXT NOT NULL UNIQUE,
    -- 'certificate' (a lever-arm run's) or 'noise_report' (a noise run's).
    kind TEXT NOT NULL CHECK (kind IN ('certificate', 'noise_report')),
    -- 0 for the document first issued, n for the run's n-th amendment.
    amendment INTEGER NOT NULL DEFAULT 0,
    -- The number of the document an amendment replaces, and why.
    amends TEXT,
    reason TEXT,
    approver TEXT,
    sha256 TEXT NOT NULL,
    pdf BLOB NOT NULL,
    issued_at TEXT NOT NULL,
    UNIQUE (station, sequence),
    UNIQUE (run_id, amendment)
);

-- Every mutating request: who (token holder, the page, or anonymous), when, what, the
-- outcome, and the reason when one was given.
CREATE TABLE audit (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    at TEXT NOT NULL,
    who TEXT NOT NULL,
    method TEXT NOT NULL,
    path TEXT NOT NULL,
    status INTEGER NOT NULL,
    run_id INTEGER,
    reason TEXT,
    detail TEXT
);

-- A retired run is hidden from listings but kept whole (row, steps, samples, documents).
ALTER TABLE runs ADD COLUMN retired_at TEXT;
ALTER TABLE runs ADD COLUMN retired_reason TEXT;
-- Stated on the certificate when given with the run.
ALTER TABLE runs ADD COLUMN ambient_c REAL;
ALTER TABLE runs ADD COLUMN approver TEXT;
