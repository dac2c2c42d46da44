#!/usr/bin/env python3
"""Statistics for a finished sweep, after Agarwal et al., "Deep Reinforcement Learning at the Edge
of the Statistical Precipice" (NeurIPS 2021; the `rliable` library is the test oracle).

    scripts/results_stats.py --sweep DIR [--markdown OUT.md] [--reps 2000] [--rng-seed 0]

It reads a sweep's folder (``junction-baselines sweep --out DIR``: ``DIR/sweep.toml`` and
``DIR/cells/<id>/cell.json`` with each policy's evaluation CSV, one row per trial) and prints
markdown: the method paragraph below (to paste into a results page), then per density and over
all densities the tables. The same numbers come from the functions of this module.

Method
------
*Runs and tasks.* A task is a density; a run is a training seed. A net (Net B, Net M at each z)
has one run per training seed; a baseline (random, go-when-safe at each margin) does not train
and has a single run. Every run is evaluated on the same evaluation episodes (seeds
``eval_seed`` .. ``eval_seed + eval_episodes - 1``), so trials pair across policies and across
training seeds by evaluation seed.

*Metrics*, per run (the mean over its evaluation trials): success, collision and timeout rate;
d over the trials that went (the minimum footprint gap of the trials that did not time out); d
over all trials (a timed-out trial counts a gap of 0 m); braking steps (traffic's vehicle-steps
with the brake light on); decision steps. Higher is better for success and both d; lower for the
others (this is the direction "better" takes in the probability of improvement).

*Aggregates.* The mean and the interquartile mean (IQM: the mean of the middle 50 % of the
run-level scores, pooled over tasks, with ``int(n / 4)`` of the ``n`` scores cut from each end as
``scipy.stats.trim_mean(x, 0.25)``; with fewer than 4 runs it equals the mean), each with a 95 %
stratified-bootstrap confidence interval: the runs are resampled with replacement within each
task, the statistic recomputed, and the 2.5 and 97.5 percentiles of the resampled statistics
taken (rliable's ``get_interval_estimates``, ``method="percentile"``). Over all densities the
mean is the mean of the per-density means (rliable's ``aggregate_mean``).

*Paired differences* X − Y of a metric's mean, by a hierarchical bootstrap: each resample draws
the training seeds of X and of Y with replacement (independently: the nets' seeds are separate
trainings) and one set of evaluation seeds with replacement, the same set for both policies and
every training seed (the evaluation episodes are crossed with the training seeds and the
policies), and recomputes the difference of the two means over seeds of the per-seed means over
the drawn trials. The spread between training seeds is in the interval, unlike an interval over
the evaluation pairs alone of the seed-averaged trials. For d over the trials that went, each
side averages its own drawn trials that went.

*Probability of improvement* P(X > Y): the probability that a run of X scores better than a run
of Y on the same task, ties counted ½ (the Mann–Whitney U statistic over the runs divided by
``n_X n_Y``), averaged over tasks (rliable's ``probability_of_improvement``), with a 95 %
bootstrap interval resampling X's and Y's runs independently within each task (rliable's
``StratifiedIndependentBootstrap``). With a baseline's single run it is the share of the net's
seeds that beat it.

*Pairs*: each Net M against Net B, and each net against go-when-safe at margin 0 and against
random (margin 0; the smallest margin when 0 was not swept).

*Rare events.* Collisions and timeouts pooled over a policy's training seeds, k events in n
trials, with the exact (Clopper–Pearson) 95 % interval, found by bisection on the exact binomial
CDF: the lower end p with P(X ≥ k | p) = 2.5 %, the upper with P(X ≤ k | p) = 2.5 %. Pooling
treats the seeds' trials as one sample: it is the interval of the event rate of these nets, not of
the training procedure.

*Resamples and seeds.* Every bootstrap draws ``--reps`` resamples (2,000 by default) from
numpy's PCG64 generator seeded by ``--rng-seed`` (0) and the statistic's name, so the output is
deterministic and each number does not depend on which other numbers are computed.
"""

from __future__ import annotations

import argparse
import csv
import gzip
import json
import math
import sys
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

DEFAULT_REPS = 2000
DEFAULT_RNG_SEED = 0
CONFIDENCE = 0.95

