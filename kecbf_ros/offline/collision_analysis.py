"""The collision scenario in a run's bag: what the body took in the impact, against ISO/TS
15066, read from the sim's ground truth (``contact_force``, ``body_energy``) and the joint
states.

**The impact** is a window fixed before any result is seen: from the first contact (the
first ground truth with a force) to the first zero of the relative normal velocity. The
pad is a pure spring (sim_bridge/collision.py), F = k delta, so dF/dt = k times the
relative normal velocity: the window ends at the first state whose force is not above the
one before (the pad's first maximum). The body's energy can still grow after it, while the
arm, moving on with it, keeps pushing until the pad lets go: ``max_body_energy_contact``
is its peak over the whole first contact (until the force is zero again). What comes after
is the quasi-static push: the controller keeps pushing toward its setpoint.

**The two-body estimate** of ISO/TS 15066 (Annex A): the arm's effective mass along the
normal at the contact point, m_a = 1 / (n^T J M^-1 J^T n) with the plant's mass matrix
(the links and the rotors' reflected inertia), the body's m_H, their reduced mass
mu = m_a m_H / (m_a + m_H), and the closing speed s at first contact give the energy
transferred 1/2 mu s^2 and the peak force s sqrt(mu k).
"""

import math

import numpy as np

from kecbf_ros.contract import GROUND_TRUTH, GROUND_TRUTH_FIELDS, JOINT_STATES

_T = {name: GROUND_TRUTH_FIELDS.index(name) for name in (
    "stamp_s", "kinetic_energy", "rotor_kinetic_energy", "contact_force", "body_energy")}
# [s] of joint states kept behind the newest ground truth, to find first contact's
_RECENT_S = 0.1
# [s] the quasi-static force is the mean over the run's last this long
QUASI_STATIC_S = 0.2


