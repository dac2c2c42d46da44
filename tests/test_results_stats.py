"""scripts/results_stats.py against rliable (Agarwal et al., NeurIPS 2021), the oracle: the same
aggregates (mean, IQM) exactly, the same stratified-bootstrap intervals within bootstrap noise,
the same probability of improvement; Clopper–Pearson against its closed forms and scipy; the
hierarchical bootstrap against the naive paired one; the CLI on a synthetic and a real sweep."""

from __future__ import annotations

import csv
import importlib.util
import json
import math
import os
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]

# Resamples for the comparisons with rliable, and the tolerance on each interval end: a share of
# rliable's interval width. With 5,000 resamples a percentile end's Monte Carlo error is ~1-2 %
# of the width, so two independent bootstraps differ by ~2-3 %; 8 % is ~3-4 SD.
ORACLE_REPS = 5000
END_TOLERANCE = 0.08


def _load() -> ModuleType:
    spec = importlib.util.spec_from_file_location(
        "results_stats", REPO / "scripts" / "results_stats.py"
    )
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["results_stats"] = mod  # its dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


rs = _load()


@pytest.fixture(scope="module")
def rliable() -> tuple[ModuleType, ModuleType]:
    pytest.importorskip("rliable", reason="rliable is a dev dependency (make setup)")
    from rliable import library, metrics

    return library, metrics


