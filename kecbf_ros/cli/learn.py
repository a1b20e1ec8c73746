"""``kecbf train``: the reach policy trained with the filter in the loop and without it."""

import argparse
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser("train", help="train a reach policy by CMA-ES with the filter and "
                                     "without it (kecbf/Reach-v0): policies, train.png")
    p.add_argument("--out", default="runs/train")
    p.add_argument("--robot", default="panda", help="the arm (config/robots/NAME.yaml)")
    p.add_argument("--filter", choices=["agnostic", "aware"], default="agnostic",
                   help="the filter of the filtered run (the other runs without)")
    p.add_argument("--k-max", type=float, default=0.3, help="[J] (default 0.3)")
    p.add_argument("--gamma", type=float, default=10.0, help="[1/s] (default 10)")
    p.add_argument("--generations", type=int, default=20)
    p.add_argument("--population", type=int, default=8)
    p.add_argument("--goals", type=int, default=2,
                   help="episodes each candidate is scored on, per generation")
    p.add_argument("--evaluation-goals", type=int, default=8,
                   help="episodes of the final policy on goals no generation saw")
    p.add_argument("--episode", type=float, default=1.5, help="[s] of sim time an episode")
    p.add_argument("--workers", type=int, default=1, help="processes scoring candidates")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_train)


def cmd_train(args: argparse.Namespace) -> int:
    from kecbf_ros.envs.train import TrainOptions, train_both
    from kecbf_ros.errors import KecbfError

    for name in ("generations", "population", "goals", "evaluation_goals", "workers"):
        if getattr(args, name) < 1:
            raise KecbfError(f"--{name.replace('_', '-')} {getattr(args, name)}: must be >= 1")
    opts = TrainOptions(robot=args.robot, filter=args.filter, k_max=args.k_max,
                        gamma=args.gamma, generations=args.generations,
                        population=args.population, goals=args.goals,
                        evaluation_goals=args.evaluation_goals, episode_s=args.episode,
                        workers=args.workers, seed=args.seed)
    try:
        train_both(Path(args.out), opts)
    except ValueError as err:  # the environment's refusal of an option
        raise KecbfError(str(err)) from None
    return 0
