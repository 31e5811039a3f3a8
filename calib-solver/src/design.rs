//! The plan designer: for the IMU's measured noise, the layout, the table and the Type B
//! inputs, the plan of least worst expanded uncertainty (over all nine components)
//! whose predicted duration fits a time budget, within the table's rate limit.
//!
//! The objective is [`crate::predict::predict`] itself (white noise through the plan's
//! windows, the bias random walk over the actual window timeline, Type B at the expected
//! arm), so the designer and the prediction shown beside it never disagree. The duration
//! is [`crate::predict::plan_duration_s`] (moves at 30 °/s, rate ramps at 30 °/s², the
//! station's defaults). Candidates: the default five positions, visited once or repeated
//! in cycles (a repeated visit is a fresh static/rotation pair: shorter windows per pair
//! keep the bias walk between Â0 and Â small), 4/6/8 azimuths, dwell and rate on grids,
//! revolutions filling the budget or fractions of it, the shortest settle allowed, searched
//! coarse-to-fine (see [`design`]); every candidate passes
//! [`crate::observability::check`] before it is predicted. The default
//! plan is a candidate whenever it fits the budget, so a design is never worse than it.

use serde::{Deserialize, Serialize};

use crate::geometry::TableGeometry;
use crate::model::{Estimate, GyroNoise};
use crate::observability::check;
use crate::plan::{ImuLayout, Plan, PlanError, Position};
use crate::predict::{NoiseModel, Prediction, TableMotion, plan_duration_s, predict};
use crate::uncertainty::TypeBInputs;

/// What the designer may choose within.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DesignLimits {
    /// The table's rate limit, °/s (the station's `--max-rate-dps`).
    pub max_rate_dps: f64,
    /// Shortest settle after a move, s (the station also restarts settling whenever
    /// the gyro still shows motion, so a short settle is safe).
    pub min_settle_s: f64,
    /// Shortest static dwell, s.
    pub min_dwell_s: f64,
    /// The middle (β) axis's travel, ± deg (the protocol's 180 unless the table says
    /// less): the positions the error model needs are taken within it.
    pub beta_limit_deg: f64,
}

impl Default for DesignLimits {
    fn default() -> Self {
        Self {
            max_rate_dps: 300.0,
            min_settle_s: 1.0,
            min_dwell_s: 1.0,
            beta_limit_deg: 180.0,
        }
    }
}

/// Shares of the worst component's variance, each in [0, 1], summing to 1.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Shares {
    pub white_noise: f64,
    pub bias_drift: f64,
    pub type_b: f64,
}

/// What limits U: the worst component and the split of its variance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Limiting {
    /// `white_noise`, `bias_drift` or `type_b`: the largest share.
    pub term: String,
    /// 1-based accelerometer and 0-based component (x, y, z) of the worst U.
    pub accelerometer: usize,
    pub component: usize,
    pub shares: Shares,
    /// One sentence for the technician.
    pub explanation: String,
}

/// The default plan under the same model, for comparison.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct DefaultComparison {
    /// Null when the default plan cannot be predicted under the model.
    #[cfg_attr(feature = "openapi", schema(value_type = Option<f64>))]
    pub worst_expanded_mm: f64,
    pub duration_s: f64,
    pub fits_budget: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DesignedPlan {
    pub plan: Plan,
    pub predicted: Prediction,
    pub worst_expanded_mm: f64,
    pub limiting: Limiting,
    pub default_plan: DefaultComparison,
    /// Candidates predicted.
    pub candidates: usize,
    /// The plan's predicted error model, when `estimate` asked for one.
    pub model: Option<crate::model::ErrorModel>,
}

/// What the design is for beyond the lever arms (`estimate`), and what the model's
/// prediction needs: the gyros' noise and the site latitude.
#[derive(Debug, Clone, PartialEq)]
pub struct Target {
    pub estimate: Vec<Estimate>,
    pub gyro: GyroNoise,
    pub latitude_deg: Option<f64>,
}

