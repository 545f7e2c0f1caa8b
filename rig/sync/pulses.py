"""Light pulses in one stream's brightness signal, located to a fraction of a frame.

A frame's brightness is the light's mean over that frame's exposure: frame k (sensor frame numbering)
with shutter ``s`` (exposure time over frame period) is exposed over ``[k + 0.5 - s/2, k + 0.5 + s/2)``
in frame coordinates (centred on its mid-exposure ``k + 0.5``, the contract's convention), shifted by
``readout * (row + 0.5) / height`` for a rolling-shutter row. A pulse that switches on at ``on`` and
off at ``on + D`` lights a frame by the fraction of its exposure that overlaps ``[on, on + D)``, so the
partly lit frames at each edge place the edge inside the frame. Each pulse is fitted as
``baseline (a line in time) + amplitude * overlap`` over the frames round it, by a fine search over
``on`` (and ``D`` when the pulse length is not given) with the linear parameters solved exactly.

When an edge falls between two exposures (a short shutter), no frame sees it: every onset in that gap
fits the frames equally well. The estimate is then the middle of the interval of onsets that fit, and
its half-width is reported as the onset's uncertainty; nothing is rounded to whole frames.

Axis order for signals: (frame, band); bands are horizontal strips of the region of interest, from top.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import median_filter


@dataclass(frozen=True)
class PulseConfig:
    """Detection settings (saved in the sync JSON).

    Attributes:
        baseline_s: window of the running median that follows slow brightness changes (ambient light,
            auto-gain remnants, flicker slower than this); must be well over the pulse length.
        k_sigma: a frame is lit when it is this many noise sigmas above the baseline ...
        min_fraction: ... and at least this fraction of the brightest pulse's height (so a small bump,
            a person passing, is not taken for a pulse when real pulses are there).
        min_amplitude: and at least this many grey levels (a flat video has near-zero noise).
        search_step: step of the fine onset search, frames.
    """

    baseline_s: float = 2.0
    k_sigma: float = 8.0
    min_fraction: float = 0.15
    min_amplitude: float = 2.0
    search_step: float = 0.002

    def __post_init__(self) -> None:
        for name in ("baseline_s", "k_sigma", "min_amplitude", "search_step"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.min_fraction <= 1:
            raise ValueError(f"min_fraction must be in (0, 1], got {self.min_fraction}")


@dataclass(frozen=True)
class StreamSignal:
    """One stream's brightness over the pulse region.

    Attributes:
        values: (N, B) float mean grey level per recorded frame and band.
        sensor_frame: (N,) int sensor frame number of each recorded frame, from 0 (equal to the video frame
            index when nothing was dropped or no timestamps were recorded).
        band_offset: (B,) float frames: how much later each band's exposure starts than row 0's.
        fps: nominal frame rate.
        shutter: exposure time over frame period, in (0, 1].
    """

    values: np.ndarray
    sensor_frame: np.ndarray
    band_offset: np.ndarray
    fps: float
    shutter: float

    def __post_init__(self) -> None:
        v = np.asarray(self.values, dtype=np.float64)
        if v.ndim == 1:
            v = v[:, None]
        n, b = v.shape
        sf = np.asarray(self.sensor_frame, dtype=np.int64).reshape(-1)
        off = np.asarray(self.band_offset, dtype=np.float64).reshape(-1)
        if sf.shape != (n,) or off.shape != (b,):
            raise ValueError(f"values {v.shape} needs sensor_frame ({n},) and band_offset ({b},), "
                             f"got {sf.shape} and {off.shape}")
        if n and np.any(np.diff(sf) <= 0):
            raise ValueError("sensor_frame must increase")
        if not 0 < self.shutter <= 1 or self.fps <= 0:
            raise ValueError(f"shutter must be in (0, 1] and fps > 0, got {self.shutter} and {self.fps}")
        object.__setattr__(self, "values", v)
        object.__setattr__(self, "sensor_frame", sf)
        object.__setattr__(self, "band_offset", off)

    @property
    def frame_mean(self) -> np.ndarray:
        """(N,) brightness per frame, bands averaged."""
        return self.values.mean(axis=1)


@dataclass(frozen=True)
class Pulse:
    """One located pulse; times in the stream's sensor frame coordinates.

    Attributes:
        onset, end: when the light switched on and off.
        onset_uncertainty: half-width of the interval of onsets that fit the frames (about 0 when an
            edge falls inside an exposure; up to half the gap between exposures when neither does).
        amplitude: grey levels of a fully lit frame above the baseline.
        residual: RMS misfit of the pulse model, grey levels.
        first_frame, last_frame: sensor frames of the first and last frame above the threshold.
    """

    onset: float
    end: float
    onset_uncertainty: float
    amplitude: float
    residual: float
    first_frame: int
    last_frame: int


@dataclass(frozen=True)
class PulseDetection:
    """All pulses of one stream and how they were found."""

    pulses: tuple[Pulse, ...]
    noise: float  # robust sigma of the per-frame signal about its baseline, grey levels
    threshold: float  # grey levels above the baseline a frame needed to count as lit
    baseline: np.ndarray  # (N,) running median of the per-frame signal
    largest_excursion: float  # highest per-frame value above the baseline (diagnostics when none found)
    rejected: tuple[tuple[int, int, str], ...] = ()  # (first, last sensor frame, why): bright bumps not pulses

    @property
    def onsets(self) -> np.ndarray:
        return np.array([p.onset for p in self.pulses])

    @property
    def ends(self) -> np.ndarray:
        return np.array([p.end for p in self.pulses])


def overlap_fraction(on: np.ndarray | float, length: np.ndarray | float, win_start: np.ndarray,
                     shutter: float) -> np.ndarray:
    """Broadcast (…) pulse on/length, (…) window starts -> (…) fraction of each window ``[w, w + shutter)`` lit."""
    lo = np.maximum(win_start, on)
    hi = np.minimum(win_start + shutter, on + length)
    return np.clip(hi - lo, 0.0, None) / shutter


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(N,) bool -> [(first, last)] index ranges of consecutive True values."""
    idx = np.flatnonzero(mask)
    if len(idx) == 0:
        return []
    breaks = np.flatnonzero(np.diff(idx) > 1)
    starts = np.concatenate([[idx[0]], idx[breaks + 1]])
    ends = np.concatenate([idx[breaks], [idx[-1]]])
    return [(int(a), int(b)) for a, b in zip(starts, ends, strict=True)]


