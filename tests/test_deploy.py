"""deploy/: the `ray up` configs pass Ray's own checks, the image is what the configs and
the README say it is, and the versions in it agree with what the project declares and
tests. Offline: no cloud account, no network, no Docker (the image is not built here)."""

from __future__ import annotations

import copy
import json
import re
import shlex
from importlib import metadata
from pathlib import Path
from typing import Any

import jsonschema
import pytest
import ray
import ray.autoscaler
import yaml
from packaging.requirements import Requirement
from packaging.specifiers import SpecifierSet
from ray.autoscaler._private.util import prepare_config, validate_config

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
DOCKERFILE = DEPLOY / "Dockerfile"
README = DEPLOY / "README.md"
CONFIGS = sorted(DEPLOY.glob("*.yaml"))
SCHEMA = json.loads((Path(ray.autoscaler.__file__).parent / "ray-schema.json").read_text())

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the installed metadata says the same
    tomllib = None  # type: ignore[assignment]


def project() -> dict[str, Any]:
    """pyproject.toml's [project] table (version, requires-python, dependencies)."""
    if tomllib is not None:
        return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    meta = metadata.metadata("prefdist")
    return {"version": meta["Version"], "requires-python": meta["Requires-Python"],
            "dependencies": metadata.requires("prefdist") or []}


def dependency(name: str) -> Requirement:
    found = [r for r in map(Requirement, project()["dependencies"]) if r.name == name]
    assert len(found) == 1, f"pyproject.toml should name {name} once"
    return found[0]


def load(path: Path) -> dict[str, Any]:
    return yaml.safe_load(path.read_text())


def dockerfile_instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) per instruction, continuation lines joined, comments out."""
    lines = [ln for ln in DOCKERFILE.read_text().splitlines() if not ln.lstrip().startswith("#")]
    text = re.sub(r"\\\n", " ", "\n".join(lines))
    return [(m[1].upper(), m[2].strip()) for m in re.finditer(r"(?m)^\s*([A-Za-z]+)\s+(.*)$", text)]


def dockerfile_args() -> dict[str, str]:
    return dict(a.split("=", 1) for i, a in dockerfile_instructions() if i == "ARG" and "=" in a)


def dockerfile_env() -> dict[str, str]:
    env: dict[str, str] = {}
    for instruction, args in dockerfile_instructions():
        if instruction == "ENV":
            env.update(pair.split("=", 1) for pair in shlex.split(args))
    return env


def apt_packages() -> set[str]:
    packages: set[str] = set()
    for instruction, args in dockerfile_instructions():
        if instruction == "RUN":
            for command in re.split(r"&&|;", args):
                words = command.split()
                if words[:2] == ["apt-get", "install"]:
                    packages.update(w for w in words[2:] if not w.startswith("-"))
    return packages


# -- Ray's own checks --------------------------------------------------------------------------


def test_deploy_has_the_configs() -> None:
    assert {p.name for p in CONFIGS} >= {"aws.yaml", "local.yaml"}


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_config_passes_rays_checks(path: Path) -> None:
    """What `ray up` does with the file before it talks to a cloud: Ray's schema (which
    refuses unknown keys at the top level and in node types, docker and auth), then Ray's
    defaults filled in and validated again. Only the AWS provider's look-up of instance
    types is left out."""
    config = load(path)
    jsonschema.validate(config, SCHEMA)
    prepared = prepare_config(copy.deepcopy(config))
    validate_config(prepared)
    assert prepared["head_node_type"] in prepared["available_node_types"]
    for name, node_type in prepared["available_node_types"].items():
        assert 0 <= node_type["min_workers"] <= node_type["max_workers"], name


Invalid = jsonschema.ValidationError
BROKEN: dict[str, tuple[Any, type[Exception]]] = {
    "misspelled top-level key": (lambda c: c.update(
        availble_node_types=c.pop("available_node_types")), Invalid),
    "unknown top-level key": (lambda c: c.update(min_worker=1), Invalid),
    "node type without resources": (
        lambda c: c["available_node_types"]["cpu_worker"].pop("resources"), Invalid),
    "node type without node_config": (
        lambda c: c["available_node_types"]["head"].pop("node_config"), Invalid),
    "misspelled node type key": (
        lambda c: c["available_node_types"]["cpu_worker"].update(max_worker=4), Invalid),
    "misspelled docker key": (lambda c: c["docker"].update(imagee="prefdist:0.1.0"), Invalid),
    "resource that is not a count": (
        lambda c: c["available_node_types"]["head"].update(resources={"CPU": "four"}), Invalid),
    "head_node_type not a node type": (lambda c: c.update(head_node_type="gpu_head"),
                                       ValueError),
    "min_workers over max_workers": (lambda c: c.update(max_workers=0), ValueError),
}


@pytest.mark.parametrize(("break_it", "error"), BROKEN.values(), ids=BROKEN.keys())
def test_broken_config_is_refused(break_it: Any, error: type[Exception]) -> None:
    config = load(DEPLOY / "aws.yaml")
    validate_config(copy.deepcopy(config))  # the intact config passes the same check
    break_it(config)
    with pytest.raises(error):
        validate_config(config)


def test_nodes_install_nothing_at_start() -> None:
    """The image holds everything: left out, the setup commands would be filled in from
    Ray's defaults, which pip-install Ray on every node."""
    for path in CONFIGS:
        prepared = prepare_config(load(path))
        for key in ("initialization_commands", "setup_commands", "head_setup_commands",
                    "worker_setup_commands"):
            assert prepared[key] == [], (path.name, key, prepared[key])
        assert prepared["file_mounts"] == {}, path.name


