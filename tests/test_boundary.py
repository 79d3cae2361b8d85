"""Issue 23, items 1-3: what cannot be true is refused at the boundary, in one line, before any
work, with nothing written.

* the physics of a reading (``models/physics.py``) for ``infer`` and ``session observe``: a
  distance beyond the gripper's stroke, a distance on a finger that did not touch, an observe
  after the session stopped, angles that look like radians (a warning);
* the grid and NUTS flag a reading no pose explains (``EngineInfo.unexplained``), and the session's
  printed line and the report headline show it;
* ``make_engine`` enforces the engine contract on a plugin's engine (declared attributes and
  first results) and reports a factory's exception as that engine's error.

Every CLI case runs in-process (``probgrasp.cli.main``); the engines are small.
"""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import pytest
from cli_checks import one_line_error

from probgrasp.inference import engines as engine_registry
from probgrasp.inference.belief import Belief
from probgrasp.inference.contract import EngineContractError, blank_info
from probgrasp.inference.engines import make_engine, register_engine
from probgrasp.inference.session import infer_recording
from probgrasp.models import MeasurementError, Observations, get_model, load_scenario
from probgrasp.models.physics import check_reading, looks_like_radians
from probgrasp.reports.tables import headline
from probgrasp.rundir import read_session

HEADER = "x,y,theta,d1,d2,touched1,touched2"
SC = load_scenario("paper")
STROKE = SC.gripper.max_opening  # 4.0: a touching finger reads a distance in [0, 4]




def _snapshot(directory):
    """Every file of a session directory with its bytes (the lock file aside)."""
    return {p.relative_to(directory): p.read_bytes() for p in sorted(directory.rglob("*"))
            if p.is_file() and p.name != ".lock"}


# --- 1. the physics of a reading --------------------------------------------------------------


def test_validator_bounds():
    check_reading([0.0, STROKE], [True, True], STROKE)  # both ends of the stroke are possible
    check_reading([0.0, 1.0], [False, True], STROKE)  # a miss reads 0
    with pytest.raises(MeasurementError, match=r"d1: 4\.6 is beyond .*\[0, 4\]"):
        check_reading([4.6, 1.0], [True, True], STROKE)
    with pytest.raises(MeasurementError, match=r"d2: 1\.09 with touched2 = 0"):
        check_reading([1.0, 1.09], [True, False], STROKE)
    assert looks_like_radians([0.0, 3.1]) and looks_like_radians([-0.2])
    assert not looks_like_radians([0.0, 0.0]) and not looks_like_radians([0.0, -14.3])


@pytest.mark.parametrize("row, column, phrase", [
    ("0,0,0,4.6,1.0,1,1", "d1", "[0, 4]"),  # beyond the stroke
    ("0,0,0,1.09,1.0,0,1", "d1", "touched1 = 0"),  # a distance on a finger that did not touch
])
def test_infer_refuses_an_impossible_reading(tmp_path, cli, row, column, phrase):
    path = tmp_path / "rec.csv"
    path.write_text(f"{HEADER}\n0,0,0,1.0,1.0,1,1\n{row}\n")
    out = tmp_path / "run"
    one_line_error(cli("infer", "--observations", path, "--engine", "pf-bayes", "--out", out),
                   f"error: {path}:3: {column}: ", phrase)
    assert not out.exists() and not list(tmp_path.glob(".run*")), "a refused run wrote something"


def test_missing_file_names_the_file_only(tmp_path, cli):
    path = tmp_path / "nonexist.csv"
    err = one_line_error(cli("infer", "--observations", path, "--out", tmp_path / "run"))
    assert err == f"error: {path}: file not found"


