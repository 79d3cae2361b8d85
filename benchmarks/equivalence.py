"""Numbers that a refactoring must not move: the closed loop over 8 seeds and the offline
comparison over 2 replicates, for every shipped engine, written as JSON.

    python -m benchmarks.equivalence OUT.json            # record
    python -m benchmarks.equivalence OUT.json --against BEFORE.json   # record and compare

The comparison is exact for integers and flags and to 1e-9 relative for floats (a reordered
float sum may move the last bits; anything beyond is a change in behaviour).
"""

from __future__ import annotations

import argparse
import json
import math
import sys

ENGINES = ("pf-paper", "pf-bayes", "smc", "nuts", "grid")
SEEDS = tuple(range(8))


def _floats(a):
    import numpy as np

    return np.asarray(a, dtype=float).round(12).tolist()


def record() -> dict:
    import jax
    import numpy as np

    from probgrasp.inference import find_stable_grasp, make_engine
    from probgrasp.inference.studies.comparison import compare_offline
    from probgrasp.models import get_model, load_scenario

    sc = load_scenario("paper")
    model = get_model(sc.model)
    out: dict = {"closed_loop": {}, "offline": None}
    for name in ENGINES:
        engine = make_engine(name, model, sc)
        eps = []
        for s in SEEDS:
            ep = find_stable_grasp(jax.random.key(s), engine, model, sc, keep_beliefs=False)
            made = np.asarray(ep.made)
            eps.append({
                "n_attempts": int(ep.n_attempts),
                "believed_stable": bool(ep.believed_stable),
                "truly_stable": bool(ep.truly_stable),
                "grasp": _floats(np.asarray(ep.grasp)[made]),
                "p_stable": _floats(np.asarray(ep.p_stable)[made]),
                "mean": _floats(np.asarray(ep.mean)[made]),
                "sd": _floats(np.asarray(ep.sd)[made]),
                "log_evidence": _floats(np.asarray(ep.info.log_evidence_increment)[made]),
            })
            print(f"closed loop {name} seed {s}: {eps[-1]['n_attempts']} attempts", file=sys.stderr)
        out["closed_loop"][name] = eps
    recs = compare_offline(sc, list(ENGINES), replicates=2, seed=0)
    out["offline"] = sorted(
        ({k: v for k, v in r.items() if k != "versions"} for r in recs
         if not any(t in r["metric"] for t in ("_s", "time", "wall"))),
        key=lambda r: (r["engine"], r["attempt"], r["metric"], r.get("site") or ""))
    return out


def diff(a, b, path="") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        errs = [f"{path}: keys {sorted(set(a) ^ set(b))}"] if set(a) != set(b) else []
        for k in set(a) & set(b):
            errs += diff(a[k], b[k], f"{path}.{k}")
        return errs
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{path}: length {len(a)} != {len(b)}"]
        return [e for i, (x, y) in enumerate(zip(a, b, strict=True)) for e in diff(x, y, f"{path}[{i}]")]
    if isinstance(a, float) and isinstance(b, float):
        if math.isnan(a) and math.isnan(b):
            return []
        return [] if math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12) else [f"{path}: {a!r} != {b!r}"]
    return [] if a == b else [f"{path}: {a!r} != {b!r}"]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out")
    p.add_argument("--against")
    args = p.parse_args(argv)
    res = record()
    with open(args.out, "w") as f:
        json.dump(res, f, indent=1)
    if args.against:
        with open(args.against) as f:
            errs = diff(json.load(f), json.loads(json.dumps(res)))
        print(f"{len(errs)} differences against {args.against}")
        for e in errs[:40]:
            print("  " + e)
        return 1 if errs else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
