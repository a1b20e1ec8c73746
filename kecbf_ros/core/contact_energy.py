"""The energy a contact point of the arm would carry into a person: barrier rows that keep
it under a limit, per point, on top of the paper's total-energy barrier. Pure math, no rclpy.

A point p of the arm (the origin of a URDF frame) moves at ``v = J(q) dq`` (J: the linear
rows of its frame Jacobian, base-aligned axes). Along a unit direction ``u`` the arm's
effective (reflected) mass is (Khatib 1995)

    m_u = 1 / a,   a = u^T Lambda^-1 u,   Lambda^-1 = J D^-1 J^T   (3 x 3)

and the energy the point carries into a collision along u is ``E_u = 1/2 m_u s^2``, with
``s = u^T v`` the approach speed. ISO/TS 15066 (Annex A) uses the reduced mass of robot and
body region, ``mu = 1 / (a + 1/m_H)``: then ``E = 1/2 s^2 / (a + c)`` with ``c = 1/m_H``
(``c = 0`` without it, the conservative choice). By Cauchy-Schwarz in the mass metric,
``(u^T J dq)^2 <= (u^T J D^-1 J^T u)(dq^T D dq)``, so ``E_u <= K`` for every point and
direction: the total limit is safe but conservative.

Directions. ``motion``: u = v / |v|, the point's own direction of motion (the worst contact
the point can make now); then ``s = |v|``. ``point``: u = (p_h - p) / |p_h - p|, towards a
person's point p_h; only approach counts (``s^+ = max(s, 0)``: receding carries nothing).

Barrier. ``h_i = E_max,i - E_i(q, dq)`` with ``alpha(h) = gamma h``: ``dE_i/dt <= gamma h_i``.
E depends on dq through v, and v's derivative is ``v' = J ddq + J' dq`` with
``ddq = D^-1 (u + tau_ext - C dq - g)``: u enters dE/dt linearly, so the barrier has
relative degree one wherever its row is non-zero. With ``dE/dt = alpha^T v' + beta``:

    s' = u'^T v + u^T v',   a' = 2 u^T Lambda^-1 u' + u^T (Lambda^-1)' u
    dE/dt = s s' / (a + c) - 1/2 s^2 a' / (a + c)^2
    (Lambda^-1)' = J' D^-1 J^T + J D^-1 J'^T - J D^-1 (C + C^T) D^-1 J^T   (D' = C + C^T)

motion: ``u' = (I - u u^T) v' / |v|`` (so ``u'^T v = 0``); point: ``u' = -(I - u u^T) v /
|p_h - p|`` (no v'). The row in the torque is then

    r^T u <= b,   r = D^-1 J^T alpha,
    b = gamma (E_max - E) - alpha^T (J D^-1 (tau_ext - C dq - g) + J' dq) - beta.

Its first-order coefficient ``alpha`` is non-zero whenever the point moves or approaches
(motion: ``alpha^T v = s^2 / (a + c) > 0``; point: ``alpha = s u / (a + c)``), and
``r = D^-1 J^T alpha`` is then non-zero where J has full row rank 3: the barrier has
relative degree one in u, as the paper's does. At v = 0 (or receding from the
person) E = 0 < E_max and the row is void. J' and C come from Pinocchio, not from finite
differences. One row alone has the closed form ``u = u_nom - r max(0, r^T u_nom - b) /
|r|^2``; several rows stack with the total-energy row (its tangent plane) and the torque
box (stacking.py): in closed form where the box does not bind (the KKT point of
one active set, exact), else in OSQP.
"""

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from kecbf_ros.core import compiled
from kecbf_ros.core.compiled import f64
from kecbf_ros.errors import InvalidParameter

# Below this point speed [m/s] the motion direction is undefined and E ~ 0: the row is void.
ZERO_SPEED = 1e-9


