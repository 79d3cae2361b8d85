"""Contact distances against independent oracles.

Oracles
-------
* the long-side closed form of the architecture doc (``sim.long_side_distances``);
* a brute-force NumPy oracle (float64) written here: sample the object *boundary* densely.  The
  maximum of ``t`` over (object ∩ strip) is attained at a vertex of that convex set, and every
  such vertex lies on the object boundary (the strip's own lines are parallel), so boundary
  samples suffice.  With samples at spacing ``SPACING`` along every edge (endpoints included):

  - ``lower`` = max ``t`` over samples with ``|s| <= w/2 - DS`` is attained by true object points
    in a slightly narrower strip, so ``lower <= d`` (``d`` is non-decreasing in the strip width);
  - every boundary point is within ``SPACING/2`` of a sample, so
    ``upper`` = max ``t`` over samples with ``|s| <= w/2 + SPACING/2 + DS``, plus ``SPACING/2``,
    satisfies ``d <= upper``.

  ``DS = 1e-4`` absorbs the float32 rounding of the implementation's ``s`` coordinates (~1e-6 at
  these scales) even on steep edges, and ``TOL_T = 1e-4`` its rounding of ``t``; so the bracket
  ``lower - TOL_T <= d_impl <= upper + TOL_T`` is rigorous, with no tuned tolerance.
* a separating-axis test for "the strip meets the object" (project the vertices on the finger
  line).
"""

import os
import subprocess
import sys
import textwrap
import zlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from probgrasp.sim import ConvexPolygon, ParallelJawGripper, Rectangle, contact, long_side_distances
from probgrasp.sim.contact import raw_distances

SPACING = 0.004
DS = 1e-4
TOL_T = 1e-4
GRIP = ParallelJawGripper(finger_width=1.0, max_opening=4.0)
RECT = Rectangle(6.0, 2.0)
RECT_AS_POLYGON = ConvexPolygon(((3.0, -1.0), (3.0, 1.0), (-3.0, 1.0), (-3.0, -1.0)))
TRIANGLE = ConvexPolygon(((2.0, -1.0), (0.0, 2.0), (-1.5, -1.0)))
HEXAGON = ConvexPolygon(tuple((1.5 * np.cos(a), 1.0 * np.sin(a)) for a in np.linspace(0, 2 * np.pi, 7)[:-1]))
SHAPES = {"rectangle": RECT, "rect-as-polygon": RECT_AS_POLYGON, "triangle": TRIANGLE, "hexagon": HEXAGON}


def verts_np(shape):
    return np.asarray(shape.vertices(), float)


# --- the NumPy oracle ---------------------------------------------------------------------


def boundary_samples(verts, spacing=SPACING):
    pts = []
    k = len(verts)
    for i in range(k):
        a, b = verts[i], verts[(i + 1) % k]
        n = int(np.ceil(np.linalg.norm(b - a) / spacing)) + 1
        pts.append(a + np.linspace(0.0, 1.0, n)[:, None] * (b - a))
    return np.concatenate(pts)


def to_world(pose, pts):
    t = np.deg2rad(pose[..., 2])[..., None]
    x = pose[..., 0:1] + np.cos(t) * pts[:, 0] - np.sin(t) * pts[:, 1]
    y = pose[..., 1:2] + np.sin(t) * pts[:, 0] + np.cos(t) * pts[:, 1]
    return x, y  # (n_cfg, n_pts)


def gripper_coords(grasp, x, y):
    th = np.deg2rad(grasp[..., 2])[..., None]
    px, py = x - grasp[..., 0:1], y - grasp[..., 1:2]
    s = np.cos(th) * px + np.sin(th) * py
    t = -np.sin(th) * px + np.cos(th) * py
    return s, t


def sat_margin(shape, gripper, grasp, pose):
    """> 0 iff the strip meets the object: separating axis = the finger line."""
    grasp, pose = np.atleast_2d(grasp).astype(float), np.atleast_2d(pose).astype(float)
    h = gripper.finger_width / 2
    sv, _ = gripper_coords(grasp, *to_world(pose, verts_np(shape)))
    return np.minimum(h - sv.min(-1), sv.max(-1) + h)


