//! Overlapping Allan deviation of a sensor channel at rest (IEEE Std 952 / 1293) on the
//! sample clock, with a confidence band per τ, and a weighted fit of the noise model.
//!
//! Convention (service-contract.md "Planning for the IMU at hand", the one of the
//! station's `--noise-*` flags and of [`crate::predict::NoiseModel`]):
//! σ²(τ) = N²/τ + B² + K²·τ/3 — white noise of density N has ADEV N/√τ, a bias random
//! walk K has K·√(τ/3), and B is the **flat floor** of the ADEV itself. IEEE Std 952's
//! bias-instability coefficient is the floor divided by √(2 ln 2/π) ≈ 0.664; it is
//! given as [`FittedNoise::bias_instability_ieee952`] for comparison, but `B` here (and
//! in the REST body) is the floor.
//!
//! Streaming: samples are averaged into base blocks of `block_samples` samples as they
//! arrive (an hour at 1000 Hz with blocks of 14 samples keeps 257 k numbers per channel),
//! so τ runs over octaves from one block: τ = 2^j·τ0. Lost samples (gaps of the index)
//! are counted; a block with no sample at all takes the previous block's mean.
//!
//! Confidence band: the equivalent degrees of freedom of the overlapping estimator
//! (Howe, Allan & Barnes 1981, as tabulated in NIST SP 1065 §5.3.3) for the noise type
//! that dominates at that τ under the fitted model, and the χ² interval at 68.3 %
//! (one standard deviation), χ² quantiles by the Wilson–Hilferty approximation
//! (within 1 % for ν ≥ 1 at these levels).
//!
//! Fit: weighted least squares of σ̂²(τ) on (1/τ, 1, τ/3), weights edf/(2σ⁴_model)
//! (the variance of an Allan variance estimate with edf degrees of freedom), iterated
//! three times with the weights and edf from the previous fit; the non-negative solution
//! of least χ² over the subsets of terms. The parameter covariance is scaled by the
//! reduced χ² when above 1, and a parameter's variance is at least what its best single
//! τ gives it (the octaves of one record are correlated: the fit alone, treating them as
//! independent, would claim too much for the bias walk). A figure's standard
//! uncertainty is half the width of √ of its parameter's ±1σ interval (the delta method
//! when well resolved, an honest bound when the term is barely seen).

use serde::{Deserialize, Serialize};

/// Averages one channel into base blocks on the sample clock.
#[derive(Debug, Clone)]
pub struct AllanAccumulator {
    rate_hz: f64,
    block_samples: u64,
    first_index: Option<u64>,
    /// Block being filled: its number, sum and count.
    current: u64,
    sum: f64,
    count: u64,
    blocks: Vec<f64>,
    samples: u64,
    lost: u64,
    last_index: Option<u64>,
    empty_blocks: u64,
}

/// Base block length for a recording of `duration_s` at `rate_hz`: at most 2^18 blocks.
pub fn block_samples_for(duration_s: f64, rate_hz: f64) -> u64 {
    let n = (duration_s * rate_hz).max(1.0);
    ((n / f64::from(1u32 << 18)).ceil() as u64).max(1)
}

impl AllanAccumulator {
    /// `block_samples` ≥ 1 samples per base block (see [`block_samples_for`]).
    pub fn new(rate_hz: f64, block_samples: u64) -> Self {
        Self {
            rate_hz,
            block_samples: block_samples.max(1),
            first_index: None,
            current: 0,
            sum: 0.0,
            count: 0,
            blocks: Vec::new(),
            samples: 0,
            lost: 0,
            last_index: None,
            empty_blocks: 0,
        }
    }

    /// Adds the sample of index `index` (increasing; gaps are lost samples).
    pub fn push(&mut self, index: u64, value: f64) {
        let first = *self.first_index.get_or_insert(index);
        if let Some(last) = self.last_index {
            if index <= last {
                return;
            }
            self.lost += index - last - 1;
        }
        self.last_index = Some(index);
        let block = (index - first) / self.block_samples;
        while self.current < block {
            self.close_block();
        }
        self.sum += value;
        self.count += 1;
        self.samples += 1;
    }

