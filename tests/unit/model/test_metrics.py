"""The paper's metrics: zero for identical curves, known values for known errors, independent of batching."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from model.metrics import METRIC_KEYS, aggregate, batch_metrics, clip_metrics, format_table


def walk(rng: np.random.Generator, T: int = 60) -> np.ndarray:
    """(T, 2) a smooth random walk in route units, inside the unit square."""
    heading = np.cumsum(rng.normal(0.0, 0.15, T))
    steps = 0.01 * np.stack([np.cos(heading), np.sin(heading)], axis=1)
    return 0.5 + np.cumsum(steps, axis=0) - steps.sum(axis=0) / 2


def test_identical_curves_score_zero() -> None:
    q = walk(np.random.default_rng(1))
    m = clip_metrics(q, q.copy(), map_size_m=[4.0, 5.0])
    assert set(m) == set(METRIC_KEYS)
    for key in METRIC_KEYS:
        assert m[key] == pytest.approx(0.0, abs=1e-9), key


def test_a_known_offset_gives_the_known_errors() -> None:
    q = walk(np.random.default_rng(2), T=80)
    p = q + np.array([0.03, -0.04])  # 0.05 route units away at every frame
    m = clip_metrics(p, q)
    assert m["rms_x"] == pytest.approx(0.05)
    assert m["rms_v"] == pytest.approx(0.0, abs=1e-12)  # a constant offset does not change velocities
    assert m["dtw"] > 0 and m["area"] > 0
    # In metres: each axis scales by its own room size, 0.03 * 4 m and 0.04 * 5 m -> hypot(0.12, 0.2).
    m_m = clip_metrics(p, q, map_size_m=np.array([4.0, 5.0]))
    assert m_m["rms_x"] == pytest.approx(math.hypot(0.12, 0.2))
    # DTW matches each point no farther than its partner at the same time, so per frame it is at most the offset.
    assert 0 < m_m["dtw"] <= math.hypot(0.12, 0.2) + 1e-12


def test_velocity_error_and_normalization_by_length() -> None:
    T = 50
    q = np.stack([np.linspace(0.1, 0.9, T), np.full(T, 0.5)], axis=1)
    p = q.copy()
    p[:, 1] += 0.01 * (np.arange(T) % 2)  # zig-zag: every velocity is off by 0.01 in y
    m = clip_metrics(p, q)
    assert m["rms_v"] == pytest.approx(0.01)
    assert m["rms_x"] == pytest.approx(0.01 * math.sqrt(np.mean(np.arange(T) % 2)))
    # Twice as long a clip with the same offset: the per-frame normalized DTW stays the same.
    q2 = walk(np.random.default_rng(3), T=40)
    long = np.concatenate([q2, q2[::-1]])
    d1 = clip_metrics(q2 + 0.02, q2)["dtw"]
    d2 = clip_metrics(long + 0.02, long)["dtw"]
    assert d2 == pytest.approx(d1, rel=0.1)


@pytest.mark.parametrize("split", [[1, 1, 1, 1, 1, 1], [2, 4], [3, 3], [6]])
def test_aggregate_does_not_depend_on_batching(split: list[int]) -> None:
    rng = np.random.default_rng(4)
    true = np.stack([walk(rng, 40) for _ in range(6)])
    pred = true + rng.normal(0, 0.01, true.shape)
    sizes = rng.uniform(3, 7, (6, 2))
    reference = aggregate([clip_metrics(pred[i], true[i], sizes[i]) for i in range(6)])
    per_clip: list[dict[str, float]] = []
    start = 0
    for n in split:  # the same clips, seen in batches of different sizes, as torch tensors
        per_clip += batch_metrics(torch.from_numpy(pred[start:start + n]), torch.from_numpy(true[start:start + n]),
                                  torch.from_numpy(sizes[start:start + n]))
        start += n
    got = aggregate(per_clip)
    assert got["clips"] == 6
    for key in METRIC_KEYS:
        assert got[key] == pytest.approx(reference[key], rel=1e-12)
    # The mean is a mean: one clip's value repeated gives that value, not a multiple of it.
    one = clip_metrics(pred[0], true[0], sizes[0])
    assert aggregate([one] * 5)["dtw"] == pytest.approx(one["dtw"])


def test_shape_and_value_errors_are_clear() -> None:
    q = walk(np.random.default_rng(5), 20)
    with pytest.raises(ValueError, match=r"pred: expected positions of shape \(T, 2\), got \(20, 3\)"):
        clip_metrics(np.zeros((20, 3)), q)
    with pytest.raises(ValueError, match="must cover the same frames"):
        clip_metrics(q[:10], q)
    with pytest.raises(ValueError, match="too short"):
        clip_metrics(q[:1], q[:1])
    with pytest.raises(ValueError, match="true: positions contain NaN"):
        clip_metrics(q, np.full_like(q, np.nan))
    with pytest.raises(ValueError, match="map_size_m"):
        clip_metrics(q, q, map_size_m=[4.0, -1.0])
    with pytest.raises(ValueError, match=r"\(B, T, 2\)"):
        batch_metrics(q, q)
    with pytest.raises(ValueError, match=r"map_size_m: expected shape \(2,\) or \(2, 2\)"):
        batch_metrics(np.stack([q, q]), np.stack([q, q]), np.ones((3, 2)))
    with pytest.raises(ValueError, match="no clips"):
        aggregate([])


def test_still_trajectory_pcm_is_skipped_not_averaged_in() -> None:
    still = np.full((20, 2), 0.5)
    moving = walk(np.random.default_rng(6), 20)
    m_still = clip_metrics(still + 0.01, still)
    assert math.isnan(m_still["pcm"]) and m_still["rms_x"] > 0
    m_moving = clip_metrics(moving + 0.01, moving)
    agg = aggregate([m_still, m_moving])
    assert agg["pcm"] == pytest.approx(m_moving["pcm"])
    assert agg["rms_x"] == pytest.approx((m_still["rms_x"] + m_moving["rms_x"]) / 2)


def test_diverged_predictions_give_nan_metrics_that_aggregate_skips() -> None:
    q = walk(np.random.default_rng(7), 20)
    bad = q.copy()
    bad[5] = np.inf
    m_bad = clip_metrics(bad, q)
    assert all(math.isnan(m_bad[k]) for k in METRIC_KEYS)
    good = clip_metrics(q + 0.01, q)
    assert aggregate([m_bad, good])["rms_x"] == pytest.approx(good["rms_x"])


def test_table_has_the_paper_s_columns_and_scales() -> None:
    rows = {"ResNet-50": {"rms_x": 0.026, "rms_v": 0.00294, "area": 0.01184, "dtw": 0.8559, "pcm": 0.8171},
            "PAC-Net": {"rms_x": 0.0146, "rms_v": 0.00117, "area": 0.004347, "dtw": 0.3367, "pcm": 0.3313}}
    text = format_table(rows)
    lines = text.splitlines()
    header = lines[0].split()
    assert header[0] == "Model"
    assert [h for h in header if h.startswith(("RMS", "Area", "DTW", "PCM"))] == \
        ["RMS_x", "RMS_v", "Area", "DTW", "PCM"]
    assert "x1e-2" in lines[0] and "x1e-3" in lines[0]
    assert lines[0].count("↓") == 3
    assert lines[2].split() == ["ResNet-50", "2.6", "2.94", "0.01184", "0.8559", "0.8171"]
    assert lines[3].split() == ["PAC-Net", "1.46", "1.17", "0.004347", "0.3367", "0.3313"]
    with pytest.raises(ValueError, match="no metric 'pcm'"):
        format_table({"x": {"rms_x": 1, "rms_v": 1, "area": 1, "dtw": 1}})
