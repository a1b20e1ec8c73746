"""Loads the world applies to the end effector in the paper's experiments.

Each model writes a wrench (f [N], t [Nm]; base frame, at the end-effector point) into
``sim.loads.scenario`` (modelled: the external wrench estimate sees it, like a real FCI
would) or ``sim.loads.unmodelled`` (experiment 4's power input). The estimate sees all
loads; "unmodelled" only means it is the disturbance whose power Theorem 2 is about.
"""

import numpy as np


class Disturbance:
    """Base: ``reset`` at sim reset, ``apply`` before every step."""

    def reset(self, sim) -> None:  # noqa: B027 - optional hook
        pass

    def apply(self, sim) -> None:
        raise NotImplementedError


class StringHold(Disturbance):
    """Experiment 2: a string from the floor holds the end effector at its start height
    and is cut at ``release_time`` [s]. It only pulls: force -k (z - z0) - d vz along z
    while the end effector is above z0 and the string is not cut (k [N/m], d [N s/m])."""

    def __init__(self, release_time: float, stiffness: float = 20000.0, damping: float = 200.0):
        self.release_time, self.stiffness, self.damping = release_time, stiffness, damping
        self.anchor_z = 0.0

    def reset(self, sim) -> None:
        self.anchor_z = float(sim.ee_position()[2])

    def apply(self, sim) -> None:
        force = np.zeros(6)
        if sim.time < self.release_time:
            stretch = float(sim.ee_position()[2]) - self.anchor_z
            if stretch > 0.0:
                pull = -self.stiffness * stretch - self.damping * float(sim.ee_velocity()[2])
                force[2] = min(pull, 0.0)
        sim.loads.scenario = force


class PushProfile(Disturbance):
    """Experiment 3: an operator's push, a half-sine force of ``peak`` [N] (vector, base
    frame) from ``start`` [s] for ``duration`` [s]."""

    def __init__(self, start: float, duration: float, peak):
        self.start, self.duration = start, duration
        self.peak = np.asarray(peak, dtype=float)

    def apply(self, sim) -> None:
        force = np.zeros(6)
        t = sim.time - self.start
        if 0.0 <= t <= self.duration:
            force[:3] = self.peak * np.sin(np.pi * t / self.duration)
        sim.loads.scenario = force


class PowerInjection(Disturbance):
    """Experiment 4: after an initial push (``push`` [N] along y for ``push_duration`` [s])
    the world injects a constant power ``power`` [W].

    The force is applied along the end-effector velocity v, F = P v / |v|^2, so the inflow
    F . v is exactly P whatever the direction of motion (a force along y regulated as
    P / v_y would blow up whenever v_y crosses zero). Below ``min_speed`` [m/s] |v| is
    taken as min_speed (the inflow is then below P), and |F| is capped at ``max_force``.
    """

    def __init__(self, power: float, push: float = 8.0, push_duration: float = 0.15,
                 min_speed: float = 0.005, max_force: float = 60.0):
        self.power, self.push, self.push_duration = power, push, push_duration
        self.min_speed, self.max_force = min_speed, max_force

    def apply(self, sim) -> None:
        push = np.zeros(6)
        unmodelled = np.zeros(6)
        if sim.time < self.push_duration:
            push[1] = self.push
        else:
            v = sim.ee_velocity()
            speed = float(np.linalg.norm(v))
            if speed > 0.0:
                force = self.power * v / max(speed, self.min_speed) ** 2
                magnitude = float(np.linalg.norm(force))
                if magnitude > self.max_force:
                    force *= self.max_force / magnitude
                unmodelled[:3] = force
        sim.loads.scenario = push
        sim.loads.unmodelled = unmodelled
