"""The rig simulator: records sessions that the pipeline cannot tell from real ones.

Entry point: :func:`rig.sim.session.simulate_session`. Modules: ``walker`` (trajectories),
``timing`` (clocks, drops, pulse exposure), ``render`` (ray-cast planes through a distorted
camera), ``ceiling`` and ``wall`` (the two cameras' images), ``calib_scenes`` (ChArUco video and
floor-board image), ``session`` (writes the folder and the ground truth).
"""