def _scores(shape: tuple[int, int], seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.normal(size=shape) * rng.uniform(0.5, 2.0, size=shape[1]) + np.arange(shape[1])


# ---------------------------------------------------------------------------------------------
# Aggregates and their intervals: rliable
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("shape", [(3, 1), (5, 1), (4, 2), (10, 5), (7, 3), (1, 4)])
def test_mean_and_iqm_equal_rliable_exactly(rliable, shape: tuple[int, int]) -> None:
    _, metrics = rliable
    x = _scores(shape, seed=sum(shape))
    assert rs.aggregate_mean(x) == float(metrics.aggregate_mean(x))
    assert rs.iqm(x) == float(metrics.aggregate_iqm(x))


def test_iqm_with_fewer_than_four_runs_is_the_mean() -> None:
    x = np.array([[1.0], [2.0], [10.0]])
    assert rs.iqm(x) == pytest.approx(13 / 3)
    assert rs.iqm(np.array([1.0, 2.0, 3.0, 100.0])) == 2.5


@pytest.mark.parametrize("statistic", ["mean", "iqm"])
@pytest.mark.parametrize("shape", [(10, 5), (5, 1)])
def test_stratified_bootstrap_interval_agrees_with_rliable(
    rliable, statistic: str, shape: tuple[int, int]
) -> None:
    library, metrics = rliable
    x = _scores(shape, seed=7)
    func = {"mean": metrics.aggregate_mean, "iqm": metrics.aggregate_iqm}[statistic]
    np.random.seed(1234)  # rliable's StratifiedBootstrap draws from numpy's global generator
    points, intervals = library.get_interval_estimates(
        {"x": x}, lambda s: np.array([func(s)]), reps=ORACLE_REPS
    )
    lo_ref, hi_ref = (float(v) for v in np.asarray(intervals["x"]).ravel())
    ours = rs.stratified_bootstrap(x, statistic, ORACLE_REPS, np.random.default_rng(99))
    assert ours.point == float(np.asarray(points["x"]).ravel()[0])
    width = hi_ref - lo_ref
    assert width > 0
    assert abs(ours.low - lo_ref) <= END_TOLERANCE * width, (ours, lo_ref, hi_ref)
    assert abs(ours.high - hi_ref) <= END_TOLERANCE * width, (ours, lo_ref, hi_ref)


def test_stratified_bootstrap_resamples_within_each_task_only() -> None:
    # Two tasks far apart: were runs mixed across tasks the per-task mean would move a lot.
    x = np.stack([np.zeros(6), np.full(6, 100.0)], axis=1)
    x[:, 0] += np.arange(6)
    e = rs.stratified_bootstrap(x, "mean", 2000, np.random.default_rng(0))
    # Only task 0 varies: the mean of the task means lies in [50, 52.5].
    assert 50.0 <= e.low <= e.point <= e.high <= 52.5


def test_a_single_run_has_a_degenerate_interval() -> None:
    e = rs.stratified_bootstrap(np.array([0.3]), "mean", 500, np.random.default_rng(0))
    assert (e.point, e.low, e.high, e.n) == (0.3, 0.3, 0.3, 1)


# ---------------------------------------------------------------------------------------------
# Probability of improvement: rliable
# ---------------------------------------------------------------------------------------------
def test_probability_of_improvement_equals_rliable(rliable) -> None:
    _, metrics = rliable
    rng = np.random.default_rng(3)
    # Integer scores: ties, which count ½.
    x = rng.integers(0, 5, size=(5, 3)).astype(float)
    y = rng.integers(0, 5, size=(4, 3)).astype(float)
    assert rs.probability_of_improvement(x, y) == pytest.approx(
        float(metrics.probability_of_improvement(x, y)), abs=1e-12
    )
    # Continuous scores, and a task where both are the same (rliable: ½).
    x, y = rng.normal(size=(6, 4)), rng.normal(0.5, 1, size=(3, 4))
    y2 = np.concatenate([y, x[:3, :1]], axis=1)
    x2 = np.concatenate([x, x[:, :1]], axis=1)[:3]
    for a, b in ((x, y), (y, x), (x2, y2)):
        assert rs.probability_of_improvement(a, b) == pytest.approx(
            float(metrics.probability_of_improvement(a, b)), abs=1e-12
        )
    assert rs.probability_of_improvement(x, x) == 0.5


def test_probability_of_improvement_interval_agrees_with_rliable(rliable) -> None:
    library, metrics = rliable
    rng = np.random.default_rng(5)
    # Two tasks: rliable runs scipy.stats.mannwhitneyu per task and resample (slow).
    x, y = rng.normal(0.4, 1, size=(10, 2)), rng.normal(0, 1, size=(8, 2))
    np.random.seed(4321)
    points, intervals = library.get_interval_estimates(
        {"xy": [x, y]}, lambda a, b: np.array([metrics.probability_of_improvement(a, b)]),
        reps=ORACLE_REPS,
    )  # fmt: skip
    lo_ref, hi_ref = (float(v) for v in np.asarray(intervals["xy"]).ravel())
    ours = rs.probability_of_improvement_ci(x, y, ORACLE_REPS, np.random.default_rng(1))
    assert ours.point == pytest.approx(float(np.asarray(points["xy"]).ravel()[0]), abs=1e-12)
    width = hi_ref - lo_ref
    assert abs(ours.low - lo_ref) <= END_TOLERANCE * width, (ours, lo_ref, hi_ref)
    assert abs(ours.high - hi_ref) <= END_TOLERANCE * width, (ours, lo_ref, hi_ref)


# ---------------------------------------------------------------------------------------------
# Clopper–Pearson
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [1, 7, 40, 120, 3000, 100_000])
def test_clopper_pearson_closed_forms(n: int) -> None:
    alpha = 0.05
    lo, hi = rs.clopper_pearson(0, n)
    assert lo == 0.0
    assert hi == pytest.approx(1 - (alpha / 2) ** (1 / n), rel=1e-10)
    lo, hi = rs.clopper_pearson(n, n)
    assert hi == 1.0
    assert lo == pytest.approx((alpha / 2) ** (1 / n), rel=1e-10)


