//! The acceptance verdict (ILAC-G8 guarded rule) and the goodness-of-fit check in words.
//!
//! Pure functions of the result's numbers: ρ (from П) with its expanded uncertainty U
//! per component, the unit's nominal ρ and a tolerance; the χ² of the fit per
//! accelerometer with its degrees of freedom.
//!
//! # Decision rule
//! ILAC-G8:09/2019 §4.2.3, "guarded acceptance" with a guard band w = U (binary rule,
//! specific risk of false accept ≤ 2.3 % at k = 2), with a third outcome where neither
//! acceptance nor rejection is safe:
//! - **pass** when every component has |ρ − nominal| + U ≤ tolerance;
//! - **fail** when any component has |ρ − nominal| − U > tolerance;
//! - **inconclusive** otherwise (the measured value is within U of the limit), and for a
//!   component whose U is unknown (unobservable by the plan).

use serde::{Deserialize, Serialize};

/// The criterion a run is judged by: ρ per accelerometer from the unit's drawing and
/// the largest acceptable |ρ − nominal| per component.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Criterion {
    /// ρ (from П, instrument frame) per accelerometer, mm.
    pub nominal_rho_mm: Vec<[f64; 3]>,
    /// Largest acceptable |ρ − nominal| of any component, mm.
    pub tolerance_mm: f64,
}

/// What is wrong with a criterion; `field` is its JSON path below `acceptance`.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct CriterionError {
    pub field: String,
    pub message: String,
}

impl Criterion {
    /// Checks the criterion against a layout of `accelerometers` accelerometers.
    pub fn validate(&self, accelerometers: usize) -> Result<(), CriterionError> {
        let err = |field: &str, message: String| CriterionError {
            field: format!("acceptance.{field}"),
            message,
        };
        if !(self.tolerance_mm.is_finite() && self.tolerance_mm > 0.0) {
            return Err(err(
                "tolerance_mm",
                format!(
                    "acceptance.tolerance_mm must be a finite number > 0 mm (got {})",
                    self.tolerance_mm
                ),
            ));
        }
        if self.nominal_rho_mm.len() != accelerometers {
            return Err(err(
                "nominal_rho_mm",
                format!(
                    "acceptance.nominal_rho_mm must have one row [x, y, z] per accelerometer: \
                     the IMU has {accelerometers}, the criterion {}",
                    self.nominal_rho_mm.len()
                ),
            ));
        }
        for (i, row) in self.nominal_rho_mm.iter().enumerate() {
            if let Some(c) = row.iter().position(|v| !v.is_finite()) {
                return Err(err(
                    &format!("nominal_rho_mm[{i}][{c}]"),
                    format!("acceptance.nominal_rho_mm[{i}][{c}] must be a finite number (mm)"),
                ));
            }
        }
        Ok(())
    }
}

/// The outcome for one component or for the whole run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "lowercase")]
pub enum Verdict {
    Pass,
    Fail,
    Inconclusive,
}

impl Verdict {
    pub fn as_str(self) -> &'static str {
        match self {
            Verdict::Pass => "pass",
            Verdict::Fail => "fail",
            Verdict::Inconclusive => "inconclusive",
        }
    }
}

/// One component's measured value against its nominal.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ComponentVerdict {
    /// 1-based accelerometer.
    pub accelerometer: usize,
    /// `x`, `y` or `z` of the instrument frame.
    pub component: String,
    pub nominal_mm: f64,
    pub measured_mm: f64,
    /// measured − nominal, mm.
    pub deviation_mm: f64,
    /// Expanded uncertainty U of the measured value (null: not observable).
    pub expanded_mm: Option<f64>,
    pub tolerance_mm: f64,
    pub verdict: Verdict,
}

/// The verdict of a run: overall, the rule in words, and per component.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Acceptance {
    pub verdict: Verdict,
    pub rule: String,
    pub tolerance_mm: f64,
    pub components: Vec<ComponentVerdict>,
}

/// One accelerometer's measured ρ with U per component and the coverage factor of U.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measured {
    pub rho_mm: [f64; 3],
    pub expanded_mm: [Option<f64>; 3],
    pub coverage_factor: f64,
}

