"""A real `ray up` of deploy/local.yaml on this one machine, its hosts Linux namespaces.

    sudo .venv/bin/python deploy/netns_cluster.py   # root: it makes network namespaces

It builds a private network (10.77.0.0/24 on a bridge in a namespace of its own, with no
way out) and hosts on it, each with its own address, PID and mount namespace, home and
/tmp, and an sshd: a client (10.77.0.2) that runs the `ray` commands as a user's laptop
would, a head (.10) and worker hosts (.11, .12). From the client it runs, as
deploy/README.md says for machines you already have:

1. `ray up` of local.yaml with the hosts' addresses filled in (see ``namespace_config``);
   the head's autoscaler then starts Ray on the worker hosts over SSH;
2. `ray dashboard` (the SSH tunnel to the head's dashboard) and `ray job submit` of a
   synthetic-feedback pendulum run on the cluster;
3. once the run has made policy updates, every process of a worker host that holds an env
   worker is killed (the host is lost); the run must finish;
4. `ray down`, then the namespaces and everything in them are removed (also on failure, on
   SIGINT and SIGTERM; and if this script is SIGKILLed, the hosts die with it and the next
   start removes the namespaces and files it left).

Every address in use belongs to these namespaces: nothing here listens on, or sends
from, this machine's own network. Its last line is a JSON summary; it exits 0 when the run
finished after the loss, 1 when something failed, 77 when this machine cannot make the
hosts (the reason is printed). tests/test_netns_cluster.py runs it.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import ctypes
import importlib.util
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import yaml

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "deploy" / "local.yaml"
PREFIX = "pdnc"  # namespaces are pdnc<pid of the script>-<host>
SKIP = 77  # exit status when the hosts cannot be made here
# Ray's [default] extras, which `ray job submit` needs on the head (its dashboard).
DASHBOARD_MODULES = ("aiohttp", "aiohttp_cors", "opencensus", "prometheus_client", "pydantic")
VENV_BIN = Path(sys.executable).parent
ANSI = re.compile(r"\x1b\[[0-9;]*m")


class Unavailable(RuntimeError):
    """This machine cannot make the hosts; the message says what is missing."""


class Failed(RuntimeError):
    """A step of the flow did not do what it should."""


class Stopped(Failed):
    """SIGINT or SIGTERM: the flow stops, and removes what it made."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"stopped by {signal.Signals(signum).name}")
        self.signum = signum


def missing_prerequisites() -> str | None:
    """Why this machine cannot run the cluster, or None when it can."""
    if sys.platform != "linux":
        return "network namespaces need Linux"
    for tool in ("ip", "unshare", "nsenter", "mount", "ssh", "ssh-keygen", "rsync"):
        if shutil.which(tool) is None:
            return f"`{tool}` is not installed"
    if sshd() is None:
        return "no sshd (Debian: apt-get install openssh-server)"
    for module in DASHBOARD_MODULES:
        if importlib.util.find_spec(module) is None:
            return (f"`ray job submit` needs Ray's dashboard, and {module} is missing: "
                    "pip install -e '.[cluster]' torch==2.13.0")
    if not (VENV_BIN / "ray").exists():
        return f"no `ray` script beside {sys.executable}"
    probe = f"{PREFIX}{os.getpid()}-probe"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if made.returncode != 0:
        return f"cannot make a network namespace (root with CAP_NET_ADMIN needed): " \
               f"{made.stderr.strip()}"
    subprocess.run(["ip", "netns", "delete", probe], capture_output=True)
    unshared = subprocess.run(["unshare", "--pid", "--fork", "--mount-proc", "true"],
                              capture_output=True, text=True)
    if unshared.returncode != 0:
        return f"cannot make PID and mount namespaces: {unshared.stderr.strip()}"
    return None


def sshd() -> str | None:
    return shutil.which("sshd") or next(
        (p for p in ("/usr/sbin/sshd", "/usr/local/sbin/sshd") if os.access(p, os.X_OK)), None)


# -- the config --------------------------------------------------------------------------------


