"""Cardiac motion of the phantom: a heartbeat schedule and a beating deformation field.

The vessels (drawn on the heart's surface, as coronary arteries are) and the tissue over
the heart beat on top of breathing; the scene away from the heart breathes only. The
cardiac field of frame t, from the reference (an end-diastolic frame: an R wave falls on
it), is

    C_t(p) = w(p) [c(t) (k_r (o - p) + u a) + r(t) k_t R90 (p - o)]

with ``w`` the heart's weight (1 over the vessel tree's convex hull, falling smoothly to 0
outside it), ``o`` the centre of contraction, ``a`` the heart's long axis
(base -> apex), ``c(t)`` the contraction and ``r(t)`` the twist waveform of the beat
(0 at end-diastole, about 1 at end-systole): a radial contraction toward a centre that
itself moves along the long axis, plus a twist about it. Each beat has its own R-R
interval and depth (beat-to-beat variability); its waveform is asymmetric as a real
heart's: ejection right after the R wave (isovolumic contraction, then a fast systole
whose length follows Bazett's square root of the R-R interval), then rapid filling, a
slow diastasis and the atrial kick; the twist unwinds early in diastole.

The frame's total forward field is the composition of the beat and the breathing,
``D_t(p) = C_t(p) + B_t(p + C_t(p))``: a point of the reference moves with the heart, and the
beating heart moves with the breathing (``B_t`` sampled bilinearly, as the renderer
samples every field). Where ``w = 0`` it is exactly ``B_t``.

References
----------
Shechter et al., "Three-dimensional motion tracking of coronary arteries in biplane
cineangiograms", IEEE TMI 22 (2003) 493-503 (coronary motion of 5-15 mm over the cycle,
fast systole, slow diastole); Bazett, Heart 7 (1920) 353-370 (systole ~ sqrt(R-R)).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mrc.phantom._motion import _pixel_grid

__all__ = ["RR_SD", "HeartGeometry", "Heartbeat", "cardiac_field", "compose_fields",
           "heart_geometry", "make_heartbeat", "r_wave_frames"]

RR_SD = 0.03
"""Beat-to-beat standard deviation of the R-R interval, relative (clipped at 2.5 SD): a
resting patient's short-term variability."""
_GAIN_SD = 0.03       # beat-to-beat standard deviation of the contraction depth, relative
_CLIP_SD = 2.5
_ONSET_S = 0.05       # isovolumic contraction: R wave to the start of ejection, seconds
_SYSTOLE_S = 0.33     # R wave to end-systole at R-R = 1 s, scaled by sqrt(R-R) (Bazett)
_FILL_SHARE = 0.85    # share of the contraction undone by rapid filling (the rest: atrial kick)


def _ramp(x: np.ndarray) -> np.ndarray:
    """0 -> 1 cosine ramp over ``x`` in [0, 1] (flat outside): C1-smooth waveforms."""
    return 0.5 - 0.5 * np.cos(np.pi * np.clip(x, 0.0, 1.0))


