//! The calibration plan (positions and timing) and the IMU layout, with the contract's
//! JSON shapes and validation that names the offending field.

use serde::{Deserialize, Serialize};

/// One plan position: inner angle γ and middle angle β of the gimbals, degrees.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Position {
    pub gamma_deg: f64,
    pub beta_deg: f64,
}

impl Position {
    pub const fn new(gamma_deg: f64, beta_deg: f64) -> Self {
        Self {
            gamma_deg,
            beta_deg,
        }
    }
}

/// A calibration plan (calibration-method.md "The procedure"). Every field is optional
/// in JSON; missing ones take the spec's default plan and timing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct Plan {
    pub positions: Vec<Position>,
    /// Number of static azimuths α_n = (n−1)·360°/azimuths.
    pub azimuths: u32,
    /// Averaging time at each static azimuth, s.
    pub static_dwell_s: f64,
    /// Settling time discarded after every move and before every window, s.
    pub settle_s: f64,
    /// Outer-axis rate during the rotation step, °/s.
    pub rate_dps: f64,
    /// Whole revolutions averaged at each position.
    pub revolutions: u32,
}

impl Default for Plan {
    fn default() -> Self {
        Self {
            positions: vec![
                Position::new(0.0, 0.0),
                Position::new(0.0, 45.0),
                Position::new(45.0, 45.0),
                Position::new(0.0, -45.0),
                Position::new(-45.0, -45.0),
            ],
            azimuths: 8,
            static_dwell_s: 60.0,
            settle_s: 5.0,
            rate_dps: 90.0,
            revolutions: 64,
        }
    }
}

/// An input field that is out of range (plan, layout, noise model, Type B inputs);
/// `field` is its JSON path.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field} {message}")]
pub struct InputError {
    pub field: String,
    pub message: String,
}

/// What plan and layout validation returns: an [`InputError`] naming the plan's field.
pub type PlanError = InputError;

impl InputError {
    fn new(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            message: message.into(),
        }
    }
}

/// Largest rate the station commands, °/s.
pub const MAX_RATE_DPS: f64 = 1000.0;

/// Smallest rate the station commands, °/s: ten times the table's at-rate tolerance
/// (0.001 °/s, table-protocol.md), and a number the `RATE` line carries in a few
/// characters (a rate like 1e-300 would be a 300-character line).
pub const MIN_RATE_DPS: f64 = 0.01;

/// Longest plan, seconds of the sample clock (24 h).
pub const MAX_DURATION_S: f64 = 24.0 * 3600.0;

impl Plan {
    /// The source's own experiment, kept as a preset: one level position, 20 °/s,
    /// 16 revolutions (288 s).
    pub fn source_single_axis() -> Self {
        Self {
            positions: vec![Position::new(0.0, 0.0)],
            rate_dps: 20.0,
            revolutions: 16,
            ..Self::default()
        }
    }

    /// The source's position table as printed (k = 2: γ = 45°, β = 0; k = 4: γ = −45°,
    /// β = 0). Rank-deficient for the X and Y accelerometers: kept so the station can
    /// show why it refuses it.
    pub fn source_printed() -> Self {
        let mut p = Self::default();
        p.positions[1] = Position::new(45.0, 0.0);
        p.positions[3] = Position::new(-45.0, 0.0);
        p
    }

    /// Checks ranges; the error names the field (`plan.rate_dps`, `plan.positions[2].beta_deg`).
    pub fn validate(&self) -> Result<(), PlanError> {
        if self.positions.is_empty() {
            return Err(PlanError::new("plan.positions", "must not be empty"));
        }
        if self.positions.len() > 64 {
            return Err(PlanError::new(
                "plan.positions",
                "must have at most 64 entries",
            ));
        }
        for (i, p) in self.positions.iter().enumerate() {
            if !p.gamma_deg.is_finite() || p.gamma_deg.abs() > 360.0 {
                return Err(PlanError::new(
                    format!("plan.positions[{i}].gamma_deg"),
                    "must be finite and within ±360",
                ));
            }
            if !p.beta_deg.is_finite() || p.beta_deg.abs() > 180.0 {
                return Err(PlanError::new(
                    format!("plan.positions[{i}].beta_deg"),
                    "must be finite and within ±180",
                ));
            }
        }
        if !(3..=360).contains(&self.azimuths) {
            return Err(PlanError::new(
                "plan.azimuths",
                "must be ≥ 3 (the first-harmonic fit needs three) and ≤ 360; 8 is the default",
            ));
        }
        if !(self.static_dwell_s.is_finite()
            && self.static_dwell_s > 0.0
            && self.static_dwell_s <= 3600.0)
        {
            return Err(PlanError::new(
                "plan.static_dwell_s",
                "must be > 0 and ≤ 3600",
            ));
        }
        if !(self.settle_s.is_finite() && self.settle_s >= 0.0 && self.settle_s <= 600.0) {
            return Err(PlanError::new("plan.settle_s", "must be ≥ 0 and ≤ 600"));
        }
        if !(self.rate_dps.is_finite()
            && self.rate_dps >= MIN_RATE_DPS
            && self.rate_dps <= MAX_RATE_DPS)
        {
            return Err(PlanError::new(
                "plan.rate_dps",
                "must be ≥ 0.01 (ten times the table's at-rate tolerance) and ≤ 1000",
            ));
        }
        if !(2..=10_000).contains(&self.revolutions) {
            return Err(PlanError::new(
                "plan.revolutions",
                "must be ≥ 2 (so per-revolution scatter exists) and ≤ 10000",
            ));
        }
        self.check_duration(MAX_DURATION_S)?;
        Ok(())
    }

