"""A real `ray up` of deploy/local.yaml (deploy/netns_cluster.py): hosts made as Linux
namespaces on this machine, each with its own address and sshd; a preference run submitted
with `ray job submit`; a worker host lost mid-run; `ray down`; the namespaces removed.

The config the hosts run is local.yaml with only what namespaces need changed, which is
checked everywhere. The launch itself takes 2 to 4 minutes on a 2-core machine, so it runs
only when asked for (``PREFDIST_RAY_UP=1``, see deploy/README.md), as root, with sshd,
rsync and Ray's dashboard extras (``pip install -e '.[cluster]'``); it skips naming what
is missing otherwise.
"""

from __future__ import annotations

import copy
import importlib.util
import io
import os
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest
import yaml
from ray.autoscaler._private.util import prepare_config, validate_config

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "deploy" / "local.yaml"


def netns_cluster() -> ModuleType:
    spec = importlib.util.spec_from_file_location("netns_cluster",
                                                  ROOT / "deploy" / "netns_cluster.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("netns_cluster", module)  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_the_hosts_run_local_yaml_with_only_what_namespaces_need_changed() -> None:
    nc = netns_cluster()
    shipped = yaml.safe_load(SHIPPED.read_text())
    config = nc.namespace_config(shipped, "10.77.0.10", ["10.77.0.11", "10.77.0.12"])
    validate_config(prepare_config(copy.deepcopy(config)))  # what `ray up` checks first
    assert config["provider"] == {**shipped["provider"], "head_ip": "10.77.0.10",
                                  "worker_ips": ["10.77.0.11", "10.77.0.12"]}
    assert config["auth"] == {**shipped["auth"], "ssh_user": "root"}
    assert "docker" in shipped and "docker" not in config
    for key in ("head_start_ray_commands", "worker_start_ray_commands"):
        assert [c.replace(" --num-cpus=1", "") for c in config[key]] == shipped[key]
        assert sum("ray start --num-cpus=1 " in c for c in config[key]) == 1
    same = set(shipped) - {"provider", "auth", "docker", "head_start_ray_commands",
                           "worker_start_ray_commands"}
    assert {k: config[k] for k in same} == {k: shipped[k] for k in same}


def test_local_yaml_runs_the_autoscaler_that_starts_every_worker() -> None:
    """With the local provider, Ray 2.61's default (v2) autoscaler never records the head
    as running and starts only one of two workers (seen by the real launch below)."""
    shipped = yaml.safe_load(SHIPPED.read_text())
    head = " ".join(shipped["head_start_ray_commands"])
    assert "RAY_enable_autoscaler_v2=0 ray start --head" in head


def test_ray_status_nodes_are_counted() -> None:
    status = ("======== Autoscaler status: 2026-12-18 00:31:33 ========\nNode status\n"
              "---------------------------------------------------------------\n"
              "Active:\n 3 local.cluster.node\nPending:\n (no pending nodes)\n")
    assert netns_cluster().node_count(status) == 3
    assert netns_cluster().node_count("Active:\n (no active nodes)\nIdle:\n") == 0
    assert netns_cluster().node_count("ConnectionError") == 0


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("PREFDIST_RAY_UP") != "1",
                    reason="a real `ray up` on namespace hosts takes 2-4 min on 2 cores: "
                           "PREFDIST_RAY_UP=1 runs it (deploy/README.md)")
def test_ray_up_on_namespace_hosts_survives_a_lost_worker_host() -> None:
    nc = netns_cluster()
    reason = nc.missing_prerequisites()
    if reason:
        pytest.skip(reason)
    out = io.StringIO()
    summary = nc.run_cluster(nc.Options(), out=out)
    log = out.getvalue()
    assert summary["ok"], log
    assert summary["nodes"] == 3  # the head and both workers joined
    assert summary["job"] == "SUCCEEDED"
    run = summary["run"]
    assert run["placement"] == "ray" and run["env_steps"] >= nc.Options.steps
    assert run["role_hosts"] == {"driver": "head", "learner": "head", "reward_model": "head"}
    # The lost host's worker was restarted on another host and rejoined the rounds.
    killed = summary["killed"]["host"]
    assert killed in run["worker_hosts"] and summary["killed"]["processes"] > 0
    assert summary["rejoined"] and run["worker_restarts"] >= 1, log
    assert len(set(run["worker_hosts"])) == 3, log
    live = run["workers_live"]
    assert live[0] == 2 and min(live) == 1 and live[-1] == 2
    # `ray down` stopped Ray on the head (without Docker it stops nothing else), and
    # nothing this made is left: no namespace, no host files.
    assert "head" not in summary["after_ray_down"]
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert f"{nc.PREFIX}{os.getpid()}-" not in listed
    assert "remove the hosts" in summary["seconds"]
    assert not Path(summary["workdir"]).exists()
