//! Whether the table has settled, by the gyro (calibration-method.md "The procedure":
//! settle before every window): 10 ms block means of the rate magnitude against the
//! rate expected (0 at rest, ω in rotation).

use table_driver::imu::Sample;

/// Watches 10 ms block means of the gyro magnitude for motion other than expected.
pub(super) struct MotionDetector {
    expected_radps: f64,
    tolerance_radps: f64,
    block: u64,
    n: u64,
    sum: [f64; 3],
    /// The last block's mean rate magnitude, rad/s.
    pub last_mean_radps: f64,
    /// Whether any gyro word of the current block was non-zero.
    any_gyro: bool,
}

impl MotionDetector {
    pub fn new(expected_radps: f64, rate_hz: f64) -> Self {
        MotionDetector {
            expected_radps: expected_radps.abs(),
            // Earth rate, gyro bias and scale errors stay well inside this; a move at
            // the positioning speed or a rate still ramping does not.
            tolerance_radps: 0.02 + 0.005 * expected_radps.abs(),
            block: ((rate_hz / 100.0).round() as u64).max(1),
            n: 0,
            sum: [0.0; 3],
            last_mean_radps: 0.0,
            any_gyro: false,
        }
    }

    /// Adds a sample; at the end of a block that shows unexpected motion, returns the
    /// block's last index.
    pub fn push(&mut self, s: &Sample) -> Option<u64> {
        for c in 0..3 {
            self.sum[c] += s.gyro_radps[c];
            self.any_gyro |= s.gyro_radps[c] != 0.0;
        }
        self.n += 1;
        if self.n < self.block {
            return None;
        }
        let n = self.n as f64;
        let mean = self.sum.map(|v| v / n);
        self.n = 0;
        self.sum = [0.0; 3];
        self.last_mean_radps = mean.iter().map(|v| v * v).sum::<f64>().sqrt();
        // A unit whose gyro words are all exactly zero has no gyro output (a real gyro
        // is never exactly 0 on three axes): then the settle time alone applies.
        let blind = !std::mem::take(&mut self.any_gyro);
        (!blind && (self.last_mean_radps - self.expected_radps).abs() > self.tolerance_radps)
            .then_some(s.index)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(index: u64, gyro_radps: [f64; 3]) -> Sample {
        Sample {
            index,
            accel_mps2: [0.0, 9.8, 0.0],
            gyro_radps,
            temperature_c: 25.0,
        }
    }

    fn blocks(det: &mut MotionDetector, gyro: [f64; 3], n: u64) -> Vec<u64> {
        (0..n).filter_map(|i| det.push(&sample(i, gyro))).collect()
    }

    #[test]
    fn motion_detector_sees_unexpected_motion_only() {
        // At rest: Earth rate and bias are not motion; a move at 5 °/s is.
        let mut det = MotionDetector::new(0.0, 1000.0);
        assert!(blocks(&mut det, [7e-5, 2e-5, -1e-5], 100).is_empty());
        assert_eq!(blocks(&mut det, [0.0, 0.09, 0.0], 20), vec![9, 19]);
        // Spinning at 90 °/s: the rate itself is expected; a rate still ramping is not.
        let w = 90f64.to_radians();
        let mut det = MotionDetector::new(w, 1000.0);
        assert!(blocks(&mut det, [0.0, w * (1.0 + 5e-4), 0.0], 100).is_empty());
        assert_eq!(blocks(&mut det, [0.0, 0.8 * w, 0.0], 10), vec![9]);
    }

    #[test]
    fn motion_detector_ignores_a_unit_without_gyro_output() {
        let mut det = MotionDetector::new(90f64.to_radians(), 1000.0);
        assert!(blocks(&mut det, [0.0; 3], 100).is_empty());
    }
}
