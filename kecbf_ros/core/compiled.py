"""The compiled inner loops (``_loops.c``, built in place by ``make setup``), or None where
they were not built (no C compiler): the modules that call them (boxed.py, qp.py,
conditions.py, continuous.py, sampled.py, robot_model.py, rate_limit.py, stacking.py,
default_step.py, and the helpers below, which the filter's modules, ros/cdr.py,
ros/filter_cycle.py and the sim take) then run their numpy, which is the reference either
way (test_loops compares the two).
``loops`` is the one switch: the tests set it to None for the reference (``f64``, the same
either way, stays compiled)."""

import numpy as np

try:
    from kecbf_ros.core import _loops as loops
except ImportError:
    loops = None


def which() -> str:
    """Which code runs the loops: 'c' or 'python' (the reference)."""
    return "python" if loops is None else "c"


_FLOAT64 = np.dtype(float)


def python_f64(a):
    """``a`` as the buffer the loops take: float64, C-contiguous and aligned (a message's
    array read in place from its CDR bytes may be unaligned); itself when it is one (None
    stays None). ``f64`` is this, compiled where the loops are (_loops.f64: a third of
    the time, some thirty calls a step)."""
    if a is None:
        return None
    if type(a) is np.ndarray and a.dtype is _FLOAT64:
        flags = a.flags
        if flags.c_contiguous and flags.aligned:
            return a
    return np.require(a, dtype=float, requirements="CA")


f64 = python_f64 if loops is None else loops.f64


def half_quadratic(M: np.ndarray, v: np.ndarray) -> float:
    """1/2 v^T M v (a kinetic energy [J] of D(q) and dq)."""
    if loops is None:
        return 0.5 * float(v.dot(M).dot(v))
    return loops.value(f64(M), 1.0, None, 0.0, None, 0.0, f64(v))


def all_finite(x: np.ndarray) -> bool:
    """Every number of the float array x finite (``np.isfinite(x).all()``)."""
    if loops is None:
        return bool(np.isfinite(x).all())
    return loops.finite(f64(x))


def max_abs(x: np.ndarray) -> float:
    """The largest |x_i| (0 for none; NaN where one is NaN), ``np.abs(x).max(initial=0)``."""
    if loops is None:
        return float(np.abs(x).max(initial=0.0))
    return loops.max_abs(f64(x))


def inside(u: np.ndarray, lower: np.ndarray, upper: np.ndarray, slack: float = 0.0) -> bool:
    """lower - slack <= u <= upper + slack, every number (False where one is NaN): the
    joints, or OSQP's rows."""
    if loops is None:
        return bool((u <= upper + slack).all() and (u >= lower - slack).all())
    return loops.inside(f64(u), f64(lower), f64(upper), slack)