    /// Sample-clock duration of the plan's windows, s: per position, every azimuth's
    /// settling and dwell, then the rotation's settling and revolutions (moves not
    /// counted).
    pub fn duration_s(&self) -> f64 {
        let (statics, settles, rotations) = self.duration_parts_s();
        statics + settles + rotations
    }

    /// (static dwells, settling, rotations) of [`Plan::duration_s`], s.
    fn duration_parts_s(&self) -> (f64, f64, f64) {
        let n = self.positions.len() as f64;
        let az = f64::from(self.azimuths);
        (
            n * az * self.static_dwell_s,
            n * (az + 1.0) * self.settle_s,
            n * f64::from(self.revolutions) * self.revolution_s(),
        )
    }

    /// The plan's duration if it is at most `max_s`; otherwise an error naming the
    /// field of the largest part (dwell, settling or revolutions).
    pub fn check_duration(&self, max_s: f64) -> Result<f64, PlanError> {
        let (statics, settles, rotations) = self.duration_parts_s();
        let total = statics + settles + rotations;
        if total <= max_s {
            return Ok(total);
        }
        let field = if rotations >= statics && rotations >= settles {
            "plan.revolutions"
        } else if statics >= settles {
            "plan.static_dwell_s"
        } else {
            "plan.settle_s"
        };
        Err(PlanError::new(
            field,
            format!(
                "makes the plan {:.1} h of sample clock (static dwells {:.1} h, settling \
                 {:.1} h, rotations {:.1} h); at most {:.0} h",
                total / 3600.0,
                statics / 3600.0,
                settles / 3600.0,
                rotations / 3600.0,
                max_s / 3600.0
            ),
        ))
    }

    /// Static azimuth n (0-based), degrees: α_n = n·360°/azimuths.
    pub fn azimuth_deg(&self, n: u32) -> f64 {
        f64::from(n) * 360.0 / f64::from(self.azimuths)
    }

    /// Samples of one static azimuth window at `rate_hz` (what a StaticAccumulator takes).
    pub fn static_window_samples(&self, rate_hz: f64) -> u64 {
        window_samples(self.static_dwell_s, rate_hz)
    }

    /// Samples discarded after a move before a window starts.
    pub fn settle_samples(&self, rate_hz: f64) -> u64 {
        window_samples(self.settle_s, rate_hz)
    }

    /// Duration of one revolution at the plan's rate, s.
    pub fn revolution_s(&self) -> f64 {
        360.0 / self.rate_dps
    }
}

/// Number of samples in a window of `duration_s` at `rate_hz`: round(duration·rate).
/// The server feeds exactly this many sample indices into a [`crate::StaticAccumulator`]
/// and discards `window_samples(settle_s, rate_hz)` before it.
pub fn window_samples(duration_s: f64, rate_hz: f64) -> u64 {
    (duration_s * rate_hz).round().max(0.0) as u64
}

/// One single-axis accelerometer: its nominal sensitive axis in the instrument frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Accelerometer {
    pub axis: [f64; 3],
}

/// The IMU's accelerometers (channel i of a sample is accelerometer i+1) and ПО, the
/// vector from the instrument reference point П to the table centre O, mm.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct ImuLayout {
    pub accelerometers: Vec<Accelerometer>,
    pub reference_offset_mm: [f64; 3],
}

impl Default for ImuLayout {
    fn default() -> Self {
        Self {
            accelerometers: vec![
                Accelerometer {
                    axis: [1.0, 0.0, 0.0],
                },
                Accelerometer {
                    axis: [0.0, 1.0, 0.0],
                },
                Accelerometer {
                    axis: [0.0, 0.0, 1.0],
                },
            ],
            reference_offset_mm: [0.0; 3],
        }
    }
}

impl ImuLayout {
    /// Checks the layout; the error names the field (`imu.accelerometers[1].axis`).
    pub fn validate(&self) -> Result<(), PlanError> {
        if self.accelerometers.is_empty() || self.accelerometers.len() > 3 {
            return Err(PlanError::new(
                "imu.accelerometers",
                "must list 1 to 3 accelerometers (sample channels x, y, z)",
            ));
        }
        for (i, a) in self.accelerometers.iter().enumerate() {
            let n = a.axis.iter().map(|v| v * v).sum::<f64>().sqrt();
            if !a.axis.iter().all(|v| v.is_finite()) || (n - 1.0).abs() > 1e-3 {
                return Err(PlanError::new(
                    format!("imu.accelerometers[{i}].axis"),
                    "must be a unit vector (length 1 within 0.001)",
                ));
            }
        }
        if !self
            .reference_offset_mm
            .iter()
            .all(|v| v.is_finite() && v.abs() < 10_000.0)
        {
            return Err(PlanError::new(
                "imu.reference_offset_mm",
                "must be finite and within ±10000 mm",
            ));
        }
        Ok(())
    }

    /// Nominal axis of accelerometer `i` (0-based), normalised.
    pub fn axis(&self, i: usize) -> nalgebra::Vector3<f64> {
        nalgebra::Vector3::from(self.accelerometers[i].axis).normalize()
    }
}
