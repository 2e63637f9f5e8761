"""What the Atari oracle sees under random play, per game: the figures its penalty is sized by.

For each of the paper's games, ``--steps`` steps of uniformly random actions in the agent's
env (seeded): the raw score and the clipped score per step, lives lost and game overs, the
oracle's reward per step (clipped score minus ``LIFE_LOSS_PENALTY`` per life lost, Pong
exempt), and the distribution of the clipped score summed over the paper's 25-step clips
(the share of clips reaching 1, 2 and 3: a death outweighs a clip's score unless the clip
scores at least the penalty). One line per game, then a ``key=value`` line. Example::

    python tools/bench/atari_oracle.py --steps 4000
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))


def main(argv: list[str] | None = None) -> dict[str, float]:
    from fakes import Spy

    from prefdist.envs import TRUE_REWARD_KEY
    from prefdist.envs.atari import (
        ATARI_GAMES,
        GAME_OVER_KEY,
        LIFE_LOSS_PENALTY,
        LIFE_LOST_KEY,
        make_atari_env,
    )

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--clip", type=int, default=25, help="clip length in steps (the paper's 25)")
    args = p.parse_args(argv)
    figures: dict[str, float] = {}
    print(f"penalty {LIFE_LOSS_PENALTY} per life lost; {args.steps} random steps per game, "
          f"{args.clip}-step clips")
    for game in ATARI_GAMES:
        env = make_atari_env(game, seed=args.seed)
        spy = Spy.below(env)
        env.reset()
        env.action_space.seed(args.seed)
        started = time.perf_counter()
        raw, lost, over, oracle = [], 0, 0, []
        for _ in range(args.steps):
            _, _, _, _, info = env.step(env.action_space.sample())
            raw.append(spy.last_reward)
            lost += bool(spy.last_info[LIFE_LOST_KEY])
            over += bool(spy.last_info[GAME_OVER_KEY])
            oracle.append(info[TRUE_REWARD_KEY])
        env.close()
        clipped = np.clip(np.asarray(raw), -1, 1)
        n = len(clipped) // args.clip * args.clip
        sums = clipped[:n].reshape(-1, args.clip).sum(axis=1)
        row = {"raw_per_step": float(np.mean(raw)), "clipped_per_step": float(clipped.mean()),
               "lives_lost_per_1k": 1000 * lost / args.steps, "game_overs": over,
               "oracle_per_step": float(np.mean(oracle)),
               "clips_ge1": float((sums >= 1).mean()), "clips_ge2": float((sums >= 2).mean()),
               "clips_ge3": float((sums >= 3).mean()), "clip_max": float(sums.max())}
        print(f"{game:15s} " + " ".join(f"{k}={v:.4g}" for k, v in row.items())
              + f" ({time.perf_counter() - started:.0f} s)", flush=True)
        figures.update({f"{game}_{k}": v for k, v in row.items()})
    print(" ".join(f"{k}={v:.4g}" for k, v in figures.items()))
    return figures


if __name__ == "__main__":
    main()
