"""``kecbf sweep SPEC.yaml --out DIR``: a campaign of runs, one row a case in
``DIR/results.csv``, on parallel processes or a Dask distributed cluster.

SPEC (YAML)::

    base: {scenario: step, filter: agnostic, duration: 2.0, set: {sim.plant: panda}}
    grid: {k_max: [0.5, 1.0], gamma: [5.0, 20.0], sim.command_delay_steps: [0, 2]}
    cases:                      # optional: settings that go together, each crossed with the grid
      - {label: paper, set: {filter.hold_condition: false, filter.rate_limit_condition: false}}
      - {label: defaults}
    table: {rows: [sim.plant], columns: label, value: peak_over_k_max}   # optional: table.md

Keys are ``kecbf run``'s options by their long names (RUN_KEYS) or ``NODE.NAME``
parameters as ``--set`` takes them (``set:`` may group those); the grid is their product.
Every case is checked (options and every node parameter) before any runs. Each case runs in
process (``transport`` inprocess unless a case says dds); a failed case is a row with its
error; re-running skips the cases already in results.csv without one.
"""

import csv
import hashlib
import itertools
import json
import math
import os
import socket
import sys
import time
from dataclasses import dataclass, field, fields
from pathlib import Path

from kecbf_ros.bringup.options import SET_NODES, RunError, RunOptions

RUN_KEYS = ("scenario", "filter", "gamma", "k_max", "solver", "power", "duration",
            "transport", "robot")
METRICS = ("max_kinetic_energy", "max_energy_excess", "time_above_limit_s",
           "max_safety_power", "fraction_active", "peak_over_k_max", "travel_time_s",
           "wall_s", "worker", "error")
SPEC_KEYS = ("base", "grid", "cases", "table")


@dataclass
class Spec:
    base: dict = field(default_factory=dict)
    grid: dict = field(default_factory=dict)
    cases: list = field(default_factory=lambda: [{}])
    table: dict | None = None


def _flat(mapping: dict, where: str) -> dict:
    """``set:`` groups and NODE.NAME keys flattened; every key checked."""
    if not isinstance(mapping, dict):
        raise RunError(f"{where}: a mapping of options and NODE.NAME parameters; got "
                       f"{mapping!r}")
    out = {}
    for key, value in mapping.items():
        if key == "set":
            out.update(_flat(value, f"{where}.set"))
            continue
        if key == "label" and where.startswith("cases"):
            out[key] = str(value)
            continue
        node = key.split(".", 1)[0] if "." in key else None
        if node is None and key not in RUN_KEYS or node is not None and node not in SET_NODES:
            raise RunError(f"{where}: unknown key {key!r}; use one of {list(RUN_KEYS)} or "
                           f"NODE.NAME with NODE one of {list(SET_NODES)}")
        if key not in {f.name for f in fields(RunOptions)} and node is None:
            raise RunError(f"{where}: {key!r} is not an option of this kecbf run")
        out[key] = value
    return out


def load_spec(path) -> Spec:
    """SPEC read and checked: unknown keys are refused with what is allowed."""
    import yaml

    try:
        raw = yaml.safe_load(Path(path).read_text()) or {}
    except OSError as err:
        raise RunError(f"{path}: {err.strerror}") from None
    except yaml.YAMLError as err:
        raise RunError(f"{path}: not YAML: {err}") from None
    if not isinstance(raw, dict) or set(raw) - set(SPEC_KEYS):
        extra = sorted(set(raw) - set(SPEC_KEYS)) if isinstance(raw, dict) else raw
        raise RunError(f"{path}: unknown top-level {extra}; use {list(SPEC_KEYS)}")
    grid = _flat(raw.get("grid") or {}, "grid")
    for key, values in grid.items():
        if not isinstance(values, list) or not values:
            raise RunError(f"grid.{key}: a non-empty list of values; got {values!r}")
    cases = raw.get("cases") or [{}]
    if not isinstance(cases, list):
        raise RunError(f"cases: a list of mappings; got {cases!r}")
    table = raw.get("table")
    if table is not None and (not isinstance(table, dict) or
                              set(table) - {"rows", "columns", "value", "aggregate"}):
        raise RunError("table: {rows: [KEY...], columns: KEY, value: METRIC, aggregate: "
                       f"max|min}}; got {table!r}")
    return Spec(_flat(raw.get("base") or {}, "base"), grid,
                [_flat(c, f"cases[{i}]") for i, c in enumerate(cases)], table)


def expand(spec: Spec) -> list[dict]:
    """Every case: base, then a ``cases`` entry, then a grid point over them."""
    keys = list(spec.grid)
    points = [dict(zip(keys, values, strict=True))
              for values in itertools.product(*(spec.grid[k] for k in keys))]
    return [{**spec.base, **case, **point} for case in spec.cases for point in points]


def case_id(case: dict) -> str:
    return json.dumps(case, sort_keys=True, separators=(",", ":"))


