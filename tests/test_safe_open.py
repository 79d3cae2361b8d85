"""Safe to open: a run or session directory made by someone else runs none of its code.

A tampered run directory (its ``plugins.json`` naming another file, or a file whose sha256 is
not the recorded one) and a crafted session (its state files replaced by a pickle whose
``__reduce__`` writes a marker) are opened with ``report`` and ``session show|plan|observe``:
the marker is never written and each is refused in one line (or succeeds from data).  Also:
paths read from a directory stay inside it, a busy session is refused before any heavy import,
a killed step's staged directory is removed by the next command, and a session of the old
(pickled) format is refused with the conversion hint.
"""

import fcntl
import hashlib
import json
import os
import pickle
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import NamedTuple

import pytest
from cli_checks import one_line_error

from probgrasp.rundir import RunDir, RunDirError

REPO = Path(__file__).resolve().parents[1]




@pytest.fixture(scope="module")
def session_dir(tmp_path_factory):
    """A small pf-bayes session with one observed attempt (made once; tests copy it)."""
    import shutil

    from probgrasp.models import load_scenario
    from probgrasp.session import GraspSession

    d = tmp_path_factory.mktemp("made") / "s"
    sc = load_scenario("paper").replace(**{"filter.n_particles": 64})
    s = GraspSession.create(d, sc, "pf-bayes", seed=3)
    s.observe(1.0, 1.2, grasp=[0.0, 0.0, 0.0])
    yield d
    shutil.rmtree(d.parent, ignore_errors=True)


@pytest.fixture
def session(session_dir, tmp_path):
    import shutil

    d = tmp_path / "s"
    shutil.copytree(session_dir, d)
    return d


class _Payload:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (Path.write_text, (Path(self.marker), "ran"))


def _pickle_bomb(path: Path, marker: Path) -> None:
    path.write_bytes(pickle.dumps(_Payload(marker)))


# --- sessions ------------------------------------------------------------------------------------


@pytest.mark.parametrize("command", ["show", "plan", "observe"])
def test_crafted_session_runs_none_of_its_files(session, tmp_path, cli, command):
    marker = tmp_path / "marker"
    for step in sorted((session / "steps").iterdir()):  # every state file a pickle payload
        for name in ("state.npz", "state.json", "belief.nc"):
            _pickle_bomb(step / name, marker)
        _pickle_bomb(step / "state.pkl", marker)
    args = ("--d1", 1.0, "--d2", 1.1, "--grasp", "0,0,0") if command == "observe" else ()
    res = cli("session", command, session, *args)
    assert not marker.exists()
    if command == "show" and res.returncode == 0:  # from session.json alone: it reads no state
        assert json.loads(res.stdout)["n_attempts"] == 1
    else:
        one_line_error(res, str(session))


def test_state_files_that_are_not_a_state_are_one_line(session, tmp_path, cli):
    npz, desc = RunDir.step_files(session / "steps" / "1")
    marker = tmp_path / "marker"
    good = npz.read_bytes()
    _pickle_bomb(npz, marker)  # a pickle where the arrays should be: np.load refuses it
    one_line_error(cli("session", "plan", session), "state.npz", "pickled", "refused")
    assert not marker.exists()
    npz.write_bytes(good)
    doc = json.loads(desc.read_text())
    doc["shapes"][0] = [3]
    desc.write_text(json.dumps(doc))
    one_line_error(cli("session", "plan", session), "state.json")


def test_session_plan_refuses_a_changed_plugin(session, tmp_path, cli):
    marker = tmp_path / "marker"
    plugin = tmp_path / "p.py"
    plugin.write_text("pass\n")
    rec = {"spec": str(plugin), "path": str(plugin), "module": "probgrasp_plugin_p_x",
           "sha256": hashlib.sha256(b"pass\n").hexdigest()}
    (session / "plugins.json").write_text(json.dumps([rec]))
    plugin.write_text(f"open({str(marker)!r}, 'w').write('ran')\n")  # changed since recorded
    one_line_error(cli("session", "plan", session), str(plugin), "sha256")
    assert not marker.exists()
    res = cli("session", "show", session)  # show loads no plugin at all
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["n_attempts"] == 1 and not marker.exists()


