"""The model's unit tests run with one torch thread (two shared cores: the steps stay fast and repeatable).

Their datasets are in tests/conftest.py: ``synthetic_dataset`` (six short clips written with numpy/scipy) and
``example_dataset`` (the committed example packaged by `rig process`).
"""

from __future__ import annotations

import pytest


@pytest.fixture(autouse=True)
def _one_thread(one_torch_thread: None) -> None:
    """See ``one_torch_thread`` in tests/conftest.py."""
