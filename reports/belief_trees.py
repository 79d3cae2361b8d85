"""Reading a belief DataTree (as ``reports.datatree`` writes it): its scenario, the true pose
it knows, its draws and weighted particles, its engine's kind, the observations it saw."""

from __future__ import annotations

import numpy as np
import xarray as xr

from probgrasp.models import Observations, Scenario

__all__ = ["scenario_of", "true_pose_of", "draws", "weighted_particles", "is_exact", "observations_of"]


def scenario_of(dt: xr.DataTree) -> Scenario:
    """The scenario a belief DataTree was computed for (its ``scenario`` attribute, TOML)."""
    return Scenario.from_toml(str(dt.attrs["scenario"]))


def true_pose_of(dt: xr.DataTree, scenario: Scenario | None = None):
    """The true object pose ``(x, y, theta)`` a belief DataTree records, or None.

    Read from ``constant_data.true_pose`` (simulated runs store the scenario's true pose there);
    a tree without that variable falls back to ``scenario.object.true_pose`` when a scenario is
    given.  A run from recorded measurements (``data_source = "recorded"``) knows no true pose:
    then None, and figures draw no true pose.
    """
    if dt.attrs.get("data_source") == "recorded":
        return None
    if "constant_data" in dt.children and "true_pose" in dt["constant_data"]:
        v = np.asarray(dt["constant_data"]["true_pose"].values, float).reshape(-1)
    elif scenario is not None and scenario.object.true_pose is not None:
        v = np.asarray(scenario.object.true_pose, float).reshape(-1)
    else:
        return None
    return v if v.shape == (3,) and np.all(np.isfinite(v)) else None


def draws(dt: xr.DataTree, site: str) -> np.ndarray:
    """All posterior draws of ``site``, chains and draws flattened."""
    return np.asarray(dt["posterior"][site].values).reshape(-1)


def weighted_particles(dt: xr.DataTree, sites, max_particles: int, seed: int = 0):
    """``(site -> values, normalised weights)`` of a belief's weighted particles (its posterior
    draws with equal weights where it has none), thinned to at most ``max_particles``."""
    if "particles" in dt.children:
        ds = dt["particles"].to_dataset()
        parts = {s: ds[s].values.reshape(-1) for s in sites}
        lw = ds["log_weight"].values
        w = (np.exp(lw) / lw.shape[0]).reshape(-1)
    else:
        parts = {s: draws(dt, s) for s in sites}
        w = np.full(parts[sites[0]].size, 1.0 / parts[sites[0]].size)
    n = w.size
    if n > max_particles:  # an unbiased thinning: resample by weight, then equal weights
        idx = np.random.default_rng(seed).choice(n, max_particles, p=w / w.sum())
        parts, w = {s: v[idx] for s, v in parts.items()}, np.full(max_particles, 1.0 / max_particles)
    return parts, w / w.sum()


def is_exact(dt) -> bool:
    """Whether a belief DataTree comes from an exact reference engine (engine contract ``kind``)."""
    return str(dt.attrs.get("kind", "")) == "exact"


def observations_of(dt: xr.DataTree, scenario: Scenario | None = None) -> Observations:
    """The measurement history a belief DataTree was conditioned on (``constant_data.grasp``,
    ``observed_data``), in a buffer of the scenario's capacity (``loop.max_attempts``)."""
    scenario = scenario_of(dt) if scenario is None else scenario
    n = int(dt["constant_data"].sizes.get("attempt", 0)) if "constant_data" in dt.children else 0
    capacity = max(scenario.loop.max_attempts, n)
    if n == 0:
        return Observations.empty(capacity)
    od = dt["observed_data"]
    stable = np.asarray(od["stable"].values, float) if "stable" in od else None
    return Observations.from_arrays(dt["constant_data"]["grasp"].values, od["distance"].values,
                                    od["touched"].values, capacity=capacity, stable=stable)
