"""``kecbf report``: the standard figures of a run from its bag alone, and CSV tables."""

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np

from kecbf_ros.bags.bagfile import BagReader
from kecbf_ros.contract import ROWS_LABEL, STATUS, labelled_rows
from kecbf_ros.offline.plots import RunFigures, plot_run
from kecbf_ros.offline.run_summary import reduce_bag


def _fields(msg) -> list[str] | None:
    """The field names of an rclpy message or of a rosbags one (a dataclass); None else."""
    if hasattr(msg, "get_fields_and_field_types"):
        return list(msg.get_fields_and_field_types())
    if dataclasses.is_dataclass(msg):
        return [f.name for f in dataclasses.fields(msg) if not f.name.startswith("__")]
    return None


def _flatten(msg, prefix: str = "") -> dict:
    """Message fields as columns: nested fields joined by '.', arrays as '.0', '.1', ..."""
    out = {}
    for name in _fields(msg):
        value = getattr(msg, name)
        key = f"{prefix}{name}"
        if _fields(value) is not None:
            out.update(_flatten(value, key + "."))
        elif isinstance(value, str | bytes | int | float | bool):
            out[key] = value
        else:
            items = list(value)
            if items and _fields(items[0]) is not None:
                for i, item in enumerate(items):
                    out.update(_flatten(item, f"{key}.{i}."))
            else:
                for i, item in enumerate(items):
                    out[f"{key}.{i}"] = item
    return out


def _csv_rows(msg) -> list[dict]:
    """A message's CSV rows: one, or one per row of a labelled array holding several (a
    realtime run's kecbf/status, sim/ground_truth), each as a one-row message would be."""
    flat = _flatten(msg)
    layout = getattr(msg, "layout", None)
    if layout is None or len(layout.dim) < 2 or layout.dim[1].label != ROWS_LABEL:
        return [flat]
    base = {k: v for k, v in flat.items()
            if not k.startswith(("data.", "layout.dim.1."))}
    return [{**base, **{f"data.{i}": x for i, x in enumerate(row)}}
            for row in labelled_rows(msg)]


def export_csv(bag, out_dir: Path, progress=None) -> list[Path]:
    """One CSV per topic: log_time_ns, then the flattened fields (a row per labelled row),
    written as the bag is read: each topic's rows go to a temporary file as they come,
    and its CSV is written from there once its columns are all known (a field sequence
    may grow), so memory does not grow with the bag. ``progress(messages)``: as it goes."""
    import pickle
    import tempfile

    reader = BagReader(bag)
    columns: dict[str, dict[str, None]] = {}
    with tempfile.TemporaryDirectory(prefix="kecbf_csv_") as scratch:
        spools = {}
        try:
            for n, m in enumerate(reader.messages(sorted(reader.topics()))):
                if m.topic not in spools:
                    spools[m.topic] = open(Path(scratch) / f"{len(spools)}.pickle", "wb")  # noqa: SIM115
                    columns[m.topic] = {"log_time_ns": None}
                for row in _csv_rows(m.decode()):
                    columns[m.topic].update(dict.fromkeys(row))
                    pickle.dump((m.log_time_ns, row), spools[m.topic])
                if progress is not None and n % 4096 == 4095:
                    progress(n + 1)
        finally:
            for spool in spools.values():
                spool.close()
        paths = []
        for index, topic in sorted(enumerate(spools), key=lambda item: item[1]):
            path = out_dir / (topic.strip("/").replace("/", "__") + ".csv")
            with open(Path(scratch) / f"{index}.pickle", "rb") as spool, \
                    open(path, "w", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=list(columns[topic]))
                writer.writeheader()
                while True:
                    try:
                        log_time, row = pickle.load(spool)
                    except EOFError:
                        break
                    writer.writerow({"log_time_ns": log_time, **row})
            paths.append(path)
    return paths


class StatusCounts:
    """How many commands of each status kecbf/status holds, reduced window by window, and
    the first status's K_max [J] (the run's start value)."""

    topics = (STATUS,)

    def __init__(self):
        self.codes: dict[float, int] = {}
        self.unrecorded = 0
        self.first_k_max: float | None = None

    def add(self, w) -> None:
        if not len(w.status):
            return
        from kecbf_ros.contract import STATUS_FIELDS

        if self.first_k_max is None:
            self.first_k_max = float(w.status[0, STATUS_FIELDS.index("k_max")])
        codes = w.status[:, STATUS_FIELDS.index("status")]
        self.unrecorded += int(np.count_nonzero(np.isnan(codes)))
        values, counts = np.unique(codes[~np.isnan(codes)], return_counts=True)
        for value, count in zip(values.tolist(), counts.tolist(), strict=True):
            self.codes[value] = self.codes.get(value, 0) + count

    def by_name(self) -> dict[str, int]:
        """By name (a code the bag predates: 'unrecorded'; one this version does not know:
        'unknown'), in the order of FilterStatus."""
        from kecbf_ros.core.result import FilterStatus

        counts: dict[str, int] = {}
        for code, count in self.codes.items():
            member = FilterStatus.from_code(code)
            name = member.value if member is not None else "unknown"
            counts[name] = counts.get(name, 0) + count
        if self.unrecorded:
            counts["unrecorded"] = self.unrecorded
        order = [s.value for s in FilterStatus] + ["unknown", "unrecorded"]
        return {name: counts[name] for name in order if name in counts}


def status_counts(run) -> dict[str, int]:
    """StatusCounts of a run in memory (RunData)."""
    counts = StatusCounts()
    counts.add(run.window())
    return counts.by_name()


def report(bag, out_dir: Path | None = None, csv: bool = False,
           progress: bool = False) -> list[Path]:
    """The standard figures and status_counts.json of ``bag`` in ``out_dir`` (default:
    beside it), and its topics as CSV tables with ``csv``; the bag read as it goes, in
    memory that does not grow with it. ``progress``: a progress bar on stderr."""
    from kecbf_ros.offline.progress import Progress

    bag = Path(bag)
    out_dir = Path(out_dir) if out_dir else bag.parent / f"{bag.stem}_report"
    out_dir.mkdir(parents=True, exist_ok=True)
    reader = BagReader(bag)
    figures, counts = RunFigures(reader.metadata()), StatusCounts()
    bar = Progress("kecbf report", reader.message_count(), enabled=progress)
    reduce_bag(reader, [figures, counts], progress=bar.update)
    bar.done()
    if reader.cut:  # read up to its last whole chunk: say so
        import sys

        print(f"kecbf report: {reader.cut}", file=sys.stderr, flush=True)
    if counts.first_k_max is not None:  # the start value; the plots follow the limit in force
        k_max = counts.first_k_max
    else:
        k_max = float(reader.metadata_values("kecbf_run").get("k_max", float("nan")))
    paths = plot_run(figures, k_max, out_dir, title=bag.stem)
    path = out_dir / "status_counts.json"
    path.write_text(json.dumps(counts.by_name(), indent=2) + "\n")
    paths.append(path)
    if csv:
        bar = Progress("kecbf report --csv", reader.message_count(), enabled=progress)
        paths += export_csv(bag, out_dir, progress=bar.update)
        bar.done()
    return paths
