"""Model-selection simulation study (issue 14): does the evidence pick the model that made the data?

Run: ``.venv/bin/python -m benchmarks.model_selection [--datasets 50]`` (writes
``benchmarks/model_selection.json``).
Data simulated from each shipped model (paper, student-t, per-finger-bias; pose and other latents
drawn from the prior) at the six grasps of ``STUDY_GRASPS``; every candidate fitted by SMC; the
share of data sets on which the generating model has the highest posterior probability, after
1, 2, 4 and 6 attempts.  Prints the table; ``docs/model-comparison.md`` quotes it.
"""

from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--datasets", type=int, default=50)
    p.add_argument("--particles", type=int, default=300)
    p.add_argument("--replicates", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="benchmarks/model_selection.json")
    a = p.parse_args(argv)
    from probgrasp.jaxconfig import configure

    configure()
    from probgrasp.inference.studies.model_comparison import selection_study
    from probgrasp.models import get_model, load_scenario

    models = [get_model(n) for n in ("paper", "student-t", "per-finger-bias")]
    res = selection_study(models, models, load_scenario("paper"), n_datasets=a.datasets,
                          n_particles=a.particles, replicates=a.replicates, seed=a.seed,
                          progress=lambda what, done, total: print(f"[{done}/{total}] {what}", flush=True))
    res["machine"] = f"{platform.machine()}, {__import__('os').cpu_count()} CPUs"
    print(table(res))
    Path(a.out).write_text(json.dumps(res, indent=2) + "\n")
    return res


def table(res: dict) -> str:
    ts = res["attempts"]
    lines = ["| data from | " + " | ".join(f"{t} attempt{'s' if t > 1 else ''}" for t in ts) + " |",
             "|---|" + "---|" * len(ts)]
    for g in res["generators"]:
        cells = [f"{res['share'][g][str(t)] if str(t) in res['share'][g] else res['share'][g][t]:.2f} "
                 f"(P̄ {res['mean_probability'][g].get(t, res['mean_probability'][g].get(str(t))):.2f})"
                 for t in ts]
        lines.append(f"| {g} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + (f"\n\n{res['n_datasets']} data sets per model, {res['n_particles']} "
                               f"particles x {res['replicates']} replicates, {res['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