def oracle(shape, gripper, grasp, pose):
    """(lower (n,2), upper (n,2), sat_margin (n,)): brackets of (d1, d2); margin > 0 iff the strip
    meets the object (separating axis on the finger line)."""
    grasp, pose = np.atleast_2d(grasp).astype(float), np.atleast_2d(pose).astype(float)
    h = gripper.finger_width / 2
    v = verts_np(shape)
    s, t = gripper_coords(grasp, *to_world(pose, boundary_samples(v)))
    out = []
    for sign in (1.0, -1.0):
        lo = np.where(np.abs(s) <= h - DS, sign * t, -np.inf).max(-1)
        hi = np.where(np.abs(s) <= h + SPACING / 2 + DS, sign * t, -np.inf).max(-1) + SPACING / 2
        out.append((lo, hi))
    lower = np.stack([out[0][0], out[1][0]], -1)
    upper = np.stack([out[0][1], out[1][1]], -1)
    return lower, upper, sat_margin(shape, gripper, grasp, pose)


def check_against_oracle(shape, gripper, grasp, pose):
    """Assert the implementation agrees with the oracle wherever the oracle is decisive.

    Returns counts of the regimes seen, so callers can check their cases were covered."""
    c = jax.tree.map(np.asarray, contact(shape, gripper, jnp.asarray(grasp, jnp.float32),
                                         jnp.asarray(pose, jnp.float32)))
    raw = np.asarray(raw_distances(shape, gripper, jnp.asarray(grasp, jnp.float32),
                                   jnp.asarray(pose, jnp.float32)))
    lower, upper, margin = oracle(shape, gripper, grasp, pose)
    opening = gripper.max_opening
    meets = margin > DS
    misses = margin < -DS
    # strip misses the object: both fingers miss, read 0
    assert not c.touched[misses].any()
    assert (c.distance[misses] == 0).all()
    assert c.valid[misses].all()
    m = np.broadcast_to(meets[:, None], lower.shape)
    has = m & np.isfinite(lower)
    # the raw distance lies in the bracket wherever the strip meets the object
    assert (raw[has] >= lower[has] - TOL_T).all(), np.max(lower[has] - raw[has])
    assert (raw[m] <= upper[m] + TOL_T).all(), np.max(raw[m] - upper[m])
    sure_touch = has & (lower > TOL_T)
    sure_miss = m & (upper < -TOL_T)
    assert c.touched[sure_touch].all()
    assert not c.touched[sure_miss].any() and (c.distance[sure_miss] == 0).all()
    d_lo, d_hi = np.minimum(lower, opening), np.minimum(upper, opening)
    assert (c.distance[sure_touch] >= d_lo[sure_touch] - TOL_T).all()
    assert (c.distance[sure_touch] <= d_hi[sure_touch] + TOL_T).all()
    sure_invalid = has & (lower > opening + TOL_T)
    sure_valid = upper < opening - TOL_T
    assert not c.valid[sure_invalid].any()
    # valid where the finger surely stops inside the stroke or the strip surely misses; a strip
    # that only grazes the object (|margin| <= DS) may read either way
    assert c.valid[sure_valid | misses[:, None]].all()
    assert (c.distance >= 0).all() and (c.distance <= opening).all()
    return {"miss": int(misses.sum()), "touch": int(sure_touch.sum()), "finger_miss": int(sure_miss.sum()),
            "invalid": int(sure_invalid.sum())}


def random_configs(rng, n, spread=3.5):
    grasp = np.stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(-180, 180, n)], -1)
    pose = np.stack([rng.uniform(-spread, spread, n), rng.uniform(-spread, spread, n),
                     rng.uniform(-180, 180, n)], -1)
    return grasp, pose


# --- tests ---------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(SHAPES))
def test_brute_force_random_poses(name):
    """Arbitrary poses: corners, short sides, misses and invalid grasps all occur (counted)."""
    rng = np.random.default_rng(zlib.crc32(name.encode()))  # hash() is salted per process
    grasp, pose = random_configs(rng, 1500)
    seen = check_against_oracle(SHAPES[name], GRIP, grasp, pose)
    assert min(seen["miss"], seen["touch"], seen["finger_miss"]) > 20, seen


@pytest.mark.parametrize("name", list(SHAPES))
def test_brute_force_invalid_grasps(name):
    """A short stroke: fingers often start inside the object."""
    rng = np.random.default_rng(7)
    grasp, pose = random_configs(rng, 800, spread=1.0)
    seen = check_against_oracle(SHAPES[name], ParallelJawGripper(0.6, 1.2), grasp, pose)
    assert seen["invalid"] > 20, seen


