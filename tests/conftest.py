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
