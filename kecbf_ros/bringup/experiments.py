"""The paper's four experiments on the simulated stack (``kecbf experiments``), a fifth on
contact energy (beyond the paper), and the demo.

Every number in the figures and in ``results.md`` comes from the bags these runs record.
"""

import json
import platform
import time
from datetime import date
from pathlib import Path

import numpy as np

from kecbf_ros.bringup.options import RunOptions
from kecbf_ros.bringup.run import run_scenario
from kecbf_ros.bringup.scenarios import SCENARIOS
from kecbf_ros.offline.analysis import ENERGY_TOLERANCE, load_run
from kecbf_ros.offline.plots import plt

FULL = dict(
    gammas=[1.0, 2.0, 10.0, 50.0],
    exp4_gammas=[5.0, 10.0, 20.0, 30.0, 40.0, 50.0],
    exp4_powers=[0.25, 0.5, 0.75, 1.0],
    durations={1: None, 2: None, 3: None, 4: None, 5: 3.0, 6: 2.5},
)
QUICK = dict(
    gammas=[10.0],
    exp4_gammas=[10.0, 50.0],
    exp4_powers=[0.25, 0.5],
    durations={1: 1.5, 2: 2.5, 3: 1.5, 4: 1.5, 5: 2.0, 6: 1.2},
)


def _run(out: Path, name: str, how: dict, plant: str = "panda",
         filter_overrides: dict | None = None, sim_overrides: dict | None = None,
         controller_overrides: dict | None = None, **kwargs) -> dict:
    overrides = {"sim": {"plant": plant, **(sim_overrides or {})}}
    if filter_overrides:
        overrides["filter"] = filter_overrides
    if controller_overrides:
        overrides["controller"] = controller_overrides
    opts = RunOptions(out=str(out / name), progress=False, overrides=overrides, **how,
                      **kwargs)
    start = time.monotonic()
    summary = run_scenario(opts)
    print(f"  {name:<28} max K {summary['max_kinetic_energy']:7.3f} J  above limit "
          f"{summary['time_above_limit_s']:6.3f} s  max P_safe "
          f"{summary['max_safety_power']:+.2e} W  ({time.monotonic() - start:.0f} s)",
          flush=True)
    return summary


def _how_text(how: dict) -> str:
    if how.get("transport") == "inprocess":
        return "in process (--transport inprocess: the nodes' objects, no DDS)"
    return "composed over DDS" if how.get("compose") else "one process per node over DDS"


def _label(summary: dict) -> str:
    if summary["filter"] == "none":
        return "no filter"
    return f"{summary['filter']}, gamma {summary['gamma']:g}"


def _gamma_sweep(out: Path, prefix: str, scenario: str, cfg: dict, duration,
                 how: dict) -> list[dict]:
    """The scenario without the filter, then with it at each of the sweep's gammas."""
    runs = [_run(out, f"{prefix}_none", how, cfg["plant"], scenario=scenario,
                 filter="none", duration=duration)]
    runs += [_run(out, f"{prefix}_gamma{g:g}", how, cfg["plant"], scenario=scenario,
                  gamma=g, duration=duration) for g in cfg["gammas"]]
    return runs


def _plot_energy_and_safety_power(energy_ax, power_ax, runs: list[dict], k_max: float) -> None:
    for s in runs:
        run = load_run(s["bag"])
        line, = energy_ax.plot(run.truth_field("stamp_s"), run.truth_field("kinetic_energy"),
                               label=_label(s))
        if len(run.status):  # same colour per run in both panels
            power_ax.plot(run.status_field("stamp_s"), run.status_field("safety_power"),
                          label=_label(s), color=line.get_color())
    energy_ax.axhline(k_max, color="r", ls=":", label="K_max")
    energy_ax.set_ylabel("kinetic energy [J]")
    power_ax.set(ylabel="safety filter power [W]", xlabel="time [s]")


def _finish(fig, axes, title: str, path: Path) -> None:
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
    axes[0].set_title(title)
    _save(fig, path)


def experiment_1(out: Path, cfg: dict, how: dict) -> list[dict]:
    """Step response: 40 cm setpoint step in y, K_max 1 J."""
    from kecbf_ros.offline.plots import figures_of, plot_torques

    runs = _gamma_sweep(out, "exp1", "step", cfg, cfg["durations"][1], how)
    fig, axes = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    for s in runs:
        run = load_run(s["bag"])
        axes[0].plot(run.joint_t, run.arm_model().ee_positions(run.q)[:, 1], label=_label(s))
    axes[0].set_ylabel("end-effector y [m]")
    _plot_energy_and_safety_power(axes[1], axes[2], runs, SCENARIOS["step"].k_max)
    _finish(fig, axes, "Experiment 1: step response (K_max = 1 J)",
            out / "exp1_step_response.png")
    plot_torques(figures_of(load_run(runs[-1]["bag"])), out / "exp1_torques.png",
                 f"Experiment 1: u vs u_nom, gamma = {runs[-1]['gamma']:g}")
    return runs