def test_infer_warns_when_theta_looks_like_radians(tmp_path, cli, monkeypatch):
    import probgrasp.infer

    def stop(*a, **k):
        raise MeasurementError("stop: the test ends before any work")

    monkeypatch.setattr(probgrasp.infer, "run_infer", stop)
    path = tmp_path / "rad.csv"
    path.write_text(f"{HEADER}\n0,0,0,1.0,1.0,1,1\n0,0,3.1,1.0,1.0,1,1\n")
    res = cli("infer", "--observations", path, "--engine", "pf-bayes", "--out", tmp_path / "run")
    warning = res.stderr.splitlines()[0]
    assert warning.startswith(f"warning: {path}: theta: ") and "degrees" in warning, res.stderr
    degrees = tmp_path / "deg.csv"
    degrees.write_text(f"{HEADER}\n0,0,0,1.0,1.0,1,1\n0,0,-14.3,1.0,1.0,1,1\n")
    res = cli("infer", "--observations", degrees, "--engine", "pf-bayes", "--out", tmp_path / "run")
    assert "warning" not in res.stderr, res.stderr


@pytest.fixture
def session(tmp_path, cli):
    d = tmp_path / "s"
    res = cli("session", "new", d, "--engine", "pf-bayes")  # test_session's configuration: shared compiles
    assert res.returncode == 0, res.stderr
    return d


def test_session_observe_warns_when_the_grasp_theta_looks_like_radians(session, cli):
    for theta in ("3.1", "-2.0", "1.0"):  # one or two small angles may be degrees; three say radians
        res = cli("session", "observe", session, "--d1", 1.0, "--d2", 1.0, "--grasp", f"0,0,{theta}",
                  "--force")
        assert res.returncode == 0, res.stderr
        assert ("warning" in res.stderr) == (theta == "1.0"), (theta, res.stderr)
    assert res.stderr.startswith("warning: ") and "--grasp theta" in res.stderr and "degrees" in res.stderr
    res = cli("session", "observe", session, "--d1", 1.0, "--d2", 1.0, "--grasp", "0,0,-14.3", "--force")
    assert res.returncode == 0 and "warning" not in res.stderr  # -14.3 is no radian


@pytest.mark.parametrize("readings, field, phrase", [
    (("--d1", 4.6, "--d2", 1.0), "d1", "[0, 4]"),
    (("--d1", 1.09, "--d2", 1.0, "--touched1", 0), "d1", "touched1 = 0"),
])
def test_session_observe_refuses_an_impossible_reading(session, cli, readings, field, phrase):
    before = _snapshot(session)
    res = cli("session", "observe", session, *readings, "--grasp", "0,0,0")
    one_line_error(res, f"error: session {session}: {field}: ", phrase)
    assert _snapshot(session) == before, "a refused observe changed the session"
    assert read_session(session)["step"] == 0


def test_python_api_refuses_the_same_readings():
    from probgrasp.session import GraspSession

    s = GraspSession(SC, "pf-bayes")
    with pytest.raises(MeasurementError, match=r"^d1: 4\.6 is beyond .*\[0, 4\]"):
        s.observe(4.6, 1.0, grasp=[0.0, 0.0, 0.0])
    with pytest.raises(MeasurementError, match=r"^d2: 1\.09 with touched2 = 0"):
        s.observe(1.0, 1.09, touched2=False, grasp=[0.0, 0.0, 0.0])
    assert s.n_attempts == 0 and int(s.observations.count) == 0


def test_observe_after_stop_is_refused_unless_forced(session, cli):
    res = cli("session", "observe", session, "--d1", 1.0, "--d2", 1.0, "--grasp", "0,0,0", "--stable", 1)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["reason"] == "observed-stable"
    before = _snapshot(session)
    one_line_error(cli("session", "observe", session, "--d1", 1.0, "--d2", 1.0, "--grasp", "0,0,0"),
                   "stopped", "observed-stable", "--force")
    assert _snapshot(session) == before
    res = cli("session", "observe", session, "--d1", 1.0, "--d2", 1.0, "--grasp", "0,0,0", "--force")
    assert res.returncode == 0, res.stderr
    assert read_session(session)["step"] == 2


# --- 2. the exact grid says when a reading is unexplained -----------------------------------------


