"""The recorder's queue sizing by memory budget, its rate fit and the timing checks (pure functions)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from nlos_core.errors import FormatError
from rig.record.config import RecordConfig
from rig.record.memory import default_budget_bytes, frame_bytes, queue_sizes
from rig.record.priority import raise_thread
from rig.session.timing import RateFit, StreamTiming, fit_timestamps, timing_errors

GB = 1 << 30
WALL_1080P = frame_bytes((1920, 1080))  # 6.2 MB
CEILING_720P = frame_bytes((1280, 720))


def test_the_default_budget_is_a_quarter_of_ram_capped_at_4_gb() -> None:
    assert default_budget_bytes(8 * GB) == 2 * GB
    assert default_budget_bytes(64 * GB) == 4 * GB
    assert default_budget_bytes(None) == GB  # the OS does not say: a modest 1 GB
    assert RecordConfig().queue_budget_bytes(64 * GB) == 4 * GB
    assert RecordConfig(queue_memory_mb=512).queue_budget_bytes(64 * GB) == 512 << 20


def test_queues_share_the_budget_so_each_absorbs_the_same_stall() -> None:
    sizes = queue_sizes({"wall": (WALL_1080P, 25.0), "ceiling": (CEILING_720P, 30.0)}, 4 * GB)
    seconds = 4 * GB / (WALL_1080P * 25 + CEILING_720P * 30)
    assert seconds == pytest.approx(18.0, abs=0.1)  # vs 48 frames = 1.9 s at 1080p25 before
    assert sizes["wall"].frames == int(seconds * 25) and sizes["ceiling"].frames == int(seconds * 30)
    assert sizes["wall"].seconds == pytest.approx(sizes["ceiling"].seconds, abs=0.05)
    assert sizes["wall"].bytes + sizes["ceiling"].bytes <= 4 * GB
    # A 5 s disk stall fits at 2 GB (8 GB of RAM); a budget too small for any still gives 2 frames.
    assert queue_sizes({"wall": (WALL_1080P, 25.0), "ceiling": (CEILING_720P, 30.0)}, 2 * GB)["wall"].seconds > 5
    assert queue_sizes({"wall": (WALL_1080P, 25.0)}, 1)["wall"].frames == 2
    # queue_frames set by hand wins.
    fixed = queue_sizes({"wall": (WALL_1080P, 25.0)}, 4 * GB, fixed_frames=48)["wall"]
    assert (fixed.frames, fixed.seconds) == (48, pytest.approx(1.92))


def test_the_cli_options_reach_the_config() -> None:
    import argparse

    from rig.cli.record import _config, register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    cfg = _config(parser.parse_args(["record", "s", "--queue-memory-mb", "256", "--set", "priority=nice"]))
    assert cfg.queue_memory_mb == 256 and cfg.queue_frames is None and cfg.priority == "nice"
    with pytest.raises(FormatError, match=r"queue_memory_mb: expected megabytes > 0"):
        _config(parser.parse_args(["record", "s", "--queue-memory-mb", "0"]))


def test_the_rate_fit_shrugs_off_a_late_frame_but_not_a_slow_source() -> None:
    sensor = np.arange(250)
    t = 1_000_000_000 + sensor * 40_000_000  # 25 fps
    late = t.copy()
    late[-1] += 120_000_000  # the last grab came 3 periods late
    assert fit_timestamps(sensor, late).fps() == pytest.approx(25.0, rel=0.005)
    slow = 1_000_000_000 + sensor * round(1e9 / 23.5)
    assert fit_timestamps(sensor, slow).fps() == pytest.approx(23.5, rel=1e-6)
    running = RateFit()
    for s, ns in zip(sensor, slow, strict=True):
        running.add(int(s), int(ns))
    assert running.fps() == pytest.approx(23.5, rel=1e-6) and running.covered_s(50.0) == pytest.approx(5.0)


def test_timing_errors_name_the_slow_stream_and_the_durations() -> None:
    # The take: a ceiling source that delivered 23.5 fps where 50 were asked, next to a 25 fps wall.
    wall = StreamTiming("wall", 25.0, 25.0, 15.2, 15.2)
    ceiling = StreamTiming("ceiling", 50.0, 23.5, 7.1, 15.1)
    errors = timing_errors([wall, ceiling])
    assert len(errors) == 2
    assert "camera ceiling delivered 23.50 fps, below 0.98 x the asked 50 fps" in errors[0]
    assert "camera wall's frames cover 15.20 s at 25 fps but camera ceiling's 7.10 s at 50 fps" in errors[1]
    assert timing_errors([wall, StreamTiming("ceiling", 50.0, 49.2, 15.0, 15.0)]) == []  # 0.984 x, 0.2 s
    assert timing_errors([StreamTiming("c", 50.0, 20.0, 0.2, 0.4)]) == []  # too short to measure


def test_raise_thread_leaves_normal_alone_and_says_what_it_did() -> None:
    assert raise_thread("grab", "normal") == "normal"
    got: list[str] = []
    th = threading.Thread(target=lambda: got.append(raise_thread("grab", "realtime")))
    th.start()
    th.join()
    assert got[0].startswith(("SCHED_RR", "nice", "normal ("))  # what the OS permitted, never an exception
