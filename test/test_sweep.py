"""``kecbf sweep``: a SPEC checked before anything runs; the grid's cases on worker
processes or a Dask cluster on the loopback, one row each in results.csv (read back by the
csv module), a failed case a row with its error, a re-run skipping what is done; figures
and the spec's table."""

import csv
import subprocess
import sys
from pathlib import Path

import pytest

KECBF = [sys.executable, "-m", "kecbf_ros.cli"]
SPEC = """
base: {scenario: step, filter: agnostic, duration: 0.6, set: {sim.plant: panda}}
grid: {k_max: [0.3, 1.0], gamma: [5.0, 20.0]}
table: {rows: [k_max], columns: gamma, value: max_kinetic_energy}
"""


def _sweep(spec: Path, out: Path, *args, timeout=600):
    return subprocess.run([*KECBF, "sweep", str(spec), "--out", str(out), *args],
                          capture_output=True, text=True, timeout=timeout)


def _rows(out: Path) -> list[dict]:
    with open(out / "results.csv", newline="") as f:
        return list(csv.DictReader(f))


def _spec(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "spec.yaml"
    path.write_text(text)
    return path


def test_a_grid_runs_on_two_workers_and_a_rerun_skips_what_is_done(tmp_path):
    spec, out = _spec(tmp_path, SPEC), tmp_path / "out"
    popen = subprocess.Popen([*KECBF, "sweep", str(spec), "--out", str(out), "--workers", "2"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    stdout, stderr = popen.communicate(timeout=600)
    proc = subprocess.CompletedProcess(popen.args, popen.returncode, stdout, stderr)
    assert proc.returncode == 0, proc.stderr
    rows = _rows(out)
    assert len(rows) == 4 and not any(r["error"] for r in rows)
    assert {(r["k_max"], r["gamma"]) for r in rows} == \
           {("0.3", "5.0"), ("0.3", "20.0"), ("1.0", "5.0"), ("1.0", "20.0")}
    workers = {r["worker"].rsplit(":", 1)[1] for r in rows}
    # both processes took cases, the command's own one of them
    assert len(workers) == 2 and str(popen.pid) in workers
    for r in rows:
        assert float(r["max_kinetic_energy"]) > 0.0 and float(r["wall_s"]) > 0.0
        assert float(r["max_safety_power"]) <= 1e-9
        assert abs(float(r["peak_over_k_max"]) * float(r["k_max"]) -
                   float(r["max_kinetic_energy"])) < 1e-12
    assert "4/4 cases" in proc.stderr  # the progress bar
    assert (out / "excess_heatmap_panda.png").stat().st_size > 0
    assert (out / "peak_vs_k_max.png").stat().st_size > 0
    table = (out / "table.md").read_text()
    assert "| k_max | 5.0 | 20.0 |" in table and table.count("\n| ") == 3
    assert not (out / "cases").exists() or not any((out / "cases").iterdir())  # no bags
    # again: everything is there already (counted: nothing runs, whatever the machine's speed)
    again = _sweep(spec, out, "--workers", "2")
    assert again.returncode == 0 and "0 run, 4 already in results.csv" in again.stdout
    assert _rows(out) == rows


def test_a_failing_case_is_a_row_with_its_error_and_the_others_run(tmp_path):
    """The controller's URDF missing for one case: that case fails when it runs, the
    other runs; a re-run retries only the failed one."""
    spec = _spec(tmp_path, """
base: {scenario: step, filter: agnostic, duration: 0.3}
grid: {controller.urdf_path: ["", "/nonexistent/arm.urdf"]}
""")
    proc = _sweep(spec, tmp_path / "out", "--workers", "1", "--keep-bags")
    assert proc.returncode == 1, proc.stderr
    rows = _rows(tmp_path / "out")
    failed = [r for r in rows if r["error"]]
    assert len(rows) == 2 and len(failed) == 1
    assert "/nonexistent/arm.urdf" in failed[0]["error"]
    assert len(list((tmp_path / "out" / "cases").glob("*/step.mcap"))) == 1  # --keep-bags
    again = _sweep(spec, tmp_path / "out", "--workers", "1")
    assert "1 run, 1 already in results.csv, 1 failed" in again.stdout


@pytest.mark.parametrize("text, named", [
    ("grid: {k_maxx: [1.0]}", "k_maxx"),
    ("grid: {ctrl.gamma: [1.0]}", "ctrl"),
    ("base: {scenario: nowhere}", "nowhere"),
    ("grid: {filter.gamma: [-1.0]}", "gamma"),
    ("grid: {sim.not_a_parameter: [1]}", "not_a_parameter"),
    ("grid: {gamma: 5.0}", "grid.gamma"),
    ("grids: {gamma: [5.0]}", "grids"),
])
def test_a_bad_spec_is_refused_before_anything_runs(tmp_path, text, named):
    proc = _sweep(_spec(tmp_path, text), tmp_path / "out", timeout=120)
    assert proc.returncode == 2 and named in proc.stderr, proc.stderr
    assert proc.stderr.count("\n") == 1
    assert not (tmp_path / "out" / "results.csv").exists()


def test_an_empty_grid_runs_the_base_once(tmp_path):
    proc = _sweep(_spec(tmp_path, "base: {scenario: step, duration: 0.3}"), tmp_path / "o",
                  "--workers", "1")
    assert proc.returncode == 0, proc.stderr
    assert len(_rows(tmp_path / "o")) == 1


def test_the_cases_run_on_a_dask_cluster_on_the_loopback(tmp_path):
    """A scheduler and two worker processes on 127.0.0.1 (no dashboard); kecbf sweep
    connects to it and the workers run the cases."""
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, host="127.0.0.1",
                      dashboard_address=None, processes=True) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        worker_pids = {w.pid for w in cluster.workers.values()}
        proc = _sweep(_spec(tmp_path, SPEC), tmp_path / "out", "--scheduler",
                      cluster.scheduler_address)
    assert proc.returncode == 0, proc.stderr
    rows = _rows(tmp_path / "out")
    assert len(rows) == 4 and not any(r["error"] for r in rows)
    assert {int(r["worker"].split(":")[1]) for r in rows} <= worker_pids


def test_an_unreachable_scheduler_is_one_line(tmp_path):
    proc = _sweep(_spec(tmp_path, SPEC), tmp_path / "out", "--scheduler",
                  "tcp://127.0.0.1:9", timeout=120)
    assert proc.returncode == 2 and "tcp://127.0.0.1:9" in proc.stderr, proc.stderr


def test_a_worker_runs_where_the_sweep_runs_and_with_its_environment(tmp_path, monkeypatch):
    """The workers fork from a forkserver started once for this process: each runs its
    cases in the sweep's working directory and environment as they are when the sweep
    runs, not as they were when the forkserver started. Here the controller's URDF is
    ``~/arm.urdf`` (HOME) and the filter's ``arm.urdf`` (the working directory), both
    changed after the start, and the bags go to a relative --out."""
    import shutil

    from kecbf_ros.bringup.sweep import run_sweep, worker_context
    from kecbf_ros.paths import panda_urdf_path

    worker_context()  # started (or already running) before HOME and the directory move
    home, here = tmp_path / "home", tmp_path / "here"
    for folder in (home, here):
        folder.mkdir()
        shutil.copy(panda_urdf_path(), folder / "arm.urdf")
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.chdir(here)
    spec = _spec(tmp_path, "base: {scenario: step, duration: 0.05, set: {controller.urdf_path: "
                           "'~/arm.urdf', filter.urdf_path: arm.urdf}}\n"
                           "grid: {k_max: [0.3, 0.5, 0.7, 0.9, 1.1, 1.3]}\n")
    report = run_sweep(spec, "out", workers=2, keep_bags=True, progress=False)
    rows = _rows(here / "out")
    assert report["failed"] == 0, [r["error"] for r in rows]
    assert len({r["worker"] for r in rows}) == 2  # the forked worker took cases too
    assert len(list((here / "out" / "cases").glob("*/step.mcap"))) == 6


def test_the_forkserver_has_the_stack_imported_before_a_worker_forks(tmp_path):
    """What a worker would otherwise import first (0.65-1.2 s here): the forkserver has
    the compiled kernels, MuJoCo and Pinocchio loaded (its memory map says so)."""
    import time
    from multiprocessing import forkserver

    from kecbf_ros.bringup.sweep import worker_context

    worker_context()
    pid = forkserver._forkserver._forkserver_pid
    libraries = ("_loops.cpython", "_fci_loops", "libmujoco", "pinocchio", "_rclpy_pybind11")
    deadline, maps = time.monotonic() + 60.0, ""
    while time.monotonic() < deadline:  # it imports them once it has started
        maps = Path(f"/proc/{pid}/maps").read_text()
        if all(library in maps for library in libraries):
            break
        time.sleep(0.2)
    assert [library for library in libraries if library not in maps] == []
