//! Elliptic integrals used by the magnet and guidewire models.
//!
//! - [`cel`]: Bulirsch's generalized complete elliptic integral, the form in which Derby & Olbert
//!   (Am. J. Phys. 78, 229 (2010)) give the exact field of a uniformly magnetized cylinder.
//! - [`carlson_rf`], [`carlson_rd`]: Carlson's symmetric integrals (DLMF §19.16, algorithms of
//!   DLMF §19.36 / Carlson 1995), from which the incomplete integrals [`ellip_f`] and [`ellip_e`]
//!   of the hard-magnetic elastica (thesis eq. 2.76, 2.81) are built.
//!
//! All functions are pure and allocation-free. They return NaN for arguments outside their domain
//! rather than panicking; callers validate their inputs first.

use std::f64::consts::FRAC_PI_2;

/// Relative tolerance of the iterations. The algorithms converge quadratically (cel) or with the
/// sixth power (Carlson), so this costs only one or two extra iterations over 1e-9 and keeps the
/// models well inside the 1e-9 agreement that the validation tests demand.
const TOLERANCE: f64 = 1e-13;

/// Upper bound on iterations; reached only for non-finite input.
const MAX_ITERATIONS: usize = 64;

/// Bulirsch's generalized complete elliptic integral
///
/// `cel(kc, p, c, s) = ∫₀^{π/2} (c cos²φ + s sin²φ) / ((cos²φ + p sin²φ) √(cos²φ + kc² sin²φ)) dφ`
///
/// (Bulirsch 1969, in the form of Derby & Olbert 2010, with the `p ≤ 0` branch kept for
/// completeness). `kc` must be non-zero.
pub fn cel(kc: f64, p: f64, c: f64, s: f64) -> f64 {
    if kc == 0.0 || !kc.is_finite() || !p.is_finite() {
        return f64::NAN;
    }
    let mut k = kc.abs();
    let mut em = 1.0;
    let (mut pp, mut cc, mut ss);
    if p > 0.0 {
        pp = p.sqrt();
        cc = c;
        ss = s / pp;
    } else {
        let mut f = kc * kc;
        let mut q = 1.0 - f;
        let g = 1.0 - p;
        f -= p;
        q *= s - c * p;
        pp = (f / g).sqrt();
        cc = (c - s) / g;
        ss = -q / (g * g * pp) + cc * pp;
    }
    let mut f = cc;
    cc += ss / pp;
    let mut g = k / pp;
    ss = 2.0 * (ss + f * g);
    pp += g;
    g = em;
    em += k;
    let mut kk = k;
    let mut iterations = 0;
    while (g - k).abs() > g * TOLERANCE && iterations < MAX_ITERATIONS {
        k = 2.0 * kk.sqrt();
        kk = k * em;
        f = cc;
        cc += ss / pp;
        g = kk / pp;
        ss = 2.0 * (ss + f * g);
        pp += g;
        g = em;
        em += k;
        iterations += 1;
    }
    FRAC_PI_2 * (ss + cc * em) / (em * (em + pp))
}

/// Carlson's `R_F(x, y, z) = ½ ∫₀^∞ dt / √((t+x)(t+y)(t+z))` for `x, y, z ≥ 0`, at most one zero
/// (DLMF 19.16.1; duplication algorithm of DLMF 19.36.1).
pub fn carlson_rf(x: f64, y: f64, z: f64) -> f64 {
    if x < 0.0 || y < 0.0 || z < 0.0 || (x + y).min(x + z).min(y + z) == 0.0 {
        return f64::NAN;
    }
    let (mut x, mut y, mut z) = (x, y, z);
    for _ in 0..MAX_ITERATIONS {
        let mean = (x + y + z) / 3.0;
        let dx = 1.0 - x / mean;
        let dy = 1.0 - y / mean;
        let dz = 1.0 - z / mean;
        if dx.abs().max(dy.abs()).max(dz.abs()) < 1e-4 {
            // Fifth-order series (DLMF 19.36.1); the error is below 1e-4^6 / 4 ≈ 2.5e-25.
            let e2 = dx * dy - dz * dz;
            let e3 = dx * dy * dz;
            return (1.0 - e2 / 10.0 + e3 / 14.0 + e2 * e2 / 24.0 - 3.0 * e2 * e3 / 44.0)
                / mean.sqrt();
        }
        let (sx, sy, sz) = (x.sqrt(), y.sqrt(), z.sqrt());
        let lambda = sx * (sy + sz) + sy * sz;
        x = (x + lambda) / 4.0;
        y = (y + lambda) / 4.0;
        z = (z + lambda) / 4.0;
    }
    f64::NAN
}

/// Carlson's `R_D(x, y, z) = 3/2 ∫₀^∞ dt / ((t+z) √((t+x)(t+y)(t+z)))` for `x, y ≥ 0` (not both
/// zero) and `z > 0` (DLMF 19.16.5; algorithm of Carlson 1995, Numer. Algorithms 10, 13–26).
pub fn carlson_rd(x: f64, y: f64, z: f64) -> f64 {
    if x < 0.0 || y < 0.0 || z <= 0.0 || x + y == 0.0 {
        return f64::NAN;
    }
    let (mut x, mut y, mut z) = (x, y, z);
    let mut sum = 0.0;
    let mut factor = 1.0;
    for _ in 0..MAX_ITERATIONS {
        let mean = (x + y + 3.0 * z) / 5.0;
        let dx = 1.0 - x / mean;
        let dy = 1.0 - y / mean;
        let dz = 1.0 - z / mean;
        if dx.abs().max(dy.abs()).max(dz.abs()) < 1e-4 {
            let ea = dx * dy;
            let eb = dz * dz;
            let ec = ea - eb;
            let ed = ea - 6.0 * eb;
            let ee = ed + ec + ec;
            let series = 1.0
                + ed * (-3.0 / 14.0 + 9.0 / 88.0 * ed - 9.0 / 52.0 * dz * ee)
                + dz * (ee / 6.0 + dz * (-9.0 / 22.0 * ec + dz * 3.0 / 26.0 * ea));
            return 3.0 * sum + factor * series / (mean * mean.sqrt());
        }
        let (sx, sy, sz) = (x.sqrt(), y.sqrt(), z.sqrt());
        let lambda = sx * (sy + sz) + sy * sz;
        sum += factor / (sz * (z + lambda));
        factor /= 4.0;
        x = (x + lambda) / 4.0;
        y = (y + lambda) / 4.0;
        z = (z + lambda) / 4.0;
    }
    f64::NAN
}