def test_brute_force_named_cases():
    """Hand-picked regimes on the paper's rectangle, each checked against the oracle."""
    cases = {  # grasp, pose
        "paper first grasp": ((0, 0, 0), (0, -0.3, -15)),
        "short side": ((0, 0, 90), (0.4, 0.1, 5)),
        "corner": ((2.8, 0.2, 0), (0, 0, 20)),
        "strip through one corner only": ((3.3, 0, 0), (0, 0, 0)),
        "clean miss": ((5, 0, 0), (0, 0, 0)),
        "object beyond the centre line": ((0, 2.5, 0), (0, 0, 0)),
        "finger starts inside": ((0, 3.5, 0), (0, 0, 0)),
        "long side, large angle": ((0.2, -0.1, 40), (0, 0, 0)),
    }
    grasp = np.array([g for g, _ in cases.values()], float)
    pose = np.array([p for _, p in cases.values()], float)
    check_against_oracle(RECT, GRIP, grasp, pose)
    c = contact(RECT, GRIP, jnp.asarray(grasp, jnp.float32), jnp.asarray(pose, jnp.float32))
    names = list(cases)
    assert not bool(c.touched[names.index("clean miss")].any())
    ob = names.index("object beyond the centre line")  # finger 1 runs to the centre
    assert not bool(c.touched[ob, 0]) and bool(c.touched[ob, 1])
    assert not bool(c.valid[names.index("finger starts inside"), 1])


def test_long_side_closed_form():
    """In its regime (both strip edges cross both long sides) the doc's formula is exact."""
    rng = np.random.default_rng(3)
    n = 4000
    grasp = np.stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-0.5, 0.5, n), rng.uniform(-35, 35, n)], -1)
    pose = np.stack([rng.normal(0, 0.3, n), rng.normal(0, 0.3, n), rng.normal(0, 8, n)], -1)
    # keep configurations whose whole strip (|s| <= w/2, out to |t| = 3) stays within |x| < a
    s = np.linspace(-0.5, 0.5, 3)[:, None]
    tt = np.linspace(-3, 3, 13)[None, :]
    th = np.deg2rad(grasp[:, 2])[:, None, None]
    wx = grasp[:, 0, None, None] + np.cos(th) * s - np.sin(th) * tt
    wy = grasp[:, 1, None, None] + np.sin(th) * s + np.cos(th) * tt
    to = np.deg2rad(pose[:, 2])[:, None, None]
    ox = np.cos(to) * (wx - pose[:, 0, None, None]) + np.sin(to) * (wy - pose[:, 1, None, None])
    ok = np.all(np.abs(ox) < 2.95, axis=(1, 2))
    # ... and both long sides on their own finger's side of the centre line (d1, d2 > 0)
    ok &= np.all(np.asarray(long_side_distances(RECT, GRIP, grasp, pose)) > 0.01, -1)
    assert ok.sum() > 1000
    g32, p32 = jnp.asarray(grasp[ok], jnp.float32), jnp.asarray(pose[ok], jnp.float32)
    want = np.asarray(long_side_distances(RECT, GRIP, g32, p32))
    for shape in (RECT, RECT_AS_POLYGON):
        c = contact(shape, GRIP, g32, p32)
        assert bool(c.touched.all()) and bool(c.valid.all())
        np.testing.assert_allclose(np.asarray(c.distance), want, atol=2e-5)  # float32 rounding


def test_rectangle_paths_agree():
    """The rectangle closed form and the generic polygon enumeration give the same answer."""
    rng = np.random.default_rng(11)
    grasp, pose = random_configs(rng, 20_000)
    g, p = jnp.asarray(grasp, jnp.float32), jnp.asarray(pose, jnp.float32)
    a, b = raw_distances(RECT, GRIP, g, p), raw_distances(RECT_AS_POLYGON, GRIP, g, p)
    hit = (np.asarray(a) > -0.5) & (np.asarray(b) > -0.5)
    # only the miss sentinel may differ, and only where the strip grazes the object
    margin = sat_margin(RECT, GRIP, grasp, pose)
    differ = (np.asarray(a) > -0.5) != (np.asarray(b) > -0.5)
    assert np.all(np.abs(margin[differ.any(-1)]) < 1e-4)
    np.testing.assert_allclose(np.asarray(a)[hit], np.asarray(b)[hit], atol=5e-5)


# --- hypothesis properties ------------------------------------------------------------------

coord = st.floats(-4, 4, allow_nan=False, width=32)
ang = st.floats(-360, 360, allow_nan=False, width=32)
pose3 = st.tuples(coord, coord, ang)
shape_name = st.sampled_from(list(SHAPES))

