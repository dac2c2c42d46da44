//! The Clopper–Pearson interval the audit reports collisions with (study/interval.rs),
//! against values published elsewhere (R's `binom.test`) and the closed form at k = 0.

use junction::study::interval::clopper_pearson;

#[test]
fn zero_events_give_the_rule_of_three_bound() {
    // k = 0: hi = 1 − (α/2)^(1/n) exactly.
    let (lo, hi) = clopper_pearson(0, 20_000, 0.05);
    assert_eq!(lo, 0.0);
    let exact = 1.0 - 0.025f64.powf(1.0 / 20_000.0);
    assert!((hi - exact).abs() < 1e-9 * exact.max(1e-12) + 1e-12, "{hi} vs {exact}");
}

#[test]
fn matches_published_values() {
    // R: binom.test(5, 100)$conf.int = 0.01643 0.11284; binom.test(1, 10) = 0.00253 0.44502.
    let (lo, hi) = clopper_pearson(5, 100, 0.05);
    assert!((lo - 0.016_431).abs() < 1e-5 && (hi - 0.112_836).abs() < 1e-5, "{lo} {hi}");
    let (lo, hi) = clopper_pearson(1, 10, 0.05);
    assert!((lo - 0.002_529).abs() < 1e-5 && (hi - 0.445_016).abs() < 1e-5, "{lo} {hi}");
    let (lo, hi) = clopper_pearson(10, 10, 0.05);
    assert!((lo - 0.691_503).abs() < 1e-5 && hi == 1.0, "{lo} {hi}");
}

#[test]
fn large_counts_stay_inside_and_around_the_estimate() {
    let (lo, hi) = clopper_pearson(12_672, 40_000, 0.05);
    let p = 12_672.0 / 40_000.0;
    assert!(lo < p && p < hi && hi - lo < 0.01, "{lo} {p} {hi}");
}
