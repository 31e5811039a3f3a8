//! `GET /api/station` (service-contract.md "Devices come and go", "The table's wiring";
//! ARCHITECTURE.md "REST API beyond"): the devices as [`Devices::status`](crate::devices::Devices::status) reads them,
//! with what the API adds: the active run, the wiring in force and the park position.
//! These types are the body served and the schema the OpenAPI document gives.

use serde::Serialize;
use table_driver::imu::{GyroWords, ImuCountersSnapshot, ImuFormat};
use table_driver::table::{AxisSnapshot, Mode};
use utoipa::ToSchema;

use crate::AppState;
use crate::devices::{DevicesStatus, LiveView};

/// `GET /api/station`: the devices, their connection and counters, the active run.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct StationView {
    /// The built-in simulated table and IMU are in use.
    pub simulated: bool,
    /// Id of the active run; null when none is.
    #[schema(required = true)]
    pub active_run: Option<String>,
    pub table: TableView,
    pub imu: ImuView,
    /// The table wiring in force (`--table-geometry`).
    pub geometry: calib_solver::TableGeometry,
    /// The database the station keeps its records in.
    pub database: DatabaseView,
}

/// `GET /api/station`'s `database`: which one, and whether it answers.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct DatabaseView {
    /// `sqlite` or `postgres` (a lab database).
    pub engine: &'static str,
    /// `--db`, its password (if any) shown as `***`.
    pub url: String,
    /// Whether the database answers (SQLite: its file is still the one opened).
    pub reachable: bool,
    /// Why not, in words ("the lab database is unreachable: …"); null when it answers.
    #[schema(required = true)]
    pub error: Option<String>,
}

#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct TableView {
    /// `sim` or `serial:PATH[?baud=N]`.
    pub spec: String,
    pub connected: bool,
    /// The controller's `*IDN?` answer.
    #[schema(required = true)]
    pub identity: Option<String>,
    /// The last error reply or failed wait, as text.
    #[schema(required = true)]
    pub error: Option<String>,
    /// Controller axes 1, 2, 3.
    pub axes: Vec<AxisView>,
    /// Controller angles of axes 1, 2, 3 where a completed run and
    /// `POST /api/table/park` leave the table (`--park-deg`).
    pub park_deg: [f64; 3],
    /// The latest time since start-up the station found the table moving with no run of
    /// its own (at start-up, or when the link came back) and stopped it; null if never.
    #[schema(required = true)]
    pub found_moving: Option<crate::table_rest::FoundMoving>,
    /// The controller's command language (`--table-dialect`): `station` or
    /// `acutrol3000`.
    #[schema(value_type = String, example = "station")]
    pub dialect: &'static str,
    /// Acutrol3000 only: the interlock of axes 1, 2, 3 (`:INT? n`; null until read).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub interlocks: Option<Vec<Option<table_driver::table::acl::Interlock>>>,
    /// Acutrol3000 only: the controller's factory ceilings of axes 1, 2, 3
    /// (`:LIM:ABS? n`, read at connect; null until read).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub limits: Option<Vec<Option<table_driver::table::acl::AxisLimits>>>,
}

/// One controller axis as last read (null until the controller answered).
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct AxisView {
    /// 1..3.
    pub axis: u8,
    /// The controller angle to 0.001° (the in-position tolerance), in one convention
    /// per axis, after the rounding: [0, 360) for the continuous axis (wired as outer),
    /// (−180, 180] for the limited ones, as `POS?` reports them (table-protocol.md).
    /// 359.9996° is 0.000°, never 360.000°.
    #[schema(required = true)]
    pub angle_deg: Option<f64>,
    #[schema(required = true)]
    pub rate_dps: Option<f64>,
    /// The status byte (table-protocol.md).
    #[schema(required = true)]
    pub status: Option<u8>,
    #[schema(required = true)]
    pub mode: Option<Mode>,
    #[schema(required = true)]
    pub enabled: Option<bool>,
    #[schema(required = true)]
    pub in_position: Option<bool>,
    /// The controller's at-rate bit while the axis turns (never at 0 °/s: an axis
    /// stopped in rate mode is not "at rate").
    #[schema(required = true)]
    pub at_rate: Option<bool>,
    #[schema(required = true)]
    pub moving: Option<bool>,
    #[schema(required = true)]
    pub fault: Option<bool>,
}

#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct ImuView {
    /// `sim` or `serial:PATH[?baud=N]`.
    pub spec: String,
    pub connected: bool,
    /// Why the IMU stream is not delivering (disconnected, silent, rejected frames);
    /// null while it is.
    #[schema(required = true)]
    pub error: Option<String>,
    pub format: ImuFormat,
    /// The sample clock, Hz.
    pub rate_hz: f64,
    pub gyro: GyroWords,
    /// Index of the newest sample seen; null before the first.
    #[schema(required = true)]
    pub last_index: Option<u64>,
    /// The newest sample; null before the first.
    #[schema(required = true)]
    pub live: Option<LiveView>,
    pub counters: ImuCountersSnapshot,
}