_JIT = {name: jax.jit(lambda g, p, s=shape: raw_distances(s, GRIP, g, p)) for name, shape in SHAPES.items()}
_JIT_C = {name: jax.jit(lambda g, p, s=shape: contact(s, GRIP, g, p)) for name, shape in SHAPES.items()}


def _unambiguous(name, grasp, pose, raw):
    """Away from the kinks where rounding may flip a flag (grazing strip, d ~ 0, d ~ opening)."""
    margin = sat_margin(SHAPES[name], GRIP, np.asarray(grasp), np.asarray(pose))
    raw = np.asarray(raw)
    far_from_opening = np.all(np.abs(raw - GRIP.max_opening) > 1e-3)
    return (np.abs(margin[0]) > 1e-3) & np.all(np.abs(raw) > 1e-3) & far_from_opening


@settings(max_examples=60, deadline=None)
@given(shape_name, pose3, pose3, pose3)
def test_invariant_under_common_rigid_motion(name, grasp, pose, motion):
    from probgrasp.sim.geometry import compose

    g, p, m = (jnp.asarray(x, jnp.float32) for x in (grasp, pose, motion))
    a = _JIT_C[name](g, p)
    b = _JIT_C[name](compose(m, g), compose(m, p))
    # moving both by up to |4| + rotation mixes rounding of coordinates ~8: 2e-4 absolute
    np.testing.assert_allclose(np.asarray(a.distance), np.asarray(b.distance), atol=2e-4)
    if _unambiguous(name, grasp, pose, _JIT[name](g, p)):
        np.testing.assert_array_equal(np.asarray(a.touched), np.asarray(b.touched))
        np.testing.assert_array_equal(np.asarray(a.valid), np.asarray(b.valid))


@settings(max_examples=60, deadline=None)
@given(shape_name, pose3, pose3)
def test_half_turn_swaps_fingers(name, grasp, pose):
    g = jnp.asarray(grasp, jnp.float32)
    flipped = g.at[2].add(180.0)
    p = jnp.asarray(pose, jnp.float32)
    a, b = _JIT_C[name](g, p), _JIT_C[name](flipped, p)
    np.testing.assert_allclose(np.asarray(a.distance), np.asarray(b.distance)[::-1], atol=1e-4)
    if _unambiguous(name, grasp, pose, _JIT[name](g, p)):
        np.testing.assert_array_equal(np.asarray(a.touched), np.asarray(b.touched)[::-1])


@settings(max_examples=80, deadline=None)
@given(shape_name, pose3, pose3)
def test_miss_iff_strip_misses_object(name, grasp, pose):
    g, p = jnp.asarray(grasp, jnp.float32), jnp.asarray(pose, jnp.float32)
    raw = np.asarray(_JIT[name](g, p))
    margin = sat_margin(SHAPES[name], GRIP, np.asarray(grasp), np.asarray(pose))
    if abs(margin[0]) < 1e-4:
        return  # grazing: float32 may decide either way
    meets = margin[0] > 0
    c = _JIT_C[name](g, p)
    if not meets:
        assert not bool(c.touched.any())
        np.testing.assert_array_equal(np.asarray(c.distance), 0.0)
    elif np.all(np.abs(raw) > 1e-3):
        # object ∩ strip is non-empty, so max t > 0 or min t < 0: some finger touches
        assert bool(c.touched.any())


# gradients: random points plus the kinks (exact corners on strip edges, phi = 0/90/180, misses)
_KINKS = [
    ((0, 0, 0), (0, 0, 0)), ((0, 0, 90), (0, 0, 0)), ((0, 0, 180), (0, 0, 0)),
    ((2.5, 0, 0), (0, 0, 0)),  # strip edge through the corners x = 3
    ((3.5, 0, 0), (0, 0, 0)),  # strip edge just at the corners from outside
    ((10, 0, 0), (0, 0, 0)),  # miss
    ((0, 0, 0), (0, -0.3, -15)), ((0, 3.5, 0), (0, 0, 0)), ((0, 1, 0), (0, 0, 0)),
    ((0, 0, 45), (0, 0, 0)), ((1e-8, 0, 1e-6), (0, 0, 0)),
]


