#!/usr/bin/env bash
# The paper's experiment (docs/results.md): Net B (braking reward) and Net M for
# z = -1, -5, -10, each trained for 20,000 trials at density 0.1; then 1000 evaluation trials
# (seeds 0..999, the same traffic for every policy) of each net, of random-inside-the-shield and
# of go-when-safe over the margin sweep 0, 2, 4, 8, 16, 32, 64 m (the sweep's default). Writes
# OUT/<run>/ (checkpoints, train.csv), OUT/eval/*.json, OUT/timing.tsv and OUT/results.md.
#
#   baselines/paper.sh OUT [TRAIN_EPISODES] [EVAL_EPISODES]
set -euo pipefail

# The whole script is one function, so bash has read all of it before it runs (editing it during
# a long run cannot change what the run does).
main() {
OUT=${1:?usage: baselines/paper.sh OUT [TRAIN_EPISODES] [EVAL_EPISODES]}
EPISODES=${2:-20000}
EVAL=${3:-1000}
BIN=${JUNCTION_BASELINES:-target/release/junction-baselines}
SEED=${SEED:-1}
mkdir -p "$OUT/eval"
[ -f "$OUT/timing.tsv" ] || printf 'run\tseconds\tloadavg_before\tloadavg_after\n' > "$OUT/timing.tsv"

train() { # name, reward args…
  local name=$1; shift
  if [ -f "$OUT/$name/summary.json" ]; then
    echo "paper: $name already trained"; return
  fi
  local before start=$SECONDS
  before=$(cut -d' ' -f1-3 /proc/loadavg)
  "$BIN" train --scenario t-junction-left --density 0.1 "$@" --episodes "$EPISODES" --seed "$SEED" \
    --out "$OUT/$name" --quiet --json > "$OUT/$name.train.json"
  printf '%s\t%d\t%s\t%s\n' "$name" $((SECONDS - start)) "$before" \
    "$(cut -d' ' -f1-3 /proc/loadavg)" >> "$OUT/timing.tsv"
  echo "paper: trained $name"
}

evaluate() { # name, eval args…
  local name=$1; shift
  "$BIN" eval "$@" --density 0.1 --episodes "$EVAL" --seed 0 --trials "$OUT/eval/$name.csv" --json \
    | tail -n1 > "$OUT/eval/$name.json"
}

train net-b --reward braking
for z in -1 -5 -10; do train "net-m$z" --reward margin --z "$z"; done

for run in net-b net-m-1 net-m-5 net-m-10; do evaluate "$run" --policy "$OUT/$run"; done
for m in 0 2 4 8 16 32 64; do
  evaluate "random-margin$m" --policy random --margin "$m"
  evaluate "go-when-safe-margin$m" --policy go-when-safe --margin "$m"
done

python3 - "$OUT" <<'PY'
import json, pathlib, sys
out = pathlib.Path(sys.argv[1])
rows = ["net-b", "net-m-1", "net-m-5", "net-m-10"] + [f"{p}-margin{m}" for p in ("random", "go-when-safe") for m in (0, 2, 4, 8, 16, 32, 64)]
lines = ["| policy | successes | collisions | timeouts | mean min distance d (m, trials that went) | mean braking steps | mean decision steps | mean time to go |",
         "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
for r in rows:
    d = json.loads((out / "eval" / f"{r}.json").read_text())
    lines.append(f"| {r} | {d['successes']} | {d['collisions']} | {d['timeouts']} | {d['mean_min_distance']:.2f} | "
                 f"{d['mean_braking_steps']:.2f} | {d['mean_decision_steps']:.2f} | {d['mean_time_to_go']:.2f} |")
lines += ["", "| run | training trials | successes | collisions | timeouts | transitions | gradient steps | seconds |",
          "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
for r in rows[:4]:
    t = json.loads((out / f"{r}.train.json").read_text().strip().splitlines()[-1])
    tot = t["totals"]
    lines.append(f"| {r} | {tot['trials']} | {tot['successes']} | {tot['collisions']} | {tot['timeouts']} | "
                 f"{t['transitions']} | {t['gradient_steps']} | {t['seconds']:.0f} |")
(out / "results.md").write_text("\n".join(lines) + "\n")
print("\n".join(lines))
PY
}

main "$@"