def namespace_config(shipped: dict[str, Any], head_ip: str, worker_ips: Sequence[str],
                     num_cpus: int = 1) -> dict[str, Any]:
    """deploy/local.yaml as these hosts need it, and nothing more changed:

    * the hosts' addresses and the SSH user (root; the key stays ``~/.ssh/id_ed25519``);
    * no ``docker`` section: the hosts share this machine's files and have no Docker, so
      the nodes run Ray from this checkout's venv (on PATH in each host's ~/.bashrc, as the
      image has it) instead of the image;
    * ``--num-cpus`` on each `ray start`: every host would otherwise offer Ray all of this
      machine's cores.
    """
    config = copy.deepcopy(shipped)
    config["provider"].update(head_ip=head_ip, worker_ips=list(worker_ips))
    config["auth"]["ssh_user"] = "root"
    config.pop("docker")
    for key in ("head_start_ray_commands", "worker_start_ray_commands"):
        config[key] = [re.sub(r"\bray start\b", f"ray start --num-cpus={num_cpus}", command)
                       for command in config[key]]
    return config


# -- hosts -------------------------------------------------------------------------------------


def _die_with_parent() -> None:
    """In the child before exec: SIGKILL when this script dies, however it dies."""
    ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


@dataclass
class Host:
    name: str
    ip: str
    netns: str
    root: Path  # on this machine's filesystem: home/ (the host's /root) and tmp/ (its /tmp)
    init: subprocess.Popen[bytes] | None = None

    @property
    def home(self) -> Path:
        return self.root / "home"

    @property
    def tmp(self) -> Path:
        return self.root / "tmp"


def netns_pids(netns: str) -> list[int]:
    result = subprocess.run(["ip", "netns", "pids", netns], capture_output=True, text=True)
    return [int(p) for p in result.stdout.split()]


