"""The solvers' compiled loops (_loops.c, compiled.py) against their Python reference
(boxed.py, qp.py, stacking.py's closing step; the contact rows and their projection in
test_contact_energy): the same answers on random hold and rate-limit conditions in random
boxes and on random quadrics (the searches' tolerances apart), the Python reference
where a number is not finite or a factor fails, the reference's LinAlgError for a
singular face, clear errors for bad arguments; the velocity limiter and f64 the same
as their numpy; and make setup builds them."""

import numpy as np
import pytest

from kecbf_ros.core import boxed, compiled
from kecbf_ros.core.boxed import GATE_TOLERANCE, least_change, most_braking
from kecbf_ros.core.conditions import Box, Condition, quadric, with_reserve
from kecbf_ros.core.qp import QUADRIC_TOLERANCE, project_in_eigenbasis, project_onto_quadric
from test.problems import random_spd

LIMITS = np.array([87.0] * 4 + [12.0] * 3)


def _problem(rng, k):
    """A hold condition (with the rate reserve every other one) and a box that is the
    torque box, or a rate box around a random applied torque inside it."""
    D = random_spd(rng)
    dq = rng.normal(size=7)
    c = quadric(np.linalg.inv(D), dq, rng.uniform(-5.0, 40.0), (1e-3, 0.05)[k % 2],
                rng.normal(size=7) * 5)
    if k % 2 == 0:
        c = with_reserve(c, dq, 1.0 / (0.02 * 1000.0 * np.abs(dq).sum() * 1e-3),
                         rng.uniform(-5.0, 5.0))
    if k % 3 == 0:
        applied = rng.uniform(-LIMITS, LIMITS)
        box = Box(np.maximum(applied - 1.0, -LIMITS), np.minimum(applied + 1.0, LIMITS))
    else:
        box = Box.symmetric(LIMITS)
    return c, box, rng.normal(size=7) * 60


def _both(call, *args):
    """call(*args) with the compiled loops, then with the Python reference."""
    loops = compiled.loops
    try:
        fast = call(*args)
        compiled.loops = None
        return fast, call(*args)
    finally:
        compiled.loops = loops


def test_make_setup_builds_the_loops():
    assert compiled.which() == "c", "kecbf_ros/core/_loops.c is built by make setup " \
        "(setup.py's ext_modules; it needs a C compiler)"


def test_the_kernel_gives_the_python_references_least_change():
    rng = np.random.default_rng(11)
    hows = {}
    for k in range(400):
        c, box, u_nom = _problem(rng, k)
        (u, how), (ref, ref_how) = _both(least_change, c, u_nom, box)
        assert how == ref_how, k
        hows[how] = hows.get(how, 0) + 1
        if how == "active":
            # both meet it, at the search's tolerance, and are equally near the nominal
            assert c.value(u) <= 0.1 * GATE_TOLERANCE
            np.testing.assert_allclose(u, ref, rtol=1e-6, atol=1e-6)
            ours, theirs = np.sum((u - u_nom) ** 2), np.sum((ref - u_nom) ** 2)
            assert abs(ours - theirs) <= 1e-7 * theirs + 1e-6
        else:  # the nominal itself or clipped (the same), or the most braking torque
            np.testing.assert_allclose(u, ref, rtol=1e-9, atol=1e-9)
    assert hows.get("active", 0) > 150 and hows.get("infeasible", 0) > 10, hows


def test_the_kernel_gives_the_python_references_most_braking_torque():
    rng = np.random.default_rng(12)
    for k in range(200):
        c, box, _ = _problem(rng, k)
        u, ref = _both(most_braking, c, box)
        assert box.contains(u)
        np.testing.assert_allclose(u, ref, rtol=1e-9, atol=1e-9)
        assert c.value(u) <= c.value(ref) + 1e-9


