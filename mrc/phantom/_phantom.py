"""The phantom generator: layers in reference space, warped by known respiratory (and
cardiac) motion."""

from __future__ import annotations

import dataclasses
import importlib.resources
import io
import numbers
from dataclasses import dataclass

import cv2
import numpy as np

from mrc.errors import InputError
from mrc.phantom._anatomy import (
    Diaphragm,
    VesselTree,
    render_ribs,
    render_static,
    render_tissue,
    render_tree,
    render_tree_profile,
    smooth_noise,
    synthetic_tree,
    tree_from_graph,
)
from mrc.phantom._background import Background, prepare_background
from mrc.phantom._cardiac import (
    Heartbeat,
    HeartGeometry,
    cardiac_field,
    compose_fields,
    heart_geometry,
    make_heartbeat,
    r_wave_frames,
)
from mrc.phantom._motion import BreathingPattern, invert_displacement, make_breathing

__all__ = ["Phantom", "make_phantom"]

FRAME_TIME_MS = 1000.0 / 7.5
"""Pulsed fluoroscopy at 7.5 frames/s (a common abdominal rate; 3-5 s breaths span 22-38
frames, as the ~20-25-frame breaths of the Ambrosini TACE run)."""

_DETECTOR_PIXEL_MM = 0.25355859375  # Ambrosini case, 1024 x 1024 detector
_SYNTHETIC_PIXEL_MM_512 = 0.35
_I0 = 380.0          # unattenuated intensity (grey levels before the log-free display)
_I_COLLIMATOR = 9.0  # mean grey level behind the collimator leaves
_QUANTUM = 0.05      # variance / intensity of the Poisson-like noise (grey levels)
_VESSEL_MU = 0.5     # attenuation of a fully opacified 4.5 px (512-scale) vessel
_CATHETER_MU = 0.55
# Real-background mode, tuned so that the phantom's vessel contrast matches the real
# right-coronary run of the shared data (benchmarks/bench_phantom_realism.py): a contrasted
# lumen darkens the display by exp(-mu * chord), chord in pixels at 512 (halved per pixel
# at 1024); the real display is close to linear in transmitted intensity there (the artery
# keeps 65 % of the grey level around it whatever that level).
_BG_VESSEL_MU = 0.048
_BG_CATHETER_RADIUS_MM = 0.83   # 5 F
_BG_CATHETER_MU_AXIS = 0.26     # attenuation on the catheter axis (the real one keeps 77 %)
_BG_PSF_PX = 0.7                # focal spot + detector blur of the vessels, 512 px
_DATA_FILE = "liver_tace_dataset1.npz"
_TIP_NODE = 294      # m_FusionTipVesselId of the Ambrosini case: the catheter tip node


@dataclass(frozen=True)
class Phantom:
    """A synthetic fluoroscopy run with its exact ground truth.

    Attributes
    ----------
    frames : ndarray, shape (T, H, W), uint8
        The images (MONOCHROME2: attenuating structures dark).
    contrast : ndarray, shape (T,), bool
        Frame shows contrast agent; the first ``n_contrast`` frames.
    contrast_frames : tuple of int
        ``0 .. n_contrast - 1``.
    reference : int
        Contrasted frame at peak opacification, at end-expiration.
    reference_mask : ndarray, shape (H, W), bool
        Vessel mask of the reference frame (``true_masks[reference]``).
    true_masks : ndarray, shape (T, H, W), bool
        Vessel mask in every frame (contrasted or not), same renderer as the reference.
    true_displacement : ndarray, shape (T, H, W, 2), float32
        Forward displacement reference -> frame t of the soft tissue and vessels, ``(dx,
        dy)`` stored at reference pixel ``[row, col]``: reference point ``(x, y)`` lies at
        ``(x, y) + true_displacement[t, y, x]`` in frame t. Zero at ``reference``.
    pixel_spacing_mm : float
        Detector pixel spacing (0.35 mm at 512 synthetic, 0.507 mm at 512 realistic;
        halved at 1024).
    frame_time_ms : float
        133.3 ms (7.5 frames/s).
    fov_mask : ndarray, shape (H, W), bool
        Exposed region inside the circular collimator (on a real background: its exposed
        region, ``detect_field_of_view`` of the background or'ed with ``background_fov``).
    respiratory_state : ndarray, shape (T,), float64
        Breathing signal of the main motion mode: 0 at full expiration, about 1 at a typical
        full inspiration.
    diaphragm_visible : bool
        The right hemidiaphragm dome lies inside the field of view (never on a real
        background, which has its own anatomy).
    seed : int
    realistic : bool
    contrast_level : ndarray, shape (T,), float64
        Vessel opacification, 1 at ``reference``, 0 in live frames.
    static_mask : ndarray, shape (H, W), bool
        Where a structure that does not move dominates (spine, table edge, ruler; on a real
        background everything outside ``background_fov``: collimator, leaves, wedge,
        tube-fixed markers).
    catheter_mask : ndarray, shape (H, W), bool
        The catheter in the reference frame (it moves with the vessels).
    rib_displacement_max_px : float
        Largest rib displacement from the reference (ribs move with their own field; 0 on
        a real background, whose ribs move with the soft tissue).
    real_background : bool
        The frames are drawn on a real X-ray background (``make_phantom(background=...)``).
    heart_rate_bpm : float or None
        Mean heart rate of a beating phantom (``make_phantom(heart_rate_bpm=...)``); None
        when it does not beat.
    r_wave_frames : tuple of int
        0-based frames where an R wave falls (rounded to the nearest frame), increasing;
        ``reference`` is one of them (an end-diastolic reference). Empty when not beating.
    cardiac_phase : ndarray, shape (T,), float64, or None
        Phase of every frame in its R-R interval, in [0, 1): 0 at the R wave (exact, not
        rounded to frames). None when not beating.
    heart_weight : ndarray, shape (H, W), float32, or None
        Share of the cardiac motion the scene follows at each reference pixel: 1 over the
        heart (the vessel tree's convex hull), 0 where the scene breathes only;
        ribs, spine and collimator never beat. None when not beating.
    filling_frames : float
        Frames the contrast takes to fill the tree from the catheter tip to its farthest
        branch (``make_phantom(filling_frames=...)``); 0 when the whole tree fills at once.
    """

    frames: np.ndarray
    contrast: np.ndarray
    contrast_frames: tuple[int, ...]
    reference: int
    reference_mask: np.ndarray
    true_masks: np.ndarray
    true_displacement: np.ndarray
    pixel_spacing_mm: float
    frame_time_ms: float
    fov_mask: np.ndarray
    respiratory_state: np.ndarray
    diaphragm_visible: bool
    seed: int
    realistic: bool
    contrast_level: np.ndarray
    static_mask: np.ndarray
    catheter_mask: np.ndarray
    rib_displacement_max_px: float
    real_background: bool = False
    heart_rate_bpm: float | None = None
    r_wave_frames: tuple[int, ...] = ()
    cardiac_phase: np.ndarray | None = None
    heart_weight: np.ndarray | None = None
    filling_frames: float = 0.0

    @property
    def size(self) -> int:
        """Image side in pixels."""
        return int(self.frames.shape[1])

    @property
    def n_frames(self) -> int:
        """Number of frames ``T``."""
        return int(self.frames.shape[0])

    @property
    def r_wave_pointer(self) -> tuple[int, ...]:
        """R wave frames numbered from 1, as DICOM R Wave Pointer (0028,6040) holds them."""
        return tuple(i + 1 for i in self.r_wave_frames)


