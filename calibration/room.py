"""The room frame (contract room.yaml) and rigid transforms between frames.

Room frame: origin at a floor corner, x along the relay wall, y into the room, z up, metres.
A transform ``T_a_from_b`` maps points in frame b to frame a: ``p_a = R @ p_b + t``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calibration.yamlio import number, number_array, require
from nlos_core.config import describe, read_yaml_mapping, write_yaml
from nlos_core.errors import FormatError


@dataclass(frozen=True)
class RigidTransform:
    """``p_to = rotation @ p_from + translation_m``; rotation (3, 3), translation (3,)."""

    rotation: np.ndarray
    translation_m: np.ndarray

    def __post_init__(self) -> None:
        R = np.asarray(self.rotation, dtype=np.float64)
        t = np.asarray(self.translation_m, dtype=np.float64).reshape(-1)
        if R.shape != (3, 3) or t.shape != (3,):
            raise ValueError(f"rotation must be 3x3 and translation 3, got {R.shape} and {t.shape}")
        if not is_rotation(R):
            raise ValueError("rotation is not orthonormal with determinant +1")
        object.__setattr__(self, "rotation", R)
        object.__setattr__(self, "translation_m", t)

    def apply(self, points_m: np.ndarray) -> np.ndarray:
        """(N, 3) m in the source frame -> (N, 3) m in the target frame."""
        p = np.asarray(points_m, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points_m must have shape (N, 3), got {p.shape}")
        return p @ self.rotation.T + self.translation_m

    def inverse(self) -> RigidTransform:
        return RigidTransform(self.rotation.T, -self.rotation.T @ self.translation_m)

    def compose(self, other: RigidTransform) -> RigidTransform:
        """``self ∘ other``: first ``other``, then ``self`` (T_a_from_c = T_a_from_b.compose(T_b_from_c))."""
        return RigidTransform(self.rotation @ other.rotation, self.rotation @ other.translation_m + self.translation_m)

    def matrix(self) -> np.ndarray:
        """-> (4, 4) homogeneous matrix."""
        M = np.eye(4)
        M[:3, :3] = self.rotation
        M[:3, 3] = self.translation_m
        return M


def is_rotation(R: np.ndarray, tol: float = 1e-6) -> bool:
    """Whether (3, 3) ``R`` is orthonormal with determinant +1 (within ``tol``)."""
    # np.allclose(R @ R.T, I, atol=tol) written out on Python floats (numpy's per-call overhead on a 3x3 was a tenth
    # of the tracker's time per frame, and 12 us a call after that): |R R^T - I| <= tol + 1e-5 |I| elementwise,
    # False for NaN (every comparison with NaN is).
    (a, b, c), (d, e, f), (g, h, i) = np.asarray(R, dtype=np.float64).tolist()
    diag = tol + 1e-5
    if not (abs(a * a + b * b + c * c - 1.0) <= diag and abs(d * d + e * e + f * f - 1.0) <= diag
            and abs(g * g + h * h + i * i - 1.0) <= diag and abs(a * d + b * e + c * f) <= tol
            and abs(a * g + b * h + c * i) <= tol and abs(d * g + e * h + f * i) <= tol):
        return False
    return abs(a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g) - 1.0) < tol


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """(3, 3), (3, 3) rotations -> the angle of the rotation taking one to the other, degrees."""
    c = (float(np.trace(np.asarray(R_a).T @ np.asarray(R_b))) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def rotation_from_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rotation (3, 3) = Rz(yaw) @ Ry(pitch) @ Rx(roll), radians."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


@dataclass(frozen=True)
class RoomCalibration:
    """room.yaml: the room's extent and where the ceiling camera is in it.

    Attributes:
        room_size_m: ``(W, D)``, extent in x (along the relay wall) and y.
        T_room_from_cam: ceiling camera frame -> room frame.
        extra: further keys kept from / written to the file (e.g. ``residual_px``).
    """

    room_size_m: tuple[float, float]
    T_room_from_cam: RigidTransform
    extra: dict[str, Any] | None = None


def load_room(path: Path) -> RoomCalibration:
    """Read room.yaml (contract)."""
    path = Path(path)
    data = read_yaml_mapping(path)
    size = require(data, "room_size_m", path)
    if not isinstance(size, list) or len(size) != 2:
        raise FormatError(path, "room_size_m", f"expected [W, D] in metres, got {describe(size)}")
    W = number(size[0], path, "room_size_m[0]", positive=True)
    D = number(size[1], path, "room_size_m[1]", positive=True)
    T = _transform_block(data, "camera_to_room", path)
    extra = {k: v for k, v in data.items() if k not in ("room_size_m", "camera_to_room")}
    return RoomCalibration((W, D), T, extra or None)


def save_room(path: Path, room: RoomCalibration) -> None:
    """Write room.yaml (contract), plus any extra keys."""
    T = room.T_room_from_cam
    data: dict[str, Any] = {
        "room_size_m": [float(room.room_size_m[0]), float(room.room_size_m[1])],
        "camera_to_room": {"rotation": T.rotation.tolist(), "translation_m": T.translation_m.tolist()},
    }
    data.update(room.extra or {})
    write_yaml(Path(path), data)


def load_transform(path: Path, key: str) -> RigidTransform:
    """Read a ``{rotation, translation_m}`` block called ``key`` from a YAML file."""
    path = Path(path)
    return _transform_block(read_yaml_mapping(path), key, path)


def _transform_block(data: dict[str, Any], key: str, path: Path) -> RigidTransform:
    block = require(data, key, path)
    if not isinstance(block, dict):
        raise FormatError(path, key, f"expected rotation and translation_m, got {describe(block)}")
    R = number_array(require(block, "rotation", path, f"{key}."), (3, 3), path, f"{key}.rotation")
    t = number_array(require(block, "translation_m", path, f"{key}."), (3,), path, f"{key}.translation_m")
    if not is_rotation(R, tol=1e-4):
        raise FormatError(path, f"{key}.rotation", "expected a rotation matrix (orthonormal, det +1)")
    # Re-orthonormalize: files hold rounded values.
    U, _, Vt = np.linalg.svd(R)
    return RigidTransform(U @ Vt, t)


def save_transform(path: Path, key: str, T: RigidTransform, extra: dict[str, Any] | None = None) -> None:
    """Write a ``{key: {rotation, translation_m}}`` YAML file."""
    data: dict[str, Any] = {key: {"rotation": T.rotation.tolist(), "translation_m": T.translation_m.tolist()}}
    data.update(extra or {})
    write_yaml(Path(path), data)
