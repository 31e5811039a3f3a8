//! The IMU under test: decoders, the sample clock and the reader task.

/// One decoded IMU sample on the station's sample clock.
///
/// `index` is the sample clock of `imu-formats.md`: it advances by one per frame and,
/// for KVH Format A, by the number of samples lost in a sequence gap; time of a sample
/// is `index / rate_hz`. Gyro words are always converted to rad/s.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Sample {
    pub index: u64,
    pub accel_mps2: [f64; 3],
    pub gyro_radps: [f64; 3],
    pub temperature_c: f64,
}
