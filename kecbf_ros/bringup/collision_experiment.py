"""Experiment 6 (beyond the paper): a real collision in the sim. The step's motion with an
ISO/TS 15066 body region in the wrist's way (``kecbf run --scenario collision``), for the
regions that permit transient contact, each with the filter off, with the total limit
(K_max = the region's permissible energy: the contact energy is then under it by
Cauchy-Schwarz, conservatively) and with the contact-point limit at the wrist from the
region's preset; and the chest at several step sizes (impact speeds). What the body took,
from the sim's ground truth (offline/collision_analysis.py), against ISO's F_max and E."""

import json
from pathlib import Path

from kecbf_ros.offline.analysis import load_run
from kecbf_ros.offline.plots import plt

REGIONS = ("chest", "lower_arm", "hand")
MODES = ("none", "total", "contact")
STEPS = (0.25, 0.4, 0.55)  # [m] the step sizes of the speed sweep (the chest)


def collision_runs(out: Path, run, how: dict, plant: str, duration: float,
                   regions=REGIONS, steps=STEPS) -> list[dict]:
    """Every run's summary (``run``: experiments._run), with its region, mode and step."""
    from kecbf_ros.core.contact_energy import ISO_TS_15066_REGIONS

    runs = []
    cases = [(r, m, 0.4) for r in regions for m in MODES]
    cases += [("chest", m, s) for s in steps if s != 0.4 for m in ("none", "contact")]
    for region, mode, step in cases:
        name = f"exp6_{region}_{mode}" + (f"_step{step:g}" if step != 0.4 else "")
        overrides = {"collision_region": region}
        kwargs = dict(scenario="collision", duration=duration)
        filter_overrides = None
        if mode == "none":
            kwargs["filter"] = "none"
        elif mode == "total":  # no contact row: the total limit alone
            kwargs["k_max"] = ISO_TS_15066_REGIONS[region].energy
            filter_overrides = dict(contact_frames=[], contact_body_regions=[])
        summary = run(out, name, how, plant, filter_overrides=filter_overrides,
                      sim_overrides=overrides,
                      controller_overrides={"square_step": step}, **kwargs)
        summary.update(mode=mode, step_m=step)
        runs.append(summary)
    return runs


def plot_region(runs: list[dict], region: str, path: Path) -> None:
    """Contact force and the body's energy over time for the region's three modes, ISO's
    F_max and E as lines."""
    mine = [s for s in runs if s["collision_region"] == region and s["step_m"] == 0.4]
    fig, axes = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    for s in mine:
        run = load_run(s["bag"])
        t = run.truth_field("stamp_s")
        line, = axes[0].plot(t, run.truth_field("contact_force"), label=s["mode"])
        axes[1].plot(t, run.truth_field("body_energy"), color=line.get_color(),
                     label=s["mode"])
    first = mine[0]
    axes[0].axhline(first["iso_max_force"], color="r", ls=":",
                    label=f"ISO F_max {first['iso_max_force']:g} N")
    axes[1].axhline(first["iso_max_energy"], color="r", ls=":",
                    label=f"ISO E {first['iso_max_energy']:g} J")
    starts = [s["impact_s"] for s in mine if s["impact_s"] is not None]
    if starts:
        axes[1].set_xlim(min(starts) - 0.1, min(starts) + 0.5)
    axes[0].set_ylabel("contact force [N]")
    axes[1].set(ylabel="body's energy (kinetic + pad) [J]", xlabel="time [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
    axes[0].set_title(f"Experiment 6: the wrist hits a {region.replace('_', ' ')} "
                      f"(ISO/TS 15066: m_H {first['body_mass_kg']:g} kg, "
                      f"k {first['body_stiffness_N_per_m'] / 1e3:g} kN/m)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _cell(value, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def table(runs: list[dict]) -> list[str]:
    """The experiment's table: per run, the impact against ISO."""
    lines = ["| region | filter | step [m] | closing speed [m/s] | arm's energy at impact [J] "
             "| arm's effective mass [kg] | peak force [N] (ISO F_max) | body's energy [J] "
             "(ISO E) | pad's F^2/2k [J] | two-body 1/2 mu v^2 [J] | within ISO | body's energy "
             "over the whole contact [J] | force after [N] |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in runs:
        force, energy = s["max_impact_force"], s["max_body_energy"]
        whole = s["max_body_energy_contact"]
        within = "no contact" if force is None else "yes" if (
            force <= s["iso_max_force"] and energy <= s["iso_max_energy"]) else "**no**"
        lines.append(
            f"| {s['collision_region']} | {s['mode']} | {s['step_m']:g} | "
            f"{_cell(s['closing_speed_m_s'])} | {_cell(s['arm_energy_at_impact'])} | "
            f"{_cell(s['arm_effective_mass_kg'], 2)} | {_cell(force, 0)} "
            f"({s['iso_max_force']:g}) | {_cell(energy)} ({s['iso_max_energy']:g}) | "
            f"{_cell(s['max_pad_energy'])} | {_cell(s['two_body_energy'])} | {within} | "
            f"{_cell(whole)} | {_cell(s['quasi_static_force'], 1)} |")
    return lines


def experiment_6(out: Path, run, cfg: dict, how: dict) -> tuple[list[dict], list[str]]:
    """The runs, a figure per region, the table's lines (results.md) and exp6_collision.json."""
    quick = cfg["durations"][6] < 2.0
    regions = ("chest",) if quick else REGIONS
    runs = collision_runs(out, run, how, cfg["plant"], cfg["durations"][6], regions,
                          steps=(0.4,) if quick else STEPS)
    for region in regions:
        plot_region(runs, region, out / f"exp6_collision_{region}.png")
    keys = ("collision_region", "mode", "step_m", "impact_s", "impact_end_s",
            "closing_speed_m_s", "arm_energy_at_impact", "arm_effective_mass_kg",
            "max_impact_force", "max_body_energy", "contact_end_s", "max_body_energy_contact",
            "max_pad_energy", "two_body_energy", "two_body_force",
            "max_contact_force", "quasi_static_force", "iso_max_force", "iso_max_energy",
            "max_kinetic_energy", "k_max")
    (out / "exp6_collision.json").write_text(json.dumps(
        [{k: s[k] for k in keys} for s in runs], indent=2) + "\n")
    return runs, table(runs)