def experiment_2(out: Path, cfg: dict, how: dict) -> list[dict]:
    """Contact loss: a string holds the end effector against a 25 cm lifted setpoint."""
    spec = SCENARIOS["contact_loss"]
    release = spec.sim["release_time"]
    runs = _gamma_sweep(out, "exp2", "contact_loss", cfg, cfg["durations"][2], how)
    fig, axes = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    _plot_energy_and_safety_power(axes[0], axes[1], runs, spec.k_max)
    _finish(fig, axes, f"Experiment 2: contact loss (string cut at {release:g} s)",
            out / "exp2_contact_loss.png")
    _snapshots(out, [runs[0], runs[-1]], release=release)
    return runs


def _snapshots(out: Path, runs: list[dict], release: float) -> None:
    """MuJoCo offscreen renders of the arm after the release, without and with the filter."""
    from sim_bridge.panda_sim import PandaSim

    sim = PandaSim()
    times = [release, release + 0.2, release + 0.4, release + 0.7]
    fig, axes = plt.subplots(len(runs), len(times), figsize=(3 * len(times), 2.6 * len(runs)))
    for r, summary in enumerate(runs):
        run = load_run(summary["bag"])
        for c, t in enumerate(times):
            i = int(np.argmin(np.abs(run.joint_t - t)))
            sim.reset(run.q[i])
            axes[r][c].imshow(sim.render(360, 270))
            axes[r][c].set_axis_off()
            axes[r][c].set_title(f"{_label(summary)}, t = {run.joint_t[i]:.1f} s", fontsize=8)
    sim.close()
    _save(fig, out / "exp2_snapshots.png")


def experiment_3(out: Path, cfg: dict, how: dict) -> list[dict]:
    """External interaction: controller off, a push; no filter, agnostic, aware."""
    d = cfg["durations"][3]
    runs = [_run(out, f"exp3_{f}", how, cfg["plant"], scenario="push", filter=f,
                 gamma=50.0, duration=d) for f in ("none", "agnostic", "aware")]
    fig, axes = plt.subplots(len(runs), 2, figsize=(12, 3 * len(runs)), sharex=True)
    for r, s in enumerate(runs):
        run = load_run(s["bag"])
        t = run.truth_field("stamp_s")
        energy = run.truth_field("kinetic_energy")
        ax = axes[r][0]
        ax.plot(t, energy, label="K")
        ax.axhline(0.3, color="r", ls=":", label="K_max = 0.3 J")
        ax.fill_between(t, 0, energy.max() * 1.05 + 1e-9,
                        where=energy > 0.3 + ENERGY_TOLERANCE, color="r", alpha=0.12,
                        label=f"over the limit (+{ENERGY_TOLERANCE * 1e3:g} mJ)")
        ax.set_ylabel("kinetic energy [J]")
        ax.set_title(_label(s))
        ax = axes[r][1]
        operator = run.truth_field("external_power")
        ax.plot(t, operator, label="operator (true)")
        if len(run.status):
            safety = run.status_field("safety_power")
            ax.plot(run.status_field("stamp_s"), safety, label="filter")
            ax.plot(t[: len(safety)], operator[: len(safety)] + safety, "--", label="net")
        ax.set_ylabel("power [W]")
        for a in axes[r]:
            a.grid(alpha=0.3)
            a.legend(fontsize=8, loc="upper right")
    axes[-1][0].set_xlabel("time [s]")
    axes[-1][1].set_xlabel("time [s]")
    fig.suptitle("Experiment 3: a push with the controller off (K_max 0.3 J, gamma 50)")
    _save(fig, out / "exp3_interaction.png")
    return runs


