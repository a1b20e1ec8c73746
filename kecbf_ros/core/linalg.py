"""np.linalg.eigh and np.linalg.solve for the 1 kHz path, the same numbers to the last bit.

The public calls check their inputs and set up an error state around one LAPACK call; on
the 6 x 6 and 7 x 7 float64 matrices of every step that wrapper costs several times
LAPACK's own work. These call the kernels behind
them, numpy's ``_umath_linalg`` gufuncs (numpy is pinned, constraints.txt; test_linalg
checks both against the public calls), and hand anything that does not come out finite to
the public call: its answer and its LinAlgError are then the caller's, as before. (A
singular matrix given to ``solve`` also warns "invalid value" from the first attempt.)
"""

import numpy as np

try:
    from numpy.linalg._umath_linalg import eigh_lo as _eigh_lo
    from numpy.linalg._umath_linalg import solve1 as _solve1
except ImportError:  # a numpy that moved them: the public calls
    _eigh_lo = _solve1 = None


def eigh(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.linalg.eigh(a)`` of a real symmetric float64 matrix (its lower triangle):
    (eigenvalues ascending, eigenvectors as columns)."""
    if _eigh_lo is not None and np.isfinite(a).all():  # an absurd state: the public call
        evals, V = _eigh_lo(a, signature="d->dd")
        if np.isfinite(evals).all():
            return evals, V
    return np.linalg.eigh(a)


def solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.linalg.solve(a, b)`` for a float64 square ``a`` and a vector ``b``."""
    if _solve1 is not None:
        x = _solve1(a, b, signature="dd->d")
        if np.isfinite(x).all():
            return x
    return np.linalg.solve(a, b)
