"""examples/sb3_ppo.py end to end, on a small budget: `prefdist serve pendulum` in a
subprocess with its synthetic oracle, Stable-Baselines3 PPO stepping through
PreferenceVecEnv on r̂ alone, then the trained policy's true return against the random
policy's on the same episode seeds (both measured here). Skipped without SB3."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")

from prefdist.integrations.runs import labels_in, serve_run

pytestmark = pytest.mark.usefixtures("one_torch_thread")

ROOT = Path(__file__).resolve().parent.parent
STEPS = 40_960  # 10 PPO updates of 4 x 1024 steps
LABELS = 200  # the Pendulum budget: 100 labels learned in some runs, not in others
# The random policy scores -1091 on the evaluation's episode seeds; a policy that has not
# learned to swing up stays within ~200 of random. At 32,768 steps (8 updates) 5 runs
# scored -186, -754, -187, -133 and, once in CI, -847 (failing); at 40,960 ten runs scored
# -152 to -231, 4-8 s longer each.
MARGIN = 300.0


def load_example():  # type: ignore[no-untyped-def]
    spec = importlib.util.spec_from_file_location("sb3_ppo", ROOT / "examples" / "sb3_ppo.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_sb3_ppo_learns_pendulum_from_the_synthetic_oracle(tmp_path: Path) -> None:
    example = load_example()
    run_dir = tmp_path / "run"
    with serve_run("pendulum", run_dir, "--steps", str(STEPS), "--labels", str(LABELS),
                   "--seed", "0") as run:
        result = example.train(run.address, run.token, STEPS, seed=0, eval_episodes=10)
        run.process.wait(timeout=60)  # the run finishes at its --steps
    assert run.process.returncode == 0
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["env_steps"] >= STEPS
    assert labels_in(run_dir) >= LABELS // 2
    assert result.reward_model_version >= 2  # the replica followed the fits
    print(f"true return: trained {result.trained_return:.1f}, random "
          f"{result.random_return:.1f}, r̂ v{result.reward_model_version}, "
          f"{result.seconds:.0f} s")  # shown with -s
    assert result.trained_return > result.random_return + MARGIN, result
