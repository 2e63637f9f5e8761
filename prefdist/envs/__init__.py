"""Tasks, presets and the paper's env modifications.

Agent-facing envs never return the task's reward: :class:`prefdist.envs.wrappers.HideReward`
sets it to 0 and moves the oracle's reward into ``info[TRUE_REWARD_KEY]``, which only the
segment recorder (for the oracle and metrics) reads. Render state for clips travels in
``info[RENDER_STATE_KEY]`` (after ``reset`` and every ``step``), describing the state the
returned observation was taken in.
"""

TRUE_REWARD_KEY = "prefdist.true_reward"
RENDER_STATE_KEY = "prefdist.render_state"
# Only in envs built for the true-reward baseline (``make_env(..., baseline=True)``), where
# what the learner is trained on differs from the oracle's reward (Atari: the clipped score,
# the episode ending at a life loss instead of a penalty). ``TrueReward`` prefers it.
TRAIN_REWARD_KEY = "prefdist.train_reward"
