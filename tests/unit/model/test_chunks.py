"""Every model's one chunk function: chunks of 1, 3 and the whole clip give the same trajectory."""

from __future__ import annotations

import pytest
import torch

from model import MODEL_NAMES, TrackState, build_model
from model.tracking import TrackingModel, stages

T, B, SIZE = 10, 2, 32
# The equivalence depends neither on the width nor on the output's activation; PyTorch's initialisation and a bare
# linear output give positions that move (the authors' N(0, 0.01) start near the centre). The routing stays the
# default (the authors': the first tracking difference through the warm-up cell, across a chunk boundary too).
NARROW = {"hidden": 8, "backbone": "resnet18", "backbone_width": 8, "linear_init": "torch",
          "decoder_activation": "none"}
CASES = [("pacnet", {"warmup": 0}), ("pacnet", {"warmup": 4}), ("cnet", {"warmup": 0}), ("cnet", {"warmup": 4}),
         ("pnet", {}), ("pnet", {"warmup": 4}), ("cnn", {})]


def chunked(net: TrackingModel, frames: torch.Tensor, start: torch.Tensor, k: int) -> tuple[torch.Tensor, TrackState]:
    """(B, T, 3, H, W) frames through ``forward_chunk`` k at a time -> (B, T - warmup, 2) positions, final state.

    Each chunk is copied into one reused buffer, as the live tracker does: the state must not keep a view of it.
    """
    state = net.initial_state(frames.shape[0], start)
    buffer = torch.empty_like(frames[:, :k])
    out = []
    for a in range(0, frames.shape[1], k):
        n = min(k, frames.shape[1] - a)
        buffer[:, :n] = frames[:, a:a + n]
        positions, state = net.forward_chunk(buffer[:, :n], state)
        tracked = sum(hi - lo for lo, hi, warming in stages(a, n, net.warmup) if not warming)
        assert positions.shape == (frames.shape[0], tracked, 2)
        out.append(positions)
        buffer.fill_(float("nan"))  # a state that read the buffer later would turn the trajectory into NaN
    return torch.cat(out, dim=1), state


@pytest.mark.parametrize(("name", "options"), CASES, ids=[f"{n}-w{o.get('warmup', 0)}" for n, o in CASES])
def test_chunks_of_1_3_and_the_whole_clip_give_the_same_trajectory(name: str, options: dict[str, int]) -> None:
    torch.manual_seed(0)
    net = build_model(name, **NARROW, **options).eval()
    with torch.no_grad():
        net.decoder[2].weight.mul_(20.0)  # type: ignore[index]  # positions that move: a wrong recurrence shows
        frames = torch.rand(B, T, 3, SIZE, SIZE)
        start = torch.rand(B, 2)
        whole = net(frames, start)
        assert whole.shape == (B, T - net.warmup, 2)
        assert (whole.amax(dim=1) - whole.amin(dim=1)).min() > 1e-3
        for k in (1, 3, T):
            positions, state = chunked(net, frames, start, k)
            torch.testing.assert_close(positions, whole, rtol=0, atol=1e-5, msg=f"chunks of {k}")
            assert state.frames_seen == T


def test_every_model_name_is_covered() -> None:
    assert {name for name, _ in CASES} == set(MODEL_NAMES)


def test_stages_split_a_chunk_at_the_end_of_the_warm_up() -> None:
    assert stages(0, 10, 4) == [(0, 4, True), (4, 10, False)]
    assert stages(3, 3, 4) == [(0, 1, True), (1, 3, False)]
    assert stages(4, 3, 4) == [(0, 3, False)]
    assert stages(0, 3, 4) == [(0, 3, True)]
    assert stages(0, 3, 0) == [(0, 3, False)]