impl Default for Target {
    /// The lever arms only.
    fn default() -> Self {
        Self {
            estimate: vec![Estimate::LeverArms],
            gyro: GyroNoise { arw_deg_rth: 0.012 },
            latitude_deg: None,
        }
    }
}

/// The positions added for the accelerometer model, in order of preference, each set
/// within the β travel: gravity along ±X and ±Z (β = ±90° at γ = 0° and 90°) and −Y
/// (β = 180°), else −Y's neighbours at β = ±135°.
const MODEL_POSITION_SETS: [&[(f64, f64)]; 2] = [
    &[
        (0.0, 90.0),
        (0.0, -90.0),
        (90.0, 90.0),
        (90.0, -90.0),
        (0.0, 180.0),
    ],
    &[
        (0.0, 90.0),
        (0.0, -90.0),
        (90.0, 90.0),
        (90.0, -90.0),
        (0.0, 135.0),
        (90.0, -135.0),
    ],
];

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DesignError {
    #[error(transparent)]
    Invalid(#[from] PlanError),
    #[error(
        "no observable plan fits a time budget of {budget_s} s (the shortest candidate takes \
         {shortest_s:.0} s)"
    )]
    BudgetTooShort { budget_s: f64, shortest_s: f64 },
    /// `estimate` asks for figures no plan within the limits (or without the site
    /// latitude) observes: each named with the reason.
    #[error("no plan within the table's limits observes what estimate asks for: {}", .0.join("; "))]
    Unobservable(Vec<String>),
}

/// Worst expanded uncertainty over every component that has one, mm (a blind
/// component has none; the designer's candidates pass the observability check).
pub fn worst_expanded_mm(p: &Prediction) -> f64 {
    p.accelerometers
        .iter()
        .flat_map(|a| a.expanded_mm)
        .flatten()
        .fold(0.0, f64::max)
}

const DWELLS_S: [f64; 15] = [
    1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 7.0, 10.0, 15.0, 20.0, 30.0, 45.0, 60.0, 90.0, 120.0,
];
const RATES_DPS: [f64; 14] = [
    10.0, 15.0, 20.0, 30.0, 45.0, 60.0, 90.0, 120.0, 150.0, 180.0, 200.0, 240.0, 300.0, 360.0,
];
const AZIMUTHS: [u32; 3] = [4, 6, 8];
const CYCLES: [usize; 3] = [1, 2, 3];
/// Revolutions tried per (cycles, azimuths, dwell, rate): these fractions of the most
/// that fit the budget (a longer rotation averages more noise but lets the bias wander
/// further from the static mean, so the best is not always the longest).
const REV_FRACTIONS: [f64; 3] = [1.0, 0.6, 0.3];

/// A point of the search grid: indices into CYCLES, AZIMUTHS, the dwells and the rates.
type Node = [usize; 4];

/// The plan of least worst expanded U within `time_budget_s` (see the module docs).
///
/// Search: a coarse grid over (cycles, azimuths, dwell, rate), each node taking the
/// best of a few revolution counts, then a descent to the best neighbouring node (one
/// grid step in any coordinate) until none improves, then the revolutions refined at
/// the best node. A few hundred predictions instead of the whole grid's ten thousand.
pub fn design(
    imu: &ImuLayout,
    geometry: &TableGeometry,
    noise: &NoiseModel,
    type_b: &TypeBInputs,
    time_budget_s: f64,
    limits: &DesignLimits,
) -> Result<DesignedPlan, DesignError> {
    design_for(
        imu,
        geometry,
        noise,
        type_b,
        time_budget_s,
        limits,
        &Target::default(),
    )
}

