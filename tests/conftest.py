"""Shared fixtures: seeded generators and the fixture sessions every test stands on.

- ``example_session``: the committed session in capture_sessions/example (recorded once by the
  simulator, so tests run against files that exist independently of today's simulator code).
- ``sim_session``: a small session simulated afresh (seeded) once per test run.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from rig.sim.config import build_config
from rig.sim.session import simulate_session

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "capture_sessions" / "example"


@pytest.fixture(scope="session", autouse=True)
def digest_cache(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """File digests are remembered in a folder of this run, not in the user's ~/.cache."""
    folder = tmp_path_factory.mktemp("digest-cache")
    mp = pytest.MonkeyPatch()
    mp.setenv("NLOS_RIG_CACHE", str(folder))
    yield folder
    mp.undo()


@pytest.fixture
def rng() -> np.random.Generator:
    """A seeded generator: every test sees the same pseudo-random data."""
    return np.random.default_rng(20240501)


@pytest.fixture(scope="session")
def example_session() -> Path:
    """The committed example session (read-only: copy it before changing anything)."""
    if not (EXAMPLE / "session.yaml").is_file():
        pytest.fail(f"the committed example session is missing from {EXAMPLE}")
    return EXAMPLE


@pytest.fixture(scope="session")
def sim_session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A simulated session (preset tiny, seed 7, with dropped ceiling frames and a rolling wall shutter)."""
    out = tmp_path_factory.mktemp("sim") / "tiny"
    cfg = build_config("tiny", overrides={"seed": 7, "ceiling": {"drop_frames": [40, 41, 90]},
                                          "wall": {"timestamps": True}})
    simulate_session(out, cfg)
    return out