@pytest.mark.parametrize("name", ["rectangle", "triangle"])  # the two code paths
def test_gradients_finite_everywhere(name):
    rng = np.random.default_rng(5)
    grasp, pose = random_configs(rng, 200)
    grasp = np.concatenate([grasp, np.array([g for g, _ in _KINKS], float)])
    pose = np.concatenate([pose, np.array([p for _, p in _KINKS], float)])
    shape = SHAPES[name]

    def total(g, p):
        return jnp.sum(contact(shape, GRIP, g, p).distance)

    dg, dp = jax.jit(jax.vmap(jax.grad(total, argnums=(0, 1))))(jnp.asarray(grasp, jnp.float32),
                                                                 jnp.asarray(pose, jnp.float32))
    assert np.all(np.isfinite(np.asarray(dg))) and np.all(np.isfinite(np.asarray(dp)))
    # and not all zero: the distances do depend on the pose
    assert np.abs(np.asarray(dp)).sum() > 0


def test_gradient_matches_long_side_closed_form():
    g = jnp.asarray([0.1, 0.05, 3.0])
    p = jnp.asarray([0.0, -0.3, -15.0])
    f = lambda gg, pp: contact(RECT, GRIP, gg, pp).distance  # noqa: E731
    ref = lambda gg, pp: long_side_distances(RECT, GRIP, gg, pp)  # noqa: E731
    for argnum in (0, 1):
        np.testing.assert_allclose(jax.jacfwd(f, argnum)(g, p), jax.jacfwd(ref, argnum)(g, p), atol=1e-4)


def test_broadcasting_and_shapes():
    c = contact(RECT, GRIP, jnp.zeros((4, 1, 3)), jnp.zeros((1, 5, 3)))
    assert c.distance.shape == (4, 5, 2) and c.touched.dtype == bool and c.valid.dtype == bool
    with pytest.raises(TypeError, match="shape"):
        contact("circle", GRIP, jnp.zeros(3), jnp.zeros(3))


def test_traced_rectangle_size():
    """The unknown-size model differentiates through the rectangle's length and width."""
    def d_sum(length, width):
        c = contact(Rectangle(length, width), GRIP, jnp.zeros(3), jnp.asarray([0, 0, 10.0]))
        return jnp.sum(c.distance)

    gl, gw = jax.grad(d_sum, (0, 1))(6.0, 2.0)
    # d1 + d2 = 2b/cos(phi) + w|tan(phi)| on the long sides: d/dwidth = 1/cos(10 deg), d/dlength = 0
    np.testing.assert_allclose([gl, gw], [0.0, 1 / np.cos(np.deg2rad(10.0))], atol=1e-5)


_X64_SCRIPT = textwrap.dedent(
    """
    import sys, numpy as np, jax, jax.numpy as jnp
    assert jax.config.jax_enable_x64
    from probgrasp.sim import contact, Rectangle, ConvexPolygon, ParallelJawGripper
    d = np.load(sys.argv[1])
    g, p = jnp.asarray(d["grasp"]), jnp.asarray(d["pose"])
    assert g.dtype == jnp.float64
    shapes = [Rectangle(6.0, 2.0), ConvexPolygon(((2.0, -1.0), (0.0, 2.0), (-1.5, -1.0)))]
    out = {}
    for i, s in enumerate(shapes):
        c = contact(s, ParallelJawGripper(1.0, 4.0), g, p)
        assert c.distance.dtype == jnp.float64
        out[f"d{i}"], out[f"t{i}"] = np.asarray(c.distance), np.asarray(c.touched)
    np.savez(sys.argv[2], **out)
    """
)


def test_float64_matches_float32(tmp_path):
    rng = np.random.default_rng(9)
    grasp, pose = random_configs(rng, 3000)
    np.savez(tmp_path / "in.npz", grasp=grasp, pose=pose)
    env = dict(os.environ, JAX_ENABLE_X64="1", JAX_PLATFORMS="cpu")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    subprocess.run([sys.executable, "-c", _X64_SCRIPT, str(tmp_path / "in.npz"), str(tmp_path / "out.npz")],
                   check=True, env=env, cwd=root, timeout=120)
    out = np.load(tmp_path / "out.npz")
    for i, shape in enumerate((RECT, TRIANGLE)):
        c = contact(shape, GRIP, jnp.asarray(grasp, jnp.float32), jnp.asarray(pose, jnp.float32))
        raw64_touch = out[f"t{i}"]
        d32, d64 = np.asarray(c.distance), out[f"d{i}"]
        same = np.asarray(c.touched) == raw64_touch
        # flags may differ only at kinks (d ~ 0 or a grazing strip), so at most a handful
        assert (~same).sum() <= 3
        # float32 rounding of coordinates ~4 gives ~1e-6; steep edges amplify, so 1e-3 on 99.9%
        err = np.abs(d32 - d64)[same]
        assert np.quantile(err, 0.999) < 1e-4 and np.median(err) < 1e-5
