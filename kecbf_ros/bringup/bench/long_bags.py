"""``kecbf bench --long``: the bag tools on long bags. Two bags of the step scenario made in
process (60 s and 300 s by default), and on each every tool that reads a whole bag, each in
a process of its own: its wall time, how many times real time that is, and its peak
resident memory (the kernel's maximum RSS of that process, from wait4). Then the targets:
memory under ``RSS_LIMIT_MB`` at both lengths and within ``RSS_SPREAD`` of each other,
time linear in the bag (a bag second no dearer in the longer), the report and the refilter
fast enough, and the streamed summary equal to the one of the whole run in memory, the
re-filtered commands to the recorded ones."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

RSS_LIMIT_MB = 300.0
RSS_SPREAD = 0.10  # the longer bag's peak RSS within 10 % of the shorter's
REPORT_SPEED = 20.0  # x real time, at least
REFILTER_SPEED = 1.0
LINEARITY = 0.25  # a bag second of the longer bag at most 25 % dearer than of the shorter

# Each tool as a command on {bag} into {out}.
TOOLS = {
    "summary": [sys.executable, "-c",
                "import json, sys; from kecbf_ros.offline.run_summary import summarize_bag;"
                "json.dump(summarize_bag(sys.argv[1], 1.0), open(sys.argv[2], 'w'))",
                "{bag}", "{out}/summary.json"],
    "report": [sys.executable, "-m", "kecbf_ros.cli", "report", "{bag}", "--out",
               "{out}/report"],
    "refilter": [sys.executable, "-c",
                 "import json, sys; from kecbf_ros.offline.refilter import refilter;"
                 "json.dump(refilter(sys.argv[1], sys.argv[2]), open(sys.argv[3], 'w'))",
                 "{bag}", "{out}/refiltered.mcap", "{out}/refilter.json"],
    "render": [sys.executable, "-m", "kecbf_ros.cli", "render", "{bag}", "-o",
               "{out}/video.mp4", "--fps", "1", "--size", "320x240"],
    "recover": [sys.executable, "-m", "kecbf_ros.cli", "recover", "{bag}", "-o",
                "{out}/recovered.mcap"],
}


def _measured(argv: list[str], log: Path) -> dict:
    """Run ``argv``; its wall time [s] and peak RSS [MB] (wait4's ru_maxrss, in KB)."""
    started = time.monotonic()
    with open(log, "w") as f:
        proc = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(proc.pid, 0)
    wall = time.monotonic() - started
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} exited {proc.returncode}: see {log}")
    return {"wall_s": round(wall, 2), "peak_rss_mb": round(usage.ru_maxrss / 1024, 1)}


def _bag(out: Path, seconds: float) -> Path:
    folder = out / f"step_{seconds:g}s"
    bag = folder / "step.mcap"
    if not bag.is_file():
        subprocess.run([sys.executable, "-m", "kecbf_ros.cli", "run", "--scenario", "step",
                        "--transport", "inprocess", "--duration", f"{seconds:g}",
                        "--no-plots", "--out", str(folder)], check=True,
                       stdout=subprocess.DEVNULL)
    return bag


def _checks(bag: Path, out: Path) -> dict:
    """The streamed summary against the whole run's in memory, the replay against the
    recording."""
    from kecbf_ros.offline.analysis import load_run, summarize

    streamed = json.loads((out / "summary.json").read_text())
    loaded = summarize(load_run(bag), 1.0)
    refiltered = json.loads((out / "refilter.json").read_text())
    return {"summary_equal_to_loaded": json.dumps(streamed) == json.dumps(loaded),
            "refilter_max_abs_diff_Nm": refiltered["max_abs_diff_to_recorded_Nm"],
            "refilter_commands": refiltered["commands"]}


def long_bags(out: Path, lengths: tuple[float, ...] = (60.0, 300.0)) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    rows = {}
    for seconds in lengths:
        bag = _bag(out, seconds)
        folder = out / f"tools_{seconds:g}s"
        folder.mkdir(exist_ok=True)
        row = {"bag_mb": round(bag.stat().st_size / 2**20, 1)}
        for name, argv in TOOLS.items():
            command = [a.format(bag=bag, out=folder) for a in argv]
            row[name] = _measured(command, folder / f"{name}.log")
            row[name]["x_realtime"] = round(seconds / row[name]["wall_s"], 2)
        row["checks"] = _checks(bag, folder)
        rows[f"{seconds:g}s"] = row
    report = {"lengths_s": list(lengths), "tools": rows, "targets": _targets(rows, lengths)}
    (out / "long.json").write_text(json.dumps(report, indent=2) + "\n")
    return report


def _targets(rows: dict, lengths) -> dict:
    short, long = (rows[f"{s:g}s"] for s in (min(lengths), max(lengths)))
    ratio = max(lengths) / min(lengths)
    judged = {}
    for name in TOOLS:
        a, b = short[name], long[name]
        judged[f"{name}: peak RSS under {RSS_LIMIT_MB:g} MB at both lengths"] = \
            max(a["peak_rss_mb"], b["peak_rss_mb"]) < RSS_LIMIT_MB
        judged[f"{name}: peak RSS within {RSS_SPREAD:.0%} across lengths"] = \
            b["peak_rss_mb"] <= a["peak_rss_mb"] * (1 + RSS_SPREAD)
        # linear: a bag second costs no more in the longer bag (start-up costs aside)
        judged[f"{name}: time linear in the bag (a bag second at most {LINEARITY:.0%} "
               "dearer in the longer)"] = b["wall_s"] / (a["wall_s"] * ratio) <= 1 + LINEARITY
    for row in (short, long):
        judged.setdefault(f"report at least {REPORT_SPEED:g} x real time", True)
        judged[f"report at least {REPORT_SPEED:g} x real time"] &= \
            row["report"]["x_realtime"] >= REPORT_SPEED
        judged.setdefault(f"refilter at least {REFILTER_SPEED:g} x real time", True)
        judged[f"refilter at least {REFILTER_SPEED:g} x real time"] &= \
            row["refilter"]["x_realtime"] >= REFILTER_SPEED
        judged.setdefault("summary equal to the whole run's in memory", True)
        judged["summary equal to the whole run's in memory"] &= \
            row["checks"]["summary_equal_to_loaded"]
        judged.setdefault("refilter reproduces the recorded commands (0 Nm)", True)
        judged["refilter reproduces the recorded commands (0 Nm)"] &= \
            row["checks"]["refilter_max_abs_diff_Nm"] == 0.0
    return judged
