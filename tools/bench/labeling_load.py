"""Load test of the labeling path: lease + submit cycles against a standalone LabelingService.

Starts ``python -m prefdist.services.standalone`` on 127.0.0.1 (synthetic queries, the real
servicer, queue and SQLite store) as a subprocess, then drives LeaseQuery -> SubmitLabel
cycles from ``--clients`` client processes, each with its own gRPC channel and oracle-role
token (so no clips are needed), each label with a fresh UUID request id.

* Open loop (``--rate R``): cycles are scheduled at R per second in all, split evenly among
  the clients and staggered; a cycle's latency runs from its *scheduled* start, so a client
  held up by a slow call does not hide the delay it causes (no coordinated omission).
* Closed loop (no ``--rate``): every client runs cycles back to back: the maximum.

The first ``--warmup`` seconds (2 by default) are run but not measured; ``--seconds`` are
measured after them. Any non-OK status is an error, and so is a lease that returns no query
(the producer keeps ``--depth`` queries pending, far more than a run consumes between its
refills). The server's RSS is sampled from /proc over the run. At the end the server is
stopped (SIGKILL by default, so that only what was committed counts; ``--stop term`` for a
graceful stop), the store is opened read-only, and every label whose SubmitLabel returned
OK must be in it exactly once (``durable_ok``).

``--baseline`` runs the same load against a no-op LabelingService on the same ServiceHost
(no auth, queue or store: LeaseQuery returns one fixed query, SubmitLabel echoes): the
ceiling that gRPC and the client processes leave on this machine at this moment, to read the
real figure against on a shared, noisy machine (no durability check then).

The last line is ``key=value`` pairs. Examples::

    python tools/bench/labeling_load.py --clients 64 --seconds 20 --rate 200
    python tools/bench/labeling_load.py --clients 64 --seconds 20
    python tools/bench/labeling_load.py --clients 64 --seconds 20 --baseline
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import signal
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

# Imported before the clients fork, so that each client process starts with them loaded.
# No channel exists in this process when it forks (gRPC's threads start with the first).
import grpc
import numpy as np

from prefdist.services.auth import Identity, Role, generate_tokens, metadata
from prefdist.v1 import labeling_pb2 as pb
from prefdist.v1 import labeling_pb2_grpc as pb_grpc

HOST = "127.0.0.1"
_CALL_TIMEOUT_S = 10.0


# --------------------------------------------------------------------------------- clients


def _client(index: int, address: str, token: str, interval: float | None, phase: float,
            nice: int, start: Any, go: Any, ready: Any, out: str) -> None:
    """One client process: cycles from ``start[0]`` until ``start[2]``; results to ``out``."""
    if nice:
        os.nice(nice)
    channel = grpc.insecure_channel(address)
    stub = pb_grpc.LabelingServiceStub(channel)
    md = metadata(token)
    stub.GetIdentity(pb.GetIdentityRequest(), metadata=md, timeout=30.0)  # connect, warm
    ready.put(index)
    go.wait()
    t0, t_measure, t_end = start[0], start[1], start[2]
    cpu_at_measure = None  # this process's CPU time when the measured window opened
    lease_request = pb.LeaseQueryRequest()
    ok_rows: list[tuple[float, float, float]] = []  # scheduled start, cycle s, lease s
    errors: list[tuple[float, str]] = []
    acked: list[str] = []
    n = 0
    while True:
        if interval is None:
            scheduled = time.monotonic()
        else:
            scheduled = t0 + phase + n * interval
            delay = scheduled - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        if scheduled >= t_end:
            break
        if cpu_at_measure is None and scheduled >= t_measure:
            cpu_at_measure = time.process_time()
        n += 1
        try:
            lease = stub.LeaseQuery(lease_request, metadata=md, timeout=_CALL_TIMEOUT_S)
            leased = time.monotonic()
            if not lease.HasField("query"):
                errors.append((scheduled, "NO_QUERY"))
                continue
            q = lease.query
            choice = pb.CHOICE_LEFT if q.left.true_return >= q.right.true_return \
                else pb.CHOICE_RIGHT
            request_id = uuid.uuid4().hex
            stub.SubmitLabel(pb.SubmitLabelRequest(query_id=q.query_id, choice=choice,
                                                   request_id=request_id),
                             metadata=md, timeout=_CALL_TIMEOUT_S)
            done = time.monotonic()
        except grpc.RpcError as e:
            errors.append((scheduled, e.code().name))
            continue
        acked.append(request_id)
        ok_rows.append((scheduled, done - scheduled, leased - scheduled))
    cpu = time.process_time() - cpu_at_measure if cpu_at_measure is not None else 0.0
    channel.close()
    Path(out).write_text(json.dumps({"ok": ok_rows, "errors": errors, "acked": acked,
                                     "cpu": cpu}))


def _async_clients(indices: list[int], address: str, tokens: list[str], interval: float | None,
                   phases: list[float], nice: int, start: Any, go: Any, ready: Any,
                   outs: list[str]) -> None:
    """Several clients in one process (``--processes``): each an asyncio task with a
    grpc.aio channel of its own, running the same cycle as :func:`_client`."""
    import asyncio

    if nice:
        os.nice(nice)

    async def one(token: str, phase: float, out: str) -> None:
        async with grpc.aio.insecure_channel(address) as channel:
            stub = pb_grpc.LabelingServiceStub(channel)
            md = metadata(token)
            await stub.GetIdentity(pb.GetIdentityRequest(), metadata=md, timeout=30.0)
            await ready_event.wait()
            t0, t_end = start[0], start[2]
            ok_rows: list[tuple[float, float, float]] = []
            errors: list[tuple[float, str]] = []
            acked: list[str] = []
            lease_request = pb.LeaseQueryRequest()
            n = 0
            while True:
                if interval is None:
                    scheduled = time.monotonic()
                else:
                    scheduled = t0 + phase + n * interval
                    delay = scheduled - time.monotonic()
                    if delay > 0:
                        await asyncio.sleep(delay)
                if scheduled >= t_end:
                    break
                n += 1
                try:
                    lease = await stub.LeaseQuery(lease_request, metadata=md,
                                                  timeout=_CALL_TIMEOUT_S)
                    leased = time.monotonic()
                    if not lease.HasField("query"):
                        errors.append((scheduled, "NO_QUERY"))
                        continue
                    q = lease.query
                    choice = pb.CHOICE_LEFT if q.left.true_return >= q.right.true_return \
                        else pb.CHOICE_RIGHT
                    request_id = uuid.uuid4().hex
                    await stub.SubmitLabel(pb.SubmitLabelRequest(
                        query_id=q.query_id, choice=choice, request_id=request_id),
                        metadata=md, timeout=_CALL_TIMEOUT_S)
                    done = time.monotonic()
                except grpc.RpcError as e:
                    errors.append((scheduled, e.code().name))
                    continue
                acked.append(request_id)
                ok_rows.append((scheduled, done - scheduled, leased - scheduled))
            results[out] = {"ok": ok_rows, "errors": errors, "acked": acked}

    results: dict[str, Any] = {}
    ready_event: asyncio.Event

    async def main() -> None:
        nonlocal ready_event
        ready_event = asyncio.Event()
        tasks = [asyncio.create_task(one(tok, ph, out))
                 for tok, ph, out in zip(tokens, phases, outs, strict=True)]
        await asyncio.sleep(1.0)  # let every channel connect
        for index in indices:
            ready.put(index)
        await asyncio.get_running_loop().run_in_executor(None, go.wait)
        ready_event.set()
        await asyncio.sleep(max(0.0, start[1] - time.monotonic()))
        cpu_start = time.process_time()
        await asyncio.gather(*tasks)
        cpu = time.process_time() - cpu_start
        for out in outs:  # the process's CPU, split evenly among its clients
            Path(out).write_text(json.dumps({**results[out], "cpu": cpu / len(outs)}))

    asyncio.run(main())


# --------------------------------------------------------------------------------- server


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def _cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of ``pid`` (all its threads), from /proc."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _thread_cpu(pid: int) -> dict[str, float]:
    """CPU seconds of each of ``pid``'s threads, summed by thread name."""
    out: dict[str, float] = {}
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            name = (task / "comm").read_text().strip()
            fields = (task / "stat").read_text().rpartition(")")[2].split()
        except OSError:
            continue
        cpu = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        out[name] = out.get(name, 0.0) + cpu
    return out