def test_a_number_that_overflows_is_the_python_references_to_answer():
    """1e300 on the nominal: the kernel's iterates overflow, it says so, and the Python
    reference answers (whatever IEEE arithmetic gives, the gate then checks it)."""
    c = quadric(np.eye(7), np.ones(7), 1.0, 1e-3, np.zeros(7))
    box = Box.symmetric(np.full(7, 1e300))
    u_nom = np.full(7, 1e300)
    clipped, braking = box.clip(u_nom), np.zeros(7)
    out = np.empty(7)
    rc = compiled.loops.convex_least_change(c.P, c.b, c.e, None, 0.0, u_nom, box.lower,
                                           box.upper, clipped, braking, out,
                                           boxed._KERNEL_CONSTANTS)
    assert rc == compiled.loops.NOT_FINITE
    with np.errstate(all="ignore"):
        u, ref = _both(boxed._convex_least_change, c, u_nom, box, clipped, braking)
    np.testing.assert_array_equal(u, ref)


def test_the_compiled_projection_onto_a_quadric_is_the_eigenbasis_ones():
    """Cholesky factors of I + lam P against P's eigenbasis: the same point, on the boundary
    to the tolerance, or the same argmin q where even that violates it."""
    rng = np.random.default_rng(13)
    met_count = 0
    for k in range(300):
        P = random_spd(rng, low=(1e-4, 0.01)[k % 2], high=5.0)
        c, x_nom = rng.normal(size=7), rng.normal(size=7) * 20.0
        offset = rng.uniform(-3.0, 10.0)
        g0 = 0.5 * float(x_nom @ P @ x_nom) + float(c @ x_nom) - offset
        if g0 <= 0.0:
            continue
        x, met = project_onto_quadric(x_nom, P, c, offset, g0)
        evals, V = np.linalg.eigh(P)
        ref, ref_met = project_in_eigenbasis(x_nom, evals, V, c, offset, g0)
        assert met == ref_met, k
        np.testing.assert_allclose(x, ref, rtol=1e-6, atol=1e-6 * (1 + np.abs(ref).max()))
        if met:
            met_count += 1
            value = 0.5 * float(x @ P @ x) + float(c @ x) - offset
            assert abs(value) <= 2 * QUADRIC_TOLERANCE * max(1.0, g0)
    assert met_count > 100


def test_an_unaligned_array_from_a_message_is_taken():
    """A message's array read in place from its CDR bytes may be unaligned: compiled.f64
    makes it the buffer the loops take, and the answer is the aligned array's."""
    x_nom = np.frombuffer(bytes(4) + (np.arange(7.0) + 3.0).tobytes(), offset=4, count=7)
    assert not x_nom.flags.aligned
    P, c = np.eye(7), np.ones(7)
    g0 = 0.5 * float(x_nom @ x_nom) + float(c @ x_nom) - 1.0
    x, met = project_onto_quadric(x_nom, P, c, 1.0, g0)
    assert met
    np.testing.assert_array_equal(x, project_onto_quadric(x_nom.copy(), P, c, 1.0, g0)[0])


def test_a_matrix_that_is_not_positive_definite_is_the_references_to_refuse():
    """P with a zero eigenvalue: the Cholesky factor fails, the reference says None."""
    P = np.diag([1.0] * 6 + [0.0])
    x_nom = np.ones(7)
    assert _both(project_onto_quadric, x_nom, P, np.ones(7), 0.0, 10.0) == (None, None)


def test_a_singular_face_raises_what_numpy_raises():
    """A singular Newton matrix cannot come from the filter (its P is D^-1 times the hold);
    given one from an interior start, the kernel says so and boxed.py raises numpy's
    LinAlgError, as the reference's np.linalg.solve does."""
    c = Condition(np.zeros((7, 7)), np.ones(7), 1.0)
    box = Box.symmetric(LIMITS)
    with pytest.raises(np.linalg.LinAlgError):
        boxed.minimize_on_box(c, box, np.zeros(7))
    x = np.zeros(7)
    rc = compiled.loops.most_braking(c.P, c.b, c.e, None, 0.0, box.lower, box.upper, x,
                                    boxed._KERNEL_CONSTANTS)
    assert rc == compiled.loops.SINGULAR
    with pytest.raises(np.linalg.LinAlgError):
        boxed._kernel_answer(rc, x)