@dataclass(frozen=True)
class BodyRegion:
    """One body region of ISO/TS 15066:2016, Annex A: transient contact force limit
    ``force`` [N] (twice the quasi-static one of Table A.2), effective spring constant
    ``spring`` [N/m] (Table A.3), effective mass ``human_mass`` [kg] (Table A.3), and the
    energy limit ``energy`` [J] the standard tabulates (Table A.5, from E = F^2 / (2k));
    ``transient_permitted`` False: no transient contact allowed at all."""

    name: str
    force: float
    spring: float
    human_mass: float
    energy: float
    transient_permitted: bool = True


# ISO/TS 15066:2016 Annex A (Tables A.2, A.3, A.5). The tabulated energies of the hand,
# the neck and the lower legs are 6-8 % below F^2 / 2k of the regions' lowest forces
# (the standard rounds per sub-region); the table's value is used (test_contact_energy).
ISO_TS_15066_REGIONS = {r.name: r for r in (
    BodyRegion("skull_forehead", 260.0, 150e3, 4.4, 0.23, transient_permitted=False),
    BodyRegion("face", 130.0, 75e3, 4.4, 0.11, transient_permitted=False),
    BodyRegion("neck", 300.0, 50e3, 1.2, 0.84),
    BodyRegion("back_shoulders", 420.0, 35e3, 40.0, 2.5),
    BodyRegion("chest", 280.0, 25e3, 40.0, 1.6),
    BodyRegion("abdomen", 220.0, 10e3, 40.0, 2.4),
    BodyRegion("pelvis", 360.0, 25e3, 40.0, 2.6),
    BodyRegion("upper_arm", 300.0, 30e3, 3.0, 1.5),
    BodyRegion("lower_arm", 320.0, 40e3, 2.0, 1.3),
    BodyRegion("hand", 280.0, 75e3, 0.6, 0.49),
    BodyRegion("thighs_knees", 440.0, 50e3, 75.0, 1.9),
    BodyRegion("lower_legs", 260.0, 60e3, 75.0, 0.52),
)}


@dataclass(frozen=True)
class ContactPoint:
    """A point to protect: a URDF frame, its energy limit [J] and, for the reduced mass,
    the human body region's effective mass [kg] (None: the arm's mass alone)."""

    frame: str
    limit: float
    human_mass: float | None = None
    region: str = ""  # the ISO/TS 15066 region the limit came from ('' = given in J)


def contact_points(frames: Sequence[str], limits: Sequence[float] = (),
                   regions: Sequence[str] = (), reduced_mass: bool = False,
                   ) -> tuple[ContactPoint, ...]:
    """The points of the filter parameters ``contact_frames`` with either
    ``contact_energy_limits`` [J] or ``contact_body_regions`` (ISO/TS 15066 presets), one
    per frame; ``reduced_mass``: ISO's reduced mass with the region's human mass (regions
    only). InvalidParameter saying what does not fit."""
    frames, limits, regions = list(frames), list(limits), list(regions)
    if not frames:
        if limits or regions:
            raise InvalidParameter("contact_frames", frames, "one frame per contact limit "
                                   f"or region (got {len(limits)} limits, {len(regions)} "
                                   "regions)")
        return ()
    if len(set(frames)) != len(frames):
        raise InvalidParameter("contact_frames", frames, "distinct frames")
    if bool(limits) == bool(regions):
        raise InvalidParameter(
            "contact_energy_limits", limits, f"exactly one of contact_energy_limits [J] or "
            f"contact_body_regions, as many as contact_frames ({len(frames)}); got "
            f"{len(limits)} limits and {len(regions)} regions")
    given = limits or regions
    name = "contact_energy_limits" if limits else "contact_body_regions"
    if len(given) != len(frames):
        raise InvalidParameter(name, given, f"{len(frames)} values, one per contact_frames")
    if limits:
        for x in limits:
            if isinstance(x, bool) or not isinstance(x, int | float) or \
                    not math.isfinite(x) or x < 0:
                raise InvalidParameter(name, limits, "finite numbers >= 0 [J]")
        if reduced_mass:
            raise InvalidParameter("contact_reduced_mass", True, "false with "
                                   "contact_energy_limits (the human mass comes with a body "
                                   "region)")
        return tuple(ContactPoint(f, float(x)) for f, x in zip(frames, limits, strict=True))
    points = []
    for frame, region in zip(frames, regions, strict=True):
        preset = ISO_TS_15066_REGIONS.get(region)
        if preset is None:
            raise InvalidParameter(name, regions, f"regions of ISO/TS 15066 "
                                   f"({list(ISO_TS_15066_REGIONS)}); '{region}' is not one")
        if not preset.transient_permitted:
            raise InvalidParameter(name, regions, f"regions where ISO/TS 15066 permits "
                                   f"transient contact ('{region}' is not one)")
        points.append(ContactPoint(frame, preset.energy,
                                   preset.human_mass if reduced_mass else None, region))
    return tuple(points)


