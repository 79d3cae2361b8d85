"""Run the ``particles`` library's adaptive-tempering SMC on the grasp posterior.

Runs inside ``benchmarks/.particles-env`` (NumPy 1.26), not the package environment:
``python benchmarks/particles_worker.py IN.json OUT.json``.  ``IN.json`` holds the baseline
parameters, the observation (grasps, distances, touched), ``n_particles``, ``mcmc_steps``,
``replicates`` and ``seed``; ``OUT.json`` gets per replicate the posterior mean and sd of
``(x0, y0, theta0)``, P(theta0 > 0), the tempering steps, the log-evidence and the wall time of
``SMC.run()`` (import and set-up excluded).  The likelihood is ``numpy_baseline``'s (float64).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import particles  # noqa: E402
from particles import distributions as dists  # noqa: E402
from particles import smc_samplers as ssp  # noqa: E402

from benchmarks import numpy_baseline as nb  # noqa: E402

SITES = ("x0", "y0", "theta0")


def main(inp: str, out: str) -> None:
    cfg = json.loads(Path(inp).read_text())
    params = nb.BaselineParams.from_json(cfg["params"])
    grasps, distances, touched = cfg["grasps"], cfg["distances"], cfg["touched"]

    class GraspPosterior(ssp.StaticModel):
        """``logpyt(theta, t)``: the tactile log-likelihood of attempt ``t``."""

        def logpyt(self, theta, t):
            poses = np.stack([theta[s] for s in SITES], -1)
            return nb.tactile_loglik(params, poses, grasps[t], distances[t], touched[t], np.float64)

    prior = dists.StructDist({s: dists.Normal(loc=m, scale=sd)
                              for s, m, sd in zip(SITES, params.prior_mean, params.prior_sd, strict=True)})
    model = GraspPosterior(data=list(range(len(grasps))), prior=prior)
    reps = []
    # replicate -1 warms NumPy/SciPy code paths and caches up and is not reported
    for r in range(-1, int(cfg.get("replicates", 1))):
        np.random.seed(int(cfg.get("seed", 0)) + r + 1)  # noqa: NPY002 (particles uses the global RNG)
        # Standard (not waste-free) SMC: N particles, `mcmc_steps` random-walk Metropolis moves
        # per tempering step, ESS kept at `target_ess` (the driver fixes 5 and 1/2:
        # benchmarks.suite.particles_lib).
        fk = ssp.AdaptiveTempering(model=model, wastefree=False, len_chain=int(cfg["mcmc_steps"]) + 1,
                                   ESSrmin=float(cfg.get("target_ess", 0.5)))
        alg = particles.SMC(fk=fk, N=int(cfg["n_particles"]), verbose=False)
        t0 = time.perf_counter()
        alg.run()
        wall = time.perf_counter() - t0
        x = np.stack([alg.X.theta[s] for s in SITES], -1)
        w = alg.W
        mean = w @ x
        sd = np.sqrt(w @ (x - mean) ** 2)
        if r < 0:
            continue
        reps.append({"mean": mean.tolist(), "sd": sd.tolist(),
                     "mass_theta0_positive": float(w[x[:, 2] > 0].sum()),
                     "steps": int(alg.t), "log_evidence": float(alg.logLt), "wall_s": wall})
    try:
        from importlib.metadata import version

        pversion = version("particles")
    except Exception:  # pragma: no cover - metadata missing
        pversion = getattr(particles, "__version__", "?")
    Path(out).write_text(json.dumps({"particles_version": pversion,
                                     "numpy_version": np.__version__, "replicates": reps}))


if __name__ == "__main__":
    main(*sys.argv[1:3])
