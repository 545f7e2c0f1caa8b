"""``rig preview``: the cameras, the pulse light and the set-up checks live in a browser page.

:mod:`rig.preview.feed` reads the cameras (or taps ``rig record``'s grab path), :mod:`rig.preview.analysis`
computes what the views draw, :mod:`rig.preview.server` serves the page (aiohttp), :mod:`rig.preview.run` is
the command.
"""