@pytest.mark.parametrize("case, message", [
    (dict(b=np.ones(6)), "P must be 36"),
    (dict(P=np.eye(6)), "P must be 49"),
    (dict(u_nom=np.ones(7, dtype=np.float32)), "u_nom must be 7 aligned, contiguous float64"),
    (dict(lower=np.frombuffer(bytes(60), offset=4, count=7)), "lower must be 7 aligned"),
    (dict(upper=np.ones(14)[::2]), "upper must be 7 aligned, contiguous"),
    (dict(out=np.ones(7)[::-1]), "out must be 7 aligned, contiguous, writable"),
    (dict(kappa=1.0), "d is needed where kappa > 0"),
    (dict(b=np.ones(40)), "1 to 32 joints"),
])
def test_bad_arguments_are_named(case, message):
    """A TypeError (a caller's bug, which the filter never takes for a numerical failure)
    naming the argument."""
    args = dict(P=np.eye(7), b=np.ones(7), e=1.0, d=None, kappa=0.0, u_nom=np.ones(7),
                lower=-LIMITS, upper=LIMITS, clipped=np.ones(7), braking=np.zeros(7),
                out=np.empty(7))
    args.update(case)
    with pytest.raises(TypeError, match=message):
        compiled.loops.convex_least_change(*args.values(), boxed._KERNEL_CONSTANTS)


def test_the_compiled_values_and_checks_are_numpys():
    """Condition.value, the hold terms' G and hold energy, all_finite and inside: the
    compiled ones against numpy's, on random numbers with NaN and infinities among them."""
    from kecbf_ros.core.sampled import HoldTerms

    rng = np.random.default_rng(14)
    for k in range(300):
        c, box, u = _problem(rng, k)
        terms = HoldTerms(random_spd(rng), rng.normal(size=7), rng.normal(), 1e-3)
        fast, ref = _both(lambda c=c, t=terms, u=u: (c.value(u), t(u), t.hold_energy(u)))
        np.testing.assert_allclose(fast, ref, rtol=1e-12, atol=1e-12)
        x = rng.normal(size=7) * 100
        x[rng.integers(7)] = (np.nan, np.inf, -np.inf, 1.0)[k % 4]
        for v in (x, u):
            assert compiled.all_finite(v) == bool(np.isfinite(v).all())
            for slack in (0.0, 1e-6):
                assert box.contains(v, slack) == bool(
                    (v <= box.upper + slack).all() and (v >= box.lower - slack).all())
    assert _both(compiled.all_finite, np.ones(3)) == (True, True)
    assert _both(compiled.all_finite, np.array([np.nan])) == (False, False)
    assert _both(compiled.inside, np.zeros(7), -LIMITS, LIMITS) == (True, True)
    # any count, beyond MAX_JOINTS too (OSQP's rows: the joints, the box, the extra rows)
    rows = np.linspace(-1.0, 1.0, 40)
    for upper in (np.ones(40), np.full(40, 0.99)):
        assert _both(compiled.inside, rows, -upper, upper, 1e-6) == (upper[0] == 1.0,) * 2
    with pytest.raises(TypeError, match="lower must be 40 aligned"):
        compiled.inside(rows, -np.ones(7), np.ones(40))


