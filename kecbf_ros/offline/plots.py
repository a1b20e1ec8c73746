"""The standard figures of a run (matplotlib, PNG files), drawn from what RunFigures
reduced from its bag window by window: min/max envelopes (offline/envelope.py), so that a
figure of an hour holds as many points as one of ten seconds, and every peak shows."""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from kecbf_ros.contract import (  # noqa: E402
    DIAGNOSTICS,
    GROUND_TRUTH,
    GROUND_TRUTH_FIELDS,
    JOINT_STATES,
    NOMINAL_TORQUE,
    STATUS,
    STATUS_FIELDS,
    TORQUE_COMMAND,
)
from kecbf_ros.offline.envelope import Decimated, Envelope  # noqa: E402
from kecbf_ros.offline.windows import Window  # noqa: E402

_S = {n: STATUS_FIELDS.index(n) for n in ("stamp_s", "kinetic_energy", "k_max",
                                          "safety_power")}
_T = {n: GROUND_TRUTH_FIELDS.index(n) for n in ("stamp_s", "kinetic_energy",
                                                "external_power")}


class RunFigures:
    """What the standard figures draw, reduced window by window (``add``): energies [J],
    powers [W], torques [Nm] as envelopes, the joint positions [rad] decimated (the end
    effector is computed from them when drawn). ``metadata``: the bag's (which arm)."""

    topics = (GROUND_TRUTH, STATUS, NOMINAL_TORQUE, TORQUE_COMMAND, JOINT_STATES,
              DIAGNOSTICS)

    def __init__(self, metadata: dict | None = None):
        self.metadata = metadata or {}
        self.energy, self.estimate = Envelope(), Envelope()
        self.k_max, self.power, self.external = Envelope(), Envelope(), Envelope()
        self.nominal: Envelope | None = None
        self.command: Envelope | None = None
        self.q: Decimated | None = None
        self.first_truth: float | None = None
        self.wall_clock = False
        self.model = None

    def add(self, w: Window) -> None:
        if len(w.truth):
            t = w.truth[:, _T["stamp_s"]]
            if self.first_truth is None:
                self.first_truth = float(t[0])
            self.energy.add(t, w.truth[:, _T["kinetic_energy"]])
            self.external.add(t, w.truth[:, _T["external_power"]])
        if len(w.status):
            t = w.status[:, _S["stamp_s"]]
            self.estimate.add(t, w.status[:, _S["kinetic_energy"]])
            self.k_max.add(t, w.status[:, _S["k_max"]])
            self.power.add(t, w.status[:, _S["safety_power"]])
        for name in ("nominal", "command"):
            rows = getattr(w, name)
            if len(rows):
                if getattr(self, name) is None:
                    setattr(self, name, Envelope(rows.shape[1] - 1))
                getattr(self, name).add(rows[:, 0], rows[:, 1:])
        if len(w.joint):
            dof = (w.joint.shape[1] - 1) // 2
            if self.q is None:
                self.q = Decimated(dof)
            self.q.add(w.joint[:, 0], w.joint[:, 1:1 + dof])
        if w.sim_diagnostics is not None:
            self.wall_clock = w.sim_diagnostics.get("clock") == "wall"

    @property
    def shift(self) -> float:
        """[s] taken from every time: the first state's on the robot's wall clock."""
        return self.first_truth if self.wall_clock and self.first_truth is not None else 0.0

    def dof(self) -> int:
        for series in (self.nominal, self.command):
            if series is not None:
                return series.columns
        return self.q.values.shape[1] if self.q is not None else 7


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_energy(f: RunFigures, k_max: float, path: Path, title: str = "") -> Path:
    fig, ax = plt.subplots(figsize=(8, 3.5))
    if len(f.energy):
        ax.plot(*f.energy.line(shift=f.shift), label="K (plant, MuJoCo)", lw=1)
    if len(f.estimate):
        ax.plot(*f.estimate.line(shift=f.shift), "--", label="K (filter's estimate)",
                alpha=0.8, lw=1)
    if len(f.k_max) and f.k_max.maximum() - f.k_max.minimum() > 0:  # tuned live
        ax.plot(*f.k_max.line(shift=f.shift), "r:", label="K_max in force")
    else:
        ax.axhline(k_max, color="r", ls=":", label=f"K_max = {k_max:g} J")
    ax.set(xlabel="time [s]", ylabel="kinetic energy [J]", title=title or "kinetic energy")
    ax.legend(loc="upper right")
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_power(f: RunFigures, path: Path, title: str = "") -> Path:
    fig, ax = plt.subplots(figsize=(8, 3.5))
    if len(f.power):
        ax.plot(*f.power.line(shift=f.shift), label="safety filter power dq.(u - u_nom)",
                lw=1)
    if len(f.external):
        ax.plot(*f.external.line(shift=f.shift), label="external power (true)", alpha=0.7,
                lw=1)
    ax.set(xlabel="time [s]", ylabel="power [W]", title=title or "power")
    ax.legend(loc="lower right")
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_torques(f: RunFigures, path: Path, title: str = "") -> Path:
    dof = f.dof()
    fig, axes = plt.subplots(dof, 1, figsize=(8, 10 * dof / 7), sharex=True)
    for j, ax in enumerate(axes):
        if f.nominal is not None:
            ax.plot(*f.nominal.line(j, f.shift), label="u_nom", lw=1)
        if f.command is not None:
            ax.plot(*f.command.line(j, f.shift), "--", label="u (filtered)", lw=1)
        ax.set_ylabel(f"j{j + 1} [Nm]")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right")
    axes[0].set_title(title or "nominal vs filtered torque")
    axes[-1].set_xlabel("time [s]")
    return _save(fig, path)


def plot_ee(f: RunFigures, path: Path, title: str = "") -> Path:
    from kecbf_ros.offline.analysis import arm_model_of

    fig, ax = plt.subplots(figsize=(8, 3.5))
    if f.q is not None and len(f.q.t):
        model = f.model or arm_model_of(f.metadata)
        p = model.ee_positions(f.q.values)
        for i, axis in enumerate("xyz"):
            ax.plot(f.q.t - f.shift, p[:, i], label=axis)
    ax.set(xlabel="time [s]", ylabel="end-effector position [m]",
           title=title or "end-effector trajectory (base frame)")
    ax.legend()
    ax.grid(alpha=0.3)
    return _save(fig, path)


def figures_of(run) -> RunFigures:
    """The figures' data of a run in memory (RunData): the whole run as one window."""
    figures = RunFigures(run.metadata)
    figures.model = run.arm_model()
    figures.add(run.window())
    return figures


def plot_run(f: RunFigures, k_max: float, out_dir: Path, title: str = "") -> list[Path]:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return [
        plot_energy(f, k_max, out_dir / "kinetic_energy.png", title),
        plot_power(f, out_dir / "power.png", title),
        plot_torques(f, out_dir / "torques.png", title),
        plot_ee(f, out_dir / "ee_trajectory.png", title),
    ]


__all__ = ["RunFigures", "figures_of", "plot_run", "plt"]
