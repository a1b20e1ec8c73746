"""``kecbf experiments --robots``: the step scenario on every arm of config/robots/, without
the filter and with it (gamma 10 1/s, K_max 1 J), in process; robot_steps.png (the kinetic
energy of each) and robots.md (the peaks) from those runs."""

import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from kecbf_ros.bringup.options import RunOptions  # noqa: E402
from kecbf_ros.bringup.run import run_scenario  # noqa: E402
from kecbf_ros.bringup.scenarios import SCENARIOS  # noqa: E402
from kecbf_ros.offline.analysis import load_run  # noqa: E402
from kecbf_ros.robots import robot, robot_names  # noqa: E402

GAMMA = 10.0  # [1/s]


def _step(out: Path, name: str, filter_: str, duration: float | None) -> dict:
    plant = "panda" if name == "panda" else "ideal"
    opts = RunOptions(out=str(out / f"{name}_{filter_}"), progress=False, scenario="step",
                      filter=filter_, gamma=GAMMA, robot=name, transport="inprocess",
                      duration=duration, plots=False, overrides={"sim": {"plant": plant}})
    start = time.monotonic()
    summary = run_scenario(opts)
    print(f"  {name:<7} filter {filter_:<8} max K {summary['max_kinetic_energy']:6.3f} J "
          f"({time.monotonic() - start:.0f} s)", flush=True)
    return summary


def robot_steps(out: Path, duration: float | None = None, robots: list[str] | None = None
                ) -> int:
    """The step on each robot (``duration`` [s] of sim time; default the scenario's)."""
    out.mkdir(parents=True, exist_ok=True)
    names = robots or robot_names()
    k_max = SCENARIOS["step"].k_max
    print(f"kecbf experiments --robots: the step on {', '.join(names)}, without the filter "
          f"and with it (gamma {GAMMA:g} 1/s, K_max {k_max:g} J), in process", flush=True)
    fig, axes = plt.subplots(len(names), 1, figsize=(9, 2.6 * len(names)), sharex=True,
                             squeeze=False)
    rows = ["| robot | joints | plant | step | max K, no filter [J] | max K, filter [J] |",
            "|---|---|---|---|---|---|"]
    for ax, name in zip(axes[:, 0], names, strict=True):
        arm = robot(name)
        peaks = []
        for filter_ in ("none", "agnostic"):
            summary = _step(out, name, filter_, duration)
            run = load_run(summary["bag"])
            ax.plot(run.truth_field("stamp_s"), run.truth_field("kinetic_energy"),
                    label="no filter" if filter_ == "none" else f"filter, gamma {GAMMA:g}")
            peaks.append(summary["max_kinetic_energy"])
        ax.axhline(k_max, color="r", ls=":", label=f"K_max = {k_max:g} J")
        ax.set(ylabel="K [J]", title=f"{name}: {arm.step_size * 100:.0f} cm step along "
                                      f"{arm.step_axis}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
        plant = "panda" if name == "panda" else "ideal"
        rows.append(f"| {name} | {arm.dof} | {plant} | {arm.step_size * 100:.0f} cm "
                    f"{arm.step_axis} | {peaks[0]:.3f} | {peaks[1]:.3f} |")
    axes[-1, 0].set_xlabel("time [s]")
    fig.tight_layout()
    fig.savefig(out / "robot_steps.png", dpi=110)
    plt.close(fig)
    (out / "robots.md").write_text("\n".join(rows) + "\n")
    print("\n".join(rows))
    print(f"kecbf experiments --robots: wrote {out / 'robot_steps.png'}, {out / 'robots.md'}")
    return 0