# (key, label, higher is better, is a rate)
METRICS: tuple[tuple[str, str, bool, bool], ...] = (
    ("success", "success", True, True),
    ("collision", "collisions", False, True),
    ("timeout", "timeouts", False, True),
    ("d_went", "d, went (m)", True, False),
    ("d_all", "d, all (m)", True, False),
    ("braking", "braking steps", False, False),
    ("decision", "decision steps", False, False),
)
METRIC_KEYS = tuple(m[0] for m in METRICS)
HIGHER_IS_BETTER = {m[0]: m[2] for m in METRICS}
IS_RATE = {m[0]: m[3] for m in METRICS}
LABEL = {m[0]: m[1] for m in METRICS}


# ----------------------------------------------------------------------------------------------
# Reading a sweep
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Trials:
    """One run's evaluation trials, sorted by evaluation seed."""

    eval_seeds: IntArray
    outcome: npt.NDArray[np.str_]
    min_distance: FloatArray
    braking_steps: FloatArray
    decision_steps: FloatArray

    def metric(self, key: str) -> FloatArray:
        """The per-trial values of a metric (NaN where the trial does not count: d, went)."""
        went = self.outcome != "timeout"
        if key == "success":
            return (self.outcome == "success").astype(np.float64)
        if key == "collision":
            return (self.outcome == "collision").astype(np.float64)
        if key == "timeout":
            return (self.outcome == "timeout").astype(np.float64)
        if key == "d_went":
            return np.where(went, self.min_distance, np.nan)
        if key == "d_all":
            return np.where(went, self.min_distance, 0.0)
        if key == "braking":
            return self.braking_steps.copy()
        if key == "decision":
            return self.decision_steps.copy()
        raise KeyError(key)


def read_trials(path: Path) -> Trials:
    """An evaluation CSV (trial,seed,agent,outcome,min_distance,braking_steps,...), or where it
    is absent its gzipped copy `path.gz` (the committed sweep's, bench/results/sweep10/)."""
    gz = path.with_name(path.name + ".gz")
    if not path.exists() and gz.exists():
        with gzip.open(gz, "rt", newline="") as f:
            rows = list(csv.DictReader(f))
    else:
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f))
    rows.sort(key=lambda r: int(r["seed"]))
    seeds = np.array([int(r["seed"]) for r in rows], dtype=np.int64)
    if len(np.unique(seeds)) != len(seeds):
        raise ValueError(f"{path}: an evaluation seed appears twice (several agents?)")
    outcomes = {r["outcome"] for r in rows}
    if not outcomes <= {"success", "collision", "timeout"}:
        raise ValueError(f"{path}: unknown outcomes {sorted(outcomes)}")
    return Trials(
        eval_seeds=seeds,
        outcome=np.array([r["outcome"] for r in rows], dtype=np.str_),
        min_distance=np.array([float(r["min_distance"]) for r in rows]),
        braking_steps=np.array([float(r["braking_steps"]) for r in rows]),
        decision_steps=np.array([float(r["decision_steps"]) for r in rows]),
    )


@dataclass
class Policy:
    """A policy at one density: its runs (one per training seed; one for a baseline)."""

    name: str
    density: float
    is_net: bool
    runs: dict[int | None, Trials] = field(default_factory=dict)

    @property
    def seeds(self) -> list[int | None]:
        return sorted(self.runs, key=lambda s: -1 if s is None else s)

    def eval_seeds(self) -> IntArray:
        """The evaluation seeds every run of the policy has."""
        common: set[int] | None = None
        for t in self.runs.values():
            s = set(t.eval_seeds.tolist())
            common = s if common is None else common & s
        return np.array(sorted(common or ()), dtype=np.int64)

    def matrix(self, key: str, eval_seeds: IntArray | None = None) -> FloatArray:
        """Per-trial values, runs × trials, the columns in the order of `eval_seeds`."""
        cols = self.eval_seeds() if eval_seeds is None else eval_seeds
        out = np.empty((len(self.runs), len(cols)))
        for i, s in enumerate(self.seeds):
            t = self.runs[s]
            idx = np.searchsorted(t.eval_seeds, cols)
            if np.any(idx >= len(t.eval_seeds)) or np.any(t.eval_seeds[idx] != cols):
                raise ValueError(f"{self.name} seed {s}: evaluation seeds missing")
            out[i] = t.metric(key)[idx]
        return out

    def scores(self, key: str) -> FloatArray:
        """Run-level scores: the mean over each run's trials (NaN-aware for d, went)."""
        return _nanmean_rows(self.matrix(key))


def _nanmean_rows(m: FloatArray) -> FloatArray:
    valid = ~np.isnan(m)
    n = valid.sum(axis=1)
    s = np.where(valid, m, 0.0).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, s / np.maximum(n, 1), np.nan)


