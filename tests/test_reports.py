"""reports/: DataTree converter, atomic I/O, diagnostics, figures and the HTML/Markdown report.

Every DataTree here has 2 chains x 1000 draws and the paper scenario's capacity (6), so the
model evaluations inside ``belief_to_datatree`` compile once per test process.
"""

import html as html_lib
import json
import os
import re
import shutil
import subprocess
import warnings
from pathlib import Path

import arviz_stats as azs
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats
import xarray as xr

from probgrasp.inference.belief import Belief, normalise_log_weights
from probgrasp.inference.contract import sample_stats
from probgrasp.models import Observations, Scenario, get_model, log_joint_fn
from probgrasp.reports import diagnostics as diag
from probgrasp.reports.datatree import belief_to_datatree
from probgrasp.reports.io import atomic_write_text, load_datatree, save_datatree
from probgrasp.reports.synthetic import importance_belief
from probgrasp.rundir import RunDir

C, D = 2, 1000
SC = Scenario()
MODEL = get_model("paper")
SITES = ("x0", "y0", "theta0")


@pytest.fixture(scope="module")
def obs():
    # one centred grasp of the paper's rectangle at its true pose: readings from sim.contact
    from probgrasp.sim import contact

    c = contact(SC.shape, SC.gripper_model, jnp.zeros(3), jnp.asarray(SC.object.true_pose))
    return Observations.empty(SC.loop.max_attempts).append(jnp.zeros(3), c.distance, c.touched)


@pytest.fixture(scope="module")
def weighted(obs):
    b = importance_belief(jax.random.PRNGKey(0), MODEL, SC, obs, C, D)
    dt = belief_to_datatree(b, engine="pf-bayes", scenario=SC, obs=obs, attempt=1, seed=0)
    return b, dt


def _draws_belief(x0, y0, theta0):
    return Belief.from_draws({"x0": jnp.asarray(x0), "y0": jnp.asarray(y0), "theta0": jnp.asarray(theta0)})


def _dt0(belief, **kw):
    kw.setdefault("engine", "nuts")
    kw.setdefault("kind", "mcmc" if kw["engine"] == "nuts" else "weighted")
    return belief_to_datatree(belief, scenario=SC, obs=Observations.empty(SC.loop.max_attempts),
                              attempt=0, seed=0, **kw)


# --- datatree ------------------------------------------------------------------------------


def test_groups_dims_and_attrs(weighted, obs):
    _, dt = weighted
    for g in ("posterior", "particles", "sample_stats", "observed_data", "constant_data",
              "log_likelihood", "prior", "prior_predictive", "posterior_predictive"):
        assert g in dt.children, g
    assert dict(dt["posterior"].sizes) == {"chain": C, "draw": D}
    assert dict(dt["particles"].sizes) == {"chain": C, "particle": D}
    assert dt["log_likelihood"]["distance"].dims == ("chain", "draw", "attempt", "finger")
    np.testing.assert_array_equal(dt["observed_data"]["distance"].values, np.asarray(obs.distance[:1]))
    np.testing.assert_array_equal(dt["observed_data"]["touched"].values, np.asarray(obs.touched[:1]))
    np.testing.assert_array_equal(dt["constant_data"]["grasp"].values, np.zeros((1, 3)))
    assert Scenario.from_toml(dt.attrs["scenario"]) == SC
    assert dt.attrs["engine"] == "pf-bayes" and dt.attrs["attempt"] == 1
    assert "version_numpyro" in dt.attrs


def test_resampled_posterior_matches_weighted_particles(weighted):
    b, dt = weighted
    lw = np.asarray(normalise_log_weights(b.log_weights))
    for s in SITES:
        x = np.asarray(b.particles[s])
        w = np.exp(lw)
        m = np.sum(w * x, -1)
        sd = np.sqrt(np.sum(w * (x - m[:, None]) ** 2, -1))
        got = dt["posterior"][s].values.mean(-1)
        # D i.i.d. multinomial draws: the chain mean is within 5 standard errors of the weighted
        # mean (a 6e-7 two-sided chance per chain and site; the floor covers sd ~ 0)
        np.testing.assert_array_less(np.abs(got - m), 5 * sd / np.sqrt(D) + 1e-6)


def test_log_likelihood_matches_log_joint(weighted, obs):
    _, dt = weighted
    # oracle: log p(O, T) - log p(O) from models.log_joint, per posterior draw
    n = 200  # the first 200 draws of chain 0 keep the oracle's compile small
    post = {s: jnp.asarray(dt["posterior"][s].values[0, :n]) for s in SITES}
    lj = jax.jit(jax.vmap(log_joint_fn(MODEL, SC), (0, None)))
    expected = np.asarray(lj(post, obs) - lj(post, obs.upto(0)))
    ll = dt["log_likelihood"].isel(chain=0, draw=slice(0, n))
    got = (ll["distance"] + ll["touched"]).sum(("attempt", "finger")).values
    # float32 sums of terms up to ~1e3 in magnitude
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-3)


def test_unweighted_draws_are_kept_as_they_are():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(C, D))
    dt = _dt0(_draws_belief(x, x + 1, 10 * x))
    np.testing.assert_array_equal(dt["posterior"]["x0"].values, x.astype(np.float32))
    assert dt.attrs["weighted"] == 0
    assert "log_likelihood" not in dt.children  # no attempt yet


