"""The 1 kHz path's eigh and solve (core/linalg.py) against numpy's public calls: the same
numbers to the last bit, the same errors."""

import warnings

import numpy as np
import pytest

from kecbf_ros.core import linalg
from kecbf_ros.core.robot_model import ArmModel


def _symmetric(rng, n):
    a = rng.normal(size=(n, n))
    return a @ a.T + 1e-3 * np.eye(n)


def _cases():
    rng = np.random.default_rng(5)
    model = ArmModel(armature=0.0)
    low, high = np.array(model.model.lowerPositionLimit), np.array(model.model.upperPositionLimit)
    masses = [model.mass_matrix(rng.uniform(low[:7], high[:7])) for _ in range(200)]
    return masses + [_symmetric(rng, n) for n in (6, 7) for _ in range(200)]


def test_eigh_and_solve_give_numpys_numbers_to_the_last_bit():
    rng = np.random.default_rng(6)
    for a in _cases():
        evals, V = linalg.eigh(a)
        expected_evals, expected_V = np.linalg.eigh(a)
        assert evals.tobytes() == expected_evals.tobytes()
        assert V.tobytes() == expected_V.tobytes()
        b = rng.normal(size=len(a))
        assert linalg.solve(a, b).tobytes() == np.linalg.solve(a, b).tobytes()


def test_failures_raise_numpys_errors():
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a non-finite matrix never reaches the kernel
        with pytest.raises(np.linalg.LinAlgError, match="did not converge"):
            linalg.eigh(np.full((7, 7), np.nan))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the kernel's "invalid value" (documented)
        with pytest.raises(np.linalg.LinAlgError, match="Singular"):
            linalg.solve(np.zeros((6, 6)), np.ones(6))


def test_without_the_kernels_the_public_calls_answer(monkeypatch):
    """A numpy that moved the kernels: the same results through np.linalg."""
    a = _cases()[0]
    b = np.arange(7.0)
    expected = (np.linalg.eigh(a), np.linalg.solve(a, b))
    monkeypatch.setattr(linalg, "_eigh_lo", None)
    monkeypatch.setattr(linalg, "_solve1", None)
    evals, V = linalg.eigh(a)
    assert evals.tobytes() == expected[0][0].tobytes() and V.tobytes() == expected[0][1].tobytes()
    assert linalg.solve(a, b).tobytes() == expected[1].tobytes()
