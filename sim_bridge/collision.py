"""A person's body region in the arm's way, as ISO/TS 15066 (Annex A) models a transient
contact: the region's effective mass m_H, free to move along the contact normal, behind a
pad of the region's stiffness k.

- **The body**: a point mass m_H on a slide along the unit normal ``n`` (the direction the
  arm pushes it), held by a weak return spring (0.5 Hz with m_H) and a little damping
  (a damping ratio of 0.2 of that spring), so that it comes back to rest between hits.
  The slide ends ``travel`` behind where the body was placed, at a wall (a stiff spring):
  pushed that far, the body is clamped between the arm and the wall, as a person against
  a fixture (ISO/TS 15066's quasi-static contact).
- **The pad**: its face is a disk of ``patch_radius`` at the body's position, normal n.
  The arm meets it with a sphere of ``radius`` around the origin of one link's frame (the
  link that hits: its joint housing). The pad's compression is how far the sphere passes
  the face, delta = max(0, n . c + r - (n . p0 + x)), once it has come through the face:
  a sphere that reaches the disk from the side already behind the face plane went around
  the body, not into it (without that rule it met the pad centimetres deep at once, a
  force of kilonewtons from nothing); the force on both is k delta along n: a pure
  spring, so that the peak force is set by k and the closing speed, as ISO's model has
  it, not by MuJoCo's contact softness (whose effective stiffness depends on the mass
  matrix and solref/solimp). Hence the contact is computed here, not by MuJoCo's
  collision pipeline; MuJoCo integrates the arm under it.
- **One step**: the force is integrated in substeps of the two-body exchange (the arm's
  point with its effective mass along n, m_a = 1 / (n^T J M^-1 J^T n), the body with m_H)
  and its mean over the step is applied to the arm as J^T (-F n) during MuJoCo's step: the
  impulse the body received, to rounding. The pad holds one fact of its own, whether the
  sphere came through its face; the next step's compression comes from the arm's and the
  body's positions again.
- **What it reports**: the pad force k delta [N] and the body's energy 1/2 m_H v^2 + 1/2 k
  delta^2 [J] (its kinetic energy plus the pad's; not the return spring's), at each state.

Pure MuJoCo and numpy, no rclpy.
"""

import math
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from kecbf_ros.core.contact_energy import ISO_TS_15066_REGIONS, BodyRegion
from kecbf_ros.errors import InvalidParameter

# [Hz] the body's return spring with m_H: weak (a chest's is 395 N/m beside the pad's
# 25 kN/m), only so that it comes back to where it was placed between hits
RETURN_FREQUENCY_HZ = 0.5
RETURN_DAMPING_RATIO = 0.2  # "a little damping": the body settles within a few seconds
# substeps of the two-body exchange in one sim step: the stiffest region on the lightest
# arm point (a hand, 75 kN/m with 0.6 kg) oscillates at ~400 rad/s, 0.4 rad a 1 ms step;
# 20 substeps keep each under 0.02 rad
SUBSTEPS = 20
# [N/m] the wall at the slide's end: far stiffer than any region's pad (150 kN/m at most);
# with the lightest region (0.6 kg) it rings at 1800 rad/s, 0.09 rad a substep
WALL_STIFFNESS = 2e6
# [m] beyond this gap (less the point's approach within the step) the exchange is skipped:
# the step cannot bring the sphere to the face
NEAR_GAP = 0.002


# the body is drawn for viewers (sim/collision_body) every this many steps: 100 Hz, the
# arm's /tf rate
BODY_DRAW_PERIOD_STEPS = 10
# The regions a transient contact is permitted on (the others are refused)
TRANSIENT_REGIONS = tuple(sorted(n for n, r in ISO_TS_15066_REGIONS.items()
                                 if r.transient_permitted))