def command_line(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode().strip()
    except OSError:
        return ""


def kill_netns_processes(netns: str, timeout: float = 10.0) -> int:
    """SIGKILL every process in the network namespace until none is left; how many."""
    killed: set[int] = set()
    deadline = time.monotonic() + timeout
    while pids := netns_pids(netns):
        for pid in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
            killed.add(pid)
        if time.monotonic() > deadline:
            raise Failed(f"processes {pids} of {netns} outlived SIGKILL")
        time.sleep(0.1)
    return len(killed)


def remove_stale(base_dir: Path) -> list[str]:
    """The namespaces and host files of earlier runs of this script that died without
    removing them (SIGKILLed: their hosts died with them)."""
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    removed = []
    for name in (line.split()[0] for line in listed.splitlines() if line.strip()):
        match = re.fullmatch(rf"{PREFIX}(\d+)-\w+", name)
        if match and not Path(f"/proc/{match[1]}").exists():
            kill_netns_processes(name)
            subprocess.run(["ip", "netns", "delete", name], capture_output=True)
            removed.append(name)
    for path in base_dir.glob("netns-cluster-*-*"):
        match = re.fullmatch(r"netns-cluster-(\d+)-\w+", path.name)
        if match and path.is_dir() and not Path(f"/proc/{match[1]}").exists():
            shutil.rmtree(path, ignore_errors=True)
            removed.append(str(path))
    return removed


class Network:
    """A bridge in a namespace of its own and hosts on it; ``close`` removes it all."""

    def __init__(self, base: Path, subnet: str, workers: int, log: Callable[[str], None]) -> None:
        self.base = base
        self.log = log
        tag = f"{PREFIX}{os.getpid()}"
        self.bridge = f"{tag}-br"
        names = ["client", "head", *(f"worker{i}" for i in range(1, workers + 1))]
        ips = [f"{subnet}.2", *(f"{subnet}.{10 + i}" for i in range(workers + 1))]
        self.hosts = {name: Host(name, ip, f"{tag}-{name}", base / name)
                      for name, ip in zip(names, ips, strict=True)}
        self.made: list[str] = []
        self.key = base / "id_ed25519"

    @property
    def client(self) -> Host:
        return self.hosts["client"]

    @property
    def head(self) -> Host:
        return self.hosts["head"]

    @property
    def workers(self) -> list[Host]:
        return [h for name, h in self.hosts.items() if name.startswith("worker")]

    def _ip(self, *args: str) -> None:
        result = subprocess.run(["ip", *args], capture_output=True, text=True)
        if result.returncode != 0:
            raise Failed(f"ip {' '.join(args)}: {result.stderr.strip()}")

    def _add_netns(self, name: str) -> None:
        self._ip("netns", "add", name)
        self.made.append(name)
        self._ip("-n", name, "link", "set", "lo", "up")

    def build(self) -> None:
        # The bridge's namespace has no other interface: nothing can leave it.
        self._add_netns(self.bridge)
        self._ip("-n", self.bridge, "link", "add", "br0", "type", "bridge")
        self._ip("-n", self.bridge, "link", "set", "br0", "up")
        subprocess.run(["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-C", "netns-cluster",
                        "-f", str(self.key)], check=True)
        for index, host in enumerate(self.hosts.values()):
            self._add_netns(host.netns)
            # Both ends made where they belong: no interface ever exists in this
            # machine's own namespace.
            self._ip("-n", self.bridge, "link", "add", f"p{index}", "type", "veth",
                     "peer", "name", "eth0", "netns", host.netns)
            self._ip("-n", self.bridge, "link", "set", f"p{index}", "master", "br0", "up")
            self._ip("-n", host.netns, "addr", "add", f"{host.ip}/24", "dev", "eth0")
            self._ip("-n", host.netns, "link", "set", "eth0", "up")
            # Ray finds a node's address from the route to a public one (nothing is sent);
            # this route ends in the bridge, which has no way out.
            self._ip("-n", host.netns, "route", "add", "default", "dev", "eth0")
            self._prepare(host)
            self._start(host)
        self.log(f"network {self.bridge}: " + ", ".join(
            f"{h.name} {h.ip}" for h in self.hosts.values()))
        for host in self.hosts.values():
            if host is not self.client:
                self._wait_for_ssh(host)

    def _prepare(self, host: Host) -> None:
        ssh = host.home / ".ssh"
        ssh.mkdir(parents=True, mode=0o700)
        host.home.chmod(0o700)
        host.tmp.mkdir(mode=0o1777)
        host.tmp.chmod(0o1777)
        # What the image gives a node: Ray and prefdist (this checkout) on the login shell's
        # PATH; the launcher's commands source ~/.bashrc.
        (host.home / ".bashrc").write_text(
            f"export PATH={VENV_BIN}:$PATH\n"
            f"export PYTHONPATH={ROOT}\n"
            "export RAY_USAGE_STATS_ENABLED=0\n")
        if host is self.client:
            shutil.copy(self.key, ssh / "id_ed25519")
            (ssh / "id_ed25519").chmod(0o600)
            return
        shutil.copy(self.key.with_suffix(".pub"), ssh / "authorized_keys")
        subprocess.run(["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-f",
                        str(ssh / "host_ed25519")], check=True)
        (ssh / "sshd_config").write_text(
            f"ListenAddress {host.ip}:22\n"
            "HostKey /root/.ssh/host_ed25519\n"
            "AuthorizedKeysFile /root/.ssh/authorized_keys\n"
            "PermitRootLogin prohibit-password\n"
            "PasswordAuthentication no\n"
            "KbdInteractiveAuthentication no\n"
            "UsePAM no\n"
            "PidFile none\n"
            "PrintMotd no\n"
            # Ray's launcher multiplexes many sessions over one connection per host.
            "MaxSessions 64\n"
            "MaxStartups 64\n"
            "Subsystem sftp internal-sftp\n")

    def _start(self, host: Host) -> None:
        """The host's first process: PID 1 of its own PID namespace, in its own mount
        namespace with its own /root (SSH keys, ~/.bashrc, Ray's bootstrap files) and /tmp
        (Ray's session files, the launcher's SSH sockets and cluster state); it runs sshd
        (not on the client) and reaps orphans as an init does."""
        argv = [sys.executable, str(Path(__file__).resolve()), "--host-init",
                str(host.home), str(host.tmp)]
        if host is not self.client:
            argv += [str(sshd()), "-D", "-e", "-f", "/root/.ssh/sshd_config"]
        with open(host.root / "init.log", "wb") as log:
            host.init = subprocess.Popen(
                ["ip", "netns", "exec", host.netns, "unshare", "--pid", "--fork",
                 "--mount-proc", "--kill-child", *argv],
                stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                preexec_fn=_die_with_parent)

    def _wait_for_ssh(self, host: Host, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while True:
            result = self.run(["ssh", "-i", "/root/.ssh/id_ed25519", "-o", "BatchMode=yes",
                               "-o", "StrictHostKeyChecking=no",
                               "-o", "UserKnownHostsFile=/dev/null", "-o", "LogLevel=ERROR",
                               "-o", "ConnectTimeout=5", f"root@{host.ip}", "true"],
                              timeout=30, echo=False)
            if result.returncode == 0:
                return
            if time.monotonic() > deadline:
                raise Failed(f"no SSH to {host.name} ({host.ip}): {result.stdout.strip()}\n"
                             f"{(host.root / 'init.log').read_text()}")
            time.sleep(0.5)

    def client_argv(self, argv: Sequence[str]) -> list[str]:
        """``argv`` run on the client: in its network, mount and PID namespaces."""
        assert self.client.init is not None
        init = self._init_pid(self.client)
        env = {"PATH": f"{VENV_BIN}:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
               "HOME": "/root", "USER": "root", "LANG": "C.UTF-8",
               "RAY_USAGE_STATS_ENABLED": "0", "PYTHONUNBUFFERED": "1"}
        return ["nsenter", "-t", str(init), "-n", "-m", "-p", "--", "env", "-i", "-C", "/root",
                *(f"{k}={v}" for k, v in env.items()), *argv]

    def _init_pid(self, host: Host, timeout: float = 10.0) -> int:
        """The host's init, seen from here: the child of its `unshare`."""
        assert host.init is not None
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for pid in netns_pids(host.netns):
                if "--host-init" in command_line(pid) and not command_line(pid).startswith(
                        ("ip ", "unshare ")):
                    return pid
            time.sleep(0.1)
        raise Failed(f"{host.name}'s init did not start: "
                     f"{(host.root / 'init.log').read_text()}")

    def run(self, argv: Sequence[str], timeout: float,
            echo: bool = True) -> subprocess.CompletedProcess[str]:
        """Run ``argv`` on the client; its output echoed line by line as it comes."""
        # Its own process group, which nsenter's child (the command) shares: a timeout
        # ends the command, not only nsenter.
        proc = subprocess.Popen(self.client_argv(argv), stdin=subprocess.DEVNULL,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                start_new_session=True)
        timed_out = threading.Event()

        def kill() -> None:
            if proc.returncode is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)

        def expire() -> None:
            timed_out.set()
            kill()

        timer = threading.Timer(timeout, expire)
        timer.start()
        lines = []
        try:
            assert proc.stdout is not None
            for raw in proc.stdout:
                line = ANSI.sub("", raw)
                lines.append(line)
                if echo:
                    self.log("  | " + line.rstrip())
            proc.wait()
        except BaseException:
            kill()
            proc.wait()
            raise
        finally:
            timer.cancel()
        if timed_out.is_set():
            lines.append(f"[killed after {timeout:g} s]\n")
        return subprocess.CompletedProcess(list(argv), proc.returncode, "".join(lines))

    def background(self, argv: Sequence[str], log: Path) -> subprocess.Popen[bytes]:
        with open(log, "wb") as out:
            return subprocess.Popen(self.client_argv(argv), stdin=subprocess.DEVNULL,
                                    stdout=out, stderr=subprocess.STDOUT,
                                    start_new_session=True)

    def processes(self, host: Host) -> dict[int, str]:
        """pid -> command line of what runs on ``host`` (its init and sshd left out)."""
        return {pid: cmd for pid in netns_pids(host.netns) if (cmd := command_line(pid))
                and "--host-init" not in cmd and "sshd" not in cmd.split()[0]}

    def node_id(self, host: Host) -> str | None:
        """The Ray node id of the raylet running on ``host``, if one is."""
        for cmd in self.processes(host).values():
            match = re.search(r"raylet/raylet .*--node_id=(\w+)", cmd)
            if match:
                return match[1]
        return None

    def kill_host(self, host: Host) -> int:
        """The host is lost: every process in it SIGKILLed (its network stays up, so a
        connection to it is refused, as to a machine whose processes all died)."""
        count = kill_netns_processes(host.netns)
        if host.init is not None:
            host.init.wait()
        return count

    def close(self) -> None:
        for host in self.hosts.values():
            with contextlib.suppress(Exception):
                kill_netns_processes(host.netns)
            if host.init is not None and host.init.poll() is None:
                host.init.kill()
                host.init.wait()
        for name in reversed(self.made):
            subprocess.run(["ip", "netns", "delete", name], capture_output=True)
        self.made.clear()


def passed_through() -> list[str]:
    """What of this machine's /root every host keeps: where the interpreter lives (e.g.
    ~/.pyenv), which the venv's python links to."""
    found = set()
    for path in (os.path.realpath(sys.executable), os.path.realpath(sys.base_prefix)):
        parts = Path(path).parts
        if parts[:2] == ("/", "root") and len(parts) > 2:
            found.add(parts[2])
    return sorted(found)


def host_init(home: str, tmp: str, argv: list[str]) -> int:
    """PID 1 of a host (``--host-init``): mount its home on /root and its tmp on /tmp,
    run ``argv``, reap."""
    for name in passed_through():
        os.makedirs(os.path.join(home, name), exist_ok=True)
        subprocess.run(["mount", "--bind", f"/root/{name}", os.path.join(home, name)],
                       check=True)
    subprocess.run(["mount", "--rbind", home, "/root"], check=True)
    subprocess.run(["mount", "--bind", tmp, "/tmp"], check=True)
    os.makedirs("/run/sshd", mode=0o755, exist_ok=True)  # sshd's privilege separation
    main = subprocess.Popen(argv) if argv else None
    while True:
        try:
            pid, status = os.wait()
        except ChildProcessError:
            time.sleep(0.5)
            continue
        if main is not None and pid == main.pid:
            return os.waitstatus_to_exitcode(status)


# -- the flow ----------------------------------------------------------------------------------


@dataclass
class Options:
    steps: int = 61440  # long enough for the lost worker to come back on another host
    labels: int = 10
    workers: int = 2
    subnet: str = "10.77.0"
    timeout: float = 900.0  # the whole flow
    join_timeout: float = 240.0  # for the workers to join after `ray up`
    keep: Path | None = None  # keep the hosts' files (logs, run directory) here
    base_dir: Path | None = None  # where the hosts' files are while it runs (default $TMPDIR)
    train_settings: list[str] = field(default_factory=lambda: [
        "workers=2", "worker_cpus=1", "pretrain_epochs=2"])


class Clock:
    def __init__(self, out: TextIO) -> None:
        self.start = time.monotonic()
        self.out = out
        self.marks: dict[str, float] = {}

    def log(self, line: str) -> None:
        print(f"[{time.monotonic() - self.start:6.1f}s] {line}", file=self.out, flush=True)

    @contextlib.contextmanager
    def step(self, name: str) -> Iterator[None]:
        began = time.monotonic()
        self.log(f"== {name}")
        yield
        self.marks[name] = round(time.monotonic() - began, 1)


def node_count(status: str) -> int:
    """Live nodes in `ray status` output (its "Active:" section)."""
    active = re.search(r"Active:\n(.*?)\n\s*(?:Pending|Idle):", status, flags=re.S)
    if active is None:
        return 0
    return sum(int(m) for m in re.findall(r"^\s*(\d+) ", active[1], flags=re.M))


def run_cluster(options: Options, out: TextIO = sys.stdout) -> dict[str, Any]:
    """The whole flow; returns the summary (``ok`` true when the run finished after the
    loss). Raises Unavailable when this machine cannot make the hosts."""
    reason = missing_prerequisites()
    if reason:
        raise Unavailable(reason)
    clock = Clock(out)
    log = clock.log
    base_dir = options.base_dir or Path(tempfile.gettempdir())
    for stale in remove_stale(base_dir):
        log(f"removed {stale}, left by an earlier run")
    base = Path(tempfile.mkdtemp(prefix=f"netns-cluster-{os.getpid()}-", dir=base_dir))
    net = Network(base, options.subnet, options.workers, log)
    summary: dict[str, Any] = {"ok": False, "hosts": {h.name: h.ip for h in net.hosts.values()},
                               "workdir": str(base)}
    deadline = time.monotonic() + options.timeout

    def left() -> float:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise Failed(f"the flow took longer than {options.timeout:g} s")
        return remaining

    dashboard: subprocess.Popen[bytes] | None = None
    cluster_up = False
    try:
        with clock.step("hosts"):
            net.build()
        config = namespace_config(yaml.safe_load(SHIPPED.read_text()), net.head.ip,
                                  [w.ip for w in net.workers])
        (net.client.home / "cluster.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
        log(f"config: {SHIPPED.relative_to(ROOT)} with the hosts' addresses, ssh_user root, "
            "no docker, --num-cpus=1 (client:~/cluster.yaml)")

        with clock.step("ray up"):
            cluster_up = True
            up = net.run(["ray", "up", "-y", "--no-config-cache", "cluster.yaml"],
                         timeout=min(600, left()))
            if up.returncode != 0:
                raise Failed(f"ray up exited {up.returncode}")
        with clock.step("worker nodes join"):
            want = 1 + len(net.workers)
            seen = 0
            joined_by = time.monotonic() + min(options.join_timeout, left())
            while seen < want:
                status = net.run(["ray", "status", f"--address={net.head.ip}:6379"],
                                 timeout=min(120, left()), echo=False)
                seen = node_count(status.stdout)
                if seen < want:
                    if time.monotonic() > joined_by:
                        raise Failed(f"{seen} of {want} nodes up after "
                                     f"{options.join_timeout:g} s:\n{status.stdout}")
                    time.sleep(2)
            log("  | " + "\n  | ".join(status.stdout.strip().splitlines()[:8]))
            summary["nodes"] = seen

        with clock.step("ray job submit"):
            dashboard = net.background(["ray", "dashboard", "cluster.yaml"],
                                       base / "dashboard.log")
            job_id = f"prefdist-netns-{os.getpid()}"
            run_dir = "/root/runs/pendulum"  # the head's; here under head/home/
            entrypoint = ["prefdist", "train", "pendulum", "--address", "auto",
                          "--run-dir", run_dir, "--steps", str(options.steps),
                          "--labels", str(options.labels), "--quiet"]
            for setting in options.train_settings:
                entrypoint += ["--set", setting]
            for _ in range(30):  # until the tunnel is up
                submit = net.run(["ray", "job", "submit", "--address", "http://127.0.0.1:8265",
                                  "--submission-id", job_id, "--no-wait", "--", *entrypoint],
                                 timeout=min(120, left()), echo=False)
                if submit.returncode == 0:
                    break
                time.sleep(2)
            for line in submit.stdout.strip().splitlines():
                log("  | " + line)
            if submit.returncode != 0:
                raise Failed("ray job submit failed")

        local_run_dir = net.head.home / "runs" / "pendulum"
        metrics = local_run_dir / "metrics.jsonl"

        def rows() -> list[dict[str, Any]]:
            if not metrics.exists():
                return []
            return [json.loads(ln) for ln in metrics.read_text().splitlines() if ln.strip()]

        with clock.step("lose a worker host mid-run"):
            while len(rows()) < 2:
                left()
                time.sleep(0.5)
            holders = {w.name: [cmd for cmd in net.processes(w).values()
                                if cmd.startswith("ray::EnvWorker")] for w in net.workers}
            log("env workers: " + ", ".join(f"{name} {len(cmds)}"
                                            for name, cmds in holders.items()))
            nodes = {node: host.name for host in net.hosts.values()
                     if (node := net.node_id(host))}
            victim = next(w for w in net.workers if holders[w.name])
            before = rows()[-1]
            killed = net.kill_host(victim)
            log(f"killed all {killed} processes of {victim.name} ({victim.ip}) after update "
                f"{before['update']} ({before['env_steps']} env steps)")
            summary["killed"] = {"host": victim.name, "processes": killed,
                                 "after_update": before["update"]}

        with clock.step("the run finishes"):
            logs = net.run(["ray", "job", "logs", "--address", "http://127.0.0.1:8265",
                            "--follow", job_id], timeout=left(), echo=False)
            for line in logs.stdout.splitlines():
                if "env worker" in line or line.startswith("training "):
                    log("  | " + line[:300])
            status = net.run(["ray", "job", "status", "--address", "http://127.0.0.1:8265",
                              job_id], timeout=min(120, left()))
            job_state = re.search(r"Job '[^']+' (\w+)", status.stdout)
            summary["job"] = job_state[1].upper() if job_state else "UNKNOWN"
            run_summary: dict[str, Any] = {}
            if (local_run_dir / "summary.json").exists():
                run_summary = json.loads((local_run_dir / "summary.json").read_text())
            live = [r["workers_live"] for r in rows()]
            summary["run"] = {key: run_summary.get(key) for key in (
                "env_steps", "labels", "worker_restarts", "placement")}
            summary["run"]["worker_hosts"] = sorted(
                nodes.get(n, n) for n in run_summary.get("worker_nodes", []))
            summary["run"]["role_hosts"] = {
                role: nodes.get(n, n) for role, n in run_summary.get("role_nodes", {}).items()}
            summary["run"]["workers_live"] = live
            # The lost worker restarted on another host and rejoined before the end.
            summary["rejoined"] = bool(live) and live[-1] == max(live) > min(live)
            log(f"job {summary['job']}; the run's summary: " + json.dumps(summary["run"]))

        with clock.step("ray down"):
            down = net.run(["ray", "down", "-y", "cluster.yaml"], timeout=min(300, left()))
            cluster_up = False
            left_running = {h.name: sorted({cmd.split()[0].rsplit("/", 1)[-1]
                                            for cmd in net.processes(h).values() if "ray" in cmd})
                            for h in net.hosts.values() if h is not victim and h is not net.client}
            summary["after_ray_down"] = {k: v for k, v in left_running.items() if v}
            log(f"ray down exited {down.returncode}; still running: "
                + (", ".join(f"{k}: {' '.join(v)}" for k, v in summary["after_ray_down"].items())
                   or "nothing"))

        finished = (summary["job"] == "SUCCEEDED"
                    and (summary["run"]["env_steps"] or 0) >= options.steps
                    and min(live, default=0) < max(live, default=0))  # the loss was seen
        summary["ok"] = bool(finished and down.returncode == 0)
        return summary
    except Failed as error:
        summary["error"] = str(error)
        if isinstance(error, Stopped):
            summary["signal"] = error.signum
        log(f"FAILED: {error}")
        return summary
    finally:
        if dashboard is not None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(dashboard.pid, signal.SIGKILL)
            dashboard.wait()
        if cluster_up:  # a failure between `ray up` and `ray down`: stop what it started
            with contextlib.suppress(Exception):
                net.run(["ray", "down", "-y", "cluster.yaml"], timeout=120, echo=False)
        with clock.step("remove the hosts"):
            net.close()
        if options.keep is not None:
            shutil.copytree(base, options.keep, symlinks=True, dirs_exist_ok=True,
                            ignore=_sockets_and_mountpoints)
        shutil.rmtree(base, ignore_errors=True)
        summary["seconds"] = dict(clock.marks, total=round(time.monotonic() - clock.start, 1))


def _sockets_and_mountpoints(directory: str, names: list[str]) -> list[str]:
    skipped = []
    for name in names:
        path = os.path.join(directory, name)
        if os.path.ismount(path) or not (os.path.isdir(path) or os.path.isfile(path)
                                         or os.path.islink(path)):
            skipped.append(name)
    return skipped


def _stop_on_signal(signum: int, frame: object) -> None:
    raise Stopped(signum)  # unwinds through run_cluster's finally


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=Options.steps, help="the run's env steps")
    parser.add_argument("--labels", type=int, default=Options.labels)
    parser.add_argument("--workers", type=int, default=Options.workers,
                        help="worker hosts beside the head (default 2)")
    parser.add_argument("--subnet", default=Options.subnet, help="the /24 the hosts use")
    parser.add_argument("--timeout", type=float, default=Options.timeout)
    parser.add_argument("--keep", type=Path, help="copy the hosts' files (Ray's logs, the "
                        "run directory) here before removing them")
    args = parser.parse_args(argv)
    signal.signal(signal.SIGTERM, _stop_on_signal)
    signal.signal(signal.SIGINT, _stop_on_signal)
    options = Options(steps=args.steps, labels=args.labels, workers=args.workers,
                      subnet=args.subnet, timeout=args.timeout, keep=args.keep)
    try:
        summary = run_cluster(options)
    except Unavailable as reason:
        print(f"netns_cluster: cannot run here: {reason}", file=sys.stderr)
        return SKIP
    print(json.dumps(summary))
    if "signal" in summary:
        return 128 + int(summary["signal"])
    return 0 if summary["ok"] else 1


if __name__ == "__main__":
    if sys.argv[1:2] == ["--host-init"]:
        split = sys.argv.index("--host-init")
        sys.exit(host_init(sys.argv[split + 1], sys.argv[split + 2], sys.argv[split + 3:]))
    sys.exit(main())