def test_grid_flags_an_unexplained_reading(tmp_path, cli):
    """(1.0, 1.0) at (0, 0, 0) is what the prior's poses read; (3.9, 3.9), inside the stroke, sums
    to 7.8 across an object 2 wide: no pose explains it (best log-likelihood below the floor)."""
    d = tmp_path / "g"
    assert cli("session", "new", d, "--engine", "grid").returncode == 0
    lines = []
    for d1, d2 in ((1.0, 1.0), (3.9, 3.9)):
        res = cli("session", "observe", d, "--d1", d1, "--d2", d2, "--grasp", "0,0,0", "--force")
        assert res.returncode == 0, res.stderr
        lines.append(json.loads(res.stdout))
    assert [line["unexplained"] for line in lines] == [False, True]
    from probgrasp.session import GraspSession

    summary = GraspSession.load(d).summary()  # the record summary.json gets when report asks
    assert [a["unexplained"] for a in summary["attempts"]] == [False, True]
    # the report headline names the attempt
    _, badges, md = headline(summary, 0, [])
    assert ("bad", "unexplained reading: attempt 2") in badges and "unexplained reading" in md


def test_nuts_flags_an_unexplained_reading():
    """NUTS's draws are the posterior given the reading: when none of them explains it (the
    contract's floor), the update says so, as the grid does."""
    from probgrasp.models import Observations

    sc = SC.replace(**{"nuts.chains": 2, "nuts.warmup": 60, "nuts.samples": 40})
    model = get_model(sc.model)
    engine = make_engine("nuts", model, sc)
    obs = Observations.empty(sc.loop.max_attempts)
    flags = []
    for d in ((1.0, 1.0), (3.9, 3.9)):
        obs = obs.append(jnp.zeros(3), jnp.asarray(d), jnp.ones(2, bool))
        _, info = engine.update(jax.random.key(len(flags)), engine.init(jax.random.key(0)), obs)
        flags.append(bool(info.unexplained))
    assert flags == [False, True] and "unexplained" in engine.records


def test_session_line_says_null_when_the_engine_does_not_record_it(session, cli):
    res = cli("session", "observe", session, "--d1", 1.0, "--d2", 1.0, "--grasp", "0,0,0")
    assert res.returncode == 0, res.stderr
    recorded = "unexplained" in make_engine("pf-bayes", get_model("paper"), SC).records
    assert (json.loads(res.stdout)["unexplained"] is None) == (not recorded)


# --- 3. the engine contract, enforced where an engine is built --------------------------------------


class Unrecorded:
    """A minimal plugin engine (prior draws, an update that does nothing) that declares no
    ``records``."""

    name = "toy"
    jittable = True
    has_evidence = False
    kind = "weighted"
    extra_dims: dict = {}

    def __init__(self, model, scenario):
        self.n = scenario.filter.n_particles  # the belief shape of the shipped filters: shared compiles

    def init(self, rng_key):
        x = jax.random.normal(rng_key, (self.n, 3))
        return {s: x[:, i] for i, s in enumerate(("x0", "y0", "theta0"))}

    def update(self, rng_key, state, obs):
        return state, blank_info(ess_before_resampling=jnp.asarray(float(self.n), jnp.float32))

    def belief(self, state):
        return Belief.from_weighted(state, jnp.full((self.n,), -math.log(self.n)))


class ToyEngine(Unrecorded):
    """The same engine meeting the contract."""

    records = frozenset({"ess_before_resampling"})


class NoneRecords(ToyEngine):
    records = None


class WrongKind(ToyEngine):
    kind = "particles"


class UnknownRecord(ToyEngine):
    records = frozenset({"ess_before_resampling", "ess"})


class DictInfo(ToyEngine):
    def update(self, rng_key, state, obs):
        return state, {"ess_before_resampling": jnp.asarray(1.0)}


class FlatBelief(ToyEngine):
    def belief(self, state):  # (N,) instead of (chain, draw)
        return Belief(state, jnp.full((self.n,), -math.log(self.n)), jnp.zeros(()), jnp.zeros((), bool))


class UndeclaredExtra(ToyEngine):
    def update(self, rng_key, state, obs):
        return state, blank_info(extra={"temper": jnp.zeros((4,))})


class RaisingUpdate(ToyEngine):
    def update(self, rng_key, state, obs):
        raise RuntimeError("boom\nsecond line")


