"""What a live change of the filter's configuration may do (no rclpy).

A safety function's parameters must be protected against unintended change (ISO 13849,
IEC 62061), and any participant of the ROS domain can call ``set_parameters`` or publish
``kecbf/k_max``. ``live_tuning`` (read-only, set at start) says how much a live change may:

- ``bounded`` (default): only within the start-up envelope: k_max up to ``k_max_ceiling``
  (0: the k_max given at start), gamma within ``gamma_range``, ``enabled`` false only with
  ``allow_disable``, a compensation only switched on, contact limits only lowered (points
  may be added), and nothing else that could weaken the guarantee (``BOUNDED``);
- ``locked``: no live change at all;
- ``open``: any valid value (development; the node warns at start).

A refusal names the parameter, the value and the rule, as the node's own validation does.
"""

import math

from kecbf_ros.core.contact_energy import contact_points
from kecbf_ros.core.params import LIVE_TUNING as MODES
from kecbf_ros.errors import InvalidParameter
from kecbf_ros.param_table import plain

CONTACT = ("contact_frames", "contact_energy_limits", "contact_body_regions",
           "contact_reduced_mass")

# What `bounded` allows of each live parameter (docs/nodes.md's column); a live parameter
# not named here allows no change.
BOUNDED = {
    "gamma": "within gamma_range",
    "k_max": "up to k_max_ceiling (0: the k_max given at start)",
    "enabled": "true; false only with allow_disable",
    "hold_condition": "true only: switching it on",
    "rate_limit_condition": "true only: switching it on",
    "solver": "any valid value (both meet the condition)",
    **dict.fromkeys(CONTACT[:3], "the start's contact points kept, each limit no higher; "
                                 "points may be added"),
    "contact_reduced_mass": "false only (the reduced mass lowers the energy counted)",
    "contact_torque_uncertainty": "each value no lower than at start",
    "rate_reserve_fraction": "no higher than at start (lower is more cautious)",
}


def bounded_rule(name: str, live: bool) -> str:
    """What ``bounded`` allows of a parameter, as the docs say it."""
    if not live:
        return "-"
    return BOUNDED.get(name, "no change")


class LiveTuning:
    """The start-up envelope. ``start``: every parameter's value at start; ``mode``,
    ``k_max_ceiling`` [J], ``gamma_range`` [1/s], ``allow_disable``: the read-only
    parameters of the same names. InvalidParameter if the start lies outside them."""

    def __init__(self, start: dict):
        self.mode = str(start["live_tuning"])
        if self.mode not in MODES:
            raise InvalidParameter("live_tuning", self.mode, f"one of {list(MODES)}")
        self.start = dict(start)
        ceiling = float(start["k_max_ceiling"])
        self.k_max_ceiling = ceiling if ceiling > 0 else float(start["k_max"])
        if self.k_max_ceiling < float(start["k_max"]):
            raise InvalidParameter("k_max_ceiling", ceiling, f"0 or >= the start k_max "
                                   f"({float(start['k_max']):g} [J])")
        low, high = (float(x) for x in start["gamma_range"])
        if not (0 < low <= high and math.isfinite(high)):
            raise InvalidParameter("gamma_range", [low, high], "[low, high] with "
                                   "0 < low <= high [1/s]")
        if not low <= float(start["gamma"]) <= high:
            raise InvalidParameter("gamma_range", [low, high], f"a range holding the start "
                                   f"gamma ({float(start['gamma']):g} [1/s])")
        self.gamma_range = (low, high)
        self.allow_disable = bool(start["allow_disable"])

    def check(self, changes: dict, after: dict) -> None:
        """InvalidParameter for the first of ``changes`` (name -> new value) the mode
        refuses; ``after``: every parameter's value as the change would leave them."""
        if self.mode == "open":
            return
        for name, value in changes.items():
            if self.mode == "locked":
                raise InvalidParameter(name, plain(value), "unchanged: live_tuning is "
                                       "'locked' (no live change at all)")
            self._check_bounded(name, value, after)

    def _check_bounded(self, name: str, value, after: dict) -> None:
        rule = f"{BOUNDED.get(name, 'no change')} (live_tuning 'bounded')"
        start = self.start[name]
        if name == "k_max":
            ok = float(value) <= self.k_max_ceiling
            rule = f"<= {self.k_max_ceiling:g} [J], the k_max_ceiling (live_tuning 'bounded')"
        elif name == "gamma":
            low, high = self.gamma_range
            ok = low <= float(value) <= high
            rule = f"in [{low:g}, {high:g}] [1/s], the gamma_range (live_tuning 'bounded')"
        elif name == "enabled":
            ok = bool(value) or self.allow_disable
            rule = "true: allow_disable is false (live_tuning 'bounded')"
        elif name in ("hold_condition", "rate_limit_condition"):
            ok = bool(value) or not bool(start)
        elif name == "solver":
            ok = True
        elif name in CONTACT:
            ok = self._contact_kept(after)
        elif name == "contact_torque_uncertainty":
            ok = all(float(v) >= float(s) for v, s in zip(value, start, strict=True))
        elif name == "rate_reserve_fraction":
            ok = float(value) <= float(start)
        else:
            ok = plain(value) == plain(start)
        if not ok:
            raise InvalidParameter(name, plain(value), rule)

    def _contact_kept(self, after: dict) -> bool:
        """Every contact point of the start kept, its limit no higher, the reduced mass
        not switched on (a set that does not parse is the validation's to refuse)."""
        def points(values):
            return {p.frame: p for p in contact_points(
                list(values["contact_frames"]), [float(x) for x in values[
                    "contact_energy_limits"]], list(values["contact_body_regions"]),
                bool(values["contact_reduced_mass"]))}

        try:
            before, now = points(self.start), points(after)
        except InvalidParameter:
            return True
        return all(frame in now and now[frame].limit <= p.limit and
                   (p.human_mass is not None or now[frame].human_mass is None)
                   for frame, p in before.items())
