//! Drivers for the station's two serial devices and a simulator that speaks their bytes.
//!
//! - [`table`]: the three-axis table controller (`shared/spec/table-protocol.md`):
//!   line codec, typed commands and replies, and a client task with a cloneable handle.
//! - [`imu`]: the IMU under test (`shared/spec/imu-formats.md`): KVH 1750 Format A and
//!   VectorNav `$VNIMU` decoders, the sample clock, and a reader task.
//! - [`transport`]: where the bytes travel: `serial:PATH?baud=N` or an in-process duplex.
//! - [`sim`]: a simulated table + IMU with known truth, speaking the same bytes.

pub mod imu;
pub mod sim;
pub mod table;
pub mod transport;
