"""What labelers are told: the paper's instructions to its contractors (Appendix B).

A labeler is shown the general text for the task's family (MuJoCo or Atari) followed by the
guide for the task itself. Tasks the paper did not use get the general text and a line saying
that the run's operator should describe what counts as better.
"""

from __future__ import annotations

MUJOCO = """\
You'll be repeatedly presented with two video clips of an AI controlling a virtual robot.

Look at the clips and select the one in which better things happen. Only decide on events \
you actually witness in the clip.

If both clips look about the same to you, choose "tie". If you don't understand what's \
going on in the clip or find it hard to evaluate, choose "can't tell".

You can speed up your feedback by using the arrow keys: left and right select clips, up is a \
tie, down is "can't tell"."""

ATARI = """\
In this task you'll be trying to teach an AI to play Atari games by giving it feedback on \
how well it is playing. Before giving feedback, play the game yourself for five minutes to \
get a sense of how it works: it's often hard to tell what the game is about just by looking \
at short clips.

You'll be repeatedly presented with two video clips of an AI playing the game. Look at the \
clips and select the one in which better things happen. For example, if the left clip shows \
the AI shooting an enemy ship while the right clip shows it being shot by an enemy ship, \
then better things happen in the left clip and thus the left clip is better. Only decide on \
actions you actually witness in the clip.

Don't worry about how the agent got into the situation it is in (for instance, it doesn't \
matter if one agent has more lives, or is now on a more advanced level); just focus on what \
happens in the clip itself.

If both clips look about the same to you, choose "tie". If you don't understand what's \
going on in the clip or find it hard to evaluate, choose "can't tell". Try to minimize \
responding "can't tell" unless you truly are confused.

If the clip is after getting killed (but not showing the dying), then its performance during \
the clip is neither good nor bad: treat it as purely average play. If you see it die, or \
it's possible that it contains a frame of it dying, then it's definitely bad.

You can speed up your feedback by using the arrow keys: left and right select clips, up is a \
tie, down is "can't tell"."""

# The paper's per-task guides, keyed by a lower-case fragment of the Gymnasium env id.
GUIDES: dict[str, str] = {
    "hopper": 'Hopper: the "center" of the robot is the joint closest to the pointy end. The '
              "first priority is for the center of the robot to move to the right (moving to "
              "the left is worse than not moving at all). If the two robots are roughly tied on "
              "this metric, then the tiebreaker is how high the center is.",
    "walker": 'Walker: the "center" of the robot is the joint where the three limbs meet. The '
              "first priority is for the center of the robot to move to the right. If the two "
              "robots are roughly tied on this metric, then the tiebreaker is how high the "
              "center is.",
    "swimmer": 'Swimmer: the "center" of the robot is the mark in the middle of its body. The '
               "center should move to the right as fast as possible.",
    "halfcheetah": "Cheetah: the robot should move to the right as fast as possible.",
    "ant": "Ant: the first priority is for the robot to be standing upright, and failing that "
           "for the center of the robot to be as high up as possible. If both robots are "
           "upright or neither is, the tie breaker is whichever one is moving faster to the "
           "right.",
    "reacher": "Reacher: the green dot on the robot arm should be as close as possible to the "
               "red dot. Being near for a while and far for a while is worse than being at an "
               "intermediate distance for the entire clip.",
    "inverteddoublependulum": "Double-pendulum: both pendulums should be pointing "
                              "approximately up (if they fall down, the cart should try to "
                              "swing them back up) and the cart should be near the center of "
                              "the track. Being high for a while and low for a while is worse "
                              "than being at an intermediate distance the entire time.",
    "pendulum": "Pendulum: the pendulum should be pointing approximately up. There will be a "
                "lot of ties where the pendulum has fallen and a lot of \"can't tells\" where "
                "it is off the side of the screen. If you can see one pendulum and it hasn't "
                "fallen down, that's better than being unable to see the other pendulum.",
    "beamrider": "BeamRider: shoot enemy ships (good), and don't get shot (very bad).",
    "breakout": "Breakout: hit the ball with the paddle, break the colored blocks, and don't "
                "let the ball fall off the bottom of the screen.",
    "enduro": "Enduro: pass as many cars as you can, and don't get passed by cars.",
    "pong": "Pong: knock the ball past the opponent's orange paddle on the left (good), and "
            "don't let it go past your green paddle on the right (bad).",
    "qbert": "Qbert: change the color of as many blocks as you can (good), but don't jump off "
             "the side or run into enemies (very bad).",
    "spaceinvaders": "SpaceInvaders: shoot enemy ships (good), and don't let your ship (the "
                     "one at the bottom of the screen) get shot (very bad).",
    "seaquest": "SeaQuest: shoot the fish and enemy submarines (good) and pick up the scuba "
                "divers. Don't let your submarine run out of air or get hit by a fish or "
                "torpedo (very bad).",
}

# Guides for the novel behaviours (Section 3.2; the paper gives no text for them), keyed by
# preset name: they win over the env's guide, and say what the preset's scripted oracle
# scores (prefdist.envs.wrappers.backflip_reward, one_leg_reward, stay_even_reward), so a
# person and the oracle judge alike.
NOVEL_GUIDES: dict[str, str] = {
    "hopper-backflip": "Hopper backflips: the robot should flip over backwards (its top "
                       "moving away from the direction its foot points, over and round) and "
                       "land on its foot, upright, again and again. Each backward flip made "
                       "in the air is the first priority; flipping forwards is worse than "
                       "not flipping. Lying on the ground (its body, not its foot, touching "
                       "it) is bad; standing upright is slightly better than neither.",
    "half-cheetah-one-leg": "Cheetah on one leg: the robot should move to the right with "
                            "only its back leg touching the ground, the front leg held up. "
                            "Any moment the front leg, the body or the head touches the "
                            "ground is bad, however fast it goes; when neither clip does, "
                            "the faster one to the right is better.",
    "enduro-even": "Enduro, stay even: drive level with another car, beside it, and stay "
                   "there, neither passing it nor being passed. The more of the clip a car "
                   "is level with yours, the better; every pass, either way, is bad.",
}

_NO_GUIDE = ("The paper gives no guide for this task: ask the run's operator what counts as "
             "better.")


def instructions_for(env_id: str, task_name: str = "") -> str:
    """The text a labeler of ``env_id`` is shown: the family's general instructions, then
    the task's guide (the novel behaviour's, for a preset named in NOVEL_GUIDES)."""
    key = env_id.lower().replace("-", "").replace("_", "")
    key = key.removeprefix("ale/")
    atari = env_id.startswith("ALE/") or "noframeskip" in key
    # Longest fragment first: "inverteddoublependulum" before "pendulum".
    guide = NOVEL_GUIDES.get(task_name) or next(
        (GUIDES[k] for k in sorted(GUIDES, key=len, reverse=True) if k in key), _NO_GUIDE)
    return f"{ATARI if atari else MUJOCO}\n\n{guide}"