def test_the_compiled_value_in_a_box_is_the_value_at_numpys_clip_to_the_bit():
    """Condition.value_in: the compiled clip and value against value(box.clip(u)) with
    numpy's clip, bit for bit, linear conditions and rows included, u inside, outside and
    on the bounds."""
    from kecbf_ros.core.conditions import row

    rng = np.random.default_rng(21)
    zero = Box(np.zeros(7), np.full(7, 12.0))
    for k in range(400):
        c, box, u = _problem(rng, k)
        if k % 5 == 0:
            c = row(rng.normal(size=7), rng.normal(), "a")
        if k % 7 == 0:
            u = np.where(rng.random(7) < 0.5, box.lower, box.upper)
        for b, v in ((box, u), (zero, np.array([-0.0, 0.0, -0.0, 1.0, -1.0, 13.0, 0.0]))):
            expected = _both(c.value, np.minimum(np.maximum(v, b.lower), b.upper))
            assert _both(c.value_in, b, v) == expected, k
    with pytest.raises(TypeError, match="lower"):
        compiled.loops.value(None, 1.0, np.ones(7), 0.0, None, 0.0, np.ones(7), np.ones(3),
                             np.ones(7))


def test_the_compiled_hold_projection_is_solve_sampleds_reference():
    """solve_sampled's hold condition at the nominal and its projection in one compiled
    call: the same status, torque, G and hold energy as the Python reference, on random
    states of the Panda and nominals from inside the condition to far outside it."""
    from kecbf_ros.contract import PANDA_HOME
    from kecbf_ros.core.robot_model import ArmModel
    from kecbf_ros.core.sampled import sampled_state, solve_sampled

    model, rng = ArmModel(), np.random.default_rng(15)
    statuses = set()
    for k in range(300):
        q = np.array(PANDA_HOME) + rng.normal(size=7) * 0.2
        dq = rng.normal(size=7) * (0.0, 0.3, 1.0)[k % 3]
        state = sampled_state(model, q, dq)
        u_nom = rng.normal(size=7) * (1.0, 10.0, 300.0)[k % 3]
        tau_ext = rng.normal(size=7) if k % 2 else None
        fast, ref = _both(solve_sampled, state, u_nom, 10.0, rng.uniform(0.0, 1.0), 1e-3,
                          tau_ext)
        assert fast.status == ref.status, k
        statuses.add(fast.status)
        np.testing.assert_allclose(fast.torque, ref.torque, rtol=1e-7, atol=1e-7)
        for name in ("condition", "condition_nominal", "hold_energy", "safety_power"):
            assert getattr(fast, name) == pytest.approx(getattr(ref, name), rel=1e-7,
                                                        abs=1e-7), (k, name)
    # (argmin G violates the hold condition only where K exceeds K_max about a
    # thousandfold: not among these states)
    assert {"inactive", "active"} <= set(statuses), statuses


def test_a_value_with_a_reserve_needs_its_direction():
    with pytest.raises(TypeError, match="d is needed where kappa > 0"):
        compiled.loops.value(np.eye(7), 1.0, np.ones(7), 0.0, None, 1.0, np.ones(7))


def test_the_compiled_velocity_limiter_is_numpys_to_the_bit():
    """VelocityRateLimiter.limited, compiled and in numpy: the same bits, joints limited
    or not (a_max 0), steps inside the limit and beyond it, ties on the limit."""
    from kecbf_ros.core.rate_limit import VelocityRateLimiter

    rng = np.random.default_rng(21)
    for a_max in (np.full(7, 50.0), np.array([50.0, 0.0, 20.0, 0.0, 80.0, 80.0, 1.0])):
        limiter = VelocityRateLimiter(a_max)
        stamp = 0.0
        limiter.commit(rng.normal(size=7), stamp)
        clipped = 0
        for k in range(2000):
            dt = (1e-3, 2e-3, 0.05)[k % 3]
            stamp += dt
            dq = limiter._last + rng.normal(size=7) * (0.01, 0.1, 3.0)[k % 3]
            if k % 7 == 0:  # on the limit
                dq[0] = limiter._last[0] + dt * a_max[0]
            fast, ref = _both(limiter.limited, dq, stamp)
            assert fast.tobytes() == ref.tobytes(), k
            clipped += int((fast != dq).any())
            limiter.commit(fast, stamp)
        assert 100 < clipped < 2000


