"""The protective stop in a run's bag: when it was asked for, how fast and how far the arm
stopped, how still it stayed, when it was released; and its figure. Read from the filter's
kecbf/status (its ``protective_stop`` field and energy) and the joint states."""

from pathlib import Path

import numpy as np

from kecbf_ros.ros.protective_stop import REST_ENERGY

# The energy counts as fallen once under this share of its value at the request.
FALLEN_SHARE = 0.01


def stop_figures(run) -> dict:
    """summary.json's protective-stop keys [s, m]: ``stop_requested_s`` (the first command
    under the stop), ``stop_time_s`` (from there until K < 1 % of K at the request),
    ``stop_distance_m`` (the TCP's path in that time), ``rest_time_s`` (from the request
    until at rest: K under the standstill watch's 1e-4 J), ``hold_drift_m`` (the TCP's
    displacement from then until the release: the hold), ``released_s``; None where the
    run has no stop (or the bag predates the field)."""
    keys = dict(stop_requested_s=None, stop_time_s=None, stop_distance_m=None,
                rest_time_s=None, hold_drift_m=None, released_s=None, stop_energy_J=None)
    if not len(run.status) or np.all(np.isnan(run.status_field("protective_stop"))):
        return keys
    stopped = run.status_field("protective_stop") == 1.0
    if not stopped.any():
        return keys
    t, energy = run.status_field("stamp_s"), run.status_field("kinetic_energy")
    i0 = int(np.argmax(stopped))
    keys.update(stop_requested_s=float(t[i0]), stop_energy_J=float(energy[i0]))
    after = np.flatnonzero(~stopped[i0:])
    i_release = i0 + int(after[0]) if len(after) else None
    if i_release is not None:
        keys["released_s"] = float(t[i_release])
    end = i_release if i_release is not None else len(t)
    fallen = np.flatnonzero(energy[i0:end] < FALLEN_SHARE * energy[i0])
    if not len(fallen):
        return keys
    i1 = i0 + int(fallen[0])
    keys["stop_time_s"] = float(t[i1] - t[i0])
    positions, times = tcp_positions(run)
    keys["stop_distance_m"] = path_length(positions, times, t[i0], t[i1])
    rest = np.flatnonzero(energy[i1:end] < REST_ENERGY)
    if not len(rest):
        return keys
    i_rest = i1 + int(rest[0])
    keys["rest_time_s"] = float(t[i_rest] - t[i0])
    if i_release is not None:
        keys["hold_drift_m"] = float(np.linalg.norm(_at(positions, times, t[i_release]) -
                                                    _at(positions, times, t[i_rest])))
    return keys


def tcp_positions(run) -> tuple[np.ndarray, np.ndarray]:
    """The end effector's position [m] at each joint state, and the states' times [s]."""
    model = run.arm_model()
    return model.ee_positions(run.q), run.joint_t


def path_length(positions: np.ndarray, times: np.ndarray, start: float, end: float) -> float:
    """The length of the path [m] the positions trace from ``start`` to ``end`` [s]."""
    inside = (times >= start) & (times <= end)
    p = positions[inside]
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def _at(positions, times, when: float) -> np.ndarray:
    return positions[min(int(np.searchsorted(times, when)), len(times) - 1)]


def plot_stop(run, gamma: float, out_dir: Path) -> Path:
    """The energy over the stop with its bound K(t0) exp(-gamma (t - t0)), and the TCP's
    speed."""
    from kecbf_ros.offline.plots import plt

    keys = stop_figures(run)
    t, energy = run.status_field("stamp_s"), run.status_field("kinetic_energy")
    positions, times = tcp_positions(run)
    speed = np.linalg.norm(np.gradient(positions, times, axis=0), axis=1)
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    top.plot(t, energy, label="K (filter's model)")
    if keys["stop_requested_s"] is not None:
        t0, k0 = keys["stop_requested_s"], keys["stop_energy_J"]
        span = t >= t0
        top.plot(t[span], k0 * np.exp(-gamma * (t[span] - t0)), "r--",
                 label=f"K(t0) exp(-gamma (t - t0)), gamma {gamma:g} 1/s")
        for ax in (top, bottom):
            ax.axvline(t0, color="k", ls=":", lw=1)
            if keys["released_s"] is not None:
                ax.axvline(keys["released_s"], color="g", ls=":", lw=1)
    top.set(ylabel="kinetic energy [J]", yscale="log", ylim=(1e-7, None),
            title=f"protective stop: {_describe(keys)}")
    top.axhline(REST_ENERGY, color="grey", lw=0.8, ls="--", label="at rest (1e-4 J)")
    bottom.plot(times, speed, label="TCP speed")
    bottom.set(ylabel="speed [m/s]", xlabel="time [s]")
    for ax in (top, bottom):
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    path = Path(out_dir) / "protective_stop.png"
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _describe(keys: dict) -> str:
    if keys["stop_time_s"] is None:
        return "no stop in this run" if keys["stop_requested_s"] is None else \
            "the energy never fell under 1 % of its value at the request"
    text = f"{keys['stop_time_s'] * 1e3:.0f} ms, {keys['stop_distance_m'] * 1e3:.1f} mm"
    if keys["hold_drift_m"] is not None:
        text += f"; drift over the hold {keys['hold_drift_m'] * 1e3:.2f} mm"
    return text