def case_options(case: dict, out: str) -> RunOptions:
    """The run of one case (checked: RunOptions.validate, and every node parameter)."""
    from kecbf_ros.bringup.wiring import node_values

    overrides: dict = {}
    options = {"transport": "inprocess", "progress": False, "plots": False, "out": out}
    for key, value in case.items():
        if key == "label":
            continue
        if "." in key:
            node, name = key.split(".", 1)
            overrides.setdefault(node, {})[name] = value
        else:
            options[key] = value
    opts = RunOptions(overrides=overrides, **options).validate()
    node_values(opts)  # an unknown parameter or a refused value: RunError now
    return opts


def run_case(case: dict, out_dir: str, keep_bags: bool, domain: int | None = None,
             environ: dict | None = None) -> dict:
    """One case (in a worker process): its results row, or its error. ``environ``: the
    sweep's environment, for a worker forked from a forkserver that started before it
    (multiprocessing gives the worker the sweep's working directory, not its
    environment)."""
    import shutil
    import traceback

    from kecbf_ros.environment import set_defaults

    if environ is not None:
        os.environ.clear()
        os.environ.update(environ)
    set_defaults()
    if domain is not None:  # a case over DDS: a domain of its own beside the others
        os.environ["ROS_DOMAIN_ID"] = str(domain)
    digest = hashlib.sha1(case_id(case).encode()).hexdigest()[:12]
    out = Path(out_dir) / "cases" / f"case_{digest}"
    row = {"case": case_id(case), **case,
           "worker": f"{socket.gethostname()}:{os.getpid()}"}
    start = time.monotonic()
    try:
        from kecbf_ros.bringup.run import run_scenario

        opts = case_options(case, str(out))
        summary = run_scenario(opts, analyse=lambda run: _extra(run, opts))
        row.update({k: summary.get(k) for k in METRICS if k in summary})
        row["peak_over_k_max"] = summary["max_kinetic_energy"] / opts.limit \
            if opts.limit > 0 else math.nan
        row["error"] = ""
    except Exception as err:  # noqa: BLE001 - a failed case is a row; the others go on
        last = traceback.extract_tb(err.__traceback__)[-1]
        row["error"] = f"{type(err).__name__}: {err} ({Path(last.filename).name}:" \
                       f"{last.lineno})".replace("\n", " ")
    row["wall_s"] = round(time.monotonic() - start, 3)
    if not keep_bags:
        shutil.rmtree(out, ignore_errors=True)
    return row


def _extra(run, opts: RunOptions) -> dict:
    """The step's travel time: 90 % of the setpoint's move along its axis [s]."""
    if opts.scenario != "step":
        return {}
    from kecbf_ros.bringup.wiring import node_values
    from kecbf_ros.core.impedance import AXES
    from kecbf_ros.offline.analysis import travel_time

    c = node_values(opts)["impedance_controller"]
    return {"travel_time_s": travel_time(run, AXES[c["square_axis"]], c["square_start"],
                                         c["square_step"])}


class Results:
    """DIR/results.csv: the rows so far (read back on a re-run), appended as cases end."""

    def __init__(self, path: Path, columns: list[str]):
        self.path = path
        self.rows: dict[str, dict] = {}
        if path.exists():
            with open(path, newline="") as f:
                for row in csv.DictReader(f):
                    self.rows[row["case"]] = row
        old = list(next(iter(self.rows.values()))) if self.rows else []
        self.columns = old + [c for c in columns if c not in old]

    def done(self, case: dict) -> bool:
        row = self.rows.get(case_id(case))
        return row is not None and not row.get("error")

    def add(self, row: dict) -> None:
        self.rows[row["case"]] = {k: ("" if row.get(k) is None else row.get(k))
                                  for k in self.columns}
        with open(self.path, "w", newline="") as f:  # rewritten: a retried case replaces
            writer = csv.DictWriter(f, fieldnames=self.columns)
            writer.writeheader()
            writer.writerows(self.rows.values())


def _progress(done: int, total: int, started: float, finished_here: int) -> None:
    elapsed = time.monotonic() - started
    left = (total - done) * elapsed / finished_here if finished_here else float("nan")
    bar = "#" * round(30 * done / total) if total else ""
    eta = f"{int(left // 60):02d}:{int(left % 60):02d} left" if math.isfinite(left) else ""
    sys.stderr.write(f"\rkecbf sweep: [{bar:<30}] {done}/{total} cases {eta}   ")
    if done == total:
        sys.stderr.write("\n")
    sys.stderr.flush()


