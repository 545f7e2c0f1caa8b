"""The stages of a take with provenance (:mod:`~rig.pipeline.stages`), the one take loop
(:mod:`~rig.pipeline.takes`: ``rig track SESSION``, ``rig sync SESSION``) and ``rig process``
(:mod:`~rig.pipeline.process`: sessions -> dataset).
"""

from rig.pipeline.process import ProcessSummary, process
from rig.pipeline.stages import Stage, ensure, load_wall_frames
from rig.pipeline.takes import TakeOutcome, TakeRef, prepare_take, session_takes, sync_session, track_session

__all__ = ["ProcessSummary", "Stage", "TakeOutcome", "TakeRef", "ensure", "load_wall_frames", "prepare_take",
           "process", "session_takes", "sync_session", "track_session"]
