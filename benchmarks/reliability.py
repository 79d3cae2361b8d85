"""Is the stated P(S) honest?  ``.venv/bin/python -m benchmarks.reliability [--episodes N] ...``.

The closed loop with true poses drawn from the prior (``closed_loop_study``), per engine and
scenario: the stated ``P(S)`` of each episode's final grasp against the simulated lift there
(drawn from the scenario's declared outcome model), binned (``inference/studies/reliability.py``).
The check of issue 22: in every bin of >= 40 episodes ``|share held - mean P(S)| <= 2 se + 0.02``,
and overall within 0.03.  Writes ``benchmarks/reliability.json`` (each finished setting at once;
a rerun skips finished settings unless ``--fresh``) and prints the tables.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

from probgrasp.jaxconfig import configure  # noqa: E402

configure()

from benchmarks.timing import git_commit  # noqa: E402
from probgrasp.inference.studies.reliability import miscalibrated_bins  # noqa: E402
from probgrasp.inference.studies.scale_study import closed_loop_study  # noqa: E402
from probgrasp.models import load_scenario  # noqa: E402

HERE = Path(__file__).resolve().parent
OUT = HERE / "reliability.json"


def _table(key, res) -> str:
    rel = res["reliability"]
    lines = [f"{key}: {res['episodes_run']} episodes, mean attempts {res['mean_attempts']:.2f}, "
             f"wall {res['wall_s']:.0f} s; overall stated {rel['overall']['mean_p']:.3f} vs held "
             f"{rel['overall']['share']:.3f}; miscalibrated: {', '.join(res['miscalibrated']) or 'none'}",
             "| P(S) bin | episodes | mean P(S) | share held | 2 se |", "|---|---|---|---|---|"]
    for b in rel["bins"]:
        if b["n"]:
            lines.append(f"| {b['lo']:.1f}-{b['hi']:.1f} | {b['n']} | {b['mean_p']:.3f} | "
                         f"{b['share']:.3f} | {2 * b['se']:.3f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--engines", default="smc,grid,pf-bayes")
    ap.add_argument("--scenarios", default="paper,tolerance")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fresh", action="store_true")
    ap.add_argument("--out", type=Path, default=OUT)
    a = ap.parse_args(argv)
    done = json.loads(a.out.read_text()) if a.out.exists() and not a.fresh else {}
    for sc_name in a.scenarios.split(","):
        sc = load_scenario(sc_name)
        for engine in a.engines.split(","):
            key = f"{sc_name}/{engine}/prior/{a.episodes}"
            if key not in done:
                t0 = time.perf_counter()
                res = closed_loop_study(engine, sc, episodes=a.episodes, true_pose="prior", seed=a.seed,
                                        chunk_size=50)
                res["miscalibrated"] = miscalibrated_bins(res["reliability"])
                res.update(outcome=sc.stability.outcome, machine=platform.processor() or platform.machine(),
                           commit=git_commit(), total_s=time.perf_counter() - t0)
                done[key] = res
                a.out.write_text(json.dumps(done, indent=1, default=float))
            print(_table(key, done[key]), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