@dataclass(frozen=True)
class ContactRow:
    """One point's energy and barrier row ``r^T u <= b`` (r [1/s], b [W]): E [J], its
    limit [J], and whether the row binds at all (False: the point is still or recedes,
    the row is void)."""

    frame: str
    energy: float
    limit: float
    r: np.ndarray
    b: float
    live: bool

    def holds(self, u: np.ndarray, tolerance: float = 1e-6) -> bool:
        return not self.live or float(self.r.dot(u)) <= self.b + tolerance


def point_energy(J: np.ndarray, mass_inv: np.ndarray, dq: np.ndarray, direction: np.ndarray
                 | None = None, human_mass: float | None = None) -> float:
    """E [J] of one point: J (3, n) its linear Jacobian, mass_inv D^-1 (n, n), dq [rad/s];
    ``direction`` a unit vector (None: the point's motion); ``human_mass`` [kg] for the
    reduced mass (None: the arm's mass alone). Approach only along a given direction."""
    v = J.dot(dq)
    if direction is None:
        speed = float(np.linalg.norm(v))
        if speed < ZERO_SPEED:
            return 0.0
        u, s = v / speed, speed
    else:
        u = np.asarray(direction, dtype=float)
        s = max(float(u.dot(v)), 0.0)
    a = float(u.dot(J).dot(mass_inv).dot(J.T).dot(u))
    c = 0.0 if human_mass is None else 1.0 / human_mass
    return 0.5 * s * s / (a + c)


def _void_row(point: ContactPoint, n: int) -> ContactRow:
    """The row of a point that carries no energy: it never binds."""
    return ContactRow(point.frame, 0.0, point.limit, np.zeros(n), math.inf, False)


