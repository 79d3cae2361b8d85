"""Dense-grid reference posterior ``P(O | G_1:t, T_1:t)`` over the pose ``(x0, y0, theta0)``.

The grid evaluates the *same* joint NumPyro model every engine uses (``models.log_joint``, summed
one recorded attempt at a time by the model's :meth:`models.FeynmanKac.log_joint` so that empty
slots of the history cost nothing; vmapped, chunked with ``lax.map`` so memory stays bounded)
on a cell-centred lattice and normalises with ``logsumexp``.  It is the reference the other
engines are compared with.

Choice of bounds and resolution (documented rule, all automatic):

1. **Coarse pass** over ``prior mean +- 6 prior sd`` per axis (``COARSE_POINTS`` per axis).
   Mass outside that box is below ``2e-9`` per axis under the prior, and the likelihood of the
   paper's models never increases without bound outside it.
2. **Refinement passes**: the new box is the bounding box of every cell whose log-weight is
   within ``MASS_LOG_CUT`` (= 40 nats, a cell weight ratio of 4e-18) of the largest, widened
   by two cells per side; with at most ``max_points`` cells that drops less than ``1e-9`` of the
   mass.  The new spacing per axis is ``width / RESOLUTION`` where ``width`` is the
   *conditional* posterior sd along that axis (the sd within a lattice line, averaged over
   lines by their mass).  The conditional sd, not the marginal one, is what matters: after a
   grasp at ``theta = 0`` the posterior is a thin ridge in ``(x0, y0)`` tilted by ``theta0``,
   narrow across and long along, and the lattice must resolve the narrow direction.  A lattice
   that under-resolves a feature puts its mass in one cell per line, so the estimated width
   collapses and the next pass refines further (at most 8x per pass).
3. Stop when the lattice spacing is within 1.25x of the requested spacing on every axis, or
   after ``MAX_PASSES`` (then ``GridPosterior.pass_cap_reached`` is set and the result is the
   last lattice evaluated, coarser than requested).  If the requested lattice exceeds
   ``max_points``, all spacings grow by the same factor and ``GridPosterior.resolution_limited``
   is set.

Quadrature is the midpoint rule: cell weight ``p(O_cell, T) * cell volume``.  For smooth
unimodal bumps the lattice sum converges much faster than the spacing (Poisson summation: the
error of a Gaussian of sd ``s`` at spacing ``h`` is ``~ exp(-2 pi^2 s^2 / h^2)``), so 2 cells
per conditional sd already give moments to ~1e-8 relative; ``tests/test_grid.py`` checks that
halving the spacing moves the moments by less than stated amounts.

Pose-only: models with more than three latent sites (``unknown-size``) raise ``ValueError``.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from probgrasp.inference.belief import Belief
from probgrasp.inference.contract import blank_info
from probgrasp.inference.steps.weigh import LOG_LIK_FLOOR
from probgrasp.models.feynman_kac import feynman_kac
from probgrasp.models.grasp_model import POSE_SITES, GraspModel, latent_sites
from probgrasp.models.observations import Observations
from probgrasp.models.registry import program_identity
from probgrasp.models.scenario import Scenario
from probgrasp.programs import stored

__all__ = ["GridPosterior", "grid_posterior", "best_new_log_lik", "GridEngine"]

COARSE_POINTS = 48  # per axis in the first pass (110k cells)
RESOLUTION = 3.0  # cells per conditional posterior sd in the final lattice (see the module doc)
MASS_LOG_CUT = 40.0  # nats below the largest cell that still count as mass
MAX_PASSES = 6
MAX_POINTS = 2**22  # 4.2M cells, ~6 s per pass on 2 CPU cores
_CHUNK = 2**15  # points per vmapped chunk
_BLOCK = 16  # chunks per jitted call (lax.map over chunks); one compile for every lattice


class GridPosterior(NamedTuple):
    """A normalised posterior on a cell-centred lattice over ``(x0, y0, theta0)``.

    ``log_weights`` are cell probabilities (sum of ``exp`` is one); ``marginals`` are
    densities (integrate to one with the axis spacing); ``log_evidence`` is
    ``log sum_cells p(O_cell, T) * cell_volume`` (midpoint rule).
    """

    axes: dict  # site -> (n_i,) cell centres
    log_weights: np.ndarray  # (n_x, n_y, n_theta)
    marginals: dict  # site -> (n_i,) density
    mean: dict
    sd: dict
    mass_theta0_positive: float
    log_evidence: float
    spacing: tuple  # (3,) cell size per axis
    bounds: tuple  # ((lo, hi),) * 3 lattice edges
    passes: int
    resolution_limited: bool
    # the refinement stopped at MAX_PASSES before its stopping rule held: the moments are those
    # of the last lattice evaluated, which may be coarser than ``resolution`` asks for
    pass_cap_reached: bool = False

    @property
    def n_points(self) -> int:
        return int(np.prod(self.log_weights.shape))

    def sample(self, rng_key, n: int) -> dict:
        """``n`` draws: a cell by its weight, then uniform within the cell (piecewise-constant density)."""
        k_cell, k_jit = jax.random.split(rng_key)
        cdf = np.cumsum(np.exp(self.log_weights.reshape(-1)))
        u = np.asarray(jax.random.uniform(k_cell, (n,)), np.float64) * cdf[-1]
        idx = np.minimum(np.searchsorted(cdf, u, side="right"), cdf.size - 1)
        ijk = np.unravel_index(idx, self.log_weights.shape)
        u = np.asarray(jax.random.uniform(k_jit, (n, 3), minval=-0.5, maxval=0.5))
        return {
            s: jnp.asarray(self.axes[s][ijk[i]] + u[:, i] * self.spacing[i], jnp.float32)
            for i, s in enumerate(POSE_SITES)
        }

    def summary(self) -> dict:
        return {
            "mean": dict(self.mean), "sd": dict(self.sd),
            "mass_theta0_positive": self.mass_theta0_positive, "log_evidence": self.log_evidence,
            "n_points": self.n_points, "spacing": self.spacing, "passes": self.passes,
            "resolution_limited": self.resolution_limited, "pass_cap_reached": self.pass_cap_reached,
        }


def _check_model(model: GraspModel, scenario: Scenario):
    sites = latent_sites(model, scenario)
    if tuple(sites) != POSE_SITES:
        raise ValueError(
            f"model: the grid supports pose-only models with latent sites {POSE_SITES}; "
            f"model {model.name!r} has {tuple(sites)} (use SMC, NUTS or the particle filter)"
        )


@functools.lru_cache(maxsize=16)
def _block_fn(model: GraspModel, scenario: Scenario):
    """Jitted ``(lo, h, dims, start, obs) -> (BLOCK*CHUNK,)`` log-joint values of lattice cells.

    Lattice origin, spacing and shape are *values*, so every pass and every measurement reuses
    one compiled function.
    """
    f = jax.vmap(feynman_kac(model, scenario).log_joint, in_axes=(0, None))

    @jax.jit
    def block(lo, h, dims, start, obs):
        def chunk(c):
            flat = start + c * _CHUNK + jnp.arange(_CHUNK)
            k = flat % dims[2]
            j = (flat // dims[2]) % dims[1]
            i = flat // (dims[1] * dims[2])
            idx = jnp.stack([i, j, k], -1).astype(lo.dtype)
            x = lo + (idx + 0.5) * h
            lp = f({s: x[:, n] for n, s in enumerate(POSE_SITES)}, obs)
            # NaN (never expected) counts as zero density, reported by the caller
            return jnp.where(jnp.isnan(lp), -jnp.inf, lp)

        return jax.lax.map(chunk, jnp.arange(_BLOCK)).reshape(-1)

    return stored(block, program_identity("inference.grid.block", model, scenario))


def _evaluate(model, scenario, obs, lo, h, dims) -> np.ndarray:
    block = _block_fn(model, scenario)
    total = int(np.prod(dims))
    per = _BLOCK * _CHUNK
    lo_j, h_j = jnp.asarray(lo, jnp.float32), jnp.asarray(h, jnp.float32)
    dims_j = jnp.asarray(dims, jnp.int32)
    out = [np.asarray(block(lo_j, h_j, dims_j, jnp.int32(s), obs)) for s in range(0, total, per)]
    return np.concatenate(out)[:total].astype(np.float64).reshape(dims)


def _line_width(w: np.ndarray, h: float, axis: int) -> float:
    """Entropy width of the posterior along ``axis`` within lattice lines, averaged by line mass.

    A Gaussian line of sd ``s`` has entropy ``log(s sqrt(2 pi e))``, so ``exp(H) / sqrt(2 pi e)``
    is its sd; unlike the within-line variance it is not inflated by two separated modes on one
    line (two equal modes read as 2x one mode's sd, not as their distance).
    """
    x = np.moveaxis(w, axis, -1)
    m = x.sum(-1)
    ok = m > 0
    p = x[ok] / m[ok][:, None]
    # p log p, with log 1 = 0 where p = 0: the same sum as masking those terms, one pass fewer
    ent = -np.sum(p * np.log(np.where(p > 0, p, 1.0)), -1)
    return float(h * np.sum(m[ok] * np.exp(ent)) / m[ok].sum() / math.sqrt(2 * math.pi * math.e))


def _weights(lp):
    top = np.max(lp)
    if not np.isfinite(top):
        raise FloatingPointError("grid: every lattice cell has zero density (check the measurements)")
    return lp - top, top


def grid_posterior(model: GraspModel, scenario: Scenario, obs: Observations, *, spacing=None,
                   bounds=None, max_points: int = MAX_POINTS,
                   resolution: float = RESOLUTION) -> GridPosterior:
    """Reference posterior of ``model`` given ``obs`` on an adaptively chosen lattice.

    Parameters
    ----------
    spacing : (3,) floats, optional
        Fix the cell size per axis (skips the adaptive resolution rule).
    bounds : ((lo, hi),) * 3, optional
        Fix the lattice box (skips the mass-locating passes).
    max_points : int
        Cap on the number of cells of one pass.
    resolution : float
        Cells per conditional posterior sd of the final lattice.
    """
    _check_model(model, scenario)
    mu = np.asarray(scenario.prior.mean, float)
    sd0 = np.asarray(scenario.prior.sigma_init, float)
    if bounds is None:
        lo, hi = mu - 6 * sd0, mu + 6 * sd0
    else:
        b = np.asarray(bounds, float)
        if b.shape != (3, 2):
            raise ValueError(f"bounds: expected ((lo, hi),) * 3, got {bounds!r}")
        lo, hi = b[:, 0], b[:, 1]
    if np.any(hi <= lo):
        raise ValueError(f"bounds: each (lo, hi) needs hi > lo, got {bounds!r}")
    if spacing is not None:
        spacing = np.asarray(spacing, float)
        if spacing.shape != (3,) or np.any(spacing <= 0):
            raise ValueError(f"spacing: expected 3 positive values, got {spacing!r}")
    box0 = (lo.copy(), hi.copy())

    def lattice(lo, hi, h):
        dims = np.maximum(np.ceil((hi - lo) / h - 1e-9).astype(int), 1)
        return dims, (hi - lo) / dims

    if spacing is not None and bounds is not None:
        dims, h = lattice(lo, hi, spacing)
        passes, limited, capped = 1, False, False
        lp = _evaluate(model, scenario, obs, lo, h, dims)
    else:
        h = (hi - lo) / COARSE_POINTS if spacing is None else spacing
        limited, passes, capped = False, 0, False
        while passes < MAX_PASSES:
            passes += 1
            dims, h = lattice(lo, hi, h)
            if np.prod(dims, dtype=float) > max_points:
                h = h * (np.prod(dims, dtype=float) / max_points) ** (1 / 3) * 1.001
                dims, h = lattice(lo, hi, h)
                limited = True
            lp = _evaluate(model, scenario, obs, lo, h, dims)
            evaluated = (lo, h, dims, limited)  # the lattice lp lives on
            rel, _ = _weights(lp)
            keep = rel > -MASS_LOG_CUT
            new_lo, new_hi = lo.copy(), hi.copy()
            if bounds is None:
                for a in range(3):
                    other = tuple(b for b in range(3) if b != a)
                    idx = np.nonzero(keep.any(axis=other))[0]
                    new_lo[a] = max(lo[a] + (idx[0] - 2) * h[a], box0[0][a])
                    new_hi[a] = min(lo[a] + (idx[-1] + 3) * h[a], box0[1][a])
            if spacing is not None:
                want = h
            else:
                w = np.exp(rel)
                cond = np.array([_line_width(w, h[a], a) for a in range(3)])
                want = np.maximum(cond / resolution, h / 8)
            tiny = 1e-9 * (box0[1] - box0[0])
            contained = np.all(new_lo >= lo - tiny) and np.all(new_hi <= hi + tiny)
            # a pass that would shrink the box by 2x or more is worth doing
            worth_shrinking = np.prod((new_hi - new_lo) / (hi - lo)) < 0.5
            if contained and not worth_shrinking and (np.all(h <= 1.25 * want) or limited):
                break
            lo, hi, h = new_lo, new_hi, np.minimum(want, (new_hi - new_lo) / 8)
            limited = False
        else:
            capped = True  # no break: the cap ran out with the next lattice already chosen
        lo, h, dims, limited = evaluated  # summarise the last lattice evaluated, not the next one
    return _summarise(lp, lo, h, dims, passes, limited, capped)


def _summarise(lp, lo, h, dims, passes, limited, capped=False) -> GridPosterior:
    rel, top = _weights(lp)
    w = np.exp(rel)
    z = w.sum()
    log_w = rel - np.log(z)
    p = w / z
    axes = {s: lo[a] + (np.arange(dims[a]) + 0.5) * h[a] for a, s in enumerate(POSE_SITES)}
    marg, mean, sd = {}, {}, {}
    for a, s in enumerate(POSE_SITES):
        other = tuple(b for b in range(3) if b != a)
        pm = p.sum(axis=other)
        marg[s] = pm / h[a]
        mean[s] = float(np.sum(pm * axes[s]))
        sd[s] = float(np.sqrt(max(np.sum(pm * axes[s] ** 2) - mean[s] ** 2, 0.0)))
    th = axes["theta0"]
    # the cell straddling 0 contributes its positive half (midpoint rule, linear split)
    frac = np.clip((th + h[2] / 2) / h[2], 0.0, 1.0)
    mass_pos = float(np.sum(marg["theta0"] * h[2] * frac))
    log_ev = float(top + np.log(z) + np.sum(np.log(h)))
    return GridPosterior(
        axes=axes, log_weights=log_w, marginals=marg, mean=mean, sd=sd,
        mass_theta0_positive=mass_pos, log_evidence=log_ev, spacing=tuple(float(x) for x in h),
        bounds=tuple((float(lo[a]), float(lo[a] + dims[a] * h[a])) for a in range(3)),
        passes=passes, resolution_limited=bool(limited), pass_cap_reached=bool(capped),
    )


def best_new_log_lik(model: GraspModel, scenario: Scenario, obs: Observations, t: int,
                     post: GridPosterior) -> float:
    """The largest ``logG_t`` (attempt ``t``'s log-likelihood) over the cells of ``post``'s lattice.

    ``log_joint`` of the history holding only attempt ``t``, less that of the empty history (the
    log prior), with the compiled function of the passes (no other compile).
    """
    lo = np.asarray([b[0] for b in post.bounds])
    h, dims = np.asarray(post.spacing), np.asarray(post.log_weights.shape)
    with_t = _evaluate(model, scenario, obs.only(t), lo, h, dims)
    prior = _evaluate(model, scenario, obs.upto(0), lo, h, dims)
    ll = np.where(np.isfinite(prior), with_t - prior, -np.inf)
    return float(np.max(np.where(np.isnan(ll), -np.inf, ll)))


class GridState(NamedTuple):
    posterior: GridPosterior | None
    particles: dict  # site -> (n,) draws from the grid
    log_evidence: float


class GridEngine:
    """The grid reference under the engine contract (``kind = "exact"``, eager, not jittable).

    ``belief`` is ``n_samples`` draws from the lattice posterior (one chain, equal weights) with
    the grid's log-evidence.  ``EngineInfo``: ``steps`` = lattice passes, ``converged`` = the
    refinement stopped by its rule (not by the pass cap), ``log_evidence_increment`` the change
    in the lattice log-evidence, ``unexplained`` the contract's rule over the cells of the final
    lattice (:func:`best_new_log_lik` below ``LOG_LIK_FLOOR``); ``extra``: ``n_points``,
    ``resolution_limited``.
    """

    name = "grid"
    jittable = False
    has_evidence = True
    kind = "exact"
    records = frozenset({"log_evidence_increment", "steps", "converged", "unexplained"})
    extra_dims = {"n_points": (), "resolution_limited": ()}

    def __init__(self, model: GraspModel, scenario: Scenario, n_samples: int | None = None,
                 **grid_kwargs):
        _check_model(model, scenario)
        self.model, self.scenario = model, scenario
        self.n_samples = int(n_samples or scenario.filter.n_particles)
        self.grid_kwargs = grid_kwargs

    def init(self, rng_key) -> GridState:
        # N(prior.mean, prior.sigma_init) drawn directly, not with M0's ``Predictive``: the keys
        # reach different draws, and this draw is every grid episode's first plan
        mu = jnp.asarray(self.scenario.prior.mean)
        sd = jnp.asarray(self.scenario.prior.sigma_init)
        x = mu + sd * jax.random.normal(rng_key, (self.n_samples, 3))
        return GridState(None, {s: x[:, i] for i, s in enumerate(POSE_SITES)}, 0.0)

    def update(self, rng_key, state: GridState, obs: Observations):
        post = grid_posterior(self.model, self.scenario, obs, **self.grid_kwargs)
        draws = post.sample(rng_key, self.n_samples)
        capped = bool(post.pass_cap_reached)
        t = int(obs.count) - 1  # the newest attempt; none before the first
        best = best_new_log_lik(self.model, self.scenario, obs, t, post) if t >= 0 else 0.0
        info = blank_info(
            log_evidence_increment=np.asarray(post.log_evidence - state.log_evidence, np.float32),
            steps=np.asarray(post.passes, np.int32), converged=np.asarray(not capped),
            unexplained=np.asarray(not best > LOG_LIK_FLOOR),
            extra={"n_points": np.asarray(post.n_points, np.int64),
                   "resolution_limited": np.asarray(post.resolution_limited)},
        )
        return GridState(post, draws, post.log_evidence), info

    def belief(self, state: GridState) -> Belief:
        n = self.n_samples
        return Belief(
            particles={k: v[None] for k, v in state.particles.items()},
            log_weights=jnp.full((1, n), -math.log(n)),
            log_evidence=jnp.full((1,), state.log_evidence, jnp.float32),  # 0 before any attempt: exact
            collapsed=jnp.zeros((1,), bool),
        )
