"""SE(2) helpers against independent NumPy formulas (homogeneous 3x3 matrices)."""

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from probgrasp.sim.geometry import (
    compose,
    inverse,
    relative_pose,
    rotation,
    transform_points,
    wrap_deg,
    wrap_half_turn,
)

# float32 arithmetic on coordinates up to ~10 and angles up to 360 deg: 1e-4 absolute is
# ~100 ulps at that scale, far below any geometric error we care about.
ATOL = 1e-4

coord = st.floats(-10, 10, allow_nan=False)
angle = st.floats(-720, 720, allow_nan=False)
pose_st = st.tuples(coord, coord, angle)


def mat(p):
    """Homogeneous matrix of a pose (x, y, theta_deg): the independent oracle."""
    t = np.deg2rad(p[2])
    return np.array([[np.cos(t), -np.sin(t), p[0]], [np.sin(t), np.cos(t), p[1]], [0, 0, 1.0]])


def pose_of(m):
    return np.array([m[0, 2], m[1, 2], np.rad2deg(np.arctan2(m[1, 0], m[0, 0]))])


def angle_close(a, b, period=360.0, atol=ATOL * 10):
    d = (np.asarray(a) - np.asarray(b) + period / 2) % period - period / 2
    return np.all(np.abs(d) < atol)


@settings(max_examples=60, deadline=None)
@given(pose_st, pose_st)
def test_compose_matches_matrix_product(a, b):
    got = np.asarray(compose(jnp.asarray(a), jnp.asarray(b)))
    want = pose_of(mat(a) @ mat(b))
    np.testing.assert_allclose(got[:2], want[:2], atol=ATOL)
    assert angle_close(got[2], want[2])
    assert -180 <= got[2] < 180


@settings(max_examples=60, deadline=None)
@given(pose_st)
def test_inverse_matches_matrix_inverse(p):
    got = np.asarray(inverse(jnp.asarray(p)))
    want = pose_of(np.linalg.inv(mat(p)))
    np.testing.assert_allclose(got[:2], want[:2], atol=ATOL)
    assert angle_close(got[2], want[2])
    ident = np.asarray(compose(jnp.asarray(p), inverse(jnp.asarray(p))))
    np.testing.assert_allclose(ident[:2], 0, atol=ATOL)
    assert angle_close(ident[2], 0)


@settings(max_examples=60, deadline=None)
@given(pose_st, st.tuples(coord, coord))
def test_transform_points_matches_matrix(p, q):
    got = np.asarray(transform_points(jnp.asarray(p), jnp.asarray(q)))
    want = (mat(p) @ np.array([q[0], q[1], 1.0]))[:2]
    np.testing.assert_allclose(got, want, atol=ATOL)


@settings(max_examples=60, deadline=None)
@given(pose_st, pose_st)
def test_relative_pose_is_gripper_in_object_frame(grasp, obj):
    got = np.asarray(relative_pose(jnp.asarray(grasp), jnp.asarray(obj)))
    want = pose_of(np.linalg.inv(mat(obj)) @ mat(grasp))
    np.testing.assert_allclose(got[:2], want[:2], atol=ATOL)
    assert angle_close(got[2], want[2], period=180.0)  # 180-degree grasp symmetry
    assert -90 <= got[2] < 90


@settings(max_examples=100, deadline=None)
@given(st.floats(-1e4, 1e4, allow_nan=False))
def test_wraps(a):
    w = float(wrap_deg(jnp.asarray(a, jnp.float32)))
    h = float(wrap_half_turn(jnp.asarray(a, jnp.float32)))
    assert -180 <= w < 180 and -90 <= h < 90
    # float32 of angles up to 1e4 deg carries ~1e-3 deg of rounding
    assert angle_close(w, a, 360.0, atol=2e-3) and angle_close(h, a, 180.0, atol=2e-3)


def test_wrap_boundaries():
    np.testing.assert_array_equal(wrap_deg(jnp.array([180.0, -180.0, 540.0])), [-180.0, -180.0, -180.0])
    np.testing.assert_array_equal(wrap_half_turn(jnp.array([90.0, -90.0, 270.0])), [-90.0, -90.0, -90.0])


def test_rotation_and_batching():
    th = np.array([0.0, 30.0, -120.0])
    got = np.asarray(rotation(jnp.asarray(th)))
    want = np.stack([mat((0, 0, t))[:2, :2] for t in th])
    np.testing.assert_allclose(got, want, atol=ATOL)
    a = np.random.default_rng(0).normal(size=(4, 1, 3)) * [1, 1, 90]
    b = np.random.default_rng(1).normal(size=(1, 5, 3)) * [1, 1, 90]
    out = np.asarray(compose(jnp.asarray(a), jnp.asarray(b)))
    assert out.shape == (4, 5, 3)
    np.testing.assert_allclose(out[2, 3, :2], pose_of(mat(a[2, 0]) @ mat(b[0, 3]))[:2], atol=ATOL)


@pytest.mark.parametrize("p", [(1.0, 2.0, 30.0), (-0.5, 0.2, -170.0)])
def test_relative_pose_of_object_itself_is_identity(p):
    np.testing.assert_allclose(relative_pose(jnp.asarray(p), jnp.asarray(p)), 0, atol=ATOL)
