"""Env steps per second of a preset with 1, 2, 4, ... env workers on a private local Ray,
where the curve flattens, and which role bounds each point.

For each worker count it runs ``prefdist train PRESET --set placement=ray --set workers=N``
in a subprocess (its own Ray session, started fresh: ``RAY_ADDRESS=local``), drops the
warm-up rounds (pretraining and the first ``--warmup`` updates) and reads the rest of
``metrics.jsonl``: steps/s over the measured rounds, speedup and efficiency against one
worker, and the mean split of a round, which the driver runs synchronously:

* ``worker``: the slowest worker's env stepping + policy forward (+ loading weights),
  r̂ inference excluded; ``reward_inference``: that worker's r̂ inference;
* ``transport``: ``time/gather - time/worker``, shipping weights to the workers and
  rollouts back (serialisation, Ray scheduling);
* ``learner``: ``time/update``, the learner's update on the joined batch (B*N steps) and
  fetching its new weights; ``ingest``: segments to the reward model;
* ``other``: the rest of the round (fetching r̂'s weights, metrics).

The role with the largest share is the point's ``bound``. The curve ``flattens_at`` the first
point whose efficiency is below ``--efficiency`` (0.7) or whose speedup does not grow.

Then, in this process, three micro-benchmarks that runs cannot isolate:

* broadcast: the bytes of the policy and r̂ weights sent to every worker every round, and
  the driver's time to send them to N dummy actors, passed in each ``.remote()`` call (what
  ``Run._gather`` does) or ``ray.put`` once per round, with the number of times each way
  serialises them per round (counted by a marker object in the payload);
* rollout: the pickled bytes of one worker's rollout (what comes back to the driver);
* learner: the update time on batches of 1, 2, 4, ... workers' rollouts, beyond what this
  machine can run as workers.

Worker counts above the CPU count are oversubscribed (``worker_cpus`` = CPUs / N): they show
contention, not scaling. The last line is ``key=value`` pairs. Example::

    python tools/bench/scaling.py --preset half-cheetah --workers 1,2,4 --rounds 6
"""

from __future__ import annotations

import argparse
import itertools
import os
import pickle
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# The parts of a round, in the order tables show them; the first five can bound a point.
PARTS = ("worker", "reward_inference", "transport", "learner", "ingest", "other")


@dataclass
class Point:
    """One worker count's measured rounds."""

    workers: int
    worker_cpus: float
    steps_per_round: int
    rounds: int
    sps: float
    round_s: float
    parts: dict[str, float]  # mean seconds per round, keys of PARTS
    wall_s: float  # the whole subprocess: Ray start, pretraining, all rounds
    workers_live_min: int
    speedup: float = 1.0
    efficiency: float = 1.0

    @property
    def bound(self) -> str:
        return max(PARTS[:5], key=lambda k: self.parts[k])

    @property
    def share(self) -> float:
        return self.parts[self.bound] / self.round_s if self.round_s > 0 else float("nan")


@dataclass
class Broadcast:
    payload: str
    actors: int
    empty_ms: float  # a call with no arguments to every actor
    per_call_ms: float  # the weights dicts passed in every .remote() call
    put_ms: float  # ray.put once, the references passed
    per_call_serialisations: float  # per round
    put_serialisations: float


@dataclass
class Sizes:
    """What crosses between the driver and one worker each round, in bytes (pickled)."""

    preset: str
    policy: int
    reward: int
    rollout: int = 0
    rollout_steps: int = 0
    extra: dict[str, int] = field(default_factory=dict)


def _mean(xs: list[float]) -> float:
    return float(statistics.fmean(xs)) if xs else float("nan")


def run_config(preset: str, feedback: str, sets: list[str]) -> Any:
    """The resolved run (validates ``--set`` before anything starts)."""
    from prefdist.runtime.run import Run, RunConfig, override

    config = override(RunConfig(task=preset, feedback=feedback), sets)
    return Run(config, Path(tempfile.gettempdir()) / "scaling-probe")