def _machine_busy() -> tuple[float, float]:
    """(busy, total) jiffies of the whole machine, from /proc/stat."""
    values = [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    idle = values[3] + values[4]
    return sum(values) - idle, sum(values)


class RssSampler(threading.Thread):
    def __init__(self, pid: int, every: float = 0.25) -> None:
        super().__init__(daemon=True)
        self.pid, self.every = pid, every
        self.samples: list[tuple[float, float]] = []
        self._halt = threading.Event()

    def run(self) -> None:
        while not self._halt.is_set():
            rss = _rss_mb(self.pid)
            if rss is not None:
                self.samples.append((time.monotonic(), rss))
            self._halt.wait(self.every)

    def stop(self) -> None:
        self._halt.set()
        self.join()

    def at(self, t: float) -> float:
        """The sample nearest ``t``."""
        return min(self.samples, key=lambda s: abs(s[0] - t))[1]


def null_server(port_file: str) -> int:
    """Serve a no-op LabelingService on the real ServiceHost until SIGTERM (``--baseline``)."""
    from prefdist.services.server import ServiceHost
    from prefdist.services.standalone import write_port_file

    class Null(pb_grpc.LabelingServiceServicer):
        name = pb.DESCRIPTOR.services_by_name["LabelingService"].full_name
        lease = pb.LeaseQueryResponse(query=pb.Query(
            query_id="null", left=pb.Clip(segment_id="a", true_return=1.0),
            right=pb.Clip(segment_id="b", true_return=0.0)))

        def add_to(self, server: grpc.aio.Server) -> None:
            pb_grpc.add_LabelingServiceServicer_to_server(self, server)

        async def close(self) -> None:
            pass

        async def LeaseQuery(self, request: Any, context: Any) -> Any:
            return self.lease

        async def SubmitLabel(self, request: Any, context: Any) -> Any:
            return pb.SubmitLabelResponse(label=pb.Label(
                query_id=request.query_id, request_id=request.request_id,
                choice=request.choice))

        async def GetIdentity(self, request: Any, context: Any) -> Any:
            return pb.GetIdentityResponse()

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    host = ServiceHost([Null()])
    write_port_file(port_file, host.port)
    while not stop.wait(0.5):
        pass
    host.stop()
    return 0


def start_server(workdir: Path, store: Path, tokens: Path, depth: int,
                 lease_seconds: float, baseline: bool = False) -> tuple[subprocess.Popen, str]:
    port_file = workdir / "port"
    port_file.unlink(missing_ok=True)
    log = open(workdir / "server.log", "ab")  # noqa: SIM115 (the child keeps it)
    if baseline:
        command = [sys.executable, __file__, "--null-server", str(port_file)]
    else:
        command = [sys.executable, "-m", "prefdist.services.standalone", "--store", str(store),
                   "--tokens", str(tokens), "--listen", f"{HOST}:0", "--port-file",
                   str(port_file), "--depth", str(depth), "--lease-seconds", str(lease_seconds)]
    proc = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 120
    while not port_file.exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            proc.wait()
            log.close()
            tail = (workdir / "server.log").read_text(errors="replace")[-2000:]
            raise SystemExit(f"the server did not start:\n{tail}")
        time.sleep(0.05)
    return proc, f"{HOST}:{int(port_file.read_text())}"


def stored_request_ids(store: Path) -> list[str]:
    """Every stored label's request id, read through a read-only connection."""
    conn = sqlite3.connect(f"file:{store}?mode=ro", uri=True)
    try:
        return [row[0] for row in conn.execute("SELECT request_id FROM comparisons")]
    finally:
        conn.close()


# ----------------------------------------------------------------------------------- main


def _percentile_ms(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q) * 1e3) if len(values) else float("nan")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--clients", type=int, default=64)
    p.add_argument("--seconds", type=float, default=20.0, help="measured seconds")
    p.add_argument("--rate", type=float, default=None,
                   help="offered labels per second in all (open loop); closed loop without")
    p.add_argument("--warmup", type=float, default=2.0, help="seconds run before measuring")
    p.add_argument("--depth", type=int, default=4096, help="queries the server keeps pending")
    p.add_argument("--lease-seconds", type=float, default=60.0)
    p.add_argument("--stop", choices=["kill", "term"], default="kill",
                   help="how to stop the server before the durability check")
    p.add_argument("--workdir", help="keep the store, tokens and server log here")
    p.add_argument("--baseline", action="store_true",
                   help="drive a no-op LabelingService instead (the gRPC ceiling)")
    p.add_argument("--null-server", metavar="PORT_FILE", help=argparse.SUPPRESS)
    p.add_argument("--processes", type=int, default=None,
                   help="run the clients as grpc.aio tasks spread over this many processes "
                   "(default: one sync client per process)")
    p.add_argument("--client-nice", type=int, default=0,
                   help="run the client processes at this nice value (e.g. 10: the server "
                        "is served first, as if the clients were on other machines)")
    args = p.parse_args(argv)
    if args.null_server:
        return null_server(args.null_server)
    if args.clients < 1 or args.seconds <= 0 or (args.rate is not None and args.rate <= 0):
        p.error("--clients, --seconds and --rate must be positive")

    tmp = None
    if args.workdir:
        workdir = Path(args.workdir)
        workdir.mkdir(parents=True, exist_ok=True)
    else:
        tmp = tempfile.TemporaryDirectory(prefix="labeling_load_")
        workdir = Path(tmp.name)
    try:
        return run(args, workdir)
    finally:
        if tmp is not None:
            tmp.cleanup()


