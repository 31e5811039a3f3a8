//! The station description stored with a run (`runs.station_json`): the devices and
//! IMU stream it was measured with, and for a lever-arm run the geometry, the
//! operator's opt-in to a blind plan, the table's `*IDN?` answer, the Type B inputs and
//! the unit's noise model (service-contract.md "What a run hands over").
//!
//! The JSON keys are those the station has always written; every field is optional so
//! that older rows (and noise runs, which store the first five only) still read (storage
//! decodes it; one this version cannot read counts as empty, logged).

use calib_solver::geometry::TableGeometry;
use calib_solver::{NoiseModel, TypeBInputs};
use serde::{Deserialize, Serialize};
use table_driver::imu::{GyroWords, ImuFormat};
use table_driver::transport::DeviceSpec;

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StationRecord {
    /// `--table`.
    pub table: Option<DeviceSpec>,
    /// `--imu`.
    pub imu: Option<DeviceSpec>,
    pub imu_format: Option<ImuFormat>,
    /// The sample clock the run's windows were counted on.
    pub imu_rate_hz: Option<f64>,
    pub imu_gyro: Option<GyroWords>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub geometry: Option<TableGeometry>,
    /// The operator accepted a rank-deficient plan.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub allow_unobservable: Option<bool>,
    /// The table controller's `*IDN?` answer at the start, for the certificate.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub table_identity: Option<String>,
    /// The Type B inputs of the budget, for the certificate.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub type_b: Option<TypeBInputs>,
    /// The unit's noise model the run is solved with (its latest noise run's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise: Option<StoredNoise>,
    /// `--site-latitude-deg` at the start (the gyro biases of the error model).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub site_latitude_deg: Option<f64>,
}

/// A noise model as stored with a run (the fields of `planning::NoiseUsed`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StoredNoise {
    pub white_ug_rthz: f64,
    pub bias_walk_ug_rts: f64,
    /// `request`, `noise_run` or `station` (the `--noise-*` flags).
    pub source: String,
    /// The noise run's id when `source` is `noise_run`.
    pub run: Option<String>,
}

impl StationRecord {
    /// The noise model the run is solved with: the stored one, else `station`'s flags.
    pub fn noise_model(&self, station: NoiseModel) -> NoiseModel {
        let mut n = station;
        if let Some(s) = &self.noise {
            n.noise_density_ug_rthz = s.white_ug_rthz;
            n.bias_random_walk_ug_rts = s.bias_walk_ug_rts;
        }
        n
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn older_and_noise_descriptions_read_and_keep_their_keys() {
        let noise = r#"{"table":"sim","imu":"sim","imu_format":"kvh1750a","imu_rate_hz":1000.0,"imu_gyro":"delta"}"#;
        let r: StationRecord = serde_json::from_str(noise).unwrap();
        assert_eq!(r.imu_rate_hz, Some(1000.0));
        assert_eq!(r.table, Some(DeviceSpec::Sim));
        assert_eq!(
            serde_json::to_value(&r).unwrap(),
            serde_json::from_str::<serde_json::Value>(noise).unwrap()
        );
        // A lever-arm run's, as written before the record was typed.
        let lever = r#"{"table":"sim","imu":"serial:/dev/ttyUSB0?baud=921600","imu_format":"vnimu",
            "imu_rate_hz":400.0,"imu_gyro":"rate","geometry":null,"allow_unobservable":true,
            "table_identity":null,"type_b":{"table_angle_arcsec":5.0},
            "noise":{"white_ug_rthz":30.0,"bias_walk_ug_rts":2.0,"source":"noise_run","run":"4"}}"#;
        let r: StationRecord = serde_json::from_str(lever).unwrap();
        assert_eq!(r.allow_unobservable, Some(true));
        assert_eq!(r.type_b.unwrap().table_angle_arcsec, 5.0);
        let n = r.noise_model(NoiseModel {
            rate_hz: 400.0,
            noise_density_ug_rthz: 1.0,
            bias_random_walk_ug_rts: 1.0,
        });
        assert_eq!(
            (n.noise_density_ug_rthz, n.bias_random_walk_ug_rts),
            (30.0, 2.0)
        );
    }
}
