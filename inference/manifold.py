"""Importance sampling on the contact manifold of the newest touch (engine ``manifold``).

A precise touch confines the pose to a thin set, the *contact manifold* of grasp ``G`` and
readings ``(d1, d2)`` (Koval, Pollard and Srinivasa's manifold particle filter samples there).
For the parallel-jaw model it is solvable in closed form, so the proposal draws poses on it
directly and the weights stay exact (derivation in ``docs/precise.md``).

Coordinates.  In the gripper frame of ``G = (gx, gy, theta_g)`` a pose is ``(s0, t0, theta0)``:
``s0`` along the finger line, ``t0`` along the closing axis (``sim/contact.py``).  The map to
``(x0, y0, theta0)`` is a rotation plus a shift, ``|det J| = 1``, so densities carry over
unchanged.  Shifting the object by ``t0`` along the closing axis shifts every contact by it::

    d1* = t0 + T1(s0, theta0),    d2* = -t0 + T2(s0, theta0)

(``T = raw_distances`` at ``t0 = 0``; any convex shape).  With Gaussian noise ``sd`` and both
fingers scored the likelihood factorises exactly::

    N(d1; d1*, sd^2) N(d2; d2*, sd^2) = N(t0; m_d, sd^2/2) N(d1 + d2; W(s0, theta0), 2 sd^2)

with ``W = T1 + T2`` (the width reading) and ``m_d = (d1 - T1 + T2 - d2) / 2``.  So the
manifold is a curve per contact branch: ``s0`` is free, ``d1 + d2 = W`` picks ``theta0`` on
each monotone piece of ``W`` (long side, short side, corners: every piece of the piecewise
smooth ``W``), and ``t0`` follows from ``d1 - d2``.

Proposal ``q_m(s0, theta0, t0) = q(s0) q(theta0 | s0) q(t0 | s0, theta0)``:

* ``t0 | s0, theta0``: Gaussian, the prior's ``t0 | s0`` times the scored fingers'
  ``N(t0; y_j, sd^2)`` (``y1 = d1 - T1``, ``y2 = T2 - d2``; a finger that reported no touch gives
  no term, so a miss falls back on the prior) times every other attempt's scored fingers,
  linearised in ``t0`` (a secant over +-1 sd of the first two factors).
* ``theta0 | s0``: the prior's ``theta0`` range (mean +- 6 sd) is cut at ``K`` nodes (plus the
  kinks of ``W``, ``theta_g + k 90`` degrees, jaws square to a side); on interval ``k`` the
  residual ``z = (d1 + d2 - W)/(sqrt 2 sd)`` is taken linear between the nodes, and ``theta0`` is
  drawn from ``N(z; 0, 1)`` truncated to the interval (uniform where ``z`` is flat on it, where
  ``|z| > Z_CUT`` on all of it, or where a finger is unscored). Interval ``k`` is picked with
  probability ``pi_k``: the importance ratio ``p(O_k, T_1:t) / g_k(O_k)`` of the exact target at
  the component's representative point ``O_k`` (its ``z = 0`` point, clipped to the interval, with
  ``t0`` at its conditional mean) -- the component's mass when it matches the target's shape. The
  target there includes every earlier attempt, so later attempts pick the branches where the
  manifold meets the earlier ones.
* ``s0``: piecewise uniform on ``M`` cells, cell probabilities ``(1 - FLOOR) h_m / sum h +
  FLOOR / M`` with ``h_m = sum_k pi_k`` at the cell centre (the posterior's ``s0`` profile); the
  box starts at the prior's ``s0`` mean +- 6 sd and is narrowed ``PASSES - 1`` times to the cells
  within ``MASS_LOG_CUT`` nats of the largest (two cells of margin), as the grid's passes do.
  ``pi`` is computed at the cell centre and used for every ``s0`` in the cell, so ``q(theta0 |
  s0)`` is an exact density.

The full proposal is the defensive mixture ``q = (1 - ALPHA) q_m + ALPHA p0`` with ``p0`` the
model's prior (its own draws and log-density), which covers every pose ``q_m`` misses (outside
the boxes, unmodelled branches, a touch flag the geometry contradicts) and bounds every weight by
``L / ALPHA``.  Each particle's weight is ``p(O) p(T_1:t | O) / q(O)``, evaluated with the model's
own ``log_joint``: exact for any pose-only model (the Gaussian noise is only the proposal's
guess), so the belief is Bayes-correct and ``mean(w)`` is an unbiased estimate of ``p(T_1:t)``.

Every update proposes afresh for the whole history ``T_1:t`` on the manifold of the newest attempt
with both fingers scored (else one, else the newest), so the belief does not degrade with the
number of attempts; ``log_evidence_increment`` is the change in the log of that estimate.
Diagnostics: ``ess_before_resampling`` the Kish ESS of the weights (nothing is resampled),
``collapsed`` by the contract's rule, ``converged`` False below ``MIN_ESS_FRACTION * N``;
``extra["defensive_weight"]`` the weight carried by the prior draws (large: the manifold missed).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from jax.scipy.special import log_ndtr, logsumexp, ndtri

from probgrasp.inference.belief import ess_from_log_weights, normalise_log_weights
from probgrasp.inference.contract import blank_info, degenerate
from probgrasp.inference.sequential import ParticleState, SequentialEngine
from probgrasp.inference.steps.weigh import max_weight, unexplained
from probgrasp.models.grasp_model import POSE_SITES, GraspModel
from probgrasp.models.scenario import Scenario
from probgrasp.sim.contact import raw_distances

__all__ = ["ManifoldEngine", "ALPHA", "CELL_FLOOR", "S_CELLS", "THETA_INTERVALS", "PASSES",
           "MIN_ESS_FRACTION"]

ALPHA = 0.05  # weight of the prior in the defensive mixture
CELL_FLOOR = 0.05  # share of the s0 cells' probability spread uniformly over the box
S_CELLS = 128  # cells of the s0 profile
THETA_INTERVALS = 256  # intervals of the theta0 range (+5 splits at the kinks theta_g + k 90)
PASSES = 3  # s0 boxes: the prior's, then narrowed twice
BOX_SD = 6.0  # prior sd either side of the prior mean in the first s0 box and the theta0 range
MASS_LOG_CUT = 40.0  # nats below the largest cell that still count as mass (grid.py's rule)
Z_CUT = 8.0  # |z| beyond which an interval's Gaussian factor is treated as flat
MIN_ESS_FRACTION = 0.1  # converged False below this Kish ESS / N
_LOG_2PI = math.log(2 * math.pi)


def _log_diff_ndtr(a, b):
    """``log(Phi(b) - Phi(a))`` for ``a < b``, stable in both tails."""
    right = a > 0  # both in the upper tail: Phi(b) - Phi(a) = Phi(-a) - Phi(-b)
    hi = jnp.where(right, log_ndtr(-a), log_ndtr(b))
    lo = jnp.where(right, log_ndtr(-b), log_ndtr(a))
    d = jnp.minimum(lo - hi, -1e-30)
    return hi + jnp.where(d > -0.693, jnp.log(-jnp.expm1(d)), jnp.log1p(-jnp.exp(d)))


def _tn_sample(u, a, b):
    """Inverse-CDF draw of ``N(0, 1)`` truncated to ``[a, b]`` (``u`` uniform; ``min |z| <= Z_CUT``)."""
    right = a > 0
    pa = jnp.where(right, jnp.exp(log_ndtr(-b)), jnp.exp(log_ndtr(a)))
    pb = jnp.where(right, jnp.exp(log_ndtr(-a)), jnp.exp(log_ndtr(b)))
    x = ndtri(jnp.clip(pa + u * (pb - pa), 1e-37, 1.0 - 1e-7))
    return jnp.clip(jnp.where(right, -x, x), a, b)


class ManifoldEngine(SequentialEngine):
    """Contact-manifold importance sampling under the engine contract (weighted, jittable).

    ``n_particles`` defaults to ``scenario.smc.n_particles``.  Pose-only models (latent sites
    ``x0, y0, theta0``); refuses others with ``ValueError`` naming ``model``.
    """

    name = "manifold"
    has_evidence = True
    records = frozenset({"log_evidence_increment", "ess_before_resampling", "distinct_ancestors",
                         "distinct_particles", "max_weight", "steps", "unexplained", "collapsed",
                         "converged"})
    extra_dims = {"defensive_weight": ()}

    def __init__(self, model: GraspModel, scenario: Scenario, n_particles: int | None = None):
        super().__init__(model, scenario, int(n_particles or scenario.smc.n_particles))
        if tuple(self.sites) != POSE_SITES:
            raise ValueError(f"model: the manifold engine supports pose-only models with latent "
                             f"sites {POSE_SITES}; model {model.name!r} has {tuple(self.sites)}")
        self.attempt = self._attempt
        self._update = _compiled_update(self)

    def __repr__(self):
        return f"ManifoldEngine({self.model.name!r}, n={self.n_particles})"

    def init(self, rng_key) -> ParticleState:
        st = super().init(rng_key)
        # strong float32 throughout: the state after an update has these types (no second compile)
        return st._replace(particles={s: v.astype(jnp.float32) for s, v in st.particles.items()},
                           log_weights=st.log_weights.astype(jnp.float32))

    def blank_info(self, state):
        n = jnp.asarray(float(self.n_particles))
        return blank_info(ess_before_resampling=ess_from_log_weights(state.log_weights),
                          distinct_ancestors=n, distinct_particles=n,
                          max_weight=max_weight(state.log_weights),
                          extra={"defensive_weight": jnp.zeros((), jnp.float32)})

    # -- the proposal ------------------------------------------------------------------------
    def _geometry(self, obs, a, t):
        """Grasp, readings and scored fingers of slot ``a``, the prior in its gripper frame, and
        the other scored fingers of attempts ``<= t``."""
        sc = self.scenario
        g = obs.grasp[a].astype(jnp.float32)
        d = obs.distance[a].astype(jnp.float32)
        scored = obs.touched[a].astype(jnp.float32)
        c, s = jnp.cos(jnp.deg2rad(g[2])), jnp.sin(jnp.deg2rad(g[2]))
        mu = jnp.asarray(sc.prior.mean, jnp.float32)
        var = jnp.square(jnp.asarray(sc.prior.sigma_init, jnp.float32))
        dx, dy = mu[0] - g[0], mu[1] - g[1]
        ms, mt = c * dx + s * dy, c * dy - s * dx
        vs = c * c * var[0] + s * s * var[1]
        vt = s * s * var[0] + c * c * var[1]
        cst = c * s * (var[1] - var[0])
        slots = jnp.arange(obs.capacity)
        other = (obs.mask & (slots <= t) & (slots != a))[:, None] & obs.touched
        return dict(g=g, d=d, scored=scored, c=c, s=s, ms=ms, vs=vs, mt=mt, slope=cst / vs,
                    og=obs.grasp.astype(jnp.float32), od=obs.distance.astype(jnp.float32),
                    oscored=other.astype(jnp.float32),
                    vt_s=jnp.maximum(vt - cst * cst / vs, 1e-12), mu_th=mu[2],
                    sd_th=jnp.sqrt(var[2]))

    def _pose(self, geo, s0, t0, th):
        g, c, s = geo["g"], geo["c"], geo["s"]
        x, y, th = jnp.broadcast_arrays(g[0] + c * s0 - s * t0, g[1] + s * s0 + c * t0, th)
        return jnp.stack([x, y, th], -1)

    def _offsets(self, geo, s0, th):
        """``(T1, T2)`` ``(..., 2)``: raw contact distances at ``t0 = 0``."""
        sc = self.scenario
        return raw_distances(sc.shape, sc.gripper_model, geo["g"], self._pose(geo, s0, 0.0, th))

    def _z(self, geo, T):
        """Width residual in units of its sd; 0 (flat) unless both fingers are scored."""
        sd = self.scenario.sensor.noise_sd
        both = geo["scored"][0] * geo["scored"][1]
        return both * (geo["d"][0] + geo["d"][1] - T[..., 0] - T[..., 1]) / (math.sqrt(2) * sd)

    def _t0_conditional(self, geo, s0, th, T):
        """Mean and variance of ``t0 | s0, theta0``: the prior's ``t0 | s0`` x the manifold
        attempt's scored fingers x every other scored finger, linearised in ``t0`` (secant over
        +-1 sd of the first two factors' product)."""
        sc = self.scenario
        sd2 = sc.sensor.noise_sd ** 2
        a1, a2 = geo["scored"][0], geo["scored"][1]
        y1 = geo["d"][0] - T[..., 0]
        y2 = T[..., 1] - geo["d"][1]
        mp = geo["mt"] + geo["slope"] * (s0 - geo["ms"])
        prec = 1.0 / geo["vt_s"] + (a1 + a2) / sd2
        m0 = (mp / geo["vt_s"] + (a1 * y1 + a2 * y2) / sd2) / prec
        h = jax.lax.rsqrt(prec)
        plus = raw_distances(sc.shape, sc.gripper_model, geo["og"],
                             self._pose(geo, s0, m0 + h, th)[..., None, :])
        minus = raw_distances(sc.shape, sc.gripper_model, geo["og"],
                              self._pose(geo, s0, m0 - h, th)[..., None, :])
        slope = (plus - minus) / (2 * h[..., None, None])
        mid = 0.5 * (plus + minus)
        # a finger the geometry has miss (or start inside) reads nothing about t0 here
        use = geo["oscored"] * ((mid > 0) & (mid < sc.gripper.max_opening))
        p_other = jnp.sum(use * slope * slope, (-2, -1)) / sd2
        shift = jnp.sum(use * slope * (geo["od"] - mid), (-2, -1)) / sd2
        prec = prec + p_other
        return m0 + shift / prec, 1.0 / prec

    def _nodes(self, geo):
        lo = geo["mu_th"] - BOX_SD * geo["sd_th"]
        hi = geo["mu_th"] + BOX_SD * geo["sd_th"]
        base = jnp.linspace(lo, hi, THETA_INTERVALS + 1)
        # W has its kinks where the jaws are square to a side: theta0 = theta_g + k 90 degrees
        kinks = jnp.clip(geo["g"][2] + 90.0 * jnp.arange(-2, 3), lo, hi)
        return jnp.sort(jnp.concatenate([base, kinks]))

    def _components(self, geo, nodes, s0):
        """Per interval at ``s0`` (broadcast ``(..., 1)`` against nodes): ``z`` at the nodes, the
        Gaussian flag and bounds ``(a, b)``."""
        z = self._z(geo, self._offsets(geo, s0, nodes))
        z0, z1 = z[..., :-1], z[..., 1:]
        a, b = jnp.minimum(z0, z1), jnp.maximum(z0, z1)
        gauss = (b - a > 1e-4) & (jnp.minimum(jnp.abs(a), jnp.abs(b)) * ((a > 0) | (b < 0)) <= Z_CUT)
        return z0, z1, a, b, gauss

    def _log_g_theta(self, th, nodes, k, z0, z1, a, b, gauss):
        """``log`` density of component ``k`` (gathered ``z0, z1, a, b, gauss``) at ``th``."""
        h = nodes[k + 1] - nodes[k]
        x = z0 + (th - nodes[k]) / jnp.where(h > 0, h, 1.0) * (z1 - z0)
        log_tn = (-0.5 * x * x - 0.5 * _LOG_2PI - _log_diff_ndtr(a, jnp.where(gauss, b, a + 1.0))
                  + jnp.log(jnp.where(gauss, b - a, 1.0)) - jnp.log(jnp.where(h > 0, h, 1.0)))
        return jnp.where(gauss, log_tn, -jnp.log(jnp.where(h > 0, h, 1.0)))

    def _profile(self, geo, nodes, s0_cells, log_target):
        """``log pi`` ``(M, K)`` (unnormalised) at the cell centres ``s0_cells`` ``(M,)``."""
        s0 = s0_cells[:, None]
        z0, z1, a, b, gauss = self._components(geo, nodes, s0)
        h = nodes[1:] - nodes[:-1]
        frac = jnp.where(gauss, jnp.clip(-z0 / jnp.where(z1 != z0, z1 - z0, 1.0), 0.0, 1.0), 0.5)
        th = nodes[:-1] + frac * h
        T = self._offsets(geo, s0, th)
        m, v = self._t0_conditional(geo, s0, th, T)
        k = jnp.broadcast_to(jnp.arange(nodes.shape[0] - 1), th.shape)
        lg = self._log_g_theta(th, nodes, k, z0, z1, a, b, gauss) - 0.5 * (_LOG_2PI + jnp.log(v))
        pose = self._pose(geo, s0, m, th)
        lp = log_target(pose.reshape(-1, 3)).reshape(th.shape)
        lpi = lp - lg
        return jnp.where((h > 0) & jnp.isfinite(lpi), lpi, -jnp.inf)

    def _s0_boxes(self, geo, nodes, log_target):
        """The last s0 box ``(lo, ds)``, its cells' log probabilities ``(M,)`` and ``log pi``
        ``(M, K)`` normalised per cell (one profile per pass, ``fori_loop``: one compiled copy)."""
        half = BOX_SD * jnp.sqrt(geo["vs"])
        lo0, hi0 = geo["ms"] - half, geo["ms"] + half
        idx = jnp.arange(S_CELLS)

        def one_pass(_, carry):
            lo, hi, _, _, _ = carry
            ds = (hi - lo) / S_CELLS
            lpi = self._profile(geo, nodes, lo + (idx + 0.5) * ds, log_target)
            lh = logsumexp(lpi, -1)
            keep = lh > jnp.max(lh) - MASS_LOG_CUT
            first = jnp.min(jnp.where(keep, idx, S_CELLS))
            last = jnp.max(jnp.where(keep, idx, -1))
            ok = last >= first  # some cell has mass (else keep the box)
            new_lo = jnp.where(ok, jnp.maximum(lo + (first - 2) * ds, lo0), lo)
            new_hi = jnp.where(ok, jnp.minimum(lo + (last + 3) * ds, hi0), hi)
            return new_lo, new_hi, lo, ds, lpi

        k = nodes.shape[0] - 1
        init = (lo0, hi0, lo0, (hi0 - lo0) / S_CELLS, jnp.zeros((S_CELLS, k), jnp.float32))
        _, _, lo, ds, lpi = jax.lax.fori_loop(0, PASSES, one_pass, init)
        ph = jnp.exp(normalise_log_weights(logsumexp(lpi, -1)))
        log_cell = jnp.log((1 - CELL_FLOOR) * ph + CELL_FLOOR / S_CELLS)
        return lo, ds, log_cell, normalise_log_weights(lpi, -1)

    def _plan(self, obs, t):
        """Everything the proposal for attempt ``t`` shares across particles, and the target."""
        fk = self.fk
        obs_t = obs.upto(t + 1)
        lj = jax.vmap(lambda p: fk.log_joint(p, obs_t))

        def log_target(pose):
            lp = lj({s: pose[:, i] for i, s in enumerate(POSE_SITES)})
            return jnp.where(jnp.isnan(lp), -jnp.inf, lp)

        # the manifold attempt: the newest with the most scored fingers
        cap = obs.capacity
        slots = jnp.arange(cap)
        score = jnp.where(slots <= t, obs.touched.sum(-1) * cap + slots, -1)
        geo = self._geometry(obs, jnp.argmax(score), t)
        nodes = self._nodes(geo)
        box = self._s0_boxes(geo, nodes, log_target)
        return geo, nodes, box, log_target

    def _frame_coords(self, geo, pose):
        dx, dy = pose[..., 0] - geo["g"][0], pose[..., 1] - geo["g"][1]
        return geo["c"] * dx + geo["s"] * dy, geo["c"] * dy - geo["s"] * dx

    def _log_q(self, geo, nodes, box, pose):
        """``(log q_m, log q)`` ``(n,)`` at poses ``(n, 3)``: the manifold component and the
        defensive mixture with the prior (module docstring)."""
        lo, ds, log_cell, log_pi = box
        s0, t0 = self._frame_coords(geo, pose)
        th = pose[:, 2]
        cell = jnp.floor((s0 - lo) / ds).astype(jnp.int32)
        inside = (cell >= 0) & (cell < S_CELLS) & (th >= nodes[0]) & (th <= nodes[-1])
        cell = jnp.clip(cell, 0, S_CELLS - 1)
        k = jnp.clip(jnp.searchsorted(nodes, th, side="right") - 1, 0, nodes.shape[0] - 2)
        comps = self._components(geo, nodes, s0[:, None])
        z0, z1, a, b, gauss = (jnp.take_along_axis(x, k[:, None], -1)[:, 0] for x in comps)
        m, v = self._t0_conditional(geo, s0, th, self._offsets(geo, s0, th))
        log_qm = (log_cell[cell] - jnp.log(ds) + jnp.take_along_axis(log_pi[cell], k[:, None], -1)[:, 0]
                  + self._log_g_theta(th, nodes, k, z0, z1, a, b, gauss)
                  - 0.5 * (_LOG_2PI + jnp.log(v) + jnp.square(t0 - m) / v))
        log_qm = jnp.where(inside & ~jnp.isnan(log_qm), log_qm, -jnp.inf)
        log_p0 = jax.vmap(self.fk.log_prior)({s: pose[:, i] for i, s in enumerate(POSE_SITES)})
        return log_qm, jnp.logaddexp(math.log1p(-ALPHA) + log_qm, math.log(ALPHA) + log_p0)

    def log_proposal(self, obs, t, pose):
        """``(log q_m, log q)`` of attempt ``t``'s proposal at poses ``(n, 3)`` (the densities the
        weights divide by; for checks of the derivation)."""
        geo, nodes, box, _ = self._plan(obs, t)
        return self._log_q(geo, nodes, box, jnp.asarray(pose, jnp.float32))

    def _draw(self, key, geo, nodes, box):
        """``n`` poses ``(n, 3)`` from the mixture and which came from the prior."""
        n = self.n_particles
        lo, ds, log_cell, log_pi = box
        k_comp, k_prior, k_cell, k_u, k_int, k_z, k_t = jax.random.split(key, 7)
        prior = self.fk.prior_draw(k_prior, n)
        p_pose = jnp.stack([jnp.asarray(prior[s], jnp.float32) for s in POSE_SITES], -1)
        from_prior = jax.random.uniform(k_comp, (n,)) < ALPHA
        cell = jax.random.categorical(k_cell, log_cell, shape=(n,))
        s0 = lo + (cell + jax.random.uniform(k_u, (n,))) * ds
        z0, z1, a, b, gauss = self._components(geo, nodes, s0[:, None])
        k = jax.random.categorical(k_int, log_pi[cell])

        def pick(x):
            return jnp.take_along_axis(x, k[:, None], -1)[:, 0]

        z0k, z1k, ak, bk, gk = pick(z0), pick(z1), pick(a), pick(b), pick(gauss)
        u = jax.random.uniform(k_z, (n,))
        x = _tn_sample(u, ak, jnp.where(gk, bk, ak + 1.0))
        frac = jnp.where(gk, (x - z0k) / jnp.where(z1k != z0k, z1k - z0k, 1.0), u)
        th = nodes[k] + jnp.clip(frac, 0.0, 1.0) * (nodes[k + 1] - nodes[k])
        m, v = self._t0_conditional(geo, s0, th, self._offsets(geo, s0, th))
        t0 = m + jnp.sqrt(v) * jax.random.normal(k_t, (n,))
        pose = jnp.where(from_prior[:, None], p_pose, self._pose(geo, s0, t0, th))
        return pose, from_prior

    # -- one attempt -------------------------------------------------------------------------
    def _attempt(self, key, st, obs, t):
        n = self.n_particles
        geo, nodes, box, log_target = self._plan(obs, t)
        pose, from_prior = self._draw(key, geo, nodes, box)
        _, log_q = self._log_q(geo, nodes, box, pose)
        log_w = log_target(pose) - log_q
        log_w = jnp.where(jnp.isnan(log_w), -jnp.inf, log_w)
        params = {s: pose[:, i] for i, s in enumerate(POSE_SITES)}

        log_z = logsumexp(log_w) - math.log(n)
        ok = jnp.isfinite(log_z)
        lw = normalise_log_weights(log_w)
        ess = ess_from_log_weights(lw)
        ll_new = jax.vmap(lambda p: self.fk.log_potential(p, obs, t))(params)
        lost = unexplained(ll_new) | ~ok
        nf = jnp.asarray(float(n))
        collapsed = lost | degenerate(ess, nf, n)
        info = blank_info(
            log_evidence_increment=jnp.where(ok, log_z - st.log_evidence, 0.0).astype(jnp.float32),
            ess_before_resampling=ess, distinct_ancestors=nf, distinct_particles=nf,
            max_weight=max_weight(lw), steps=jnp.asarray(PASSES, jnp.int32), unexplained=lost,
            collapsed=collapsed, converged=ess >= MIN_ESS_FRACTION * n,
            extra={"defensive_weight": jnp.sum(jnp.exp(lw) * from_prior).astype(jnp.float32)})
        st = st._replace(particles=params, log_weights=lw,
                         log_evidence=jnp.where(ok, log_z, st.log_evidence), collapsed=collapsed)
        return st, info


@functools.lru_cache(maxsize=32)
def _compiled_update(engine: ManifoldEngine):
    """The jitted update, one per configuration: equal engines (same settings) share it."""
    return jax.jit(functools.partial(SequentialEngine._update, engine))
