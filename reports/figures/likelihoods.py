"""Paper Fig. 3: the tactile and stability models, read off the NumPyro model traces."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure
from numpyro import handlers

from probgrasp.models import POSE_SITES, Observations, Scenario, get_model, stability_prob_fn
from probgrasp.reports.figures.style import ANGLE_UNIT, AXIS_STYLE, LENGTH_UNIT


def tactile_density(scenario: Scenario, model=None, n: int = 401):
    """``(d - d*, p(d | d*))`` for finger 1 of a centred grasp, from the model's ``distance`` site.

    The density is the ``distance`` site's distribution in a trace of the tactile model
    (grasp at the origin, object at the prior mean), evaluated on a grid of readings.
    """
    model = get_model(scenario.model) if model is None else model
    pose = dict(zip(POSE_SITES, np.asarray(scenario.prior.mean, float), strict=True))

    def tactile(scenario, obs):
        obj = model.object_prior(scenario)
        model.tactile_model(scenario, obj, obs)

    def trace():
        obs = Observations.empty(1).append(jnp.zeros(3), jnp.ones(2), jnp.ones(2, bool), check=False)
        seeded = handlers.seed(handlers.substitute(tactile, data=pose), 0)
        return handlers.trace(seeded).get_trace(scenario, obs)

    # the trace jitted (two executables, from the compilation cache): run eagerly, each of
    # its ~100 operations was an executable of its own
    d_star = float(jax.jit(lambda: trace()["d_star"]["value"][0, 0])())
    spread = 5 * scenario.sensor.noise_sd
    d = np.linspace(d_star - spread, d_star + spread, n)
    values = jax.device_put(np.broadcast_to(d.astype(np.float32)[:, None, None], (n, 1, 2)))
    log_p = jax.jit(lambda v: trace()["distance"]["fn"].log_prob(v))(values)
    dens = np.exp(np.asarray(log_p)[:, 0, 0])
    return d - d_star, dens


def stability_profiles(scenario: Scenario, model=None, n: int = 301):
    """``{axis: (offset, P(S|G,O))}``: the model's stability with one grasp axis offset."""
    model = get_model(scenario.model) if model is None else model
    p_fn = jax.jit(jax.vmap(stability_prob_fn(model, scenario), (None, 0)))
    params = dict(zip(POSE_SITES, jnp.zeros(3), strict=True))
    others = [s for s in model.latent_sites(scenario) if s not in params]
    if others:  # extra latent sites (size, sensor biases ...): at their prior medians
        from numpyro.infer import Predictive

        draws = Predictive(model.object_prior, num_samples=512)(jax.random.key(0), scenario)
        for s in others:
            params[s] = jnp.median(jnp.asarray(draws[s]))
    widths = np.asarray(scenario.stability.widths, float)
    # x and y share one length axis (so their widths compare); theta gets a wider degree range
    # so its curve does not land exactly on top of x's
    span = {"x": 3.5 * widths[:2].max(), "y": 3.5 * widths[:2].max(), "theta": 5.0 * widths[2]}
    out = {}
    for i, axis in enumerate(("x", "y", "theta")):
        off = np.linspace(-span[axis], span[axis], n)
        grasp = np.zeros((n, 3))
        grasp[:, i] = off
        out[axis] = (off, np.asarray(p_fn(params, jnp.asarray(grasp))))
    return out


def fig3_likelihoods(scenario: Scenario, model=None) -> Figure:
    """Paper Fig. 3: (a) ``p(d|d*)``, (b) ``P(S|G,O)`` per axis, from the NumPyro models."""
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.6))
    off, dens = tactile_density(scenario, model)
    a.plot(off, dens, color="black")
    a.set_xlabel(f"d - d*  ({LENGTH_UNIT})")
    a.set_ylabel(f"p(d | d*)  (1/{LENGTH_UNIT})")
    a.set_title("(a) tactile model P(T | G, O)")
    prof = stability_profiles(scenario, model)
    top = b.twiny()
    for axis, (o, p) in prof.items():
        target = top if axis == "theta" else b
        target.plot(o, p, label=f"{axis}", lw=2 if axis == "x" else 1.5, **AXIS_STYLE[axis])
    b.set_xlabel(f"x, y offset of the grasp in the object frame ({LENGTH_UNIT})")
    top.set_xlabel(f"theta offset ({ANGLE_UNIT})", color="blue")
    b.set_ylabel("P(S = 1 | G, O)")
    b.set_ylim(0, 1.05)
    handles = b.get_lines() + top.get_lines()
    b.legend(handles, [h.get_label() for h in handles], loc="upper right")
    b.set_title(f"(b) outcome model P(S | G, O): {scenario.stability.outcome}", pad=28)
    fig.tight_layout()
    return fig
