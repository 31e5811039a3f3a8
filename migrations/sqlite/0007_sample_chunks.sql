-- Samples in compact chunks (service-contract.md "Samples on disk, and out to the lab's
-- tools"; the byte format is server/src/storage/chunks.rs): consecutive samples of one
-- run, step and attempt per row, a few thousand at a time, bit-exact. `id` is arrival
-- order. Like the rows before them they have no foreign key: deleting a run removes its
-- row first and its samples after, and the start-up sweep removes any a crash left.
CREATE TABLE sample_chunks (
    id INTEGER PRIMARY KEY,
    run_id INTEGER NOT NULL,
    attempt INTEGER NOT NULL,
    step INTEGER,
    first_index INTEGER NOT NULL,
    samples INTEGER NOT NULL,
    data BLOB NOT NULL
);
CREATE INDEX sample_chunks_by_run ON sample_chunks (run_id, id);
-- The rows of `samples` (one per sample) are moved into chunks by the station at start-up
-- (storage::convert_legacy_samples: resumable, progress in the log), then the table is
-- dropped.
