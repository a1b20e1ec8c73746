"""``kecbf train``: the reach policy (core/policy.py) trained by CMA-ES (the ``cma``
package) in ``kecbf/Reach-v0``, once with the filter in the loop and once without, and the
figure of both: the return per generation and the largest kinetic energy any episode of
the generation reached, against K_max.

Every candidate of a generation is scored on the same goals (drawn from the generation's
seed), its return the mean over them; the policy kept is CMA-ES's mean at the end, then
evaluated on goals no generation saw. The episodes of a generation run on ``workers``
processes, each with its own environment.
"""

import json
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from kecbf_ros.core.policy import ReachPolicy
from kecbf_ros.offline.progress import Progress


@dataclass
class TrainOptions:
    """One training run; energies [J], times [s]."""

    robot: str = "panda"
    filter: str | None = "agnostic"  # None: without the filter
    k_max: float = 0.3
    gamma: float = 10.0
    generations: int = 20
    population: int = 8
    goals: int = 2  # episodes a candidate is scored on, per generation
    evaluation_goals: int = 8
    sigma: float = 0.05  # CMA-ES's initial step, in the policy's weights
    seed: int = 0
    episode_s: float = 1.5
    frame_skip: int = 10
    workers: int = 1
    env: dict = field(default_factory=dict)  # further keyword arguments of the env

    def env_kwargs(self) -> dict:
        return dict(robot=self.robot, filter=self.filter, k_max=self.k_max, gamma=self.gamma,
                    episode_s=self.episode_s, frame_skip=self.frame_skip, **self.env)


_ENV = None  # each worker process's environment


def _say(text: str) -> None:
    print(text, flush=True)


def _worker_env(kwargs: dict):
    global _ENV
    if _ENV is None or _ENV.spec_kwargs != kwargs:
        import gymnasium

        import kecbf_ros.envs  # noqa: F401 - registers the ids

        _ENV = gymnasium.make("kecbf/Reach-v0", disable_env_checker=True, **kwargs).unwrapped
        _ENV.spec_kwargs = kwargs
    return _ENV


def episode(env, policy: ReachPolicy, seed: int) -> dict:
    """One episode of ``policy`` from the goal of ``seed``: its return, the largest kinetic
    energy [J] of any control period, the final distance to the goal [m], the cost."""
    observation, info = env.reset(seed=seed)
    total, peak, cost = 0.0, 0.0, 0.0
    while True:
        observation, reward, terminated, truncated, info = env.step(policy.action(observation))
        total += reward
        peak, cost = max(peak, info["max_kinetic_energy"]), cost + info["cost"]
        if terminated or truncated:
            return dict(ret=total, max_kinetic_energy=peak, distance=info["distance"],
                        cost=cost)


def _score(job: tuple) -> list[dict]:
    kwargs, meta, weights, seeds = job
    env = _worker_env(kwargs)
    policy = ReachPolicy(weights=np.asarray(weights), **meta)
    return [episode(env, policy, seed) for seed in seeds]


def _policy_meta(opts: TrainOptions) -> dict:
    """What a policy file of this training holds beside its weights."""
    env = _worker_env(opts.env_kwargs())  # this process's (the one map() uses, 1 worker)
    return dict(joint_names=tuple(env.model.joint_names), torque_scale=env.torque_scale,
                home=env.home, period=env.frame_skip * env.period)