def detect_pulses(signal: StreamSignal, *, pulse_frames: float | None = None,
                  config: PulseConfig | None = None) -> PulseDetection:
    """Stream signal -> its pulses, each fitted with sub-frame onset and end (sensor frame coordinates).

    ``pulse_frames`` is the pulse length in this stream's frames when known (from the pulse light's
    settings); otherwise it is fitted per pulse, which needs partly lit frames at both edges.
    """
    cfg = config or PulseConfig()
    y = signal.frame_mean
    n = len(y)
    if n < 3:
        return PulseDetection((), 0.0, 0.0, y.copy(), 0.0)
    window = min(max(5, round(cfg.baseline_s * signal.fps) | 1), n - (1 - n % 2))
    baseline = median_filter(y, size=window, mode="nearest")
    resid = y - baseline
    noise = _robust_sigma(resid)
    band_resid = signal.values - median_filter(signal.values, size=(window, 1), mode="nearest")
    band_noise = float(np.sqrt(np.mean([_robust_sigma(band_resid[:, j]) ** 2 for j in range(band_resid.shape[1])])))
    largest = float(resid.max())
    floor = max(cfg.k_sigma * noise, cfg.min_amplitude)
    runs = [(a, b) for a, b in _runs(resid > floor)]
    if not runs:
        return PulseDetection((), noise, floor, baseline, largest)
    peaks = np.array([resid[a:b + 1].max() for a, b in runs])
    threshold = max(floor, cfg.min_fraction * float(peaks.max()))
    # Lit frames: above half the pulse height, so partly lit edge frames do not merge two close pulses.
    runs = [(a, b) for (a, b), p in zip(runs, peaks, strict=True) if p >= threshold]
    pulses, rejected = [], []
    # Pulses of a train can merge into one run above the noise (partly lit frames between them): each
    # stretch above half the run's height is one pulse.
    cores: list[tuple[int, int]] = []
    for a, b in runs:
        height = float(np.max(resid[a:b + 1]))
        for c0, c1 in _runs(resid[a:b + 1] > 0.5 * height):
            # A dip of a single frame is noise or something passing, not the dark time between two pulses.
            if cores and cores[-1][0] >= a and a + c0 - cores[-1][1] - 1 < 2:
                cores[-1] = (cores[-1][0], a + c1)
            else:
                cores.append((a + c0, a + c1))
    sf = signal.sensor_frame
    for i, (first, last) in enumerate(cores):
        # The fit sees this pulse's frames and its edges, never a neighbour's partly lit frames.
        lo = int(sf[cores[i - 1][1]]) + 2 if i > 0 else None
        hi = int(sf[cores[i + 1][0]]) - 2 if i + 1 < len(cores) else None
        pulse = fit_pulse(signal, first, last, pulse_frames, cfg, lo, hi)
        why = _not_a_pulse(pulse, band_noise, pulse_frames)
        if why:
            rejected.append((pulse.first_frame, pulse.last_frame, why))
        else:
            pulses.append(pulse)
    return PulseDetection(tuple(pulses), noise, threshold, baseline, largest, tuple(rejected))


