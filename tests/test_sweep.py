"""``probgrasp sweep``: sweep-file validation, units, and real Dask runs (scheduler + workers as
subprocesses on 127.0.0.1), resume and a worker killed mid-unit."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from probgrasp.cli import main
from probgrasp.inference.studies.sweep import SweepError, parse_sweep, sweep_units

DASK = Path(sys.executable).parent / "dask"

BASE = """
scenario = "paper"
task = "offline"
engines = ["pf-paper", "pf-bayes"]
seeds = [0]
[axes]
"sensor.noise_sd" = [0.03, 0.05]
"""

# the 2 x 2 sweep of the Dask tests, made small: 200 particles, one offline attempt
SMALL = """
scenario = "paper"
task = "offline"
engines = ["pf-paper", "pf-bayes"]
seeds = [0]
[set]
"filter.n_particles" = 200
offline_grasps = [[0.0, 0.0, 0.0]]
[task_options]
replicates = 2
[axes]
"sensor.noise_sd" = [0.03, 0.05]
"""


# --- validation (fast) -----------------------------------------------------------------------


def test_smallest_sweep_file_parses():
    sw = parse_sweep(BASE)
    assert sw.task == "offline" and sw.engines == ("pf-paper", "pf-bayes") and sw.seeds == (0,)
    assert sw.axes == (("sensor.noise_sd", (0.03, 0.05)),)
    assert dict(sw.options) == {"replicates": 4}
    assert len(sweep_units(sw)) == 4


@pytest.mark.parametrize("edit, message", [
    (lambda t: t.replace('task = "offline"', 'task = "offlne"'),
     'task: \'offlne\': choose from offline, closed-loop, calibrate'),
    (lambda t: t.replace('task = "offline"\n', ''), "task: missing"),
    (lambda t: 'colour = "red"\n' + t, "colour: unknown key"),
    (lambda t: t + 'colour = ["red"]\n', "axes.colour: unknown scenario field"),
    (lambda t: t.replace('"pf-bayes"]', '"pf-bayse"]'), "engines: unknown engine 'pf-bayse'"),
    (lambda t: t.replace('"pf-bayes"]', '"pf-paper"]'), "engines: pf-paper given more than once"),
    (lambda t: t.replace("seeds = [0]", "seeds = [-1]"), "seeds: expected a non-empty list of integers"),
    (lambda t: t.replace('"sensor.noise_sd"', '"sensor.noise_sdd"'),
     'axes."sensor.noise_sdd": unknown scenario field'),
    (lambda t: t.replace('"sensor.noise_sd"', '"sensr.noise_sd"'),
     'axes."sensr.noise_sd": unknown scenario field'),
    (lambda t: t.replace("[0.03, 0.05]", "[0.03, -0.05]"), 'axes."sensor.noise_sd": -0.05: '),
    (lambda t: t.replace("[0.03, 0.05]", "[0.03, 0.03]"),
     'axes."sensor.noise_sd": 0.03 given more than once'),
    (lambda t: t.replace("[0.03, 0.05]", "[]"), 'axes."sensor.noise_sd": expected a non-empty list'),
    (lambda t: t + 'model = ["paper", "no-such-model"]\n', "axes.model: 'no-such-model': "),
    (lambda t: t + "[task_options]\nreplicates = 1\n", "task_options.replicates: must be an integer >= 2"),
    (lambda t: t + "[task_options]\nepisodes = 10\n",
     "task_options.episodes: unknown option for task offline"),
    (lambda t: t.replace('scenario = "paper"', 'scenario = "no-such-scenario"'),
     "scenario: 'no-such-scenario'"),
])
def test_bad_sweep_file_is_one_line_naming_the_key(edit, message):
    with pytest.raises(SweepError) as e:
        parse_sweep(edit(BASE))
    assert str(e.value).startswith(message), str(e.value)
    assert "\n" not in str(e.value)


def test_engine_that_refuses_a_point_is_named():
    text = BASE.replace('"pf-bayes"]', '"grid"]') + 'model = ["paper", "unknown-size"]\n'
    with pytest.raises(SweepError,
                       match=r"^engines: grid at sensor.noise_sd = 0.03, model = 'unknown-size': .*pose"):
        parse_sweep(text)


def test_cli_reports_a_bad_sweep_file_in_one_line(tmp_path, capsys):
    f = tmp_path / "bad.toml"
    f.write_text(BASE.replace("[0.03, 0.05]", "[0.03, -0.05]"))
    rc = main(["sweep", str(f), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
    assert err[0].startswith(f'error: {f}: axes."sensor.noise_sd": -0.05:'), err
    assert not (tmp_path / "out").exists()
    assert main(["sweep", str(f), "--out", str(tmp_path / "out"), "--resume"]) == 2


def test_units_are_points_x_engines_x_seed_chunks_with_stable_ids():
    text = BASE.replace("seeds = [0]", "seeds = [0, 1, 2]\nseeds_per_unit = 2")
    units = sweep_units(parse_sweep(text))
    assert len(units) == 2 * 2 * 2  # noise levels x engines x seed chunks (0, 1) and (2,)
    assert sorted({u.seeds for u in units}) == [(0, 1), (2,)]
    assert len({u.id for u in units}) == len(units)
    # the id depends on what determines the result, not on the file's order
    swapped = text.replace('["pf-paper", "pf-bayes"]', '["pf-bayes", "pf-paper"]')
    assert {u.id for u in sweep_units(parse_sweep(swapped))} == {u.id for u in units}
    changed = text.replace("[0.03, 0.05]", "[0.03, 0.06]")
    assert len({u.id for u in sweep_units(parse_sweep(changed))} & {u.id for u in units}) == 4


def test_closed_loop_units_split_the_episodes():
    text = (BASE.replace('task = "offline"', 'task = "closed-loop"')
            + "[task_options]\nepisodes = 1000\nepisodes_per_unit = 300\n")
    units = sweep_units(parse_sweep(text))
    assert len(units) == 2 * 2 * 4
    spans = sorted({u.episodes for u in units})
    assert spans == [(0, 300), (300, 600), (600, 900), (900, 1000)]


# --- real Dask: a scheduler and two workers as subprocesses ----------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_cluster(tmp_path, n_workers=2, env_extra=None):
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, **(env_extra or {})}
    env.pop("XLA_FLAGS", None)  # the sweep's worker set-up sets them
    procs = []
    log = open(tmp_path / "dask.log", "ab")  # noqa: SIM115 - closed by the caller
    procs.append(subprocess.Popen([str(DASK), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                   "--no-dashboard"], stdout=log, stderr=log, env=env))
    workers = {}
    for k in range(n_workers):
        p = subprocess.Popen([str(DASK), "worker", addr, "--nthreads", "1", "--no-nanny",
                              "--name", f"w{k}", "--no-dashboard", "--host", "127.0.0.1"],
                             stdout=log, stderr=log, env=env)
        procs.append(p)
        workers[f"w{k}"] = p
    from distributed import Client

    client = Client(addr, timeout="60s")
    client.wait_for_workers(n_workers, timeout=120)
    return addr, procs, workers, client, log


@pytest.fixture
def dask_cluster(tmp_path, request):
    env_extra = getattr(request, "param", None)
    addr, procs, workers, client, log = _start_cluster(tmp_path, env_extra=env_extra)
    try:
        yield addr, workers, client
    finally:
        client.close()
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=5)  # a worker may take long to close gracefully: then SIGKILL
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        log.close()


def _units_json(out: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((out / "units").glob("*.json"))]


@pytest.mark.slow
def test_two_by_two_sweep_on_a_scheduler_and_two_workers_then_resume(tmp_path, dask_cluster, capsys):
    import pandas as pd

    addr, workers, _ = dask_cluster
    f = tmp_path / "sweep.toml"
    f.write_text(SMALL)
    out = tmp_path / "out"
    rc = main(["sweep", str(f), "--out", str(out), "--scheduler", addr, "--workers", "2"])
    text = capsys.readouterr()
    assert rc == 0, text.err
    summary = json.loads((out / "sweep.json").read_text())
    assert (summary["units"], summary["computed"], summary["reused"], summary["workers"]) == (4, 4, 0, 2)
    table = pd.read_parquet(out / "results.parquet")
    assert list(table.columns) == ["sensor.noise_sd", "engine", "seed", "attempt", "metric", "site", "value"]
    cells = table.groupby(["sensor.noise_sd", "engine"]).size()
    assert len(cells) == 4  # four result cells: two noise levels x two engines
    finals = table[(table["metric"] == "mass_error_theta0_positive")]
    assert len(finals) == 4 and finals["value"].notna().all()  # one row per unit for this metric
    units = _units_json(out)
    assert len(units) == 4
    assert len({(u["host"], u["pid"]) for u in units}) == 2  # both workers computed units
    assert all(u["compile_s"] >= 0 and u["run_s"] > 0 for u in units)
    assert (out / "report.html").is_file() and list((out / "figures").glob("*.png"))
    mtimes = {p.name: p.stat().st_mtime_ns for p in (out / "units").iterdir()}

    rc = main(["sweep", str(f), "--out", str(out), "--scheduler", addr, "--resume"])
    text = capsys.readouterr()
    assert rc == 0, text.err
    assert "4 units: 0 computed, 4 reused" in text.out
    summary = json.loads((out / "sweep.json").read_text())
    assert (summary["computed"], summary["reused"]) == (0, 4)
    assert {p.name: p.stat().st_mtime_ns for p in (out / "units").iterdir()} == mtimes
    assert pd.read_parquet(out / "results.parquet").equals(table)
    # without --resume or --force an existing run directory is refused
    assert main(["sweep", str(f), "--out", str(out), "--scheduler", addr]) == 2


@pytest.mark.slow
@pytest.mark.parametrize("dask_cluster", [{"PROBGRASP_SWEEP_UNIT_DELAY_S": "4"}], indirect=True)
def test_worker_killed_mid_unit_loses_only_that_unit(tmp_path, dask_cluster):
    import pandas as pd

    addr, workers, client = dask_cluster
    f = tmp_path / "sweep.toml"
    f.write_text(SMALL)
    out = tmp_path / "out"
    rc = {}
    run = threading.Thread(target=lambda: rc.setdefault(
        "rc", main(["sweep", str(f), "--out", str(out), "--scheduler", addr, "--workers", "2"])))
    run.start()
    killed = None
    deadline = time.monotonic() + 120
    while killed is None and time.monotonic() < deadline and run.is_alive():
        info = client.scheduler_info()["workers"]
        for address, tasks in client.processing().items():
            if any(str(k).startswith("probgrasp-unit-") for k in tasks):
                name = info[address]["name"]
                time.sleep(1.0)  # inside the unit's 4 s delay: the unit is running, not finished
                workers[name].send_signal(signal.SIGKILL)
                killed = workers[name].pid
                break
        time.sleep(0.1)
    run.join(timeout=300)
    assert killed is not None, "no worker was seen holding a unit"
    assert not run.is_alive() and rc.get("rc") == 0
    units = _units_json(out)
    assert sorted(u["id"] for u in units) == sorted(u.id for u in sweep_units(parse_sweep(SMALL)))
    assert killed not in {u["pid"] for u in units}  # the killed worker finished nothing
    table = pd.read_parquet(out / "results.parquet")
    per_cell = table[table["metric"] == "mass_error_theta0_positive"].groupby(["sensor.noise_sd", "engine"])
    assert per_cell.size().tolist() == [1, 1, 1, 1]  # every unit exactly once
    assert json.loads((out / "sweep.json").read_text())["computed"] == 4


# --- the same numbers as the single-machine studies at the same seeds ------------------------


@pytest.mark.slow
def test_offline_unit_gives_compare_offline_numbers():
    from probgrasp.inference.studies.comparison import compare_offline
    from probgrasp.inference.studies.sweep import run_unit
    from probgrasp.models.scenario import Scenario

    unit = sweep_units(parse_sweep(SMALL.replace('["pf-paper", "pf-bayes"]', '["pf-bayes"]')))[1]
    got = run_unit(unit)["records"]
    ref = compare_offline(Scenario.from_toml(unit.scenario_toml), ["pf-bayes"], replicates=2, seed=0)
    timing = {"compile_s", "run_s"}
    key = lambda r: (r["attempt"], r["metric"], r.get("site"))  # noqa: E731
    want = {key(r): r["value"] for r in ref if r["engine"] == "pf-bayes" and r["metric"] not in timing}
    have = {key(r): r["value"] for r in got if r["metric"] not in timing}
    assert have.keys() == want.keys()
    for k, v in want.items():  # the same keys and data: equal up to float32 round-off
        assert have[k] == pytest.approx(v, rel=1e-5, abs=1e-6, nan_ok=True), k


@pytest.mark.slow
def test_closed_loop_sweep_on_a_local_cluster_merges_to_closed_loop_study(tmp_path, capsys):
    import pandas as pd

    from probgrasp.inference.studies.scale_study import closed_loop_study
    from probgrasp.models import load_scenario

    f = tmp_path / "cl.toml"
    f.write_text('scenario = "paper"\ntask = "closed-loop"\nengines = ["pf-paper"]\nseeds = [3]\n'
                 '[set]\n"filter.n_particles" = 300\n'
                 '[task_options]\nepisodes = 5\nepisodes_per_unit = 3\ntrue_pose = "prior"\n')
    out = tmp_path / "out"
    rc = main(["sweep", str(f), "--out", str(out), "--workers", "1"])
    assert rc == 0, capsys.readouterr().err
    summary = json.loads((out / "sweep.json").read_text())
    assert (summary["units"], summary["scheduler"], summary["workers"]) == (2, "local", 1)
    sc = load_scenario("paper").replace(**{"filter.n_particles": 300})
    want = closed_loop_study("pf-paper", sc, episodes=5, true_pose="prior", seed=3, chunk_size=5)
    (got,) = summary["task_results"]
    for k in ("episodes_run", "attempts_histogram", "never_stable", "share_truly_stable",
              "mean_attempts", "share_false_success", "collapsed_episodes"):
        assert got[k] == want[k], k
    assert got["final_error_abs_mean"] == pytest.approx(want["final_error_abs_mean"], rel=1e-5)
    table = pd.read_parquet(out / "results.parquet")
    v = table[table["metric"] == "share_truly_stable"]["value"].tolist()
    assert v == [want["share_truly_stable"]]
    assert (out / "closed_loop.md").read_text().startswith("| engine |")


@pytest.mark.slow
def test_calibrate_sweep_in_replication_units_gives_run_sbc_numbers(tmp_path, capsys):
    import jax

    from probgrasp.inference.studies.calibration import run_sbc
    from probgrasp.models import get_model, load_scenario

    f = tmp_path / "sbc.toml"
    f.write_text('scenario = "paper"\ntask = "calibrate"\nengines = ["pf-bayes"]\nseeds = [7]\n'
                 '[set]\n"filter.n_particles" = 300\n'
                 '[task_options]\nreplications = 12\ndraws = 9\nreplications_per_unit = 5\n')
    assert len(sweep_units(parse_sweep(f.read_text()))) == 3  # replications 0-4, 5-9, 10-11
    out = tmp_path / "out"
    rc = main(["sweep", str(f), "--out", str(out), "--workers", "1"])
    assert rc == 0, capsys.readouterr().err
    sc = load_scenario("paper").replace(**{"filter.n_particles": 300, "seed": 7})
    want = run_sbc("pf-bayes", get_model(sc.model), sc, replications=12, num_draws=9,
                   rng_key=jax.random.key(7))
    (got,) = json.loads((out / "sweep.json").read_text())["task_results"]
    assert got["sbc"]["ranks"] == want.to_dict()["ranks"]  # the same replications, in order
    assert got["sbc"]["p_values"] == pytest.approx(want.p_values)
    assert got["verdict"] == want.verdict and got["sbc"]["seed"] == want.seed
    import pandas as pd

    table = pd.read_parquet(out / "results.parquet")
    p = table[table["metric"] == "p_value"].set_index("site")["value"].to_dict()
    assert p == pytest.approx(want.p_values)


@pytest.mark.slow
def test_plugin_model_reaches_the_workers(tmp_path, capsys):
    # the model exists only in the plugin file: a worker that did not import it fails the unit
    plugin = tmp_path / "sweep_plugin_model.py"
    plugin.write_text("import dataclasses\n"
                      "from probgrasp.models import PAPER_MODEL, register\n"
                      "register(dataclasses.replace(PAPER_MODEL, name='sweep-plugin-model', "
                      "description='test'))\n")
    f = tmp_path / "p.toml"
    f.write_text(SMALL.replace('["pf-paper", "pf-bayes"]', '["pf-paper"]')
                 .replace("[0.03, 0.05]", "[0.03]") + 'model = ["sweep-plugin-model"]\n')
    out = tmp_path / "out"
    assert main(["sweep", str(f), "--out", str(tmp_path / "nope")]) == 2  # no plugin: unknown model
    assert "sweep-plugin-model" in capsys.readouterr().err
    rc = main(["sweep", str(f), "--out", str(out), "--workers", "1", "--plugin", str(plugin)])
    assert rc == 0, capsys.readouterr().err
    import pandas as pd

    table = pd.read_parquet(out / "results.parquet")
    assert set(table["model"]) == {"sweep-plugin-model"}
    assert json.loads((out / "plugins.json").read_text())[0]["path"] == str(plugin.resolve())