/// As [`design`], for `target.estimate`: with `accelerometer_model` the default
/// positions are joined by the first of [`MODEL_POSITION_SETS`] within the β travel
/// whose predicted model (`model::predict`) observes every figure asked for; the search
/// is then the same (the objective stays the lever arms' worst expanded U, which every
/// run states, the model's figures the condition), and the chosen plan's model is
/// predicted. Figures no set observes (or a gyro bias without the latitude) are
/// [`DesignError::Unobservable`], named.
pub fn design_for(
    imu: &ImuLayout,
    geometry: &TableGeometry,
    noise: &NoiseModel,
    type_b: &TypeBInputs,
    time_budget_s: f64,
    limits: &DesignLimits,
    target: &Target,
) -> Result<DesignedPlan, DesignError> {
    imu.validate()?;
    noise.validate()?;
    type_b.validate()?;
    if !(time_budget_s.is_finite() && time_budget_s > 0.0 && time_budget_s <= 86_400.0) {
        return Err(PlanError {
            field: "time_budget_s".into(),
            message: "must be > 0 and ≤ 86400 (24 h)".into(),
        }
        .into());
    }
    if !(limits.max_rate_dps.is_finite() && limits.max_rate_dps > 0.0) {
        return Err(PlanError {
            field: "max_rate_dps".into(),
            message: "must be > 0".into(),
        }
        .into());
    }
    let motion = TableMotion::default();
    let default = Plan::default();
    let wants_model = target.estimate.iter().any(|e| *e != Estimate::LeverArms);
    let model_of = |plan: &Plan| {
        crate::model::predict(plan, imu, noise, &target.gyro, type_b, target.latitude_deg)
    };
    // The positions each cycle visits: the default's, and those the model needs.
    let mut positions = default.positions.clone();
    if wants_model {
        let mut missing = Vec::new();
        let sets: Vec<Vec<Position>> = std::iter::once(Vec::new())
            .filter(|_| !target.estimate.contains(&Estimate::AccelerometerModel))
            .chain(MODEL_POSITION_SETS.iter().map(|set| {
                set.iter()
                    .map(|&(g, b)| Position::new(g, b))
                    .collect::<Vec<_>>()
            }))
            .filter(|set| {
                set.iter()
                    .all(|p| p.beta_deg.abs() <= limits.beta_limit_deg + 1e-9)
            })
            .collect();
        let mut found = false;
        for set in &sets {
            let mut plan = default.clone();
            plan.positions.extend(set.iter().copied());
            let m = model_of(&plan)?;
            missing = crate::model::unobserved(&m, &target.estimate);
            if missing.is_empty() {
                positions = plan.positions;
                found = true;
                break;
            }
        }
        if !found {
            if missing.is_empty() {
                missing.push(format!(
                    "accelerometer model: its positions (β = ±90°, ±135°, 180°) exceed the \
                     table's β travel of ±{}°",
                    limits.beta_limit_deg
                ));
            }
            return Err(DesignError::Unobservable(missing));
        }
    }
    let default_pred = predict(&default, imu, geometry, noise, type_b).ok();
    let default_s = plan_duration_s(&default, &motion);
    let dwells: Vec<f64> = DWELLS_S
        .iter()
        .copied()
        .filter(|d| *d >= limits.min_dwell_s && crate::plan::window_samples(*d, noise.rate_hz) > 0)
        .collect();
    let rates: Vec<f64> = RATES_DPS
        .iter()
        .copied()
        .filter(|r| *r < limits.max_rate_dps)
        .chain(std::iter::once(
            limits.max_rate_dps.min(crate::plan::MAX_RATE_DPS),
        ))
        .filter(|r| noise.rate_hz * 360.0 / r >= 4.0)
        .collect();
    let settle = limits.min_settle_s.max(0.0);
    let mut search = Search {
        imu,
        geometry,
        noise,
        type_b,
        budget_s: time_budget_s,
        motion,
        best: None,
        candidates: 0,
        shortest_s: f64::INFINITY,
        nodes: std::collections::HashMap::new(),
    };
    if positions == default.positions
        && default_s <= time_budget_s
        && default.rate_dps <= limits.max_rate_dps
    {
        search.consider(default.clone());
    }
    let plan_at = |n: Node, revolutions: u32| Plan {
        positions: (0..CYCLES[n[0]]).flat_map(|_| positions.clone()).collect(),
        azimuths: AZIMUTHS[n[1]],
        static_dwell_s: dwells[n[2]],
        settle_s: settle,
        rate_dps: rates[n[3]],
        revolutions,
    };
    if dwells.is_empty() || rates.is_empty() {
        return Err(PlanError {
            field: "max_rate_dps".into(),
            message: "leaves no rate or dwell the IMU's sample clock can measure".into(),
        }
        .into());
    }
    // Coarse grid: three dwells and three rates spread over their ranges (the limit among them).
    let spread = |len: usize, k: usize| -> Vec<usize> {
        let mut v: Vec<usize> = (0..k).map(|i| i * (len - 1) / (k - 1).max(1)).collect();
        v.dedup();
        v
    };
    let mut start: Option<(f64, Node)> = None;
    for c in 0..CYCLES.len() {
        for d in spread(dwells.len(), 3) {
            for r in spread(rates.len(), 3) {
                let n = [c, 0, d, r];
                if let Some(w) = search.node(n, &plan_at)
                    && start.is_none_or(|s| w < s.0)
                {
                    start = Some((w, n));
                }
            }
        }
    }
    // Descent over neighbouring nodes.
    let sizes = [CYCLES.len(), AZIMUTHS.len(), dwells.len(), rates.len()];
    if let Some((mut w, mut n)) = start {
        loop {
            let mut moved = false;
            for dim in 0..4 {
                for step in [-1isize, 1] {
                    let i = n[dim] as isize + step;
                    if i < 0 || i >= sizes[dim] as isize {
                        continue;
                    }
                    let mut m = n;
                    m[dim] = i as usize;
                    if let Some(v) = search.node(m, &plan_at)
                        && v < w
                    {
                        (w, n, moved) = (v, m, true);
                    }
                }
            }
            if !moved {
                break;
            }
        }
        // Refine the revolutions at the best node.
        if let Some(max) = search.max_revs(&plan_at(n, 2)) {
            for i in 1..=10 {
                let revs = ((f64::from(max) * f64::from(i) / 10.0).round() as u32).max(2);
                search.consider(plan_at(n, revs));
            }
        }
    }
    let (best, candidates, shortest_s) = (search.best, search.candidates, search.shortest_s);
    let Some((worst, plan, predicted)) = best else {
        return Err(DesignError::BudgetTooShort {
            budget_s: time_budget_s,
            shortest_s,
        });
    };
    let limiting = limiting(&plan, &predicted, imu, geometry, noise, type_b);
    let model = if wants_model {
        Some(model_of(&plan)?)
    } else {
        None
    };
    Ok(DesignedPlan {
        model,
        plan,
        predicted,
        worst_expanded_mm: worst,
        limiting,
        default_plan: DefaultComparison {
            worst_expanded_mm: default_pred.as_ref().map_or(f64::NAN, worst_expanded_mm),
            duration_s: default_s,
            fits_budget: default_s <= time_budget_s,
        },
        candidates,
    })
}