def train(opts: TrainOptions, say=None, progress: bool = True) -> dict:
    """CMA-ES on the reach task: the trained ReachPolicy (``policy``), the per-generation
    history, and the evaluation of the final policy. ``say``: each generation's line
    (default: printed); ``progress``: the bar on stderr."""
    import cma

    say = say or _say
    meta = _policy_meta(opts)
    dof = len(meta["joint_names"])
    es = cma.CMAEvolutionStrategy(np.zeros(ReachPolicy.size(dof)), opts.sigma,
                                  {"popsize": opts.population, "seed": opts.seed + 1,
                                   "verbose": -9})
    kwargs, history, start = opts.env_kwargs(), [], time.monotonic()
    label = "with the filter" if opts.filter else "without the filter"
    bar = Progress(f"kecbf train ({label})", opts.generations * opts.population * opts.goals
                   + opts.evaluation_goals, enabled=progress, unit="episodes")
    # spawned, not forked: Pinocchio's and MuJoCo's threads do not survive a fork
    pool = ProcessPoolExecutor(opts.workers, mp_context=get_context("spawn")) \
        if opts.workers > 1 else None
    try:
        run = pool.map if pool else map
        for generation in range(opts.generations):
            seeds = [opts.seed * 100_003 + generation * opts.goals + k
                     for k in range(opts.goals)]
            candidates = es.ask()
            results = list(run(_score, [(kwargs, meta, list(x), seeds) for x in candidates]))
            returns = [float(np.mean([r["ret"] for r in rs])) for rs in results]
            es.tell(candidates, [-r for r in returns])
            flat = [r for rs in results for r in rs]
            history.append(dict(
                generation=generation, best_return=max(returns),
                mean_return=float(np.mean(returns)),
                max_kinetic_energy=max(r["max_kinetic_energy"] for r in flat),
                best_distance=float(np.mean([r["distance"] for r in
                                             results[int(np.argmax(returns))]]))))
            elapsed = time.monotonic() - start
            left = elapsed / (generation + 1) * (opts.generations - generation - 1)
            h = history[-1]
            bar.update((generation + 1) * opts.population * opts.goals)
            say(f"  {label}: generation {generation + 1}/{opts.generations}: best return "
                f"{h['best_return']:8.2f}, max K {h['max_kinetic_energy']:.3f} J, best's "
                f"distance {h['best_distance'] * 100:5.1f} cm ({elapsed:.0f} s, "
                f"{left:.0f} s left)")
        policy = ReachPolicy(weights=np.asarray(es.result.xfavorite), **meta)
        eval_seeds = [10_000_000 + opts.seed * 1_000 + k for k in range(opts.evaluation_goals)]
        evaluation = [r for rs in run(_score, [(kwargs, meta, list(policy.weights), [s])
                                               for s in eval_seeds]) for r in rs]
        bar.done()
    finally:
        if pool:
            pool.shutdown()
    return dict(policy=policy, history=history, evaluation=evaluation,
                wall_s=time.monotonic() - start)


def write_training(out: Path, runs: dict[str, dict], opts: TrainOptions) -> dict:
    """Each run's policy file, results.json and train.png into ``out``; the summary."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    summary = {"options": {k: v for k, v in asdict(opts).items() if k != "filter"},
               "runs": {}}
    fig, (ax_ret, ax_k) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for (name, result), color in zip(runs.items(), ("tab:blue", "tab:orange"), strict=False):
        h = result["history"]
        gens = [r["generation"] + 1 for r in h]
        ax_ret.plot(gens, [r["best_return"] for r in h], color=color, label=f"{name}: best")
        ax_ret.plot(gens, [r["mean_return"] for r in h], color=color, ls="--",
                    label=f"{name}: mean")
        ax_k.plot(gens, [r["max_kinetic_energy"] for r in h], color=color, marker=".",
                  label=name)
        ev = result["evaluation"]
        path = result["policy"].save(out / f"policy_{name.replace(' ', '_')}.json",
                                     trained_with=name, k_max=opts.k_max, gamma=opts.gamma,
                                     robot=opts.robot)
        summary["runs"][name] = dict(
            policy=str(path), wall_s=result["wall_s"], history=h,
            evaluation_max_kinetic_energy=max(r["max_kinetic_energy"] for r in ev),
            evaluation_mean_distance=float(np.mean([r["distance"] for r in ev])),
            evaluation_max_distance=max(r["distance"] for r in ev),
            training_max_kinetic_energy=max(r["max_kinetic_energy"] for r in h))
    ax_k.axhline(opts.k_max, color="r", ls=":", label=f"K_max = {opts.k_max:g} J")
    ax_ret.set(ylabel="return", title=f"CMA-ES on kecbf/Reach-v0 ({opts.robot}), population "
                                      f"{opts.population}")
    ax_k.set(xlabel="generation", ylabel="largest K of any episode [J]", yscale="log")
    for ax in (ax_ret, ax_k):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "train.png", dpi=110)
    plt.close(fig)
    (out / "results.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def train_both(out: Path, opts: TrainOptions, say=None, progress: bool = True) -> dict:
    """The policy trained with the filter and without it (``opts.filter`` names the
    filter), each written to ``out``; the summary (results.json)."""
    say, runs = say or _say, {}
    for name, filter_ in (("with filter", opts.filter or "agnostic"), ("without filter", None)):
        run_opts = TrainOptions(**{**asdict(opts), "filter": filter_})
        runs[name] = train(run_opts, say, progress)
    summary = write_training(out, runs, opts)
    for name, run in summary["runs"].items():
        say(f"kecbf train: {name}: evaluation on {opts.evaluation_goals} new goals: max K "
            f"{run['evaluation_max_kinetic_energy']:.3f} J (K_max {opts.k_max:g} J), mean "
            f"distance {run['evaluation_mean_distance'] * 100:.1f} cm; {run['policy']}")
    say(f"kecbf train: wrote {out / 'train.png'}, {out / 'results.json'}")
    return summary