@dataclass(frozen=True)
class Heartbeat:
    """A heartbeat schedule: R waves with their own R-R intervals and beat depths.

    Attributes
    ----------
    r_times : ndarray, shape (K + 1,), float64
        Time of each R wave, seconds; beat k spans ``[r_times[k], r_times[k + 1])``.
    gains : ndarray, shape (K,), float64
        Depth of each beat's contraction (1 = the nominal amplitude).
    """

    r_times: np.ndarray
    gains: np.ndarray

    def phase(self, times: np.ndarray) -> np.ndarray:
        """Cardiac phase at ``times`` (seconds), in [0, 1): 0 at an R wave.

        Parameters
        ----------
        times : ndarray, shape (T,)
            Inside ``[r_times[0], r_times[-1])``.

        Returns
        -------
        ndarray, shape (T,), float64
        """
        times = np.asarray(times, dtype=np.float64)
        k = self._beat(times)
        rr = self.r_times[k + 1] - self.r_times[k]
        return np.clip((times - self.r_times[k]) / rr, 0.0, np.nextafter(1.0, 0.0))

    def _beat(self, times: np.ndarray) -> np.ndarray:
        return np.clip(np.searchsorted(self.r_times, times, side="right") - 1,
                       0, len(self.gains) - 1)

    def evaluate(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Contraction and twist waveforms at ``times`` (seconds).

        Parameters
        ----------
        times : ndarray, shape (T,)
            Inside ``[r_times[0], r_times[-1])``.

        Returns
        -------
        contraction, twist : ndarray, shape (T,), float64
            0 at each R wave (end-diastole), the beat's gain at end-systole. Contraction
            starts ``0.05 s`` after the R wave (isovolumic contraction) and peaks at
            end-systole, ``0.33 sqrt(RR)`` s after it (at most 0.6 of the beat); it then
            relaxes: 85 % over the first 55 % of diastole (rapid filling), a plateau
            (diastasis), the last 15 % over its last 20 % (atrial kick). The twist rises
            with the contraction and unwinds over the first 35 % of diastole.
        """
        times = np.asarray(times, dtype=np.float64)
        k = self._beat(times)
        rr = self.r_times[k + 1] - self.r_times[k]
        tau = times - self.r_times[k]
        t_es = np.minimum(_SYSTOLE_S * np.sqrt(rr), 0.6 * rr)
        t_on = np.minimum(_ONSET_S, 0.3 * t_es)
        rise = _ramp((tau - t_on) / (t_es - t_on))
        u = (tau - t_es) / (rr - t_es)
        relax = 1.0 - _FILL_SHARE * _ramp(u / 0.55) - (1.0 - _FILL_SHARE) * _ramp((u - 0.8) / 0.2)
        untwist = 1.0 - _ramp(u / 0.35)
        systole = tau < t_es
        gain = self.gains[k]
        return (gain * np.where(systole, rise, relax), gain * np.where(systole, rise, untwist))


def make_heartbeat(rng: np.random.Generator, *, heart_rate_bpm: float, t_start: float,
                   t_end: float, t_anchor: float) -> Heartbeat:
    """Draw a heartbeat schedule with an R wave exactly at ``t_anchor``.

    Parameters
    ----------
    rng : numpy.random.Generator
        The only source of randomness.
    heart_rate_bpm : float
        Mean heart rate; the R-R intervals are ``60 / heart_rate_bpm`` seconds times
        ``1 + 0.03 N(0, 1)`` (clipped at 2.5 SD), the beat depths ``1 + 0.03 N(0, 1)``.
    t_start, t_end : float
        Time span (seconds) the schedule must cover.
    t_anchor : float
        An R wave falls exactly here: the reference frame (end-diastole).

    Returns
    -------
    Heartbeat

    Examples
    --------
    >>> hb = make_heartbeat(np.random.default_rng(0), heart_rate_bpm=60.0, t_start=0.0,
    ...                     t_end=5.0, t_anchor=1.0)
    >>> bool(np.any(hb.r_times == 1.0)), bool(np.all(np.abs(np.diff(hb.r_times) - 1) < 0.08))
    (True, True)
    """
    rr0 = 60.0 / float(heart_rate_bpm)

    def rr() -> float:
        return rr0 * (1.0 + RR_SD * float(np.clip(rng.standard_normal(), -_CLIP_SD, _CLIP_SD)))

    starts = [float(t_anchor)]
    while starts[0] > t_start:
        starts.insert(0, starts[0] - rr())
    while starts[-1] <= t_end:
        starts.append(starts[-1] + rr())
    gains = 1.0 + _GAIN_SD * np.clip(rng.standard_normal(len(starts) - 1), -_CLIP_SD, _CLIP_SD)
    return Heartbeat(np.array(starts), gains)


def r_wave_frames(heartbeat: Heartbeat, frame_time_s: float, n_frames: int) -> tuple[int, ...]:
    """0-based frames where an R wave falls, rounded to the nearest frame.

    Frame i is acquired at ``i * frame_time_s``; an R wave at time r falls on frame
    ``floor(r / frame_time_s + 0.5)`` if that lies in ``0 .. n_frames - 1``.

    Returns
    -------
    tuple of int
        Increasing.
    """
    idx = np.floor(heartbeat.r_times / frame_time_s + 0.5).astype(np.int64)
    return tuple(int(i) for i in np.unique(idx[(idx >= 0) & (idx < n_frames)]))


@dataclass(frozen=True)
class HeartGeometry:
    """Where the heart is on the canvas and how it deforms per unit of each waveform.

    Attributes
    ----------
    weight : ndarray, shape (Hp, Wp), float32
        Share of the cardiac motion each canvas point follows: 1 over the vessel tree's
        convex hull (the heart, whose surface the vessels lie on), falling to 0 with the
        distance to it over a cosine fall-off at least ``4 *`` the amplitude wide (so that
        the field stays invertible), 0 beyond.
    contraction : ndarray, shape (Hp, Wp, 2), float32
        ``w (k_r (o - p) + u a)``: displacement ``(dx, dy)`` in pixels at a contraction of 1.
    twist : ndarray, shape (Hp, Wp, 2), float32
        ``w k_t R90 (p - o)``: displacement in pixels at a twist of 1.
    centre : ndarray, shape (2,), float64
        Centre of contraction ``o``, canvas ``(x, y)``.
    axis : ndarray, shape (2,), float64
        Unit long axis ``a`` of the heart (base -> apex), ``(x, y)``.
    """

    weight: np.ndarray
    contraction: np.ndarray
    twist: np.ndarray
    centre: np.ndarray
    axis: np.ndarray


def heart_geometry(rng: np.random.Generator, vessels: np.ndarray, *, amplitude_px: float,
                   min_falloff_px: float) -> HeartGeometry:
    """The heart around a vessel tree and its deformation modes.

    Parameters
    ----------
    rng : numpy.random.Generator
        Draws the centre's offset, the long axis, the twist's sense and the shares of
        contraction, translation and twist.
    vessels : ndarray, shape (Hp, Wp), bool
        The vessel tree at the reference, on the canvas (the heart is fitted around it).
    amplitude_px : float
        Largest displacement of a vessel pixel at a contraction and twist of 1 (end-systole
        of a beat of nominal depth), pixels; the modes are scaled to give exactly this.
    min_falloff_px : float
        Width of the weight's fall-off outside the convex hull, pixels (at least).

    Returns
    -------
    HeartGeometry

    Notes
    -----
    Convention: points are (x, y) in canvas pixels, origin at the top-left pixel centre;
    displacements go reference -> frame.
    """
    hp, wp = vessels.shape
    vy, vx = np.nonzero(vessels)
    pts = np.stack([vx, vy], axis=1).astype(np.float64)
    mean = pts.mean(axis=0)
    evals, evecs = np.linalg.eigh(np.cov(pts, rowvar=False))
    sig = np.sqrt(np.maximum(evals, 1.0))
    # Centre of contraction near the tree's centre; heart axis from the base (up, image
    # centre) toward the apex (down, to the image right), 20-60 degrees below horizontal.
    centre = mean + evecs @ (rng.uniform(-0.1, 0.1, size=2) * sig)
    angle = np.deg2rad(rng.uniform(20.0, 60.0))
    axis = np.array([np.cos(angle), np.sin(angle)])
    share_c = rng.uniform(0.35, 0.5)
    share_t = rng.uniform(0.1, 0.2)
    sense = float(rng.choice([-1.0, 1.0]))

    # The heart's silhouette: the tree's convex hull (the arteries lie on the heart's
    # surface), then a cosine fall-off with the distance to it.
    hull = cv2.convexHull(np.stack([vx, vy], axis=1).astype(np.int32))
    inside = np.zeros((hp, wp), np.uint8)
    cv2.fillConvexPoly(inside, hull, 1)
    dist = cv2.distanceTransform(1 - inside, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    falloff = max(float(min_falloff_px), 4.0 * float(amplitude_px))
    weight = 1.0 - _ramp(dist.astype(np.float64) / falloff)

    ys, xs = np.mgrid[0:hp, 0:wp].astype(np.float64)
    dx, dy = xs - centre[0], ys - centre[1]
    r_max = float(np.hypot(dx[vy, vx], dy[vy, vx]).max())
    contraction = np.stack([-share_c / r_max * dx + (1.0 - share_c - share_t) * axis[0],
                            -share_c / r_max * dy + (1.0 - share_c - share_t) * axis[1]],
                           axis=-1) * weight[..., None]
    twist = sense * share_t / r_max * np.stack([-dy, dx], axis=-1) * weight[..., None]
    peak = float(np.linalg.norm((contraction + twist)[vy, vx], axis=-1).max())
    gain = float(amplitude_px) / peak
    return HeartGeometry(weight=weight.astype(np.float32),
                         contraction=(gain * contraction).astype(np.float32),
                         twist=(gain * twist).astype(np.float32), centre=centre, axis=axis)


def cardiac_field(geometry: HeartGeometry, contraction: float, twist: float) -> np.ndarray:
    """The cardiac displacement ``C_t`` at given waveform values, (Hp, Wp, 2) float32."""
    return (np.float32(contraction) * geometry.contraction
            + np.float32(twist) * geometry.twist)


def compose_fields(cardiac: np.ndarray, breathing: np.ndarray) -> np.ndarray:
    """The beat, then the breathing: ``D(p) = C(p) + B(p + C(p))``.

    Parameters
    ----------
    cardiac, breathing : ndarray, shape (Hp, Wp, 2), float32
        Forward displacements ``(dx, dy)`` stored at the source pixel ``[row, col]``.

    Returns
    -------
    ndarray, shape (Hp, Wp, 2), float32
        ``B`` sampled bilinearly (edge replicated) at ``p + C(p)``; exactly ``B`` where
        ``C = 0``.

    Notes
    -----
    Convention: points are (x, y) in canvas pixels, origin at the top-left pixel centre.
    """
    hp, wp = cardiac.shape[:2]
    at = _pixel_grid(hp, wp, 0.0) + cardiac
    moved = cv2.remap(breathing, at, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return cardiac + moved
