"""``bench.md``: the figures of one ``kecbf bench`` report as the table docs/benchmarks.md
carries, so that the docs' numbers are a command's output."""


def _us(figures: dict) -> str:
    return f"{figures['p50_us']:.0f} / {figures['p99_us']:.0f}"


def _x(value) -> str:
    return "-" if value is None else f"{value:.3g}"


def _loop(run: dict) -> str:
    """A realtime run's loop figures in one cell."""
    if "refused" in run:
        return f"refused ({run['refused']})"
    return (f"{_x(run['realtime_factor'])} x, p50 / p99 {_x(run['command_latency_ms_p50'])} / "
            f"{_x(run['command_latency_ms_p99'])} ms, fresh {_x(run['fresh_command_fraction'])}"
            f", {run['commands_without_nominal']} without a nominal, "
            f"{run['recorder_lost_messages']} lost")


def markdown(report: dict) -> str:
    """The report's table (markdown)."""
    floors = report["relay_floor"]
    versus = report["versus_floor"]
    rows = [f"`kecbf bench`, {report['date']}, {report['machine']}.", "",
            "| what | figure |", "|---|---|"]
    reference = report.get("compute_all_terms_us")
    if reference:
        rows.append(f"| Pinocchio's computeAllTerms (the reference), p50 [us] | "
                    f"{reference:.1f} |")
    for name, figures in report["filter_step"].items():
        ratio = figures.get("over_compute_all_terms")
        rows.append(f"| filter step `{name}`, p50 / p99 [us] | {_us(figures)}"
                    f"{'' if ratio is None else f' ({ratio:g} x computeAllTerms)'} |")
    stacked = report["stacked_qp"]
    rows.append(f"| stacked QP (total + two contact rows + box), p50 / p99 [us]: as the "
                f"filter solves it; by OSQP alone | {_us(stacked)}; {_us(stacked['osqp_only'])} |")
    relay = report["filter_vs_relay"]
    rows.append(f"| state -> command, a filter process / the project's bare relay / a "
                f"plain rclpy relay, p50 [ms] | {_x(relay['filter']['p50_ms'])} / "
                f"{_x(relay['relay']['p50_ms'])} / "
                f"{_x(relay.get('plain_relay', {}).get('p50_ms'))} "
                f"({_x(relay.get('p50_ratio_filter_to_relay'))} x, "
                f"{_x(relay.get('p50_ratio_filter_to_plain_relay'))} x) |")
    for when in ("before", "after"):
        floor = floors[when]
        rows.append(f"| relay floor {when} the stack's runs: lockstep; realtime | "
                    f"{_x(floor['lockstep']['realtime_factor'])} x; "
                    f"{_loop_floor(floor['realtime'])} |")
    for name, run in report["stack_lockstep"].items():
        figure = run.get("refused") and f"refused ({run['refused']})" or \
            f"{_x(run['realtime_factor'])} x ({_x(versus.get(f'lockstep_{name}'))} of the floor)"
        if name == "inprocess" and not run.get("refused"):
            figure += (f"; {_x(run['versus_processes'])} x the processes' speed, "
                       f"{_x(run['versus_processes_whole_command'])} x as whole commands")
        rows.append(f"| lockstep step scenario, {name.replace('_', ' ')} | {figure} |")
    env = report.get("gym_env")
    if env:
        cells = "; ".join(
            f"{name} ({env[name]['active_share']:.0%} active): {env[name]['one_env_steps_per_s']:g}"
            f" / {env[name]['vector_steps_per_s']:g} ({env[name]['vector_speedup']:g} x)"
            for name in ("inactive", "active"))
        rows.append(f"| `kecbf/PandaReach-v0` ({env['frame_skip']} control periods a step): "
                    f"env steps per second, one env / AsyncVectorEnv of {env['vector_envs']}, "
                    f"the filter mostly inactive; active | {cells} |")
    sweep = report.get("sweep")
    if sweep:
        rows.append(f"| `kecbf sweep`, {sweep['cases']} cases of {sweep['duration_s']:g} s: 1 "
                    f"worker / 2 workers [s] | {sweep['wall_s_1_workers']:g} / "
                    f"{sweep['wall_s_2_workers']:g} ({sweep['speedup']:g} x); as fresh "
                    f"commands {sweep['command_wall_s_1_workers']:g} / "
                    f"{sweep['command_wall_s_2_workers']:g} ({sweep['command_speedup']:g} x) |")
        floors = [sweep[f"parallel_floor_{when}"] for when in ("before", "after")]
        each = [f"{f['two_over_one']:g} x ({', '.join(f'{r:g}' for r in f['rounds'])})"
                for f in floors]
        rows.append("| parallel floor before / after the sweeps: two busy processes at once "
                    f"over one alone, the median of {len(floors[0]['rounds'])} rounds (each "
                    f"round) | {' / '.join(each)}; the sweep's two workers over their mean: "
                    f"{sweep['speedup_over_parallel_floor']:g} |")
    median = report["stack_realtime"]
    default = "realtime, `--scheduling batch` (default)" + (
        f", the median of {median['runs']} runs (fresh "
        f"{' / '.join(_x(f) for f in median['fresh_command_fractions'])}, p99 "
        f"{' / '.join(_x(p) for p in median['command_latency_ms_p99s'])} ms)"
        if "runs" in median else "")
    for key, label in (("stack_realtime", default),
                       ("stack_realtime_normal_scheduling", "realtime, `--scheduling normal`"),
                       ("stack_realtime_fifo", "realtime, `--realtime-priority 50`"),
                       ("stack_realtime_ideal", "realtime, plant `ideal`")):
        if key in report:
            run = report[key]
            peak = "" if "refused" in run else \
                f", peak K {_x(run.get('max_kinetic_energy'))} J"
            rows.append(f"| {label} | {_loop(run)}{peak} |")
    math = report.get("cycle_math")
    if math:
        rows.append(f"| math on a lockstep cycle's path (sim {math['sim']['min_us']:.0f}, "
                    f"then controller {math['controller']['min_us']:.0f} or prepare "
                    f"{math['filter_prepare']['min_us']:.0f}, then step "
                    f"{math['filter_step']['min_us']:.0f}), minima [us] | "
                    f"{math['cycle_us']:.0f} |")
        if "controller_p50_us" in math:
            rows.append(f"| controller step p50 [us]; the sim's step with what it "
                        f"publishes over `mj_step` alone ({math['mj_step']['min_us']:.0f} us)"
                        f" | {math['controller_p50_us']:.0f}; "
                        f"{math['sim_over_mj_step']:.3g} x |")
    bound = report.get("lockstep_bound")
    if bound:
        rows.append(f"| lockstep at best: the floor's cycle {bound['floor_cycle_ms']:.3g} ms + "
                    f"that math {bound['math_cycle_ms']:.3g} ms | {_x(bound['realtime_factor'])}"
                    f" x ({_x(bound['of_the_floor'])} of the floor; the stack runs at "
                    f"{_x(bound['stack_of_the_bound'])} of it) |")
    if report.get("targets"):
        rows += ["", "| target | this run | met |", "|---|---|---|"]
        for t in report["targets"]:
            met = "-" if t["met"] is None else ("yes" if t["met"] else "no")
            figure = "-" if t["figure"] is None else f"{t['figure']:.4g}"
            rows.append(f"| {t['what']} {t['target']} | {figure} | {met} |")
    return "\n".join(rows) + "\n"


def _loop_floor(run: dict) -> str:
    return (f"{_x(run['realtime_factor'])} x, answered {_x(run['answered'])}, p50 / p99 "
            f"{_x(run['command_latency_ms_p50'])} / {_x(run['command_latency_ms_p99'])} ms, "
            f"fresh {_x(run['fresh_command_fraction'])}")
