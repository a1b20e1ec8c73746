"""A body region in the arm's way (sim_bridge/collision.py): the contact's physics against
ISO/TS 15066's two-body model (real MuJoCo), what a bad body is refused with, the default
scene unchanged, and the collision scenario in process and over DDS: unfiltered the wrist
breaks the chest's limits, under the region's contact preset it keeps both."""

import hashlib
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from kecbf_ros.contract import PANDA_HOME
from kecbf_ros.errors import InvalidParameter
from sim_bridge.collision import COLLISION_LINK, body_spec
from sim_bridge.panda_sim import PandaSim, SimConfig

KECBF = [sys.executable, "-m", "kecbf_ros.cli"]


def _coasting_arm_and_body(region: str, gap: float = 0.01):
    """The ideal plant (no friction, gravity compensated) coasting with its first joint
    turning at 1 rad/s, zero torque; the body ``gap`` [m] ahead of the wrist's sphere,
    facing its motion."""
    sim = PandaSim(SimConfig(plant="ideal", torque_rate_limit=0.0))
    dq = np.zeros(7)
    dq[0] = 1.0
    sim.reset(PANDA_HOME, dq)
    body = sim.model.body(COLLISION_LINK).id
    centre = sim.data.xpos[body].copy()
    jacp = np.zeros((3, sim.model.nv))
    import mujoco

    mujoco.mj_jac(sim.model, sim.data, jacp, None, centre, body)
    velocity = jacp @ sim.data.qvel
    normal = velocity / np.linalg.norm(velocity)
    radius = 0.07
    spec = body_spec(region, centre + (radius + gap) * normal, normal, COLLISION_LINK, radius,
                     0.1)
    sim.set_body(spec)
    return sim, spec, float(np.linalg.norm(velocity)), jacp @ np.linalg.inv(
        sim.mass_matrix()) @ jacp.T


@pytest.mark.parametrize("region", ["chest", "lower_arm", "hand"])
def test_the_contact_adds_no_energy_and_its_peak_force_is_the_two_body_models(region):
    """Arm and body alone (no command): the energy of both (the arm's, the body's and its
    spring's) never grows beyond the integration's rounding, and the peak force is ISO's
    two-body estimate s sqrt(mu k) to a few per cent (the arm is not one point: its other
    links and its Coriolis terms move during the impact)."""
    sim, spec, speed, inverse_mass = _coasting_arm_and_body(region)
    m_a = 1.0 / float(spec.normal @ inverse_mass @ spec.normal)
    mu = m_a * spec.mass / (m_a + spec.mass)
    body = sim.body

    def total():
        return sim.kinetic_energy() + body.energy(sim) + 0.5 * spec.return_stiffness * body.x ** 2

    start, forces, energies = total(), [], []
    for _ in range(150):
        sim.step(None)
        forces.append(body.force(sim))
        energies.append(total())
    assert max(forces) > 0.0, "the wrist never reached the pad"
    assert max(energies) <= start * (1 + 1e-3)  # passive: the pad is a spring
    expected = speed * math.sqrt(mu * spec.stiffness)
    assert max(forces) == pytest.approx(expected, rel=0.06)
    truth = sim.ground_truth()
    assert truth[5] == body.force(sim) and truth[6] == body.energy(sim)


def test_a_sphere_that_comes_round_the_body_is_not_in_its_pad():
    """The wrist's sphere moving across the pad's normal, 3 cm behind the face plane,
    reaches the disk from its side: it went round the body, so no force and no energy
    from nothing (the pad pressed 3 cm deep at once before: 745 N on the chest). The same
    arm meeting the face head-on is pressed (the rule leaves real contacts as they were)."""
    sim, spec, _, _ = _coasting_arm_and_body("chest")  # a head-on pad, for its geometry
    centre, motion = sim.data.xpos[sim.body.link_id].copy(), spec.normal
    normal = np.cross(motion, [0.0, 0.0, 1.0])
    normal /= np.linalg.norm(normal)
    position = centre + (spec.radius - 0.03) * normal + (spec.patch_radius + 0.01) * motion
    sim.set_body(body_spec("chest", position, normal, COLLISION_LINK, spec.radius,
                           spec.patch_radius))
    body, on_patch, energies = sim.body, [], []
    start = sim.kinetic_energy()
    for _ in range(120):
        sim.step(None)
        on_patch.append(body._on_patch(sim) and body.gap(sim) < 0.0)
        energies.append(sim.kinetic_energy() + body.energy(sim))
        assert body.force(sim) == 0.0
    assert any(on_patch), "the sphere never reached the disk behind its face"
    assert max(energies) <= start * (1 + 1e-3)
    sim, _, _, _ = _coasting_arm_and_body("chest")
    forces = []
    for _ in range(150):
        sim.step(None)
        forces.append(sim.body.force(sim))
    assert max(forces) > 50.0


