//! The simulated table + IMU: same bytes as the hardware, known truth.

pub mod kinematics;