def test_configs_run_the_image_and_start_ray_alike() -> None:
    version = project()["version"]
    images = set()
    for path in CONFIGS:
        config = load(path)
        docker = config["docker"]
        images.add(docker["image"])
        assert docker["container_name"], path.name
        assert "/runs" in " ".join(docker["head_run_options"]), path.name
        head = " ".join(config["head_start_ray_commands"])
        worker = " ".join(config["worker_start_ray_commands"])
        assert "ray start --head --port=6379" in head, path.name
        assert "--autoscaling-config=~/ray_bootstrap_config.yaml" in head, path.name
        assert "--address=$RAY_HEAD_IP:6379" in worker, path.name
    assert len(images) == 1, f"the configs name different images: {images}"
    image = images.pop()
    assert image.rsplit(":", 1)[-1] == version, (
        f"the image tag of {image} should be the project's version {version}")
    # The build command the README and the Dockerfile give makes that image.
    build = f"docker build -f deploy/Dockerfile -t {image} ."
    assert build in README.read_text()
    assert build in DOCKERFILE.read_text()


def test_labeling_and_dashboard_ports_stay_closed() -> None:
    """Only SSH is open to the world on AWS (the README's tunnels and TLS option rely on
    it); the local provider has no firewall, so its dashboard stays on localhost."""
    from prefdist.runtime.config import DEFAULT_LISTEN

    assert DEFAULT_LISTEN.startswith("127.0.0.1:")
    aws = load(DEPLOY / "aws.yaml")
    for rule in aws["provider"].get("security_group", {}).get("IpPermissions", []):
        world = [r for r in rule.get("IpRanges", []) if r.get("CidrIp") == "0.0.0.0/0"]
        world += [r for r in rule.get("Ipv6Ranges", []) if r.get("CidrIpv6") == "::/0"]
        assert not world or rule.get("FromPort") == rule.get("ToPort") == 22, rule
    local_head = " ".join(load(DEPLOY / "local.yaml")["head_start_ray_commands"])
    assert "--dashboard-host" not in local_head


# -- versions ------------------------------------------------------------------------------------


def test_ray_version_is_the_tested_one() -> None:
    """The configs are checked above against the installed Ray's schema, so the image (and
    the README's client install) must carry that Ray, within pyproject.toml's range."""
    pinned = dockerfile_args()["RAY_VERSION"]
    assert pinned == ray.__version__, (
        f"deploy/Dockerfile pins Ray {pinned} but the tests ran with Ray {ray.__version__}: "
        "update RAY_VERSION and the Ray versions in deploy/, or install that Ray")
    assert dependency("ray").specifier.contains(pinned)
    # The extra that `ray up` and `ray job submit` need on the user's machine (read from
    # pyproject.toml where tomllib is there to read it).
    extras = project().get("optional-dependencies")
    assert extras is None or extras["cluster"] == [f"ray[default]=={pinned}"]
    assert '"ray[default]==${RAY_VERSION}"' in DOCKERFILE.read_text()
    mentioned = set()
    for path in [*CONFIGS, README, DOCKERFILE]:
        text = path.read_text()
        mentioned |= set(re.findall(r"\bRay (\d+\.\d+\.\d+)", text))
        mentioned |= set(re.findall(r"ray\[default\]==(\d+\.\d+\.\d+)", text))
    assert mentioned == {pinned}, f"deploy/ names Ray versions {mentioned}, pins {pinned}"


def test_torch_version_matches_the_readme() -> None:
    pins = {path.name: set(re.findall(r"torch==(\d+\.\d+\.\d+)", path.read_text()))
            for path in (DOCKERFILE, ROOT / "README.md", ROOT / ".ci" / "run")}
    assert all(len(v) == 1 for v in pins.values()), pins
    versions = set().union(*pins.values())
    assert len(versions) == 1, f"torch pins disagree: {pins}"
    version = versions.pop()
    assert dependency("torch").specifier.contains(version)
    assert set(re.findall(r"\btorch (\d+\.\d+\.\d+)", README.read_text())) <= {version}