    fn close_block(&mut self) {
        let mean = if self.count > 0 {
            self.sum / self.count as f64
        } else {
            self.empty_blocks += 1;
            self.blocks.last().copied().unwrap_or(0.0)
        };
        self.blocks.push(mean);
        self.current += 1;
        self.sum = 0.0;
        self.count = 0;
    }

    pub fn samples(&self) -> u64 {
        self.samples
    }

    pub fn lost(&self) -> u64 {
        self.lost
    }

    /// Base averaging time τ0, s.
    pub fn tau0_s(&self) -> f64 {
        self.block_samples as f64 / self.rate_hz
    }

    /// Overlapping ADEV at octave τ (the last, partial block is left out) and the fit.
    pub fn finish(&self) -> Result<AllanAnalysis, AllanError> {
        let mut blocks = self.blocks.clone();
        if self.count == self.block_samples {
            blocks.push(self.sum / self.count as f64);
        }
        analyse(&blocks, self.tau0_s())
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AllanError {
    #[error("too short for an Allan deviation: {blocks} base blocks, at least 16 are needed")]
    TooShort { blocks: usize },
}

/// One τ of the overlapping Allan deviation with its 68.3 % confidence band.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AllanPoint {
    pub tau_s: f64,
    /// Overlapping Allan deviation, in the channel's unit.
    pub adev: f64,
    /// Lower and upper 68.3 % confidence limits of the deviation.
    pub adev_low: f64,
    pub adev_high: f64,
    /// Equivalent degrees of freedom of the variance estimate.
    pub edf: f64,
}

/// A fitted figure and its standard uncertainty.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Figure {
    pub value: f64,
    pub u: f64,
}

/// The fitted noise model, in the channel's unit u: N (u·√s = u/√Hz), B (u), K (u/√s).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FittedNoise {
    pub white: Figure,
    /// The ADEV floor (the contract's B).
    pub bias_instability: Figure,
    pub bias_walk: Figure,
    /// Reduced χ² of the fit (≈1 when the model describes the data).
    pub reduced_chi2: f64,
}

impl FittedNoise {
    /// IEEE Std 952's bias-instability coefficient: the floor / √(2 ln 2/π) (≈ /0.664).
    pub fn bias_instability_ieee952(&self) -> f64 {
        self.bias_instability.value / FLICKER_FLOOR
    }

    /// The model's Allan deviation at τ.
    pub fn adev(&self, tau_s: f64) -> f64 {
        model_avar(
            [
                self.white.value.powi(2),
                self.bias_instability.value.powi(2),
                self.bias_walk.value.powi(2),
            ],
            tau_s,
        )
        .sqrt()
    }
}

/// √(2 ln 2 / π): ADEV floor of flicker noise of IEEE 952 coefficient B.
pub const FLICKER_FLOOR: f64 = 0.664_282_4;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AllanAnalysis {
    pub tau0_s: f64,
    pub points: Vec<AllanPoint>,
    pub fit: FittedNoise,
}

fn model_avar(p: [f64; 3], tau: f64) -> f64 {
    p[0] / tau + p[1] + p[2] * tau / 3.0
}

/// Overlapping Allan variance of frequency data `y` (block means, spacing τ0) at
/// averaging factor m: σ² = Σ (x_{i+2m} − 2x_{i+m} + x_i)² / (2 m²τ0² (N − 2m)),
/// x the phase (cumulative sum of y·τ0), N = y.len() + 1 phase points.
fn overlapping_avar(x: &[f64], m: usize, tau0: f64) -> f64 {
    let n = x.len();
    let terms = n - 2 * m;
    let s: f64 = (0..terms)
        .map(|i| {
            let d = x[i + 2 * m] - 2.0 * x[i + m] + x[i];
            d * d
        })
        .sum();
    s / (2.0 * (m as f64 * tau0).powi(2) * terms as f64)
}

/// Noise type dominating at τ: white FM, flicker FM or random-walk FM.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Dominant {
    White,
    Flicker,
    RandomWalk,
}

