"""The scenarios of ``kecbf run``: the paper's experiments, each with its defaults (K_max,
duration) and what it sets on each node."""

from dataclasses import dataclass, field

from kecbf_ros.contract import PANDA_VELOCITY_RATE_LIMITS

# The protective stop's scenario: the step, a stop near its peak speed, a 5 s hold with
# the controller still pushing, the release, the motion resumed.
STOP_AT, HOLD_S = 1.0, 5.0
# The collision scenario's total limit: none in effect (the contact row is the limit), as
# experiment 5's contact runs have it
COLLISION_K_MAX = 1000.0


@dataclass(frozen=True)
class Scenario:
    """Defaults of one of the paper's experiments: K_max [J], duration [s] of sim time."""

    name: str
    k_max: float
    duration: float
    sim: dict = field(default_factory=dict)
    controller: dict = field(default_factory=dict)
    filter: dict = field(default_factory=dict)
    description: str = ""
    # what the run injects unless --fault says otherwise: (kind, sim time [s]) of the
    # filter's protective stop and release (options.Fault)
    faults: tuple = ()


SCENARIOS = {
    "step": Scenario(
        "step", 1.0, 6.5,
        controller=dict(square_axis="y", square_step=0.4, square_period=6.0, square_start=0.5),
        description="setpoint moved 40 cm along y at 0.5 s and back at 3.5 s"),
    "contact_loss": Scenario(
        "contact_loss", 1.0, 4.0,
        sim=dict(scenario="contact_loss", release_time=1.5),
        controller=dict(square_axis="z", square_step=0.25, square_period=0.0,
                        square_start=0.0),
        description="a string holds the end effector while the setpoint is 25 cm higher "
                    "(50 N, 6.25 J in the virtual spring); cut at 1.5 s"),
    "push": Scenario(
        "push", 0.3, 3.0,
        sim=dict(scenario="push", push_start=0.5, push_duration=0.6,
                 push_peak=[0.0, 12.0, 0.0], wrench_noise_std=[0.5, 0.5, 0.5, 0.05, 0.05, 0.05],
                 wrench_cutoff_hz=30.0),
        controller=dict(enabled=False),
        description="controller off; a 12 N half-sine push along y for 0.6 s at 0.5 s; "
                    "noisy wrench estimate (0.5 N std, 30 Hz low-pass)"),
    "power_injection": Scenario(
        "power_injection", 0.0, 3.0,
        sim=dict(scenario="power_injection"),
        controller=dict(enabled=False),
        # The paper's velocity rate limiter: at K_max = 0 and high gamma the braking term
        # -gamma K dq / |dq|^2 chatters on the light wrist joint without it (docs/method.md).
        # And the paper's continuous-time condition: Theorem 2 (K - K_max = P / gamma) is its
        # property; with the hold condition the steady state is (P - hold_energy) / gamma
        # (and the rate limit's reserve is a term of its own).
        filter=dict(velocity_rate_limit=list(PANDA_VELOCITY_RATE_LIMITS),
                    hold_condition=False, rate_limit_condition=False),
        description="controller off; an 8 N push along y for 0.15 s, then a constant "
                    "unmodelled power P_ext along the end-effector velocity"),
    "collision": Scenario(
        "collision", COLLISION_K_MAX, 2.5,
        sim=dict(scenario="collision"),
        controller=dict(square_axis="y", square_step=0.4, square_period=6.0, square_start=0.5),
        description="the step's motion (40 cm along y at 0.5 s) with a person's body region "
                    "(sim.collision_region, ISO/TS 15066) in the wrist's way; the filter "
                    "limits the wrist's contact energy with that region's preset"),
    "protective_stop": Scenario(
        "protective_stop", 1.0, STOP_AT + 1.0 + HOLD_S + 2.5,
        controller=dict(square_axis="y", square_step=0.4, square_period=0.0, square_start=0.5),
        description=f"setpoint moved 40 cm along y at 0.5 s; a protective stop at "
                    f"{STOP_AT:g} s, near the peak speed; released {HOLD_S + 1.0:g} s later "
                    "(a 5 s hold after the energy has fallen), the controller pushing all "
                    "along",
        faults=(("stop", STOP_AT), ("release", STOP_AT + 1.0 + HOLD_S)),
    ),
}
