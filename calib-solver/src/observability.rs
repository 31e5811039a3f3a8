//! Plan observability before any data exists: for each accelerometer, the rank and
//! condition of its design matrix (rows W_k/ω², one per position), and the blind
//! direction (right singular vector of the smallest singular value) when rank < 3.

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use crate::geometry::{TableGeometry, spin_axis_p, w_vector};
use crate::plan::{ImuLayout, Plan};

/// Singular values below this fraction of the largest count as zero.
pub const RANK_TOLERANCE: f64 = 1e-6;

/// One accelerometer's design quality.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct AccelerometerObservability {
    /// 1-based.
    pub index: usize,
    pub rank: usize,
    /// σ_max / σ_min of the design matrix (∞ when rank-deficient).
    pub condition: f64,
    /// Singular values of the design matrix (rows W_k/ω²), descending.
    pub singular_values: [f64; 3],
    /// Unit directions of ρ0 the plan cannot see (empty when rank 3).
    pub blind_directions: Vec<[f64; 3]>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Observability {
    pub accelerometers: Vec<AccelerometerObservability>,
}

/// A blind spot of one accelerometer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct BlindSpot {
    pub accelerometer: usize,
    pub direction: [f64; 3],
    pub rank: usize,
}

/// The plan cannot observe every accelerometer's lever arm in 3-D.
#[derive(Debug, Clone, PartialEq, thiserror::Error, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[error("{}", self.describe())]
pub struct Unobservable {
    /// Every accelerometer with rank < 3, in order (at least one).
    pub blind: Vec<BlindSpot>,
}

impl Unobservable {
    /// First blind accelerometer (1-based).
    pub fn accelerometer(&self) -> usize {
        self.blind[0].accelerometer
    }

    pub fn direction(&self) -> [f64; 3] {
        self.blind[0].direction
    }

    fn describe(&self) -> String {
        self.blind
            .iter()
            .map(|b| {
                format!(
                    "accelerometer {} cannot observe its lever arm along ({:.3}, {:.3}, {:.3}): plan rank {} < 3",
                    b.accelerometer, b.direction[0], b.direction[1], b.direction[2], b.rank
                )
            })
            .collect::<Vec<_>>()
            .join("; ")
    }
}

/// Sign convention for reported directions: first non-zero component positive.
pub(crate) fn canonical(v: Vector3<f64>) -> [f64; 3] {
    let v = v.normalize();
    let first = (0..3).find(|&i| v[i].abs() > 1e-9).unwrap_or(0);
    let v = if v[first] < 0.0 { -v } else { v };
    // Clean round-off so "0.000" never prints as "-0.000".
    std::array::from_fn(|c| if v[c].abs() < 1e-12 { 0.0 } else { v[c] })
}

/// Normal matrix Σ ŵ ŵᵀ of unit-rate design rows for accelerometer axis `e`.
pub(crate) fn design_rows(plan: &Plan, e: &Vector3<f64>) -> Vec<Vector3<f64>> {
    plan.positions
        .iter()
        .map(|p| {
            w_vector(
                &spin_axis_p(p.beta_deg.to_radians(), p.gamma_deg.to_radians()),
                e,
            )
        })
        .collect()
}

/// Rank, condition and blind directions of a set of design rows.
pub(crate) fn analyse_rows(index: usize, rows: &[Vector3<f64>]) -> AccelerometerObservability {
    let mut n = Matrix3::zeros();
    for w in rows {
        n += w * w.transpose();
    }
    // Singular values of the design matrix are sqrt of the eigenvalues of WᵀW.
    let eig = n.symmetric_eigen();
    let mut order: Vec<usize> = (0..3).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let sv: [f64; 3] = std::array::from_fn(|i| eig.eigenvalues[order[i]].max(0.0).sqrt());
    let tol = RANK_TOLERANCE * sv[0].max(f64::MIN_POSITIVE);
    let rank = sv.iter().filter(|&&s| s > tol).count();
    let blind_directions = order
        .iter()
        .zip(sv)
        .filter(|(_, s)| *s <= tol)
        .map(|(&i, _)| canonical(eig.eigenvectors.column(i).into_owned()))
        .collect();
    AccelerometerObservability {
        index,
        rank,
        condition: if rank == 3 {
            sv[0] / sv[2]
        } else {
            f64::INFINITY
        },
        singular_values: sv,
        blind_directions,
    }
}

/// Per-accelerometer rank and condition of the plan, whatever they are.
pub fn analyse(plan: &Plan, imu: &ImuLayout, _geometry: &TableGeometry) -> Observability {
    // The spin axis in P depends only on the gimbal angles of the plan (not on which
    // controller axis drives them), so the geometry's axis map does not enter here.
    Observability {
        accelerometers: (0..imu.accelerometers.len())
            .map(|i| analyse_rows(i + 1, &design_rows(plan, &imu.axis(i))))
            .collect(),
    }
}

/// Accepts a plan only if every accelerometer has rank 3.
pub fn check(
    plan: &Plan,
    imu: &ImuLayout,
    geometry: &TableGeometry,
) -> Result<Observability, Unobservable> {
    let o = analyse(plan, imu, geometry);
    let blind: Vec<BlindSpot> = o
        .accelerometers
        .iter()
        .filter(|a| a.rank < 3)
        .map(|a| BlindSpot {
            accelerometer: a.index,
            direction: a.blind_directions[0],
            rank: a.rank,
        })
        .collect();
    if blind.is_empty() {
        Ok(o)
    } else {
        Err(Unobservable { blind })
    }
}