def _robust_sigma(x: np.ndarray) -> float:
    """(N,) -> 1.4826 * median absolute deviation: the sigma of the bulk, blind to pulses and bumps."""
    return 1.4826 * float(np.median(np.abs(x - np.median(x))))


def _not_a_pulse(pulse: Pulse, band_noise: float, pulse_frames: float | None) -> str:
    """Why a bright bump is not the pulse light ("" when it is): a pulse is a flat step up and down."""
    if pulse.amplitude <= 0:
        return "no step up"
    misfit = max(4.0 * band_noise, 0.15 * pulse.amplitude)
    if pulse.residual > misfit:
        return (f"not a flat pulse (misfit {pulse.residual:.2f} grey levels, a pulse fits within {misfit:.2f}): "
                "something moving in the region, or a person in front of the light")
    if pulse_frames is not None:
        lit = pulse.last_frame - pulse.first_frame + 1
        if abs(lit - pulse_frames) > 2.0:
            return f"lit for {lit} frames, the pulse light's pulses last {pulse_frames:.1f}"
    return ""


def fit_pulse(signal: StreamSignal, first: int, last: int, pulse_frames: float | None,
              cfg: PulseConfig, lo_frame: int | None = None, hi_frame: int | None = None) -> Pulse:
    """Fit one pulse whose lit frames are the recorded frames ``first..last`` (indices into the signal).

    The fit uses the sensor frames from six before to six after the lit ones, within ``lo_frame`` ..
    ``hi_frame`` when given (to keep a neighbouring pulse out).
    """
    sf = signal.sensor_frame
    k0, k1 = sf[first], sf[last]
    lo = k0 - 6 if lo_frame is None else max(k0 - 6, min(lo_frame, k0 - 1))
    hi = k1 + 6 if hi_frame is None else min(k1 + 6, max(hi_frame, k1 + 1))
    # Frames round the pulse: its edges and a few more for the baseline line.
    sel = np.flatnonzero((sf >= lo) & (sf <= hi))
    k = sf[sel].astype(np.float64)
    y = signal.values[sel]  # (M, B)
    s = signal.shutter
    win = (k[:, None] + 0.5 - s / 2.0) + signal.band_offset[None, :]  # (M, B) exposure starts
    kc = (k0 + k1) / 2.0
    t = np.broadcast_to((k - kc)[:, None], y.shape)
    lit_len = float(k1 - k0 + 1)
    on_lo, on_hi = k0 - 1.0, k0 + 1.0
    if pulse_frames is not None:
        lengths = np.array([float(pulse_frames)])
    else:
        lengths = np.arange(max(0.2, lit_len - 1.6), lit_len + 1.6, 0.05)
    ons = np.arange(on_lo, on_hi, 0.05)
    sse, _, _ = _grid(y, t, win, s, ons, lengths)
    i, j = np.unravel_index(int(np.argmin(sse)), sse.shape)
    # Fine search round the coarse optimum.
    ons_f = np.arange(ons[i] - 0.1, ons[i] + 0.1, cfg.search_step)
    lengths_f = lengths if pulse_frames is not None else np.arange(lengths[j] - 0.1, lengths[j] + 0.1, 0.01)
    sse_f, amp_f, res_f = _grid(y, t, win, s, ons_f, lengths_f)
    # Profile over the length: the best SSE for each onset, then the set of onsets that fit about as well.
    best_len = np.argmin(sse_f, axis=1)
    profile = sse_f[np.arange(len(ons_f)), best_len]
    m = int(np.argmin(profile))
    dof = max(y.size - 4, 1)
    sigma2 = max(float(profile[m]) / dof, 1e-6)
    good = np.flatnonzero(profile <= profile[m] + 9.0 * sigma2)
    if len(good) == len(ons_f) or good[0] == 0 or good[-1] == len(ons_f) - 1:
        # The ambiguous interval runs past the fine window: widen to the coarse grid.
        prof_c = np.min(sse, axis=1)
        good_c = np.flatnonzero(prof_c <= prof_c.min() + 9.0 * sigma2)
        lo, hi = float(ons[good_c[0]]), float(ons[good_c[-1]])
    else:
        lo, hi = float(ons_f[good[0]]), float(ons_f[good[-1]])
    onset = (lo + hi) / 2.0
    # The length that best fits at the chosen onset.
    near = int(np.argmin(np.abs(ons_f - onset)))
    length = float(lengths_f[best_len[near]])
    return Pulse(onset=onset, end=onset + length, onset_uncertainty=(hi - lo) / 2.0 + cfg.search_step / 2.0,
                 amplitude=float(amp_f[near, best_len[near]]), residual=float(res_f[near, best_len[near]]),
                 first_frame=int(k0), last_frame=int(k1))