# The collision scenario's body (the sim's parameters' defaults). Measured on the step
# scenario's unfiltered motion (panda plant): of the link frames, the wrist's (panda_link5's
# origin, where the forearm meets the wrist) carries the most energy along its motion,
# 1/2 m_u s^2 = 2.1 J (0.886 m/s, 5.5 kg effective mass) at 0.88 s, against the TCP's
# 0.54 J (1.04 m/s, 0.99 kg). The pad faces that motion where the wrist's sphere meets it
# at about 0.87 s, near its peak speed (docs/experiments.md, "Experiment 6").
COLLISION_LINK = "panda_link5"
COLLISION_RADIUS = 0.07  # [m] the wrist's housing
COLLISION_POSITION = (0.175, 0.22, 0.67)  # [m]
COLLISION_NORMAL = (-0.29, 0.94, -0.18)  # the wrist's direction of motion there
COLLISION_PATCH_RADIUS = 0.1  # [m]
COLLISION_TRAVEL = 0.05  # [m] how far the body yields before the wall clamps it


@dataclass(frozen=True)
class BodySpec:
    """Where the body is and what it is: ``region`` an ISO/TS 15066 region that permits
    transient contact; ``position`` [m] (3,) the centre of the pad's face at rest, base
    frame; ``normal`` (3,) unit, the direction the arm pushes the body; ``link`` the arm's
    body whose frame origin carries the contact sphere of ``radius`` [m]; ``patch_radius``
    [m] the face's radius; ``mass`` m_H [kg] and ``stiffness`` k [N/m] (the region's unless
    given); ``travel`` [m] how far it yields before a wall clamps it."""

    region: BodyRegion
    position: np.ndarray
    normal: np.ndarray
    link: str
    radius: float
    patch_radius: float
    mass: float
    stiffness: float
    travel: float = COLLISION_TRAVEL

    def slide_force(self, x: float, v: float) -> float:
        """[N] along n on the body at ``x`` [m] moving at ``v`` [m/s]: the return spring,
        the damping, and the wall beyond ``travel`` (it only pushes)."""
        f = -self.return_stiffness * x - self.damping * v
        if x > self.travel:  # critically damped: a person stopped by a fixture, no bounce
            wall = WALL_STIFFNESS * (x - self.travel) + \
                2.0 * math.sqrt(WALL_STIFFNESS * self.mass) * v
            f -= max(wall, 0.0)
        return f

    @property
    def return_stiffness(self) -> float:
        """[N/m] the weak spring that brings the body back."""
        return self.mass * (2.0 * math.pi * RETURN_FREQUENCY_HZ) ** 2

    @property
    def damping(self) -> float:
        """[N s/m] the slide's damping."""
        return 2.0 * RETURN_DAMPING_RATIO * math.sqrt(self.return_stiffness * self.mass)


def body_spec(region: str, position: Sequence[float], normal: Sequence[float], link: str,
              radius: float, patch_radius: float, mass: float = math.nan,
              stiffness: float = math.nan, travel: float = COLLISION_TRAVEL) -> BodySpec:
    """A checked BodySpec (InvalidParameter saying what is wrong and what is allowed);
    ``mass`` [kg] and ``stiffness`` [N/m] NaN: the region's (ISO/TS 15066 Table A.3)."""
    transient = list(TRANSIENT_REGIONS)
    if region not in ISO_TS_15066_REGIONS:
        raise InvalidParameter("collision_region", region, f"one of {transient}")
    preset = ISO_TS_15066_REGIONS[region]
    if not preset.transient_permitted:
        raise InvalidParameter("collision_region", region, "a region ISO/TS 15066 permits "
                               f"transient contact on (not {region}): one of {transient}")
    p = np.asarray(position, dtype=float)
    if p.shape != (3,) or not np.isfinite(p).all():
        raise InvalidParameter("collision_position", list(position), "3 finite numbers [m]")
    n = np.asarray(normal, dtype=float)
    length = float(np.linalg.norm(n)) if n.shape == (3,) else math.nan
    if not (math.isfinite(length) and length > 1e-9):
        raise InvalidParameter("collision_normal", list(normal),
                               "3 finite numbers, not all zero (normalised here)")
    values = {"collision_radius": radius, "collision_patch_radius": patch_radius,
              "collision_travel": travel}
    for name, value in values.items():
        if not (math.isfinite(value) and value > 0.0):
            raise InvalidParameter(name, value, "> 0 [m]")
    mass = preset.human_mass if math.isnan(mass) else float(mass)
    stiffness = preset.spring if math.isnan(stiffness) else float(stiffness)
    if not (math.isfinite(mass) and mass > 0.0):
        raise InvalidParameter("collision_mass", mass, "> 0 [kg], or NaN for the region's")
    if not (math.isfinite(stiffness) and stiffness > 0.0):
        raise InvalidParameter("collision_stiffness", stiffness,
                               "> 0 [N/m], or NaN for the region's")
    return BodySpec(preset, p, n / length, link, float(radius), float(patch_radius), mass,
                    stiffness, float(travel))