def test_clopper_pearson_is_symmetric_and_exact() -> None:
    for k, n in ((1, 10), (4, 120), (17, 40), (250, 1000)):
        lo, hi = rs.clopper_pearson(k, n)
        lo2, hi2 = rs.clopper_pearson(n - k, n)
        assert lo == pytest.approx(1 - hi2, abs=1e-12) and hi == pytest.approx(1 - lo2, abs=1e-12)
        # The defining equations: P(X >= k | lower) = P(X <= k | upper) = 2.5 %.
        assert 1 - rs.binomial_cdf(k - 1, n, lo) == pytest.approx(0.025, abs=1e-10)
        assert rs.binomial_cdf(k, n, hi) == pytest.approx(0.025, abs=1e-10)
    with pytest.raises(ValueError):
        rs.clopper_pearson(3, 2)


def test_clopper_pearson_equals_scipy_beta_quantiles() -> None:
    stats = pytest.importorskip("scipy.stats")
    for k, n in ((0, 40), (1, 40), (4, 120), (3, 30000), (200, 30000), (39, 40), (12, 12)):
        lo, hi = rs.clopper_pearson(k, n)
        lo_ref = 0.0 if k == 0 else float(stats.beta.ppf(0.025, k, n - k + 1))
        hi_ref = 1.0 if k == n else float(stats.beta.ppf(0.975, k + 1, n - k))
        assert lo == pytest.approx(lo_ref, rel=1e-8, abs=1e-14), (k, n)
        assert hi == pytest.approx(hi_ref, rel=1e-8, abs=1e-14), (k, n)
        for p in (0.001, 0.1, 0.5):
            assert rs.binomial_cdf(k, n, p) == pytest.approx(
                float(stats.binom.cdf(k, n, p)), rel=1e-9, abs=1e-300
            )


# ---------------------------------------------------------------------------------------------
# The hierarchical paired bootstrap
# ---------------------------------------------------------------------------------------------
TRUE_DIFFERENCE = 0.5


def _seed_effect_fixture(seed_sd: float, seed: int = 11) -> tuple[np.ndarray, np.ndarray]:
    """Two policies, 8 training seeds each, 300 evaluation episodes shared by both: a large
    per-episode effect (the traffic, common to both: pairing removes it), a per-training-seed
    offset of SD `seed_sd`, a small trial noise; X is better by TRUE_DIFFERENCE."""
    rng = np.random.default_rng(seed)
    episodes = rng.normal(0, 3, size=300)
    x = TRUE_DIFFERENCE + episodes + rng.normal(0, seed_sd, size=(8, 1))
    y = episodes + rng.normal(0, seed_sd, size=(8, 1))
    return x + rng.normal(0, 0.3, size=x.shape), y + rng.normal(0, 0.3, size=y.shape)


def test_hierarchical_interval_holds_the_seed_spread() -> None:
    x, y = _seed_effect_fixture(seed_sd=1.0)
    hier = rs.hierarchical_paired_difference(x, y, 2000, np.random.default_rng(0))
    naive = rs.naive_paired_difference(x, y, 2000, np.random.default_rng(0))
    assert hier.point == pytest.approx(naive.point)
    assert hier.point == pytest.approx(x.mean() - y.mean())
    # The naive interval only sees the trial noise (its width ~ 4 * 0.3 * sqrt(2/8/300)); the
    # hierarchical one the seed spread (~ 4 * sqrt(2/8)).
    assert hier.high - hier.low > 5 * (naive.high - naive.low)
    assert hier.contains(TRUE_DIFFERENCE), hier
    assert not naive.contains(TRUE_DIFFERENCE), naive  # overconfident: the seeds' luck


def test_hierarchical_interval_without_seed_effect_is_the_paired_one() -> None:
    x, y = _seed_effect_fixture(seed_sd=0.0)
    hier = rs.hierarchical_paired_difference(x, y, 4000, np.random.default_rng(0))
    naive = rs.naive_paired_difference(x, y, 4000, np.random.default_rng(0))
    assert hier.contains(TRUE_DIFFERENCE) and naive.contains(TRUE_DIFFERENCE)
    ratio = (hier.high - hier.low) / (naive.high - naive.low)
    assert 0.8 < ratio < 2.0, ratio
    # Unpaired trials would carry the episodes' SD of 3: the pairing keeps it out.
    assert hier.high - hier.low < 0.5