/// EDF of the overlapping Allan variance (NIST SP 1065, Table 5 "simple" formulas),
/// N phase points, averaging factor m.
fn edf(kind: Dominant, n_phase: usize, m: usize) -> f64 {
    let n = n_phase as f64;
    let m = m as f64;
    let v = match kind {
        Dominant::White => {
            (3.0 * (n - 1.0) / (2.0 * m) - 2.0 * (n - 2.0) / n) * 4.0 * m * m / (4.0 * m * m + 5.0)
        }
        Dominant::Flicker => {
            if m == 1.0 {
                2.0 * (n - 2.0).powi(2) / (2.3 * n - 4.9)
            } else {
                5.0 * n * n / (4.0 * m * (n + 3.0 * m))
            }
        }
        Dominant::RandomWalk => {
            (n - 2.0) / m * ((n - 1.0).powi(2) - 3.0 * m * (n - 1.0) + 4.0 * m * m)
                / (n - 3.0).powi(2)
        }
    };
    v.max(1.0)
}

/// χ² quantile at standard-normal deviate z (Wilson–Hilferty).
fn chi2_quantile(nu: f64, z: f64) -> f64 {
    let a = 2.0 / (9.0 * nu);
    (nu * (1.0 - a + z * a.sqrt()).powi(3)).max(1e-12 * nu)
}

/// Allan deviation at octave τ of base block means `y` (spacing `tau0_s`) and the fit.
pub fn analyse(y: &[f64], tau0_s: f64) -> Result<AllanAnalysis, AllanError> {
    if y.len() < 16 {
        return Err(AllanError::TooShort { blocks: y.len() });
    }
    let mut x = Vec::with_capacity(y.len() + 1);
    x.push(0.0);
    let mut acc = 0.0;
    for v in y {
        acc += v * tau0_s;
        x.push(acc);
    }
    let n_phase = x.len();
    // Octaves while at least 3τ of data remain (N − 2m ≥ m): the longest τ still has
    // an edf of about 1 for a random walk.
    let mut ms = Vec::new();
    let mut m = 1usize;
    while 3 * m < n_phase {
        ms.push(m);
        m *= 2;
    }
    let avar: Vec<(f64, f64, usize)> = ms
        .iter()
        .map(|&m| (m as f64 * tau0_s, overlapping_avar(&x, m, tau0_s), m))
        .collect();
    // Fit, iterated: edf from the dominant type of the previous model.
    let mut params = [avar[0].1 * avar[0].0, 0.0, 0.0];
    let mut fit = None;
    for _ in 0..4 {
        let rows: Vec<(f64, f64, f64)> = avar
            .iter()
            .map(|&(tau, s2, m)| {
                let model = model_avar(params, tau)
                    .max(s2 * 1e-6)
                    .max(f64::MIN_POSITIVE);
                let e = edf(dominant(params, tau), n_phase, m);
                // var(σ̂²) = 2σ⁴/edf, with the model's σ² (unbiased weights).
                (tau, s2, e / (2.0 * model * model))
            })
            .collect();
        let f = fit_nonnegative(&rows);
        params = f.0;
        fit = Some(f);
    }
    let (params, cov, chi2, dof) = fit.expect("fit iterated");
    let scale = if dof > 0 {
        (chi2 / dof as f64).max(1.0)
    } else {
        1.0
    };
    // The octaves of one record are strongly correlated (the long-τ ones all see the
    // same slow wander), so the fit's covariance, which treats them as independent, is
    // optimistic. A parameter is never stated better known than its best single τ
    // gives it: var(p_j) ≥ min_τ var(σ̂²(τ)) / basis_j(τ)², var(σ̂²) = 2σ⁴/edf.
    let single: Vec<f64> = (0..3)
        .map(|j| {
            avar.iter()
                .map(|&(tau, _, m)| {
                    let model = model_avar(params, tau).max(f64::MIN_POSITIVE);
                    let e = edf(dominant(params, tau), n_phase, m);
                    let b = [1.0 / tau, 1.0, tau / 3.0][j];
                    2.0 * model * model / e / (b * b)
                })
                .fold(f64::INFINITY, f64::min)
        })
        .collect();
    let figure = |j: usize| {
        let p = params[j];
        let u = (cov[j][j] * scale).max(single[j]).max(0.0).sqrt();
        Figure {
            value: p.sqrt(),
            u: 0.5 * ((p + u).sqrt() - (p - u).max(0.0).sqrt()),
        }
    };
    let points = avar
        .iter()
        .map(|&(tau, s2, m)| {
            let e = edf(dominant(params, tau), n_phase, m);
            AllanPoint {
                tau_s: tau,
                adev: s2.sqrt(),
                adev_low: (s2 * e / chi2_quantile(e, 1.0)).sqrt(),
                adev_high: (s2 * e / chi2_quantile(e, -1.0)).sqrt(),
                edf: e,
            }
        })
        .collect();
    Ok(AllanAnalysis {
        tau0_s,
        points,
        fit: FittedNoise {
            white: figure(0),
            bias_instability: figure(1),
            bias_walk: figure(2),
            reduced_chi2: if dof > 0 { chi2 / dof as f64 } else { 0.0 },
        },
    })
}