/// Incomplete elliptic integral of the first kind `F(α, k) = ∫₀^α dθ / √(1 − k² sin²θ)`,
/// for `0 ≤ α ≤ π/2` and `k² sin²α ≤ 1` (DLMF 19.25.5).
pub fn ellip_f(alpha: f64, k: f64) -> f64 {
    let (s, c) = alpha.sin_cos();
    if s == 0.0 {
        return 0.0;
    }
    s * carlson_rf(c * c, 1.0 - k * k * s * s, 1.0)
}

/// Incomplete elliptic integral of the second kind `E(α, k) = ∫₀^α √(1 − k² sin²θ) dθ`,
/// for `0 ≤ α ≤ π/2` and `k² sin²α ≤ 1` (DLMF 19.25.9).
pub fn ellip_e(alpha: f64, k: f64) -> f64 {
    let (s, c) = alpha.sin_cos();
    if s == 0.0 {
        return 0.0;
    }
    let cc = c * c;
    let dd = 1.0 - k * k * s * s;
    let mut e = s * carlson_rf(cc, dd, 1.0);
    if k != 0.0 {
        e -= k * k * s * s * s * carlson_rd(cc, dd, 1.0) / 3.0;
    }
    e
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Composite Simpson quadrature, as an independent reference for the closed algorithms.
    fn simpson(f: impl Fn(f64) -> f64, a: f64, b: f64, n: usize) -> f64 {
        let n = n + n % 2;
        let h = (b - a) / n as f64;
        let mut sum = f(a) + f(b);
        for i in 1..n {
            let w = if i % 2 == 1 { 4.0 } else { 2.0 };
            sum += w * f(a + i as f64 * h);
        }
        sum * h / 3.0
    }

    #[test]
    fn cel_matches_its_defining_integral() {
        for &(kc, p, c, s) in &[
            (0.3, 1.0, 1.0, -1.0),
            (0.7, 0.25, 1.0, 0.5),
            (0.05, 0.9, 1.0, 0.95),
            (1.0, 1.0, 1.0, 1.0),
            (0.5, 2.0, 0.3, 0.7),
        ] {
            let reference = simpson(
                |phi: f64| {
                    let (sn, cs) = phi.sin_cos();
                    (c * cs * cs + s * sn * sn)
                        / ((cs * cs + p * sn * sn) * (cs * cs + kc * kc * sn * sn).sqrt())
                },
                0.0,
                FRAC_PI_2,
                20_000,
            );
            let got = cel(kc, p, c, s);
            assert!(
                (got - reference).abs() <= 1e-10 * reference.abs().max(1.0),
                "cel({kc},{p},{c},{s}) = {got}, quadrature {reference}"
            );
        }
    }

    #[test]
    fn complete_integrals_match_known_values() {
        // K(k = sin 45°) = 1.854074677301372 and E(k = sin 45°) = 1.350643881047675 (DLMF 19.2).
        let k = std::f64::consts::FRAC_1_SQRT_2;
        assert!((ellip_f(FRAC_PI_2, k) - 1.854_074_677_301_372).abs() < 1e-14);
        assert!((ellip_e(FRAC_PI_2, k) - 1.350_643_881_047_675).abs() < 1e-14);
        // cel(kc, 1, 1, 1) = K(k) with k² = 1 − kc².
        assert!((cel(k, 1.0, 1.0, 1.0) - 1.854_074_677_301_372).abs() < 1e-13);
        assert!(ellip_f(0.0, 0.5) == 0.0 && ellip_e(0.0, 0.5) == 0.0);
    }

    #[test]
    fn incomplete_integrals_match_quadrature() {
        for &(alpha, k) in &[(0.3, 0.2), (1.0, 0.9), (1.5, 0.999), (0.7, 0.0)] {
            let f_ref = simpson(
                |t: f64| 1.0 / (1.0 - k * k * t.sin().powi(2)).sqrt(),
                0.0,
                alpha,
                20_000,
            );
            let e_ref = simpson(
                |t: f64| (1.0 - k * k * t.sin().powi(2)).sqrt(),
                0.0,
                alpha,
                20_000,
            );
            assert!((ellip_f(alpha, k) - f_ref).abs() < 1e-11, "F({alpha},{k})");
            assert!((ellip_e(alpha, k) - e_ref).abs() < 1e-11, "E({alpha},{k})");
        }
    }

    #[test]
    fn out_of_domain_is_nan_not_panic() {
        assert!(cel(0.0, 1.0, 1.0, 1.0).is_nan());
        assert!(carlson_rf(-1.0, 1.0, 1.0).is_nan());
        assert!(carlson_rd(1.0, 1.0, 0.0).is_nan());
        assert!(carlson_rf(f64::NAN, 1.0, 1.0).is_nan());
    }
}