def test_a_bad_body_is_refused_with_the_reason():
    ok = dict(region="chest", position=[0.5, 0.5, 0.5], normal=[0, 1, 0], link=COLLISION_LINK,
              radius=0.07, patch_radius=0.1)
    assert body_spec(**ok).stiffness == 25e3 and body_spec(**ok).mass == 40.0
    for change, name, words in (
            (dict(region="face"), "collision_region", "transient contact"),
            (dict(region="skull_forehead"), "collision_region", "transient contact"),
            (dict(region="elbow"), "collision_region", "one of"),
            (dict(mass=0.0), "collision_mass", "> 0"),
            (dict(mass=-2.0), "collision_mass", "> 0"),
            (dict(stiffness=0.0), "collision_stiffness", "> 0"),
            (dict(stiffness=math.inf), "collision_stiffness", "> 0"),
            (dict(normal=[0, 0, 0]), "collision_normal", "not all zero"),
            (dict(radius=0.0), "collision_radius", "> 0"),
            (dict(position=[0, math.nan, 0]), "collision_position", "finite")):
        with pytest.raises(InvalidParameter) as err:
            body_spec(**{**ok, **change})
        assert name in str(err.value) and words in str(err.value), str(err.value)
    # a body placed inside the arm at start: the wrist's sphere already in the pad
    sim = PandaSim()
    wrist = sim.data.xpos[sim.model.body(COLLISION_LINK).id].copy()
    with pytest.raises(InvalidParameter, match="inside the pad"):
        sim.set_body(body_spec(**{**ok, "position": wrist}))


def test_without_a_body_the_default_scene_is_the_one_before_bodies_existed():
    """The step in process (panda plant, the filter's defaults), 1 s: its joint states hash
    to what they were before the body existed (the sha256 of the states' bytes, on this
    machine; on another CPU a BLAS kernel may move their last bits); the new fields are
    NaN. Regenerated when the solvers' loops were compiled (_loops.c): those states are
    within 7e-16 rad, rad/s (3e-14 relative) of the ones before, measured then."""
    from kecbf_ros.bringup.inprocess import Stack, step_messages
    from kecbf_ros.bringup.options import RunOptions
    from kecbf_ros.bringup.wiring import node_values

    stack = Stack(node_values(RunOptions(scenario="step", transport="inprocess",
                                         duration=1.0, progress=False)))
    rows = []
    for _ in range(1001):
        command, _ = step_messages(stack, [])
        rows.append(np.concatenate([stack.sim.q, stack.sim.dq]))
        stack.robot.lockstep(command)
    digest = hashlib.sha256(np.array(rows).tobytes()).hexdigest()
    assert digest == "c1f39a06c37f64a6b560e2296e5961627c738d51defa023206d79fd11c01f5ae"
    assert stack.sim.body is None and np.isnan(stack.sim.ground_truth()[5:]).all()


