//! Streaming accumulators fed one sample at a time (nothing stores samples).
//!
//! Sums are kept around the window's first sample (shifted sums: Σw·(x−x₀), Σw·(x−x₀)²),
//! which is exact in the mean and numerically sound for the variance over millions of
//! samples because x − x₀ is small. Each sample with index i stands for the interval
//! [i, i+1) of the sample clock; a window boundary that falls inside it splits its weight,
//! so a rotation window is exactly `revolutions · rate_hz · 360 / rate_dps` samples long
//! whatever the rates. Lost samples are missing indices: they shift nothing and are counted.

use serde::{Deserialize, Serialize};

/// Weighted shifted sums for three channels.
#[derive(Debug, Clone, Copy)]
struct Sums {
    offset: [f64; 3],
    w: f64,
    s1: [f64; 3],
    s2: [f64; 3],
}

impl Sums {
    const EMPTY: Self = Self {
        offset: [0.0; 3],
        w: 0.0,
        s1: [0.0; 3],
        s2: [0.0; 3],
    };

    #[inline(always)]
    fn add(&mut self, w: f64, x: &[f64; 3]) {
        if self.w == 0.0 && self.s1 == [0.0; 3] {
            self.offset = *x;
        }
        self.w += w;
        for ((s1, s2), (x, o)) in self
            .s1
            .iter_mut()
            .zip(&mut self.s2)
            .zip(x.iter().zip(&self.offset))
        {
            let d = x - o;
            *s1 += w * d;
            *s2 += w * d * d;
        }
    }

    fn mean(&self) -> [f64; 3] {
        std::array::from_fn(|c| self.offset[c] + self.s1[c] / self.w)
    }

    /// Weighted variance of the samples, with weights counted as samples (n − 1 divisor).
    fn var(&self) -> [f64; 3] {
        std::array::from_fn(|c| {
            if self.w <= 1.0 {
                return 0.0;
            }
            let m = self.s1[c] / self.w;
            ((self.s2[c] - self.w * m * m) / (self.w - 1.0)).max(0.0)
        })
    }
}

/// Misuse of an accumulator or the rotation gate. Finishing a window early is an error:
/// a partial window would silently bias the answer.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GatingError {
    #[error("sample {index} precedes the window starting at sample {start}")]
    BeforeWindow { index: u64, start: u64 },
    #[error("sample {index} is not after the previous sample {previous}")]
    OutOfOrder { index: u64, previous: u64 },
    #[error("window needs samples up to index {needed}, last seen {seen:?}: finished early")]
    Incomplete { needed: u64, seen: Option<u64> },
    #[error("window received no samples (all {expected} lost)")]
    Empty { expected: u64 },
    #[error("revolution {revolution} received no samples")]
    EmptyRevolution { revolution: u32 },
    #[error("invalid window: {0}")]
    Invalid(&'static str),
}

/// What a push did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Push {
    /// The sample was used; more are needed.
    Accepted,
    /// The window is complete (this sample was its last, or lies beyond it and was not
    /// used): call `finish`.
    Done,
}

/// Statistics of one static azimuth window.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct StaticStats {
    pub first_index: u64,
    pub last_index: u64,
    pub rate_hz: f64,
    /// Samples received and lost (expected − received) in the window.
    pub count: u64,
    pub lost: u64,
    pub mean_mps2: [f64; 3],
    /// Sample variance of each channel, (m/s²)².
    pub var_mps2: [f64; 3],
    /// Gyro means over the same samples, rad/s (null when fed accelerometers only, as
    /// by a station before the error model, so stored steps stay readable).
    #[serde(default)]
    pub gyro_mean_radps: Option<[f64; 3]>,
    /// Sample variance of each gyro channel, (rad/s)².
    #[serde(default)]
    pub gyro_var_radps2: Option<[f64; 3]>,
}

/// Accumulates one static azimuth window of `samples` indices starting at `first_index`
/// (use [`crate::plan::window_samples`] for the count).
#[derive(Debug, Clone)]
pub struct StaticAccumulator {
    first: u64,
    last: u64,
    rate_hz: f64,
    previous: Option<u64>,
    count: u64,
    sums: Sums,
    /// Gyro sums; `gyro_count` samples fed with a gyro (all or none for a usable mean).
    gyro: Sums,
    gyro_count: u64,
}

impl StaticAccumulator {
    pub fn new(first_index: u64, samples: u64, rate_hz: f64) -> Result<Self, GatingError> {
        if samples == 0 {
            return Err(GatingError::Invalid(
                "a static window needs at least one sample",
            ));
        }
        if !(rate_hz.is_finite() && rate_hz > 0.0) {
            return Err(GatingError::Invalid("rate_hz must be > 0"));
        }
        Ok(Self {
            first: first_index,
            last: first_index + samples - 1,
            rate_hz,
            previous: None,
            count: 0,
            sums: Sums::EMPTY,
            gyro: Sums::EMPTY,
            gyro_count: 0,
        })
    }

    /// Last sample index the window needs.
    pub fn last_index(&self) -> u64 {
        self.last
    }

