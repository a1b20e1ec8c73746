"""The spread of the wall-clock figures that tests still bound (test_peer_crash's gaps and
answered shares), measured as the suite meets them: the tests run N times, with two busy
loops beside them (``--busy 2``, as ``yes > /dev/null`` twice), each run's figures
collected through $KECBF_TEST_FIGURES; prints each figure's mean, sd and mean + 5 sd (for
a bound that must not be crossed) or mean - 5 sd (for a floor).

    .venv/bin/python tools/test_spread.py --runs 6 --busy 2 [--out figures.jsonl]
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _busy(count: int) -> list[subprocess.Popen]:
    return [subprocess.Popen(["yes"], stdout=subprocess.DEVNULL) for _ in range(count)]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=6)
    parser.add_argument("--busy", type=int, default=2, help="busy loops beside the tests")
    parser.add_argument("--tests", default="test/test_peer_crash.py")
    parser.add_argument("--out", default="", help="the JSON lines (default: a temp file)")
    a = parser.parse_args()
    out = Path(a.out or tempfile.mkstemp(suffix=".jsonl")[1])
    env = dict(os.environ, KECBF_TEST_FIGURES=str(out),
               ROS_AUTOMATIC_DISCOVERY_RANGE=os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE",
                                                            "LOCALHOST"))
    loops = _busy(a.busy)
    try:
        for k in range(a.runs):
            proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p",
                                   "no:cacheprovider", a.tests], cwd=REPO, env=env,
                                  capture_output=True, text=True)
            print(f"run {k + 1}/{a.runs}: {proc.stdout.strip().splitlines()[-1]}",
                  flush=True)
    finally:
        for loop in loops:
            loop.kill()
    series: dict[str, list[float]] = {}
    for line in out.read_text().splitlines():
        record = json.loads(line)
        test = record.pop("test")
        for name, value in record.items():
            values = value.items() if isinstance(value, dict) else [("", value)]
            for key, v in values:
                for x in (v if isinstance(v, list) else [v]):
                    series.setdefault(f"{test}.{name}{'.' + key if key else ''}", []).append(x)
    print(f"figures in {out}")
    for name, values in sorted(series.items()):
        mean = statistics.fmean(values)
        sd = statistics.stdev(values) if len(values) > 1 else float("nan")
        print(f"{name:<48} n={len(values):>3} mean={mean:.4f} sd={sd:.4f} "
              f"min={min(values):.4f} max={max(values):.4f} mean+5sd={mean + 5 * sd:.4f} "
              f"mean-5sd={mean - 5 * sd:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
