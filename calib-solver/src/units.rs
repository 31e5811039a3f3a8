//! Unit constants shared by the solver's modules (SI inside, named units at the edges).

/// One second of arc, rad.
pub const ARCSEC: f64 = std::f64::consts::PI / (180.0 * 3600.0);
