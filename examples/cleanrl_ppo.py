"""A CleanRL-style single-file PPO (continuous actions) learning Pendulum-v1 from the
preferences of a ``prefdist serve`` run's synthetic oracle::

    prefdist serve pendulum --steps 100000 --labels 200 --run-dir runs/cleanrl &
    python examples/cleanrl_ppo.py --run-dir runs/cleanrl

The only prefdist line is the env's: ``PreferenceEnv(gym.make(...), target=..., token=...)``
records the steps, ships segments to the run in the background (the run's oracle judges
their clips by the true reward, which the wrapper computes and sends with the oracle's
token) and replaces the reward with r̂ of a local replica of the run's reward model. The
rest is CleanRL's ``ppo_continuous_action.py`` with rl-zoo's Pendulum settings (4096 steps
per update, 64 minibatches, 10 epochs, γ 0.9, λ 0.95, learning rate 1e-3, clip 0.2).
A few minutes on 2 cores; it prints the true return (the env's reward, which
RecordEpisodeStatistics sees inside the wrapper) as it goes.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from torch import nn
from torch.distributions.normal import Normal

from prefdist.integrations import PreferenceEnv
from prefdist.integrations.runs import join_run


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run-dir", type=Path, help="the serving run's directory (address and "
                   "oracle token from its services.json and tokens.json)")
    p.add_argument("--target", help="HOST:PORT of the run, instead of --run-dir")
    p.add_argument("--token", help="its oracle token, with --target")
    p.add_argument("--env-id", default="Pendulum-v1")
    p.add_argument("--total-timesteps", type=int, default=100_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--learning-rate", type=float, default=1e-3)
    p.add_argument("--num-steps", type=int, default=4096)
    p.add_argument("--num-minibatches", type=int, default=64)
    p.add_argument("--update-epochs", type=int, default=10)
    p.add_argument("--gamma", type=float, default=0.9)
    p.add_argument("--gae-lambda", type=float, default=0.95)
    p.add_argument("--clip-coef", type=float, default=0.2)
    p.add_argument("--ent-coef", type=float, default=0.0)
    p.add_argument("--vf-coef", type=float, default=0.5)
    p.add_argument("--max-grad-norm", type=float, default=0.5)
    return p.parse_args()


def connect(args: argparse.Namespace) -> tuple[str, str]:
    if args.target and args.token:
        return args.target, args.token
    if args.run_dir is None:
        raise SystemExit("pass --run-dir of a `prefdist serve` run, or --target and --token")
    try:
        run = join_run(args.run_dir)  # waits while the run is still starting
    except RuntimeError as e:
        raise SystemExit(str(e)) from None
    return run.address, run.token


def layer_init(layer: nn.Linear, std: float = np.sqrt(2), bias: float = 0.0) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, std)
    nn.init.constant_(layer.bias, bias)
    return layer


class Agent(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int) -> None:
        super().__init__()
        self.critic = nn.Sequential(
            layer_init(nn.Linear(obs_dim, 64)), nn.Tanh(),
            layer_init(nn.Linear(64, 64)), nn.Tanh(),
            layer_init(nn.Linear(64, 1), std=1.0))
        self.actor_mean = nn.Sequential(
            layer_init(nn.Linear(obs_dim, 64)), nn.Tanh(),
            layer_init(nn.Linear(64, 64)), nn.Tanh(),
            layer_init(nn.Linear(64, act_dim), std=0.01))
        self.actor_logstd = nn.Parameter(torch.zeros(1, act_dim))

    def get_value(self, x: torch.Tensor) -> torch.Tensor:
        return self.critic(x)

    def get_action_and_value(self, x: torch.Tensor, action: torch.Tensor | None = None
                             ) -> tuple[torch.Tensor, ...]:
        mean = self.actor_mean(x)
        probs = Normal(mean, self.actor_logstd.expand_as(mean).exp())
        if action is None:
            action = probs.sample()
        return (action, probs.log_prob(action).sum(1), probs.entropy().sum(1),
                self.critic(x))


def main() -> None:
    args = parse_args()
    torch.set_num_threads(1)  # small MLPs: one thread is fastest, and leaves the run a core
    target, token = connect(args)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)

    # The one prefdist line: PreferenceEnv right around the env, so that it records the
    # observations and executed actions and RecordEpisodeStatistics sees the true reward.
    env = gym.wrappers.RecordEpisodeStatistics(gym.make(args.env_id))
    # reward_hold: each rollout is scored by one version of r̂ (the run fits continually).
    preference = env = PreferenceEnv(env, target=target, token=token,
                                     reward_hold=args.num_steps)
    env = gym.wrappers.ClipAction(env)
    env.action_space.seed(args.seed)
    obs_dim = int(np.prod(env.observation_space.shape))
    act_dim = int(np.prod(env.action_space.shape))
    agent = Agent(obs_dim, act_dim)
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)

    n = args.num_steps
    obs = torch.zeros((n, obs_dim))
    actions = torch.zeros((n, act_dim))
    logprobs, rewards, dones, values = (torch.zeros(n) for _ in range(4))
    batch_size, minibatch_size = n, n // args.num_minibatches
    next_obs = torch.as_tensor(env.reset(seed=args.seed)[0], dtype=torch.float32)
    next_done = torch.zeros(())
    global_step, start = 0, time.time()
    returns: list[float] = []
    for iteration in range(1, args.total_timesteps // n + 1):
        frac = 1.0 - (iteration - 1.0) / (args.total_timesteps // n)
        optimizer.param_groups[0]["lr"] = frac * args.learning_rate
        for step in range(n):
            global_step += 1
            obs[step], dones[step] = next_obs, next_done
            with torch.no_grad():
                action, logprob, _, value = agent.get_action_and_value(next_obs[None])
            values[step], actions[step], logprobs[step] = value.flatten(), action[0], logprob
            o, reward, terminated, truncated, info = env.step(action[0].numpy())
            rewards[step] = float(reward)  # r̂: the env's reward is in info["env_reward"]
            if terminated or truncated:
                returns.append(float(info["episode"]["r"]))
                o, _ = env.reset()
            next_obs = torch.as_tensor(o, dtype=torch.float32)
            # Bootstrapping through time-limit truncation, as CleanRL does, treats it as an
            # end: Pendulum's 200-step episodes are short enough that this costs little.
            next_done = torch.tensor(float(terminated or truncated))

        with torch.no_grad():  # GAE
            next_value = agent.get_value(next_obs[None]).reshape(())
            advantages = torch.zeros(n)
            lastgaelam = 0.0
            for t in reversed(range(n)):
                nonterminal = 1.0 - (next_done if t == n - 1 else dones[t + 1])
                nextvalues = next_value if t == n - 1 else values[t + 1]
                delta = rewards[t] + args.gamma * nextvalues * nonterminal - values[t]
                lastgaelam = delta + args.gamma * args.gae_lambda * nonterminal * lastgaelam
                advantages[t] = lastgaelam
            returns_t = advantages + values

        indices = np.arange(batch_size)
        for _ in range(args.update_epochs):
            np.random.shuffle(indices)
            for s in range(0, batch_size, minibatch_size):
                mb = indices[s:s + minibatch_size]
                _, newlogprob, entropy, newvalue = agent.get_action_and_value(obs[mb],
                                                                             actions[mb])
                ratio = (newlogprob - logprobs[mb]).exp()
                adv = advantages[mb]
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                pg_loss = torch.max(-adv * ratio, -adv * ratio.clamp(
                    1 - args.clip_coef, 1 + args.clip_coef)).mean()
                v_loss = 0.5 * ((newvalue.view(-1) - returns_t[mb]) ** 2).mean()
                loss = pg_loss - args.ent_coef * entropy.mean() + v_loss * args.vf_coef
                optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                optimizer.step()
        recent = np.mean(returns[-10:]) if returns else float("nan")
        print(f"step {global_step}: true return (last 10 episodes) {recent:.1f}, reward "
              f"model v{preference.reward_model_version}, "
              f"{global_step / (time.time() - start):.0f} steps/s", flush=True)
    env.close()


if __name__ == "__main__":
    main()