@pytest.mark.parametrize("a", [
    None, np.ones(7), np.ones(7, dtype=np.float32), np.ones((7, 7))[:, 0], np.ones((3, 3)).T,
    np.arange(7.0).astype(">f8"), [1.0, 2.0], np.ones(0), np.float64(3.0),
    np.frombuffer(bytes(4) + np.arange(7.0).tobytes(), offset=4, count=7),
], ids=lambda a: type(a).__name__ if not isinstance(a, np.ndarray) else
    f"{a.dtype.str}{a.shape}{'C' if a.flags.c_contiguous else 'S'}"
    f"{'A' if a.flags.aligned else 'U'}")
def test_the_compiled_f64_is_the_pythons(a):
    """compiled.f64 (_loops.f64) and its Python: the array itself where it is the loops'
    buffer, else the same aligned, contiguous float64 copy."""
    fast, ref = compiled.f64(a), compiled.python_f64(a)
    assert compiled.f64 is compiled.loops.f64
    assert (fast is a) == (ref is a)
    if ref is None:
        assert fast is None
    else:
        assert type(fast) is type(ref) and fast.dtype == ref.dtype == np.float64
        assert fast.flags.c_contiguous and fast.flags.aligned and fast.shape == ref.shape
        np.testing.assert_array_equal(fast, ref)


def test_the_compiled_largest_magnitude_is_numpys():
    """compiled.max_abs (the filter cycle's plausibility checks): numpy's
    np.abs(x).max(initial=0.0), NaN and infinities, an empty array and slices included."""
    rng = np.random.default_rng(4)
    for k in range(300):
        x = rng.normal(size=rng.integers(0, 12)) * 10.0 ** rng.integers(-5, 300)
        if k % 5 == 1 and x.size:
            x[rng.integers(x.size)] = (np.nan, np.inf, -np.inf, -0.0)[k % 4]
        for v in (x, x[1:4]):
            want, got = float(np.abs(v).max(initial=0.0)), compiled.max_abs(v)
            assert (np.isnan(got) and np.isnan(want)) or got == want, (k, v)


def test_the_compiled_paper_answers_are_the_references_to_the_bit():
    """solve_with_condition with the closed_form solver: its inactive and closed-form
    answers compiled (numpy's own dot for every product) and in numpy, every field of the
    result the same bits, on random states of the Panda from at rest to fast, nominals
    inside the box and far outside it, aware or not, with or without gravity; the other
    answers (at rest, infeasible, the box binding) the reference's either way. A compiled
    answer comes with the condition's compiled value at it (the gate's), to the bit."""
    import struct
    from dataclasses import fields

    from kecbf_ros.contract import PANDA_HOME
    from kecbf_ros.core.continuous import solve_with_condition
    from kecbf_ros.core.params import FilterParams
    from kecbf_ros.core.robot_model import ArmModel

    model, rng = ArmModel(), np.random.default_rng(23)
    statuses, checked = set(), 0
    for k in range(1500):
        q = np.array(PANDA_HOME) + rng.normal(size=7) * 0.2
        dq = rng.normal(size=7) * (0.0, 1e-10, 0.3, 1.0, 3.0)[k % 5]
        if k % 11 == 0:
            dq[rng.integers(7)] = -0.0
        u_nom = rng.normal(size=7) * (1.0, 10.0, 40.0)[k % 3]
        params = FilterParams.paper(k_max=rng.uniform(0.0, 2.0), gamma=rng.uniform(1.0, 50.0),
                                    interaction_aware=bool(k % 2),
                                    gravity_compensated=bool(k % 4))
        args = (dq, model.mass_matrix(q), u_nom, params, rng.normal(size=7),
                model.gravity(q))
        (fast, condition, value), (ref, _, no_value) = _both(solve_with_condition, *args)
        assert no_value is None  # the reference leaves the check to the gate
        if value is not None:  # the compiled closed form's answer, checked
            assert fast.status in ("inactive", "active") and value <= GATE_TOLERANCE
            assert struct.pack("<d", value) == struct.pack("<d", condition.value(fast.torque))
            checked += 1
        else:  # the Python's answer (the inactive nominal is always the compiled one's)
            assert fast.status != "inactive", k
        statuses.add(ref.status)
        for field in fields(ref):
            if field.name == "solve_time_us":
                continue
            a, b = getattr(fast, field.name), getattr(ref, field.name)
            if isinstance(b, np.ndarray):
                assert a.tobytes() == b.tobytes(), (k, field.name)
            elif isinstance(b, float):
                assert struct.pack("<d", a) == struct.pack("<d", b), (k, field.name, a, b)
            else:
                assert a == b, (k, field.name)
    assert {"inactive", "active", "zero_velocity", "saturated"} <= statuses, statuses
    assert checked > 300, checked


