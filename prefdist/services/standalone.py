"""A LabelingService with no training run behind it: synthetic queries, real everything else.

The servicer, the query queue (leases, group commit, idempotency) and the SQLite label store
are the ones a run uses; only the queries are made up — a producer thread keeps ``--depth``
queries pending, each pairing two random segments (25 steps of 17 float32 observations and 6
actions by default) drawn from a pool of ``--pool`` stored when it starts. Use it

* to load-test the labeling path (``tools/bench/labeling_load.py`` starts it),
* to test durability: kill it (even with SIGKILL) and start it again over the same store —
  the labels it acknowledged are there, and resubmitting an acknowledged request id returns
  the stored label with ``duplicate = true`` (the check is the store's, so it survives the
  restart),
* to develop a labeling client without a training run. Queries carry no rendered clips, so
  labeler-role tokens get FAILED_PRECONDITION from LeaseQuery; use an oracle-role token
  (true returns, no clips) or an admin token for ListLabels and statistics.

::

    python -m prefdist.services.standalone --store /tmp/labels.sqlite --tokens tokens.json \\
        [--listen 127.0.0.1:PORT] [--depth N] [--lease-seconds S] [--port-file F] [--pool N] \\
        [--tls-cert PEM --tls-key PEM] [--insecure]

Listening beyond loopback needs TLS (``--tls-cert``, ``--tls-key``), or ``--insecure`` to
serve plaintext all the same (a warning says so at every start); without either it is
refused before the store is touched. The token file is the usual one
(:meth:`prefdist.services.auth.TokenTable.from_file`); SIGHUP rereads it (tokens added or
revoked, expiries changed; a file that does not parse keeps the tokens in force, and the
server says why on stderr).
``--port-file`` gets the bound port, written atomically once the server is serving, so a
parent process that asked for port 0 can connect (a graceful stop removes it; a killed
server leaves it behind). It serves until SIGTERM or SIGINT, then stops gracefully: calls in
flight finish, submitted labels are committed, the store closes. Queries are carried over a
restart, as in a run: every query it offered and nobody answered is offered again under its
id, so a label for it is accepted (those leased at a graceful stop are withheld from new
leases for what was left of the lease, every one for a lease period after a crash: their
holders may still answer); a resubmitted request id that was stored gets the stored label.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import os
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from prefdist.core.types import Segment, SegmentTruth
from prefdist.labels.store import LabelStore
from prefdist.queries.queue import QueryQueue
from prefdist.services.auth import TokenFileReloader, TokenTable, reload_on_sighup
from prefdist.services.labeling import LabelingServicer, TaskDescription
from prefdist.services.server import ServerConfig, ServiceHost

TASK = TaskDescription(
    name="synthetic", env_id="none",
    instructions="Synthetic queries from prefdist.services.standalone: random segments with "
                 "no meaning. Pick either clip; oracle-role callers see the true returns.")
# The producer refills once this many queries are missing (fewer for a small depth), so that
# it wakes once per this many labels rather than once per label.
_OFFER_BATCH = 64
# Pool segments are stored this many to a transaction.
_POOL_BATCH = 256


class SyntheticQueries:
    """Keeps ``depth`` queries pending in ``queue``, on a thread of its own.

    Each query pairs two different segments drawn at random from a pool of ``pool`` random
    segments, stored once when the producer starts (a real run, too, pairs a segment into
    several queries). Storing two fresh segments per query would cost the server about as
    much CPU as serving the label (compressing ~2 KB of incompressible floats in 8 arrays),
    which is the reward model's work in a real run, not the labeling path's.
    """

    def __init__(self, queue: QueryQueue, depth: int, steps: int = 25,
                 obs_shape: tuple[int, ...] = (17,), act_shape: tuple[int, ...] = (6,),
                 pool: int = 1024, seed: int | None = None) -> None:
        if depth < 1:
            raise ValueError(f"depth must be at least 1, got {depth}")
        if pool < 2:
            raise ValueError(f"the segment pool needs at least 2 segments, got {pool}")
        self.queue = queue
        self.depth = depth
        self.steps = steps
        self.obs_shape = obs_shape
        self.act_shape = act_shape
        self.pool_size = pool
        self.rng = np.random.default_rng(seed)
        self.pool: list[Segment] = []
        # Refill once this few are pending: the producer wakes once per batch of labels.
        self.low = depth - max(1, min(_OFFER_BATCH, depth // 4))
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="synthetic-queries")
        self.error: BaseException | None = None

    def _segment(self) -> Segment:
        rng, k = self.rng, self.steps
        return Segment(obs=rng.standard_normal((k, *self.obs_shape), dtype=np.float32),
                       acts=rng.uniform(-1, 1, (k, *self.act_shape)).astype(np.float32),
                       truth=SegmentTruth(rng.standard_normal(k, dtype=np.float32)),
                       info={"source": "standalone"})

    def _store_pool(self) -> None:
        for start in range(0, self.pool_size, _POOL_BATCH):  # one transaction per batch
            batch = [self._segment() for _ in range(min(_POOL_BATCH, self.pool_size - start))]
            self.queue.store.put_segments(batch)
            self.pool += batch

    def _pairs(self, n: int) -> list[tuple[Segment, Segment]]:
        a = self.rng.integers(0, len(self.pool), size=n)
        b = (a + self.rng.integers(1, len(self.pool), size=n)) % len(self.pool)  # b != a
        return [(self.pool[i], self.pool[j]) for i, j in zip(a.tolist(), b.tolist(), strict=True)]

    def _pending(self) -> int:
        # Queries withheld after a restart are not counted: labelers meanwhile need others.
        return self.queue.pending() - self.queue.held()

    def fill(self) -> int:
        """Offer queries until ``depth`` are pending (not counting those withheld after a
        restart); return how many were offered."""
        if not self.pool:
            self._store_pool()
        offered = 0
        while (missing := self.depth - self._pending()) > 0 and \
                not self._stopping.is_set():
            n = min(missing, _OFFER_BATCH)
            self.queue.offer_many(self._pairs(n), segments_stored=True)
            offered += n
        return offered

    def start(self) -> None:
        self.queue.subscribe(self._on_change)
        self._thread.start()

    def _on_change(self) -> None:  # the thread that changed the queue
        # Wake the producer only when there is a refill to do, not at every lease and label.
        if self._pending() <= self.low:
            self._wake.set()

    def _run(self) -> None:
        try:
            while not self._stopping.is_set():
                self._wake.clear()  # before counting, so a change meanwhile is not missed
                if self._pending() <= self.low:
                    self.fill()
                else:
                    self._wake.wait(0.5)
        except BaseException as e:  # the store closed under us, or a disk error
            self.error = e
            if not self._stopping.is_set():
                print(f"standalone: the query producer stopped: {e!r}", file=sys.stderr,
                      flush=True)

    def stop(self) -> None:
        self._stopping.set()
        self._wake.set()
        self.queue.unsubscribe(self._on_change)
        if self._thread.is_alive():
            self._thread.join()


def write_port_file(path: str | os.PathLike[str], port: int) -> None:
    """Write ``port`` to ``path`` atomically: a reader sees the whole number or no file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(f"{port}\n")
    os.replace(tmp, path)


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m prefdist.services.standalone",
        description="Serve the LabelingService over synthetic queries (load tests, "
                    "durability tests, labeling-client development).")
    p.add_argument("--store", required=True, help="SQLite label store (created if absent)")
    p.add_argument("--tokens", required=True, help="JSON token file")
    p.add_argument("--listen", default="127.0.0.1:0",
                   help="HOST:PORT to serve on (default 127.0.0.1:0, any free port)")
    p.add_argument("--tls-cert", metavar="PEM", help="serve over TLS with this certificate")
    p.add_argument("--tls-key", metavar="PEM", help="... and this private key")
    p.add_argument("--insecure", action="store_true",
                   help="allow serving without TLS on an address beyond loopback (refused "
                        "otherwise: tokens would travel in clear text); warns at every start")
    p.add_argument("--depth", type=int, default=256,
                   help="queries kept pending (default 256)")
    p.add_argument("--lease-seconds", type=float, default=60.0,
                   help="lease duration (default 60)")
    p.add_argument("--port-file", help="write the bound port here once serving")
    p.add_argument("--steps", type=int, default=25, help="steps per synthetic segment")
    p.add_argument("--obs-dim", type=int, default=17, help="observation size per step")
    p.add_argument("--pool", type=int, default=1024,
                   help="random segments that queries pair (default 1024)")
    p.add_argument("--seed", type=int, default=None, help="seed for the synthetic segments")
    p.add_argument("--max-concurrent-rpcs", type=int, default=1024)
    p.add_argument("--grace-seconds", type=float, default=5.0,
                   help="how long calls in flight get to finish at shutdown")
    args = p.parse_args(argv)
    if args.depth < 1 or args.steps < 1 or args.obs_dim < 1:
        p.error("--depth, --steps and --obs-dim must be at least 1")
    if args.pool < 2:
        p.error("--pool must be at least 2")
    return args


