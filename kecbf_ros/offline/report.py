"""``kecbf report``: the standard figures of a run from its bag alone, and CSV tables."""

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np

from kecbf_ros.bags.bagfile import BagReader
from kecbf_ros.contract import ROWS_LABEL, labelled_rows
from kecbf_ros.offline.analysis import load_run
from kecbf_ros.offline.plots import plot_run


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


def export_csv(bag, out_dir: Path) -> list[Path]:
    """One CSV per topic: log_time_ns, then the flattened fields (a row per labelled row)."""
    reader = BagReader(bag)
    paths = []
    for topic in sorted(reader.topics()):
        rows = [{"log_time_ns": m.log_time_ns, **row}
                for m in reader.messages([topic]) for row in _csv_rows(m.decode())]
        if not rows:
            continue
        columns = list(dict.fromkeys(k for row in rows for k in row))
        path = out_dir / (topic.strip("/").replace("/", "__") + ".csv")
        with open(path, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=columns)
            writer.writeheader()
            writer.writerows(rows)
        paths.append(path)
    return paths


def status_counts(run) -> dict[str, int]:
    """How many commands of each status the bag's kecbf/status holds, by name (a code the
    bag predates: 'unrecorded'; one this version does not know: 'unknown')."""
    from kecbf_ros.core.result import FilterStatus

    counts: dict[str, int] = {}
    codes = run.status_field("status") if len(run.status) else []
    for code in codes:
        if np.isnan(code):
            name = "unrecorded"
        else:
            member = FilterStatus.from_code(code)
            name = member.value if member is not None else "unknown"
        counts[name] = counts.get(name, 0) + 1
    order = [s.value for s in FilterStatus] + ["unknown", "unrecorded"]
    return {name: counts[name] for name in order if name in counts}


def report(bag, out_dir: Path | None = None, csv: bool = False) -> list[Path]:
    bag = Path(bag)
    out_dir = Path(out_dir) if out_dir else bag.parent / f"{bag.stem}_report"
    out_dir.mkdir(parents=True, exist_ok=True)
    run = load_run(bag)
    if len(run.status):  # the start value; the plots follow the limit in force
        k_max = float(run.status_field("k_max")[0])
    else:
        k_max = float(run.metadata_value("kecbf_run", "k_max", float("nan")))
    paths = plot_run(run, k_max, out_dir, title=bag.stem)
    counts = out_dir / "status_counts.json"
    counts.write_text(json.dumps(status_counts(run), indent=2) + "\n")
    paths.append(counts)
    if csv:
        paths += export_csv(bag, out_dir)
    return paths
