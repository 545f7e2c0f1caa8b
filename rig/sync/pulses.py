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
        worst_frame: largest misfit of one frame (bands averaged), grey levels: a person passing in front
            of a long pulse spoils a few frames, which the RMS over many frames hides.
    """

    onset: float
    end: float
    onset_uncertainty: float
    amplitude: float
    residual: float
    first_frame: int
    last_frame: int
    worst_frame: float = 0.0


@dataclass(frozen=True)
class PulseDetection:
    """All pulses of one stream and how they were found."""

    pulses: tuple[Pulse, ...]
    noise: float  # robust sigma of the per-frame signal about its baseline, grey levels
    threshold: float  # grey levels above the baseline a frame needed to count as lit
    baseline: np.ndarray  # (N,) running median of the per-frame signal
    largest_excursion: float  # highest per-frame value above the baseline (diagnostics when none found)
    rejected: tuple[tuple[int, int, str], ...] = ()  # (first, last sensor frame, why): bright bumps not pulses
    # Per pulse: (first, last lit frame index into the signal, lowest, highest sensor frame its fit may use).
    windows: tuple[tuple[int, int, int | None, int | None], ...] = ()
    pulse_frames: float | None = None  # the length the pulses were fitted with (None: each its own)
    band_noise: float = 0.0  # robust sigma of one band's signal about its baseline, grey levels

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
                  config: PulseConfig | None = None, quick: bool = False) -> PulseDetection:
    """Stream signal -> its pulses, each fitted with sub-frame onset and end (sensor frame coordinates).

    ``pulse_frames`` is the pulse length in this stream's frames when known (from the pulse light's
    settings); otherwise it is fitted per pulse, which needs partly lit frames at both edges. ``quick``
    fits on coarser grids (to a few hundredths of a frame: enough to tell whether something is a pulse).
    """
    cfg = config or PulseConfig()
    y = signal.frame_mean
    n = len(y)
    if n < 3:
        return PulseDetection((), 0.0, 0.0, y.copy(), 0.0)
    window = _odd_window(cfg.baseline_s * signal.fps, n)
    baseline = median_filter(y, size=window, mode="nearest")
    resid = y - baseline
    noise = _robust_sigma(resid)
    # A long pulse (up to seconds) must stay under half the running median's window, or the baseline
    # follows it: widen the window to four times the longest stretch above the noise.
    above = _runs(resid > max(cfg.k_sigma * noise, cfg.min_amplitude))
    longest = max((b - a + 1 for a, b in above), default=0)
    if 4 * longest > window and window < n - (1 - n % 2):
        window = _odd_window(4.0 * longest, n)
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
    windows = []
    for i, (first, last) in enumerate(cores):
        # The fit sees this pulse's frames and its edges, never a neighbour's partly lit frames.
        lo = int(sf[cores[i - 1][1]]) + 2 if i > 0 else None
        hi = int(sf[cores[i + 1][0]]) - 2 if i + 1 < len(cores) else None
        pulse = fit_pulse(signal, first, last, pulse_frames, cfg, lo, hi, quick=quick)
        why = _not_a_pulse(pulse, band_noise, pulse_frames)
        if why:
            rejected.append((pulse.first_frame, pulse.last_frame, why))
        else:
            pulses.append(pulse)
            windows.append((first, last, lo, hi))
    return PulseDetection(tuple(pulses), noise, threshold, baseline, largest, tuple(rejected), tuple(windows),
                          pulse_frames, band_noise)


def _odd_window(frames: float, n: int) -> int:
    """A running-median window of about ``frames`` (odd, at least 5), no longer than the signal's ``n`` frames."""
    return min(max(5, round(frames) | 1), n - (1 - n % 2))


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
    worst = max(8.0 * band_noise, 0.3 * pulse.amplitude)
    if pulse.worst_frame > worst:
        return (f"not a flat pulse (a frame {pulse.worst_frame:.1f} grey levels off the fit, a pulse "
                f"{pulse.amplitude:.1f} high fits within {worst:.1f}): a person in front of the light for part of it")
    if pulse_frames is not None:
        lit = pulse.last_frame - pulse.first_frame + 1
        if abs(lit - pulse_frames) > 2.0:
            return f"lit for {lit} frames, the other pulses last {pulse_frames:.1f}"
    return ""