class CollisionWatch:
    """summary.json's collision keys, reduced window by window. ``spec``: the body
    (sim_bridge.collision.BodySpec); ``model``: the plant's arm (ArmModel with its
    armature), for the effective mass at first contact."""

    topics = (GROUND_TRUTH, JOINT_STATES)

    def __init__(self, spec, model):
        self.spec, self.model = spec, model
        self.frame = model.frame_id(spec.link)
        self.recent = np.zeros((0, 0))  # joint states: t, q, dq
        self.first = None  # (t, arm energy [J]) at first contact
        self.contact_state = None  # (q, dq) at first contact
        self.impact_end = None  # [s]
        self.contact_end = None  # [s] the first contact's end: the force zero again
        self.max_contact_energy = 0.0  # the body's peak energy over the first contact
        self.previous_force = -math.inf
        self.max_impact_force = self.max_body_energy = 0.0
        self.max_contact_force = 0.0
        self.tail: list[tuple[float, float]] = []  # (t, force) of the last QUASI_STATIC_S
        self.series: list[np.ndarray] = []  # t, force, body energy: the figure's (seconds)

    def add(self, w) -> None:
        if len(w.joint):
            rows = w.joint
            self.recent = np.vstack([self.recent, rows]) if len(self.recent) else rows
        if not len(w.truth):
            return
        t = w.truth[:, _T["stamp_s"]]
        force = w.truth[:, _T["contact_force"]]
        energy = w.truth[:, _T["body_energy"]]
        arm = w.truth[:, _T["kinetic_energy"]] + w.truth[:, _T["rotor_kinetic_energy"]]
        self.series.append(np.column_stack([t, force, energy]))
        finite = force[np.isfinite(force)]
        if len(finite):
            self.max_contact_force = max(self.max_contact_force, float(finite.max()))
        for ti, fi, ei, ki in zip(t.tolist(), force.tolist(), energy.tolist(), arm.tolist(),
                                  strict=True):
            self._row(ti, fi, ei, ki)
        self.tail = [(ti, fi) for ti, fi in self.tail if ti >= t[-1] - QUASI_STATIC_S]
        if len(self.recent):
            self.recent = self.recent[self.recent[:, 0] >= t[-1] - _RECENT_S]

    def _row(self, t: float, force: float, energy: float, arm_energy: float) -> None:
        self.tail.append((t, force))
        if self.first is not None and self.contact_end is None:
            if force > 0.0:
                self.max_contact_energy = max(self.max_contact_energy, energy)
            else:
                self.contact_end = t
        if not force > 0.0 or self.impact_end is not None:
            return
        if self.first is None:
            self.first = (t, arm_energy)
            self.contact_state = self._state_at(t)
            self.max_contact_energy = energy
        if force <= self.previous_force:  # the pad's first maximum: relative velocity 0
            self.impact_end = t
            return
        self.previous_force = force
        self.max_impact_force = max(self.max_impact_force, force)
        self.max_body_energy = max(self.max_body_energy, energy)

    def _state_at(self, t: float):
        if not len(self.recent):
            return None
        i = int(np.argmin(np.abs(self.recent[:, 0] - t)))
        if abs(self.recent[i, 0] - t) > 1e-6:
            return None
        n = (self.recent.shape[1] - 1) // 2
        return self.recent[i, 1:1 + n], self.recent[i, 1 + n:]

    def result(self) -> dict:
        region = self.spec.region
        keys = dict(collision_region=region.name, collision_link=self.spec.link,
                    iso_max_force=region.force, iso_max_energy=region.energy,
                    body_mass_kg=self.spec.mass, body_stiffness_N_per_m=self.spec.stiffness,
                    max_contact_force=self.max_contact_force, impact_s=None,
                    impact_end_s=None, max_impact_force=None, max_body_energy=None,
                    contact_end_s=None, max_body_energy_contact=None, max_pad_energy=None,
                    arm_energy_at_impact=None, arm_effective_mass_kg=None,
                    closing_speed_m_s=None, two_body_energy=None, two_body_force=None,
                    quasi_static_force=float(np.mean([f for _, f in self.tail]))
                    if self.tail else None)
        if self.first is None:
            return keys
        keys.update(impact_s=self.first[0], impact_end_s=self.impact_end,
                    max_impact_force=self.max_impact_force,
                    max_body_energy=self.max_body_energy,
                    contact_end_s=self.contact_end,
                    max_body_energy_contact=self.max_contact_energy,
                    # ISO's own figure of the transferred energy: the pad's at the peak force
                    max_pad_energy=self.max_impact_force ** 2 / (2.0 * self.spec.stiffness),
                    arm_energy_at_impact=self.first[1])
        if self.contact_state is not None:
            q, dq = self.contact_state
            (_, J, _), = self.model.point_kinematics(q, dq, [self.frame])[0]
            n = self.spec.normal
            Jn = n @ J
            m_a = 1.0 / float(Jn @ self.model.inverse_mass_matrix(q) @ Jn)
            speed = float(Jn @ dq)
            mu = m_a * self.spec.mass / (m_a + self.spec.mass)
            keys.update(arm_effective_mass_kg=m_a, closing_speed_m_s=speed,
                        two_body_energy=0.5 * mu * speed * speed,
                        two_body_force=speed * math.sqrt(mu * self.spec.stiffness))
        return keys

    def figure_series(self) -> np.ndarray:
        """t [s], contact force [N], body energy [J] of every ground truth."""
        return np.vstack(self.series) if self.series else np.zeros((0, 3))


def collision_watch_of(sim_values: dict):
    """The CollisionWatch of a run whose sim ran with ``sim_values`` (its resolved
    parameters): the body, and the plant's arm with its rotors."""
    from kecbf_ros.core.robot_model import ArmModel
    from sim_bridge.collision import collision_body_spec

    spec = collision_body_spec(sim_values)
    model = ArmModel(sim_values["urdf_path"], tuple(sim_values["joint_names"]),
                     ee_frame=sim_values["ee_frame"], armature=sim_values["armature"])
    return CollisionWatch(spec, model)