def test_particle_sets_in_resampling_order_are_shuffled():
    # a resampled particle set sits in ancestor order (copies adjacent); kept in that order,
    # ArviZ would read it as a strongly autocorrelated chain (bulk ESS of a few draws)
    rng = np.random.default_rng(6)
    x = np.sort(rng.normal(size=(C, D)), axis=1)
    b = Belief({"x0": jnp.asarray(x), "y0": jnp.asarray(x), "theta0": jnp.asarray(x)},
               jnp.full((C, D), -np.log(D)), jnp.zeros(C), jnp.zeros(C, bool))
    dt = _dt0(b, engine="pf-paper")
    np.testing.assert_array_equal(np.sort(dt["posterior"]["x0"].values, 1), x.astype(np.float32))
    # shuffled i.i.d.-like draws: bulk ESS ~ C * D = 2000; sorted order gives < 10
    assert float(azs.ess(dt, var_names=["x0"])["x0"]) > 0.5 * C * D


@pytest.mark.parametrize("which", ["weighted", "draws"])
def test_netcdf_round_trip(tmp_path, weighted, which):
    if which == "weighted":
        dt = weighted[1]
    else:
        rng = np.random.default_rng(2)
        dt = _dt0(_draws_belief(*rng.normal(size=(3, C, D))),
                  sample_stats={"diverging": (("chain", "draw"), np.zeros((C, D), bool)),
                                "tempering": (("chain", "step"), np.linspace(0, 1, 2 * 7).reshape(2, 7))})
    path = save_datatree(dt, tmp_path / "beliefs" / "e" / "attempt-1.nc")
    back = load_datatree(path)
    assert back.identical(dt)
    assert sorted(p.name for p in path.parent.iterdir()) == ["attempt-1.nc"]  # no temp files left


def test_memoised_load_sees_rewrites_and_hands_out_copies(tmp_path, weighted):
    dt = weighted[1]
    path = save_datatree(dt, tmp_path / "b.nc")
    first = load_datatree(path)
    first["posterior"]["x0"].values[...] = 123.0  # a caller mutating its tree in place
    assert load_datatree(path).identical(dt)  # ... does not reach the next reader
    changed = dt.copy(deep=True)
    changed["posterior"]["x0"].values[...] = -1.0
    save_datatree(changed, path)  # rewritten (atomic replace: a new inode)
    assert load_datatree(path).identical(changed)


def test_atomic_write_keeps_old_file_on_failure(tmp_path):
    from probgrasp.reports.io import atomic_path

    p = atomic_write_text(tmp_path / "a.txt", "old")
    with pytest.raises(RuntimeError), atomic_path(p) as tmp:
        tmp.write_text("half")
        raise RuntimeError("crash while writing")
    assert p.read_text() == "old"
    assert [q.name for q in tmp_path.iterdir()] == ["a.txt"]


def test_load_corrupt_datatree_names_file(tmp_path):
    bad = tmp_path / "attempt-1.nc"
    bad.write_bytes(b"not netcdf")
    with pytest.raises(ValueError, match="attempt-1.nc"):
        load_datatree(bad)
    with pytest.raises(FileNotFoundError, match="missing.nc"):
        load_datatree(tmp_path / "missing.nc")


# --- diagnostics ---------------------------------------------------------------------------


def test_rhat_matches_arviz_stats(weighted):
    _, dt = weighted
    res = diag.diagnose(dt)
    direct = azs.rhat(dt, var_names=list(SITES))
    ess = azs.ess(dt, var_names=list(SITES), method="bulk")
    for s in SITES:
        assert res.summary.loc[s, "r_hat"] == pytest.approx(float(direct[s]), rel=1e-12)
        assert res.summary.loc[s, "ess_bulk"] == pytest.approx(float(ess[s]), rel=1e-12)


def test_flags_quiet_on_a_good_run():
    # i.i.d. draws: R-hat ~ 1 +- 0.003 and ESS ~ 2000 for 2 x 1000, far from the thresholds
    rng = np.random.default_rng(3)
    res = diag.diagnose(_dt0(_draws_belief(*rng.normal(size=(3, C, D))),
                             sample_stats={"diverging": (("chain", "draw"), np.zeros((C, D), bool))}))
    assert res.flags == [], res.flags


def test_flags_fire_on_stuck_chains_with_divergences():
    # NUTS on the paper's two-mode posterior: each chain stuck in one theta0 mode (+-15 deg)
    rng = np.random.default_rng(4)
    x, y, t = rng.normal(size=(3, C, D))
    theta = 15 * np.array([[-1.0], [1.0]]) + 2 * t
    div = np.zeros((C, D), bool)
    div[1, ::50] = True
    res = diag.diagnose(_dt0(_draws_belief(x, y, theta),
                             sample_stats={"diverging": (("chain", "draw"), div)}))
    assert {"r_hat", "divergences"} <= res.codes()
    assert [f.site for f in res.flags if f.code == "r_hat"] == ["theta0"]
    assert res.stats["divergences"] == 20


def test_weight_collapse_and_smc_acceptance_flags(obs):
    rng = np.random.default_rng(5)
    parts = {s: jnp.asarray(rng.normal(size=(C, D))) for s in SITES}
    lw = jnp.full((C, D), -1e4).at[:, 0].set(0.0)  # all the mass on one particle per chain
    collapsed = Belief(parts, lw, jnp.zeros(C), jnp.zeros(C, bool))
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # the NaN R-hat is a flag, not a NumPy warning
        res = diag.diagnose(_dt0(collapsed, engine="pf-bayes"))
    assert "weight_collapse" in res.codes() and res.stats["kish_ess"] == pytest.approx(1.0, abs=1e-3)
    # every replicate's draws are one particle's copies: R-hat is undefined and says so
    assert {f.site for f in res.flags if f.code == "r_hat"} == set(SITES), res.flags

    good = Belief(parts, jnp.zeros((C, D)) - 0.1 * jnp.asarray(rng.random((C, D))), jnp.zeros(C),
                  jnp.zeros(C, bool))
    for acc, fires in ((0.01, True), (0.3, False)):
        stats = {"acceptance_step": (("chain", "step"), np.full((C, 5), 0.4)),
                 "tempering": (("chain", "step"), np.tile(np.linspace(0.2, 1, 5), (C, 1)))}
        stats["acceptance_step"][1][:, 3] = acc
        res = diag.diagnose(_dt0(good, engine="smc", sample_stats=stats))
        assert ("smc_acceptance" in res.codes()) is fires
        assert "weight_collapse" not in res.codes()