/// The rule in words, naming the coverage factor(s) of the U it was applied with.
pub fn rule_text(coverage_factors: &[f64]) -> String {
    let k = if coverage_factors.iter().all(|k| (k - 2.0).abs() < 1e-9) {
        "k = 2".to_string()
    } else {
        let ks: Vec<String> = coverage_factors.iter().map(|k| format!("{k:.2}")).collect();
        format!("k = {} (t-factor for 95.45 % at ν_eff)", ks.join(", "))
    };
    format!(
        "ILAC-G8:09/2019 guarded acceptance, guard band w = U ({k}): pass when every \
         |ρ − nominal| + U ≤ tolerance, fail when any |ρ − nominal| − U > tolerance, \
         inconclusive otherwise"
    )
}

/// The verdict of one component by the guarded rule.
pub fn component_verdict(
    deviation_mm: f64,
    expanded_mm: Option<f64>,
    tolerance_mm: f64,
) -> Verdict {
    match expanded_mm {
        Some(u) if u.is_finite() => {
            let d = deviation_mm.abs();
            if d + u <= tolerance_mm {
                Verdict::Pass
            } else if d - u > tolerance_mm {
                Verdict::Fail
            } else {
                Verdict::Inconclusive
            }
        }
        // Unknown U (a blind component): neither acceptance nor rejection is safe,
        // unless the value is so far off that no finite U could save it — it cannot
        // be known, so it stays inconclusive.
        _ => Verdict::Inconclusive,
    }
}

/// Judges `measured` (one entry per accelerometer, in order) against `criterion`
/// (already validated for this many accelerometers).
pub fn evaluate(criterion: &Criterion, measured: &[Measured]) -> Acceptance {
    const AXES: [&str; 3] = ["x", "y", "z"];
    let t = criterion.tolerance_mm;
    let mut components = Vec::with_capacity(measured.len() * 3);
    for (i, (m, nominal)) in measured.iter().zip(&criterion.nominal_rho_mm).enumerate() {
        for (c, axis) in AXES.iter().enumerate() {
            let deviation = m.rho_mm[c] - nominal[c];
            components.push(ComponentVerdict {
                accelerometer: i + 1,
                component: axis.to_string(),
                nominal_mm: nominal[c],
                measured_mm: m.rho_mm[c],
                deviation_mm: deviation,
                expanded_mm: m.expanded_mm[c],
                tolerance_mm: t,
                verdict: component_verdict(deviation, m.expanded_mm[c], t),
            });
        }
    }
    let verdict = if components.iter().any(|c| c.verdict == Verdict::Fail) {
        Verdict::Fail
    } else if !components.is_empty() && components.iter().all(|c| c.verdict == Verdict::Pass) {
        Verdict::Pass
    } else {
        Verdict::Inconclusive
    };
    let ks: Vec<f64> = measured.iter().map(|m| m.coverage_factor).collect();
    Acceptance {
        verdict,
        rule: rule_text(&ks),
        tolerance_mm: t,
        components,
    }
}

// ---------------------------------------------------------------------------------
// Goodness of fit

/// Below this p-value the residuals are too large for the stated noise.
pub const P_LOW: f64 = 0.01;
/// Above this p-value the residuals are suspiciously small for the stated noise.
pub const P_HIGH: f64 = 0.99;

/// The χ² check of one accelerometer's fit, in numbers and words.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct FitCheck {
    /// 1-based accelerometer.
    pub index: usize,
    pub chi2: f64,
    pub dof: usize,
    /// χ²/ν (null without degrees of freedom).
    pub reduced_chi2: Option<f64>,
    /// P(χ²_ν ≥ χ²): the chance of residuals at least this large if the stated noise
    /// were the whole story (null without degrees of freedom).
    pub p_value: Option<f64>,
    /// `consistent`, `too_large`, `too_small` or `unchecked`.
    #[cfg_attr(feature = "openapi", schema(value_type = FitConsistency))]
    pub consistent: String,
    pub words: String,
}

/// The words [`FitCheck::consistent`] takes (described for the OpenAPI document; the
/// field stays a string).
#[cfg(feature = "openapi")]
#[derive(utoipa::ToSchema)]
#[schema(rename_all = "snake_case")]
#[allow(dead_code)]
pub enum FitConsistency {
    Consistent,
    TooLarge,
    TooSmall,
    Unchecked,
}

