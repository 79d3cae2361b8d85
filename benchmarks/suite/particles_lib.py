"""The ``particles`` (N. Chopin) adaptive-tempering SMC on the same observation, run in its
own environment (``benchmarks.particles_env``, ``benchmarks.particles_worker``), against our SMC."""

from __future__ import annotations

import json
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks import numpy_baseline as nb
from benchmarks import particles_env
from benchmarks.suite.inputs import accuracy
from benchmarks.timing import Figure, figure, ratio

WORKER = Path(__file__).resolve().parents[1] / "particles_worker.py"

# The baseline's own configuration, fixed: standard (not waste-free) SMC with 5 random-walk
# moves per tempering step and the ESS kept at 1/2 -- the library's usual setting, and the one
# our engine had when the comparison was set up.  It does not follow our engine's settings:
# our default move is now one independent + one random-walk move per step (``smc.kernel =
# "imh"``), and one random-walk move would starve the baseline.
PARTICLES_MCMC_STEPS = 5
PARTICLES_TARGET_ESS = 0.5


def bench_particles(cfg, sc, o, ref_mean, ref_sd, ours) -> list[Figure]:
    label = "particles lib AdaptiveTempering, attempts 1-2 (ms)"
    try:
        t0 = time.perf_counter()
        python = particles_env.ensure_env()
        env_s = time.perf_counter() - t0
    except Exception as e:  # noqa: BLE001
        return [Figure("engines", label, "ms", status="UNAVAILABLE", note=f"environment: {e}"[:300])]
    n = sc.smc.n_particles
    with tempfile.TemporaryDirectory() as tmp:
        inp, out = Path(tmp) / "in.json", Path(tmp) / "out.json"
        inp.write_text(json.dumps({"params": nb.params_from_scenario(sc).to_json(), **o, "n_particles": n,
                                   "mcmc_steps": PARTICLES_MCMC_STEPS, "target_ess": PARTICLES_TARGET_ESS,
                                   "replicates": cfg.replicates, "seed": 0}))
        subprocess.run([str(python), str(WORKER), str(inp), str(out)],
                       check=True, timeout=900)
        res = json.loads(out.read_text())
    reps = res["replicates"]
    times = [r["wall_s"] for r in reps]
    ess, err, sd_err = accuracy([r["mean"] for r in reps], [r["sd"] for r in reps], ref_mean, ref_sd)
    med = float(np.median(times))
    figs = [
        figure("engines", label, "ms", [t * 1e3 for t in times],
               note=f"particles {res['particles_version']}, NumPy {res['numpy_version']}, N={n}, "
               f"{PARTICLES_MCMC_STEPS} RW moves/step, ESS kept at {PARTICLES_TARGET_ESS}, "
               f"{np.median([r['steps'] for r in reps]):.0f} tempering steps; "
               f"env ready in {env_s:.0f} s",
               extra={"err_sd": err.tolist(), "sd_rel_err": sd_err.tolist()}),
        figure("engines", "particles lib effective samples/s vs grid", "1/s", [ess / med],
               note=f"ESS_acc = {ess:.0f} over {len(reps)} replicates"),
    ]
    if "smc" in ours:
        s = ours["smc"]
        figs.append(ratio("engines", "SMC, 2 attempts, N=2000: particles time / our time", med / s["time"],
                          None, measured=f"{s['time'] * 1e3:.3g} ms",
                          peer=f"particles AdaptiveTempering {med * 1e3:.3g} ms"))
        figs.append(ratio("engines", "SMC, 2 attempts one by one, N=2000: our ESS/s / particles ESS/s",
                          (s["ess"] / s["time"]) / (ess / med), None,
                          measured=f"{s['ess'] / s['time']:,.0f} ESS/s",
                          peer=f"particles {ess / med:,.0f} ESS/s",
                          note="information: the closed loop's way"))
        if "one_update_time" in s:  # both attempts tempered in one schedule, as particles does
            ours_rate = s["one_update_ess"] / s["one_update_time"]
            figs.append(ratio("engines",
                              "SMC, 2 attempts, N=2000: our ESS/s / particles ESS/s (equal accuracy)",
                              ours_rate / (ess / med), (">=", 10.0), measured=f"{ours_rate:,.0f} ESS/s",
                              peer=f"particles {ess / med:,.0f} ESS/s",
                              note="both attempts in one update (one schedule), as particles"))
    else:
        figs.append(Figure("engines", "speed-up our SMC / particles lib", "x", target=(">=", 10.0),
                           status="UNAVAILABLE", note="our SMC engine did not run"))
    return figs