def test_the_compiled_linear_braking_torque_is_numpys_to_the_bit():
    """boxed._linear_braking (the most braking torque of a linear condition, and where the
    convex search starts), compiled and in numpy: the same bits, on torque boxes and rate
    boxes (some with a bound at 0), coefficients of either sign and zeros."""
    rng = np.random.default_rng(25)
    for k in range(2000):
        b = rng.normal(size=7)
        b[rng.random(7) < 0.2] = (0.0, -0.0)[k % 2]
        if k % 3:
            applied = rng.uniform(-LIMITS, LIMITS)
            applied[k % 7] = (1.0, -1.0, 0.5)[k % 3]  # a bound at 0 itself
            box = Box(np.maximum(applied - 1.0, -LIMITS), np.minimum(applied + 1.0, LIMITS))
        else:
            box = Box.symmetric(LIMITS)
        fast, ref = _both(boxed._linear_braking, b, box)
        assert fast.tobytes() == ref.tobytes(), k


def test_the_compiled_rate_box_is_numpys_to_the_bit():
    """AppliedTorque.box (what a rate-limited robot can apply next), compiled and in numpy:
    the same bits from rest, from applied torques inside the box, on its faces and beyond
    them, and where a bound falls on 0 exactly; missed cycles widen it."""
    from kecbf_ros.core.rate_limit import AppliedTorque

    def box(applied, stamp):
        applied._box = None  # not the other side's box, remembered
        return applied.box(1000.0, 1e-3, LIMITS, stamp)

    rng = np.random.default_rng(27)
    for k in range(2000):
        applied = AppliedTorque()
        if k % 5:
            torque = rng.uniform(-1.2 * LIMITS, 1.2 * LIMITS)
            torque[k % 7] = (1.0, -1.0, LIMITS[k % 7], -LIMITS[k % 7])[k % 4]
            applied.torque, applied._stamp = torque, 0.0
        fast, ref = _both(box, applied, (1e-3, 3e-3, 0.5)[k % 3])
        for a, b in zip(fast, ref, strict=True):
            assert a.tobytes() == b.tobytes(), k