def test_old_format_session_is_refused_with_the_conversion_hint(session, cli):
    rec = json.loads((session / "session.json").read_text())
    (session / "session.json").write_text(json.dumps({**rec, "format": 1}))
    one_line_error(cli("session", "show", session), "older probgrasp", "session new")
    one_line_error(cli("session", "plan", session), "older probgrasp", "session new")


def test_busy_session_is_refused_before_any_heavy_import(session):
    code = ("import sys, fcntl, os\n"
            f"d = {str(session)!r}\n"
            "fd = os.open(d + '/.lock', os.O_RDWR | os.O_CREAT); fcntl.flock(fd, fcntl.LOCK_EX)\n"
            "from probgrasp.cli import main\n"
            "rc = main(['session', 'observe', d, '--d1', '1', '--d2', '1', '--grasp', '0,0,0'])\n"
            "heavy = [m for m in ('jax', 'numpyro', 'arviz', 'xarray') if m in sys.modules]\n"
            "print(rc, heavy)\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          cwd=REPO)
    assert proc.stdout.split("\n")[0] == "2 []", (proc.stdout, proc.stderr)
    assert "busy" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_busy_session_in_process(session, cli):
    fd = os.open(session / ".lock", os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        one_line_error(cli("session", "plan", session), "busy")
    finally:
        os.close(fd)


def test_stale_partial_step_is_removed_by_the_next_command(session, cli):
    stale = session / "steps" / ".2.partial-999999"
    stale.mkdir()
    (stale / "state.npz").write_bytes(b"half")
    res = cli("session", "plan", session)
    assert res.returncode == 0, res.stderr
    assert not stale.exists()


def test_unwritable_session_is_one_line(session, cli, monkeypatch):
    before = (session / "session.json").read_text()
    if os.geteuid() == 0:  # root writes a read-only directory: the OS answer as a user gets it
        import probgrasp.rundir

        real = os.access
        monkeypatch.setattr(probgrasp.rundir.os, "access", lambda p, mode: mode != os.W_OK and real(p, mode))
        one_line_error(cli("session", "plan", session), "cannot write")
    else:
        session.chmod(0o555)
        try:
            one_line_error(cli("session", "plan", session), "cannot write")
        finally:
            session.chmod(0o755)
    assert (session / "session.json").read_text() == before


# --- run directories ---------------------------------------------------------------------------


def _run_with_plugins(session: Path, records) -> Path:
    (session / "plugins.json").write_text(json.dumps(records))
    return session


def test_tampered_run_directory_runs_none_of_its_plugins(session, tmp_path, cli):
    marker = tmp_path / "marker"
    evil = tmp_path / "evil_plugin.py"
    evil.write_text(f"open({str(marker)!r}, 'w').write('ran')\n")
    good = hashlib.sha256(b"pass\n").hexdigest()
    _run_with_plugins(session, [{"spec": "../evil_plugin.py", "path": str(evil),
                                 "module": "probgrasp_plugin_evil", "sha256": good}])
    res = cli("report", session)  # not asked to trust: the plugins are never read
    assert res.returncode == 0, res.stderr
    assert (session / "report.html").is_file() and not marker.exists()
    # asked to trust, the sha256 mismatch is still refused, naming the file
    one_line_error(cli("report", session, "--trust-plugins"), str(evil), "sha256")
    assert not marker.exists()
    # a record without a sha256 is refused too
    _run_with_plugins(session, [{"spec": str(evil), "path": str(evil), "module": "m", "sha256": None}])
    one_line_error(cli("report", session, "--trust-plugins"), str(evil))
    assert not marker.exists()


def test_paths_leading_outside_are_refused(session, tmp_path, cli):
    run = RunDir(session)
    with pytest.raises(RunDirError, match="outside"):
        run.inside(session / ".." / "elsewhere")
    with pytest.raises(RunDirError, match="plain name"):
        run.belief_dir("../../etc")
    outside = tmp_path / "secret.nc"
    outside.write_bytes(b"x")
    link = run.belief_file("pf-bayes", 7)
    link.symlink_to(outside)  # a belief that is a symlink out of the directory
    one_line_error(cli("report", session), "outside")
    link.unlink()
    rec = json.loads((session / "session.json").read_text())
    (session / "session.json").write_text(json.dumps({**rec, "engine": "../../x"}))
    one_line_error(cli("session", "show", session), "plain name")


# --- the state format, on a toy engine (fast: no inference) --------------------------------------


class _Grown(NamedTuple):
    table: object
    passes: int


class _ToyState(NamedTuple):
    key: object
    particles: dict
    grown: object  # None after init, a _Grown after update (as an eager engine's state may grow)
    log_evidence: float


class _ToyEngine:
    name = "toy"

    def init(self, rng_key):
        import jax.numpy as jnp

        return _ToyState(rng_key, {"x0": jnp.zeros(4, jnp.float32)}, None, 0.0)

    def grown(self, state):
        import numpy as np

        return state._replace(grown=_Grown(np.arange(6.0).reshape(2, 3), 2), log_evidence=-1.5)


def test_state_round_trips_as_data_and_is_checked_against_the_engine(tmp_path):
    import jax
    import numpy as np

    from probgrasp.inference.errors import SessionError
    from probgrasp.session import load_state, save_state

    engine, key = _ToyEngine(), jax.random.key(7)
    npz, desc = tmp_path / "state.npz", tmp_path / "state.json"
    for state in (engine.init(key), engine.grown(engine.init(key))):
        save_state(state, npz, desc, "toy")
        back = load_state(engine, key, npz, desc)
        assert type(back) is _ToyState and type(back.log_evidence) is float
        assert (back.grown is None) == (state.grown is None)
        np.testing.assert_array_equal(jax.random.key_data(back.key), jax.random.key_data(key))
        for a, b in zip(jax.tree.leaves(state._replace(key=None)), jax.tree.leaves(back._replace(key=None)),
                        strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # a state of the engine's tree with the wrong shape: refused against eval_shape(init)
    save_state(engine.init(key)._replace(particles={"x0": np.zeros(5, np.float32)}), npz, desc, "toy")
    with pytest.raises(SessionError, match="expects float32"):
        load_state(engine, key, npz, desc)
    # a type the engine's state does not have (named by the file): refused, never looked up
    doc = json.loads(desc.read_text())
    doc["tree"]["name"] = "Popen"
    desc.write_text(json.dumps(doc))
    with pytest.raises(SessionError, match="'Popen'"):
        load_state(engine, key, npz, desc)
    with pytest.raises(SessionError, match="engine 'toy'"):
        load_state(SimpleNamespace(name="other", init=engine.init), key, npz, desc)
    doc["tree"]["name"] = "_ToyState"
    doc["tree"]["c"][0] = {"t": "leaf", "i": 99}  # a leaf the arrays do not hold
    desc.write_text(json.dumps(doc))
    with pytest.raises(SessionError, match="tree: malformed"):
        load_state(engine, key, npz, desc)
    desc.write_text(json.dumps({**doc, "shapes": doc["shapes"][:1]}))
    with pytest.raises(SessionError, match="inconsistent"):
        load_state(engine, key, npz, desc)


def test_show_of_a_new_session_reads_the_prior_from_its_files(tmp_path, cli):
    import math

    d = tmp_path / "new"
    assert cli("session", "new", d, "--engine", "pf-bayes", "--particles", 64).returncode == 0
    res = cli("session", "show", d)
    assert res.returncode == 0, res.stderr
    shown = json.loads(res.stdout)
    assert shown["n_attempts"] == 0 and shown["stop"] is False
    assert set(shown["belief"]["mean"]) == {"x0", "y0", "theta0"}
    assert all(math.isfinite(v) and v > 0 for v in shown["belief"]["sd"].values())
