//! The domain types every layer of the station shares: a run's and a step's states
//! and kinds, a step's record and statistics, the plan and station description stored
//! with a run, the kinds of its log entries, its handover metadata and its stored
//! result.
//!
//! This module is the bottom layer (the leaf of ARCHITECTURE.md's layers): it imports
//! none of the server's other modules (only calib-solver, table-driver and serde-like
//! crates), so storage, the run, the certificate and the HTTP edge can all name these
//! types without importing each other. Spellings (serde, `as_str`, `FromStr`) are the
//! contract's and the database's.
//!
//! - [`result`]: a run's stored result, decoded once at the storage boundary
//!   ([`result::StoredResult`]), and the result as `GET /api/runs/{id}/result` serves it.
//! - [`handover`]: the unit, operator and acceptance criterion given with a run
//!   ([`handover::RunMetadata`]) and the text check of such fields.
//! - [`field`]: a refusal naming the offending field ([`FieldError`]), what the
//!   validators below the HTTP edge answer.

pub mod event;
pub mod field;
pub mod handover;
pub mod result;
pub mod run;
pub mod station;

pub use event::EventKind;
pub use field::FieldError;
pub use handover::{RunMetadata, Unit};
pub use run::{
    NoiseKind, NoisePlan, RunKind, RunPlan, RunState, StepKind, StepRow, StepState, StepStats,
    UnknownName,
};
pub use station::{StationRecord, StoredNoise};
