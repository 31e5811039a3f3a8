//! Small statistics kit: Student-t quantiles (for the coverage factor), the regularised
//! incomplete beta function behind them, and Welch–Satterthwaite.

use std::f64::consts::PI;

/// Coverage probability whose normal quantile is exactly 2 (2Φ(2) − 1 = erf(√2)), so the
/// coverage factor tends to k = 2 when the effective degrees of freedom are large (GUM G.3).
pub const COVERAGE_P: f64 = 0.954_499_736_103_642;

/// ln Γ(x), x > 0 (Lanczos, g = 7, n = 9; relative error ~1e-15).
pub fn ln_gamma(x: f64) -> f64 {
    const C: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        // Reflection.
        return (PI / (PI * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut a = C[0];
    let t = x + 7.5;
    for (i, c) in C.iter().enumerate().skip(1) {
        a += c / (x + i as f64);
    }
    0.5 * (2.0 * PI).ln() + (x + 0.5) * t.ln() - t + a.ln()
}

/// Continued fraction of the incomplete beta (modified Lentz).
fn beta_cf(a: f64, b: f64, x: f64) -> f64 {
    const TINY: f64 = 1e-300;
    let (qab, qap, qam) = (a + b, a + 1.0, a - 1.0);
    let mut c = 1.0;
    let mut d = 1.0 - qab * x / qap;
    if d.abs() < TINY {
        d = TINY;
    }
    d = 1.0 / d;
    let mut h = d;
    for m in 1..10_000 {
        let m = f64::from(m);
        let m2 = 2.0 * m;
        let aa = m * (b - m) * x / ((qam + m2) * (a + m2));
        d = 1.0 + aa * d;
        if d.abs() < TINY {
            d = TINY;
        }
        c = 1.0 + aa / c;
        if c.abs() < TINY {
            c = TINY;
        }
        d = 1.0 / d;
        h *= d * c;
        let aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2));
        d = 1.0 + aa * d;
        if d.abs() < TINY {
            d = TINY;
        }
        c = 1.0 + aa / c;
        if c.abs() < TINY {
            c = TINY;
        }
        d = 1.0 / d;
        let del = d * c;
        h *= del;
        if (del - 1.0).abs() < 1e-15 {
            break;
        }
    }
    h
}

/// Regularised incomplete beta I_x(a, b).
pub fn inc_beta(a: f64, b: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x >= 1.0 {
        return 1.0;
    }
    let ln_bt = ln_gamma(a + b) - ln_gamma(a) - ln_gamma(b) + a * x.ln() + b * (1.0 - x).ln();
    let bt = ln_bt.exp();
    if x < (a + 1.0) / (a + b + 2.0) {
        bt * beta_cf(a, b, x) / a
    } else {
        1.0 - bt * beta_cf(b, a, 1.0 - x) / b
    }
}

/// Two-sided tail P(|T| > t) of Student's t with ν degrees of freedom (t ≥ 0).
pub fn t_two_sided_tail(t: f64, nu: f64) -> f64 {
    inc_beta(0.5 * nu, 0.5, nu / (nu + t * t))
}

/// Two-sided quantile: the t with P(|T| ≤ t) = p for ν degrees of freedom (ν > 0; an
/// infinite ν gives the normal quantile). Bisection on the incomplete beta, ~1e-12.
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

    #[test]
    fn ln_gamma_matches_factorials() {
        for (n, f) in [(1.0, 1.0_f64), (2.0, 1.0), (5.0, 24.0), (10.0, 362_880.0)] {
            assert!((ln_gamma(n) - f.ln()).abs() < 1e-12, "Γ({n})");
        }
        assert!((ln_gamma(0.5) - PI.sqrt().ln()).abs() < 1e-12);
    }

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