/// Upper-tail probability of χ² with `dof` degrees of freedom.
pub fn chi2_p_value(chi2: f64, dof: usize) -> Option<f64> {
    use statrs::distribution::{ChiSquared, ContinuousCDF};
    if dof == 0 || !chi2.is_finite() || chi2 < 0.0 {
        return None;
    }
    let d = ChiSquared::new(dof as f64).ok()?;
    Some(d.sf(chi2).clamp(0.0, 1.0))
}

/// The χ² check of one accelerometer: χ² of the residuals Â − Â0 − (W, ρ0), each
/// divided by its stated standard uncertainty (noise model + Type A scatter).
pub fn fit_check(index: usize, chi2: f64, dof: usize) -> FitCheck {
    let p = chi2_p_value(chi2, dof);
    let reduced = (dof > 0).then(|| chi2 / dof as f64);
    let (consistent, words) = match (p, reduced) {
        (Some(p), Some(r)) if p < P_LOW => (
            "too_large",
            format!(
                "accelerometer {index}: χ²/ν = {r:.2} (ν = {dof}), p = {}: the residuals are \
                 larger than the stated noise explains. Something the model does not contain \
                 (a drift, a table that moved, a mis-stated noise level) is in the data; U may \
                 understate the uncertainty.",
                fmt_p(p)
            ),
        ),
        (Some(p), Some(r)) if p > P_HIGH => (
            "too_small",
            format!(
                "accelerometer {index}: χ²/ν = {r:.2} (ν = {dof}), p = {}: the residuals are \
                 smaller than the stated noise predicts; the noise model is pessimistic and U \
                 is likely conservative.",
                fmt_p(p)
            ),
        ),
        (Some(p), Some(r)) => (
            "consistent",
            format!(
                "accelerometer {index}: χ²/ν = {r:.2} (ν = {dof}), p = {}: the residuals are \
                 consistent with the stated noise.",
                fmt_p(p)
            ),
        ),
        _ => (
            "unchecked",
            format!(
                "accelerometer {index}: no degrees of freedom left after the fit (ν = 0); \
                 the residuals cannot be checked against the stated noise."
            ),
        ),
    };
    FitCheck {
        index,
        chi2,
        dof,
        reduced_chi2: reduced,
        p_value: p,
        consistent: consistent.into(),
        words,
    }
}

/// One sentence over all accelerometers.
pub fn fit_summary(checks: &[FitCheck]) -> String {
    let bad: Vec<String> = checks
        .iter()
        .filter(|c| c.consistent == "too_large")
        .map(|c| c.index.to_string())
        .collect();
    let small: Vec<String> = checks
        .iter()
        .filter(|c| c.consistent == "too_small")
        .map(|c| c.index.to_string())
        .collect();
    if checks.iter().all(|c| c.consistent == "unchecked") {
        "The plan leaves no degrees of freedom: the fit cannot be checked against the stated noise."
            .into()
    } else if !bad.is_empty() {
        format!(
            "The residuals of accelerometer(s) {} are larger than the stated noise explains \
             (p < {P_LOW}); treat U with caution and look for drift or table motion.",
            bad.join(", ")
        )
    } else if !small.is_empty() {
        format!(
            "The residuals are consistent with the stated noise or smaller (accelerometer(s) {} \
             p > {P_HIGH}: the noise model is pessimistic, U conservative).",
            small.join(", ")
        )
    } else {
        format!(
            "The residuals of every accelerometer are consistent with the stated noise \
             ({P_LOW} ≤ p ≤ {P_HIGH})."
        )
    }
}

