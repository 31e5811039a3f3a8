//! Small statistics kit: the GUM coverage factor from Student-t quantiles (over `statrs`'
//! incomplete beta) and Welch–Satterthwaite.

use statrs::function::beta::beta_reg;

/// Coverage probability whose normal quantile is exactly 2 (2Φ(2) − 1 = erf(√2)), so the
/// coverage factor tends to k = 2 when the effective degrees of freedom are large (GUM G.3).
pub const COVERAGE_P: f64 = 0.954_499_736_103_642;

/// Two-sided tail P(|T| > t) of Student's t with ν degrees of freedom (t ≥ 0):
/// I_{ν/(ν+t²)}(ν/2, 1/2), `statrs`' regularised incomplete beta.
pub fn t_two_sided_tail(t: f64, nu: f64) -> f64 {
    beta_reg(0.5 * nu, 0.5, nu / (nu + t * t))
}

/// Two-sided quantile: the t with P(|T| ≤ t) = p for ν degrees of freedom (ν > 0; an
/// infinite ν gives the normal quantile). Bisection on the tail, ~1e-12: `statrs`'
/// `StudentsT::inverse_cdf` drifts for large ν (1.9996 instead of 2.0000 at ν = 10⁶, 95.45 %)
/// and is not monotonic for ν ≪ 1.
pub fn t_quantile_two_sided(p: f64, nu: f64) -> f64 {
    assert!(p > 0.0 && p < 1.0, "probability {p} outside (0, 1)");
    let nu = if nu.is_finite() { nu.max(1e-3) } else { 1e9 };
    let (mut lo, mut hi) = (0.0_f64, 1.0_f64);
    while t_two_sided_tail(hi, nu) > 1.0 - p {
        hi *= 2.0;
        if hi > 1e12 {
            return f64::INFINITY;
        }
    }
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if t_two_sided_tail(mid, nu) > 1.0 - p {
            lo = mid;
        } else {
            hi = mid;
        }
        if hi - lo < 1e-13 * hi {
            break;
        }
    }
    0.5 * (lo + hi)
}

/// GUM coverage factor for ≈95 % (p = 95.45 %) at ν_eff: t_p(ν_eff), → 2 as ν → ∞.
pub fn coverage_factor(nu_eff: f64) -> f64 {
    if !nu_eff.is_finite() || nu_eff > 1e7 {
        return 2.0;
    }
    t_quantile_two_sided(COVERAGE_P, nu_eff)
}

/// Welch–Satterthwaite: ν_eff = u_c⁴ / Σ uᵢ⁴/νᵢ over (variance uᵢ², νᵢ) pairs; terms
/// with infinite ν contribute nothing to the denominator. Returns ∞ when all do.
pub fn welch_satterthwaite(terms: impl IntoIterator<Item = (f64, f64)>) -> f64 {
    let (mut total, mut denom) = (0.0, 0.0);
    for (var, nu) in terms {
        total += var;
        if nu.is_finite() && var > 0.0 {
            denom += var * var / nu.max(1e-9);
        }
    }
    if denom == 0.0 {
        f64::INFINITY
    } else {
        total * total / denom
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two-sided 95 % and 99 % quantiles from the standard t table.
    #[test]
    fn t_quantiles_match_tables() {
        let table = [
            (0.95, 1.0, 12.706),
            (0.95, 2.0, 4.303),
            (0.95, 5.0, 2.571),
            (0.95, 10.0, 2.228),
            (0.95, 30.0, 2.042),
            (0.95, 120.0, 1.980),
            (0.99, 3.0, 5.841),
            (0.99, 20.0, 2.845),
            (0.90, 7.0, 1.895),
        ];
        for (p, nu, t) in table {
            let q = t_quantile_two_sided(p, nu);
            assert!((q - t).abs() < 6e-4, "t({p}, {nu}) = {q}, table {t}");
        }
        assert!((t_quantile_two_sided(0.95, f64::INFINITY) - 1.959_964).abs() < 1e-5);
    }

    /// GUM table G.2 (p = 95.45 %): ν = 1 → 13.97, 5 → 2.65, 10 → 2.28, 50 → 2.05, ∞ → 2.
    #[test]
    fn coverage_factor_matches_gum_table_g2() {
        for (nu, k) in [
            (1.0, 13.97),
            (5.0, 2.65),
            (10.0, 2.28),
            (20.0, 2.13),
            (50.0, 2.05),
        ] {
            assert!(
                (coverage_factor(nu) - k).abs() < 6e-3,
                "ν={nu}: {}",
                coverage_factor(nu)
            );
        }
        assert_eq!(coverage_factor(f64::INFINITY), 2.0);
        assert!((coverage_factor(1e6) - 2.0).abs() < 1e-4);
    }

    #[test]
    fn welch_satterthwaite_of_equal_terms_adds_dof() {
        let nu = welch_satterthwaite([(1.0, 4.0), (1.0, 4.0)]);
        assert!((nu - 8.0).abs() < 1e-12);
        assert!(welch_satterthwaite([(1.0, f64::INFINITY)]).is_infinite());
    }
}
