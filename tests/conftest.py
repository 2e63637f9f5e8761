"""Fixtures shared by several test modules."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from helpers import PENDULUM_ORACLE


@pytest.fixture(scope="session")
def pendulum_oracle_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    """The run directory and summary of PENDULUM_ORACLE, trained once in this process with
    the in-process oracle. tests/test_runtime.py checks that it learned; tests/test_human_
    feedback.py compares the external oracle's run with it (one run instead of two)."""
    from prefdist.runtime.run import Run, RunConfig

    run_dir = tmp_path_factory.mktemp("pendulum-oracle") / "run"
    return run_dir, Run(RunConfig(**PENDULUM_ORACLE), run_dir).run()


@pytest.fixture
def one_torch_thread() -> None:
    """Torch on one thread, as a run's learner and env workers use it (``Run.run`` and the
    roles set the same): the learner tests then compute as a run would, and do not spread
    over the cores of a small shared machine. Modules opt in with
    ``pytestmark = pytest.mark.usefixtures("one_torch_thread")``."""
    import torch  # here, so modules that never use torch do not import it

    torch.set_num_threads(1)



@pytest.fixture(params=["cpu", "cuda"])
def devices(request: pytest.FixtureRequest) -> str:
    """Each device present, as a device setting ("cpu", "cuda"): tests that take it run
    once per device; where torch sees no CUDA device the CUDA case is skipped, saying why."""
    if request.param == "cuda":
        import torch  # here, so modules that never use torch do not import it

        if not torch.cuda.is_available():
            pytest.skip("needs CUDA: " + ("this torch is a CPU-only build"
                                           if torch.version.cuda is None
                                           else "torch sees no CUDA device here"))
    return str(request.param)