def test_hierarchical_difference_with_a_single_baseline_run_and_nan_trials() -> None:
    x, y = _seed_effect_fixture(seed_sd=0.5)
    x[:, :20] = np.nan  # trials that timed out do not count in "d, went"
    e = rs.hierarchical_paired_difference(x, y[:1], 1000, np.random.default_rng(0))
    assert math.isfinite(e.low) and e.low <= e.point <= e.high
    assert e.point == pytest.approx(np.nanmean(x[:, 20:], axis=1).mean() - y[0].mean())


def test_bootstraps_are_deterministic_given_the_seed() -> None:
    x, y = _seed_effect_fixture(seed_sd=1.0)
    a = rs.hierarchical_paired_difference(x, y, 300, rs.rng_for(0, "a", "b"))
    b = rs.hierarchical_paired_difference(x, y, 300, rs.rng_for(0, "a", "b"))
    c = rs.hierarchical_paired_difference(x, y, 300, rs.rng_for(0, "a", "c"))
    assert a == b and a != c


# ---------------------------------------------------------------------------------------------
# A synthetic sweep folder, and the CLI
# ---------------------------------------------------------------------------------------------
HEADER = "trial,seed,agent,outcome,min_distance,braking_steps,ego_braking_steps,decision_steps"
HEADER += ",time_to_go,return"


def _write_trials(path: Path, rng: np.random.Generator, p_timeout: float, p_crash: float) -> None:
    rows = [HEADER]
    for s in range(60):
        u = rng.uniform()
        outcome = (
            "timeout" if u < p_timeout else "collision" if u < p_timeout + p_crash else "success"
        )
        d = 0.0 if outcome == "collision" else float(rng.uniform(2, 50))
        go = "" if outcome == "timeout" else str(int(rng.integers(0, 20)))
        dec = 100 if outcome == "timeout" else int(go) + 1
        rows.append(f"{s},{s},0,{outcome},{d:.4f},{rng.integers(0, 9)},0,{dec},{go},0.5")
    path.write_text("\n".join(rows) + "\n")


def make_synthetic_sweep(out: Path, densities=(0.1, 0.2), seeds=(1, 2, 3, 4, 5)) -> Path:
    rng = np.random.default_rng(2021)
    (out / "cells").mkdir(parents=True)
    spec = f"densities = {list(densities)}\nz = [-5.0]\nseeds = {list(seeds)}\n"
    spec += "margins = [0.0, 2.0]\neval_episodes = 60\neval_seed = 0\nbraking = true\n"
    (out / "sweep.toml").write_text(spec)
    for d in densities:
        cid = f"d{d:g}-baselines"
        (out / "cells" / cid).mkdir()
        results = []
        for pol, m in (("random", 0.0), ("go-when-safe", 0.0), ("go-when-safe", 2.0)):
            name = f"eval-{pol}-m{m:g}.csv"
            _write_trials(out / "cells" / cid / name, rng, 0.02, 0.05 if pol == "random" else 0.0)
            results.append({"policy": pol, "margin": m, "trials": name})
        cell = {"id": cid, "cell": {"density": d, "kind": "baselines"}, "results": results}
        (out / "cells" / cid / "cell.json").write_text(json.dumps(cell))
        for kind, pol in (("net_b", "net-b"), ("net_m", "net-m-5")):
            for s in seeds:
                cid = f"d{d:g}-{pol}-s{s}"
                (out / "cells" / cid).mkdir()
                _write_trials(out / "cells" / cid / f"eval-{pol}.csv", rng, 0.05 * s / 3, 0.01)
                res = [{"policy": pol, "margin": 0.0, "seed": s, "trials": f"eval-{pol}.csv"}]
                cell = {"id": cid, "cell": {"density": d, "kind": kind, "seed": s}, "results": res}
                (out / "cells" / cid / "cell.json").write_text(json.dumps(cell))
    return out


