"""The simulator's ceiling camera sees the room it simulates: its focal length comes from the room unless set."""

from __future__ import annotations

import numpy as np
import pytest

from rig.sim.config import build_config
from rig.sim.session import scene_geometry

WALKING_MARGIN_M = 0.4  # the walking area is the room less this all round


def _walking_area_px(room: tuple[float, float], size: tuple[int, int], head_m: float,
                     **more: object) -> tuple[np.ndarray, float]:
    """-> (pixels (N, 2) of the walking area's edge at ``head_m``, the focal length) for that room and image."""
    cfg = build_config("default", assignments={"room_size_m": list(room), "ceiling.width_px": size[0],
                                               "ceiling.height_px": size[1], **more})
    geo = scene_geometry(cfg)
    W, D = room
    m = WALKING_MARGIN_M
    edge = [(x, y) for x in np.linspace(m, W - m, 21) for y in (m, D - m)] + \
           [(x, y) for y in np.linspace(m, D - m, 21) for x in (m, W - m)]
    pts = np.array([[x, y, head_m] for x, y in edge])
    return geo.ceiling_cam.project(geo.T_room_from_ceiling.inverse().apply(pts)), float(geo.ceiling_cam.K[0, 0])


@pytest.mark.parametrize("size", [(960, 720), (640, 480), (1920, 1080)])
@pytest.mark.parametrize("room", [(5.0, 3.5), (4.0, 3.0), (3.0, 2.5)])
def test_the_walking_area_at_head_height_is_in_view_with_a_margin(room: tuple[float, float],
                                                                  size: tuple[int, int]) -> None:
    w, h = size
    for head_m in (1.5, 1.7, 1.8):
        px, _ = _walking_area_px(room, size, head_m)
        margin = np.minimum.reduce([px[:, 0], w - 1 - px[:, 0], px[:, 1], h - 1 - px[:, 1]])
        assert margin.min() > 0.02 * min(w, h), f"{room} m at {head_m} m: only {margin.min():.1f} px from the edge"
    # ...and it fills the view: the margin is a little, not half the image.
    px, _ = _walking_area_px(room, size, 1.8)
    assert np.ptp(px[:, 0]) > 0.6 * w or np.ptp(px[:, 1]) > 0.6 * h


def test_a_bigger_room_gets_a_wider_lens_and_a_bigger_image_a_longer_focal_length() -> None:
    _, f_small = _walking_area_px((3.0, 2.5), (960, 720), 1.7)
    _, f_big = _walking_area_px((5.0, 3.5), (960, 720), 1.7)
    _, f_big_hd = _walking_area_px((5.0, 3.5), (1920, 1440), 1.7)
    assert f_big < f_small
    assert f_big_hd == pytest.approx(2 * f_big, rel=0.01)


def test_a_focal_length_set_is_used_whatever_the_room() -> None:
    px, f = _walking_area_px((5.0, 3.5), (960, 720), 1.7, **{"ceiling.focal_px": 420.0})
    assert f == 420.0
    # This lens is too long for the room: part of the walking area is out of view, as the setting asked.
    assert px[:, 0].min() < 0 or px[:, 0].max() > 959 or px[:, 1].min() < 0 or px[:, 1].max() > 719
