//! The paper's probabilistic guarantee ("Safety guarantees"): one-sided Chebyshev with the
//! measured spread split into control and noise, and a union bound over the agents.
//!
//! P[τ − Eτ ≥ kσ] ≤ 1/(2k²). With σ_M² = σ_c² + σ_n², α_c = σ_c/σ_M, α_n = σ_n/σ_M, an agent that
//! controls away by κ_c·α_c·σ_M leaves its margin with probability ≤ 1/(2κ_n²),
//! κ_n = (k + κ_c·α_c)/α_n; over m agents, δ = m/(2κ_n²).

use serde::Serialize;

/// κ_n for a margin of `k` measured standard deviations.
pub fn kappa_n(k: f64, alpha_c: f64, kappa_c: f64) -> f64 {
    let alpha_n = (1.0 - alpha_c * alpha_c).sqrt();
    (k + kappa_c * alpha_c) / alpha_n
}

/// The union bound over `agents`, capped at 1 (a probability).
pub fn union_delta(agents: u32, kappa_n: f64) -> f64 {
    if agents == 0 {
        return 0.0;
    }
    (agents as f64 / (2.0 * kappa_n * kappa_n)).min(1.0)
}

/// The guarantee's numbers for one margin: the split of the spread, κ_n and δ (module docs).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Certificate {
    pub(crate) sigma_m: f64,
    pub(crate) sigma_c: f64,
    pub(crate) sigma_n: f64,
    /// α_c = σ_c/σ_M: the share of the spread that is the agents' control.
    pub alpha_c: f64,
    /// α_n = σ_n/σ_M = √(1 − α_c²): the share that is noise.
    pub alpha_n: f64,
    pub(crate) k: f64,
    pub(crate) kappa_c: f64,
    /// κ_n = (k + κ_c·α_c)/α_n: how far, in σ_n, noise must move an agent out of its margin.
    pub kappa_n: f64,
    /// m, the agents the union bound runs over.
    pub agents: u32,
    /// Bound on one agent leaving its margin: 1/(2κ_n²).
    pub per_agent: f64,
    /// δ = m/(2κ_n²), capped at 1: the bound on any agent leaving its margin.
    pub delta: f64,
}

/// Why a certificate could not be computed from the inputs given.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CertificateError {
    /// A σ is zero, negative or not finite.
    #[error("sigma-m, sigma-c and sigma-n must be positive and finite")]
    NotPositive,
    /// σ_c² + σ_n² differs from σ_M² by more than 1%.
    #[error("sigma-c² + sigma-n² = {sum} must equal sigma-m² = {m2} (within 1%)")]
    Inconsistent {
        /// σ_c² + σ_n².
        sum: f64,
        /// σ_M².
        m2: f64,
    },
    /// k or κ_c is negative or not finite.
    #[error("k and kappa-c must be non-negative and finite")]
    Negative,
}

/// The certificate for measured σ_M, σ_c, σ_n (σ_c² + σ_n² = σ_M²), a margin of k·σ_M and a
/// control of κ_c·σ_c, over `agents` agents.
pub fn certificate(
    sigma_m: f64,
    sigma_c: f64,
    sigma_n: f64,
    k: f64,
    kappa_c: f64,
    agents: u32,
) -> Result<Certificate, CertificateError> {
    if ![sigma_m, sigma_c, sigma_n].iter().all(|s| s.is_finite() && *s > 0.0) {
        return Err(CertificateError::NotPositive);
    }
    if !(k.is_finite() && k >= 0.0 && kappa_c.is_finite() && kappa_c >= 0.0) {
        return Err(CertificateError::Negative);
    }
    let (sum, m2) = (sigma_c * sigma_c + sigma_n * sigma_n, sigma_m * sigma_m);
    if (sum - m2).abs() > 0.01 * m2 {
        return Err(CertificateError::Inconsistent { sum, m2 });
    }
    let (alpha_c, alpha_n) = (sigma_c / sigma_m, sigma_n / sigma_m);
    let kn = (k + kappa_c * alpha_c) / alpha_n;
    Ok(Certificate {
        sigma_m,
        sigma_c,
        sigma_n,
        alpha_c,
        alpha_n,
        k,
        kappa_c,
        kappa_n: kn,
        agents,
        per_agent: union_delta(1, kn),
        delta: union_delta(agents, kn),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn papers_example_gives_kappa_n_7_67() {
        let c = certificate(5.0, 4.0, 3.0, 3.0, 2.0, 1).unwrap();
        assert!((c.kappa_n - 23.0 / 3.0).abs() < 1e-12, "{}", c.kappa_n);
        assert!((c.delta - 1.0 / (2.0 * (23.0f64 / 3.0).powi(2))).abs() < 1e-15);
        let five = certificate(5.0, 4.0, 3.0, 3.0, 2.0, 5).unwrap();
        assert!((five.delta - 5.0 * c.delta).abs() < 1e-15);
        assert!((kappa_n(3.0, 0.8, 2.0) - c.kappa_n).abs() < 1e-12);
    }

    #[test]
    fn inconsistent_or_bad_inputs_are_errors() {
        assert!(matches!(
            certificate(5.0, 4.0, 4.0, 3.0, 2.0, 1),
            Err(CertificateError::Inconsistent { .. })
        ));
        assert_eq!(certificate(0.0, 4.0, 3.0, 3.0, 2.0, 1), Err(CertificateError::NotPositive));
        assert_eq!(certificate(5.0, 4.0, 3.0, -1.0, 2.0, 1), Err(CertificateError::Negative));
    }

    #[test]
    fn delta_is_a_probability() {
        assert_eq!(union_delta(1000, 1.0), 1.0);
        assert_eq!(union_delta(0, 1.0), 0.0);
    }
}