    /// Accelerometers only (the lever arms alone).
    #[inline]
    pub fn push(&mut self, index: u64, accel_mps2: &[f64; 3]) -> Result<Push, GatingError> {
        self.push_with(index, accel_mps2, None)
    }

    /// Accelerometers and gyros (the error model needs the gyro means too).
    #[inline]
    pub fn push_imu(
        &mut self,
        index: u64,
        accel_mps2: &[f64; 3],
        gyro_radps: &[f64; 3],
    ) -> Result<Push, GatingError> {
        self.push_with(index, accel_mps2, Some(gyro_radps))
    }

    #[inline]
    fn push_with(
        &mut self,
        index: u64,
        accel_mps2: &[f64; 3],
        gyro_radps: Option<&[f64; 3]>,
    ) -> Result<Push, GatingError> {
        if let Some(p) = self.previous
            && index <= p
        {
            return Err(GatingError::OutOfOrder { index, previous: p });
        }
        if index < self.first {
            return Err(GatingError::BeforeWindow {
                index,
                start: self.first,
            });
        }
        self.previous = Some(index);
        if index > self.last {
            return Ok(Push::Done);
        }
        self.count += 1;
        self.sums.add(1.0, accel_mps2);
        if let Some(g) = gyro_radps {
            self.gyro.add(1.0, g);
            self.gyro_count += 1;
        }
        Ok(if index == self.last {
            Push::Done
        } else {
            Push::Accepted
        })
    }

    pub fn is_done(&self) -> bool {
        self.previous.is_some_and(|p| p >= self.last)
    }

    pub fn finish(self) -> Result<StaticStats, GatingError> {
        if !self.is_done() {
            return Err(GatingError::Incomplete {
                needed: self.last,
                seen: self.previous,
            });
        }
        let expected = self.last - self.first + 1;
        if self.count == 0 {
            return Err(GatingError::Empty { expected });
        }
        Ok(StaticStats {
            first_index: self.first,
            last_index: self.last,
            rate_hz: self.rate_hz,
            count: self.count,
            lost: expected - self.count,
            mean_mps2: self.sums.mean(),
            var_mps2: self.sums.var(),
            gyro_mean_radps: (self.gyro_count == self.count).then(|| self.gyro.mean()),
            gyro_var_radps2: (self.gyro_count == self.count).then(|| self.gyro.var()),
        })
    }
}

/// One gated revolution.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct RevolutionStats {
    /// Sample weight received (samples_per_revolution when nothing was lost).
    pub weight: f64,
    /// Sample weight lost in this revolution.
    pub lost_weight: f64,
    pub mean_mps2: [f64; 3],
    pub var_mps2: [f64; 3],
    /// Gyro means over the revolution, rad/s (null when fed accelerometers only).
    #[serde(default)]
    pub gyro_mean_radps: Option<[f64; 3]>,
    /// Sample variance of each gyro channel within the revolution, (rad/s)².
    #[serde(default)]
    pub gyro_var_radps2: Option<[f64; 3]>,
}

/// Statistics of one rotation step: exact whole revolutions on the sample clock.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct RotationStats {
    pub start_index: u64,
    pub last_index: u64,
    pub rate_hz: f64,
    pub rate_dps: f64,
    /// rate_hz · 360 / |rate_dps| (need not be an integer).
    pub samples_per_revolution: f64,
    pub count: u64,
    pub lost: u64,
    pub revolutions: Vec<RevolutionStats>,
}

impl RotationStats {
    /// Weighted mean over all revolutions, per channel.
    pub fn mean_mps2(&self) -> [f64; 3] {
        let w: f64 = self.revolutions.iter().map(|r| r.weight).sum();
        std::array::from_fn(|c| {
            self.revolutions
                .iter()
                .map(|r| r.weight * r.mean_mps2[c])
                .sum::<f64>()
                / w
        })
    }

    pub fn duration_s(&self) -> f64 {
        self.samples_per_revolution * self.revolutions.len() as f64 / self.rate_hz
    }
}

/// Gates a constant-rate rotation into exact whole revolutions. Boundaries lie at
/// start + j·rate_hz·360/|rate_dps| on the sample clock; the caller cannot choose a
/// window length, only where it starts (the first sample after the table is at rate).
#[derive(Debug, Clone)]
pub struct RotationGate {
    start: u64,
    rate_hz: f64,
    rate_dps: f64,
    per_rev: f64,
    n_revs: u32,
    end: f64,
    last: u64,
    previous: Option<u64>,
    count: u64,
    rev: u32,
    next_boundary: f64,
    sums: Vec<Sums>,
    gyro: Vec<Sums>,
    /// Whether every sample came with a gyro.
    all_gyro: bool,
}

