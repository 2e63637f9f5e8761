"""Fixtures shared by several test modules."""

from __future__ import annotations

import pytest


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