def fit_pulse(signal: StreamSignal, first: int, last: int, pulse_frames: float | None,
              cfg: PulseConfig, lo_frame: int | None = None, hi_frame: int | None = None, *,
              quick: bool = False) -> Pulse:
    """Fit one pulse whose lit frames are the recorded frames ``first..last`` (indices into the signal).

    The fit uses the sensor frames from six before to six after the lit ones, within ``lo_frame`` ..
    ``hi_frame`` when given (to keep a neighbouring pulse out).
    """
    y, t, win, k0, k1 = _fit_window(signal, first, last, lo_frame, hi_frame)
    s = signal.shutter
    lit_len = float(k1 - k0 + 1)
    on_lo, on_hi = k0 - 1.0, k0 + 1.0
    coarse, fine_on, fine_len = (0.1, 0.02, 0.05) if quick else (0.05, cfg.search_step, 0.01)
    if pulse_frames is not None:
        lengths = np.array([float(pulse_frames)])
    else:
        lengths = np.arange(max(0.2, lit_len - 1.6), lit_len + 1.6, coarse)
    ons = np.arange(on_lo, on_hi, coarse)
    sse, _, _ = _grid(y, t, win, s, ons, lengths)
    i, j = np.unravel_index(int(np.argmin(sse)), sse.shape)
    # Fine search round the coarse optimum.
    ons_f = np.arange(ons[i] - 0.1, ons[i] + 0.1, fine_on)
    lengths_f = lengths if pulse_frames is not None else np.arange(lengths[j] - 0.1, lengths[j] + 0.1, fine_len)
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
    off = signal.band_offset
    if pulse_frames is not None and s < 1.0 and hi - lo > 0.1 and np.ptp(off) < 1e-9:
        # Both edges fell between exposures: the onset may lie anywhere the two gaps allow. The fit's
        # interval stops a noise margin short of the gaps' ends (more so in a lossy video), so it is widened
        # to the gaps themselves: the truth is inside what is stated.
        gap_on = _gap(0.5 * (lo + hi), s, float(off[0]))
        gap_end = _gap(0.5 * (lo + hi) + float(pulse_frames), s, float(off[0]))
        if gap_on is not None and gap_end is not None:
            a, b = max(gap_on[0], gap_end[0] - pulse_frames), min(gap_on[1], gap_end[1] - pulse_frames)
            if a < b:
                lo, hi = min(lo, a), max(hi, b)
    elif pulse_frames is not None and s < 1.0 and np.ptp(off) < 1e-9:
        lo, hi = _widen_at_exposure_ends(lo, hi, float(pulse_frames), s, float(off[0]))
    onset = (lo + hi) / 2.0
    # The length that best fits at the chosen onset.
    near = int(np.argmin(np.abs(ons_f - onset)))
    length = float(lengths_f[best_len[near]])
    return Pulse(onset=onset, end=onset + length, onset_uncertainty=(hi - lo) / 2.0 + fine_on / 2.0,
                 amplitude=float(amp_f[near, best_len[near]]), residual=float(res_f[near, best_len[near]]),
                 first_frame=int(k0), last_frame=int(k1), worst_frame=_worst_frame(y, t, win, s, onset, length))


def _worst_frame(y: np.ndarray, t: np.ndarray, win: np.ndarray, shutter: float, onset: float, length: float) -> float:
    """(M, B) samples and one pulse -> the largest misfit of one frame, bands averaged, grey levels."""
    ov = overlap_fraction(onset, length, win, shutter)  # (M, B)
    resid = np.empty_like(y)
    for b in range(y.shape[1]):
        X = np.stack([np.ones(len(y)), t[:, b], ov[:, b]], axis=1)
        coef = np.linalg.lstsq(X, y[:, b], rcond=None)[0]
        resid[:, b] = y[:, b] - X @ coef
    return float(np.abs(resid.mean(axis=1)).max())


# An edge placed within this fraction of the shutter of an exposure's end lit that frame by so little that a
# lossy codec's error (or noise) could have made it: it may as well lie in the dark gap beyond. Seen on the
# example preset (MJPG, 0.35 shutter): onsets fitted 0.002-0.003 frames inside an exposure with a stated
# uncertainty of 0.002 frames were 0.07-0.11 frames early, the true edge in the gap.
_NEAR_GAP_FRACTION = 0.05


def _widen_at_exposure_ends(lo: float, hi: float, pulse_frames: float, shutter: float, offset: float
                            ) -> tuple[float, float]:
    """A narrow onset interval ``[lo, hi]`` -> the same, or widened where an edge sits at an exposure's end.

    Each edge (the onset, and the end ``onset + pulse_frames``) allows the onsets ``[lo, hi]``, joined with the
    dark gap beside it when it lies within ``_NEAR_GAP_FRACTION`` of the shutter of that gap; the onset lies in
    what both edges allow (an edge well inside an exposure keeps pinning it to ``[lo, hi]``).
    """
    near = _NEAR_GAP_FRACTION * shutter
    allowed = []
    for d in (0.0, pulse_frames):
        a, b = lo, hi
        for x in (lo + d - near, hi + d + near):
            g = _gap(x, shutter, offset)
            if g is not None:
                a, b = min(a, g[0] - d), max(b, g[1] - d)
        allowed.append((a, b))
    a, b = max(allowed[0][0], allowed[1][0]), min(allowed[0][1], allowed[1][1])
    return (a, b) if a <= lo and b >= hi else (lo, hi)