def test_python_base_image_is_supported() -> None:
    images = [a.split()[0] for i, a in dockerfile_instructions() if i == "FROM"]
    assert len(images) == 1, images
    match = re.fullmatch(r"python:(\d+\.\d+)-slim-(\w+)", images[0])
    assert match, f"expected a python:X.Y-slim-DEBIAN base image, got {images[0]}"
    python = match[1]
    assert SpecifierSet(project()["requires-python"]).contains(f"{python}.0")
    assert f"Python {python}" in README.read_text()


# -- the image -----------------------------------------------------------------------------------


def test_image_renders_headless_with_egl_and_osmesa() -> None:
    from prefdist.render.gl import AUTO_BACKENDS, SYSTEM_PACKAGES

    packages = apt_packages()
    egl = {"libegl1", "libgl1", "libgles2", "libegl-mesa0", "libgl1-mesa-dri"}
    assert egl <= packages, egl - packages
    assert "libosmesa6" in packages
    # The packages prefdist's renderer names when it finds no backend are all there.
    named = set(re.findall(r"lib[\w.+-]*\w", " ".join(SYSTEM_PACKAGES.values())))
    assert named <= packages, named - packages
    env = dockerfile_env()
    assert env["MUJOCO_GL"] in AUTO_BACKENDS
    # MuJoCo refuses a PYOPENGL_PLATFORM other than its backend; it sets the right one.
    assert "PYOPENGL_PLATFORM" not in env
    # The NVIDIA runtime mounts the driver's EGL only with the graphics capability.
    assert "graphics" in env["NVIDIA_DRIVER_CAPABILITIES"].split(",")


def test_image_has_what_ray_up_needs() -> None:
    assert {"openssh-client", "rsync"} <= apt_packages()
    text = DOCKERFILE.read_text()
    assert "COPY . /opt/prefdist" in text
    assert "pip install --no-deps /opt/prefdist" in text
    assert "boto3" in text  # the head's autoscaler launches AWS nodes with it
    ignored = set((ROOT / ".dockerignore").read_text().split())
    assert {".git", ".venv", "runs"} <= ignored