@dataclass
class Sweep:
    """A finished sweep: its spec (sweep.toml) and per density, its policies."""

    folder: Path
    spec: dict[str, Any]
    policies: dict[float, dict[str, Policy]]

    @property
    def densities(self) -> list[float]:
        return sorted(self.policies)


def baseline_name(policy: str, margin: float) -> str:
    return f"{policy} m={margin:g}"


def read_sweep(folder: Path) -> Sweep:
    """Reads DIR/sweep.toml and every DIR/cells/<id>/cell.json with its evaluation CSVs."""
    spec: dict[str, Any] = {}
    if (folder / "sweep.toml").is_file():
        spec = tomllib.loads((folder / "sweep.toml").read_text())
    policies: dict[float, dict[str, Policy]] = {}
    cells = sorted((folder / "cells").glob("*/cell.json"))
    if not cells:
        raise FileNotFoundError(f"no cells/*/cell.json under {folder}")
    for path in cells:
        cell = json.loads(path.read_text())
        density = float(cell["cell"]["density"])
        is_net = cell["cell"]["kind"] != "baselines"
        for r in cell["results"]:
            if is_net:
                name, seed = str(r["policy"]), int(r["seed"])
            else:
                name, seed = baseline_name(str(r["policy"]), float(r["margin"])), None
            pol = policies.setdefault(density, {}).setdefault(
                name, Policy(name=name, density=density, is_net=is_net)
            )
            if seed in pol.runs:
                raise ValueError(f"{path}: {name} seed {seed} twice at density {density}")
            pol.runs[seed] = read_trials(path.parent / str(r["trials"]))
    return Sweep(folder=folder, spec=spec, policies=policies)


def net_order(name: str) -> tuple[int, float, str]:
    """Net B first, then Net M by z from the mildest; baselines after."""
    if name == "net-b":
        return (0, 0.0, name)
    if name.startswith("net-m"):
        try:
            return (1, -float(name[len("net-m") :]), name)
        except ValueError:
            return (1, 0.0, name)
    return (2, 0.0, name)


def ordered(policies: dict[str, Policy]) -> list[Policy]:
    nets = sorted((p for p in policies.values() if p.is_net), key=lambda p: net_order(p.name))
    base = sorted(
        (p for p in policies.values() if not p.is_net),
        key=lambda p: (
            p.name.split(" m=")[0] != "random",
            p.name.split(" m=")[0],
            float(p.name.split(" m=")[1]) if " m=" in p.name else 0.0,
        ),
    )
    return base + nets


def reference(policies: dict[str, Policy], base: str) -> str | None:
    """The baseline `base` at margin 0, else at its smallest margin."""
    cands = [p.name for p in policies.values() if not p.is_net and p.name.startswith(base + " m=")]
    if not cands:
        return None
    return min(cands, key=lambda n: float(n.split(" m=")[1]))


def main_pairs(policies: dict[str, Policy]) -> list[tuple[str, str]]:
    """(X, Y): each Net M vs Net B; each net vs go-when-safe (margin 0) and vs random."""
    nets = [p.name for p in ordered(policies) if p.is_net]
    pairs: list[tuple[str, str]] = []
    if "net-b" in policies:
        pairs += [(n, "net-b") for n in nets if n.startswith("net-m")]
    for base in ("go-when-safe", "random"):
        ref = reference(policies, base)
        if ref is not None:
            pairs += [(n, ref) for n in nets]
    return pairs


# ----------------------------------------------------------------------------------------------
# Statistics
# ----------------------------------------------------------------------------------------------
def rng_for(seed: int, *labels: object) -> np.random.Generator:
    """A generator determined by the seed and the statistic's name alone."""
    key = "\x1f".join(str(x) for x in labels).encode()
    return np.random.default_rng([seed, zlib.crc32(key)])


def aggregate_mean(scores: FloatArray) -> float:
    """rliable's aggregate_mean: the mean over tasks of the per-task mean over runs."""
    return float(np.mean(np.mean(scores, axis=0)))


def iqm(values: FloatArray) -> float:
    """rliable's aggregate_iqm: the 25 % trimmed mean of all the scores (runs × tasks pooled)."""
    return float(_iqm_last_axis(np.asarray(values, dtype=np.float64).reshape(1, -1))[0])


def _iqm_last_axis(x: FloatArray) -> FloatArray:
    """Trimmed mean along the last axis, as scipy.stats.trim_mean(x, 0.25, axis=-1)."""
    n = x.shape[-1]
    cut = int(0.25 * n)
    # scipy's own partition (not a sort), so that the kept scores are summed in the same order
    s = np.partition(x, (cut, n - cut - 1), axis=-1)
    return np.mean(s[..., cut : n - cut], axis=-1)