def _grid(y: np.ndarray, t: np.ndarray, win: np.ndarray, shutter: float, ons: np.ndarray, lengths: np.ndarray
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fit ``y[:, j] = b0_j + b1_j t + A_j overlap(on, length)`` per band for every (on, length).

    (M, B) samples -> (O, L) SSE summed over bands, (O, L) mean amplitude, (O, L) RMS residual. Each band
    has its own baseline and amplitude: the light's glow is not even over the region.
    """
    ov = overlap_fraction(ons[:, None, None, None], lengths[None, :, None, None], win[None, None], shutter)
    m = y.shape[0]
    # Normal equations of the 3-parameter linear fit per band, for all (on, length) at once: (O, L, B, 3, 3).
    st, stt = t.sum(0), (t * t).sum(0)
    sy, sty = y.sum(0), (t * y).sum(0)
    so, sto, soo, soy = ov.sum(2), (ov * t).sum(2), (ov * ov).sum(2), (ov * y).sum(2)
    A = np.empty((*so.shape, 3, 3))
    A[..., 0, 0], A[..., 0, 1], A[..., 0, 2] = m, st, so
    A[..., 1, 0], A[..., 1, 1], A[..., 1, 2] = st, stt, sto
    A[..., 2, 0], A[..., 2, 1], A[..., 2, 2] = so, sto, soo
    rhs = np.stack([np.broadcast_to(sy, so.shape), np.broadcast_to(sty, so.shape), soy], axis=-1)
    singular = np.abs(np.linalg.det(A)) < 1e-9
    A[singular] = np.eye(3)
    coef = np.linalg.solve(A, rhs[..., None])[..., 0]  # (O, L, B, 3)
    pred = coef[..., None, :, 0] + coef[..., None, :, 1] * t + coef[..., None, :, 2] * ov  # (O, L, M, B)
    sse_band = ((pred - y) ** 2).sum(2)
    sse_band[singular] = np.inf
    sse = sse_band.sum(-1)
    return sse, coef[..., 2].mean(-1), np.sqrt(sse / y.size)


__all__ = ["Pulse", "PulseConfig", "PulseDetection", "StreamSignal", "detect_pulses", "fit_pulse",
           "overlap_fraction"]

