"""``kecbf bench --long``: the bag tools on long bags. Two bags of the step scenario made in
process (60 s and 300 s by default), and on each every tool that reads a whole bag, each in
a process of its own: its wall time, how many times real time that is, and its peak
resident memory (its VmHWM: the high-water mark of the program's own memory). Then the targets:
memory under ``RSS_LIMIT_MB`` at both lengths and within ``RSS_SPREAD`` of each other,
time linear in the bag (a bag second no dearer in the longer), the report and the refilter
fast enough, and the streamed summary equal to the one of the whole run in memory, the
re-filtered commands to the recorded ones."""

import json
import os
import platform
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

RSS_LIMIT_MB = 300.0
RSS_SPREAD = 0.10  # the longer bag's peak RSS within 10 % of the shorter's
REPORT_SPEED = 20.0  # x real time, at least
REFILTER_SPEED = 1.0
LINEARITY = 0.25  # a bag second of the longer bag at most 25 % dearer than of the shorter

# Each tool as Python on {bag} into {out}: ``kecbf`` with arguments, or a call.
TOOLS = {
    "summary": "import json; from kecbf_ros.offline.run_summary import summarize_bag; "
               "json.dump(summarize_bag('{bag}', 1.0), open('{out}/summary.json', 'w'))",
    "report": ["report", "{bag}", "--out", "{out}/report"],
    "refilter": "import json; from kecbf_ros.offline.refilter import refilter; "
                "json.dump(refilter('{bag}', '{out}/refiltered.mcap', progress=True), "
                "open('{out}/refilter.json', 'w'))",
    "render": ["render", "{bag}", "-o", "{out}/video.mp4", "--fps", "1", "--size", "320x240"],
    "recover": ["recover", "{bag}", "-o", "{out}/recovered.mcap"],
}

# A tool's own peak RSS is its VmHWM at the end: the high-water mark of the memory of the
# program it runs. (wait4's ru_maxrss would not do: Linux carries the parent's RSS at the
# fork over the exec into the child's maximum.)
_MEASURED = """
import sys
code = {code!r}
try:
    if isinstance(code, list):
        from kecbf_ros.cli import main
        status = main(code)
    else:
        exec(code)
        status = 0
finally:
    peak = [line for line in open('/proc/self/status') if line.startswith('VmHWM:')]
    open({rss!r}, 'w').write(peak[0].split()[1] if peak else '0')
sys.exit(status)
"""


def _measured(code, log: Path, rss: Path) -> dict:
    """Run the tool (``code``: kecbf's arguments, or Python) in a process of its own; its
    wall time [s] and peak RSS [MB]."""
    started = time.monotonic()
    with open(log, "w") as f:
        done = subprocess.run([sys.executable, "-c", _MEASURED.format(code=code,
                                                                      rss=str(rss))],
                              stdout=f, stderr=subprocess.STDOUT)
    wall = time.monotonic() - started
    if done.returncode != 0:
        raise RuntimeError(f"the {log.stem} tool exited {done.returncode}: see {log}")
    return {"wall_s": round(wall, 2), "peak_rss_mb": round(int(rss.read_text()) / 1024, 1)}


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
        for name, tool in TOOLS.items():
            code = [a.format(bag=bag, out=folder) for a in tool] if isinstance(tool, list) \
                else tool.format(bag=bag, out=folder)
            row[name] = _measured(code, folder / f"{name}.log", folder / f"{name}.rss")
            row[name]["x_realtime"] = round(seconds / row[name]["wall_s"], 2)
        row["checks"] = _checks(bag, folder)
        rows[f"{seconds:g}s"] = row
    report = {"date": datetime.now(UTC).isoformat(timespec="seconds"),
              "machine": f"{platform.node()} {platform.machine()}, {os.cpu_count()} cores, "
                         f"Python {platform.python_version()}",
              "lengths_s": list(lengths), "tools": rows, "targets": _targets(rows, lengths)}
    (out / "long.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "long.md").write_text(markdown(report))
    return report


def markdown(report: dict) -> str:
    """The report as docs/benchmarks.md shows it: a row per tool, a column per length."""
    lengths = [f"{s:g}s" for s in report["lengths_s"]]
    head = " | ".join(f"{n} bag: time, x real time, peak RSS" for n in lengths)
    lines = [f"`kecbf bench --long` of {report['date']} on {report['machine']}:", "",
             f"| tool | {head} |", "|---|" + "---|" * len(lengths)]
    for tool in TOOLS:
        cells = [f"{report['tools'][n][tool]['wall_s']} s, "
                 f"{report['tools'][n][tool]['x_realtime']} x, "
                 f"{report['tools'][n][tool]['peak_rss_mb']} MB" for n in lengths]
        lines.append(f"| {tool} | " + " | ".join(cells) + " |")
    sizes = ", ".join(f"{n}: {report['tools'][n]['bag_mb']} MB" for n in lengths)
    lines += ["", f"Bags: {sizes}.", "", "| target | met |", "|---|---|"]
    lines += [f"| {name} | {'yes' if met else '**no**'} |"
              for name, met in report["targets"].items()]
    return "\n".join(lines) + "\n"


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
    # speeds on the long bag: on a minute's, the report's start-up (imports, the arm's model,
    # matplotlib: about 2.5 s here) is a third of its time
    judged[f"report at least {REPORT_SPEED:g} x real time ({max(lengths):g} s bag)"] = \
        long["report"]["x_realtime"] >= REPORT_SPEED
    judged[f"refilter at least {REFILTER_SPEED:g} x real time (both bags)"] = \
        min(short["refilter"]["x_realtime"], long["refilter"]["x_realtime"]) >= REFILTER_SPEED
    for row in (short, long):
        judged.setdefault("summary equal to the whole run's in memory", True)
        judged["summary equal to the whole run's in memory"] &= \
            row["checks"]["summary_equal_to_loaded"]
        judged.setdefault("refilter reproduces the recorded commands (0 Nm)", True)
        judged["refilter reproduces the recorded commands (0 Nm)"] &= \
            row["checks"]["refilter_max_abs_diff_Nm"] == 0.0
    return judged