def contact_row(point: ContactPoint, J: np.ndarray, dJ: np.ndarray, p: np.ndarray,
                mass_inv: np.ndarray, coriolis: np.ndarray, dq: np.ndarray, gamma: float,
                drift: np.ndarray, human_point: np.ndarray | None = None,
                uncertainty: np.ndarray | None = None) -> ContactRow:
    """The barrier row of one point (module docstring). J, dJ (3, n): the point's linear
    Jacobian and its time variation; p [m] its position; mass_inv D^-1; coriolis C(q, dq);
    ``drift`` = tau_ext - C dq - g [Nm] (the joint torque besides u); ``human_point`` [m]
    in the base frame (None: the motion direction); ``uncertainty`` [Nm] (n,): a bound on
    an unmodelled joint torque (joint friction), met in the worst case: the row becomes
    ``r^T u <= b - |r|^T uncertainty``. Compiled where the loops are (_loops.contact_row,
    the same operations within rounding: 2.4 us a row, the numpy 12.6 us); this is the
    reference."""
    c = 0.0 if point.human_mass is None else 1.0 / point.human_mass
    loops, n = compiled.loops, dq.shape[0]
    if loops is not None and n <= loops.MAX_JOINTS:
        r = np.empty(n)
        live, energy, b = loops.contact_row(
            f64(J), f64(dJ), f64(p), f64(mass_inv), f64(coriolis), f64(dq), f64(drift),
            None if human_point is None else f64(np.asarray(human_point, dtype=float)),
            None if uncertainty is None else f64(uncertainty), r, float(gamma),
            float(point.limit), c, ZERO_SPEED)
        if not live:
            return _void_row(point, n)
        return ContactRow(point.frame, energy, point.limit, r, b, True)
    v = J.dot(dq)
    JMi = J.dot(mass_inv)
    lam_inv = JMi.dot(J.T)
    dlam_inv = dJ.dot(JMi.T)  # D^-1 symmetric: dJ D^-1 J^T
    dlam_inv = dlam_inv + dlam_inv.T - JMi.dot(coriolis + coriolis.T).dot(JMi.T)
    if human_point is None:
        speed = math.sqrt(float(v.dot(v)))
        if speed < ZERO_SPEED:
            return _void_row(point, dq.shape[0])
        u, s = v / speed, speed
        a = float(u.dot(lam_inv).dot(u))
        k = a + c
        # a' = 2 u^T Lambda^-1 (I - u u^T) v'/|v| + u^T (Lambda^-1)' u; s' = u^T v'
        lam_u = lam_inv.dot(u)
        alpha = (s / k) * u - (s * s / (k * k)) * (lam_u - u * float(u.dot(lam_u))) / speed
        beta = -0.5 * (s * s / (k * k)) * float(u.dot(dlam_inv).dot(u))
    else:
        d = np.asarray(human_point, dtype=float) - p
        distance = math.sqrt(float(d.dot(d)))
        if distance < 1e-6:  # at the person: the direction is undefined; brake on motion
            return contact_row(point, J, dJ, p, mass_inv, coriolis, dq, gamma, drift,
                               uncertainty=uncertainty)
        u = d / distance
        s = float(u.dot(v))
        if s <= ZERO_SPEED:  # receding (or still): no energy towards the person
            return _void_row(point, dq.shape[0])
        du = -(v - u * s) / distance
        a = float(u.dot(lam_inv).dot(u))
        k = a + c
        alpha = (s / k) * u
        da = 2.0 * float(u.dot(lam_inv).dot(du)) + float(u.dot(dlam_inv).dot(u))
        beta = (s / k) * float(du.dot(v)) - 0.5 * (s * s / (k * k)) * da
    energy = 0.5 * s * s / k
    r = JMi.T.dot(alpha)
    b = gamma * (point.limit - energy) - float(alpha.dot(JMi.dot(drift) + dJ.dot(dq))) - beta
    if uncertainty is not None:
        b -= float(np.abs(r).dot(uncertainty))
    return ContactRow(point.frame, energy, point.limit, r, b, True)


def project_onto_row(u_nom: np.ndarray, row: ContactRow) -> np.ndarray:
    """The least-norm change of u_nom [Nm] that satisfies one row: the closed form."""
    excess = float(row.r.dot(u_nom)) - row.b
    norm_sq = float(row.r.dot(row.r))
    if not row.live or excess <= 0.0 or norm_sq == 0.0:
        return u_nom.copy()
    return u_nom - row.r * (excess / norm_sq)


def energy_ratio(energy: float, limit: float) -> float:
    """E / limit; for a zero limit, 0 at rest and infinite in motion."""
    if limit > 0.0:
        return energy / limit
    return math.inf if energy > 0.0 else 0.0


def binding(rows: Sequence[ContactRow]) -> int:
    """Index of the row closest to its limit (highest E / limit); -1 without rows."""
    if not rows:
        return -1
    ratios = [energy_ratio(row.energy, row.limit) for row in rows]
    return ratios.index(max(ratios))  # the first of equal ones, as np.argmax
