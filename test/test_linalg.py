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


def test_the_step_cost_tool_times_the_filter_the_controller_and_the_sim(tmp_path):
    """tools/step_cost.py (the README's step figure), short: a line per kind from this
    checkout; a --source without kecbf_ros is refused by name."""
    import subprocess
    import sys
    from pathlib import Path

    tool = Path(__file__).resolve().parents[1] / "tools" / "step_cost.py"
    proc = subprocess.run([sys.executable, str(tool), "--steps", "40", "--rounds", "2"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert [line.split(":")[0] for line in lines] == \
        ["filter", "filter_prepare", "filter_step", "controller", "sim", "cycle"]
    minima = {line.split(":")[0]: float(line.split()[2]) for line in lines[:-1]}
    cycle = float(lines[-1].split()[1])  # "cycle: 412.3 us of math on ..."
    assert cycle == pytest.approx(minima["sim"] + minima["filter_step"] + max(
        minima["controller"], minima["filter_prepare"]), abs=0.2)
    for line in lines[:-1]:  # "filter: min 190.2 us, median 230.1 us per step (...)"
        words = line.split()
        assert words[1] == "min" and 0 < float(words[2]) <= float(words[5]), line
    proc = subprocess.run([sys.executable, str(tool), "--source", str(tmp_path)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and f"--source {tmp_path}: kecbf_ros came from" in proc.stderr


def test_ndarray_dot_is_matmul_to_the_last_bit():
    """The per-step paths write products as ``a.dot(b)`` (core/__init__.py): the same BLAS
    call as ``a @ b`` at less than half its cost. Every shape they use, both ways."""
    rng = np.random.default_rng(7)
    for _ in range(3000):
        n = int(rng.integers(1, 13))
        v, w = rng.normal(size=n) * 10.0 ** rng.integers(-6, 6), rng.normal(size=n)
        M = rng.normal(size=(n, n))
        S = M + M.T
        J, dJ, t = rng.normal(size=(3, n)), rng.normal(size=(3, n)), rng.normal(size=3)
        R = rng.normal(size=(int(rng.integers(1, 4)), n))
        x = rng.normal(size=len(R))
        pairs = [
            (v @ w, v.dot(w)), (v @ S @ v, v.dot(S).dot(v)), (M @ v, M.dot(v)),
            (v @ M, v.dot(M)), (M.T @ v, M.T.dot(v)), (J @ S, J.dot(S)),
            (J @ S @ J.T, J.dot(S).dot(J.T)), (dJ @ (J @ S).T, dJ.dot(J.dot(S).T)),
            (J.T @ t, J.T.dot(t)), (t @ J, t.dot(J)), (R @ R.T, R.dot(R.T)),
            (x @ R, x.dot(R)), (R @ v, R.dot(v)), (M @ M, M.dot(M)),
            (J.T.copy() @ t, J.T.copy().dot(t)),  # a policy's gains (n, 3) on its error
        ]
        for matmul, dot in pairs:
            assert np.asarray(matmul).tobytes() == np.asarray(dot).tobytes()
