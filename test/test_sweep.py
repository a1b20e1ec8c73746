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
