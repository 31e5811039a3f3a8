//! Shared helpers for the station's end-to-end tests.