def _gap(x: float, shutter: float, offset: float) -> tuple[float, float] | None:
    """The dark time between two exposures (frame k exposed over ``[k + 0.5 - s/2, k + 0.5 + s/2) + offset``)
    that holds ``x`` -> its ``(start, end)``, or None when ``x`` falls inside an exposure."""
    start = np.floor(x - (0.5 + shutter / 2.0 + offset)) + 0.5 + shutter / 2.0 + offset
    end = start + 1.0 - shutter
    return (float(start), float(end)) if start <= x <= end else None


def _fit_window(signal: StreamSignal, first: int, last: int, lo_frame: int | None, hi_frame: int | None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
    """The frames a pulse is fitted on -> (M, B) values, (M, B) time from the pulse's middle, (M, B) exposure
    starts, and the first and last lit sensor frames."""
    sf = signal.sensor_frame
    k0, k1 = int(sf[first]), int(sf[last])
    lo = k0 - 6 if lo_frame is None else max(k0 - 6, min(lo_frame, k0 - 1))
    hi = k1 + 6 if hi_frame is None else min(k1 + 6, max(hi_frame, k1 + 1))
    # Frames round the pulse: its edges and a few more for the baseline line.
    sel = np.flatnonzero((sf >= lo) & (sf <= hi))
    k = sf[sel].astype(np.float64)
    y = signal.values[sel]  # (M, B)
    win = (k[:, None] + 0.5 - signal.shutter / 2.0) + signal.band_offset[None, :]  # (M, B) exposure starts
    t = np.broadcast_to((k - (k0 + k1) / 2.0)[:, None], y.shape)
    return y, t, win, k0, k1


def length_profile(signal: StreamSignal, detection: PulseDetection, i: int, lengths_frames: np.ndarray,
                   onset_span: float = 1.2, onset_step: float = 0.02) -> tuple[np.ndarray, float]:
    """Pulse ``i``'s misfit against its length: (L,) lengths in frames -> (L,) best SSE over onsets, and the
    SSE's noise variance per sample (the pulse's best fit's SSE over its degrees of freedom, at least the
    band's noise)."""
    first, last, lo, hi = detection.windows[i]
    y, t, win, _, _ = _fit_window(signal, first, last, lo, hi)
    centre = detection.pulses[i].onset
    ons = np.arange(centre - onset_span, centre + onset_span + 1e-9, onset_step)
    # Chunks over the lengths keep the (onsets, lengths, frames, bands) arrays to a few million numbers.
    chunk = max(1, int(2e6 // max(1, len(ons) * y.size)))
    prof = np.concatenate([_grid(y, t, win, signal.shutter, ons, lengths_frames[j:j + chunk])[0].min(axis=0)
                           for j in range(0, len(lengths_frames), chunk)])
    # The noise: the fit's own misfit, but never less than the band's noise about its baseline (a model that
    # fits a few frames exactly, as a short shutter allows, would otherwise make any other length "impossible").
    # The best fit is the pulse's own (its length free), whatever lengths are asked about here.
    own_sse = detection.pulses[i].residual ** 2 * y.size
    sigma2 = max(min(own_sse, float(prof.min())) / max(y.size - 4, 1), detection.band_noise ** 2, 0.25)
    return prof, sigma2


def light_pulses(length_s: np.ndarray, fps: np.ndarray, amplitude: np.ndarray, prefer_s: float | None = None,
                 rel: float = 0.25) -> np.ndarray:
    """(P,) pulse lengths (s), their streams' frame rates, heights -> (P,) bool: the pulses of the light.

    The light's pulses share one length: the largest group within ``max(rel * length, 1 frame)`` of one
    another is taken (ties: the one nearer ``prefer_s``, then the brighter). A bump of another length (a
    person passing, a reflection) is left out; it is not the light.
    """
    best: tuple[float, float, float] | None = None
    chosen = np.zeros(len(length_s), dtype=bool)
    for centre in length_s:
        members = np.abs(length_s - centre) <= np.maximum(rel * centre, 1.0 / fps)
        centre = float(np.median(length_s[members]))
        members = np.abs(length_s - centre) <= np.maximum(rel * centre, 1.0 / fps)
        key = (float(members.sum()), -abs(centre - prefer_s) if prefer_s is not None else 0.0,
               float(amplitude[members].sum()))
        if best is None or key > best:
            best, chosen = key, members
    return chosen


@dataclass(frozen=True)
class PulseLength:
    """The pulse length measured from the data: all pulses of one light share it.

    Attributes:
        pulse_s: the length that fits all pulses of both streams best, seconds.
        uncertainty_s: half-width of the interval of lengths that fit about as well.
        per_pulse: (stream, pulse number from 1, its own best length s, its half-width s) for every pulse of
            the light.
        outliers: indices into ``per_pulse`` of pulses whose own length is not ``pulse_s``.
        strays: (stream, first, last sensor frame, own length s) of bumps fitted as pulses but of another length
            than the light's (not the light).
        misfit_at_prefer: the summed misfit at the preferred (given) length over the least, in units of each
            pulse's noise (about 9 or less: the data cannot tell them apart).
    """

    pulse_s: float
    uncertainty_s: float
    per_pulse: tuple[tuple[str, int, float, float], ...]
    outliers: tuple[int, ...]
    strays: tuple[tuple[str, int, int, float], ...] = ()
    misfit_at_prefer: float | None = None  # how much worse the preferred (given) length fits, in noise units

    def describe(self, i: int) -> str:
        name, k, length, unc = self.per_pulse[i]
        return f"{name} pulse {k} lasts {length:.3f} s (±{unc:.3f})"


CLEAR_MISFIT = 100.0
"""Misfit, in units of a pulse's own noise, by which the data clearly exclude a length (lossy codecs: not 9)."""


def _intervals(grid_s: np.ndarray, profs: list[np.ndarray], own: np.ndarray, within: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """Per pulse, the lengths whose misfit is within ``within`` noise units of its best (and its own length):
    (K,) lo, (K,) hi seconds."""
    lo = np.array([min(float(grid_s[p <= p.min() + within].min()), o) for p, o in zip(profs, own, strict=True)])
    hi = np.array([max(float(grid_s[p <= p.min() + within].max()), o) for p, o in zip(profs, own, strict=True)])
    return lo, hi


def measure_length(streams: list[tuple[str, StreamSignal, PulseDetection]], *, rel_tol: float = 0.05,
                   frame_tol: float = 0.3, prefer_s: float | None = None) -> PulseLength | None:
    """Pulses fitted each with its own length (``detect_pulses(..., pulse_frames=None)``) -> their common length.

    Each pulse's misfit against the length (in seconds; both cameras see the same light) gives the interval
    of lengths that fit it (wide where its edges fall between exposures, or where a pulse under two frames
    lights no frame fully and length trades off against height). The light's pulses are the largest group
    whose intervals, widened by ``max(25 %, 1 frame)``, share a length; the others are strays (bumps of
    another length: not the light). Over the group the misfits are summed, each in units of its own noise,
    and the length with the least is taken; a pulse whose interval misses it by more than
    ``max(rel_tol * length, frame_tol frames)`` does not agree. None when no stream has a pulse.
    """
    items = [(name, sig, det, i) for name, sig, det in streams for i in range(len(det.pulses))]
    if not items:
        return None
    own = np.array([(det.pulses[i].end - det.pulses[i].onset) / sig.fps for _, sig, det, i in items])
    fps = np.array([sig.fps for _, sig, _, _ in items])
    amp = np.array([det.pulses[i].amplitude for _, _, det, i in items])
    fastest = float(fps.max())

    def profiles(grid_s: np.ndarray, which: list[int]) -> list[np.ndarray]:
        out = []
        for j in which:
            _, sig, det, i = items[j]
            prof, sigma2 = length_profile(sig, det, i, grid_s * sig.fps)
            out.append(prof / sigma2)
        return out

    coarse = np.arange(max(0.2 / fastest, float(own.min()) - 1.0 / fastest), float(own.max()) + 1.0 / fastest + 1e-9,
                       0.05 / fastest)
    profs = profiles(coarse, list(range(len(items))))
    lo, hi = _intervals(coarse, profs, own, 9.0)
    # Whether a pulse disagrees is judged on the lengths it clearly excludes: 100 noise units, as for a given
    # length (fit.py), since a lossy codec's errors are not independent. Under a short shutter a pulse of under two
    # frames that lit one exposure excludes little, yet its 9-unit interval can be a few ms wide.
    lo_clear, hi_clear = _intervals(coarse, profs, own, CLEAR_MISFIT)
    # The light: the most pulses whose intervals (widened) hold one length; ties: nearer the given length, brighter.
    best_key: tuple[float, float, float] | None = None
    members = np.zeros(len(items), dtype=bool)
    for c in np.unique(np.concatenate([own, lo, hi])):
        tol = np.maximum(0.25 * c, 1.0 / fps)
        inside = (lo - tol <= c) & (c <= hi + tol)
        key = (float(inside.sum()), -abs(c - prefer_s) if prefer_s is not None else 0.0, float(amp[inside].sum()))
        if best_key is None or key > best_key:
            best_key, members = key, inside
    strays = tuple((items[j][0], items[j][2].pulses[items[j][3]].first_frame,
                    items[j][2].pulses[items[j][3]].last_frame, float(own[j])) for j in np.flatnonzero(~members))
    idx = [int(j) for j in np.flatnonzero(members)]
    tot = np.sum([profs[j] for j in idx], axis=0)
    best = float(coarse[int(np.argmin(tot))])
    fine = np.arange(best - 0.1 / fastest, best + 0.1 / fastest + 1e-9, 0.005 / fastest)
    fine = fine[fine > 0]
    tot_f = np.sum(profiles(fine, idx), axis=0)
    pulse_s = float(fine[int(np.argmin(tot_f))])
    ok = fine[tot_f <= tot_f.min() + 9.0]
    unc = max(float(ok.max() - ok.min()) / 2.0, 0.0025 / fastest)
    if unc >= 0.09 / fastest:  # the fine window is too narrow for a flat profile (edges between exposures)
        ok = coarse[tot <= tot.min() + 9.0]
        unc = float(ok.max() - ok.min()) / 2.0
    per_pulse, outliers = [], []
    for k, j in enumerate(idx):
        name, _, _, i = items[j]
        per_pulse.append((name, i + 1, float(own[j]), max(float(hi[j] - lo[j]) / 2.0, 0.025 / fastest)))
        tight = max(rel_tol * pulse_s, frame_tol / fps[j]) + unc
        if not lo_clear[j] - tight <= pulse_s <= hi_clear[j] + tight:
            outliers.append(k)
    at_prefer = None
    if prefer_s is not None and prefer_s > 0:
        at_prefer = max(0.0, float(np.sum(profiles(np.array([prefer_s]), idx))) - float(tot_f.min()))
    return PulseLength(pulse_s, unc, tuple(per_pulse), tuple(outliers), strays, at_prefer)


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
    sy, sty, syy = y.sum(0), (t * y).sum(0), (y * y).sum(0)
    so = ov.sum(2)
    sto, soy = np.einsum("olmb,mb->olb", ov, t), np.einsum("olmb,mb->olb", ov, y)
    soo = np.einsum("olmb,olmb->olb", ov, ov)
    A = np.empty((*so.shape, 3, 3))
    A[..., 0, 0], A[..., 0, 1], A[..., 0, 2] = m, st, so
    A[..., 1, 0], A[..., 1, 1], A[..., 1, 2] = st, stt, sto
    A[..., 2, 0], A[..., 2, 1], A[..., 2, 2] = so, sto, soo
    rhs = np.stack([np.broadcast_to(sy, so.shape), np.broadcast_to(sty, so.shape), soy], axis=-1)
    singular = np.abs(np.linalg.det(A)) < 1e-9
    A[singular] = np.eye(3)
    coef = np.linalg.solve(A, rhs[..., None])[..., 0]  # (O, L, B, 3)
    # Each fit's squared residual from the sums alone, |y|^2 - 2 c.rhs + c'Ac (exact for the coefficients found,
    # to rounding of |y|^2's size: ~1e-10 grey levels^2), rather than from an (O, L, M, B) prediction: a third of
    # the sync's time, all of it in the serial tail of `rig process` (benchmarks/README.md, issue 18).
    Ac = np.einsum("...ij,...j->...i", A, coef)
    sse_band = np.maximum(syy - 2.0 * np.einsum("...i,...i->...", coef, rhs) + np.einsum("...i,...i->...", coef, Ac),
                          0.0)
    sse_band[singular] = np.inf
    sse = sse_band.sum(-1)
    return sse, coef[..., 2].mean(-1), np.sqrt(sse / y.size)


__all__ = [
    "CLEAR_MISFIT",
    "Pulse",
    "PulseConfig",
    "PulseDetection",
    "PulseLength",
    "StreamSignal",
    "detect_pulses",
    "fit_pulse",
    "length_profile",
    "measure_length",
    "overlap_fraction",
]