# --- figures -------------------------------------------------------------------------------


def test_fig3_densities_come_from_the_model():
    from probgrasp.reports.figures import stability_profiles, tactile_density

    off, dens = tactile_density(SC)
    # oracle: the paper's Gaussian contact noise (scipy), and it integrates to ~1 over +-5 sd
    np.testing.assert_allclose(dens, scipy.stats.norm(0, SC.sensor.noise_sd).pdf(off), rtol=1e-3)
    assert np.trapezoid(dens, off) == pytest.approx(1.0, abs=1e-3)
    # oracles per declared outcome model: the paper's bump, and the tolerance step with its slip
    soft = SC.replace(**{"stability.outcome": "soft"})
    for i, (axis, (o, p)) in enumerate(stability_profiles(soft).items()):
        w = SC.stability.widths[i]
        np.testing.assert_allclose(p, np.clip(np.exp(-0.5 * (o / w) ** 2), 1e-6, 1), rtol=1e-3,
                                   atol=1e-6, err_msg=axis)
    eps = SC.stability.slip
    for i, (axis, (o, p)) in enumerate(stability_profiles(SC).items()):
        inside = (o / SC.stability.widths[i]) ** 2 <= 2 * np.log(2)
        np.testing.assert_allclose(p, np.where(inside, 1 - eps, eps), rtol=1e-5, err_msg=axis)


def _belief_trees(run_dir, engine):
    files = [path for _, _, path in RunDir(run_dir).belief_files(engine)]
    return [load_datatree(p) for p in files]


def _with_attrs(dt, **attrs):
    out = dt.copy()
    out.attrs.update(attrs)
    return out


def _axis_labels(fig):
    return [lab for ax in fig.axes if ax.axison for lab in (ax.get_xlabel(), ax.get_ylabel()) if lab]


def _true_pose_marks(ax):
    return [ln for ln in ax.get_lines() if ln.get_label() == "true pose"]


def test_particle_clouds_mark_the_true_pose_have_tick_labels_and_units(run_dir):
    import matplotlib.pyplot as plt

    from probgrasp.reports.figures import fig4_particle_clouds

    dts = _belief_trees(run_dir, "pf-bayes")
    # five panels: two rows, the second partly empty -- the layout whose upper panels lost
    # their x tick labels to sharex
    five = [_with_attrs(dt, attempt=t) for t, dt in enumerate((dts * 3)[:5])]
    fig = fig4_particle_clouds(five, SC)
    fig.canvas.draw()
    shown = [ax for ax in fig.axes if ax.axison]
    assert len(shown) == 5
    for ax in shown:
        labels = [t.get_text() for t in ax.get_xticklabels() if t.get_visible() and t.get_text()]
        assert labels, ax.get_title()
        (mark,) = _true_pose_marks(ax)
        np.testing.assert_allclose(np.ravel(mark.get_data()), SC.object.true_pose[:2])
        assert "(units)" in ax.get_xlabel() and "(units)" in ax.get_ylabel()
        # the theta0 ticks: one line of NaN-separated segments, each 2 x 0.025 object lengths
        (ticks,) = [ln for ln in ax.get_lines() if ln.get_label() == "theta0 of a draw"]
        seg = np.asarray(ticks.get_xydata()).reshape(-1, 3, 2)
        assert seg.shape[0] == 14 and np.isnan(seg[:, 2]).all()
        np.testing.assert_allclose(np.hypot(*(seg[:, 1] - seg[:, 0]).T), 0.05 * SC.object.length,
                                   rtol=1e-5)  # float32 draws
    plt.close(fig)
    # a run from recorded measurements may know no true pose: nothing drawn for it
    unknown = [dt.copy(deep=True) for dt in dts]
    for dt in unknown:
        dt["constant_data"]["true_pose"].values[...] = np.nan
    fig = fig4_particle_clouds(unknown, SC)
    assert not any(_true_pose_marks(ax) for ax in fig.axes)
    assert not any(ln.get_label() == "true object" for ax in fig.axes for ln in ax.get_lines())
    plt.close(fig)


def test_marginals_draw_the_grid_reference_and_true_pose_for_every_attempt(run_dir):
    import matplotlib.pyplot as plt

    from probgrasp.inference.grid import grid_posterior
    from probgrasp.reports.belief_trees import observations_of
    from probgrasp.reports.figures import marginals_overlay
    from probgrasp.reports.references import grid_references

    runs = {e: _belief_trees(run_dir, e) for e in ("pf-bayes", "smc-like")}
    refs = grid_references(runs["pf-bayes"], SC, MODEL)
    assert sorted(refs) == [1, 2]  # every attempt, the prior left out
    # the reference is grid_posterior of the observations saved in the tree
    obs2 = observations_of(runs["pf-bayes"][2], SC)
    assert int(obs2.count) == 2
    direct = grid_posterior(MODEL, SC, obs2, max_points=2**20)
    assert refs[2].mean["theta0"] == pytest.approx(direct.mean["theta0"], abs=1e-9)
    fig = marginals_overlay(runs, grid=refs)
    assert len(fig.axes) == 2 * 3  # one row per attempt, one column per site
    for ax, (t, site) in zip(fig.axes, [(t, s) for t in (1, 2) for s in SITES], strict=True):
        assert ax.get_title() == f"after attempt {t}: {site}"
        (ref,) = [ln for ln in ax.get_lines() if ln.get_label() == "dense-grid reference"]
        np.testing.assert_allclose(ref.get_xdata(), refs[t].axes[site])
        (mark,) = _true_pose_marks(ax)
        assert mark.get_xdata()[0] == pytest.approx(SC.object.true_pose[SITES.index(site)])
        unit = "deg" if site == "theta0" else "units"
        assert ax.get_xlabel() == f"{site} ({unit})" and ax.get_ylabel() == f"density (1/{unit})"
    plt.close(fig)