def test_the_compiled_closing_step_is_the_references():
    """stacking._closing_step compiled: the same answer, or the same None, as the Python on
    random conditions (one piece, or a bounded piece with a second as the contact stack
    makes them), damping directions, boxes and contact rows, live and void: within
    rounding, the held, stepped and refused cases all met."""
    from kecbf_ros.core.contact_energy import ContactRow
    from kecbf_ros.core.stacking import Bounded, Worst, _closing_step

    rng = np.random.default_rng(31)
    kinds = {"held": 0, "stepped": 0, "none": 0}
    for k in range(1500):
        c, box, u_nom = _problem(rng, k)
        if k % 2:
            other, _, _ = _problem(rng, k + 1)
            other = Bounded(other, rng.uniform(-20.0, 5.0)) if k % 3 == 0 else other
            c = Worst((Bounded(c, rng.uniform(-20.0, 5.0)), other))
        rows = [ContactRow("p", 0.1, 0.2, rng.normal(size=7), rng.uniform(-50.0, 500.0),
                           bool(rng.integers(0, 4))) for _ in range(k % 3)]
        u = box.clip(u_nom * rng.uniform(0.0, 1.0))
        main = c.pieces[1] if k % 2 else c
        inner = most_braking(main.condition if isinstance(main, Bounded) else main, box)
        if k % 4 and c.value(u) > 0.0 > c.value(inner):  # near the boundary: a small excess
            lo, hi = 0.0, 1.0
            for _ in range(40):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if c.value(inner + mid * (u - inner)) <= 0.0 else (lo, mid)
            u = inner + (hi + rng.uniform(0.0, 0.05)) * (u - inner)
        # mostly along the gradient, where the condition falls (as -D dq does), else random
        damping = c.gradient(u) * rng.uniform(0.01, 1.0) + rng.normal(size=7) * \
            (0.1 if k % 5 else 10.0)
        fast, ref = _both(_closing_step, rows, c, u, box.upper, box.lower, damping)
        assert (fast is None) == (ref is None), k
        if ref is None:
            kinds["none"] += 1
            continue
        kinds["held" if np.array_equal(ref, u) else "stepped"] += 1
        np.testing.assert_allclose(fast, ref, rtol=1e-9, atol=1e-9)
    assert min(kinds.values()) >= 30, kinds


def test_the_compiled_clip_is_numpys_to_the_bit():
    """qp.clip (the applied torque's), compiled: numpy's bits where the numbers are finite,
    on a tie of 0 and -0 (numpy keeps the second) and where one is NaN or infinite; the
    rate box it clips into comes read-only, as AppliedTorque hands it out."""
    import itertools

    from kecbf_ros.core.qp import clip
    from kecbf_ros.core.rate_limit import AppliedTorque

    special = [0.0, -0.0, np.nan, -np.nan, 1.0, -1.0, np.inf, -np.inf]
    cases = [tuple(np.full(7, v) for v in c) for c in itertools.product(special, repeat=3)]
    rng = np.random.default_rng(31)
    cases += [(rng.normal(size=7) * 50, rng.choice(special, 7), rng.normal(size=7) * 50)
              for _ in range(2000)]
    for x, lower, upper in cases:
        assert compiled.loops.clip(x, lower, upper).tobytes() == clip(x, lower, upper).tobytes()
    box = AppliedTorque().box(1000.0, 1e-3, LIMITS, 0.0)
    assert not any(bound.flags.writeable for bound in box)


def test_the_compiled_linear_least_change_is_numpys_to_the_bit():
    """boxed._linear_least_change (the paper's condition where the box binds, a plane alone
    in a rate box), compiled and in numpy: the same bits on 1-32 joints, in torque boxes
    and rate boxes, with zero coefficients, with one joint free at the answer or several
    (phi of every breakpoint by numpy's own matrix product: its row bits depend on the
    matrix around them)."""
    rng = np.random.default_rng(33)
    segments, checked = set(), 0
    for k in range(4000):
        n = 7 if k % 2 else int(rng.integers(1, 33))
        b = rng.normal(size=n) * 10.0 ** rng.uniform(-3, 3)
        b[rng.random(n) < 0.15] = 0.0
        upper = rng.uniform(0.5, 90.0, size=n)
        lower = -upper if k % 3 else upper - rng.uniform(0.1, 2.0, size=n)
        box, u_nom = Box(lower, upper), rng.normal(size=n) * 40.0
        most, least = float(boxed._linear_braking(b, box).dot(b)), float(box.clip(u_nom).dot(b))
        if not least > most:
            continue
        e = -(most + rng.uniform(0.0, 1.0) * (least - most))  # phi(0) > 0, feasible
        fast, ref = _both(boxed._linear_least_change, b, e, u_nom, box)
        assert fast.tobytes() == ref.tobytes(), k
        free = (ref > lower) & (ref < upper)
        segments.add(min(int(free.sum()), 3))
        checked += 1
    assert checked > 3000 and segments == {1, 2, 3}, (checked, segments)
