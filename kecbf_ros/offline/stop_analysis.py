"""The protective stop in a run's bag: when it was asked for, how fast and how far the arm
stopped, how still it stayed, when it was released; and its figure. Read from the filter's
kecbf/status (its ``protective_stop`` field and energy) and the joint states."""

from pathlib import Path

import numpy as np

from kecbf_ros.contract import JOINT_STATES, STATUS, STATUS_FIELDS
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
    watch = StopWatch(run.arm_model())
    watch.add(run.window())  # the run in memory as one window: the bag's reducer
    return watch.result()


def tcp_positions(run) -> tuple[np.ndarray, np.ndarray]:
    """The end effector's position [m] at each joint state, and the states' times [s]."""
    model = run.arm_model()
    return model.ee_positions(run.q), run.joint_t


# [s] of joint states kept behind the newest status, for a stop whose status arrives after
# the states it concerns
_RECENT_S = 2.0


class StopWatch:
    """stop_figures' keys reduced window by window (the same numbers as from the run in
    memory), and the figure's series as envelopes. Held: the joint states of the last
    ``_RECENT_S`` and of the fall itself (from the request until K < 1 % of K(t0)), whatever
    the bag's length."""

    topics = (STATUS, JOINT_STATES)

    def __init__(self, model):
        from kecbf_ros.offline.envelope import Envelope

        self.model = model
        self.keys = dict(stop_requested_s=None, stop_time_s=None, stop_distance_m=None,
                         rest_time_s=None, hold_drift_m=None, released_s=None,
                         stop_energy_J=None)
        self.has_field, self.phase = False, "before"  # before, falling, fallen, at_rest, done
        self.t0 = self.t1 = self.t_rest = None
        self.e0 = float("nan")  # K at the request [J]
        self.recent = np.zeros((0, 0))  # joint states: t, q
        self.fall = np.zeros((0, 0))  # the joint states from t0 on, until t1 is passed
        self.wanted: dict[str, float] = {}  # positions wanted: the first state at or after
        self.found: dict[str, np.ndarray] = {}
        self.last_state = None
        self.energy, self.speed = Envelope(), Envelope()
        self._previous_tcp = None  # (t, p) of the window before's last state

    def held(self) -> int:
        return len(self.recent) + len(self.fall)

    def add(self, w) -> None:
        if len(w.joint):
            self._add_states(w.joint[:, :1 + (w.joint.shape[1] - 1) // 2])
        if not len(w.status):
            return
        t = w.status[:, STATUS_FIELDS.index("stamp_s")]
        energy = w.status[:, STATUS_FIELDS.index("kinetic_energy")]
        flag = w.status[:, STATUS_FIELDS.index("protective_stop")]
        self.energy.add(t, energy)
        self.has_field |= bool((~np.isnan(flag)).any())
        for ti, ki, stopped in zip(t.tolist(), energy.tolist(), (flag == 1.0).tolist(),
                                   strict=True):
            self._status(ti, ki, stopped)
        self._settle(final=False)
        if len(self.recent):  # the recent states: the last _RECENT_S of statuses' (and any
            # a position is still wanted from)
            keep = min([t.max() - _RECENT_S, *self.wanted.values()])
            self.recent = self.recent[self.recent[:, 0] >= keep]

    def _status(self, t: float, energy: float, stopped: bool) -> None:
        keys = self.keys
        if self.phase == "before":
            if stopped:
                self.phase, self.t0 = "falling", t
                keys.update(stop_requested_s=t, stop_energy_J=energy)
                self.e0 = energy
                self.fall = self.recent[self.recent[:, 0] >= t] if len(self.recent) else \
                    self.recent
            return
        if self.phase == "done":
            return
        if not stopped:  # the release
            keys["released_s"] = t
            if self.phase == "at_rest":
                self.wanted["release"] = t
            self.phase = "done"
            return
        if self.phase == "falling" and energy < FALLEN_SHARE * self.e0:
            self.phase, self.t1 = "fallen", t
            keys["stop_time_s"] = t - self.t0
        if self.phase == "fallen" and energy < REST_ENERGY:
            self.phase, self.t_rest = "at_rest", t
            keys["rest_time_s"] = t - self.t0
            self.wanted["rest"] = t

    def _add_states(self, rows: np.ndarray) -> None:
        self.last_state = rows[-1]
        self.recent = np.vstack([self.recent, rows]) if len(self.recent) else rows
        # the fall's states: from t0 until one after t1 is in (then _settle measures them)
        if self.phase == "falling" or (self.t1 is not None
                                       and self.keys["stop_distance_m"] is None):
            self.fall = np.vstack([self.fall, rows]) if len(self.fall) else rows
        p = self.model.ee_positions(rows[:, 1:])
        times = rows[:, 0]
        if self._previous_tcp is not None:
            times, p = np.r_[self._previous_tcp[0], times], np.vstack([self._previous_tcp[1],
                                                                       p])
        if len(times) > 1:
            step = np.diff(times)
            ok = step > 0
            speed = np.linalg.norm(np.diff(p, axis=0), axis=1)[ok] / step[ok]
            self.speed.add(times[1:][ok], speed)
        self._previous_tcp = (times[-1:], p[-1:])

    def _settle(self, final: bool) -> None:
        """The distance once every state of the fall is in, the positions wanted once a
        state at or after their time is (or at the end, the last state)."""
        if self.t1 is not None and self.keys["stop_distance_m"] is None and len(self.fall) \
                and (final or self.fall[-1, 0] > self.t1):
            inside = (self.fall[:, 0] >= self.t0) & (self.fall[:, 0] <= self.t1)
            p = self.model.ee_positions(self.fall[inside, 1:])
            self.keys["stop_distance_m"] = float(np.linalg.norm(np.diff(p, axis=0),
                                                                axis=1).sum()) \
                if len(p) > 1 else 0.0
            self.fall = np.zeros((0, 0))
        for name, when in list(self.wanted.items()):
            after = np.flatnonzero(self.recent[:, 0] >= when) if len(self.recent) else []
            if len(after):
                self.found[name] = self.recent[after[0], 1:]
            elif final and self.last_state is not None:
                self.found[name] = self.last_state[1:]
            else:
                continue
            del self.wanted[name]
        if {"rest", "release"} <= set(self.found) and self.keys["hold_drift_m"] is None:
            rest, release = self.model.ee_positions(np.vstack([self.found["rest"],
                                                               self.found["release"]]))
            self.keys["hold_drift_m"] = float(np.linalg.norm(release - rest))

    def result(self) -> dict:
        self._settle(final=True)
        if not self.has_field:
            return {k: None for k in self.keys}
        if self.t1 is not None and self.keys["stop_distance_m"] is None:
            self.keys["stop_distance_m"] = 0.0  # no state in the fall
        return dict(self.keys)


def plot_stop(watch: StopWatch, gamma: float, out_dir: Path) -> Path:
    """The energy over the stop with its bound K(t0) exp(-gamma (t - t0)), and the TCP's
    speed, from what ``watch`` reduced of the bag (envelopes)."""
    from kecbf_ros.offline.plots import plt

    keys = watch.result()
    t, energy = watch.energy.line()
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
    bottom.plot(*watch.speed.line(), label="TCP speed")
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