def run_sweep(spec_path, out, workers: int | None = None, scheduler: str | None = None,
              keep_bags: bool = False, progress: bool = True) -> dict:
    """The campaign; returns {cases, ran, skipped, failed, results, figures}."""
    spec = load_spec(spec_path)
    cases = expand(spec)
    out = Path(out)
    for case in cases:  # every case checked before anything runs
        case_options(case, str(out))
    out.mkdir(parents=True, exist_ok=True)
    keys = list(dict.fromkeys(k for case in cases for k in case))
    results = Results(out / "results.csv", ["case", *keys, *METRICS])
    todo = [c for c in cases if not results.done(c)]
    base_domain = int(os.environ.get("ROS_DOMAIN_ID", "0"))
    jobs = [(c, str(out), keep_bags, 1 + (base_domain + i) % 100
             if c.get("transport") == "dds" else None) for i, c in enumerate(todo)]
    started, finished = time.monotonic(), 0
    skipped = len(cases) - len(todo)
    if progress:
        _progress(skipped, len(cases), started, 0)
    for row in _execute(jobs, workers, scheduler):
        results.add(row)
        finished += 1
        if progress:
            _progress(skipped + finished, len(cases), started, finished)
    from kecbf_ros.bringup.sweep_report import write_figures, write_table

    rows = [results.rows[case_id(c)] for c in cases]
    report = {"cases": len(cases), "ran": finished, "skipped": skipped,
              "failed": sum(1 for r in rows if r.get("error")),
              "results": str(results.path), "figures": write_figures(rows, out)}
    if spec.table:
        report["table"] = str(write_table(rows, spec.table, out))
    return report


def _execute(jobs: list, workers: int | None, scheduler: str | None):
    """Each job's row as it ends: on a Dask cluster, or on ``workers`` processes, this one
    among them."""
    if not jobs:
        return
    if scheduler:
        yield from _on_dask(jobs, scheduler)
        return
    workers = workers or os.cpu_count() or 1
    if workers == 1:
        for job in jobs:
            yield run_case(*job)
        return
    yield from _here_and_forked(jobs, workers - 1)


# What a case imports, and the rosbags typestore module its bag's /tf schema comes from
# (0.1 s of dataclasses): the forkserver imports them once, and each worker forked from it
# starts with them.
CASE_MODULES = ("kecbf_ros.bringup.sweep", "kecbf_ros.bringup.run",
                "kecbf_ros.bringup.inprocess", "kecbf_ros.core.impedance",
                "kecbf_ros.core.robot_model", "kecbf_ros.ros.filter_cycle", "sim_bridge.robot",
                "kecbf_ros.bags.recorder", "kecbf_ros.offline.analysis",
                "kecbf_ros.offline.run_summary", "rclpy.serialization",
                "rosbags.typesys.stores.ros2_jazzy")


def worker_context():
    """The start method of the sweep's worker processes: forked from a forkserver that
    imported CASE_MODULES once (started by the first sweep that needs it, then kept for
    this process's later sweeps). A spawned worker would first import the stack itself
    (0.65-1.2 s here, one or two of the bench's 1.5 s cases). Its threads are OpenBLAS's
    (which handles a fork) and LTTng-UST's listeners (idle without a tracing session);
    it never starts DDS."""
    import multiprocessing
    from multiprocessing import forkserver

    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(list(CASE_MODULES))
    forkserver.ensure_running()
    return context


def _here_and_forked(jobs: list, forked: int):
    """The jobs on this process and ``forked`` worker processes, each taking the next job
    as it ends one; each worker has one job at a time, so none waits queued behind a busy
    one while another is idle. A worker runs its jobs in this process's environment as it
    is now."""
    import queue
    import threading
    from collections import deque
    from concurrent.futures import ProcessPoolExecutor

    pending, rows = deque(jobs), queue.SimpleQueue()
    environ = dict(os.environ)

    def feed(pool) -> None:  # one thread a worker process: its next job when it ends one
        try:
            while True:
                try:
                    job = pending.popleft()
                except IndexError:
                    return
                rows.put(pool.submit(run_case, *job, environ).result())
        except BaseException as err:  # noqa: BLE001 - raised again by the caller's thread
            rows.put(err)

    pool = ProcessPoolExecutor(max_workers=forked, mp_context=worker_context())
    feeders = [threading.Thread(target=feed, args=(pool,), daemon=True)
               for _ in range(forked)]
    for t in feeders:
        t.start()
    try:
        done = 0
        while done < len(jobs):
            try:
                job = pending.popleft()
            except IndexError:  # every job taken: the workers' rows still to come
                arrived = [rows.get()]
            else:
                arrived = [run_case(*job)]
            while not rows.empty():
                arrived.append(rows.get())
            for row in arrived:
                if isinstance(row, BaseException):
                    raise row
                done += 1
                yield row
    finally:
        pending.clear()  # a failure or an interrupt here: the feeders take no more
        for t in feeders:
            t.join()
        # every row is in: the worker processes end on their own (their exit, which the
        # sweep need not wait for; the interpreter's exit joins them)
        pool.shutdown(wait=False)


def _on_dask(jobs: list, scheduler: str):
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise RunError("--scheduler needs dask's distributed (make setup installs it)") \
            from None
    try:
        client = Client(scheduler, timeout=5)
    except (OSError, TimeoutError) as err:
        raise RunError(f"--scheduler {scheduler}: no Dask scheduler answers there ({err})") \
            from None
    try:
        futures = [client.submit(run_case, *job, pure=False) for job in jobs]
        for future in as_completed(futures):
            yield future.result()
    finally:
        client.close()