def _csv_means(path: Path) -> dict[str, float]:
    with path.open() as f:
        rows = list(csv.DictReader(f))
    went = [r for r in rows if r["outcome"] != "timeout"]
    n = len(rows)
    return {
        "success": sum(r["outcome"] == "success" for r in rows) / n,
        "collision": sum(r["outcome"] == "collision" for r in rows) / n,
        "timeout": (n - len(went)) / n,
        "d_went": sum(float(r["min_distance"]) for r in went) / len(went),
        "d_all": sum(float(r["min_distance"]) for r in went) / n,
        "braking": sum(float(r["braking_steps"]) for r in rows) / n,
        "decision": sum(float(r["decision_steps"]) for r in rows) / n,
    }


def test_synthetic_sweep(tmp_path: Path) -> None:
    sweep_dir = make_synthetic_sweep(tmp_path / "sweep")
    sweep = rs.read_sweep(sweep_dir)
    assert sweep.densities == [0.1, 0.2]
    pols = sweep.policies[0.1]
    assert sorted(pols) == [
        "go-when-safe m=0",
        "go-when-safe m=2",
        "net-b",
        "net-m-5",
        "random m=0",
    ]
    assert rs.main_pairs(pols) == [
        ("net-m-5", "net-b"),
        ("net-b", "go-when-safe m=0"), ("net-m-5", "go-when-safe m=0"),
        ("net-b", "random m=0"), ("net-m-5", "random m=0"),
    ]  # fmt: skip
    # Run-level scores are the CSVs' means, with a timeout counting 0 m in d, all.
    for s in (1, 2, 3, 4, 5):
        expect = _csv_means(sweep_dir / "cells" / f"d0.1-net-b-s{s}" / "eval-net-b.csv")
        for key, v in expect.items():
            assert pols["net-b"].scores(key)[s - 1] == pytest.approx(v), (s, key)
    stats = rs.analyse_density(pols, reps=500)
    mean = stats.aggregates[("net-b", "timeout", "mean")]
    assert mean.point == pytest.approx(np.mean(pols["net-b"].scores("timeout")))
    assert mean.n == 5 and mean.low <= mean.point <= mean.high
    rare = stats.rare[("net-b", "timeout")]
    assert rare.trials == 300 and (rare.low, rare.high) == rs.clopper_pearson(rare.events, 300)
    assert stats.rare[("go-when-safe m=0", "collision")].events == 0
    assert set(stats.differences) == {(x, y, k) for x, y in stats.pairs for k in rs.METRIC_KEYS}
    every = rs.analyse_all(sweep, reps=500)
    assert every is not None
    e = every.aggregates[("net-m-5", "d_all", "mean")]
    per_density = [np.mean(sweep.policies[d]["net-m-5"].scores("d_all")) for d in (0.1, 0.2)]
    assert e.point == pytest.approx(np.mean(per_density))


def test_cli_writes_deterministic_markdown(tmp_path: Path) -> None:
    sweep_dir = make_synthetic_sweep(tmp_path / "sweep")
    a, b = tmp_path / "a.md", tmp_path / "b.md"
    assert rs.main(["--sweep", str(sweep_dir), "--markdown", str(a), "--reps", "300"]) == 0
    assert rs.main(["--sweep", str(sweep_dir), "--markdown", str(b), "--reps", "300"]) == 0
    text = a.read_text()
    assert text == b.read_text()
    assert text.startswith("# Sweep statistics\n\n**Statistics** (after Agarwal et al.")
    assert "300 resamples" in text and "training seeds 1, 2, 3, 4, 5" in text
    for heading in ("## Density 0.1", "## Density 0.2", "## All densities (0.1, 0.2)"):
        assert heading in text
    assert "| net-m-5 − net-b |" in text and "| net-b vs random m=0 |" in text
    other = tmp_path / "c.md"
    rs.main(
        ["--sweep", str(sweep_dir), "--markdown", str(other), "--reps", "300", "--rng-seed", "1"]
    )
    assert other.read_text() != text