fn dominant(p: [f64; 3], tau: f64) -> Dominant {
    let terms = [p[0] / tau, p[1], p[2] * tau / 3.0];
    if terms[2] >= terms[0] && terms[2] >= terms[1] {
        Dominant::RandomWalk
    } else if terms[1] >= terms[0] {
        Dominant::Flicker
    } else {
        Dominant::White
    }
}

type Fit = ([f64; 3], [[f64; 3]; 3], f64, usize);

/// Non-negative weighted least squares of s² ≈ a/τ + b + c·τ/3 over `rows` (τ, s², w):
/// the subset of free terms with all-non-negative solution and least χ².
fn fit_nonnegative(rows: &[(f64, f64, f64)]) -> Fit {
    let basis = |tau: f64| [1.0 / tau, 1.0, tau / 3.0];
    let mut best: Option<Fit> = None;
    for mask in 1u8..8 {
        let idx: Vec<usize> = (0..3).filter(|j| mask & (1 << j) != 0).collect();
        let k = idx.len();
        if rows.len() < k {
            continue;
        }
        let mut ata = nalgebra::DMatrix::<f64>::zeros(k, k);
        let mut atb = nalgebra::DVector::<f64>::zeros(k);
        for &(tau, s2, w) in rows {
            let b = basis(tau);
            for (r, &jr) in idx.iter().enumerate() {
                atb[r] += w * b[jr] * s2;
                for (c, &jc) in idx.iter().enumerate() {
                    ata[(r, c)] += w * b[jr] * b[jc];
                }
            }
        }
        let Some(inv) = ata.clone().try_inverse() else {
            continue;
        };
        let sol = &inv * &atb;
        if sol.iter().any(|v| *v < 0.0) {
            continue;
        }
        let mut p = [0.0; 3];
        let mut cov = [[0.0; 3]; 3];
        for (r, &jr) in idx.iter().enumerate() {
            p[jr] = sol[r];
            for (c, &jc) in idx.iter().enumerate() {
                cov[jr][jc] = inv[(r, c)];
            }
        }
        let chi2: f64 = rows
            .iter()
            .map(|&(tau, s2, w)| w * (s2 - model_avar(p, tau)).powi(2))
            .sum();
        let dof = rows.len().saturating_sub(k);
        if best.as_ref().is_none_or(|b| chi2 < b.2) {
            best = Some((p, cov, chi2, dof));
        }
    }
    let mut best = best.unwrap_or(([0.0; 3], [[0.0; 3]; 3], 0.0, 0));
    // Terms fitted as 0 get the variance the full design gives them (a bound).
    if best.0.contains(&0.0) {
        let mut ata = nalgebra::Matrix3::<f64>::zeros();
        for &(tau, _, w) in rows {
            let b = nalgebra::Vector3::from(basis(tau));
            ata += w * b * b.transpose();
        }
        if let Some(inv) = ata.try_inverse() {
            for j in 0..3 {
                if best.0[j] == 0.0 {
                    best.1[j][j] = inv[(j, j)];
                }
            }
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand::rngs::StdRng;
    use rand_distr::{Distribution, StandardNormal};

    /// White noise of density n (u/√Hz) plus a random walk of k (u/√s) at `rate_hz`.
    fn synthetic(n: f64, k: f64, rate_hz: f64, seconds: f64, seed: u64) -> AllanAccumulator {
        let mut rng = StdRng::seed_from_u64(seed);
        let samples = (seconds * rate_hz) as u64;
        let mut acc = AllanAccumulator::new(rate_hz, block_samples_for(seconds, rate_hz));
        let mut bias = 0.0;
        let dt = 1.0 / rate_hz;
        for i in 0..samples {
            let w: f64 = StandardNormal.sample(&mut rng);
            let r: f64 = StandardNormal.sample(&mut rng);
            acc.push(i, 3.0 + bias + n * rate_hz.sqrt() * w);
            bias += k * dt.sqrt() * r;
        }
        acc
    }

    #[test]
    fn recovers_white_noise_and_bias_walk_within_its_uncertainty() {
        // The unit: 35 µg/√Hz, 2 µg/√s; half an hour at 100 Hz per seed, 24
        // seeds. Each estimate is within ±20 % (N) and a factor 2.5 (K) of the truth,
        // and the stated standard uncertainties describe the scatter: |error| ≤ 2u for
        // at least 85 % of the seeds and an RMS of error/u between 0.5 and 1.6.
        let (n_true, k_true) = (35.0, 2.0);
        let (mut zn, mut zk) = (Vec::new(), Vec::new());
        for seed in 1..=24 {
            let f = synthetic(n_true, k_true, 100.0, 1800.0, seed)
                .finish()
                .unwrap()
                .fit;
            eprintln!(
                "seed {seed}: N = {:.2} ± {:.2}, K = {:.3} ± {:.3}, B = {:.2} ± {:.2}, χ²/ν = {:.2}",
                f.white.value,
                f.white.u,
                f.bias_walk.value,
                f.bias_walk.u,
                f.bias_instability.value,
                f.bias_instability.u,
                f.reduced_chi2
            );
            assert!((f.white.value / n_true - 1.0).abs() <= 0.2, "{f:?}");
            assert!(
                f.bias_walk.value > k_true / 2.5 && f.bias_walk.value < k_true * 2.5,
                "{f:?}"
            );
            assert!(f.white.u > 0.0 && f.bias_walk.u > 0.0);
            zn.push((f.white.value - n_true) / f.white.u);
            zk.push((f.bias_walk.value - k_true) / f.bias_walk.u);
        }
        for (what, z) in [("N", &zn), ("K", &zk)] {
            let inside = z.iter().filter(|z| z.abs() <= 2.0).count();
            let rms = (z.iter().map(|z| z * z).sum::<f64>() / z.len() as f64).sqrt();
            eprintln!(
                "{what}: {inside}/{} within 2u, RMS error/u {rms:.2}",
                z.len()
            );
            assert!(
                inside * 100 >= 85 * z.len(),
                "{what}: {inside}/{} within 2u",
                z.len()
            );
            assert!((0.5..=1.6).contains(&rms), "{what}: RMS error/u {rms:.2}");
        }
    }

    #[test]
    fn white_noise_alone_has_slope_minus_half_and_a_band_that_holds_it() {
        let a = synthetic(100.0, 0.0, 1000.0, 200.0, 7).finish().unwrap();
        let mut inside = 0;
        for p in &a.points {
            let truth = 100.0 / p.tau_s.sqrt();
            assert!(p.adev_low < p.adev && p.adev < p.adev_high, "{p:?}");
            if p.adev_low <= truth && truth <= p.adev_high {
                inside += 1;
            }
        }
        // A 68 % band holds the truth at most octaves.
        assert!(inside * 2 >= a.points.len(), "{inside}/{}", a.points.len());
        assert!(
            (a.fit.white.value / 100.0 - 1.0).abs() < 0.05,
            "{:?}",
            a.fit
        );
        // No random walk in the data: the fitted one is consistent with none.
        assert!(
            a.fit.bias_walk.value <= 2.0 * a.fit.bias_walk.u,
            "{:?}",
            a.fit
        );
    }

    #[test]
    fn octave_taus_from_the_base_block_and_lost_samples_counted() {
        let mut acc = AllanAccumulator::new(100.0, 10);
        for i in (0..10_000u64).filter(|i| i % 1000 != 5) {
            acc.push(i, (i % 7) as f64);
        }
        assert_eq!(acc.lost(), 10);
        let a = acc.finish().unwrap();
        assert!((a.tau0_s - 0.1).abs() < 1e-12);
        for w in a.points.windows(2) {
            assert!((w[1].tau_s / w[0].tau_s - 2.0).abs() < 1e-12);
        }
        assert!(
            AllanAccumulator::new(100.0, 10).finish().is_err(),
            "empty is an error"
        );
    }
}
