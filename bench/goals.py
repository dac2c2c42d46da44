"""The goals table of docs/benchmarks.md: each goal met, not met or not judged, with the
figure it is judged by (the fresh-traffic goals come from bench/fresh_goals.py).
"""

from __future__ import annotations

import statistics

import fresh_goals
from figures import fmt_int, fmt_sig, md_table, py_vals, row_values, rust_step_and_echo, spread
from harness import Json


def page_goals(
    ip: Json,
    tr: Json | None,
    mem: list[Json] | None,
    trn: Json | None,
    nproc: int,
    fresh: Json | None,
    sumo: Json | None,
) -> str:
    """The goals table: each goal met, not met, or not judged, with its figure."""
    goals = []

    def goal(name: str, ok: bool | None, figure: str) -> None:
        mark = "–" if ok is None else ("**met**" if ok else "**not met**")
        goals.append([name, mark, figure])

    if ip:
        e01 = row_values(ip["env-t1"], 0.1, "steps_per_second_excluding_resets")
        with_restarts = spread(row_values(ip["env-t1"], 0.1, "steps_per_second"))
        goal(
            "full env step ≥ 250,000/s per core at density 0.1",
            statistics.median(e01) >= 250_000,
            f"{spread(e01)} steps only; {with_restarts} "
            "with episode restarts (fresh traffic, env.start = placed) included",
        )
    if tr:
        r1 = py_vals(tr, 1, "ratio_to_echo")
        goal(
            "one-env round trip ≤ 1.5× the echo (Python)",
            statistics.median(r1) <= 1.5,
            f"{spread(r1, lambda x: f'{x:.2f}')}× "
            f"({fmt_sig(statistics.median(py_vals(tr, 1, 'median_us')))} µs vs "
            f"{fmt_sig(statistics.median(py_vals(tr, 1, 'echo_median_us')))} µs)",
        )
        rs_step, echo1 = rust_step_and_echo(tr)
        rs_ratio = rs_step / echo1
        goal(
            "one-env round trip ≤ 1.5× the echo (Rust)",
            rs_ratio <= 1.5,
            f"{rs_ratio:.2f}× ({fmt_sig(rs_step)} µs vs {fmt_sig(echo1)} µs)",
        )

        def batch_goals(
            runs: list[Json],
            inproc_runs: list[Json],
            label: str,
            threads: int = nproc,
            absolute: bool = True,
        ) -> None:
            """The 256-env goals of one workload, each repeat against the in-process run
            measured just before it: one request in flight, and two."""
            pairs = [
                (next(r for r in run_["rows"] if r["envs"] == 256), run_, ref)
                for run_, ref in zip(runs, inproc_runs, strict=False)
                if any(r["envs"] == 256 for r in run_["rows"])
            ]
            if not pairs:
                return
            refs = [float(ref["rows"][0]["steps_per_second"]) for _, _, ref in pairs]
            sync = [float(row["env_steps_per_second"]) for row, _, _ in pairs]
            shares = [x / y for x, y in zip(sync, refs, strict=True)]
            on = f"{threads} thread{'s' if threads > 1 else ''}"
            same = f"in-process, 256 envs on {on}, same work, measured just before"
            if absolute:
                goal(
                    f"256-env batch from Python ≥ 200,000 env steps/s{label}",
                    statistics.median(sync) >= 200_000,
                    f"{spread(sync)} env steps/s",
                )
            # With one request in flight the cores idle for the echo's round trip of the reply
            # at every step: the most any server could reach.
            ceilings = [
                (256e6 / ref) / (256e6 / ref + float(row["echo_median_us"]))
                for (row, _, _), ref in zip(pairs, refs, strict=True)
            ]
            echo_us = statistics.median([float(row["echo_median_us"]) for row, _, _ in pairs])
            reply_bytes = statistics.median([float(row["reply_bytes"]) for row, _, _ in pairs])

            def pct(x: float) -> str:
                return f"{100 * x:.1f}"

            goal(
                f"{'… and' if absolute else '256-env batch from Python'} ≥ 80 % of in-process, "
                f"one request in flight{label}",
                statistics.median(shares) >= 0.8,
                f"{spread(shares, pct)} % of {spread(refs)} ({same}); the echo of its "
                f"{fmt_int(reply_bytes)} B reply alone ({fmt_sig(echo_us)} µs) caps this at "
                f"{spread(ceilings, pct)} %",
            )
            piped = [
                (float(run_["pipelined"]["env_steps_per_second"]), ref)
                for (_, run_, _), ref in zip(pairs, refs, strict=True)
                if run_.get("pipelined")
            ]
            if piped:
                goal(
                    f"… and ≥ 80 % of in-process, two batches in flight{label}",
                    statistics.median([x / y for x, y in piped]) >= 0.8,
                    f"{spread([x / y for x, y in piped], pct)} % "
                    f"({spread([x for x, _ in piped])} env steps/s, actions chosen while the "
                    "other batch steps)",
                )

        batch_goals(tr["python"], tr.get("inprocess_256", []), "")
        batch_goals(
            tr.get("python_continue", []),
            tr.get("inprocess_256_continue", []),
            ", `env.traffic = continue`",
        )
        batch_goals(
            tr.get("python_own_core", []),
            tr.get("inprocess_256_own_core", []),
            f", server `--threads {nproc - 1}`, the client on a core of its own",
            nproc - 1,
            absolute=False,
        )
    if mem:
        big = mem[-1]
        goal(
            f"≤ 200 MB RSS at {big['envs']:,} envs",
            big["rss_kib"] / 1024 <= 200,
            f"{big['rss_kib'] / 1024:.0f} MB ({big['per_env_kib']:.1f} KiB per env)",
        )
    if trn and "wall_seconds" in trn:
        full = trn["episodes"] >= 20_000
        goal(
            "20,000-episode DQN training ≤ 10 minutes",
            (trn["wall_seconds"] <= 600) if full else None,
            f"{trn['wall_seconds']:.0f} s for {trn['episodes']:,} episodes"
            + ("" if full else " (smoke run, not judged)"),
        )
    else:
        goal(
            "20,000-episode DQN training ≤ 10 minutes",
            None,
            "not run (" + (trn or {}).get("skipped", "skipped") + ")",
        )
    # The fresh-traffic goals (bench/fresh_goals.py); the Python 256-env one is above.
    goals += fresh_goals.goal_rows(fresh, sumo, [])
    return md_table(["goal", "", "figure (median, range over repeats)"], goals, "lll")
