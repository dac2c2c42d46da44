"""Steps per second of SUMO (libsumo) on a T-junction comparable to junction's t-junction-left.

    .venv-peers/bin/python bench/peers/sumo_tjunction.py [--densities 0.1] [--seconds 3] [--json]

Builds the network with netconvert from plain XML (written to --work, default out/bench/sumo):
a main road along x from -250 m to 250 m (the scenario's arm_length), one 3.5 m lane each way
at 13.4 m/s, a priority junction at the origin and a 100 m minor-road stem to the south (no
traffic on it). Flows with probability p per second per lane (p = the density) enter at either
end; vehicles use IDM with SUMO's defaults (accel 2.6, decel 4.5, tau 1, minGap 2.5, length 5).
Step length 0.2 s. After a 60 s warm-up (300 steps), times ``simulationStep()`` for --seconds:
traffic only, no sensing, no shield. Prints one JSON object on the last line.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]

NODES = """<nodes>
  <node id="W" x="-250" y="0" type="priority"/>
  <node id="C" x="0" y="0" type="priority"/>
  <node id="E" x="250" y="0" type="priority"/>
  <node id="S" x="0" y="-100" type="priority"/>
</nodes>
"""

EDGES = """<edges>
  <edge id="WC" from="W" to="C" numLanes="1" speed="13.4" width="3.5" priority="2"/>
  <edge id="CE" from="C" to="E" numLanes="1" speed="13.4" width="3.5" priority="2"/>
  <edge id="EC" from="E" to="C" numLanes="1" speed="13.4" width="3.5" priority="2"/>
  <edge id="CW" from="C" to="W" numLanes="1" speed="13.4" width="3.5" priority="2"/>
  <edge id="SC" from="S" to="C" numLanes="1" speed="13.4" width="3.5" priority="1"/>
  <edge id="CS" from="C" to="S" numLanes="1" speed="13.4" width="3.5" priority="1"/>
</edges>
"""


def routes(density: float) -> str:
    return f"""<routes>
  <vType id="car" carFollowModel="IDM" accel="2.6" decel="4.5" emergencyDecel="9"
         tau="1.0" minGap="2.5" length="5" width="1.8" maxSpeed="13.4" speedDev="0.1"/>
  <route id="east_r" edges="WC CE"/>
  <route id="west_r" edges="EC CW"/>
  <flow id="east" type="car" route="east_r" begin="0" end="1e7" probability="{density}"
        departSpeed="desired" departLane="best"/>
  <flow id="west" type="car" route="west_r" begin="0" end="1e7" probability="{density}"
        departSpeed="desired" departLane="best"/>
</routes>
"""


def build_net(work: Path) -> Path:
    work.mkdir(parents=True, exist_ok=True)
    (work / "t.nod.xml").write_text(NODES)
    (work / "t.edg.xml").write_text(EDGES)
    net = work / "t.net.xml"
    netconvert = shutil.which("netconvert") or str(Path(sys.executable).parent / "netconvert")
    subprocess.run(
        [
            netconvert,
            "--node-files",
            str(work / "t.nod.xml"),
            "--edge-files",
            str(work / "t.edg.xml"),
            "--output-file",
            str(net),
            "--no-turnarounds",
            "true",
            "--no-warnings",
            "true",
        ],
        check=True,
        stdout=subprocess.DEVNULL,
    )
    return net


def run(net: Path, work: Path, density: float, seconds: float) -> dict[str, Any]:
    import libsumo

    rou = work / f"t-{density}.rou.xml"
    rou.write_text(routes(density))
    libsumo.start(
        [
            "sumo",
            "-n",
            str(net),
            "-r",
            str(rou),
            "--step-length",
            "0.2",
            "--seed",
            "1",
            "--no-step-log",
            "true",
            "--no-warnings",
            "true",
            "--duration-log.disable",
            "true",
        ]
    )
    try:
        for _ in range(300):
            libsumo.simulationStep()
        steps = vehicles = 0
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            for _ in range(100):
                libsumo.simulationStep()
            steps += 100
            vehicles += libsumo.vehicle.getIDCount()
        wall = time.perf_counter() - t0
    finally:
        libsumo.close()
    return {
        "density": density,
        "steps": steps,
        "seconds": wall,
        "steps_per_second": steps / wall,
        "mean_vehicles": vehicles * 100 / max(steps, 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--densities", default="0.1")
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--work", type=Path, default=ROOT / "out" / "bench" / "sumo")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    from importlib.metadata import version

    net = build_net(args.work)
    rows = []
    for d in (float(x) for x in args.densities.split(",")):
        r = run(net, args.work, d, args.seconds)
        print(
            f"SUMO {version('libsumo')} libsumo, density {d}: {r['steps_per_second']:.0f} steps/s, "
            f"{r['mean_vehicles']:.1f} vehicles"
        )
        rows.append(r)
    if args.json:
        print(json.dumps({"impl": "libsumo", "version": version("libsumo"), "rows": rows}))


if __name__ == "__main__":
    main()