def test_grid_reference_only_for_pose_only_models():
    from probgrasp.models import load_scenario
    from probgrasp.reports.figures import CAPTIONS
    from probgrasp.reports.references import reference_available

    assert reference_available(SC)
    assert not reference_available(load_scenario("unknown-size"))  # x0, y0, theta0, length, width
    assert "thick black" not in CAPTIONS["marginals_overlay_noref"]


def test_ess_panel_reads_the_contract_and_tempering_any_engine(run_dir):
    import matplotlib.pyplot as plt

    from probgrasp.reports.figures import ess_panels, ess_tempering

    dts = [dt.copy(deep=True) for dt in _belief_trees(run_dir, "smc-like")]
    sched = {1: [0.1, 0.4, 1.0], 2: [0.5, 1.0]}
    for t in (1, 2):  # a plugin-named engine that records the contract fields and a schedule
        dt = dts[t]
        dt["sample_stats"] = dt["sample_stats"].to_dataset().assign(
            ess_before_resampling=("chain", [300.0 + t, 250.0 + t]),
            distinct_ancestors=("chain", [90.0 + t, 80.0 + t]),
            tempering=(("chain", "step"), np.tile(sched[t], (C, 1))))
    fig = ess_tempering({"my-engine": dts})
    a, b = fig.axes
    ess = {ln.get_label(): ln for ln in a.get_lines()}
    np.testing.assert_allclose(ess["my-engine: ESS before resampling"].get_ydata(), [251, 252])
    np.testing.assert_allclose(ess["my-engine: distinct ancestors"].get_ydata(), [81, 82])
    assert list(ess["my-engine: ESS before resampling"].get_xdata()) == [1, 2]  # no prior point
    lines = {ln.get_label(): ln for ln in b.get_lines()}
    for t, v in sched.items():
        np.testing.assert_allclose(lines[f"my-engine attempt {t}"].get_ydata(), v)
    plt.close(fig)
    # an exact engine alone: nothing to draw, so no figure (not an empty panel)
    exact = [_with_attrs(dt, kind="exact") for dt in _belief_trees(run_dir, "smc-like")]
    assert ess_panels({"grid": exact}) == (False, False)
    with pytest.raises(ValueError, match="no engine recorded"):
        ess_tempering({"grid": exact})


def test_run_figures_skip_the_ess_figure_for_an_exact_engine_without_warnings(run_dir, tmp_path):
    import warnings

    from probgrasp.report import run_figures

    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    shutil.rmtree(copy / "beliefs" / "smc-like")
    (copy / "figures" / "ess_tempering.png").unlink()
    for p in (copy / "beliefs" / "pf-bayes").glob("*.nc"):
        save_datatree(_with_attrs(load_datatree(p), kind="exact"), p)  # a grid-like engine
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        figs = run_figures(copy)
    # e.g. matplotlib's "No artists with labels found to put in legend" for an empty ESS panel
    assert [str(w.message) for w in caught if issubclass(w.category, UserWarning)] == []
    names = {f.name for f in figs}
    assert "ess_tempering" not in names and not (copy / "figures" / "ess_tempering.png").exists()
    assert "marginals_overlay" in names


def test_every_attempt_gets_its_figures(run_dir):
    import matplotlib.pyplot as plt

    from probgrasp.reports.figures import fig4d_planner, stability_landscape

    names = {p.stem for p in (run_dir / "figures").glob("*.png")}
    for engine in ("pf-bayes", "smc-like"):
        for t in (1, 2):  # the bimodal first attempt too, not only the last
            assert {f"{engine}-attempt{t}-pair", f"{engine}-attempt{t}-trace"} <= names
    dts = _belief_trees(run_dir, "pf-bayes")
    fig = stability_landscape(dts[1:], SC)
    titles = [ax.get_title() for ax in fig.axes if ax.get_title()]
    assert [t.split(":")[0] for t in titles] == ["after attempt 1"] * 2 + ["after attempt 2"] * 2
    for lab in _axis_labels(fig):
        assert lab == "P(S | G)" or lab.endswith(("(units)", "(deg)")), lab
    plt.close(fig)
    planned = [dt for dt in dts if "planner" in dt.children]
    fig = fig4d_planner(planned)
    shown = [ax for ax in fig.axes if ax.axison]
    assert [ax.get_title() for ax in shown] == [
        f"(d) planning attempt {t + 1}" for t in range(len(planned))]
    for ax, dt in zip(shown, planned, strict=True):  # every planner particle in the histogram
        (hist,) = ax.patches
        assert hist.get_data().values.sum() == dt["planner"]["candidate_p"].size
    plt.close(fig)


# --- run directory + report ------------------------------------------------------------------


