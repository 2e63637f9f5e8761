"""prefdist as the human-feedback backend of RL code outside it (``prefdist serve``).

:class:`PreferenceEnv` wraps a Gymnasium env, :class:`PreferenceVecEnv` a Stable-Baselines3
VecEnv (it needs the ``sb3`` extra; it is imported only when asked for, so this package
imports without SB3). Both record the steps, ship segments to the run in the background and
replace the reward with r̂ of a local replica of the run's reward model.
"""

from __future__ import annotations

from typing import Any

from prefdist.integrations.env import PreferenceEnv
from prefdist.integrations.feedback import RenderStateInfo

__all__ = ["PreferenceEnv", "PreferenceVecEnv", "RenderStateInfo"]


def __getattr__(name: str) -> Any:
    if name == "PreferenceVecEnv":
        try:
            from prefdist.integrations.sb3 import PreferenceVecEnv
        except ImportError as e:
            raise ImportError(f"PreferenceVecEnv needs Stable-Baselines3 ({e}): pip install "
                              "'prefdist[sb3]'") from e
        return PreferenceVecEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
