import jax.numpy as jnp

from probgrasp.models import Scenario, get_model, latent_sites


def test_paper_model_sites():
    assert latent_sites(get_model("paper"), Scenario()) == ("x0", "y0", "theta0")


def test_demo_stub_runs():
    from probgrasp.sim import contact

    sc = Scenario()
    c = contact(sc.shape, sc.gripper_model, jnp.zeros(3), jnp.asarray(sc.object.true_pose))
    assert bool(c.touched.all())