class EagerDictInfo(DictInfo):
    name = "eager-dict-info"
    jittable = False


def _broken_factory(model, scenario):
    raise ValueError("n_particles: must be at least 2, got 1")


@pytest.fixture
def plugins(monkeypatch):
    """The broken engines registered on a private copy of the engine registry."""
    monkeypatch.setattr(engine_registry, "_REGISTRY", dict(engine_registry._REGISTRY))
    monkeypatch.setattr(engine_registry, "_VERIFIED", set())
    for name, factory in (("no-records", Unrecorded), ("none-records", NoneRecords),
                          ("wrong-kind", WrongKind), ("unknown-record", UnknownRecord),
                          ("dict-info", DictInfo), ("flat-belief", FlatBelief),
                          ("undeclared-extra", UndeclaredExtra), ("raising-update", RaisingUpdate),
                          ("eager-dict-info", EagerDictInfo),
                          ("broken-factory", _broken_factory), ("toy", ToyEngine)):
        register_engine(name, factory)


@pytest.fixture
def no_work(monkeypatch):
    import probgrasp.demo

    def never(*a, **k):
        raise AssertionError("work started")

    monkeypatch.setattr(probgrasp.demo, "run_demo", never)


@pytest.mark.parametrize("name, needles", [
    ("no-records", ("engine 'no-records': records: missing",)),
    ("none-records", ("engine 'none-records': records: expected a frozenset",)),
    ("wrong-kind", ("engine 'wrong-kind': kind: ", "'particles'", "'weighted'")),
    ("unknown-record", ("engine 'unknown-record': records: 'ess': not an EngineInfo field",)),
    ("dict-info", ("engine 'dict-info': update: info: expected an EngineInfo", "got dict")),
    ("flat-belief", ("engine 'flat-belief': belief: log_weights: expected shape (chain, draw)",)),
    ("undeclared-extra", ("engine 'undeclared-extra': update: info.extra['temper']: not in extra_dims",)),
    ("broken-factory", ("engine 'broken-factory': factory raised ValueError: n_particles: must be",)),
    ("raising-update", ("engine 'raising-update': update raised RuntimeError: boom",)),
])
def test_demo_refuses_a_contract_violation_before_any_episode(tmp_path, cli, plugins, no_work, name,
                                                               needles):
    out = tmp_path / "run"
    one_line_error(cli("demo", "--engine", name, "--out", out), "--engine: ", *needles)
    assert not out.exists() and not list(tmp_path.glob(".run*"))


def test_a_conforming_plugin_engine_builds_and_runs(plugins):
    model = get_model("paper")
    engine = make_engine("toy", model, SC)
    obs = Observations.from_arrays([[0.0, 0.0, 0.0]], [[1.0, 1.0]], [[True, True]])
    run = infer_recording(obs, engine, model, SC, seed=0)
    assert len(run.beliefs) == 2


def test_an_eager_engine_is_checked_on_its_first_update(plugins):
    model = get_model("paper")
    engine = make_engine("eager-dict-info", model, SC)  # init and belief are fine
    obs = Observations.from_arrays([[0.0, 0.0, 0.0]], [[1.0, 1.0]], [[True, True]])
    with pytest.raises(EngineContractError, match="engine 'eager-dict-info': update: info: expected an"):
        infer_recording(obs, engine, model, SC, seed=0)


def test_particles_reach_a_plugin_factory_through_the_scenario(tmp_path, cli, plugins, no_work):
    """The one documented path (inference/contract.py): ``--particles N`` arrives as
    ``scenario.filter.n_particles``; the command line passes no overrides."""
    seen = []

    def probe(model, scenario, **overrides):
        seen.append((scenario.filter.n_particles, scenario.smc.n_particles, overrides))
        return ToyEngine(model, scenario)

    register_engine("probe", probe)
    res = cli("demo", "--engine", "probe", "--particles", 48, "--out", tmp_path / "run")
    assert "work started" in res.stderr  # built and checked, then stopped at the episode
    assert seen and all(s == (48, 48, {}) for s in seen), seen