impl RotationGate {
    pub fn new(
        start_index: u64,
        rate_hz: f64,
        rate_dps: f64,
        revolutions: u32,
    ) -> Result<Self, GatingError> {
        if !(rate_hz.is_finite() && rate_hz > 0.0) {
            return Err(GatingError::Invalid("rate_hz must be > 0"));
        }
        if !(rate_dps.is_finite() && rate_dps != 0.0) {
            return Err(GatingError::Invalid("rate_dps must be finite and non-zero"));
        }
        if revolutions == 0 {
            return Err(GatingError::Invalid("revolutions must be ≥ 1"));
        }
        let per_rev = rate_hz * 360.0 / rate_dps.abs();
        if per_rev < 4.0 {
            return Err(GatingError::Invalid("fewer than 4 samples per revolution"));
        }
        let end = per_rev * f64::from(revolutions);
        // Cell [i, i+1) overlaps [0, end) for i < end: last index = ceil(end) − 1.
        let last = start_index + (end.ceil() as u64).max(1) - 1;
        Ok(Self {
            start: start_index,
            rate_hz,
            rate_dps,
            per_rev,
            n_revs: revolutions,
            end,
            last,
            previous: None,
            count: 0,
            rev: 0,
            next_boundary: per_rev,
            sums: vec![Sums::EMPTY; revolutions as usize],
            gyro: vec![Sums::EMPTY; revolutions as usize],
            all_gyro: true,
        })
    }

    /// Last sample index the gate needs.
    pub fn last_index(&self) -> u64 {
        self.last
    }

    pub fn samples_per_revolution(&self) -> f64 {
        self.per_rev
    }

    pub fn is_done(&self) -> bool {
        self.previous.is_some_and(|p| p >= self.last)
    }

    /// Accelerometers only (the lever arms alone).
    #[inline]
    pub fn push(&mut self, index: u64, accel_mps2: &[f64; 3]) -> Result<Push, GatingError> {
        self.push_with(index, accel_mps2, None)
    }

    /// Accelerometers and gyros (the error model needs the gyro means too).
    #[inline]
    pub fn push_imu(
        &mut self,
        index: u64,
        accel_mps2: &[f64; 3],
        gyro_radps: &[f64; 3],
    ) -> Result<Push, GatingError> {
        self.push_with(index, accel_mps2, Some(gyro_radps))
    }

    #[inline]
    fn push_with(
        &mut self,
        index: u64,
        accel_mps2: &[f64; 3],
        gyro_radps: Option<&[f64; 3]>,
    ) -> Result<Push, GatingError> {
        if let Some(p) = self.previous
            && index <= p
        {
            return Err(GatingError::OutOfOrder { index, previous: p });
        }
        if index < self.start {
            return Err(GatingError::BeforeWindow {
                index,
                start: self.start,
            });
        }
        self.previous = Some(index);
        if index > self.last {
            return Ok(Push::Done);
        }
        self.count += 1;
        self.all_gyro &= gyro_radps.is_some();
        let pos = (index - self.start) as f64;
        // Skip revolutions wholly before this cell (lost samples).
        while pos >= self.next_boundary && self.rev + 1 < self.n_revs {
            self.rev += 1;
            self.next_boundary = self.per_rev * f64::from(self.rev + 1);
        }
        let cell_end = pos + 1.0;
        if cell_end <= self.next_boundary {
            // Fast path: the whole cell is inside the current revolution.
            self.sums[self.rev as usize].add(1.0, accel_mps2);
            if let Some(g) = gyro_radps {
                self.gyro[self.rev as usize].add(1.0, g);
            }
        } else {
            // Split the cell over the boundaries it crosses (exact windows).
            let mut lo = pos;
            loop {
                let hi = cell_end.min(self.next_boundary).min(self.end);
                if hi > lo {
                    self.sums[self.rev as usize].add(hi - lo, accel_mps2);
                    if let Some(g) = gyro_radps {
                        self.gyro[self.rev as usize].add(hi - lo, g);
                    }
                }
                lo = hi;
                if lo >= cell_end || lo >= self.end || self.rev + 1 >= self.n_revs {
                    break;
                }
                self.rev += 1;
                self.next_boundary = self.per_rev * f64::from(self.rev + 1);
            }
        }
        Ok(if index == self.last {
            Push::Done
        } else {
            Push::Accepted
        })
    }

    pub fn finish(self) -> Result<RotationStats, GatingError> {
        if !self.is_done() {
            return Err(GatingError::Incomplete {
                needed: self.last,
                seen: self.previous,
            });
        }
        let expected = self.last - self.start + 1;
        let mut revolutions = Vec::with_capacity(self.sums.len());
        for (j, (s, g)) in self.sums.iter().zip(&self.gyro).enumerate() {
            if s.w <= 0.0 {
                return Err(GatingError::EmptyRevolution {
                    revolution: j as u32 + 1,
                });
            }
            revolutions.push(RevolutionStats {
                weight: s.w,
                lost_weight: (self.per_rev - s.w).max(0.0),
                mean_mps2: s.mean(),
                var_mps2: s.var(),
                gyro_mean_radps: self.all_gyro.then(|| g.mean()),
                gyro_var_radps2: self.all_gyro.then(|| g.var()),
            });
        }
        Ok(RotationStats {
            start_index: self.start,
            last_index: self.last,
            rate_hz: self.rate_hz,
            rate_dps: self.rate_dps,
            samples_per_revolution: self.per_rev,
            count: self.count,
            lost: expected - self.count,
            revolutions,
        })
    }
}
