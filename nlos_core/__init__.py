"""Plumbing shared by ``calibration``, ``rig`` and ``model``: errors, strict config, atomic writes, version, digests.

It imports nothing of the project, so every package may import it without an arrow going the wrong way.
"""
