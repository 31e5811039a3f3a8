//! The calibration station.