def _check_int(name: str, value: object, lo: int, hi: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise InputError(f"make_phantom: {name} must be an int, got {value!r} "
                         f"({type(value).__name__})")
    v = int(value)
    if v < lo or (hi is not None and v > hi):
        expected = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
        raise InputError(f"make_phantom: {name} must be {expected}, got {v}")
    return v


def _validate(seed: object, size: object, realistic: object, n_frames: object,
              n_contrast: object) -> tuple[int, int, bool, int, int]:
    seed_i = _check_int("seed", seed, 0)
    if isinstance(size, bool) or not isinstance(size, numbers.Integral) or size not in (512, 1024):
        raise InputError(f"make_phantom: size must be 512 or 1024, got {size!r}")
    if not isinstance(realistic, bool | np.bool_):
        raise InputError(f"make_phantom: realistic must be a bool, got {realistic!r}")
    n_c = _check_int("n_contrast", n_contrast, 3)
    n_f = _check_int("n_frames", n_frames, 4, 9999)
    if n_c >= n_f:
        raise InputError(f"make_phantom: n_contrast must be < n_frames ({n_f}) so that live "
                         f"frames follow the contrasted ones, got n_contrast={n_c}")
    return seed_i, int(size), bool(realistic), n_f, n_c


def _validate_background(background: object, background_fov: object, size: int
                         ) -> tuple[np.ndarray | None, np.ndarray | None]:
    if background is None:
        if background_fov is not None:
            raise InputError("make_phantom: background_fov needs a background (the real "
                             "before-contrast frames it outlines)")
        return None, None
    if not isinstance(background, np.ndarray):
        raise InputError(f"make_phantom: background must be a numpy array (H, W) or "
                         f"(K, H, W), got {type(background).__name__}")
    if background.dtype.kind not in "uif":
        raise InputError(f"make_phantom: background must hold grey levels (integer or float), "
                         f"got dtype {background.dtype}")
    arr = background[np.newaxis] if background.ndim == 2 else background
    if arr.ndim != 3 or arr.shape[0] == 0:
        raise InputError(f"make_phantom: background must have shape (H, W) or (K, H, W) with "
                         f"K >= 1, got {background.shape}")
    if arr.shape[1:] != (size, size):
        raise InputError(f"make_phantom: background frames are {arr.shape[2]}x{arr.shape[1]} "
                         f"but size={size}; pass size={arr.shape[1]} (512 or 1024) or resize "
                         f"the background to {size}x{size}")
    arr = arr.astype(np.float32)
    if not np.isfinite(arr).all():
        raise InputError("make_phantom: background holds NaN or infinite values")
    lo, hi = float(arr.min()), float(arr.max())
    if lo < 0.0 or hi > 255.0:
        raise InputError(f"make_phantom: background grey levels must lie in [0, 255] (an "
                         f"8-bit display), got [{lo:g}, {hi:g}]; convert with "
                         f"mrc.io.to_display_uint8")
    if hi - lo < 1.0:
        raise InputError("make_phantom: background is constant; pass real X-ray frames")
    fov = None
    if background_fov is not None:
        if (not isinstance(background_fov, np.ndarray) or background_fov.dtype != bool
                or background_fov.shape != arr.shape[1:]):
            shape = getattr(background_fov, "shape", None)
            dtype = getattr(background_fov, "dtype", type(background_fov).__name__)
            raise InputError(f"make_phantom: background_fov must be a bool array of shape "
                             f"{arr.shape[1:]}, got {dtype} {shape}")
        if background_fov.mean() < 0.05:
            raise InputError(f"make_phantom: background_fov covers "
                             f"{100 * background_fov.mean():.1f} % of the image; expected the "
                             f"collimator's opening (at least 5 %)")
        fov = background_fov.copy()
    return arr, fov


def _contrast_curve(rng: np.random.Generator, n_frames: int, n_contrast: int
                    ) -> tuple[np.ndarray, int]:
    """Wash-in, peak, wash-out over the first ``n_contrast`` frames; 0 afterwards."""
    peak = round(0.4 * (n_contrast - 1)) + int(rng.integers(-1, 2))
    peak = int(np.clip(peak, 1, n_contrast - 2))
    t = np.arange(n_frames, dtype=np.float64)
    w_in = max(peak / 1.6, 0.6)
    w_out = max((n_contrast - 1 - peak) / 1.3, 0.6)
    w = np.where(t < peak, w_in, w_out)
    c = 0.35 + 0.65 * np.exp(-(((t - peak) / w) ** 2))
    c[n_contrast:] = 0.0
    c[peak] = 1.0
    return c, peak


def _load_dataset() -> dict[str, np.ndarray]:
    ref = importlib.resources.files("mrc.phantom").joinpath("data", _DATA_FILE)
    with np.load(io.BytesIO(ref.read_bytes())) as z:
        return {k: z[k] for k in z.files}


def _reflect_index(i: np.ndarray, n: int) -> np.ndarray:
    period = 2 * (n - 1)
    i = np.mod(i, period)
    return np.where(i < n, i, period - i)


def _real_breathing(rng: np.random.Generator, centroid_y: np.ndarray, n_frames: int,
                    reference: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Main, lagged and rib signals from the real catheter trajectory (reflected in time)."""
    from scipy.ndimage import gaussian_filter1d

    y = gaussian_filter1d(centroid_y.astype(np.float64), 0.8, mode="nearest")
    sig = (y - y.min()) / max(float(np.ptp(y)), 1e-6)
    n = len(sig)
    ext_idx = np.arange(2 * (n - 1))
    ext = sig[_reflect_index(ext_idx, n)]
    minima = [i for i in range(len(ext))
              if ext[i] <= ext[i - 1] and ext[i] <= ext[(i + 1) % len(ext)] and ext[i] < 0.25]
    m = int(rng.choice(minima))
    offset = m - reference

    def at(frames: np.ndarray) -> np.ndarray:
        period = len(ext)
        f = np.mod(frames, period)
        return np.interp(f, np.arange(period + 1), np.r_[ext, ext[0]])

    t = np.arange(n_frames, dtype=np.float64) + offset
    s1 = at(t)
    s2 = rng.uniform(0.7, 1.0) * at(t - rng.uniform(1.5, 3.0))
    s_rib = rng.uniform(0.8, 1.1) * at(t + rng.uniform(0.5, 1.5))
    return s1, s2, s_rib


def _synthetic_breathing(rng: np.random.Generator, n_frames: int, reference: int, dt: float
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    times = np.arange(n_frames) * dt
    anchor = reference * dt + rng.uniform(-0.1, 0.1)
    pattern = make_breathing(rng, t_start=-3.0, t_end=times[-1] + 3.0, t_anchor=anchor)
    k = len(pattern.depths)
    s1 = pattern.evaluate(times)
    lag = rng.uniform(0.25, 0.5)
    s2 = BreathingPattern(pattern.starts, pattern.depths).evaluate(
        times - lag, gains=pattern.depths * rng.uniform(0.6, 1.4, size=k))
    lead = rng.uniform(0.1, 0.35)
    s_rib = pattern.evaluate(times + lead, gains=pattern.depths * rng.uniform(0.8, 1.2, size=k))
    return s1, s2, s_rib


def _diaphragm_weight(ydia: np.ndarray, ys: np.ndarray, scale: float, height: int) -> np.ndarray:
    """Motion amplitude profile: 1 at the diaphragm, decaying to ~0.45 far from it."""
    length = 0.5 * height
    eps = 10.0 * scale
    d = np.sqrt((ys - ydia) ** 2 + eps ** 2)
    w = 0.3 + 0.7 * np.exp(-d / length)
    return w / (0.3 + 0.7 * np.exp(-eps / length))


@dataclass(frozen=True)
class _Canvas:
    """The frame and the padded canvas the moving layers are drawn on.

    Convention: canvas coordinates are frame coordinates + ``pad``; the collimator circle is
    given in frame coordinates.
    """

    size: int
    scale: float
    pad: int
    fov_center: np.ndarray
    fov_radius: float

    @classmethod
    def of(cls, size: int) -> _Canvas:
        scale = size / 512.0
        return cls(size, scale, round(64 * scale), np.array([size / 2.0 - 0.5, size / 2.0 - 0.5]),
                   0.47 * size)

    @property
    def shape(self) -> tuple[int, int]:
        """``(Hp, Wp)``."""
        return self.size + 2 * self.pad, self.size + 2 * self.pad

    @property
    def crop(self) -> tuple[slice, slice]:
        """The frame inside the canvas."""
        return slice(self.pad, self.pad + self.size), slice(self.pad, self.pad + self.size)


@dataclass(frozen=True)
class _Anatomy:
    """What moves: the diaphragm dome, the vessel tree and the breathing signals.

    ``apex_x``, ``apex_y`` are the canvas positions of the right and left dome apexes,
    ``spine_x`` the frame column of the spine, ``signals`` the main, lagged and rib
    breathing signals (T,), and ``catheter`` (realistic mode only) the real catheter
    centroid trajectory on the canvas and its vertical excursion in pixels.
    """

    pixel_mm: float
    diaphragm: Diaphragm
    apex_x: np.ndarray
    apex_y: np.ndarray
    tree: VesselTree
    spine_x: float
    signals: tuple[np.ndarray, np.ndarray, np.ndarray]
    catheter: tuple[np.ndarray, float] | None = None


@dataclass(frozen=True)
class _Modes:
    """Spatial motion modes on the canvas, (Hp, Wp, 2) float32 pixels per unit of signal."""

    main: np.ndarray
    lagged: np.ndarray
    rib: np.ndarray


@dataclass(frozen=True)
class _Cardiac:
    """The beat of a beating phantom: the heart's modes and the waveforms from the reference.

    ``contraction`` and ``twist`` are (T,) float64, 0 at the reference (an R wave).
    """

    heartbeat: Heartbeat
    geometry: HeartGeometry
    contraction: np.ndarray
    twist: np.ndarray
    tissue_beats: bool = True


@dataclass(frozen=True)
class _Layers:
    """The rendered scene at the reference: what moves and what stays.

    ``moving`` is (Hp, Wp, 4) float32 on the canvas: (tissue or real anatomy, vessel
    attenuation, vessel coverage, catheter attenuation or coverage). Synthetic scenes have
    ``ribs`` (canvas), ``static_mu`` and ``fov_frac`` (frame); real-background scenes have
    ``background``.
    """

    moving: np.ndarray
    fov_mask: np.ndarray
    static_mask: np.ndarray
    catheter_mask: np.ndarray
    ribs: np.ndarray | None = None
    static_mu: np.ndarray | None = None
    fov_frac: np.ndarray | None = None
    background: Background | None = None


def _dome(rng: np.random.Generator, canvas: _Canvas
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Canvas apexes (x, y) of the right and left hemidiaphragm and their curvatures."""
    w = h = canvas.size
    right_apex = np.array([rng.uniform(0.26, 0.34) * w, rng.uniform(0.2, 0.27) * h])
    left_apex = np.array([rng.uniform(0.72, 0.8) * w, right_apex[1] + rng.uniform(0.03, 0.06) * h])
    curvature = rng.uniform(0.8, 1.2, size=2) * 0.0045 / canvas.scale
    apex_x = np.array([right_apex[0], left_apex[0]]) + canvas.pad
    apex_y = np.array([right_apex[1], left_apex[1]]) + canvas.pad
    return apex_x, apex_y, curvature


def _spine_column(rng: np.random.Generator, canvas: _Canvas, root: np.ndarray) -> float:
    """Frame column of the spine, next to the root of the tree."""
    return float(root[0]) - canvas.pad + rng.uniform(0.0, 0.02) * canvas.size


def _realistic_anatomy(rng_anat: np.random.Generator, rng_time: np.random.Generator,
                       canvas: _Canvas, n_frames: int, reference: int) -> _Anatomy:
    """The real hepatic tree and catheter breathing of the Ambrosini case, under the dome."""
    size, scale, pad = canvas.size, canvas.scale, canvas.pad
    apex_x, apex_y, curvature = _dome(rng_anat, canvas)
    data = _load_dataset()
    nodes = data["nodes"].astype(np.float64) * (size / 1024.0) + pad
    radius = data["radius"].astype(np.float64) * (size / 1024.0)
    root_idx = int(data["root"])
    # Keep the whole hepatic tree below the dome (the arteries are in the liver).
    probe = Diaphragm(apex_x, apex_y, curvature, 8.0 * scale)
    lift = float(np.max(probe.y_at(nodes[:, 0]) - nodes[:, 1])) + 15 * scale
    apex_y = apex_y - max(lift, 0.0)
    tree = tree_from_graph(nodes, data["edges"], radius, root_idx, _TIP_NODE, scale)
    signals = _real_breathing(rng_time, data["catheter_centroid"][:, 1], n_frames, reference)
    centroid = data["catheter_centroid"].astype(np.float64) * (size / 1024.0) + pad
    amplitude_px = float(np.ptp(data["catheter_centroid"][:, 1])) * (size / 1024.0)
    return _Anatomy(
        pixel_mm=_DETECTOR_PIXEL_MM * 1024 / size,
        diaphragm=Diaphragm(apex_x, apex_y, curvature, 8.0 * scale),
        apex_x=apex_x, apex_y=apex_y, tree=tree,
        spine_x=_spine_column(rng_anat, canvas, nodes[root_idx]),
        signals=signals, catheter=(centroid, amplitude_px),
    )


def _synthetic_anatomy(rng_anat: np.random.Generator, rng_tree: np.random.Generator,
                       rng_time: np.random.Generator, canvas: _Canvas, n_frames: int,
                       reference: int) -> _Anatomy:
    """A synthetic hepatic tree under a random dome, and a synthetic breathing pattern."""
    w = h = canvas.size
    apex_x, apex_y, curvature = _dome(rng_anat, canvas)
    diaphragm = Diaphragm(apex_x, apex_y, curvature, 8.0 * canvas.scale)
    root = np.array([rng_anat.uniform(0.56, 0.62) * w,
                     rng_anat.uniform(0.72, 0.78) * h]) + canvas.pad
    tree = synthetic_tree(rng_tree, root=root, scale=canvas.scale, diaphragm=diaphragm,
                          fov_center=canvas.fov_center, fov_radius=canvas.fov_radius,
                          pad=canvas.pad)
    signals = _synthetic_breathing(rng_time, n_frames, reference, FRAME_TIME_MS / 1000.0)
    return _Anatomy(
        pixel_mm=_SYNTHETIC_PIXEL_MM_512 * 512 / canvas.size, diaphragm=diaphragm,
        apex_x=apex_x, apex_y=apex_y, tree=tree,
        spine_x=_spine_column(rng_anat, canvas, root), signals=signals,
    )


def _motion_modes(rng: np.random.Generator, canvas: _Canvas, anatomy: _Anatomy) -> _Modes:
    """The main mode (largest at the diaphragm), a smooth lagged mode and the ribs' mode."""
    hp, wp = canvas.shape
    h = w = canvas.size
    pixel_mm = anatomy.pixel_mm
    ys, xs = np.mgrid[0:hp, 0:wp].astype(np.float64)
    ydia_cols = anatomy.diaphragm.y_at(np.arange(wp, dtype=np.float64))[None, :]
    weight = _diaphragm_weight(ydia_cols, ys, canvas.scale, h)
    xc, yc = wp / 2.0, hp / 2.0
    main = np.stack([weight * (0.15 + 0.1 * (ys - yc) / h),
                     weight * (1.0 + 0.15 * (xc - xs) / w)], axis=-1)
    if anatomy.catheter is not None:
        # Scaled so that the catheter moves as much as the real one did.
        centroid, amplitude_px = anatomy.catheter
        cy, cx = np.mean(centroid[:, 1]), np.mean(centroid[:, 0])
        main *= amplitude_px / float(main[round(float(cy)), round(float(cx)), 1])
    else:
        main *= rng.uniform(8.0, 10.5) / pixel_mm
    lagged = np.stack([smooth_noise(rng, (hp, wp), 0.3 * canvas.size) + 1.5 * (xs - xc) / w,
                       smooth_noise(rng, (hp, wp), 0.3 * canvas.size) + 0.8 * (ys - yc) / h],
                      axis=-1)
    inner = lagged[canvas.crop]
    lagged *= rng.uniform(2.5, 4.0) / pixel_mm / float(np.linalg.norm(inner, axis=-1).max())
    rib_axis = np.array([anatomy.spine_x + canvas.pad, anatomy.apex_y.min()])
    theta = 0.3 / w
    rib = np.stack([0.25 - theta * (ys - rib_axis[1]), -1.0 + theta * (xs - rib_axis[0])],
                   axis=-1) * (rng.uniform(2.0, 3.5) / pixel_mm)
    return _Modes(main.astype(np.float32), lagged.astype(np.float32), rib.astype(np.float32))


def _synthetic_layers(rng: np.random.Generator, canvas: _Canvas, anatomy: _Anatomy
                      ) -> _Layers:
    """Rendered tissue, ribs, static structures and collimator around the vessel tree."""
    h = w = canvas.size
    spine_canvas = anatomy.spine_x + canvas.pad
    coverage, thickness, catheter = render_tree(anatomy.tree, canvas.shape, canvas.scale)
    tissue = render_tissue(rng, canvas.shape, canvas.scale, anatomy.diaphragm, spine_canvas)
    ribs = render_ribs(rng, canvas.shape, canvas.scale, spine_canvas,
                       float(anatomy.apex_y.min()) - 40 * canvas.scale)
    static_mu, static_mask = render_static(rng, (h, w), canvas.scale, anatomy.spine_x,
                                           anatomy.pixel_mm)
    moving = np.ascontiguousarray(np.stack([tissue, thickness, coverage, catheter], axis=-1))
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r = np.hypot(xx - canvas.fov_center[0], yy - canvas.fov_center[1])
    return _Layers(
        moving=moving,
        fov_mask=r <= canvas.fov_radius - 1.0,
        static_mask=static_mask,
        catheter_mask=moving[canvas.crop][..., 3] >= 0.5,
        ribs=ribs,
        static_mu=static_mu,
        fov_frac=np.clip(canvas.fov_radius - r + 0.5, 0.0, 1.0).astype(np.float32),
    )


def _background_layers(frames: np.ndarray, fov: np.ndarray | None, canvas: _Canvas,
                       anatomy: _Anatomy) -> _Layers:
    """The real background's anatomy with the vessels and catheter as round tubes."""
    scale = canvas.scale
    coverage = render_tree(anatomy.tree, canvas.shape, scale)[0]
    bg = prepare_background(frames, fov, pad=canvas.pad, scale=scale)
    radius_px = _BG_CATHETER_RADIUS_MM / anatomy.pixel_mm
    chord, cath_chord, cath_cov = render_tree_profile(anatomy.tree, canvas.shape, scale,
                                                      radius_px)
    psf = _BG_PSF_PX * scale
    mu_vessel = cv2.GaussianBlur(chord * np.float32(_BG_VESSEL_MU / scale), (0, 0), psf)
    mu_cath = cv2.GaussianBlur(cath_chord * np.float32(_BG_CATHETER_MU_AXIS / (2.0 * radius_px)),
                               (0, 0), psf)
    return _Layers(
        moving=np.ascontiguousarray(np.stack([bg.anatomy, mu_vessel, coverage, mu_cath],
                                             axis=-1)),
        fov_mask=bg.exposed.copy(),
        static_mask=~bg.fov,
        catheter_mask=cath_cov[canvas.crop] >= 0.5,
        background=bg,
    )


def _diaphragm_visible(canvas: _Canvas, anatomy: _Anatomy, layers: _Layers) -> bool:
    """The right dome's apex lies well inside the collimator (never on a real background)."""
    pad = canvas.pad
    dia_y = float(anatomy.diaphragm.y_at(anatomy.apex_x[:1])[0]) - pad
    return layers.background is None and bool(
        np.hypot(anatomy.apex_x[0] - pad - canvas.fov_center[0], dia_y - canvas.fov_center[1])
        < canvas.fov_radius - 20 * canvas.scale)


def _warp(image: np.ndarray, q: np.ndarray, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    return cv2.remap(image, q, None, interpolation, borderMode=cv2.BORDER_REFLECT_101)


def _expose(layers: _Layers, layer: np.ndarray, ribs: np.ndarray, contrast_level: float,
            rng: np.random.Generator) -> np.ndarray:
    """One synthetic frame's intensity: Beer-Lambert through every layer, collimator, noise."""
    mu = (layer[..., 0] + ribs + layers.static_mu
          + np.float32(_VESSEL_MU * contrast_level) * layer[..., 1]
          + np.float32(_CATHETER_MU) * layer[..., 3])
    intensity = np.float32(_I0) * np.exp(-mu)
    intensity = intensity * layers.fov_frac + np.float32(_I_COLLIMATOR) * (1.0 - layers.fov_frac)
    noise = rng.standard_normal(intensity.shape, dtype=np.float32)
    intensity += np.sqrt(np.float32(_QUANTUM) * intensity) * noise
    return intensity


def _render_frames(canvas: _Canvas, anatomy: _Anatomy, modes: _Modes, layers: _Layers,
                   contrast_level: np.ndarray, reference: int, rng: np.random.Generator,
                   sliding: float = 0.0, cardiac: _Cardiac | None = None,
                   filling: tuple[np.ndarray, float] | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every frame, its vessel mask and its displacement from the reference.

    Each frame's layers are the reference layers pulled back through the inverse of its
    forward field (each inversion warm-started from the previous frame's). With
    ``sliding > 0`` the tissue texture above the diaphragm moves with its own field
    (:func:`_sliding_field`), the vessels, catheter and stored truth with the liver's.
    With ``cardiac`` the forward field is the beat composed with the breathing
    (:func:`mrc.phantom._cardiac.compose_fields`); the ribs keep their own field. With
    ``filling`` (the canvas arrival map of :func:`_arrival_map` and the frames the front
    takes to cross it) each vessel pixel's attenuation is scaled by how far the contrast
    has reached it (:func:`_filled_share`); the masks stay the whole tree.

    Returns
    -------
    frames : ndarray, shape (T, H, W), uint8
    masks : ndarray, shape (T, H, W), bool
    displacement : ndarray, shape (T, H, W, 2), float32
    """
    n_frames, h, w = len(contrast_level), canvas.size, canvas.size
    pad, crop = canvas.pad, canvas.crop
    frames = np.empty((n_frames, h, w), np.uint8)
    masks = np.empty((n_frames, h, w), bool)
    displacement = np.empty((n_frames, h, w, 2), np.float32)
    a1, a2, a_rib = (s - s[reference] for s in anatomy.signals)
    bg, ribs = layers.background, layers.ribs
    q = q_rib = q_tissue = q_breath = None
    above = _above_diaphragm(canvas, anatomy) if sliding > 0 else None
    # The tissue breathes only: the heart moves the vessels and catheter, not the texture.
    still = cardiac is not None and not cardiac.tissue_beats
    for t in range(n_frames):
        if t == reference:
            layer = layers.moving[crop]
            rib_t = ribs[crop] if ribs is not None else None
            displacement[t] = 0.0
        else:
            breath = np.float32(a1[t]) * modes.main + np.float32(a2[t]) * modes.lagged
            field = breath
            if cardiac is not None:
                field = compose_fields(cardiac_field(cardiac.geometry, cardiac.contraction[t],
                                                     cardiac.twist[t]), field)
            displacement[t] = field[crop]
            q = invert_displacement(field, offset=pad, shape=(h, w), initial=q)
            layer = _warp(layers.moving, q)
            q_t = q
            if above is not None:
                tissue_field = _sliding_field(breath if still else field, modes.main,
                                              float(a_rib[t]), above, sliding)
                q_tissue = invert_displacement(tissue_field, offset=pad, shape=(h, w),
                                               initial=q_tissue)
                q_t = q_tissue
            elif still:
                q_breath = invert_displacement(breath, offset=pad, shape=(h, w),
                                               initial=q_breath)
                q_t = q_breath
            if bg is None and q_t is not q:
                layer[..., 0] = _warp(layers.moving[..., 0], q_t)
            if bg is not None:
                # Real texture: bicubic, so that moving it does not blur it (bilinear
                # resampling at half-pixel shifts would smooth the live frames).
                layer[..., 0] = _warp(bg.anatomy, q_t, cv2.INTER_CUBIC)
            if ribs is not None:
                q_rib = invert_displacement(np.float32(a_rib[t]) * modes.rib, offset=pad,
                                            shape=(h, w), n_iter=6, tol=0.01, initial=q_rib)
                rib_t = _warp(ribs, q_rib)
        masks[t] = layer[..., 2] >= 0.5
        if filling is not None and contrast_level[t] > 0:
            arrival = filling[0][crop] if t == reference else _warp(filling[0], q)
            layer = layer.copy() if t == reference else layer
            layer[..., 1] *= _filled_share(arrival, t, filling[1])
        if bg is None:
            intensity = _expose(layers, layer, rib_t, float(contrast_level[t]), rng)
        else:
            intensity = _render_on_background(bg, layer, layers.moving[crop][..., 0],
                                              float(contrast_level[t]), rng)
        frames[t] = np.clip(np.rint(intensity), 0, 255).astype(np.uint8)
    return frames, masks, displacement
def _arrival_map(coverage: np.ndarray, tip: np.ndarray) -> np.ndarray:
    """Share (0..1) of the way along the tree from the catheter tip, per canvas pixel.

    The geodesic distance inside the vessels (coverage > 0.05, 8-connected) from the vessel
    pixel nearest to ``tip`` (x, y), over its largest value; a pixel outside the vessels
    takes its nearest vessel pixel's, and a piece the front cannot reach counts as
    farthest. ``coverage`` is (Hp, Wp) float32; returns (Hp, Wp) float32.
    """
    from scipy import ndimage
    from skimage.graph import MCP_Geometric

    inside = coverage > 0.05
    ys, xs = np.nonzero(inside)
    start = int(np.argmin((xs - tip[0]) ** 2 + (ys - tip[1]) ** 2))
    dist, _ = MCP_Geometric(np.where(inside, 1.0, np.inf)).find_costs(
        [(int(ys[start]), int(xs[start]))])
    reached = inside & np.isfinite(dist)
    far = float(dist[reached].max()) if reached.any() else 1.0
    share = np.where(reached, dist / max(far, 1e-9), 1.0)
    rows, cols = ndimage.distance_transform_edt(~inside, return_distances=False,
                                                return_indices=True)
    return share[rows, cols].astype(np.float32)


def _filled_share(arrival: np.ndarray, t: int, filling_frames: float) -> np.ndarray:
    """How much of each pixel's lumen holds contrast in frame ``t`` (0..1, float32).

    The front leaves the catheter tip in frame 0 and reaches a pixel whose arrival share is
    ``a`` in frame ``a * filling_frames``; the lumen fills over the frame before.
    """
    return np.clip(np.float32(t + 1) - arrival * np.float32(filling_frames), 0.0,
                   1.0).astype(np.float32)


def _above_diaphragm(canvas: _Canvas, anatomy: _Anatomy) -> np.ndarray:
    """Share (0..1) of each canvas pixel lying above the diaphragm, (Hp, Wp) float32.

    A smooth step of width 12 px (512 scale) across the dome, so that the tissue field
    stays invertible (its gradient across the boundary below 1).
    """
    hp, wp = canvas.shape
    ydia = anatomy.diaphragm.y_at(np.arange(wp, dtype=np.float64))[None, :]
    ys = np.arange(hp, dtype=np.float64)[:, None]
    width = 12.0 * canvas.scale
    return (1.0 / (1.0 + np.exp((ys - ydia) / (0.25 * width)))).astype(np.float32)


def _sliding_field(field: np.ndarray, main: np.ndarray, a_lead: float, above: np.ndarray,
                   sliding: float) -> np.ndarray:
    """Tissue field of a frame when the tissue above the diaphragm slides.

    Above the dome the tissue moves by ``(1 - sliding)`` of the liver's field plus
    ``sliding / 2`` of the main mode driven by the ribs' phase-leading signal: less, and
    earlier. Below it, as the liver. Shapes (Hp, Wp, 2) float32.
    """
    other = np.float32(0.5 * a_lead) * main - field
    return field + (np.float32(sliding) * above)[..., None] * other


def _deepen_live(signals: tuple[np.ndarray, np.ndarray, np.ndarray], reference: int,
                 n_contrast: int, gain: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Breathing signals whose live breaths are ``gain`` times as deep (from the reference).

    The gain ramps up linearly over the first 6 live frames (no jump at the end of the
    contrast phase); the contrasted frames are unchanged.
    """
    t = np.arange(len(signals[0]), dtype=np.float64)
    ramp = np.clip((t - (n_contrast - 1)) / 6.0, 0.0, 1.0)
    g = 1.0 + (gain - 1.0) * ramp
    return tuple(s[reference] + g * (s - s[reference]) for s in signals)  # type: ignore[return-value]


def _check_motion_options(live_breath_gain: object, sliding: object) -> tuple[float, float]:
    for name, value, lo, hi in (("live_breath_gain", live_breath_gain, 1.0, 4.0),
                                ("sliding", sliding, 0.0, 1.0)):
        if (isinstance(value, bool) or not isinstance(value, numbers.Real)
                or not lo <= float(value) <= hi):
            raise InputError(f"make_phantom: {name} must be a number in [{lo:g}, {hi:g}], "
                             f"got {value!r}")
    return float(live_breath_gain), float(sliding)  # type: ignore[arg-type]


_HEART_RATE_RANGE = (30.0, 180.0)
_CARDIAC_AMPLITUDE_RANGE = (0.5, 12.0)
_CARDIAC_AMPLITUDE_MM = 6.0


def _check_cardiac_options(heart_rate_bpm: object, cardiac_amplitude_mm: object
                           ) -> tuple[float | None, float]:
    lo, hi = _CARDIAC_AMPLITUDE_RANGE
    if (isinstance(cardiac_amplitude_mm, bool)
            or not isinstance(cardiac_amplitude_mm, numbers.Real)
            or not lo <= float(cardiac_amplitude_mm) <= hi):
        raise InputError(f"make_phantom: cardiac_amplitude_mm must be a number in "
                         f"[{lo:g}, {hi:g}] (mm), got {cardiac_amplitude_mm!r}")
    amplitude = float(cardiac_amplitude_mm)
    if heart_rate_bpm is None:
        if amplitude != _CARDIAC_AMPLITUDE_MM:
            raise InputError("make_phantom: cardiac_amplitude_mm needs heart_rate_bpm (a "
                             "phantom without a heart rate does not beat)")
        return None, amplitude
    lo, hi = _HEART_RATE_RANGE
    if (isinstance(heart_rate_bpm, bool) or not isinstance(heart_rate_bpm, numbers.Real)
            or not lo <= float(heart_rate_bpm) <= hi):
        raise InputError(f"make_phantom: heart_rate_bpm must be None (no heartbeat) or a "
                         f"number in [{lo:g}, {hi:g}] (beats per minute), got "
                         f"{heart_rate_bpm!r}")
    return float(heart_rate_bpm), amplitude


def _make_cardiac(rng: np.random.Generator, canvas: _Canvas, anatomy: _Anatomy,
                  layers: _Layers, n_frames: int, reference: int, heart_rate_bpm: float,
                  amplitude_mm: float, tissue_beats: bool = True) -> _Cardiac:
    """The heartbeat (an R wave on the reference frame) and the heart around the tree."""
    rng_beat, rng_heart = rng.spawn(2)
    dt = FRAME_TIME_MS / 1000.0
    times = np.arange(n_frames) * dt
    heartbeat = make_heartbeat(rng_beat, heart_rate_bpm=heart_rate_bpm, t_start=-dt,
                               t_end=times[-1] + dt, t_anchor=reference * dt)
    geometry = heart_geometry(rng_heart, layers.moving[..., 2] >= 0.5,
                              amplitude_px=amplitude_mm / anatomy.pixel_mm,
                              min_falloff_px=60.0 * canvas.scale)
    contraction, twist = heartbeat.evaluate(times)
    return _Cardiac(heartbeat=heartbeat, geometry=geometry,
                    contraction=contraction - contraction[reference],
                    twist=twist - twist[reference], tissue_beats=tissue_beats)


def make_phantom(*, seed: int = 0, size: int = 512, realistic: bool = False,
                 n_frames: int = 60, n_contrast: int = 14,
                 background: np.ndarray | None = None,
                 background_fov: np.ndarray | None = None,
                 live_breath_gain: float = 1.0, sliding: float = 0.0,
                 heart_rate_bpm: float | None = None,
                 cardiac_amplitude_mm: float = _CARDIAC_AMPLITUDE_MM,
                 beating_tissue: bool = True, filling_frames: float = 0.0) -> Phantom:
    """Render a deterministic fluoroscopy run of the liver with exact ground truth.

    The run starts with ``n_contrast`` contrasted frames (wash-in, peak at ``reference``,
    wash-out) followed by live frames where only the catheter stays visible. Soft tissue,
    vessels and catheter move together with a smooth non-rigid respiratory field (two modes
    with correlated, irregular time courses, largest at the diaphragm); ribs have their own
    smaller motion; spine, table edge and ruler are static; a circular collimator masks the
    outside. Every frame is rendered by inverting the forward field, so
    ``true_displacement`` and ``true_masks`` are exactly the motion that made the images.

    Parameters
    ----------
    seed : int, keyword-only
        Seed of ``np.random.default_rng``; the only source of randomness.
    size : {512, 1024}
        Image side; 1024 has half the pixel spacing and the same anatomy.
    realistic : bool
        Use the real hepatic arterial tree and the real catheter breathing trajectory of the
        Ambrosini liver TACE case (shipped in ``mrc/phantom/data``) instead of a synthetic
        tree and breathing pattern.
    n_frames : int
        Number of frames ``T`` (>= 4).
    n_contrast : int
        Number of contrasted frames, ``3 <= n_contrast < n_frames``.
    background : ndarray, shape (H, W) or (K, H, W), optional
        Real X-ray frames without contrast (the before-contrast frames of a real run), grey
        levels of an 8-bit display in [0, 255], ``H = W = size``. They replace the rendered
        tissue, ribs, spine and collimator: their temporal median (after matching each
        frame's gain and offset) is the static anatomy, moved by the phantom's motion field
        (the real run's own motion is averaged out); the vessels and the catheter are drawn
        on it as round tubes with the contrast measured on a real run; fresh quantum noise
        with the variance and correlation measured on the background frames (``K >= 3``;
        else those of the real coronary run) is added to every frame. Outside the exposed
        region the frames equal the background in every frame; collimator leaves, penumbra
        and wedge filters outside ``background_fov`` stay put and shade the anatomy moving
        under them. Ground truth (masks, displacement, reference) is exactly that of the
        same ``seed`` and ``realistic`` without a background.
    background_fov : ndarray, shape (H, W), bool, optional
        Where the background shows the patient unshadowed: inside the collimator, outside
        any semi-transparent leaf, wedge filter or marker fixed to the tube (these stay
        put). Default: the exposed region (:func:`mrc.fov.detect_field_of_view` of the
        background) eroded by 16 px at 512 (a collimator penumbra).
    live_breath_gain : float
        In [1, 4]; default 1 (the phantom as before, bit for bit). The live breaths are
        this many times as deep as drawn (the breathing signals' departure from the
        reference, ramped in over the first 6 live frames), so the live motion leaves the
        range the contrasted frames saw. Truth, masks and ``respiratory_state`` follow.
    sliding : float
        In [0, 1]; default 0 (bit for bit as before). The tissue texture above the
        diaphragm (lung base, thoracic wall; the real background's texture there) slides
        against the liver: it moves by ``1 - sliding`` of the liver's field plus
        ``sliding / 2`` of the main mode with the ribs' phase-leading breathing signal. The
        vessels, catheter and truth move with the liver; corners above the dome do not
        follow them.
    heart_rate_bpm : float, optional
        In [30, 180]; default None: no heartbeat (the phantom as before, bit for bit). The
        vessels, the catheter inside the heart and the tissue over the heart (the real
        background's texture there) beat at this mean rate on top of the breathing, with a
        smooth non-rigid field (:mod:`mrc.phantom._cardiac`): a contraction toward a centre
        that moves along the heart's long axis, plus a twist, with an asymmetric waveform
        (fast systole after the R wave, slower diastolic relaxation) and a beat-to-beat
        variability of the R-R interval of 3 % (SD). The heart is the vessel tree's convex
        hull; its weight falls smoothly to 0 outside it, where the tissue
        breathes only, as ribs, spine, table and collimator always do. An R wave falls on
        ``reference`` (an end-diastolic reference); ``r_wave_frames``, ``cardiac_phase``
        and ``heart_weight`` describe the beat, and ``true_displacement`` and
        ``true_masks`` are exactly the composed motion. At 7.5 frames/s the default
        ``n_contrast=14`` contrasted frames span 1.87 s, 2.2 beats at 70 bpm; they cover
        one whole R-R interval when ``n_contrast * 0.1333 > 60 / heart_rate_bpm`` (at
        least 8 frames at 60 bpm, 12 at 40 bpm). Randomness from a fifth child of
        ``seed``'s generator, so breathing, anatomy and noise are those of the same
        ``seed`` without a heartbeat.
    cardiac_amplitude_mm : float
        In [0.5, 12]; default 6 mm, needs ``heart_rate_bpm``. Largest displacement of a
        vessel point between end-diastole and end-systole in a beat of nominal depth (the
        peak-to-peak cardiac motion of the most mobile vessel point, in the image plane; 3
        to 8 mm is typical of coronary arteries).
    beating_tissue : bool
        Default True (the phantom as before, bit for bit): the tissue texture over the
        heart (the real background's texture there) beats with the vessels. False: the
        texture breathes only, everywhere, and only the vessels and the catheter beat. An
        X-ray projects the chest through the heart: most of the texture over it is ribs,
        spine, lung and the thoracic wall, which do not beat, while the heart muscle itself
        is nearly uniform. Nothing outside the vessels and the catheter then shows the
        beat (docs/CARDIAC.md: every method is several times further from the vessels
        than with the beating texture). Needs ``heart_rate_bpm``.
    filling_frames : float
        In [0, ``n_contrast`` - 1]; default 0: the whole tree fills at once (the phantom as
        before, bit for bit). Otherwise the contrast front leaves the catheter tip in the
        first contrasted frame and reaches the farthest branch (along the tree) this many
        frames later, as a bolus fills a real tree; the wash-out stays one curve. Branches
        beyond the front are not opacified, so the reference frame (at the peak, about 0.4
        of the contrast phase) shows only the part of the tree filled by then, while the
        masks and ``reference_mask`` stay the whole tree: what an automatic mask of the
        reference misses, and what fusing the filled phase (:func:`mrc.auto.fuse_filled_phase`)
        can add, is measured against the truth (docs/REAL.md). Anatomy, motion and noise
        are those of the same ``seed`` without it.

    Returns
    -------
    Phantom

    Raises
    ------
    mrc.errors.InputError
        On a bad argument (the message names it, the expected and the actual value).

    Notes
    -----
    Convention: points are (x, y) in pixels, origin at the top-left pixel centre; the
    displacement goes reference -> frame and is stored at the reference pixel ``[row, col]``.

    References
    ----------
    The phantom stands in for the contrasted + live sequences I and R of the MRC paper
    (Sec. II); realistic mode uses Ambrosini et al., IJCARS 10 (2015) 1357-1370.

    Examples
    --------
    >>> ph = make_phantom(seed=1, n_frames=8, n_contrast=4)
    >>> ph.frames.shape, ph.frames.dtype.name, ph.true_displacement.shape
    ((8, 512, 512), 'uint8', (8, 512, 512, 2))
    >>> bool((ph.true_displacement[ph.reference] == 0).all())
    True
    >>> beat = make_phantom(seed=1, n_frames=8, n_contrast=4, heart_rate_bpm=70.0)
    >>> beat.reference in beat.r_wave_frames, beat.r_wave_pointer == tuple(
    ...     i + 1 for i in beat.r_wave_frames)
    (True, True)
    """
    seed, size, realistic, n_frames, n_contrast = _validate(
        seed, size, realistic, n_frames, n_contrast)
    live_breath_gain, sliding = _check_motion_options(live_breath_gain, sliding)
    heart_rate_bpm, cardiac_amplitude_mm = _check_cardiac_options(heart_rate_bpm,
                                                                  cardiac_amplitude_mm)
    if not isinstance(beating_tissue, bool | np.bool_):
        raise InputError(f"make_phantom: beating_tissue must be True or False, got "
                         f"{beating_tissue!r}")
    if not beating_tissue and heart_rate_bpm is None:
        raise InputError("make_phantom: beating_tissue=False needs heart_rate_bpm (a phantom "
                         "without a heart rate does not beat)")
    if (isinstance(filling_frames, bool) or not isinstance(filling_frames, numbers.Real)
            or not 0.0 <= float(filling_frames) <= n_contrast - 1):
        raise InputError(f"make_phantom: filling_frames must be a number in [0, "
                         f"{n_contrast - 1}] (n_contrast - 1), got {filling_frames!r}")
    filling_frames = float(filling_frames)
    bg_frames, bg_fov = _validate_background(background, background_fov, size)
    rng = np.random.default_rng(seed)
    rng_time, rng_anat, rng_tree, rng_noise = rng.spawn(4)

    canvas = _Canvas.of(size)
    contrast_level, reference = _contrast_curve(rng_time, n_frames, n_contrast)
    anatomy = (_realistic_anatomy(rng_anat, rng_time, canvas, n_frames, reference) if realistic
               else _synthetic_anatomy(rng_anat, rng_tree, rng_time, canvas, n_frames,
                                       reference))
    if live_breath_gain != 1.0:
        anatomy = dataclasses.replace(anatomy, signals=_deepen_live(
            anatomy.signals, reference, n_contrast, live_breath_gain))
    modes = _motion_modes(rng_anat, canvas, anatomy)
    layers = (_synthetic_layers(rng_anat, canvas, anatomy) if bg_frames is None
              else _background_layers(bg_frames, bg_fov, canvas, anatomy))
    cardiac = (None if heart_rate_bpm is None else
               _make_cardiac(rng.spawn(1)[0], canvas, anatomy, layers, n_frames, reference,
                             heart_rate_bpm, cardiac_amplitude_mm, bool(beating_tissue)))
    filling = (None if filling_frames == 0.0 else
               (_arrival_map(layers.moving[..., 2], anatomy.tree.catheter[-1]), filling_frames))
    frames, masks, displacement = _render_frames(canvas, anatomy, modes, layers,
                                                 contrast_level, reference, rng_noise,
                                                 sliding, cardiac, filling)

    a_rib = anatomy.signals[2] - anatomy.signals[2][reference]
    rib_norm_max = float(np.linalg.norm(modes.rib[canvas.crop], axis=-1).max())
    contrast = np.zeros(n_frames, bool)
    contrast[:n_contrast] = True
    return Phantom(
        frames=frames,
        contrast=contrast,
        contrast_frames=tuple(range(n_contrast)),
        reference=reference,
        reference_mask=masks[reference].copy(),
        true_masks=masks,
        true_displacement=displacement,
        pixel_spacing_mm=float(anatomy.pixel_mm),
        frame_time_ms=float(FRAME_TIME_MS),
        fov_mask=layers.fov_mask,
        respiratory_state=anatomy.signals[0].astype(np.float64),
        diaphragm_visible=_diaphragm_visible(canvas, anatomy, layers),
        seed=seed,
        realistic=realistic,
        contrast_level=contrast_level,
        static_mask=layers.static_mask,
        catheter_mask=layers.catheter_mask,
        rib_displacement_max_px=(float(np.abs(a_rib).max()) * rib_norm_max
                                 if layers.background is None else 0.0),
        real_background=layers.background is not None,
        filling_frames=filling_frames,
        **({} if cardiac is None else _cardiac_attributes(cardiac, canvas, n_frames,
                                                          heart_rate_bpm)),
    )


def _cardiac_attributes(cardiac: _Cardiac, canvas: _Canvas, n_frames: int,
                        heart_rate_bpm: float | None) -> dict[str, object]:
    """The beating phantom's own :class:`Phantom` attributes."""
    dt = FRAME_TIME_MS / 1000.0
    return {
        "heart_rate_bpm": heart_rate_bpm,
        "r_wave_frames": r_wave_frames(cardiac.heartbeat, dt, n_frames),
        "cardiac_phase": cardiac.heartbeat.phase(np.arange(n_frames) * dt),
        "heart_weight": cardiac.geometry.weight[canvas.crop].copy(),
    }


def _render_on_background(bg: Background, layer: np.ndarray, anatomy_ref: np.ndarray,
                          contrast_level: float, rng: np.random.Generator) -> np.ndarray:
    """One frame on a real background: moved anatomy, vessels, tube-fixed shadows, noise.

    ``layer`` holds the warped (anatomy, vessel attenuation, coverage, catheter attenuation)
    of the frame; ``anatomy_ref`` the unwarped anatomy. Where the patient is unshadowed the
    frame is the moved anatomy times the vessels' transmission; a tube-fixed shadow
    multiplies that by its static transmission (``bg.weight``); outside the exposure it is
    the background itself. Fresh noise, scaled to the noiseless grey level, is added over
    the exposure only.
    """
    mu = np.float32(contrast_level) * layer[..., 1] + layer[..., 3]
    patient = layer[..., 0] * np.exp(-mu)
    clean = bg.static + bg.weight * (patient - anatomy_ref)
    noise = bg.noise.sample(rng, clean.shape) * bg.noise.std(np.maximum(clean, 0.0))
    return np.where(bg.exposed, clean + noise, bg.static)