def check_torch() -> Any:
    """deploy/check_torch.py, the image build's check of the torch it installed."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("check_torch", DEPLOY / "check_torch.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_cuda_image_is_documented_and_its_build_checks_torch() -> None:
    """The CUDA variant is a build argument the README gives in full; the build runs
    check_torch.py on what it installed, which refuses a CPU-only torch from a CUDA index
    (or the reverse) and a torch other than the pinned one."""
    text = DOCKERFILE.read_text()
    torch_pin = re.findall(r"torch==(\d+\.\d+\.\d+)", text)[0]
    assert "COPY deploy/check_torch.py /tmp/check_torch.py" in text
    assert f"python /tmp/check_torch.py {torch_pin}" in text
    assert text.index("COPY deploy/check_torch.py") < text.index("torch==")
    builds = {m[1]: m[0] for m in re.finditer(
        r"docker build -f deploy/Dockerfile --build-arg TORCH_INDEX=(\S+) -t \S+ \.",
        README.read_text())}
    check = check_torch()
    cuda = [index for index in builds if check.expected_cuda(index) not in (None, "cpu")]
    cpu = [index for index in builds if check.expected_cuda(index) == "cpu"]
    assert cuda and cpu, f"deploy/README.md should show a CUDA and a CPU build: {builds}"
    for index in cuda:
        assert index.startswith("https://download.pytorch.org/whl/cu"), index
        version = check.expected_cuda(index)
        tag = version.replace(".", "")
        assert "CUDA" in check.check(index, f"{torch_pin}+cu{tag}", version, torch_pin)
        with pytest.raises(ValueError, match="a CPU-only build"):
            check.check(index, f"{torch_pin}+cpu", None, torch_pin)
    for index in cpu:
        assert "CPU-only" in check.check(index, f"{torch_pin}+cpu", None, torch_pin)
        with pytest.raises(ValueError, match="should give a CPU-only torch"):
            check.check(index, f"{torch_pin}+cu126", "12.6", torch_pin)
    assert "CUDA" in check.check("", torch_pin, "12.6", torch_pin)  # PyPI's: either build
    with pytest.raises(ValueError, match="the image pins"):
        check.check("", "2.4.0", None, torch_pin)


def test_gpu_node_types_hold_the_roles_that_ask_for_gpus() -> None:
    """The head (where the reward model must be) has a GPU for the learner and the reward
    model at their default shares; a worker type with a GPU is there for the rest."""
    from prefdist.runtime.config import RunConfig

    defaults = RunConfig()
    assert (defaults.learner_device, defaults.reward_device) == ("auto", "auto")
    for path in CONFIGS:
        if load(path)["provider"]["type"] != "aws":
            continue
        types = load(path)["available_node_types"]
        head = types[load(path)["head_node_type"]]
        assert head["resources"].get("GPU", 0) >= 2 * defaults.role_gpus, path.name
        gpu_workers = [t for name, t in types.items() if t is not head
                       and t["resources"].get("GPU", 0) >= 1]
        assert gpu_workers, f"{path.name} has no GPU worker type"
        for node_type in [head, *gpu_workers]:
            # An instance type with NVIDIA GPUs (g4dn, g5, g6, p3, p4d, ...).
            assert re.match(r"(g\d|p\d)", node_type["node_config"]["InstanceType"]), node_type


# -- the README ----------------------------------------------------------------------------------


PUNCTUATION = "();<>|&"  # shlex's punctuation_chars: such words separate commands


def shell_words(text: str) -> list[str]:
    lexer = shlex.shlex(text, posix=True, punctuation_chars=True)
    lexer.whitespace_split = True
    return list(lexer)


def find_commands(words: list[str], program: str) -> list[list[str]]:
    """The ``program`` commands among shell words, also inside quoted ones (`ray exec
    CLUSTER 'prefdist ...'`); each runs to the end or to a separator. A program named
    alone (in prose) is no command."""
    found = []
    for i, word in enumerate(words):
        if word == program or (program.endswith(".py") and word.endswith(f"/{program}")):
            end = next((j for j in range(i + 1, len(words)) if not words[j].strip(PUNCTUATION)),
                       len(words))
            if end > i + 1:
                found.append(words[i:end])
        elif " " in word:
            found += find_commands(shell_words(word), program)
    return found


def commands(text: str, program: str) -> list[list[str]]:
    """``program`` command lines in the README's code blocks (continuations joined,
    comments cut; ``text`` blocks are recorded output, not commands) and inline code
    spans, as argv lists."""
    sources = []
    for language, block in re.findall(r"```(\w*)\n(.*?)```", text, flags=re.S):
        if language != "text":
            sources += re.sub(r"\\\n\s*", " ", block).splitlines()
    prose = re.sub(r"```.*?```", "", text, flags=re.S).replace("\n", " ")
    sources += re.findall(r"`([^`]+)`", prose)
    return [argv for source in sources for argv in find_commands(shell_words(source), program)]


def test_readme_prefdist_commands_parse() -> None:
    """Every `prefdist` command the README shows is accepted by prefdist's own parser, with
    --set keys and values that a run takes."""
    from prefdist.cli import build_parser
    from prefdist.runtime.run import RunConfig, override

    seen = commands(README.read_text(), "prefdist")
    assert sum(argv[1:2] == ["train"] for argv in seen) >= 3, seen
    for argv in seen:
        if "--help" in argv:
            continue
        try:
            args = build_parser().parse_args(argv[1:])
        except SystemExit:
            pytest.fail(f"deploy/README.md: prefdist refuses {shlex.join(argv)!r}")
        override(RunConfig(), getattr(args, "set", []))


def test_readme_labeler_options_exist() -> None:
    source = (ROOT / "tools" / "labeler" / "serve.py").read_text()
    seen = commands(README.read_text(), "serve.py")
    assert seen
    for argv in seen:
        for flag in (w.split("=", 1)[0] for w in argv if w.startswith("--")):
            assert f'"{flag}"' in source, f"tools/labeler/serve.py has no {flag} ({argv})"


def test_readme_ray_commands_parse() -> None:
    """Every `ray` command the README shows names options the Ray CLI has (a command in
    prose may leave out its arguments)."""
    import click
    from ray.scripts.scripts import cli

    seen = commands(README.read_text(), "ray")
    assert sum(argv[1:3] == ["job", "submit"] for argv in seen) >= 3, seen
    for argv in seen:
        command: click.Command | None = cli
        rest = argv[1:]
        while isinstance(command, click.Group) and rest and not rest[0].startswith("-"):
            command = command.get_command(None, rest[0])  # type: ignore[arg-type]
            assert command is not None, f"deploy/README.md: Ray has no {shlex.join(argv)!r}"
            rest = rest[1:]
        assert command is not None
        try:
            command.make_context("ray", list(rest))
        except click.MissingParameter:
            pass
        except click.UsageError as e:
            pytest.fail(f"deploy/README.md: Ray's CLI refuses {shlex.join(argv)!r}: {e}")