def collision_body_spec(values: dict) -> BodySpec:
    """The BodySpec of the sim node's collision_* parameter ``values``."""
    return body_spec(values["collision_region"], values["collision_position"],
                     values["collision_normal"], values["collision_link"],
                     values["collision_radius"], values["collision_patch_radius"],
                     values["collision_mass"], values["collision_stiffness"],
                     values["collision_travel"])


class CollisionBody:
    """The body of ``spec`` beside the arm of ``sim`` (a PandaSim): its state, the force of
    the pad and the torque it puts on the arm (module docstring)."""

    def __init__(self, spec: BodySpec, sim):
        self.spec = spec
        if spec.link not in {sim.model.body(i).name for i in range(sim.model.nbody)}:
            known = [sim.model.body(i).name for i in range(1, sim.model.nbody)]
            raise InvalidParameter("collision_link", spec.link, f"a link of the arm: {known}")
        self.link_id = sim.model.body(spec.link).id
        self._jacp = np.zeros((3, sim.model.nv))
        self.reset(sim)

    def reset(self, sim) -> None:
        """The body at rest where it was placed; refused (InvalidParameter) if the arm's
        sphere is already in the pad: a body placed inside the arm."""
        self.x = self.v = 0.0  # [m], [m/s] along the normal
        gap = self.gap(sim)
        # the sphere came to the disk through the face (it is in front of it, or in the
        # pad from there), not round the body's side: the pad may press on it
        self.through_face = gap >= 0.0
        if gap < 0.0 and self._on_patch(sim):
            raise InvalidParameter(
                "collision_position", self.spec.position.tolist(),
                f"a place the arm is not in at start: {self.spec.link}'s contact sphere "
                f"(radius {self.spec.radius:g} m) is {-gap * 1e3:.1f} mm inside the pad")

    # --- geometry --------------------------------------------------------------------
    def centre(self, sim) -> np.ndarray:
        """The contact sphere's centre [m] (the link frame's origin), base frame."""
        return sim.data.xpos[self.link_id]

    def face(self) -> np.ndarray:
        """The pad face's centre now [m]."""
        return self.spec.position + self.x * self.spec.normal

    def gap(self, sim) -> float:
        """[m] from the sphere's leading point to the face, along the normal (< 0: in it)."""
        n = self.spec.normal
        return float(n.dot(self.face())) - float(n.dot(self.centre(sim))) - self.spec.radius

    def _lateral(self, sim) -> tuple[np.ndarray, np.ndarray]:
        """(the face's centre, the sphere's centre less it across the normal) [m]."""
        face = self.face()
        offset = self.centre(sim) - face
        return face, offset - float(offset.dot(self.spec.normal)) * self.spec.normal

    def _on_patch(self, sim) -> bool:
        _, lateral = self._lateral(sim)
        return float(lateral.dot(lateral)) <= self.spec.patch_radius ** 2

    def nearest_point(self, sim) -> np.ndarray:
        """The point of the pad's face nearest the arm's sphere [m] (on the face's disk):
        the person's point the filter's contact row aims at (kecbf/human_point)."""
        face, lateral = self._lateral(sim)
        distance = float(np.linalg.norm(lateral))
        if distance > self.spec.patch_radius:
            lateral *= self.spec.patch_radius / distance
        return face + lateral

    def compression(self, sim) -> float:
        """delta [m]: how far the sphere is in the pad (0 off the face, or not come
        through it)."""
        if not self.through_face or not self._on_patch(sim):
            return 0.0
        return max(0.0, -self.gap(sim))

    def _track_the_face(self, gap: float, on_patch: bool) -> None:
        """Whether the sphere is in the pad through its face, at a step's start: off the
        disk it is not; on it, in front of the face it is (from then on, until it leaves
        the disk)."""
        if not on_patch:
            self.through_face = False
        elif gap >= 0.0:
            self.through_face = True

    def force(self, sim) -> float:
        """The pad's force on the body now [N], along the normal (the arm gets minus it)."""
        return self.spec.stiffness * self.compression(sim)

    def energy(self, sim) -> float:
        """The body's kinetic energy and the pad's [J]."""
        delta = self.compression(sim)
        return 0.5 * self.spec.mass * self.v * self.v + 0.5 * self.spec.stiffness * delta * delta

    def contact_torque(self, sim, vadr: np.ndarray) -> np.ndarray | None:
        """The joint torque [Nm] the pad puts on the arm now (the arm's joints, ``vadr``
        their dof addresses), None without contact."""
        force = self.force(sim)
        if force == 0.0:
            return None
        mujoco.mj_jac(sim.model, sim.data, self._jacp, None, self.centre(sim), self.link_id)
        return self._jacp[:, vadr].T.dot(-force * self.spec.normal)

    # --- one step --------------------------------------------------------------------
    def step_torque(self, sim, vadr: np.ndarray, dt: float) -> np.ndarray | None:
        """Advance the body over one sim step of ``dt`` [s] and return the joint torque
        [Nm] (the arm's joints, ``vadr`` their dof addresses) the pad puts on the arm over
        it, or None when the arm does not reach the pad within the step."""
        spec, n = self.spec, self.spec.normal
        mujoco.mj_jac(sim.model, sim.data, self._jacp, None, self.centre(sim), self.link_id)
        J = self._jacp[:, vadr]
        approach = float(n.dot(J.dot(sim.data.qvel[vadr])))  # [m/s] the point along n
        gap = self.gap(sim)
        on_patch = self._on_patch(sim)
        self._track_the_face(gap, on_patch)
        if (gap - max(approach, 0.0) * dt > NEAR_GAP and self.x == 0.0 and self.v == 0.0) \
                or not on_patch or not self.through_face:
            self._free(dt)
            return None
        Jn = n.dot(self._jacp)  # (nv,) the normal row, every dof (MuJoCo's M is nv x nv)
        Minv_Jn = np.zeros(sim.model.nv)
        mujoco.mj_solveM(sim.model, sim.data, Minv_Jn.reshape(1, -1), Jn.reshape(1, -1))
        inverse_mass = float(Jn.dot(Minv_Jn))  # 1 / the arm's effective mass along n
        h = dt / SUBSTEPS
        lead = -gap  # the sphere's leading point less the face, both along n [m]
        impulse = 0.0
        for _ in range(SUBSTEPS):
            f = spec.stiffness * lead if lead > 0.0 else 0.0
            impulse += f * h
            self.v += h * (f + spec.slide_force(self.x, self.v)) / spec.mass
            self.x += h * self.v
            approach -= h * f * inverse_mass
            lead += h * (approach - self.v)
        if impulse == 0.0:
            return None
        return J.T.dot(-(impulse / dt) * n)

    def _free(self, dt: float) -> None:
        """The body alone on its spring over ``dt`` [s] (at rest it stays so)."""
        if self.x == 0.0 and self.v == 0.0:
            return
        spec, h = self.spec, dt / SUBSTEPS
        for _ in range(SUBSTEPS):
            self.v += h * spec.slide_force(self.x, self.v) / spec.mass
            self.x += h * self.v
