//! Lever-arm ("size effect") calibration of an IMU's accelerometers on a three-axis table.
//!
//! Pure computation: no IO, no async. Built to `shared/spec/calibration-method.md`.
