"""The env workers of a run as one group: a call on every live worker, with faults.

A worker whose process or node dies is left out of the rounds and the run goes on with the
others: its placement restarts it (Ray: on any node with room, once there is room) and it
rejoins, with the weights of that round, on the first round after it answers again. Only with
every worker lost does a round wait, for up to :data:`WORKER_RESTART_SECONDS`.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Mapping
from typing import Any

from prefdist.core.calls import Future, Handle, WorkerLost, gather
from prefdist.runtime.roles import EnvWorker, Rollout

# How long a round keeps asking lost env workers again while their placement restarts them.
WORKER_RESTART_SECONDS = 120.0


class WorkerGroup:
    """Env-worker handles, which of them are live, where they ran and how often they were
    restarted. ``notice`` gets a line for every worker lost and back."""

    def __init__(self, handles: list[Handle[EnvWorker]], share: Callable[[Any], Any],
                 restarts: int = 0,
                 notice: Callable[[str], None] = lambda message: None) -> None:
        self.handles = handles
        self.share = share  # the placement's: one copy of the weights for every worker
        self.restarts = restarts
        self.notice = notice
        self.identities: list[dict[str, Any]] = gather(
            [w.call(EnvWorker.identity) for w in handles])
        self.nodes: set[str] = {w["node"] for w in self.identities}  # every node one ran on
        # Workers lost and not back yet: index -> the probe whose answer says it is up again.
        self._lost: dict[int, Future[dict[str, Any]]] = {}

    def __len__(self) -> int:
        return len(self.handles)

    @property
    def live(self) -> int:
        return len(self.handles) - len(self._lost)

    def rollout(self, policy_weights: Mapping[str, Any],
                reward_weights: Mapping[str, Any] | None) -> list[Rollout]:
        """Every live worker loads the weights (stale ones are ignored) and rolls out, in
        parallel; the rollouts of those that answered (at least one)."""
        deadline = time.monotonic() + WORKER_RESTART_SECONDS
        policy_weights, reward_weights = self.share(policy_weights), self.share(reward_weights)
        while True:
            self._take_back_rejoined()
            calls = [(i, w.call(EnvWorker.sync_and_rollout, policy_weights, reward_weights))
                     for i, w in enumerate(self.handles) if i not in self._lost]
            results = []
            for i, future in calls:
                try:
                    result = future.result()
                except WorkerLost as e:
                    self._lost[i] = self.handles[i].call(EnvWorker.identity)
                    self.notice(f"env worker {i} lost ({e}); going on with {self.live} of "
                                f"{len(self)}; it rejoins once restarted")
                    continue
                self._note(i, result.worker)
                results.append(result)
            if results:
                return results
            if time.monotonic() > deadline:
                raise WorkerLost(f"all {len(self)} env workers were lost and none came back "
                                 f"within {WORKER_RESTART_SECONDS:.0f} s")
            time.sleep(0.5)

    def _take_back_rejoined(self) -> None:
        """Take back the lost workers that answer again (without waiting for the others)."""
        for i, probe in list(self._lost.items()):
            if not probe.done():
                continue
            try:
                identity = probe.result()
            except WorkerLost:  # died again, or the probe reached the dead process
                self._lost[i] = self.handles[i].call(EnvWorker.identity)
                continue
            del self._lost[i]
            self._note(i, identity)
            self.notice(f"env worker {i} is back (node {str(identity.get('node'))[:12]})")

    def _note(self, index: int, identity: dict[str, Any] | None) -> None:
        """Count a restart when worker ``index`` answers from a new process: that holds
        whether a call failed or (killed between calls) the worker came back silently."""
        if not identity:
            return
        if identity != self.identities[index]:
            self.restarts += 1
            self.identities[index] = identity
            self.nodes.add(identity["node"])

    def close(self) -> None:
        for i, w in enumerate(self.handles):
            # One that died at the very end comes back as a fresh process: nothing to close;
            # a lost one may never come back (its node gone), so is not waited on.
            if i in self._lost:
                continue
            with contextlib.suppress(WorkerLost):
                w.ask(EnvWorker.close)