def _run(tmp_path, name: str, *args: str) -> dict:
    out = tmp_path / name
    proc = subprocess.run([*KECBF, "run", "--scenario", "collision", "--duration", "1.2",
                           "--no-plots", "--out", str(out), *args],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return json.loads((out / "summary.json").read_text())


@pytest.fixture(scope="module")
def chest_runs(tmp_path_factory):
    """The collision scenario in process on the chest: unfiltered, and under its preset."""
    tmp = tmp_path_factory.mktemp("collision")
    return {f: _run(tmp, f, "--transport", "inprocess", "--filter", f)
            for f in ("none", "agnostic")}


def test_unfiltered_the_wrist_breaks_the_chests_limits(chest_runs):
    s = chest_runs["none"]
    assert s["collision_region"] == "chest" and s["collision_link"] == COLLISION_LINK
    assert (s["iso_max_force"], s["iso_max_energy"]) == (280.0, 1.6)
    assert s["max_impact_force"] > 280.0 and s["max_body_energy"] > 1.6
    assert s["impact_s"] < s["impact_end_s"] < s["impact_s"] + 0.1
    # the two-body estimate from the arm's effective mass at first contact: the force
    # within 5 %; the body holds more energy than 1/2 mu v^2 (its kinetic energy in the
    # common motion, and the controller pushing on through the impact)
    assert s["max_impact_force"] == pytest.approx(s["two_body_force"], rel=0.05)
    assert s["two_body_energy"] < s["max_body_energy"] < 1.3 * s["two_body_energy"]
    assert 3.0 < s["arm_effective_mass_kg"] < 10.0 and s["closing_speed_m_s"] > 0.8


def test_under_the_regions_preset_the_body_takes_less_than_iso_permits(chest_runs):
    s = chest_runs["agnostic"]
    assert s["max_impact_force"] is not None, "no contact at all"
    assert s["max_impact_force"] < s["iso_max_force"]
    assert s["max_body_energy"] < s["iso_max_energy"]
    # the pad's F^2 / 2k, ISO's figure of the transferred energy, is under it too; after
    # the impact the pad gives its energy back, launching the body (its peak energy over
    # the whole first contact): kinetic energy of the body's motion, not deformation
    assert s["max_pad_energy"] < s["max_body_energy"]
    assert s["max_body_energy"] <= s["max_body_energy_contact"]
    assert s["impact_end_s"] < s["contact_end_s"]
    assert s["contact"][COLLISION_LINK]["region"] == "chest"
    assert s["max_safety_power"] <= 1e-6
    from kecbf_ros.offline.analysis import load_run

    run = load_run(s["bag"])  # the contact row aimed at the sim's kecbf/human_point
    assert (run.status_field("human_point_age") == 0.0).all()


def test_kecbf_refilter_gives_the_collision_runs_commands_back_exactly(chest_runs, tmp_path):
    """The bag holds the person's points the contact row aimed at: re-filtered with the
    run's own parameters, every command comes back to the bit."""
    bag = chest_runs["agnostic"]["bag"]
    proc = subprocess.run([*KECBF, "refilter", bag, "-o", str(tmp_path / "again.mcap")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert '"max_abs_diff_to_recorded_Nm": 0.0' in proc.stdout, proc.stdout


def test_the_scenario_over_dds_is_the_in_process_one(chest_runs, tmp_path):
    """The three processes in lockstep: the sim node publishes the person's point (before
    each state) and the body for viewers. The filter takes each state's point when it has
    arrived, else the one a step older (DDS orders no two topics): here every one arrived
    in time, and the run is the in-process one bit for bit; a point late under load moves
    the contact row's direction by a millisecond's motion, and the figures by far less than
    the margins to ISO's limits."""
    from kecbf_ros.bags.bagfile import BagReader
    from kecbf_ros.contract import COLLISION_BODY, HUMAN_POINT
    from kecbf_ros.offline.analysis import load_run

    s = _run(tmp_path, "dds")
    dds, inprocess = load_run(s["bag"]), load_run(chest_runs["agnostic"]["bag"])
    ages = dds.status_field("human_point_age")
    assert set(np.unique(ages)) <= {0.0, 0.001} and (ages == 0.0).mean() > 0.95
    if (ages == 0.0).all():
        np.testing.assert_array_equal(dds.q, inprocess.q)
    for key in ("max_impact_force", "max_body_energy", "impact_s"):
        assert s[key] == pytest.approx(chest_runs["agnostic"][key], rel=0.01), key
    counts = {}
    for m in BagReader(s["bag"]).messages([HUMAN_POINT, COLLISION_BODY]):
        counts[m.topic] = counts.get(m.topic, 0) + 1
    assert counts[HUMAN_POINT] == 1201 and counts[COLLISION_BODY] == 121


def test_a_region_without_transient_contact_is_refused_before_anything_starts(tmp_path):
    for value, words in (("face", "transient contact"), ("nose", "transient contact")):
        proc = subprocess.run([*KECBF, "run", "--scenario", "collision", "--transport",
                               "inprocess", "--set", f"sim.collision_region={value}",
                               "--out", str(tmp_path / value)],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode != 0 and "collision_region" in proc.stderr \
            and words in proc.stderr, proc.stderr
    proc = subprocess.run([*KECBF, "run", "--scenario", "collision", "--transport",
                           "inprocess", "--set", "sim.collision_stiffness=-5",
                           "--out", str(tmp_path / "stiffness")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "collision_stiffness" in proc.stderr, proc.stderr


def test_the_filters_contact_row_is_the_body_the_sim_resolves(monkeypatch):
    """The filter's contact row is the sim's link and region as the sim itself resolves
    them: its defaults, then its config file (config/sim.yaml), then the run's --set."""
    from kecbf_ros.bringup import wiring
    from kecbf_ros.bringup.options import RunError, RunOptions

    def row(**sim):
        params = wiring.filter_parameters(RunOptions(scenario="collision",
                                                     overrides={"sim": sim} if sim else {}))
        return params["contact_frames"], params["contact_body_regions"]

    assert row() == (["panda_link5"], ["chest"])
    assert row(collision_region="hand", collision_link="panda_link6") == \
        (["panda_link6"], ["hand"])
    configured = wiring.configured
    monkeypatch.setattr(wiring, "configured", lambda executable: {
        **configured(executable),
        **({"collision_region": "lower_arm"} if executable == "franka_sim" else {})})
    assert row() == (["panda_link5"], ["lower_arm"])  # the sim's config file
    assert row(collision_region="hand") == (["panda_link5"], ["hand"])  # --set over it
    with pytest.raises(RunError, match="franka_sim: .*collision_region"):
        row(collision_region="face")
