"""How ``rig record`` records: one frozen dataclass, defaults for a lab PC, saved in every take.json."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from nlos_core.config import check, non_negative, positive

#: Codecs the recorder can write live: each leaves a file that reads back up to near a crash.
#: (An MP4 keeps its index at the end: killed mid-write it cannot be read at all.)
LIVE_CODECS = ("RAW", "FFV1", "MJPG")


@dataclass(frozen=True)
class RecordConfig:
    """Recorder settings (``rig record --set KEY=VALUE`` overrides any of them).

    Attributes:
        queue_frames: frames buffered between each camera's grab thread and its writer, set by hand; a full
            queue drops the newest frame (with a warning) rather than slow the grab down. None (the default):
            sized by ``queue_memory_mb``.
        queue_memory_mb: memory both queues may hold together, shared so that each absorbs the same seconds
            of writer stall (rig.record.memory.queue_sizes; the take summary says how many). None (the
            default): min(25 % of RAM, 4 GB), e.g. 17 s of stall at 1080p25 RAW + 720p30.
        priority: ``realtime`` runs the grab threads at SCHED_RR and the writers at nice -10 where the OS
            permits (rig.record.priority; a warning where not), ``nice`` both at nice -10, ``normal`` neither.
        lead_s: recording time after both cameras deliver, before the start mark is fired.
        trail_s: recording time after the stop mark, before the cameras stop.
        stall_timeout_s: a camera that delivers no frame for this long stops the take (named in the error).
        disk_reserve_mb: the take stops cleanly once free space on the take's disk falls below this.
        disk_margin: the preflight asks for ``margin x`` the planned take's size plus the reserve.
        status_interval_s: how often the status lines on stderr are refreshed (and take.json updated).
        fsync_every_s: videos and timestamps are forced to disk at least this often (a crash loses about this).
        preflight_s: how long the preflight watches each camera to measure its frame rate.
        fps_tolerance: largest relative difference between measured and asked frame rate in the preflight.
        write_headroom: the preflight refuses a codec whose writer cannot sustain this multiple of the camera's rate.
        start_pulse, stop_pulse: fire the start / stop mark (``--no-pulses`` turns both off).
        replay: how a camera whose source is a video file plays it: at its own rate or as fast as it decodes.
            With ``fast`` the grab waits for the writer instead of dropping (a file cannot run away).
        keep_frame_memory: tell glibc's malloc to keep freed frame buffers for reuse (see
            rig.record.memory): without it every 1080p frame is fresh memory, page-faulted in by the grab
            thread, which made the grab come up to 4+ frame periods late on the 2-core test machine.
    """

    queue_frames: int | None = field(default=None, metadata=check(lambda v: v is None or v >= 2,
                                                                  "a queue of at least 2 frames"))
    queue_memory_mb: float | None = field(default=None, metadata=check(lambda v: v is None or v > 0,
                                                                       "megabytes > 0"))
    priority: Literal["realtime", "nice", "normal"] = "realtime"
    lead_s: float = field(default=1.0, metadata=non_negative())
    trail_s: float = field(default=1.0, metadata=non_negative())
    stall_timeout_s: float = field(default=2.0, metadata=positive())
    disk_reserve_mb: float = field(default=2048.0, metadata=non_negative())
    disk_margin: float = field(default=1.2, metadata=check(lambda v: v >= 1.0, "a factor >= 1"))
    status_interval_s: float = field(default=0.25, metadata=positive())
    fsync_every_s: float = field(default=1.0, metadata=positive())
    preflight_s: float = field(default=1.0, metadata=positive())
    fps_tolerance: float = field(default=0.05, metadata=check(lambda v: 0 < v < 1, "a fraction in (0, 1)"))
    write_headroom: float = field(default=1.2, metadata=check(lambda v: v >= 1.0, "a factor >= 1"))
    start_pulse: bool = True
    stop_pulse: bool = True
    replay: Literal["realtime", "fast"] = "realtime"
    keep_frame_memory: bool = True

    def queue_budget_bytes(self, ram_bytes: int | None) -> int:
        """-> the memory both frame queues may hold (``queue_memory_mb``, else min(25 % of RAM, 4 GB))."""
        from rig.record.memory import default_budget_bytes

        if self.queue_memory_mb is not None:
            return int(self.queue_memory_mb * 1024 * 1024)
        return default_budget_bytes(ram_bytes)

    @property
    def disk_reserve_bytes(self) -> int:
        return int(self.disk_reserve_mb * 1024 * 1024)


__all__ = ["LIVE_CODECS", "RecordConfig"]