def experiment_4(out: Path, cfg: dict, how: dict) -> tuple[list[dict], list[dict]]:
    """Kinetic energy error: K_max 0, constant unmodelled power; slope of K_ss vs P."""
    runs, fits = [], []
    for g in cfg["exp4_gammas"]:
        per_gamma = [_run(out, f"exp4_gamma{g:g}_P{p:g}", how, cfg["plant"],
                          scenario="power_injection", gamma=g, power=p,
                          duration=cfg["durations"][4])
                     for p in cfg["exp4_powers"]]
        runs += per_gamma
        # Theorem 2 against the net inflow: injected minus what friction takes
        powers = np.array([s["steady_net_power"] for s in per_gamma])
        steady = np.array([s["steady_kinetic_energy"] for s in per_gamma])
        slope, intercept = np.polyfit(powers, steady, 1)
        fits.append(dict(gamma=g, slope=float(slope), intercept=float(intercept),
                         expected=1.0 / g, ratio=float(slope * g),
                         injected_powers=[s["power"] for s in per_gamma],
                         net_powers=powers.tolist()))
    fig, ax = plt.subplots(figsize=(8, 5))
    for fit in fits:
        sel = [s for s in runs if s["gamma"] == fit["gamma"]]
        p = np.array([s["steady_net_power"] for s in sel])
        line = ax.plot(p, [s["steady_kinetic_energy"] for s in sel], "o")[0]
        grid = np.linspace(0, p.max(), 20)
        ax.plot(grid, fit["slope"] * grid + fit["intercept"], color=line.get_color(),
                label=f"gamma {fit['gamma']:g}: slope {fit['slope']:.4f} "
                      f"(1/gamma {fit['expected']:.4f})")
    ax.set(xlabel="net unmodelled power P_ext + P_friction [W]",
           ylabel="steady kinetic energy [J]",
           title="Experiment 4: K - K_max = P_ext / gamma (K_max = 0)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    _save(fig, out / "exp4_energy_error.png")
    return runs, fits


TCP, ELBOW = "panda_hand_tcp", "panda_link4"
CONTACT_RUNS = {  # name: (total K_max [J], contact points {frame: ISO/TS 15066 region})
    "exp5_none": (None, {}),
    "exp5_total": ("hand", {}),
    "exp5_contact": (1000.0, {TCP: "hand"}),
    # the elbow with a region whose limit (0.52 J) the step's elbow breaks (0.63 J)
    "exp5_two_points": (1000.0, {TCP: "hand", ELBOW: "lower_legs"}),
}
REFERENCE_REGIONS = {TCP: "hand", ELBOW: "lower_legs"}  # the ratios of the table


def experiment_5(out: Path, cfg: dict, how: dict) -> tuple[list[dict], list[dict]]:
    """Contact energy (beyond the paper): the 40 cm step with the total limit K_max = E
    against the contact limit E at the TCP (ISO/TS 15066 hand, E = 0.49 J), and with two
    points (TCP: hand, elbow: lower legs, 0.52 J). Energies recomputed from the bags; the
    time to 90 % of the step's travel."""
    from kecbf_ros.core.contact_energy import ISO_TS_15066_REGIONS
    from kecbf_ros.offline.analysis import contact_energies, travel_time

    hand = ISO_TS_15066_REGIONS["hand"].energy
    zero = [0.0] * 7
    # the plant's friction is the contact rows' uncertainty; the ideal plant has none
    uncertainty = {} if cfg["plant"] == "panda" else {"contact_torque_uncertainty": zero}
    runs, rows = [], []
    for name, (k_max, points) in CONTACT_RUNS.items():
        kwargs = dict(scenario="step", duration=cfg["durations"][5])
        if k_max is None:
            kwargs["filter"] = "none"
        else:
            kwargs["k_max"] = hand if k_max == "hand" else k_max
        overrides = dict(contact_frames=list(points), contact_body_regions=list(points.values()),
                         **uncertainty) if points else None
        summary = _run(out, name, how, cfg["plant"], filter_overrides=overrides, **kwargs)
        run = load_run(summary["bag"])
        energies = contact_energies(run, [TCP, ELBOW])
        row = dict(run=name, k_max=summary["k_max"], points=points,
                   time_to_90_percent_s=travel_time(run, axis=1, start=0.5, distance=0.4))
        for frame in (TCP, ELBOW):
            limit = ISO_TS_15066_REGIONS[points.get(frame, REFERENCE_REGIONS[frame])].energy
            row[frame] = dict(max_energy_J=float(energies[frame].max()), limit_J=limit,
                              max_ratio=float(energies[frame].max() / limit))
        runs.append(summary)
        rows.append(row)
        summary["contact_energies"] = {f: row[f] for f in (TCP, ELBOW)}
        summary["time_to_90_percent_s"] = row["time_to_90_percent_s"]
        summary["_series"] = (run.joint_t, energies)
    fig, axes = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    for s, row in zip(runs, rows, strict=True):
        t, energies = s.pop("_series")
        line, = axes[0].plot(t, energies[TCP], label=row["run"])
        axes[1].plot(t, energies[ELBOW], color=line.get_color(), label=row["run"])
    axes[0].axhline(hand, color="r", ls=":", label=f"hand limit {hand:g} J")
    elbow = ISO_TS_15066_REGIONS[REFERENCE_REGIONS[ELBOW]].energy
    axes[1].axhline(elbow, color="r", ls=":", label=f"lower legs limit {elbow:g} J")
    axes[0].set_ylabel("TCP contact energy [J]")
    axes[1].set(ylabel="elbow contact energy [J]", xlabel="time [s]")
    _finish(fig, axes, "Experiment 5: the step under a total vs a contact-energy limit",
            out / "exp5_contact_energy.png")
    return runs, rows


def _save(fig, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _table(runs: list[dict]) -> list[str]:
    lines = ["| run | filter | gamma [1/s] | K_max [J] | peak K [J] | time above K_max [s] | "
             "max safety power [W] | saturated / rate-limited steps | missed |",
             "|---|---|---|---|---|---|---|---|---|"]
    for s in runs:
        name = Path(s["bag"]).parent.name
        filtered = s["filter"] != "none"
        gamma = f"{s['gamma']:g}" if filtered else "-"
        power = f"{s['max_safety_power']:.2e}" if filtered else "-"
        lines.append(
            f"| {name} | {s['filter']} | {gamma} | {s['k_max']:g} | "
            f"{s['max_kinetic_energy']:.3f} | {s['time_above_limit_s']:.3f} | "
            f"{power} | {s['saturated_steps']} / {s['rate_limited_steps']} "
            f"| {s['missed_commands']} |")
    return lines


def run_all(out: Path, quick: bool = False, only: list[int] | None = None,
            how: dict | None = None, plant: str = "panda", robot: str = "panda") -> int:
    """The experiments; ``how``: the RunOptions of every run's transport (default: in
    process; ``{"compose": True}``, ``{}`` (processes) over DDS); ``robot``: the arm
    (config/robots/). Experiments 4 and 5 are the Panda's (the paper's velocity limiter,
    the Panda's contact frames); another arm runs 1 to 3 on its ``ideal`` plant."""
    how = {"transport": "inprocess"} if how is None else dict(how)
    wanted = set(only or [1, 2, 3, 4, 5, 6])
    if robot != "panda":
        how["robot"], plant = robot, "ideal"
        if wanted & {4, 5, 6}:
            print(f"kecbf experiments: {robot}: experiments 4 to 6 are the Panda's; running "
                  f"{sorted(wanted - {4, 5, 6}) or 'none'} on the ideal plant", flush=True)
        wanted -= {4, 5, 6}
    cfg = dict(QUICK if quick else FULL, plant=plant)
    out.mkdir(parents=True, exist_ok=True)
    start = time.monotonic()
    results: dict = {}
    lines = [f"# Experiments ({'quick' if quick else 'full'})", "",
             f"Run on {date.today().isoformat()} on {platform.node()} "
             f"({platform.machine()}, {platform.python_implementation()} "
             f"{platform.python_version()}); plant {plant}, mode lockstep, "
             f"{_how_text(how)}.", ""]
    for n, title, fn in ((1, "Step response", experiment_1), (2, "Contact loss", experiment_2),
                         (3, "External interaction", experiment_3)):
        if n in wanted:
            print(f"experiment {n}: {title}", flush=True)
            results[n] = fn(out, cfg, how)
            lines += [f"## {n}. {title}", "", *_table(results[n]), ""]
    if 4 in wanted:
        print("experiment 4: kinetic energy error", flush=True)
        runs, fits = experiment_4(out, cfg, how)
        results[4] = runs
        lines += ["## 4. Kinetic energy error (K_max = 0)", "",
                  "Slope of the steady K against the net unmodelled power (injected minus "
                  "what friction takes, both from sim/ground_truth).", "",
                  "| gamma [1/s] | fitted slope [J/W] | 1/gamma | slope x gamma | "
                  "intercept [J] | net power for P_ext = "
                  + ", ".join(f"{p:g}" for p in cfg["exp4_powers"]) + " W |",
                  "|---|---|---|---|---|---|"]
        lines += [f"| {f['gamma']:g} | {f['slope']:.5f} | {f['expected']:.5f} | "
                  f"{f['ratio']:.3f} | {f['intercept']:.2e} | "
                  + ", ".join(f"{p:.3f}" for p in f["net_powers"]) + " |" for f in fits]
        lines += ["", *_table(runs), ""]
        (out / "exp4_fits.json").write_text(json.dumps(fits, indent=2) + "\n")
    if 5 in wanted:
        print("experiment 5: contact energy", flush=True)
        runs, rows = experiment_5(out, cfg, how)
        results[5] = runs
        by_name = {r["run"]: r for r in rows}
        ratio = by_name["exp5_total"]["time_to_90_percent_s"] / \
            by_name["exp5_contact"]["time_to_90_percent_s"]
        lines += ["## 5. Contact energy (ISO/TS 15066 hand at the TCP, E = 0.49 J)", "",
                  "Energies along each point's motion, recomputed from the bags (links' "
                  "mass matrix); time from the step (0.5 s) to 90 % of its 40 cm travel.", "",
                  "| run | total K_max [J] | contact limits | TCP peak [J] (/ hand 0.49) | "
                  "elbow peak [J] (/ lower legs 0.52) | time to 90 % [s] |",
                  "|---|---|---|---|---|---|"]
        for r in rows:
            limits = ", ".join(f"{f} {g}" for f, g in r["points"].items()) or "-"
            lines.append(
                f"| {r['run']} | {r['k_max']:g} | {limits} | "
                f"{r[TCP]['max_energy_J']:.3f} ({r[TCP]['max_ratio']:.3f}) | "
                f"{r[ELBOW]['max_energy_J']:.3f} ({r[ELBOW]['max_ratio']:.3f}) | "
                f"{r['time_to_90_percent_s']:.3f} |")
        lines += ["", f"Time to 90 % under the total limit / under the contact limit: "
                      f"{ratio:.2f}.", "", *_table(runs), ""]
        (out / "exp5_contact.json").write_text(json.dumps(rows, indent=2) + "\n")
    if 6 in wanted:
        from kecbf_ros.bringup.collision_experiment import experiment_6

        print("experiment 6: a collision (ISO/TS 15066)", flush=True)
        runs, rows = experiment_6(out, _run, cfg, how)
        results[6] = runs
        lines += ["## 6. A collision (ISO/TS 15066 body regions at the wrist)", "",
                  "The step's motion with a body region in the wrist's way; the impact from "
                  "first contact to the first zero of the relative normal velocity; the "
                  "body's energy is its kinetic energy and the pad's.", "", *rows, ""]
    all_runs = [s for rs in results.values() for s in rs]
    worst = max((s["max_safety_power"] for s in all_runs if s["filter"] != "none"),
                default=0.0)
    lines += [f"Largest safety power over all filtered runs: {worst:.3e} W (must be <= 0).",
              f"Wall time: {time.monotonic() - start:.0f} s.", ""]
    (out / "results.md").write_text("\n".join(lines))
    (out / "summaries.json").write_text(json.dumps(all_runs, indent=2) + "\n")
    print(f"kecbf experiments: wrote {out / 'results.md'} and the figures in {out}")
    return 0


def demo(out: Path, robot: str = "panda") -> int:
    """make demo: experiment 1 (step response) with the filter on (gamma 10) and off."""
    out.mkdir(parents=True, exist_ok=True)
    how, plant = ({}, "panda") if robot == "panda" else ({"robot": robot}, "ideal")
    print(f"kecbf demo: experiment 1 (the step, K_max 1 J) on {robot}, three processes + "
          "recorder, lockstep", flush=True)
    runs = [_run(out, "filter_off", how, plant, scenario="step", filter="none"),
            _run(out, "filter_on", how, plant, scenario="step", filter="agnostic", gamma=10.0)]
    fig, ax = plt.subplots(figsize=(9, 4))
    for s in runs:
        run = load_run(s["bag"])
        ax.plot(run.truth_field("stamp_s"), run.truth_field("kinetic_energy"), label=_label(s))
    ax.axhline(1.0, color="r", ls=":", label="K_max = 1 J")
    ax.set(xlabel="time [s]", ylabel="kinetic energy [J]",
           title="Step response: kinetic energy with and without the safety filter")
    ax.grid(alpha=0.3)
    ax.legend()
    _save(fig, out / "kinetic_energy.png")
    print("kecbf demo: done. Outputs:")
    for s in runs:
        print(f"  {_label(s):<22} bag {s['bag']}  summary {Path(s['bag']).parent}/summary.json"
              f"  peak K {s['max_kinetic_energy']:.3f} J, {s['steps']} steps, "
              f"{s['missed_commands']} missed")
    print(f"  comparison plot        {out / 'kinetic_energy.png'}")
    return 0