def worker_cpus_for(workers: int, cpus: int, fixed: float | None) -> float:
    return fixed if fixed is not None else min(1.0, cpus / workers)


def run_point(preset: str, workers: int, worker_cpus: float, steps_per_round: int,
              rounds: int, warmup: int, feedback: str, labels: int, seed: int,
              sets: list[str], run_dir: Path, timeout: float) -> Point:
    """One ``prefdist train`` subprocess on a fresh private Ray; its measured rounds."""
    steps = (warmup + rounds) * steps_per_round
    cmd = [sys.executable, "-m", "prefdist", "train", preset, "--steps", str(steps),
           "--labels", str(labels), "--feedback", feedback, "--seed", str(seed),
           "--run-dir", str(run_dir), "--quiet", "--set", "placement=ray",
           "--set", f"workers={workers}", "--set", f"worker_cpus={worker_cpus:g}",
           # Checkpoints only at the end, after the last measured round.
           "--set", "checkpoint_every=0"]
    for s in sets:
        cmd += ["--set", s]
    # "local" makes ray.init start a new Ray even where another one runs on this machine.
    env = {**os.environ, "RAY_ADDRESS": "local"}
    started = time.perf_counter()
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    wall = time.perf_counter() - started
    if done.returncode != 0:
        tail = "\n".join((done.stdout + done.stderr).strip().splitlines()[-15:])
        raise RuntimeError(f"{' '.join(cmd)} failed ({done.returncode}):\n{tail}")
    from prefdist.runtime.metrics import read_metrics

    rows = read_metrics(run_dir)
    if len(rows) <= warmup:
        raise RuntimeError(f"{run_dir}: {len(rows)} updates, need more than --warmup {warmup}")
    base, measured = rows[warmup - 1], rows[warmup:]
    seconds = measured[-1]["wall_seconds"] - base["wall_seconds"]
    n_steps = measured[-1]["env_steps"] - base["env_steps"]
    parts: dict[str, list[float]] = {k: [] for k in PARTS}
    previous = base
    for row in measured:
        gather, worker = row["time/gather"], row["time/worker"]
        inference = row["time/reward_inference"]
        update, ingest = row["time/update"], row.get("time/ingest", 0.0)
        round_s = row["wall_seconds"] - previous["wall_seconds"]
        parts["worker"].append(worker - inference)
        parts["reward_inference"].append(inference)
        parts["transport"].append(max(0.0, gather - worker))
        parts["learner"].append(update)
        parts["ingest"].append(ingest)
        # wall_seconds is rounded to 10 ms: the rest of a round is only good on average.
        parts["other"].append(max(0.0, round_s - gather - update - ingest))
        previous = row
    return Point(workers=workers, worker_cpus=worker_cpus, steps_per_round=steps_per_round,
                 rounds=len(measured), sps=n_steps / seconds, round_s=seconds / len(measured),
                 parts={k: _mean(v) for k, v in parts.items()}, wall_s=wall,
                 workers_live_min=min(int(r.get("workers_live", workers)) for r in measured))


def flattens_at(points: list[Point], threshold: float) -> int | None:
    """The first worker count (above the smallest) whose efficiency is below ``threshold``
    or whose speedup does not grow; None within the measured range."""
    for before, point in itertools.pairwise(points):
        if point.efficiency < threshold or point.speedup <= before.speedup:
            return point.workers
    return None


# -- micro-benchmarks, in this process -------------------------------------------------------
class _Counted:
    """A marker in a payload: every pickling of the payload pickles it once (and the
    receiver gets an empty dict), so the count is the number of serialisations."""

    count = 0

    def __reduce__(self) -> tuple[Any, tuple[()]]:
        _Counted.count += 1
        return (dict, ())


class _Sink:
    """A stand-in env worker that only receives the weights."""

    def take(self, policy: Any, reward: Any) -> int:
        return int(policy["version"]) if policy else 0