/// A controller angle to 0.001°, wrapped after the rounding into [0, 360) (the
/// continuous axis) or (−180, 180] (a limited one).
pub fn shown_angle(deg: f64, continuous: bool) -> f64 {
    let r = (deg * 1000.0).round() / 1000.0;
    let w = if continuous {
        r.rem_euclid(360.0)
    } else {
        let w = (r + 180.0).rem_euclid(360.0) - 180.0;
        if w == -180.0 { 180.0 } else { w }
    };
    // rem_euclid of a value just below a multiple can give the modulus itself, and the
    // subtraction above may leave 1e-13 digits: round again, 0.0 for −0.0.
    let w = (w * 1000.0).round() / 1000.0;
    if continuous && w >= 360.0 {
        0.0
    } else {
        w + 0.0
    }
}

impl AxisView {
    /// Controller axis `axis` (1..3) from the table client's last values.
    fn new(axis: u8, a: &AxisSnapshot, continuous: bool) -> AxisView {
        let st = a.status;
        let turning = a
            .rate_dps
            .is_some_and(|r| r.abs() >= crate::table_rest::MOVING_DPS);
        AxisView {
            axis,
            angle_deg: a.angle_deg.map(|d| shown_angle(d, continuous)),
            rate_dps: a.rate_dps,
            status: st.map(|s| s.bits()),
            mode: a.mode,
            enabled: st.map(|s| s.enabled()),
            in_position: st.map(|s| s.in_position()),
            at_rate: st.map(|s| s.at_rate() && turning),
            moving: st.map(|s| s.moving()),
            fault: st.map(|s| s.fault()),
        }
    }
}

impl StationView {
    /// The body for the devices as read, the active run and the station's settings.
    pub fn new(
        devices: DevicesStatus,
        active_run: Option<i64>,
        geometry: calib_solver::TableGeometry,
        park_deg: [f64; 3],
        database: DatabaseView,
    ) -> StationView {
        let DevicesStatus {
            simulated,
            table_spec,
            table_connected,
            table,
            imu_spec,
            imu_config,
            imu_error,
            live,
            counters,
        } = devices;
        StationView {
            simulated,
            database,
            active_run: active_run.map(|id| id.to_string()),
            table: TableView {
                spec: table_spec,
                connected: table_connected,
                identity: table.identity.as_ref().map(|i| i.to_string()),
                error: table.last_error,
                axes: (1..)
                    .zip(&table.axes)
                    .map(|(n, a)| AxisView::new(n, a, n == geometry.outer.controller_axis))
                    .collect(),
                park_deg,
                found_moving: None,
                dialect: table.dialect.name(),
                interlocks: table
                    .dialect
                    .is_acutrol()
                    .then(|| table.interlocks.to_vec()),
                limits: table.dialect.is_acutrol().then(|| table.limits.to_vec()),
            },
            imu: ImuView {
                spec: imu_spec,
                connected: !counters.disconnected,
                error: imu_error,
                format: imu_config.format,
                rate_hz: imu_config.rate_hz,
                gyro: imu_config.gyro,
                last_index: live.map(|l| l.index),
                live,
                counters,
            },
            geometry,
        }
    }

    /// The station's view now (the table's axes queried first, see [`Devices::status`](crate::devices::Devices::status)).
    pub async fn read(state: &AppState) -> StationView {
        let active = state.runs.active_id().await;
        let devices = state.devices.status().await;
        let (engine, unreachable) = state.store.reachability();
        let error = unreachable.or_else(|| state.writer.check_file().err());
        let database = DatabaseView {
            engine,
            url: crate::storage::postgres::redacted(&state.config.db),
            reachable: error.is_none(),
            error,
        };
        let mut view = StationView::new(
            devices,
            active,
            state.config.geometry(),
            state.config.park_deg.0,
            database,
        );
        view.table.found_moving = state.table_rest.last();
        view
    }
}

#[cfg(test)]
mod tests {
    use super::shown_angle;

    #[test]
    fn angles_are_shown_in_one_convention_per_axis_after_rounding() {
        for (deg, want) in [
            (359.9996, 0.0),
            (360.0, 0.0),
            (-0.0002, 0.0),
            (-0.4, 359.6),
            (359.9994, 359.999),
            (720.25, 0.25),
            (12.3456789, 12.346),
        ] {
            assert_eq!(shown_angle(deg, true), want, "continuous {deg}");
        }
        for (deg, want) in [
            (-179.9996, 180.0),
            (180.0, 180.0),
            (-180.0, 180.0),
            (-179.9994, -179.999),
            (190.0, -170.0),
            (-0.0001, 0.0),
            (45.0, 45.0),
        ] {
            assert_eq!(shown_angle(deg, false), want, "limited {deg}");
        }
    }
}
