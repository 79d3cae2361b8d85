"""Hostile and broken CLI input: one line on stderr, exit status 2, no traceback, nothing lost.

Most cases call the CLI entry point in-process (a subprocess per case would spend its time
importing JAX); one case runs the real console process to check that no traceback escapes.
"""

import json
import re
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from probgrasp.cli import main
from probgrasp.models import Scenario, get_model

_capsys = None


@pytest.fixture(autouse=True)
def _grab_capsys(capsys):
    global _capsys
    _capsys = capsys
    yield


def run_cli(*args):
    _capsys.readouterr()
    rc = main([str(a) for a in args])
    out = _capsys.readouterr()
    return SimpleNamespace(returncode=rc, stdout=out.out, stderr=out.err)


def test_real_process_prints_no_traceback(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(Scenario().to_toml().replace("noise_sd = 0.05", "noise_sd = -1.0"))
    proc = subprocess.run(
        [sys.executable, "-m", "probgrasp", "demo", "--scenario", str(bad), "--out", str(tmp_path / "r")],
        capture_output=True, text=True, timeout=300,
    )
    assert_one_line_error(proc, "sensor.noise_sd")


# what a refusal or --help must not import: the refusal is one line before any heavy import
HEAVY_MODULES = ("jax", "numpyro", "blackjax", "arviz_base", "arviz_stats", "arviz_plots", "xarray",
                 "matplotlib", "scipy")

_REFUSE = """
import json, sys
from probgrasp.cli import main
rcs = [main(argv) for argv in json.loads(sys.argv[1])]
print(json.dumps({"rcs": rcs, "heavy": [m for m in json.loads(sys.argv[2]) if m in sys.modules]}))
"""


def test_refusals_and_help_import_nothing_heavy(tmp_path):
    """A bad option, file or scenario of each command, and every --help, in one fresh process
    (in-process runs would see this test session's imports): none imports JAX, NumPyro, ArviZ,
    xarray or matplotlib."""
    bad = _scenario_file(tmp_path, Scenario().to_toml().replace("noise_sd = 0.05", "noise_sd = -1.0"))
    a_file = _scenario_file(tmp_path, "x", name="not_a_dir.txt")
    out = str(tmp_path / "r")
    concave = _scenario_file(tmp_path, PAPER.replace('shape = "rectangle"', 'shape = "polygon"').replace(
        "vertices = []", "vertices = [[2.0, 0.0], [0.2, 0.2], [0.0, 2.0], [-2.0, 0.0], [0.0, -2.0]]"),
        name="concave.toml")
    bad_obs = _scenario_file(tmp_path, "x,y,theta,d1,d2,touched1,touched2\n0,0,0,1.0,oops,1,1\n",
                             name="obs.csv")
    session = _fake_session(tmp_path / "sess")
    refusals = [
        ["demo", "--particles", "-3", "--out", out], ["demo", "--scenario", str(bad), "--out", out],
        ["demo", "--particles", str(2**36), "--out", out], ["demo", "--seed", str(2**70), "--out", out],
        ["demo", "--engine", "nope", "--out", out], ["demo", "--out", str(a_file)],
        ["compare", "--seeds", "-1", "--out", out], ["compare", "--engines", "pf-paper,nope", "--out", out],
        ["calibrate", "--engine", "smc", "--draws", "0", "--out", out],
        ["compare-models", "--models", "paper,nope", "--out", out],
        ["compare-models", "--models", "paper,student-t", "--draws", "7", "--out", out],
        ["compare-models", "--models", "paper,student-t", "--observations", str(bad_obs), "--out", out],
        ["report", str(tmp_path)], ["sweep", str(tmp_path / "missing.toml")],
        ["session", "new", str(tmp_path / "s"), "--engine", "nope"],
        ["demo", "--scenario", str(concave), "--out", out],
        ["infer", "--observations", str(bad_obs), "--out", out],
        ["infer", "--observations", str(tmp_path / "missing.csv"), "--out", out],
        ["infer", "--observations", str(_scenario_file(  # d1 beyond the 4.0 stroke
            tmp_path, "x,y,theta,d1,d2,touched1,touched2\n0,0,0,9.0,1,1,1\n", name="far.csv")), "--out", out],
        ["session", "plan", str(tmp_path)], ["session", "show", str(tmp_path / "missing")],
        ["session", "observe", str(tmp_path), "--d1", "1", "--d2", "1"],
        ["session", "observe", session, "--d1", "-1", "--d2", "1"],
        ["session", "observe", session, "--d1", "1", "--d2", "1", "--touched1", "maybe"],
        ["session", "observe", session, "--d1", "9", "--d2", "1"],  # beyond the 4.0 stroke
    ]
    helps = [[], ["--help"], ["session", "--help"]] + [
        [*c, "--help"] for c in (["demo"], ["compare"], ["report"], ["calibrate"], ["scenarios"],
                                 ["compare-models"], ["infer"], ["sweep"], ["session", "new"],
                                 ["session", "plan"], ["session", "observe"], ["session", "show"])]
    proc = subprocess.run([sys.executable, "-c", _REFUSE, json.dumps(refusals + helps),
                           json.dumps(HEAVY_MODULES)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    assert res["rcs"] == [2] * len(refusals) + [0] * len(helps), (res["rcs"], proc.stderr)
    errors = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(errors) == len(refusals) and all(ln.startswith("error: ") for ln in errors), errors
    assert res["heavy"] == [], res["heavy"]


def _fake_session(directory: Path) -> str:
    """A directory whose session.json holds the paper's scenario: enough for the light checks
    of ``session observe`` (a real one would take an engine build to create)."""
    directory.mkdir()
    (directory / "session.json").write_text(json.dumps(
        {"format": 2, "engine": "smc", "seed": 0, "scenario": PAPER, "step": 0, "history": []}))
    return str(directory)


def test_light_session_refusals_say_what_read_session_says(tmp_path):
    """The CLI refuses a directory that is not a session, or a corrupt one, in the words of
    read_session (the light reader the session itself uses)."""
    from probgrasp.inference.errors import SessionError
    from probgrasp.rundir import read_session

    (tmp_path / "corrupt").mkdir()
    (tmp_path / "corrupt" / "session.json").write_text("{not json")
    for directory in (tmp_path / "missing", tmp_path, tmp_path / "corrupt"):
        with pytest.raises(SessionError) as e:
            read_session(directory)
        for command in ("plan", "show"):
            assert run_cli("session", command, directory).stderr.strip() == f"error: {e.value}"


def test_reading_beyond_the_stroke_is_refused_before_the_update(tmp_path):
    proc = run_cli("session", "observe", _fake_session(tmp_path / "s"), "--d1", "9", "--d2", "1")
    assert_one_line_error(proc, "d1", "stroke", "[0, 4]")


def assert_one_line_error(proc, *needles):
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    err = proc.stderr.strip()
    assert "Traceback" not in proc.stderr
    assert len(err.splitlines()) == 1, err
    assert err.startswith("error: ")
    for n in needles:
        assert n in err, (n, err)


def _scenario_file(tmp_path, text, name="bad.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


PAPER = Scenario().to_toml()


@pytest.mark.parametrize(
    ("mutate", "field"),
    [
        (lambda t: t + "\nbogus = 1\n", "bogus"),
        (lambda t: t.replace("noise_sd = 0.05", "noise_sd = -0.05"), "sensor.noise_sd"),
        (lambda t: t.replace("noise_sd = 0.05", "noise_sd = 0.0"), "sensor.noise_sd"),
        (lambda t: t.replace("noise_sd = 0.05", "noise_sd = nan"), "sensor.noise_sd"),
        (lambda t: t.replace("noise_sd = 0.05", "noise_sd = inf"), "sensor.noise_sd"),
        (lambda t: t.replace("noise_sd = 0.05", 'noise_sd = "small"'), "sensor.noise_sd"),
        (lambda t: t.replace("n_particles = 2000", "n_particles = 0", 1), "filter.n_particles"),
        (lambda t: t.replace("true_pose = [", "true_pose = [1.0, "), "object.true_pose"),
        (lambda t: t.replace('model = "paper"', 'model = "nonexistent"'), "model"),
        (lambda t: t[: len(t) // 2] + "\n[[[", "not valid TOML"),
    ],
)
def test_bad_scenario_file_is_one_line_error(tmp_path, mutate, field):
    bad = _scenario_file(tmp_path, mutate(PAPER))
    proc = run_cli("demo", "--scenario", bad, "--out", tmp_path / "run")
    assert_one_line_error(proc, field)
    assert not (tmp_path / "run").exists()


def test_unreadable_scenario_file(tmp_path):
    bad = tmp_path / "binary.toml"
    bad.write_bytes(b"\xff\xfe\x00garbage")
    assert_one_line_error(run_cli("demo", "--scenario", bad, "--out", tmp_path / "r"), "binary.toml")
    assert_one_line_error(
        run_cli("demo", "--scenario", tmp_path / "missing.toml", "--out", tmp_path / "r"), "missing.toml"
    )


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--particles", "0"], "--particles"),
        (["--particles", "-5"], "--particles"),
        (["--seed", "-1"], "--seed"),
        (["--seed", "abc"], "--seed"),
        (["--engine", "magic"], "magic"),
        (["--scenario", "no-such-scenario"], "no-such-scenario"),
    ],
)
def test_bad_options_are_one_line_errors(tmp_path, args, needle):
    assert_one_line_error(run_cli("demo", *args, "--out", tmp_path / "r"), needle)


def test_existing_run_directory_is_never_overwritten(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    keep = out / "precious.txt"
    keep.write_text("do not lose me")
    proc = run_cli("demo", "--out", out)
    assert_one_line_error(proc, "--force")
    assert keep.read_text() == "do not lose me"


def test_report_on_missing_or_corrupt_run_dir(tmp_path):
    assert_one_line_error(run_cli("report", tmp_path / "nope"), "nope")
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / "summary.json").write_text("{ not json")
    (corrupt / "scenario.toml").write_text(PAPER)
    assert_one_line_error(run_cli("report", corrupt), "summary.json")


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--scenario", "unknown-size"], "pose-only"),
        (["--engines", "pf-bayes,warp"], "warp"),
        (["--replicates", "1"], "--replicates"),
        (["--seeds", "-2"], "--seeds"),
        (["--force", "--resume"], "--resume"),
    ],
)
def test_bad_compare_options_are_one_line_errors(tmp_path, args, needle):
    assert_one_line_error(run_cli("compare", *args, "--out", tmp_path / "r"), needle)
    assert not (tmp_path / "r").exists()


# --- expected errors that used to surface as "internal error" -------------------------------


def assert_clean_error(proc, *needles):
    assert_one_line_error(proc, *needles)
    assert "internal error" not in proc.stderr, proc.stderr


@pytest.mark.parametrize("command", ["demo", "compare", "calibrate"])
@pytest.mark.parametrize("n", ["1", "0", "-3"])
def test_too_few_particles_name_the_option(tmp_path, command, n):
    extra = ["--engine", "pf-paper"] if command == "calibrate" else []
    assert_clean_error(run_cli(command, *extra, "--particles", n, "--out", tmp_path / "r"), "--particles")
    assert not (tmp_path / "r").exists()


def _no_work(monkeypatch):
    """The refusals must come before any work: running a command's work is a test failure."""
    import probgrasp.compare
    import probgrasp.demo
    from probgrasp.inference.studies import calibration

    def never(*a, **k):
        raise AssertionError("work started")

    for mod, fn in ((probgrasp.demo, "run_demo"), (probgrasp.compare, "run_compare"),
                    (calibration, "run_sbc")):
        monkeypatch.setattr(mod, fn, never)


@pytest.mark.parametrize("command", ["demo", "calibrate"])
def test_engine_that_refuses_the_model_names_the_option(tmp_path, command, monkeypatch):
    _no_work(monkeypatch)
    proc = run_cli(command, "--engine", "grid", "--scenario", "unknown-size", "--out", tmp_path / "r")
    assert_clean_error(proc, "--engine:", "grid", "pose-only")
    assert not (tmp_path / "r").exists()


def _unwritable_outs(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    outs = [(blocker / "run", "Not a directory")]
    if sys.platform.startswith("linux"):
        outs.append((Path("/proc/probgrasp-nope"), ""))
    return outs


@pytest.mark.parametrize("command", ["demo", "compare", "calibrate"])
def test_unwritable_out_is_one_line_error(tmp_path, command, monkeypatch):
    _no_work(monkeypatch)
    extra = {"demo": [], "compare": ["--engines", "pf-paper", "--seeds", "0"],
             "calibrate": ["--engine", "pf-paper"]}[command]
    for out, reason in _unwritable_outs(tmp_path):
        proc = run_cli(command, *extra, "--out", out)
        assert_clean_error(proc, "--out", str(out), reason)
        assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]  # nothing written beside it


def test_os_error_while_writing_is_one_line_error(tmp_path, monkeypatch):
    import errno

    import probgrasp.demo

    def full_disk(scenario, name, seed, stage, **kw):
        (stage / "summary.json").write_text("{")
        raise OSError(errno.ENOSPC, "No space left on device", str(stage / "beliefs"))

    monkeypatch.setattr(probgrasp.demo, "run_demo", full_disk)
    proc = run_cli("demo", "--out", tmp_path / "r")
    assert_clean_error(proc, "--out", "No space left on device")
    assert list(tmp_path.iterdir()) == []  # the staging directory is gone, no run directory


@pytest.mark.parametrize("command", ["demo", "compare", "calibrate"])
def test_particle_count_beyond_memory_is_refused_before_allocating(tmp_path, command, monkeypatch):
    import time

    import probgrasp.memory

    _no_work(monkeypatch)
    monkeypatch.setattr(probgrasp.memory, "available_memory_bytes", lambda: 16 * 2**30)
    extra = {"demo": [], "compare": ["--engines", "pf-paper,smc", "--seeds", "0"],
             "calibrate": ["--engine", "pf-paper"]}[command]
    t0 = time.perf_counter()
    proc = run_cli(command, *extra, "--particles", 100_000_000, "--out", tmp_path / "r")
    assert time.perf_counter() - t0 < 20
    assert_clean_error(proc, "--particles", "GiB", "16.0 GiB available")
    assert not (tmp_path / "r").exists()


def test_memory_estimate_formula():
    from probgrasp.memory import estimate_memory_bytes

    sc = Scenario()
    # paper: S = 3 sites, A = 6 attempts (7 beliefs kept), M = 500 planner particles
    per_particle = 4 * (500 + 2 * 6 + 8 * 3 + 8) + 56 * 7 * (3 + 2)
    assert per_particle == 4136
    assert estimate_memory_bytes(sc, "pf-paper", 10**8) == per_particle * 10**8
    assert estimate_memory_bytes(sc, "smc", 1000, planning=False, draws=99, populations=200,
                                 beliefs=1) == 1000 * 200 * (4 * (4 * 99 + 2 * 6 + 8 * 3 + 8) + 56 * 5)
    # the population is the engine's belief size, read from its shape (NUTS: chains x samples
    # draws whatever the particle count)
    from probgrasp.inference.engines import make_engine
    from probgrasp.memory import belief_size

    big = sc.replace(**{"filter.n_particles": 10**8, "smc.n_particles": 10**8})
    assert belief_size(make_engine("nuts", get_model("paper"), big)) == sc.nuts.chains * sc.nuts.samples
    assert belief_size(make_engine("pf-bayes", get_model("paper"), big)) == 10**8


def test_resume_without_an_interrupted_run(tmp_path):
    for out in (tmp_path / "missing", tmp_path / "finished-elsewhere"):
        if out.name != "missing":
            out.mkdir()
            (out / "notes.txt").write_text("not a compare run")
        proc = run_cli("compare", "--engines", "pf-paper", "--resume", "--out", out)
        assert_clean_error(proc, f"--resume: {out} has no interrupted run to resume")
    assert not (tmp_path / "missing").exists()
    assert sorted(p.name for p in (tmp_path / "finished-elsewhere").iterdir()) == ["notes.txt"]


def test_duplicate_engines_are_refused(tmp_path):
    proc = run_cli("compare", "--engines", "smc,pf-paper,smc", "--out", tmp_path / "r")
    assert_clean_error(proc, "--engines", "smc", "more than once")
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(("args", "needle"), [
    (["--draws", "7"], "give --draws >= 8, got 7"),  # 4 replicates x 7 draws: a PSIS tail of 5
    (["--draws", "10", "--replicates", "1"], "give --draws >= 30, got 10"),
    (["--engine", "grid", "--draws", "29"], "grid is exact: it runs once"),  # --replicates 4 or not
])
def test_too_few_draws_for_psis_loo_name_the_option(tmp_path, monkeypatch, args, needle):
    """ArviZ's PSIS-LOO needs 30 draws over all runs (under 25: "n_draws_tail must be at least
    5", an internal error before; 25-29: a NaN Pareto k); refused before any work."""
    import probgrasp.compare_models

    monkeypatch.setattr(probgrasp.compare_models, "run_compare_models",
                        lambda *a, **k: pytest.fail("work started"))
    proc = run_cli("compare-models", "--models", "paper,student-t", *args, "--out", tmp_path / "r")
    assert_clean_error(proc, "--draws:", needle)
    assert not (tmp_path / "r").exists()


# --- help and the README synopsis -------------------------------------------------------------


def _commands():
    import typer.main

    from probgrasp.cli import app

    out = {}
    for name, cmd in typer.main.get_command(app).commands.items():
        subs = getattr(cmd, "commands", None)  # a command group (``session``): its commands
        if subs:
            out.update({f"{name} {sub}": c for sub, c in subs.items()})
        else:
            out[name] = cmd
    return out


def test_top_level_help_shows_each_command_description_in_full():
    import inspect

    helps = {}
    for name, cmd in _commands().items():
        group = name.split()[:-1]  # a group's commands are listed by ``probgrasp GROUP --help``
        if tuple(group) not in helps:
            proc = run_cli(*group, "--help")
            assert proc.returncode == 0
            helps[tuple(group)] = " ".join(proc.stdout.split())
        first = inspect.cleandoc(cmd.callback.__doc__).split("\n\n")[0]
        assert " ".join(first.split()) in helps[tuple(group)], (name, helps[tuple(group)])
    from probgrasp.cli import session  # a group's description too (Click would cut it)

    assert " ".join(session.app.info.help.split()) in helps[()], helps[()]


def test_cli_modules_never_import_the_package_back():
    """The package ``__init__`` imports the command modules and registers them; a command module
    importing ``probgrasp.cli`` itself would be a circle (and the help would depend on the order)."""
    import ast

    import probgrasp.cli

    for path in Path(probgrasp.cli.__file__).parent.glob("*.py"):
        if path.name == "__init__.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([node.module] if isinstance(node, ast.ImportFrom) else
                     [a.name for a in node.names] if isinstance(node, ast.Import) else [])
            assert "probgrasp.cli" not in names, (path.name, node.lineno)


def test_workflows_know_no_typer_or_rich():
    """The commands are thin shells: the workflow modules under probgrasp/ import neither."""
    import ast

    import probgrasp

    for path in Path(probgrasp.__file__).parent.glob("*.py"):
        if path.name == "compare.py":  # comparison_table still builds the CLI's Rich table
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([node.module] if isinstance(node, ast.ImportFrom) else
                     [a.name for a in node.names] if isinstance(node, ast.Import) else [])
            assert not any(n and n.split(".")[0] in ("typer", "rich") for n in names), \
                (path.name, node.lineno)


def test_readme_synopsis_lists_every_option():
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = readme.split("## The command line", 1)[1].split("\n## ", 1)[0]
    block = section.split("```sh", 1)[1].split("```", 1)[0]
    lines = {}
    for ln in block.splitlines():
        if ln.startswith("probgrasp "):
            words = ln.split()
            # "probgrasp session plan|show DIR": one line for the group's commands plan and show
            names = [words[1]] if words[1] != "session" else [f"session {w}" for w in words[2].split("|")]
            lines.update(dict.fromkeys(names, ln))
    for name, cmd in _commands().items():
        assert name in lines, name
        for p in cmd.params:
            for opt in p.opts:
                if opt.startswith("--") and opt != "--help":
                    assert re.search(rf"(?<![\w-]){re.escape(opt)}(?![\w-])", lines[name]), (name, opt)
            if not p.opts[0].startswith("-"):
                assert (p.metavar or p.name.upper()) in lines[name], (name, p.name)


def test_demo_table_labels_p_stable_after_the_update(capsys):
    from probgrasp.cli.demo import _print_attempts

    summary = {
        "scenario_name": "paper", "engine": "pf-paper", "seed": 0, "sites": ["x0"], "believed_stable": True,
        "truly_stable": True, "n_attempts": 1,
        "attempts": [{"attempt": 1, "grasp": [0.0, 0.0, 0.0], "distance": [1.0, 1.0],
                      "touched": [True, True], "belief_mean": {"x0": 0.0}, "belief_sd": {"x0": 0.1},
                      "mass_theta0_positive": 0.5, "p_stable": 0.875, "planned_p_stable": 0.125,
                      "true_outcome": True}],
    }
    capsys.readouterr()
    _print_attempts(summary, "soft")
    out = " ".join(capsys.readouterr().out.split())
    assert "P(S) after update" in out and "planned P(S)" in out
    assert "believed stable after 1 attempt" in out and "(soft outcome model): held" in out
    assert "0.875" in out and "0.125" in out