def _baselines_binary(repo_root: Path) -> Path:
    env = os.environ.get("JUNCTION_BASELINES")
    return Path(env) if env else repo_root / "target" / "release" / "junction-baselines"


def test_cli_on_a_real_sweep(repo_root: Path, tmp_path: Path) -> None:
    binary = _baselines_binary(repo_root)
    if not binary.is_file():
        pytest.skip(f"{binary} not built: cargo build --release -p junction-baselines")
    out = tmp_path / "stats-demo"
    args = ["--densities", "0.1", "--z", "-5", "--seeds", "1,2,3", "--episodes", "30"]
    args += ["--eval-episodes", "40", "--margins", "0", "--out", str(out), "--quiet"]
    env = dict(os.environ)
    torch_lib = Path.home() / ".cache" / "junction" / "libtorch" / "torch" / "lib"
    if torch_lib.is_dir():
        env["LD_LIBRARY_PATH"] = f"{torch_lib}:{env.get('LD_LIBRARY_PATH', '')}"
    subprocess.run([str(binary), "sweep", *args], check=True, timeout=900, env=env)
    # The run-level scores from the trials' CSVs are the sweep's own per-run summaries.
    sweep = rs.read_sweep(out)
    for path in sorted((out / "cells").glob("*/cell.json")):
        cell = json.loads(path.read_text())
        for r in cell["results"]:
            trials = rs.read_trials(path.parent / r["trials"])
            summ = r["summary"]
            n = summ["episodes"]
            assert len(trials.eval_seeds) == n
            mean = {k: float(np.nanmean(trials.metric(k))) for k in rs.METRIC_KEYS}
            assert mean["success"] * n == pytest.approx(summ["successes"])
            assert mean["collision"] * n == pytest.approx(summ["collisions"])
            assert mean["timeout"] * n == pytest.approx(summ["timeouts"])
            assert mean["d_went"] == pytest.approx(summ["mean_min_distance"], abs=1e-3)
            assert mean["d_all"] == pytest.approx(summ["mean_min_distance_all"], abs=1e-3)
            assert mean["braking"] == pytest.approx(summ["mean_braking_steps"], abs=1e-9)
            assert mean["decision"] == pytest.approx(summ["mean_decision_steps"], abs=1e-9)
    assert sorted(sweep.policies[0.1]) == ["go-when-safe m=0", "net-b", "net-m-5", "random m=0"]
    md = tmp_path / "stats.md"
    done = subprocess.run(
        [sys.executable, str(REPO / "scripts" / "results_stats.py")]
        + ["--sweep", str(out), "--markdown", str(md)],
        capture_output=True, text=True, check=False, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    text = md.read_text()
    assert "40 evaluation episodes per run (seeds 0–39" in text and "2,000 resamples" in text
    assert "| net-b | 3 |" in text and "| net-m-5 − go-when-safe m=0 |" in text


def test_a_run_that_never_went_is_left_out_of_d_went(tmp_path: Path) -> None:
    sweep_dir = make_synthetic_sweep(tmp_path / "sweep", densities=(0.1,), seeds=(1, 2, 3))
    path = sweep_dir / "cells" / "d0.1-net-b-s2" / "eval-net-b.csv"
    _write_trials(path, np.random.default_rng(0), p_timeout=1.0, p_crash=0.0)
    sweep = rs.read_sweep(sweep_dir)
    stats = rs.analyse_density(sweep.policies[0.1], reps=200)
    assert stats.aggregates[("net-b", "d_went", "mean")].n == 2
    assert stats.aggregates[("net-b", "d_all", "mean")].n == 3
    assert stats.aggregates[("net-b", "timeout", "mean")].point > 1 / 3
    assert stats.improvement[("net-b", "random m=0", "d_went")].n == 2
    assert "## Density 0.1" in rs.markdown(sweep, reps=200)