def run(args: argparse.Namespace, workdir: Path) -> int:
    store, token_file = workdir / "labels.sqlite", workdir / "tokens.json"
    for stale in (store, Path(f"{store}-wal"), Path(f"{store}-shm"), token_file,
                  *workdir.glob("client-*.json")):
        stale.unlink(missing_ok=True)  # every run starts from an empty store
    tokens = generate_tokens(token_file, [Identity(f"oracle-{i}", Role.ORACLE)
                                          for i in range(args.clients)])
    server, address = start_server(workdir, store, token_file, args.depth, args.lease_seconds,
                                   args.baseline)
    procs: list[Any] = []
    try:
        return drive(args, workdir, store, tokens, server, address, procs)
    finally:
        for proc in procs:
            if proc.is_alive():
                proc.kill()
        if server.poll() is None:
            server.kill()
            server.wait()


def drive(args: argparse.Namespace, workdir: Path, store: Path, tokens: dict[str, str],
          server: subprocess.Popen, address: str, procs: list[Any]) -> int:
    mode = "closed loop" if args.rate is None else f"open loop at {args.rate:g} labels/s"
    if args.baseline:
        mode += ", against the no-op baseline servicer"
    print(f"server pid {server.pid} on {address}; {args.clients} clients, {mode}, "
          f"{args.warmup:g} s warm-up + {args.seconds:g} s measured", flush=True)
    ctx = mp.get_context("fork")
    start = ctx.Array("d", 3)
    go, ready = ctx.Event(), ctx.Queue()
    interval = None if args.rate is None else args.clients / args.rate
    phases = [0.0 if args.rate is None else i / args.rate for i in range(args.clients)]
    outs = [str(workdir / f"client-{i}.json") for i in range(args.clients)]
    if args.processes is None:  # one sync client per process
        for i in range(args.clients):
            proc = ctx.Process(target=_client, args=(i, address, tokens[f"oracle-{i}"],
                                                     interval, phases[i], args.client_nice,
                                                     start, go, ready, outs[i]), daemon=True)
            proc.start()
            procs.append(proc)
    else:  # the clients spread over --processes processes, as grpc.aio tasks
        for p in range(args.processes):
            mine = list(range(p, args.clients, args.processes))
            proc = ctx.Process(target=_async_clients, args=(
                mine, address, [tokens[f"oracle-{i}"] for i in mine], interval,
                [phases[i] for i in mine], args.client_nice, start, go, ready,
                [outs[i] for i in mine]), daemon=True)
            proc.start()
            procs.append(proc)
    for _ in range(args.clients):
        ready.get(timeout=120)
    rss = RssSampler(server.pid)  # started after the fork: the clients get no thread of it
    rss.start()
    t0 = time.monotonic() + 0.2
    t_measure, t_end = t0 + args.warmup, t0 + args.warmup + args.seconds
    start[0], start[1], start[2] = t0, t_measure, t_end
    go.set()
    # CPU use over the measured window: the server's, and the whole machine's.
    time.sleep(max(0.0, t_measure - time.monotonic()))
    cpu0, busy0, threads0 = _cpu_seconds(server.pid), _machine_busy(), _thread_cpu(server.pid)
    time.sleep(max(0.0, t_end - time.monotonic()))
    cpu1, busy1, threads1 = _cpu_seconds(server.pid), _machine_busy(), _thread_cpu(server.pid)
    for proc in procs:
        proc.join(timeout=_CALL_TIMEOUT_S * 2 + 10)
    hung = sum(1 for proc in procs if proc.is_alive() or proc.exitcode != 0)
    rss.stop()

    if args.stop == "kill":
        server.kill()
    else:
        server.send_signal(signal.SIGTERM)
    server.wait(timeout=60)

    ok, errors, acked, client_cpu = [], [], [], 0.0
    for i in range(args.clients):
        path = workdir / f"client-{i}.json"
        if not path.exists():
            continue
        data = json.loads(path.read_text())
        ok += data["ok"]
        errors += data["errors"]
        acked += data["acked"]
        client_cpu += data["cpu"]
    rows = np.array([r for r in ok if t_measure <= r[0] < t_end]).reshape(-1, 3)
    latency, lease_latency = rows[:, 1], rows[:, 2]
    by_code: dict[str, int] = {}
    for _, code in errors:
        by_code[code] = by_code.get(code, 0) + 1

    stored = [] if args.baseline else stored_request_ids(store)
    stored_set = set(stored)
    missing = [r for r in acked if r not in stored_set]
    duplicates = len(stored) - len(stored_set)
    unacked_stored = len(stored_set - set(acked))
    durable_ok: bool | str = not missing and duplicates == 0 and len(set(acked)) == len(acked)
    if args.baseline:
        durable_ok = "n/a"

    samples = [s for s in rss.samples if t0 <= s[0] <= t_end]
    rss_start, rss_end = rss.at(t_measure), rss.at(t_end)
    peak_rss = max(s[1] for s in samples) if samples else float("nan")
    measured = args.seconds
    server_cores = (cpu1 - cpu0) / measured if cpu0 is not None and cpu1 is not None \
        else float("nan")
    machine_busy = (busy1[0] - busy0[0]) / max(1, busy1[1] - busy0[1])
    labels_per_s = len(rows) / measured
    errors_total = len(errors) + hung

    print(f"cycles measured: {len(rows)} OK in {measured:g} s = {labels_per_s:,.0f} labels/s "
          f"(offered: {'max' if args.rate is None else f'{args.rate:g}/s'})")
    print(f"lease+submit latency: p50 {_percentile_ms(latency, 50):.2f} ms, "
          f"p90 {_percentile_ms(latency, 90):.2f} ms, p99 {_percentile_ms(latency, 99):.2f} ms, "
          f"max {_percentile_ms(latency, 100):.2f} ms; lease alone p50 "
          f"{_percentile_ms(lease_latency, 50):.2f} ms, p99 "
          f"{_percentile_ms(lease_latency, 99):.2f} ms")
    failed = f", {hung} clients failed" if hung else ""
    print(f"errors: {errors_total} ({by_code or 'none'}{failed})")
    quarters = [rss.at(t_measure + q * args.seconds / 4) for q in range(5)]
    print(f"server RSS: {rss_start:.1f} MB at the start of the measured window, "
          f"{rss_end:.1f} MB at its end, peak {peak_rss:.1f} MB (by quarter: "
          + " / ".join(f"{v:.1f}" for v in quarters) + " MB)")
    client_cores = client_cpu / measured
    other = machine_busy * (os.cpu_count() or 1) - server_cores - client_cores
    print(f"CPU over the measured window (cores): server {server_cores:.2f}, clients "
          f"{client_cores:.2f}, other processes {max(0.0, other):.2f}; machine "
          f"{machine_busy * 100:.0f}% busy ({os.cpu_count()} cores); per label: server "
          f"{server_cores / max(labels_per_s, 1e-9) * 1e3:.2f} ms, clients "
          f"{client_cores / max(labels_per_s, 1e-9) * 1e3:.2f} ms")
    by_thread = sorted(((n, (c - threads0.get(n, 0.0)) / measured) for n, c in threads1.items()),
                       key=lambda x: -x[1])
    print("server CPU by thread (cores): " + ", ".join(f"{n} {c:.2f}" for n, c in by_thread
                                                        if c >= 0.005))
    if not args.baseline:
        print(f"durability ({'SIGKILL' if args.stop == 'kill' else 'SIGTERM'}, then "
              f"read-only): {len(acked)} labels acknowledged, {len(stored)} stored, "
              f"{len(missing)} acknowledged but missing, {duplicates} duplicated, "
              f"{unacked_stored} stored without an acknowledgement")
    summary = {
        "p50_ms": round(_percentile_ms(latency, 50), 3),
        "p99_ms": round(_percentile_ms(latency, 99), 3),
        "labels_per_s": round(labels_per_s, 1),
        "errors": errors_total,
        "peak_rss_mb": round(peak_rss, 1),
        "rss_start_mb": round(rss_start, 1),
        "rss_end_mb": round(rss_end, 1),
        "durable_ok": durable_ok,
        "clients": args.clients,
        "seconds": args.seconds,
        "offered_rate": "max" if args.rate is None else args.rate,
        "client_nice": args.client_nice,
        "baseline": args.baseline,
        "server_cores": round(server_cores, 2),
        "client_cores": round(client_cpu / measured, 2),
        "acked": len(acked),
    }
    print(" ".join(f"{k}={v}" for k, v in summary.items()), flush=True)
    return 0 if durable_ok and errors_total == 0 else 1  # "n/a" is true


if __name__ == "__main__":
    sys.exit(main())