@pytest.fixture(scope="session")
def built_run(tmp_path_factory):
    """A synthetic run directory with its report, built once for all pytest-xdist workers.

    The workers share the parent of their base temp dir; the first to take the lock builds,
    the others wait and reuse (the build is ~1 min of the 2-core machine).
    """
    import fcntl

    from synthetic_run import make_synthetic_run

    from probgrasp.report import build_report

    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent
    path, done = root / "reports-run", root / "reports-run.done"
    with open(root / "reports-run.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not done.exists():
            shutil.rmtree(path, ignore_errors=True)
            make_synthetic_run(path, engines=("pf-bayes", "smc-like"), n_attempts=2, n_particles=D)
            build_report(path)
            done.write_text("ok")
    return path


@pytest.fixture(scope="session")
def run_dir(built_run):
    return built_run


@pytest.fixture(scope="session")
def report(built_run):
    return built_run / "report.html", built_run / "report.md"


def test_report_is_self_contained(report, run_dir):
    html_path, md_path = report
    html = html_path.read_text()
    figures = sorted((run_dir / "figures").glob("*.png"))
    assert len(figures) >= 8
    srcs = re.findall(r'<img[^>]*src="([^"]+)"', html)
    assert len(srcs) == len(figures)
    assert all(s.startswith("data:image/png;base64,") for s in srcs)
    assert not re.search(r'(src|href)="(https?:)?//', html)  # nothing fetched from a network
    assert "<link" not in html
    summary = json.loads((run_dir / "summary.json").read_text())
    for a in summary["attempts"]:
        assert f"<td>{a['attempt']}</td>" in html
    md = md_path.read_text()
    for ref in re.findall(r"\]\((figures/[^)]+)\)", md):
        assert (run_dir / ref).is_file(), ref
    assert "pf-bayes" in md and "Engine comparison" in md


@pytest.mark.parametrize("damage, named", [
    ("rm summary.json", "summary.json"),
    ("corrupt summary.json", "summary.json"),
    ("rm scenario.toml", "scenario.toml"),
    ("corrupt beliefs/pf-bayes/attempt-1.nc", "attempt-1.nc"),
    ("rm beliefs", "beliefs"),
])
def test_broken_run_dir_raises_naming_the_file(report, run_dir, tmp_path, damage, named):
    from probgrasp.report import build_report
    from probgrasp.rundir import RunDirError

    copy = tmp_path / "copy"
    shutil.copytree(run_dir, copy)
    action, target = damage.split(" ", 1)
    p = copy / target
    if action == "rm":
        shutil.rmtree(p) if p.is_dir() else p.unlink()
    else:
        p.write_bytes(b"\x00garbage{")
    with pytest.raises(RunDirError, match=re.escape(named)):
        build_report(copy)


def _copy_run(run_dir, dest):
    shutil.copytree(run_dir, dest)
    return dest


def _edit_summary(path, fn):
    s = json.loads((path / "summary.json").read_text())
    fn(s)
    atomic_write_text(path / "summary.json", json.dumps(s, indent=1))


def _html_table(html, start):
    """Header texts and row cell texts of the first <table> after ``start`` (tags stripped)."""
    i = html.index(start)
    tag = html.rfind("<", 0, i)
    i = tag if html.startswith("<table", tag) else html.index("<table", i)  # start may be in the tag
    table = html[i:html.index("</table>", i)]
    rows = re.findall(r"<tr>(.*?)</tr>", table, re.S)

    def cells(row, tag):
        found = re.findall(rf"<{tag}[^>]*>(.*?)</{tag}>", row, re.S)
        return [html_lib.unescape(re.sub(r"<[^>]+>", "", c)).strip() for c in found]

    heads = [cells(r, "th") for r in rows if "<th" in r]
    return heads, [cells(r, "td") for r in rows if "<td" in r]


def test_timeline_shows_the_ess_before_resampling_and_says_which_p_stable(report, run_dir, tmp_path):
    from probgrasp.report import build_report

    copy = _copy_run(run_dir, tmp_path / "run")

    def contract(s):  # what the demo writes now: Kish ESS after resampling = N, and the truth
        for i, a in enumerate(s["attempts"]):
            a.update(ess=2000.0, ess_before_resampling=123.4 + i, distinct_ancestors=56.0 + i,
                     collapsed=False)

    _edit_summary(copy, contract)
    html = build_report(copy)[0].read_text()
    (heads,), rows = _html_table(html, 'id="timeline"')
    assert "ESS before resampling" in heads and "distinct ancestors" in heads
    assert "P(S) of this grasp, updated belief" in heads and "planned P(S)" in heads
    assert "ESS" not in heads and "P(S) next" not in heads
    col = heads.index("ESS before resampling")
    assert [r[col] for r in rows] == ["123.4", "124.4"]
    assert [r[heads.index("distinct ancestors")] for r in rows] == ["56", "57"]
    assert not any("2000" in c for r in rows for c in r)
    md = (copy / "report.md").read_text()
    assert "| ESS before resampling | distinct ancestors |" in md


def test_diagnostics_without_chains_give_the_reason_and_the_particle_health(run_dir, tmp_path):
    from probgrasp.report import build_report

    copy = _copy_run(run_dir, tmp_path / "run")
    for p in (copy / "beliefs" / "pf-bayes").glob("attempt-*.nc"):
        one = load_datatree(p).isel(chain=slice(0, 1), missing_dims="ignore")  # one particle set
        t = int(one.attrs["attempt"])
        if t:
            one["sample_stats"] = one["sample_stats"].to_dataset().assign(
                ess_before_resampling=("chain", [41.5 + t]), distinct_ancestors=("chain", [17.0 + t]),
                max_weight=("chain", [0.25]))
        save_datatree(one, p)
    # replicates of smc-like that disagree on the theta0 mode after attempt 1
    p = copy / "beliefs" / "smc-like" / "attempt-1.nc"
    dt = load_datatree(p)
    th = np.abs(dt["posterior"]["theta0"].values)
    th[0] *= -1
    dt["posterior"]["theta0"].values[...] = th
    save_datatree(dt, p)
    html = build_report(copy)[0].read_text()
    pf = html[html.index("<h3>pf-bayes"):html.index("<h3>smc-like")]
    assert "No R-hat or bulk ESS: one weighted particle set: no chains" in pf
    heads, rows = _html_table(pf, "<h3>")
    assert heads == [["attempt", "site", "mean", "sd", "94% ETI low", "94% ETI high"]]
    (health_heads,), health = _html_table(pf, "</table>")
    # the contract fields the tree stores, in the contract's order (collapsed: the belief's flag)
    assert health_heads == ["attempt", "ESS before resampling", "distinct ancestors", "max weight",
                            "collapsed"]
    assert health == [["1", "42.5", "18", "0.25", "no"], ["2", "43.5", "19", "0.25", "no"]]
    smc = html[html.index("<h3>smc-like"):html.index('id="figures"')]
    (heads,), _ = _html_table(smc, "<h3>")
    assert {"R-hat", "ESS bulk", "ESS tail", "MCSE mean"} <= set(heads)
    assert "attempt 1: chains disagree on the θ0 mode: P(θ0 &gt; 0) per chain = 0, 1" in smc
    assert "attempt 0: chains disagree" not in smc  # the prior draws of both chains agree


def _comparison_records(rng, engines=("pf-bayes", "smc", "grid"), attempts=(1, 2)):
    """Records in the layout ``probgrasp compare`` writes (see inference.studies.comparison)."""
    recs = []

    def rec(mode, engine, attempt, metric, value, site=None):
        r = {"scenario": "paper", "mode": mode, "engine": engine, "attempt": attempt, "metric": metric,
             "value": float(value)}
        if site is not None:
            r["site"] = site
        recs.append(r)

    for t in attempts:
        for m in ("run_s", "log_evidence", "n_points", "mass_theta0_positive"):
            rec("offline", "reference", t, m, rng.normal())
        for s in SITES:
            rec("offline", "reference", t, "mean", rng.normal(), s)
            rec("offline", "reference", t, "sd", rng.random(), s)
    for e in engines:
        for t in attempts:
            for s in SITES:
                for m in ("mean", "sd", "mean_error", "sd_error"):
                    rec("offline", e, t, m, rng.normal() * 0.1, s)
            for m in ("mass_theta0_positive", "mass_error_theta0_positive", "ess", "energy_distance",
                      "log_evidence", "log_evidence_sd", "log_evidence_error", "collapsed", "compile_s",
                      "run_s"):
                rec("offline", e, t, m, abs(rng.normal()) * 10)
            if e != "grid":
                for s, v in zip(SITES, (1.3 + t, 1.1, 1.2), strict=True):  # max is x0's, not theta0's
                    rec("offline", e, t, "rhat", v, s)
                for f in ("ess_before_resampling", "distinct_ancestors", "max_weight", "acceptance"):
                    rec("offline", e, t, f"info_{f}", abs(rng.normal()) * 100)
        if e != "grid":
            for m, v in (("episodes", 2), ("mean_attempts", 2.5), ("share_believed_stable", 1.0),
                         ("mean_p_stable_final", 0.7), ("share_truly_stable", 0.5), ("wall_s", 22.2)):
                rec("closed-loop", e, 0, m, v)
            for s in SITES:
                rec("closed-loop", e, 0, "final_pose_error", rng.random(), s)
            from probgrasp.inference.studies.reliability import reliability, reliability_records

            p = rng.uniform(0.5, 1.0, 200)
            recs += reliability_records(reliability(p, rng.random(200) < p), mode="closed-loop",
                                        engine=e, attempt=0, scenario="paper")
    return recs


@pytest.fixture(scope="session")
def comparison_run(built_run, tmp_path_factory):
    """The synthetic run turned into a comparison run directory (records, summary) and its report."""
    from probgrasp.report import build_report

    copy = _copy_run(built_run, tmp_path_factory.mktemp("comparison") / "run")
    records = _comparison_records(np.random.default_rng(11))
    atomic_write_text(copy / "comparison.json", json.dumps(records))

    def offline(s):  # as probgrasp.compare._summary writes it
        s.update(engine="comparison", kind="compare", believed_stable=False,
                 note="offline comparison: the attempts are the recorded sequence fed to every engine")
        for a in s["attempts"]:
            a.update(p_stable=None, planned_p_stable=None, ess=None)

    _edit_summary(copy, offline)
    build_report(copy)
    return copy, records


def test_comparison_report_shows_the_reliability_table_and_diagram(comparison_run):
    copy, _ = comparison_run
    md = (copy / "report.md").read_text()
    assert "Reliability of the stop decision" in md and "share held" in md
    assert "figures/reliability.png" in md and (copy / "figures" / "reliability.png").is_file()


def _rich_cells(table):
    return [[str(c) for c in row] for row in zip(*(col._cells for col in table.columns), strict=True)]


def test_comparison_tables_one_row_per_engine_attempt_same_as_terminal(comparison_run):
    from probgrasp.compare import comparison_markdown, comparison_table

    copy, records = comparison_run
    html = (copy / "report.html").read_text()
    head = html[html.index('<p class="sub">'):]
    head = head[:head.index("</p>")]
    assert "believed stable" not in head and "truly" not in head and "attempts" not in head
    assert "engine comparison" in head
    heads, rows = _html_table(html, 'id="comparison-offline"')
    assert heads[0] == ["engine", "attempt", "mean error", "sd error", "mode mass error", "energy distance",
                        "log Z error", "ESS", "max R-hat", "time (s)"]
    assert heads[1] == ["x0", "y0", "θ0", "x0", "y0", "θ0", "P(θ0 > 0)", "before resampling",
                        "distinct ancestors", "of the draws", "compile", "run"]
    assert [r[:2] for r in rows] == [[e, str(t)] for e in ("pf-bayes", "smc", "grid") for t in (1, 2)]
    offline_t, closed_t = comparison_table(records).renderables
    assert rows == _rich_cells(offline_t)  # the numbers the terminal prints
    rhat = [c.header for c in offline_t.columns].index("max R-hat")
    assert [r[rhat] for r in rows] == ["2.300", "3.300", "2.300", "3.300", "—", "—"]  # max over sites
    _, closed = _html_table(html, 'id="comparison-closed"')
    assert closed == _rich_cells(closed_t) and [r[0] for r in closed] == ["pf-bayes", "smc"]
    assert not any(c == "—" for r in closed for c in r)  # no rows of dashes
    md = comparison_markdown(records)
    for r in rows:
        assert "| " + " | ".join(r) + " |" in md


def test_compare_summary_says_it_is_a_comparison():
    from probgrasp.compare import _summary

    s = _summary(SC, MODEL, [], {})
    assert s["kind"] == "compare" and s["engine"] == "comparison"


# --- as a user sees it: headless Chromium ---------------------------------------------------------

ARTIFACTS = Path(__file__).parent / "artifacts"


def _chromium():
    exe = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
    if exe is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is not installed but CI is set: the report check cannot be skipped")
        pytest.skip("chromium not installed (apt-get install chromium); CI unset")
    return exe


def _run_chromium(exe, *args, timeout=120):
    cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
           "--no-first-run", "--disable-extensions", "--enable-logging=stderr", "--v=0", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


WINDOW_WIDTH = 1400  # px: the report's tables must fit a browser window this wide


@pytest.mark.parametrize("which", ["demo", "comparison"])
def test_report_renders_in_headless_chromium(report, comparison_run, which):
    exe = _chromium()
    html_path = report[0] if which == "demo" else comparison_run[0] / "report.html"
    url = html_path.resolve().as_uri()
    n_img = len(re.findall(r"<img ", html_path.read_text()))
    # the report's own inline script marks data-status once every <img> has decoded, and
    # records the laid-out page's scrollWidth (wider than the window: something overflows)
    dom = _run_chromium(exe, f"--window-size={WINDOW_WIDTH},900", "--virtual-time-budget=15000",
                        "--dump-dom", url)
    assert dom.returncode == 0, dom.stderr[-2000:]
    m = re.search(r'id="image-check" data-status="(\w+)" data-images="(\d+)" data-scroll-width="(\d+)"',
                  dom.stdout)
    assert m, "image self-check marker not found in the rendered DOM"
    assert m.group(1) == "ok" and int(m.group(2)) == n_img, m.group(0)
    assert int(m.group(3)) <= WINDOW_WIDTH, f"page is {m.group(3)} px wide in a {WINDOW_WIDTH}-px window"
    console = [ln for ln in dom.stderr.splitlines() if "CONSOLE" in ln or "Uncaught" in ln]
    assert console == [], console
    ARTIFACTS.mkdir(exist_ok=True)
    shot = ARTIFACTS / f"report-{which}.png"
    res = _run_chromium(exe, f"--window-size={WINDOW_WIDTH},7000", f"--screenshot={shot}", url)
    assert res.returncode == 0 and shot.is_file() and shot.stat().st_size > 50_000, res.stderr[-2000:]


# --- every real engine (slow: NUTS and the grid take minutes on 2 cores) ------------------------


@pytest.mark.slow
@pytest.mark.parametrize("name", ["pf-paper", "pf-bayes", "smc", "nuts", "grid"])
def test_real_engine_datatree_round_trip(tmp_path, obs, name):
    from probgrasp.inference.engines import make_engine

    small = {"pf-paper": {"n_particles": 500}, "pf-bayes": {"n_particles": 500},
             "smc": {"n_particles": 500}, "nuts": {"chains": 2, "warmup": 200, "samples": 200},
             "grid": {"n_samples": 1000}}[name]
    engine = make_engine(name, MODEL, SC, **small)
    key = jax.random.PRNGKey(7)
    state = engine.init(key)
    state, info = engine.update(jax.random.fold_in(key, 1), state, obs)
    belief = engine.belief(state)
    dt = belief_to_datatree(belief, engine=engine.name, kind=engine.kind,
                            has_evidence=engine.has_evidence, scenario=SC, obs=obs, attempt=1, seed=7,
                            sample_stats=sample_stats(engine, info),
                            mcmc=getattr(engine, "mcmc", None))
    back = load_datatree(save_datatree(dt, tmp_path / f"{name}.nc"))
    assert back.identical(dt)
    res = diag.diagnose(back)
    assert set(res.summary.index) == set(SITES)
    if name == "nuts":
        assert {"diverging", "energy", "step_size"} <= set(back["sample_stats"].data_vars)
    if name == "smc":
        assert {"tempering", "acceptance_step"} <= set(back["sample_stats"].data_vars)
    assert set(engine.records) <= set(back["sample_stats"].data_vars)


@pytest.mark.slow
def test_report_from_a_real_particle_filter_episode(tmp_path):
    from probgrasp.demo import episode_summary
    from probgrasp.inference.engines import make_engine
    from probgrasp.inference.loop import find_stable_grasp
    from probgrasp.report import build_report
    from probgrasp.reports.datatree import episode_to_datatrees

    engine = make_engine("pf-paper", MODEL, SC, n_particles=500)
    ep = find_stable_grasp(jax.random.PRNGKey(0), engine, MODEL, SC)
    dts = episode_to_datatrees(ep, engine=engine, scenario=SC, seed=0)
    n = int(ep.n_attempts)
    assert len(dts) == n + 1 and "planner" in dts[0].children
    for t, dt in enumerate(dts):
        save_datatree(dt, RunDir(tmp_path).belief_file(engine.name, t))
    summary = episode_summary(ep, SC, engine.name, 0, SITES, {})
    atomic_write_text(tmp_path / "summary.json", json.dumps(summary))
    atomic_write_text(tmp_path / "scenario.toml", SC.to_toml())
    html, md = build_report(tmp_path)
    text = html.read_text()
    assert "fig-fig4d_planner" in text and "fig-fig4_particle_clouds" in text
    assert text.count("<tr><td>") >= n


def test_figures_drawn_in_a_pool_are_the_ones_drawn_here(run_dir, tmp_path):
    from probgrasp.report import run_figures
    from probgrasp.reports.figures import figure_pool

    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    # one figure the pool draws of each kind (the paper's, a view) and one this process draws
    redrawn = ["fig4_particle_clouds", "pf-bayes-attempt1-pair", "stability_landscape"]
    for name in redrawn:
        (copy / "figures" / f"{name}.png").unlink()
    with figure_pool() as pool:
        figs = run_figures(copy, pool=pool)
    assert [(f.name, f.caption) for f in figs] == [(f.name, f.caption) for f in run_figures(run_dir)]
    for name in redrawn:
        assert (copy / "figures" / f"{name}.png").read_bytes() == \
            (run_dir / "figures" / f"{name}.png").read_bytes(), name


def test_a_report_prepared_ahead_is_the_same_report(run_dir, tmp_path):
    """The figure process prepares the report while the demo draws its last figures
    (``run_figures(prepare_report=True)``): the report built after that is byte for byte the one
    built without it, and preparing a run directory that has no beliefs yet is no error."""
    from probgrasp.report import _prepare_report, build_report

    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    html, md = build_report(copy)
    before = html.read_bytes(), md.read_bytes()
    _prepare_report(tmp_path / "missing")
    _prepare_report(copy)
    html, md = build_report(copy)
    assert (html.read_bytes(), md.read_bytes()) == before


def test_a_pool_left_on_an_error_is_stopped_not_waited_for():
    """A command that refuses its input after starting the pool (the heavy checks come after it)
    must not wait for the pool's imports: its process is terminated mid-import."""
    import signal

    from probgrasp.reports.figure_pool import figure_pool

    with pytest.raises(RuntimeError, match="refused"):
        with figure_pool() as pool:
            started = list(pool._spawning.started)
            raise RuntimeError("refused")
    assert started and all(not p.is_alive() for p in started)
    assert [p.exitcode for p in started] == [-signal.SIGTERM] * len(started)


def test_beliefs_written_in_a_pool_are_the_files_written_here_and_remembered(run_dir, tmp_path):
    from probgrasp.reports.figure_pool import figure_pool
    from probgrasp.reports.io import _LOADED, NETCDF_ENGINE, _file_key, read_back, save_datatrees

    dts = [load_datatree(p) for p in sorted((run_dir / "beliefs" / "pf-bayes").glob("*.nc"))[:2]]
    here = [save_datatree(dt, tmp_path / "here" / f"attempt-{t}.nc") for t, dt in enumerate(dts)]
    there = [tmp_path / "there" / f"attempt-{t}.nc" for t in range(len(dts))]
    with figure_pool() as pool:
        wait, _ = save_datatrees(list(zip(dts, there, strict=True)), pool=pool)
        wait()
    for a, b, dt in zip(here, there, dts, strict=True):
        assert _file_key(b) in _LOADED  # remembered: the report does not read it again
        assert load_datatree(b).identical(read_back(dt))
        with xr.open_datatree(b, engine=NETCDF_ENGINE) as fresh:
            assert fresh.load().identical(load_datatree(a))


def test_a_saved_tree_is_remembered_as_a_fresh_read_gives_it(run_dir, tmp_path):
    path = tmp_path / "belief.nc"
    dt = load_datatree(next((run_dir / "beliefs" / "pf-bayes").glob("*.nc")))
    dt.attrs.update(count=3, scale=0.5, names=["a", "b"])  # Python types, as the writers set them
    save_datatree(dt, path)
    remembered = load_datatree(path)
    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 1))  # another file identity: read it
    fresh = load_datatree(path)

    def typed_attrs(tree):
        return [(node.path, v, k, type(a).__name__, repr(a)) for node in tree.subtree
                for v, holder in (("", node), *node.variables.items()) for k, a in holder.attrs.items()]

    assert remembered.identical(fresh)
    assert typed_attrs(remembered) == typed_attrs(fresh)
    assert type(fresh.attrs["count"]) is np.int64


