"""Tasks, presets and the paper's env modifications.

Agent-facing envs never return the task's reward: :class:`prefdist.envs.wrappers.HideReward`
sets it to 0 and moves the oracle's reward into ``info[TRUE_REWARD_KEY]``, which only the
segment recorder (for the oracle and metrics) reads. Render state for clips travels in
``info[RENDER_STATE_KEY]`` (after ``reset`` and every ``step``), describing the state the
returned observation was taken in.
"""

TRUE_REWARD_KEY = "prefdist.true_reward"
RENDER_STATE_KEY = "prefdist.render_state"