def weights_of(preset: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """A fresh policy's and r̂ ensemble's weight snapshots for ``preset``, as the learner and
    the reward model broadcast them."""
    from prefdist.envs.tasks import make_env, resolve_task
    from prefdist.reward.model import RewardModel, RewardNetSpec
    from prefdist.rl.policies import make_policy
    from prefdist.runtime.config import rl_preset_for

    task = resolve_task(preset)
    env = make_env(task)
    obs_space, act_space = env.observation_space, env.action_space
    env.close()
    rl = rl_preset_for(task)
    policy = make_policy(obs_space, act_space, rl.hidden_sizes, rl.log_std_init, seed=0)
    reward = RewardModel(RewardNetSpec(obs_space, act_space, target_std=task.reward_std), seed=0)
    return policy.get_weights(), reward.get_weights()


def pickled_size(obj: Any) -> int:
    return len(pickle.dumps(obj, protocol=5))


def rollout_and_learner(run: Any, feedback: str, multiples: list[int],
                        repeats: int) -> tuple[int, int, list[tuple[int, float]]]:
    """One in-process worker rollout of the run's preset (its pickled bytes and steps), and
    the learner's update + weights fetch on that batch repeated ``k`` times, k in
    ``multiples`` (the best of ``repeats``)."""
    import torch

    from prefdist.envs.tasks import make_env
    from prefdist.reward.model import RewardNetSpec
    from prefdist.rl.buffers import concat_batches
    from prefdist.runtime.roles import EnvWorker, LearnerRole

    torch.set_num_threads(1)
    probe = make_env(run.task)
    obs_space, act_space = probe.observation_space, probe.action_space
    probe.close()
    spec = (None if feedback == "true-reward" else
            RewardNetSpec(obs_space, act_space, target_std=run.task.reward_std))
    worker = EnvWorker(run.task, run.rl, spec, 0)
    rollout = worker.rollout()
    worker.close()
    size = pickled_size(rollout)
    steps = rollout.batch.n_steps * rollout.batch.n_envs
    learner = LearnerRole(obs_space, act_space, run.rl, 0)
    learner.update(rollout.batch)  # first-call costs (allocation, autograd set-up)
    times = []
    for k in multiples:
        batch = concat_batches([rollout.batch] * k)
        best = float("inf")
        for _ in range(repeats):
            started = time.perf_counter()
            learner.update(batch)
            learner.weights()
            best = min(best, time.perf_counter() - started)
        times.append((k, best))
    return size, steps, times


def broadcast(payloads: dict[str, tuple[dict[str, Any], dict[str, Any] | None]],
              actor_counts: list[int], repeats: int) -> list[Broadcast]:
    """Send each payload's (policy, reward) weights to N dummy actors, N in
    ``actor_counts``, both ways; median milliseconds per round over ``repeats``."""
    import ray

    os.environ["RAY_ADDRESS"] = "local"  # a private Ray, whatever else runs here
    ray.init(num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=False,
             configure_logging=False)
    try:
        sink = ray.remote(num_cpus=0)(_Sink)
        sinks = [sink.remote() for _ in range(max(actor_counts))]
        ray.get([s.take.remote(None, None) for s in sinks])

        def timed(n: int, policy: Any, reward: Any, put: bool) -> tuple[float, float]:
            """Median ms per round, and the policy dict's serialisations per round."""
            _Counted.count = 0
            times = []
            for _ in range(repeats):
                started = time.perf_counter()
                if put:  # once per round, then references: what a fixed Run._gather would do
                    args = (ray.put(policy), None if reward is None else ray.put(reward))
                else:  # the dicts themselves in every call: what Run._gather does
                    args = (policy, reward)
                ray.get([s.take.remote(*args) for s in sinks[:n]])
                times.append(time.perf_counter() - started)
            return 1e3 * statistics.median(times), _Counted.count / repeats

        results = []
        for name, (policy, reward) in payloads.items():
            marked = {**policy, "_marker": _Counted()}
            for n in actor_counts:
                timed(n, marked, reward, put=False)  # warm the actors' code paths
                timed(n, marked, reward, put=True)
                empty, _ = timed(n, None, None, put=False)
                per_call, per_call_ser = timed(n, marked, reward, put=False)
                put, put_ser = timed(n, marked, reward, put=True)
                results.append(Broadcast(name, n, empty, per_call, put, per_call_ser, put_ser))
        return results
    finally:
        ray.shutdown()


def slope(xs: list[float], ys: list[float]) -> tuple[float, float]:
    """Least-squares (intercept, slope) of ys on xs; slope 0 for a single point."""
    if len(xs) < 2 or len(set(xs)) < 2:
        return _mean(ys), 0.0
    fit = statistics.linear_regression(xs, ys)
    return fit.intercept, fit.slope


# -- reporting ----------------------------------------------------------------------------------
def print_points(points: list[Point], cpus: int) -> None:
    print("\n| workers | worker_cpus | steps/round | steps/s | speedup | efficiency | round s "
          "| worker s | r̂ inference s | transport s | learner update s | ingest s | other s "
          "| bound (share) |")
    print("| --- " * 14 + "|")
    for p in points:
        note = " (oversubscribed)" if p.workers > cpus else ""
        q = p.parts
        print(f"| {p.workers}{note} | {p.worker_cpus:g} | {p.steps_per_round} | {p.sps:.0f} "
              f"| {p.speedup:.2f} | {p.efficiency:.2f} | {p.round_s:.3f} | {q['worker']:.3f} "
              f"| {q['reward_inference']:.4f} | {q['transport']:.3f} | {q['learner']:.3f} "
              f"| {q['ingest']:.3f} | {q['other']:.3f} | {p.bound} ({p.share:.0%}) |")


def main(argv: list[str] | None = None) -> int:
    cpus = os.cpu_count() or 1
    default_workers = ",".join(str(2 ** i) for i in range(cpus.bit_length())
                               if 2 ** i <= cpus)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="half-cheetah",
                   help="a preset (default half-cheetah: TRPO, one env x 1,024 steps per "
                        "worker, its round dominated by env stepping)")
    p.add_argument("--workers", default=default_workers,
                   help=f"worker counts (default powers of two up to the CPUs: "
                        f"{default_workers}); more than the CPUs oversubscribes")
    p.add_argument("--worker-cpus", type=float, default=None,
                   help="CPUs per worker (default min(1, CPUs / workers))")
    p.add_argument("--rounds", type=int, default=8, help="measured rounds per point")
    p.add_argument("--warmup", type=int, default=2,
                   help="updates dropped after pretraining (at least 1)")
    p.add_argument("--feedback", default="oracle", choices=("oracle", "true-reward"))
    p.add_argument("--labels", type=int, default=20,
                   help="label budget (small: pretraining is warm-up)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="passed to every run (e.g. envs_per_worker=4, fit_rounds_per_update=1)")
    p.add_argument("--efficiency", type=float, default=0.7,
                   help="the curve flattens at the first point below this efficiency")
    p.add_argument("--broadcast-actors", default="",
                   help="dummy actor counts for the broadcast benchmark (default --workers)")
    p.add_argument("--broadcast-also", default="pong",
                   help="other presets whose weights the broadcast benchmark sends too "
                        "(comma-separated; '' for none)")
    p.add_argument("--repeats", type=int, default=10, help="broadcast rounds per measurement")
    p.add_argument("--learner-batches", default="1,2,4,8,16",
                   help="learner update timed on this many workers' batches")
    p.add_argument("--timeout", type=float, default=900.0, help="seconds per run")
    p.add_argument("--keep", default="", help="keep the run directories under this folder")
    args = p.parse_args(argv)
    if args.warmup < 1 or args.rounds < 1:
        p.error("--warmup and --rounds must be at least 1")
    counts = sorted({int(x) for x in args.workers.split(",") if x.strip()})
    actor_counts = sorted({int(x) for x in (args.broadcast_actors or args.workers).split(",")
                           if x.strip()})
    multiples = sorted({int(x) for x in args.learner_batches.split(",") if x.strip()})
    if not counts or min(counts) < 1:
        p.error("--workers takes positive counts, e.g. 1,2,4")
    sets = list(args.sets)

    import torch

    probe = run_config(args.preset, args.feedback, sets)  # a bad --set fails here
    steps_per_round_1 = probe.rl.n_envs * probe.rl.n_steps
    print(f"{cpus} CPUs, load average {os.getloadavg()[0]:.2f}, torch {torch.__version__} "
          f"({'CUDA' if torch.cuda.is_available() else 'CPU'}); {args.preset}: "
          f"{type(probe.rl.learner).__name__.removesuffix('Config')}, {probe.rl.n_envs} env(s) "
          f"x {probe.rl.n_steps} steps per worker and round; feedback {args.feedback}; "
          f"{args.warmup} warm-up + {args.rounds} measured rounds per point", flush=True)

    points: list[Point] = []
    keep = Path(args.keep) if args.keep else None
    with tempfile.TemporaryDirectory(prefix="scaling-") as tmp:
        root = keep or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        for n in counts:
            cpus_each = worker_cpus_for(n, cpus, args.worker_cpus)
            run_dir = root / f"{args.preset}-w{n}"
            point = run_point(args.preset, n, cpus_each, n * steps_per_round_1, args.rounds,
                              args.warmup, args.feedback, args.labels, args.seed, sets,
                              run_dir, args.timeout)
            points.append(point)
            lost = (f"; only {point.workers_live_min} of {n} workers live in some rounds"
                    if point.workers_live_min < n else "")
            print(f"workers={n} worker_cpus={cpus_each:g}: {point.sps:.0f} steps/s over "
                  f"{point.rounds} rounds, bound {point.bound} ({point.share:.0%}); "
                  f"{point.wall_s:.0f} s with Ray start and pretraining{lost}", flush=True)
    base = next((pt for pt in points if pt.workers == 1), points[0])
    for pt in points:
        pt.speedup = pt.sps / base.sps
        pt.efficiency = pt.speedup * base.workers / pt.workers
    flat = flattens_at(points, args.efficiency)
    print_points(points, cpus)

    # What crosses the wire each round, and what sending it costs.
    policy_w, reward_w = weights_of(args.preset)
    if args.feedback == "true-reward":
        reward_w = None
    sizes = Sizes(args.preset, pickled_size(policy_w),
                  pickled_size(reward_w) if reward_w is not None else 0)
    sizes.rollout, sizes.rollout_steps, learner_times = rollout_and_learner(
        probe, args.feedback, multiples, repeats=2)
    payloads: dict[str, tuple[dict[str, Any], dict[str, Any] | None]] = {
        args.preset: (policy_w, reward_w)}
    for other in [x.strip() for x in args.broadcast_also.split(",") if x.strip()]:
        if other != args.preset:
            pol, rew = weights_of(other)
            payloads[other] = (pol, rew)
            sizes.extra[other] = pickled_size(pol) + pickled_size(rew)
    print(f"\nper worker and round: policy weights {sizes.policy:,} B, r̂ weights "
          f"{sizes.reward:,} B (to the worker); rollout {sizes.rollout:,} B for "
          f"{sizes.rollout_steps} steps (back to the driver)"
          + "".join(f"; {k} weights {v:,} B" for k, v in sizes.extra.items()), flush=True)
    casts = broadcast(payloads, actor_counts, args.repeats)
    print("\n| payload | bytes | actors | empty call ms | weights in each call ms "
          "| ray.put once ms | policy serialisations per round (each call / put) |")
    print("| --- " * 7 + "|")
    for c in casts:
        pol, rew = payloads[c.payload]
        nbytes = pickled_size(pol) + (pickled_size(rew) if rew is not None else 0)
        print(f"| {c.payload} | {nbytes:,} | {c.actors} | {c.empty_ms:.2f} | "
              f"{c.per_call_ms:.2f} | {c.put_ms:.2f} | "
              f"{c.per_call_serialisations:g} / {c.put_serialisations:g} |")
    print("\n| batch (workers' rollouts) | steps | learner update + weights s |")
    print("| --- | --- | --- |")
    for k, s in learner_times:
        print(f"| {k} | {k * sizes.rollout_steps:,} | {s:.3f} |")

    # Extrapolated: one worker's own time stays as measured with one worker (every worker
    # on a core of its own); transport and ingest grow linearly as fitted over the points
    # that are not oversubscribed (those measure contention), the update as fitted over the
    # learner batches.
    fixed = (base.parts["worker"] + base.parts["reward_inference"] + base.parts["other"])
    fit = [pt for pt in points if pt.workers <= cpus]
    fit = fit if len(fit) >= 2 else points
    t0, t1 = slope([pt.workers for pt in fit], [pt.parts["transport"] for pt in fit])
    i0, i1 = slope([pt.workers for pt in fit], [pt.parts["ingest"] for pt in fit])
    u0, u1 = slope([float(k) for k, _ in learner_times], [s for _, s in learner_times])
    growth = {"learner": u1, "transport": max(t1, 0.0), "ingest": max(i1, 0.0)}
    c0, c1 = fixed + max(t0, 0.0) + u0 + max(i0, 0.0), sum(growth.values())
    model_bound = max(growth, key=lambda k: growth[k])

    def model_sps(n: int) -> float:
        return n * steps_per_round_1 / (c0 + c1 * n)

    model_70 = next((n for n in range(1, 100_000)
                     if model_sps(n) / (n * model_sps(1)) < args.efficiency), None)
    limit = steps_per_round_1 / c1 if c1 > 0 else float("inf")
    print(f"\nextrapolated (one core per worker; linear fits over workers "
          f"{','.join(str(pt.workers) for pt in fit)} and the learner batches): round(N) = "
          f"{c0:.3f} + {c1:.4f}·N s, of which learner {u1:.4f}·N, transport "
          f"{growth['transport']:.4f}·N, ingest {growth['ingest']:.4f}·N; efficiency < "
          f"{args.efficiency} from N = {model_70}, bound by the {model_bound}; steps/s -> "
          f"{limit:.0f} as N grows")

    results: dict[str, Any] = {"preset": args.preset, "feedback": args.feedback, "cpus": cpus,
                               "load_avg": round(os.getloadavg()[0], 2)}
    for pt in points:
        results[f"sps_{pt.workers}"] = round(pt.sps, 1)
    for pt in points:
        if pt.workers != base.workers:
            results[f"speedup_{pt.workers}"] = round(pt.speedup, 2)
            results[f"eff_{pt.workers}"] = round(pt.efficiency, 2)
    for pt in points:
        results[f"bound_{pt.workers}"] = pt.bound
    results["flattens_at"] = flat if flat is not None else "none"
    results["policy_bytes"] = sizes.policy
    results["reward_bytes"] = sizes.reward
    results["rollout_bytes"] = sizes.rollout
    for c in casts:
        if c.payload == args.preset:
            results[f"bcast_call_ms_{c.actors}"] = round(c.per_call_ms, 2)
            results[f"bcast_put_ms_{c.actors}"] = round(c.put_ms, 2)
    top = max(actor_counts)
    for c in casts:
        if c.actors == top:
            results[f"ser_per_round_{c.payload}_{top}"] = (
                f"{c.per_call_serialisations:g}/{c.put_serialisations:g}")
    results["update_s_per_worker_batch"] = round(u1, 4)
    results["model_flattens_at"] = model_70 if model_70 is not None else "none"
    results["model_bound"] = model_bound
    results["model_sps_limit"] = round(limit, 0)
    print(" ".join(f"{k}={v}" for k, v in results.items()), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
