"""The standard figures of a run (matplotlib, PNG files)."""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from kecbf_ros.offline.analysis import RunData  # noqa: E402


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_energy(run: RunData, k_max: float, path: Path, title: str = "") -> Path:
    fig, ax = plt.subplots(figsize=(8, 3.5))
    if len(run.truth):
        ax.plot(run.truth_field("stamp_s"), run.truth_field("kinetic_energy"),
                label="K (plant, MuJoCo)")
    if len(run.status):
        ax.plot(run.status_field("stamp_s"), run.status_field("kinetic_energy"), "--",
                label="K (filter's estimate)", alpha=0.8)
    if len(run.status) and np.ptp(run.status_field("k_max")) > 0:  # tuned live: as in force
        ax.step(run.status_field("stamp_s"), run.status_field("k_max"), "r:", where="post",
                label="K_max in force")
    else:
        ax.axhline(k_max, color="r", ls=":", label=f"K_max = {k_max:g} J")
    ax.set(xlabel="time [s]", ylabel="kinetic energy [J]", title=title or "kinetic energy")
    ax.legend(loc="upper right")
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_power(run: RunData, path: Path, title: str = "") -> Path:
    fig, ax = plt.subplots(figsize=(8, 3.5))
    if len(run.status):
        ax.plot(run.status_field("stamp_s"), run.status_field("safety_power"),
                label="safety filter power dq.(u - u_nom)")
    if len(run.truth):
        ax.plot(run.truth_field("stamp_s"), run.truth_field("external_power"),
                label="external power (true)", alpha=0.7)
    ax.set(xlabel="time [s]", ylabel="power [W]", title=title or "power")
    ax.legend(loc="lower right")
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_torques(run: RunData, path: Path, title: str = "") -> Path:
    dof = run.q.shape[1]
    fig, axes = plt.subplots(dof, 1, figsize=(8, 10 * dof / 7), sharex=True)
    for j, ax in enumerate(axes):
        if len(run.nominal):
            ax.plot(run.nominal_t, run.nominal[:, j], label="u_nom")
        if len(run.command):
            ax.plot(run.command_t, run.command[:, j], "--", label="u (filtered)")
        ax.set_ylabel(f"j{j + 1} [Nm]")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right")
    axes[0].set_title(title or "nominal vs filtered torque")
    axes[-1].set_xlabel("time [s]")
    return _save(fig, path)


def plot_ee(run: RunData, path: Path, title: str = "") -> Path:
    fig, ax = plt.subplots(figsize=(8, 3.5))
    p = run.arm_model().ee_positions(run.q)
    for i, axis in enumerate("xyz"):
        if len(p):
            ax.plot(run.joint_t, p[:, i], label=axis)
    ax.set(xlabel="time [s]", ylabel="end-effector position [m]",
           title=title or "end-effector trajectory (base frame)")
    ax.legend()
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_run(run: RunData, k_max: float, out_dir: Path, title: str = "") -> list[Path]:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return [
        plot_energy(run, k_max, out_dir / "kinetic_energy.png", title),
        plot_power(run, out_dir / "power.png", title),
        plot_torques(run, out_dir / "torques.png", title),
        plot_ee(run, out_dir / "ee_trajectory.png", title),
    ]