def _vec_mean(resampled: FloatArray) -> FloatArray:
    """aggregate_mean over (reps, runs, tasks)."""
    return np.mean(np.mean(resampled, axis=1), axis=1)


def _vec_iqm(resampled: FloatArray) -> FloatArray:
    """aggregate_iqm over (reps, runs, tasks)."""
    return _iqm_last_axis(resampled.reshape(resampled.shape[0], -1))


STATISTICS: dict[str, tuple[Callable[[FloatArray], float], Callable[[FloatArray], FloatArray]]] = {
    "mean": (aggregate_mean, _vec_mean),
    "iqm": (iqm, _vec_iqm),
}


def percentile_interval(values: FloatArray, size: float = CONFIDENCE) -> tuple[float, float]:
    """The percentile bootstrap interval (NaN resamples dropped)."""
    v = values[~np.isnan(values)]
    if len(v) == 0:
        return (math.nan, math.nan)
    tail = 100 * (1 - size) / 2
    lo, hi = np.percentile(v, [tail, 100 - tail])
    return (float(lo), float(hi))


@dataclass(frozen=True)
class Estimate:
    point: float
    low: float
    high: float
    n: int  # runs (per task), or trials for a pooled rate

    def contains(self, x: float) -> bool:
        return self.low <= x <= self.high


def stratified_bootstrap(
    scores: FloatArray,
    statistic: str,
    reps: int = DEFAULT_REPS,
    rng: np.random.Generator | None = None,
    size: float = CONFIDENCE,
) -> Estimate:
    """A statistic ("mean" or "iqm") of a runs × tasks score matrix with its stratified-bootstrap
    percentile interval: runs resampled with replacement within each task (rliable's
    StratifiedBootstrap with task_bootstrap=False)."""
    scores = np.asarray(scores, dtype=np.float64)
    if scores.ndim == 1:
        scores = scores[:, None]
    point_fn, vec_fn = STATISTICS[statistic]
    rng = rng if rng is not None else np.random.default_rng(DEFAULT_RNG_SEED)
    n_runs, n_tasks = scores.shape
    point = point_fn(scores)
    stats = np.empty(reps)
    task = np.arange(n_tasks)[None, None, :]
    for start in range(0, reps, 500):
        c = min(500, reps - start)
        idx = rng.integers(0, n_runs, size=(c, n_runs, n_tasks))
        stats[start : start + c] = vec_fn(scores[idx, task])
    lo, hi = percentile_interval(stats, size)
    return Estimate(point, lo, hi, n_runs)


def probability_of_improvement(x: FloatArray, y: FloatArray) -> float:
    """rliable's probability_of_improvement: per task, P(X > Y) over the runs with ties ½ (the
    Mann–Whitney U of X over Y / (n_X n_Y)), averaged over tasks. x, y: runs × tasks."""
    return float(np.mean(_poi_vec(np.asarray(x)[None], np.asarray(y)[None])[0]))


def _poi_vec(x: FloatArray, y: FloatArray) -> FloatArray:
    """Per resample and task: x (reps, n_x, tasks), y (reps, n_y, tasks) -> (reps, tasks)."""
    if x.ndim == 2:
        x, y = x[..., None], y[..., None]
    gt = (x[:, :, None, :] > y[:, None, :, :]).mean(axis=(1, 2))
    eq = (x[:, :, None, :] == y[:, None, :, :]).mean(axis=(1, 2))
    return gt + 0.5 * eq


def probability_of_improvement_ci(
    x: FloatArray,
    y: FloatArray,
    reps: int = DEFAULT_REPS,
    rng: np.random.Generator | None = None,
    size: float = CONFIDENCE,
) -> Estimate:
    """P(X > Y) with a percentile interval resampling X's and Y's runs independently within each
    task (rliable's StratifiedIndependentBootstrap)."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.ndim == 1:
        x, y = x[:, None], y[:, None]
    rng = rng if rng is not None else np.random.default_rng(DEFAULT_RNG_SEED)
    (nx, m), ny = x.shape, y.shape[0]
    task = np.arange(m)[None, None, :]
    stats = np.empty(reps)
    for start in range(0, reps, 500):
        c = min(500, reps - start)
        xi = rng.integers(0, nx, size=(c, nx, m))
        yi = rng.integers(0, ny, size=(c, ny, m))
        stats[start : start + c] = _poi_vec(x[xi, task], y[yi, task]).mean(axis=1)
    lo, hi = percentile_interval(stats, size)
    return Estimate(probability_of_improvement(x, y), lo, hi, nx)


def _trial_weights(rng: np.random.Generator, c: int, n: int) -> FloatArray:
    """c resamples of n items with replacement, as counts: (c, n)."""
    idx = rng.integers(0, n, size=(c, n)) + n * np.arange(c)[:, None]
    return np.bincount(idx.ravel(), minlength=c * n).reshape(c, n).astype(np.float64)


def _seed_means(w: FloatArray, m: FloatArray) -> FloatArray:
    """Per resample (rows of the trial counts w) and run (rows of m): the NaN-aware mean of the
    run's drawn trials: (c, runs)."""
    valid = ~np.isnan(m)
    s = w @ np.where(valid, m, 0.0).T
    n = w @ valid.T.astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, s / np.maximum(n, 1e-300), np.nan)