struct Search<'a> {
    imu: &'a ImuLayout,
    geometry: &'a TableGeometry,
    noise: &'a NoiseModel,
    type_b: &'a TypeBInputs,
    budget_s: f64,
    motion: TableMotion,
    best: Option<(f64, Plan, Prediction)>,
    candidates: usize,
    shortest_s: f64,
    nodes: std::collections::HashMap<Node, Option<f64>>,
}

impl Search<'_> {
    /// Predicts `plan` if it fits and is observable; keeps the best. Its worst U.
    fn consider(&mut self, plan: Plan) -> Option<f64> {
        if plan_duration_s(&plan, &self.motion) > self.budget_s
            || plan.validate().is_err()
            || check(&plan, self.imu, self.geometry).is_err()
        {
            return None;
        }
        let p = predict(&plan, self.imu, self.geometry, self.noise, self.type_b).ok()?;
        self.candidates += 1;
        let w = worst_expanded_mm(&p);
        if !w.is_finite() {
            return None;
        }
        if self.best.as_ref().is_none_or(|b| w < b.0) {
            self.best = Some((w, plan, p));
        }
        Some(w)
    }

    /// Most revolutions that fit the budget with `plan`'s other settings (None: not even 2).
    fn max_revs(&mut self, plan: &Plan) -> Option<u32> {
        let mut p = plan.clone();
        p.revolutions = 2;
        let base_s = plan_duration_s(&p, &self.motion);
        self.shortest_s = self.shortest_s.min(base_s);
        if base_s > self.budget_s {
            return None;
        }
        // Duration is affine in revolutions.
        p.revolutions = 3;
        let per_rev = plan_duration_s(&p, &self.motion) - base_s;
        Some((2.0 + ((self.budget_s - base_s) / per_rev).floor()).min(10_000.0) as u32)
    }

    /// Best worst U at a grid node over a few revolution counts (memoised).
    fn node(&mut self, n: Node, plan_at: &impl Fn(Node, u32) -> Plan) -> Option<f64> {
        if let Some(v) = self.nodes.get(&n) {
            return *v;
        }
        let mut best: Option<f64> = None;
        if let Some(max) = self.max_revs(&plan_at(n, 2)) {
            let mut tried = Vec::new();
            for f in REV_FRACTIONS {
                let revs = ((f64::from(max) * f).floor() as u32).max(2);
                if tried.contains(&revs) {
                    continue;
                }
                tried.push(revs);
                if let Some(w) = self.consider(plan_at(n, revs)) {
                    best = Some(best.map_or(w, |b: f64| b.min(w)));
                }
            }
        }
        self.nodes.insert(n, best);
        best
    }
}

