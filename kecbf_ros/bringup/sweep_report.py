"""What ``kecbf sweep`` draws from its results: the excess over K_max as a heatmap
(K_max x gamma) per plant, the peak against K_max, and the spec's table (table.md)."""

import math
from pathlib import Path


def _number(text) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        return math.nan


def _plant(row: dict) -> str:
    return row.get("sim.plant") or "panda"


def write_figures(rows: list[dict], out: Path) -> list[str]:
    """The figures the rows allow (K_max and gamma each with two values or more for the
    heatmaps); their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    ok = [r for r in rows if not r.get("error") and r.get("k_max") not in (None, "")]
    paths = []
    k_values = sorted({_number(r["k_max"]) for r in ok})
    g_values = sorted({_number(r.get("gamma")) for r in ok if r.get("gamma") not in (None, "")})
    if len(k_values) >= 2 and len(g_values) >= 2:
        for plant in sorted({_plant(r) for r in ok}):
            grid = np.full((len(g_values), len(k_values)), np.nan)
            for r in (r for r in ok if _plant(r) == plant):
                i, j = g_values.index(_number(r["gamma"])), k_values.index(_number(r["k_max"]))
                grid[i, j] = np.fmax(grid[i, j], _number(r["max_energy_excess"]))
            fig, ax = plt.subplots(figsize=(6, 4.5))
            image = ax.imshow(grid, origin="lower", cmap="magma_r", aspect="auto")
            ax.set(xticks=range(len(k_values)), xticklabels=[f"{k:g}" for k in k_values],
                   yticks=range(len(g_values)), yticklabels=[f"{g:g}" for g in g_values],
                   xlabel="K_max [J]", ylabel="gamma [1/s]",
                   title=f"largest excess over K_max [J], plant {plant}")
            for (i, j), v in np.ndenumerate(grid):
                ax.text(j, i, "" if np.isnan(v) else f"{v:.3f}", ha="center", va="center",
                        fontsize=8, color="tab:blue")
            fig.colorbar(image, ax=ax, label="J")
            paths.append(_save(fig, out / f"excess_heatmap_{plant}.png"))
    if ok:
        fig, ax = plt.subplots(figsize=(6, 4.5))
        for plant in sorted({_plant(r) for r in ok}):
            mine = [r for r in ok if _plant(r) == plant]
            ax.scatter([_number(r["k_max"]) for r in mine],
                       [_number(r["max_kinetic_energy"]) for r in mine], label=plant, alpha=0.7)
        top = max(k_values) * 1.1
        ax.plot([0, top], [0, top], "r:", label="peak = K_max")
        ax.set(xlabel="K_max [J]", ylabel="peak kinetic energy [J]",
               title="peak kinetic energy against K_max, every case")
        ax.grid(alpha=0.3)
        ax.legend()
        paths.append(_save(fig, out / "peak_vs_k_max.png"))
    return paths


def _save(fig, path: Path) -> str:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def write_table(rows: list[dict], table: dict, out: Path) -> Path:
    """table.md: one row per value of ``rows`` keys, one column per value of the
    ``columns`` key, each cell the ``aggregate`` (max by default) of ``value`` over the
    cases in it; a failed case's cell says so."""
    row_keys, column = list(table.get("rows") or []), table.get("columns")
    value, pick = table.get("value", "max_kinetic_energy"), table.get("aggregate", "max")
    aggregate = {"max": max, "min": min}[pick]
    columns = list(dict.fromkeys(str(r.get(column, "")) for r in rows))
    cells: dict = {}
    for r in rows:
        key = tuple(str(r.get(k, "")) for k in row_keys)
        cell = cells.setdefault(key, {}).setdefault(str(r.get(column, "")), [])
        cell.append(math.nan if r.get("error") else _number(r.get(value)))
    lines = [f"{pick} of `{value}` over the cases of each cell", "",
             "| " + " | ".join([*row_keys, *columns]) + " |",
             "|" + "---|" * (len(row_keys) + len(columns))]
    for key, by_column in cells.items():
        shown = []
        for c in columns:
            values = by_column.get(c, [])
            shown.append("failed" if any(math.isnan(v) for v in values) else
                         f"{aggregate(values):.3f}" if values else "")
        lines.append("| " + " | ".join([*key, *shown]) + " |")
    path = out / "table.md"
    path.write_text("\n".join(lines) + "\n")
    return path