def test_ctrl_c_during_a_belief_write_is_raised_once_the_write_is_done(tmp_path, monkeypatch):
    """A KeyboardInterrupt raised inside a netCDF4 write left xarray's netCDF lock held and the
    command hung in the clean-up: Ctrl-C is held until the write returns, then raised (the file
    is not kept, as for any error), and the next write is not blocked."""
    import os
    import signal
    import threading

    from probgrasp.reports import io

    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        dt = xr.DataTree.from_dict({"posterior": xr.Dataset({"x0": (("chain", "draw"), np.zeros((1, 5)))})})
        write = xr.DataTree.to_netcdf
        seen = []

        def interrupted_write(self, *args, **kwargs):
            os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C arrives in the middle of the write
            seen.append("after the signal")
            return write(self, *args, **kwargs)

        monkeypatch.setattr(xr.DataTree, "to_netcdf", interrupted_write)
        with pytest.raises(KeyboardInterrupt):
            io.save_datatree(dt, tmp_path / "a.nc")
        assert seen == ["after the signal"] and not (tmp_path / "a.nc").exists()
        monkeypatch.setattr(xr.DataTree, "to_netcdf", write)
        done = threading.Thread(target=io.save_datatree, args=(dt, tmp_path / "b.nc"), daemon=True)
        done.start()
        done.join(30)
        assert not done.is_alive() and (tmp_path / "b.nc").is_file()
    finally:
        signal.signal(signal.SIGINT, previous)