def _log(message: str) -> None:
    print(f"standalone: {message}", file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    args = _parse_args(argv)
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        stop.set()

    # Installed first, so a signal during start-up still ends in a clean stop.
    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        tokens = TokenTable.from_file(args.tokens)
        config = ServerConfig(listen=args.listen, max_concurrent_rpcs=args.max_concurrent_rpcs,
                              grace_seconds=args.grace_seconds, tls_cert=args.tls_cert,
                              tls_key=args.tls_key, insecure=args.insecure)
        config.check_transport()  # before the store is created
        if warning := config.insecure_warning():
            print(f"standalone: {warning}", file=sys.stderr, flush=True)
        store = LabelStore(args.store)
    except ValueError as e:
        print(f"standalone: {e}", file=sys.stderr)
        return 2
    queue = QueryQueue(store, lease_seconds=args.lease_seconds,
                       hold_restored_seconds=args.lease_seconds)
    producer = SyntheticQueries(queue, args.depth, steps=args.steps, obs_shape=(args.obs_dim,),
                                pool=args.pool, seed=args.seed)
    host = None
    reloader = TokenFileReloader(args.tokens, tokens.update, _log)
    hangup = contextlib.ExitStack()
    hangup.enter_context(reload_on_sighup(reloader))
    try:
        started = time.perf_counter()
        producer.fill()  # serve with a full pool, so the first clients find work
        producer.start()
        host = ServiceHost([LabelingServicer(queue, tokens, TASK, server_config=config)],
                           config)
        # What exists now (modules, protobuf descriptors, the pool) lives as long as the
        # process: keep the garbage collector from scanning it again and again.
        gc.freeze()
        if args.port_file:
            write_port_file(args.port_file, host.port)
        print(f"standalone: serving LabelingService on {host.address} (store {args.store}, "
              f"{store.comparison_count()} labels stored, {queue.pending()} queries pending "
              f"({len(queue.restored)} offered before a restart), "
              f"ready in {time.perf_counter() - started:.1f} s)", flush=True)
        while not stop.wait(0.5):
            if producer.error is not None:
                return 1
    except ValueError as e:  # e.g. the address is in use
        print(f"standalone: {e}", file=sys.stderr)
        return 2
    finally:
        hangup.close()
        reloader.close()
        producer.stop()
        if host is not None:
            host.stop()
        queue.close()
        store.close()
        if args.port_file and host is not None:
            Path(args.port_file).unlink(missing_ok=True)
    print("standalone: stopped", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