fn fmt_p(p: f64) -> String {
    if p < 1e-4 {
        format!("{p:.1e}")
    } else {
        format!("{p:.3}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn crit(nominal: [[f64; 3]; 3], t: f64) -> Criterion {
        Criterion {
            nominal_rho_mm: nominal.to_vec(),
            tolerance_mm: t,
        }
    }

    fn meas(rho: [f64; 3], u: f64) -> Measured {
        Measured {
            rho_mm: rho,
            expanded_mm: [Some(u); 3],
            coverage_factor: 2.0,
        }
    }

    #[test]
    fn guarded_rule_at_its_boundaries() {
        // |d| + U ≤ T passes (boundary included), |d| − U > T fails, between is inconclusive.
        assert_eq!(component_verdict(0.2, Some(0.2), 0.5), Verdict::Pass);
        assert_eq!(component_verdict(-0.25, Some(0.25), 0.5), Verdict::Pass);
        assert_eq!(
            component_verdict(0.31, Some(0.2), 0.5),
            Verdict::Inconclusive
        );
        assert_eq!(
            component_verdict(0.7, Some(0.2), 0.5),
            Verdict::Inconclusive
        );
        assert_eq!(component_verdict(-0.71, Some(0.2), 0.5), Verdict::Fail);
        assert_eq!(component_verdict(0.0, None, 0.5), Verdict::Inconclusive);
    }

    #[test]
    fn overall_verdict_pass_fail_inconclusive() {
        let nominal = [[28.0, 0.0, 0.0], [0.0, 36.0, 0.0], [0.0, 0.0, 66.0]];
        let good = [
            meas([28.01, -0.02, 0.03], 0.05),
            meas([0.0, 36.02, 0.01], 0.05),
            meas([0.02, 0.0, 65.98], 0.05),
        ];
        let a = evaluate(&crit(nominal, 0.5), &good);
        assert_eq!(a.verdict, Verdict::Pass);
        assert_eq!(a.components.len(), 9);
        assert!(
            a.rule.contains("ILAC-G8") && a.rule.contains("k = 2"),
            "{}",
            a.rule
        );
        let c = &a.components[4];
        assert_eq!((c.accelerometer, c.component.as_str()), (2, "y"));
        assert!((c.deviation_mm - 0.02).abs() < 1e-12);

        // A nominal 2 mm off on one component fails the whole run.
        let mut wrong = nominal;
        wrong[1][1] += 2.0;
        let a = evaluate(&crit(wrong, 0.5), &good);
        assert_eq!(a.verdict, Verdict::Fail);
        assert_eq!(a.components[4].verdict, Verdict::Fail);
        assert_eq!(a.components[0].verdict, Verdict::Pass);

        // Near the limit: one inconclusive component makes the run inconclusive.
        let mut near = nominal;
        near[2][2] += 0.47;
        let a = evaluate(&crit(near, 0.5), &good);
        assert_eq!(a.verdict, Verdict::Inconclusive);
    }

    #[test]
    fn criterion_validation_names_the_field() {
        let c = Criterion {
            nominal_rho_mm: vec![[1.0, 2.0, 3.0]; 2],
            tolerance_mm: 0.5,
        };
        let e = c.validate(3).unwrap_err();
        assert_eq!(e.field, "acceptance.nominal_rho_mm");
        assert!(e.message.contains("one row"), "{e}");
        let c = Criterion {
            nominal_rho_mm: vec![[1.0, 2.0, 3.0]; 3],
            tolerance_mm: 0.0,
        };
        assert_eq!(c.validate(3).unwrap_err().field, "acceptance.tolerance_mm");
        let c = Criterion {
            nominal_rho_mm: vec![[1.0, f64::INFINITY, 3.0]; 3],
            tolerance_mm: 0.1,
        };
        assert_eq!(
            c.validate(3).unwrap_err().field,
            "acceptance.nominal_rho_mm[0][1]"
        );
        assert!(
            Criterion {
                nominal_rho_mm: vec![[1.0, 2.0, 3.0]; 3],
                tolerance_mm: 0.1
            }
            .validate(3)
            .is_ok()
        );
    }

    #[test]
    fn chi2_p_values_and_words() {
        // χ²_2 upper tail is exp(−x/2).
        let p = chi2_p_value(2.0, 2).unwrap();
        assert!((p - (-1.0f64).exp()).abs() < 1e-9, "{p}");
        assert_eq!(chi2_p_value(1.0, 0), None);
        let ok = fit_check(1, 9.5, 10);
        assert_eq!(ok.consistent, "consistent", "{}", ok.words);
        let big = fit_check(2, 40.0, 10);
        assert_eq!(big.consistent, "too_large");
        assert!(big.p_value.unwrap() < 1e-4);
        assert!(big.words.contains("larger than the stated noise"));
        let small = fit_check(3, 0.5, 10);
        assert_eq!(small.consistent, "too_small");
        assert_eq!(fit_check(1, 0.0, 0).consistent, "unchecked");
        assert!(fit_summary(std::slice::from_ref(&ok)).contains("consistent"));
        assert!(fit_summary(&[ok, big]).contains("accelerometer(s) 2"));
    }
}