/// Splits the worst component's variance into white noise, bias drift and Type B by
/// predicting the same plan with each noise term alone.
pub fn limiting(
    plan: &Plan,
    predicted: &Prediction,
    imu: &ImuLayout,
    geometry: &TableGeometry,
    noise: &NoiseModel,
    type_b: &TypeBInputs,
) -> Limiting {
    let mut worst = (0usize, 0usize, f64::NEG_INFINITY);
    for (i, a) in predicted.accelerometers.iter().enumerate() {
        for j in 0..3 {
            if let Some(u) = a.expanded_mm[j]
                && u > worst.2
            {
                worst = (i, j, u);
            }
        }
    }
    let (i, j, _) = worst;
    // A term whose input is zero contributes nothing (and a model with no noise at all
    // has no weights to predict with: no component has a figure, none a share).
    let var = |std_mm: Option<f64>| std_mm.map_or(0.0, |s| s.powi(2));
    let random_var = |n: &NoiseModel| {
        predict(plan, imu, geometry, n, type_b)
            .ok()
            .map(|p| var(p.accelerometers[i].random_std_mm[j]))
            .filter(|v| v.is_finite())
            .unwrap_or(0.0)
    };
    let white = if noise.noise_density_ug_rthz > 0.0 {
        random_var(&NoiseModel {
            bias_random_walk_ug_rts: 0.0,
            ..*noise
        })
    } else {
        0.0
    };
    let drift = if noise.bias_random_walk_ug_rts > 0.0 {
        random_var(&NoiseModel {
            noise_density_ug_rthz: 0.0,
            ..*noise
        })
    } else {
        0.0
    };
    let a = &predicted.accelerometers[i];
    let total = var(a.std_mm[j]);
    let tb = (total - var(a.random_std_mm[j])).max(0.0);
    let sum = (white + drift + tb).max(f64::MIN_POSITIVE);
    let shares = Shares {
        white_noise: white / sum,
        bias_drift: drift / sum,
        type_b: tb / sum,
    };
    let (term, what) = if shares.white_noise >= shares.bias_drift
        && shares.white_noise >= shares.type_b
    {
        (
            "white_noise",
            "white noise averaged over the windows: a higher rate (U falls as 1/ω²) or longer windows help",
        )
    } else if shares.bias_drift >= shares.type_b {
        (
            "bias_drift",
            "the bias wandering between the static and rotation means: shorter windows, repeated cycles and a higher rate help, a longer plan does not",
        )
    } else {
        (
            "type_b",
            "the stated Type B inputs (table angles, rate, axis intersection, gating): a longer plan cannot reduce it",
        )
    };
    let explanation = format!(
        "worst U is accelerometer {} component {}: {:.0} % white noise, {:.0} % bias drift, \
         {:.0} % Type B; limited by {what}",
        i + 1,
        ["x", "y", "z"][j],
        100.0 * shares.white_noise,
        100.0 * shares.bias_drift,
        100.0 * shares.type_b
    );
    Limiting {
        term: term.into(),
        accelerometer: i + 1,
        component: j,
        shares,
        explanation,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tactical_mems() -> NoiseModel {
        NoiseModel {
            rate_hz: 1000.0,
            noise_density_ug_rthz: 35.0,
            bias_random_walk_ug_rts: 2.0,
        }
    }

    #[test]
    fn contract_check_900_s_at_200_dps_halves_the_default() {
        let (imu, g, n, tb) = (
            ImuLayout::default(),
            TableGeometry::default(),
            tactical_mems(),
            TypeBInputs::default(),
        );
        let limits = DesignLimits {
            max_rate_dps: 200.0,
            ..DesignLimits::default()
        };
        let d = design(&imu, &g, &n, &tb, 900.0, &limits).unwrap();
        eprintln!(
            "design {:?}: worst U {:.4} mm in {:.0} s; default {:.4} mm in {:.0} s; {}",
            d.plan,
            d.worst_expanded_mm,
            d.predicted.duration_s,
            d.default_plan.worst_expanded_mm,
            d.default_plan.duration_s,
            d.limiting.explanation
        );
        assert!(d.predicted.duration_s <= 900.0);
        assert!(d.plan.rate_dps <= 200.0);
        assert!(d.plan.validate().is_ok());
        assert!(check(&d.plan, &imu, &g).is_ok());
        assert!(
            d.worst_expanded_mm <= 0.5 * d.default_plan.worst_expanded_mm,
            "{} vs default {}",
            d.worst_expanded_mm,
            d.default_plan.worst_expanded_mm
        );
        // The reported figure is predict's own.
        let again = predict(&d.plan, &imu, &g, &n, &tb).unwrap();
        assert_eq!(worst_expanded_mm(&again), d.worst_expanded_mm);
        let s = d.limiting.shares;
        assert!((s.white_noise + s.bias_drift + s.type_b - 1.0).abs() < 1e-9);
    }

    /// `estimate` with the whole model: the designed plan adds β = ±90° and 180°, fits
    /// the budget and its predicted model observes every figure; a β travel of ±150°
    /// takes the ±135° set instead; without the latitude the gyro biases are refused,
    /// named; a travel of ±60° cannot give the accelerometer model at all.
    #[test]
    fn the_model_adds_its_positions_within_the_travel_or_is_refused_by_name() {
        let (imu, g, n, tb) = (
            ImuLayout::default(),
            TableGeometry::default(),
            tactical_mems(),
            TypeBInputs::default(),
        );
        let all = vec![
            Estimate::LeverArms,
            Estimate::AccelerometerModel,
            Estimate::GyroModel,
        ];
        let target = Target {
            estimate: all.clone(),
            latitude_deg: Some(47.4),
            ..Target::default()
        };
        let limits = DesignLimits::default();
        let d = design_for(&imu, &g, &n, &tb, 1800.0, &limits, &target).unwrap();
        assert!(
            d.predicted.duration_s <= 1800.0,
            "{}",
            d.predicted.duration_s
        );
        let has = |b: f64| d.plan.positions.iter().any(|p| p.beta_deg == b);
        assert!(
            has(90.0) && has(-90.0) && has(180.0),
            "{:?}",
            d.plan.positions
        );
        let m = d.model.as_ref().unwrap();
        assert!(crate::model::unobserved(m, &all).is_empty());
        assert!(
            m.accelerometers
                .iter()
                .all(|a| a.bias.bias_std_mps2.is_some())
        );
        // ±150° of travel: the ±135° set.
        let narrow = DesignLimits {
            beta_limit_deg: 150.0,
            ..limits
        };
        let d = design_for(&imu, &g, &n, &tb, 1800.0, &narrow, &target).unwrap();
        assert!(d.plan.positions.iter().all(|p| p.beta_deg.abs() <= 150.0));
        assert!(d.plan.positions.iter().any(|p| p.beta_deg == 135.0));
        // No latitude: the gyro biases are named.
        let no_lat = Target {
            latitude_deg: None,
            ..target.clone()
        };
        let e = design_for(&imu, &g, &n, &tb, 1800.0, &limits, &no_lat).unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("gyro 1 bias_dph") && msg.contains("latitude"),
            "{msg}"
        );
        // ±60°: the accelerometer model's positions are out of reach.
        let tight = DesignLimits {
            beta_limit_deg: 60.0,
            ..limits
        };
        let e = design_for(&imu, &g, &n, &tb, 1800.0, &tight, &target).unwrap_err();
        assert!(e.to_string().contains("accelerometer model"), "{e}");
    }

    #[test]
    fn limits_and_budget_are_respected_and_named() {
        let (imu, g, n, tb) = (
            ImuLayout::default(),
            TableGeometry::default(),
            tactical_mems(),
            TypeBInputs::default(),
        );
        let limits = DesignLimits {
            max_rate_dps: 45.0,
            ..DesignLimits::default()
        };
        let d = design(&imu, &g, &n, &tb, 400.0, &limits).unwrap();
        assert!(d.plan.rate_dps <= 45.0 && d.predicted.duration_s <= 400.0);
        let e = design(&imu, &g, &n, &tb, 20.0, &limits).unwrap_err();
        assert!(e.to_string().contains("time budget of 20 s"), "{e}");
        let e = design(&imu, &g, &n, &tb, -1.0, &limits).unwrap_err();
        assert!(e.to_string().starts_with("time_budget_s"), "{e}");
    }

    /// The designer never does worse than the default plan when the default fits the
    /// budget, under any noise model — a quiet unit (no bias walk) and a budget just over
    /// the default's duration included (its "white noise alone" share once made nalgebra's
    /// SVD spin on a noiseless model).
    #[test]
    fn never_worse_than_the_default_plan_when_it_fits() {
        let (imu, g, tb) = (
            ImuLayout::default(),
            TableGeometry::default(),
            TypeBInputs::default(),
        );
        for (white, walk) in [(35.0, 0.0), (35.0, 2.0), (100.0, 0.1), (5.0, 0.0)] {
            let n = NoiseModel {
                rate_hz: 1000.0,
                noise_density_ug_rthz: white,
                bias_random_walk_ug_rts: walk,
            };
            let default_s = plan_duration_s(&Plan::default(), &TableMotion::default());
            for budget in [default_s + 1.0, 2.0 * default_s] {
                let d = design(&imu, &g, &n, &tb, budget, &DesignLimits::default()).unwrap();
                assert!(d.default_plan.fits_budget);
                assert!(
                    d.worst_expanded_mm <= d.default_plan.worst_expanded_mm,
                    "N {white}, K {walk}, budget {budget:.0} s: {} vs default {}",
                    d.worst_expanded_mm,
                    d.default_plan.worst_expanded_mm
                );
                assert!(d.predicted.duration_s <= budget);
                assert!(check(&d.plan, &imu, &g).is_ok());
                let sh = d.limiting.shares;
                for v in [sh.white_noise, sh.bias_drift, sh.type_b] {
                    assert!((0.0..=1.0).contains(&v), "shares {sh:?}");
                }
                assert!((sh.white_noise + sh.bias_drift + sh.type_b - 1.0).abs() < 1e-9);
            }
        }
    }

    /// A noiseless model (a user may send one) is answered, not spun on.
    #[test]
    fn a_noiseless_model_is_predicted_and_designed() {
        let n = NoiseModel {
            rate_hz: 1000.0,
            noise_density_ug_rthz: 0.0,
            bias_random_walk_ug_rts: 0.0,
        };
        let (imu, g, tb) = (
            ImuLayout::default(),
            TableGeometry::default(),
            TypeBInputs::default(),
        );
        let p = predict(&Plan::default(), &imu, &g, &n, &tb);
        assert!(p.is_ok(), "{p:?}");
        let _ = design(&imu, &g, &n, &tb, 900.0, &DesignLimits::default());
    }
}