def _mean_over_runs(per_run: FloatArray) -> float:
    v = per_run[~np.isnan(per_run)]
    return float(np.mean(v)) if len(v) else math.nan


def hierarchical_paired_difference(
    x: FloatArray,
    y: FloatArray,
    reps: int = DEFAULT_REPS,
    rng: np.random.Generator | None = None,
    size: float = CONFIDENCE,
) -> Estimate:
    """mean(X) − mean(Y), each the mean over runs of the per-run trial means, with a hierarchical
    bootstrap interval. x: X's runs × trials, y: Y's runs × trials, the columns the same
    evaluation seeds. Each resample draws X's runs and Y's runs with replacement, independently,
    then one set of trial columns with replacement, shared by both policies and all runs (the
    pairing by evaluation seed)."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.shape[1] != y.shape[1]:
        raise ValueError("x and y must have the same trials (columns)")
    rng = rng if rng is not None else np.random.default_rng(DEFAULT_RNG_SEED)
    (nx, t), ny = x.shape, y.shape[0]
    point = _mean_over_runs(_nanmean_rows(x)) - _mean_over_runs(_nanmean_rows(y))
    stats = np.empty(reps)
    chunk = max(1, min(500, 2_000_000 // max(t, 1)))
    for start in range(0, reps, chunk):
        c = min(chunk, reps - start)
        xs = rng.integers(0, nx, size=(c, nx))
        ys = rng.integers(0, ny, size=(c, ny))
        w = _trial_weights(rng, c, t)
        mx = np.take_along_axis(_seed_means(w, x), xs, axis=1)
        my = np.take_along_axis(_seed_means(w, y), ys, axis=1)
        stats[start : start + c] = _nanmean_rows(mx) - _nanmean_rows(my)
    lo, hi = percentile_interval(stats, size)
    return Estimate(point, lo, hi, nx)


def naive_paired_difference(
    x: FloatArray,
    y: FloatArray,
    reps: int = DEFAULT_REPS,
    rng: np.random.Generator | None = None,
    size: float = CONFIDENCE,
) -> Estimate:
    """The same difference with the interval over the evaluation pairs alone: each policy's trials
    averaged over its runs first, then the paired trials resampled (no seed spread)."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    rng = rng if rng is not None else np.random.default_rng(DEFAULT_RNG_SEED)
    d = (_nanmean_rows(x.T) - _nanmean_rows(y.T))[None, :]
    point = _mean_over_runs(_nanmean_rows(x)) - _mean_over_runs(_nanmean_rows(y))
    t = d.shape[1]
    stats = np.empty(reps)
    chunk = max(1, min(500, 2_000_000 // max(t, 1)))
    for start in range(0, reps, chunk):
        c = min(chunk, reps - start)
        stats[start : start + c] = _seed_means(_trial_weights(rng, c, t), d)[:, 0]
    lo, hi = percentile_interval(stats, size)
    return Estimate(point, lo, hi, x.shape[0])


def _log_binomial_cdf(k: int, n: int, p: float) -> float:
    """log P(X ≤ k) for X ~ Binomial(n, p), exactly (a log-sum-exp over the k + 1 terms)."""
    if k < 0:
        return -math.inf
    if k >= n or p <= 0.0:
        return 0.0
    if p >= 1.0:
        return -math.inf
    i = np.arange(k + 1, dtype=np.float64)
    # log C(n, i) by the recurrence C(n, i) = C(n, i - 1) (n - i + 1) / i
    log_c = np.concatenate(([0.0], np.cumsum(np.log((n - i[1:] + 1) / i[1:]))))
    terms = log_c + i * math.log(p) + (n - i) * math.log1p(-p)
    top = float(np.max(terms))
    return top + math.log(float(np.sum(np.exp(terms - top))))


def binomial_cdf(k: int, n: int, p: float) -> float:
    """P(X ≤ k) for X ~ Binomial(n, p)."""
    return math.exp(_log_binomial_cdf(k, n, p))


def _bisect_decreasing(f: Callable[[float], float], target: float) -> float:
    """The p in [0, 1] where the decreasing f(p) crosses target (to double precision)."""
    lo, hi = 0.0, 1.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if f(mid) > target:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def clopper_pearson(k: int, n: int, size: float = CONFIDENCE) -> tuple[float, float]:
    """The exact (Clopper–Pearson) interval of a binomial rate, k events in n trials: the lower
    end p with P(X ≥ k | p) = α/2 (0 when k = 0), the upper with P(X ≤ k | p) = α/2 (1 when
    k = n), each found by bisection on the exact binomial CDF."""
    if not 0 <= k <= n or n <= 0:
        raise ValueError(f"need 0 <= k <= n, n > 0 (k={k}, n={n})")
    half = (1 - size) / 2

    def at_least_k(p: float) -> float:  # P(X <= k - 1 | p) = 1 - P(X >= k | p), falling in p
        return binomial_cdf(k - 1, n, p)

    def at_most_k(p: float) -> float:  # log P(X <= k | p), falling in p
        return _log_binomial_cdf(k, n, p)

    lower = 0.0 if k == 0 else _bisect_decreasing(at_least_k, 1 - half)
    upper = 1.0 if k == n else _bisect_decreasing(at_most_k, math.log(half))
    return (lower, upper)


# ----------------------------------------------------------------------------------------------
# The analysis of a sweep
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RareEvents:
    events: int
    trials: int
    low: float
    high: float

    @property
    def rate(self) -> float:
        return self.events / self.trials


@dataclass
class DensityStats:
    density: float  # math.nan for "all densities"
    policies: list[str]
    runs: dict[str, int]
    aggregates: dict[tuple[str, str, str], Estimate]  # (policy, metric, "mean" | "iqm")
    rare: dict[tuple[str, str], RareEvents]  # (policy, "collision" | "timeout")
    differences: dict[tuple[str, str, str], Estimate]  # (X, Y, metric)
    improvement: dict[tuple[str, str, str], Estimate]  # (X, Y, metric)
    pairs: list[tuple[str, str]]


def _oriented(key: str, v: FloatArray) -> FloatArray:
    return v if HIGHER_IS_BETTER[key] else -v


def analyse_density(
    policies: dict[str, Policy], reps: int = DEFAULT_REPS, seed: int = DEFAULT_RNG_SEED
) -> DensityStats:
    pols = ordered(policies)
    density = pols[0].density
    tag = f"d{density:g}"
    aggregates: dict[tuple[str, str, str], Estimate] = {}
    rare: dict[tuple[str, str], RareEvents] = {}
    for p in pols:
        for key in METRIC_KEYS:
            scores = p.scores(key)
            for stat in ("mean", "iqm"):
                aggregates[(p.name, key, stat)] = stratified_bootstrap(
                    scores[~np.isnan(scores)], stat, reps, rng_for(seed, tag, p.name, key, stat)
                )
        for key in ("collision", "timeout"):
            m = p.matrix(key)
            k, n = int(m.sum()), int(m.size)
            rare[(p.name, key)] = RareEvents(k, n, *clopper_pearson(k, n))
    pairs = main_pairs(policies)
    differences: dict[tuple[str, str, str], Estimate] = {}
    improvement: dict[tuple[str, str, str], Estimate] = {}
    for xn, yn in pairs:
        x, y = policies[xn], policies[yn]
        cols = np.intersect1d(x.eval_seeds(), y.eval_seeds())
        for key in METRIC_KEYS:
            differences[(xn, yn, key)] = hierarchical_paired_difference(
                x.matrix(key, cols), y.matrix(key, cols), reps, rng_for(seed, tag, xn, yn, key)
            )
            xs, ys = x.scores(key), y.scores(key)  # NaN: a run with no trial that went
            xs, ys = xs[~np.isnan(xs)], ys[~np.isnan(ys)]
            if len(xs) and len(ys):
                improvement[(xn, yn, key)] = probability_of_improvement_ci(
                    _oriented(key, xs), _oriented(key, ys), reps,
                    rng_for(seed, tag, xn, yn, key, "poi"),
                )  # fmt: skip
    return DensityStats(
        density, [p.name for p in pols], {p.name: len(p.runs) for p in pols},
        aggregates, rare, differences, improvement, pairs,
    )  # fmt: skip


def analyse_all(
    sweep: Sweep, reps: int = DEFAULT_REPS, seed: int = DEFAULT_RNG_SEED
) -> DensityStats | None:
    """Over all densities (tasks): the stratified aggregates and the probability of improvement
    averaged over densities, for the policies at every density with the same number of runs."""
    if len(sweep.densities) < 2:
        return None
    per = [sweep.policies[d] for d in sweep.densities]
    names = [p.name for p in ordered(per[0]) if all(p.name in q for q in per)]
    names = [n for n in names if len({len(q[n].runs) for q in per}) == 1]
    aggregates: dict[tuple[str, str, str], Estimate] = {}
    for n in names:
        for key in METRIC_KEYS:
            scores = np.stack([q[n].scores(key) for q in per], axis=1)
            if np.isnan(scores).any():
                continue
            for stat in ("mean", "iqm"):
                aggregates[(n, key, stat)] = stratified_bootstrap(
                    scores, stat, reps, rng_for(seed, "all", n, key, stat)
                )
    pairs = [(x, y) for x, y in main_pairs({n: per[0][n] for n in names})]
    improvement: dict[tuple[str, str, str], Estimate] = {}
    for xn, yn in pairs:
        for key in METRIC_KEYS:
            xs = np.stack([_oriented(key, q[xn].scores(key)) for q in per], axis=1)
            ys = np.stack([_oriented(key, q[yn].scores(key)) for q in per], axis=1)
            if np.isnan(xs).any() or np.isnan(ys).any():
                continue
            improvement[(xn, yn, key)] = probability_of_improvement_ci(
                xs, ys, reps, rng_for(seed, "all", xn, yn, key, "poi")
            )
    runs = {n: len(per[0][n].runs) for n in names}
    return DensityStats(math.nan, names, runs, aggregates, {}, {}, improvement, pairs)


# ----------------------------------------------------------------------------------------------
# Markdown
# ----------------------------------------------------------------------------------------------
def method_paragraph(sweep: Sweep, reps: int, seed: int) -> str:
    spec = sweep.spec
    seeds = spec.get("seeds")
    n_eval = spec.get("eval_episodes")
    eval_seed = int(spec.get("eval_seed", 0))
    ev = (
        f"{n_eval} evaluation episodes per run (seeds {eval_seed}–{eval_seed + int(n_eval) - 1}, "
        "the same for every policy)"
        if n_eval is not None
        else "the evaluation episodes (the same seeds for every policy)"
    )
    tr = f"training seeds {', '.join(str(s) for s in seeds)}" if seeds else "the training seeds"
    return (
        "**Statistics** (after Agarwal et al., NeurIPS 2021; `scripts/results_stats.py`, checked "
        "against `rliable`). A task is a density, a run a training seed (" + tr + "; a baseline "
        "does not train and has one run), each scored on " + ev + ". Per run: the success, "
        "collision and timeout rates, d over the trials that went and over all trials (a timeout "
        "counts 0 m), the mean braking and decision steps. Mean and interquartile mean (IQM, the "
        "25 % trimmed mean of the run scores; equal to the mean below 4 runs) over runs, each "
        "with a 95 % stratified-bootstrap interval (runs resampled with replacement within each "
        "density, percentile interval: rliable's `get_interval_estimates`). Differences X − Y "
        "of the means by a hierarchical bootstrap: both policies' training seeds resampled, then "
        "the evaluation seeds, one draw shared by both policies so that trials stay paired by "
        "episode; the seed spread is in the interval. P(X > Y), the probability of improvement: "
        "the chance a run of X beats a run of Y at the same density (ties ½; rliable's "
        "Mann–Whitney form), averaged over densities, with a bootstrap interval resampling "
        "each side's runs; better is higher for success and d, lower for the rest. Pairs: each "
        "Net M against Net B, each net against go-when-safe at margin 0 and against random. "
        "Collisions and timeouts pooled over a policy's seeds, with exact Clopper–Pearson 95 % "
        f"intervals. Every bootstrap: {reps:,} resamples, numpy PCG64 seeded by {seed} and the "
        "statistic's name (deterministic)."
    )


def _fmt(key: str, v: float, diff: bool = False) -> str:
    if math.isnan(v):
        return "–"
    if IS_RATE[key]:
        v *= 100
        return f"{v:+.1f}" if diff else f"{v:.1f}"
    return f"{v:+.2f}" if diff else f"{v:.2f}"


def _cell(key: str, e: Estimate, diff: bool = False) -> str:
    if e.n <= 1 and not diff:
        return _fmt(key, e.point)
    return f"{_fmt(key, e.point, diff)} [{_fmt(key, e.low, diff)}, {_fmt(key, e.high, diff)}]"


def _header(first: list[str], keys: Sequence[str], unit_rate: str) -> list[str]:
    cols = [f"{LABEL[k]} ({unit_rate})" if IS_RATE[k] else LABEL[k] for k in keys]
    head = "| " + " | ".join(first + cols) + " |"
    rule = "| " + " | ".join(["---"] + ["---:"] * (len(first) - 1 + len(cols))) + " |"
    return [head, rule]


def _pct(p: float) -> str:
    return f"{100 * p:.2f}"


def density_markdown(s: DensityStats) -> list[str]:
    out: list[str] = []
    for stat, title in (("mean", "Mean"), ("iqm", "IQM")):
        rows = [p for p in s.policies if (p, METRIC_KEYS[0], stat) in s.aggregates]
        if not rows:
            continue
        out += ["", f"{title} over training seeds [95 % stratified-bootstrap CI]:", ""]
        out += _header(["policy", "runs"], METRIC_KEYS, "%")
        for p in rows:
            cells = [
                _cell(k, s.aggregates[(p, k, stat)]) if (p, k, stat) in s.aggregates else "–"
                for k in METRIC_KEYS
            ]
            out.append("| " + " | ".join([p, str(s.runs[p]), *cells]) + " |")
    if s.rare:
        out += ["", "Rare events pooled over training seeds, k / n [exact 95 % CI, %]:", ""]
        out += ["| policy | collisions | timeouts |", "| --- | ---: | ---: |"]
        for p in s.policies:
            cells = []
            for key in ("collision", "timeout"):
                r = s.rare[(p, key)]
                cells.append(f"{r.events} / {r.trials} [{_pct(r.low)}, {_pct(r.high)}]")
            out.append("| " + " | ".join([p, *cells]) + " |")
    if s.differences:
        out += ["", "Paired difference X − Y of the means [95 % hierarchical-bootstrap CI]:", ""]
        out += _header(["X − Y"], METRIC_KEYS, "pp")
        for xn, yn in s.pairs:
            cells = [_cell(k, s.differences[(xn, yn, k)], diff=True) for k in METRIC_KEYS]
            out.append("| " + " | ".join([f"{xn} − {yn}", *cells]) + " |")
    if s.improvement:
        out += ["", "Probability of improvement P(X better than Y) over runs [95 % CI]:", ""]
        head = "| X vs Y | " + " | ".join(LABEL[k] for k in METRIC_KEYS) + " |"
        out += [head, "| --- |" + " ---: |" * len(METRIC_KEYS)]
        for xn, yn in s.pairs:
            cells = []
            for k in METRIC_KEYS:
                e = s.improvement.get((xn, yn, k))
                cells.append("–" if e is None else f"{e.point:.2f} [{e.low:.2f}, {e.high:.2f}]")
            out.append("| " + " | ".join([f"{xn} vs {yn}", *cells]) + " |")
    return out


def markdown(sweep: Sweep, reps: int = DEFAULT_REPS, seed: int = DEFAULT_RNG_SEED) -> str:
    lines = ["# Sweep statistics", "", method_paragraph(sweep, reps, seed)]
    lines += [
        "",
        "Rates in %, their differences in percentage points; d in m. A baseline's single run "
        "has no interval over seeds.",
    ]
    for d in sweep.densities:
        lines += ["", f"## Density {d:g} vehicles/s per lane"]
        lines += density_markdown(analyse_density(sweep.policies[d], reps, seed))
    every = analyse_all(sweep, reps, seed)
    if every is not None:
        lines += ["", f"## All densities ({', '.join(f'{d:g}' for d in sweep.densities)})"]
        lines += density_markdown(every)
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sweep", type=Path, required=True, help="a finished sweep's --out folder")
    ap.add_argument("--markdown", type=Path, help="write the markdown here (else stdout)")
    ap.add_argument("--reps", type=int, default=DEFAULT_REPS, help="bootstrap resamples")
    ap.add_argument("--rng-seed", type=int, default=DEFAULT_RNG_SEED, help="bootstrap seed")
    args = ap.parse_args(argv)
    text = markdown(read_sweep(args.sweep), args.reps, args.rng_seed)
    if args.markdown is not None:
        args.markdown.write_text(text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
