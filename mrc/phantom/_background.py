"""Real X-ray backgrounds for the phantom: static anatomy, collimator, noise model.

A caller hands :func:`mrc.phantom.make_phantom` the before-contrast frames of a real run
(``background``, ``(H, W)`` or ``(K, H, W)`` grey levels of an 8-bit display). This module
turns them into what the renderer needs:

* the **static anatomy**: the frames matched to each other by a least-squares gain and
  offset (the automatic exposure control of a real run settles over its first frames), then
  their pixelwise temporal median: one noise-reduced image of the patient that the
  phantom's own motion field can move with exact ground truth (the real run's own motion,
  cardiac in a coronary run, is averaged out rather than mixed into the truth). A single
  frame (or two) is denoised spatially instead (non-local means).
* the **collimator**: the exposed region (``detect_field_of_view`` unless given) and the
  region that moves with the patient; outside the exposure the frames equal the background
  exactly, in every frame, as a collimator or shutter fixed to the tube does.
* the **noise model**: quantum noise of variance ``gain * I + offset`` at grey level ``I``,
  spatially correlated as the real detector and JPEG chain make it (a mix of two Gaussian
  blurs of white noise), measured on consecutive background frames (``K >= 3``) or, for
  fewer frames, the values measured on the real right-coronary run of the shared data
  (fo-dicom HasFragmentSequence.dcm, frames 0-12).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage as ndi

__all__ = ["Background", "NoiseModel", "estimate_noise", "inside_by", "prepare_background"]

_SHADOW_PX = 16.0         # default: the collimator penumbra, 512 px (the RCA run's is ~15)
_SHADOW_SMOOTH_PX = 3.0   # smoothing of the shadow's transmission, 512 px
_MIRROR_DECAY_PX = 48.0   # the mirrored anatomy fades into a smooth fill beyond the edge
_MIN_PAIRS_FOR_NOISE = 2
_QUIET_PAIRS = 3


@dataclass(frozen=True)
class NoiseModel:
    """Signal-dependent, spatially correlated Gaussian noise of an 8-bit display.

    Attributes
    ----------
    gain, offset : float
        Variance ``gain * I + offset`` (grey levels squared) at noiseless grey level ``I``,
        rounding to integers excluded (it is added when the frame is quantised).
    sigmas : (float, float)
        Standard deviations (pixels) of the two Gaussian blurs that colour the noise.
    weight : float
        Fraction of the variance in the first (``sigmas[0]``) component.
    """

    gain: float
    offset: float
    sigmas: tuple[float, float]
    weight: float

    def std(self, intensity: np.ndarray) -> np.ndarray:
        """Noise standard deviation at each noiseless grey level, float32."""
        var = np.float32(self.gain) * intensity + np.float32(self.offset)
        return np.sqrt(np.maximum(var, 0.0)).astype(np.float32)

    def sample(self, rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
        """Unit-variance noise of this correlation, shape ``shape``, float32."""
        out = np.zeros(shape, np.float32)
        for sigma, frac in ((self.sigmas[0], self.weight), (self.sigmas[1], 1.0 - self.weight)):
            if frac <= 0.0:
                continue
            white = rng.standard_normal(shape, dtype=np.float32)
            out += np.float32(np.sqrt(frac) / _blur_norm(sigma)) * _blur(white, sigma)
        return out


# Measured on HasFragmentSequence.dcm frames 0-12 (the real right-coronary run of the shared
# data) by estimate_noise: the fallback for fewer than 3 background frames.
RCA_NOISE = NoiseModel(gain=0.0103, offset=0.127, sigmas=(0.75, 3.3), weight=0.68)


def _blur(img: np.ndarray, sigma: float) -> np.ndarray:
    if sigma < 0.3:
        return img
    return cv2.GaussianBlur(img, (0, 0), sigma, borderType=cv2.BORDER_REFLECT_101)


def _kernel_1d(sigma: float) -> np.ndarray:
    if sigma < 0.3:
        return np.ones(1)
    k = cv2.getGaussianKernel(2 * int(np.ceil(4 * sigma)) + 1, sigma).ravel()
    return k.astype(np.float64)


def _blur_norm(sigma: float) -> float:
    """Standard deviation of unit white noise after the 2D Gaussian blur ``sigma``."""
    k = _kernel_1d(sigma)
    return float(np.sum(k ** 2))  # separable: (sum k^2)^(1/2) per axis, squared


def _autocorr_1d(sigma: float, lags: np.ndarray) -> np.ndarray:
    k = _kernel_1d(sigma)
    ac = np.correlate(k, k, mode="full")
    mid = len(k) - 1
    out = np.zeros(len(lags))
    for i, lag in enumerate(lags):
        if mid + lag < len(ac):
            out[i] = ac[mid + lag]
    return out / ac[mid]


def _flat_region(anatomy: np.ndarray, inner: np.ndarray) -> np.ndarray:
    g = cv2.GaussianBlur(anatomy, (0, 0), 2.0)
    mag = np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1))
    return inner & (mag <= np.percentile(mag[inner], 50))


def match_gain(frames: np.ndarray, target: np.ndarray, region: np.ndarray) -> np.ndarray:
    """Each frame mapped to ``target`` by its least-squares gain and offset on ``region``."""
    x = target[region].astype(np.float64)
    out = np.empty_like(frames, dtype=np.float32)
    a_mat = np.stack([x, np.ones_like(x)], axis=1)
    for k in range(frames.shape[0]):
        y = frames[k][region].astype(np.float64)
        (a, b), *_ = np.linalg.lstsq(a_mat, y, rcond=None)
        a = a if a > 1e-3 else 1.0
        out[k] = ((frames[k] - b) / a).astype(np.float32)
    return out


def estimate_noise(frames: np.ndarray, fov: np.ndarray, *, integer_valued: bool = True
                   ) -> NoiseModel | None:
    """Noise model from consecutive frames of a still scene (before-contrast frames).

    Parameters
    ----------
    frames : ndarray, shape (K, H, W), float32
        Gain-matched frames, ``K >= 3``.
    fov : ndarray, shape (H, W), bool
        Exposed region.
    integer_valued : bool
        The frames were rounded to integers: remove the rounding variance (1/12).

    Returns
    -------
    NoiseModel or None
        None when there are too few pairs or too few flat pixels, or when consecutive
        frames are identical (nothing to measure).

    Notes
    -----
    Consecutive differences over the flat half of the field of view (the lower half of the
    anatomy's gradient magnitude); only the three quietest pairs enter, so that pairs with
    motion or exposure changes do not inflate it.
    The variance per grey-level quintile gives ``gain`` and ``offset``; the normalised
    autocorrelation at lags 1-6 (rows and columns averaged) gives the two blur widths.
    """
    k = frames.shape[0]
    if k < _MIN_PAIRS_FOR_NOISE + 1:
        return None
    inner = ndi.distance_transform_edt(np.pad(fov, 1, constant_values=True))[1:-1, 1:-1] > 15
    if inner.sum() < 2000:
        return None
    anatomy = np.median(frames, axis=0).astype(np.float32)
    flat = _flat_region(anatomy, inner)
    diffs = frames[1:] - frames[:-1]
    sig = np.array([float(np.std(d[flat])) for d in diffs])
    quiet = np.argsort(sig)[:_QUIET_PAIRS]
    if not (sig[quiet] > 0).all():
        # Repeated (identical) frames show no noise to measure.
        return None
    d = diffs[quiet]
    level = anatomy[flat]
    edges = np.percentile(level, np.linspace(0, 100, 6))
    xs, vs = [], []
    for lo, hi in itertools.pairwise(edges):
        sel = (level >= lo) & (level <= hi)
        if sel.sum() < 200:
            continue
        vals = d[:, flat][:, sel]
        xs.append(float(np.mean(level[sel])))
        vs.append(float(np.var(vals)) / 2.0 - (1.0 / 12.0 if integer_valued else 0.0))
    if len(xs) < 2:
        return None
    gain, offset = np.polyfit(np.array(xs), np.array(vs), 1)
    if gain < 0:
        gain, offset = 0.0, float(np.mean(vs))
    offset = max(float(offset), 0.0)

    lags = np.arange(1, 7)
    rho = np.zeros(len(lags))
    for dd in d:
        z = np.where(inner, dd - dd[inner].mean(), 0.0).astype(np.float64)
        v = float(np.mean(z[inner] ** 2))
        for i, lag in enumerate(lags):
            mx = inner[:, :-lag] & inner[:, lag:]
            my = inner[:-lag] & inner[lag:]
            cx = float(np.mean((z[:, :-lag] * z[:, lag:])[mx]))
            cy = float(np.mean((z[:-lag] * z[lag:])[my]))
            rho[i] += 0.5 * (cx + cy) / v
    rho /= len(d)
    grid1 = np.arange(0.3, 1.55, 0.05)
    grid2 = np.arange(1.2, 5.01, 0.1)
    weights = np.linspace(0.0, 1.0, 51)
    ac1 = np.stack([_autocorr_1d(float(v), lags) for v in grid1])   # (n1, L)
    ac2 = np.stack([_autocorr_1d(float(v), lags) for v in grid2])   # (n2, L)
    pred = (weights[:, None, None, None] * ac1[None, :, None, :]
            + (1.0 - weights[:, None, None, None]) * ac2[None, None, :, :])
    err = np.sum((pred - rho) ** 2, axis=-1)
    iw, i1, i2 = np.unravel_index(int(np.argmin(err)), err.shape)
    s1, s2, wgt = float(grid1[i1]), float(grid2[i2]), float(weights[iw])
    return NoiseModel(gain=float(gain), offset=offset, sigmas=(round(s1, 2), round(s2, 2)),
                      weight=round(wgt, 2))


@dataclass(frozen=True)
class Background:
    """A real background made ready for rendering.

    Attributes
    ----------
    static : ndarray, shape (H, W), float32
        The static anatomy as seen (collimator included): what the frames show outside the
        moving region, and what they show everywhere at zero displacement without vessels.
    anatomy : ndarray, shape (H + 2 pad, W + 2 pad), float32
        The static anatomy on the padded canvas, extended beyond the moving region (mirrored
        across its edge, fading into a smooth fill) so that warping never pulls in the dark
        collimator.
    weight : ndarray, shape (H, W), float32
        Transmission of the tube-fixed structures: 1 in ``fov``, the static shadow of a
        leaf, penumbra or wedge (in [0, 1]) in the rest of the exposure, 0 outside it.
    exposed : ndarray, shape (H, W), bool
        Exposed region (noise is added there; elsewhere the frames equal ``static``).
    fov : ndarray, shape (H, W), bool
        Unshadowed region, where the anatomy is seen as it is.
    noise : NoiseModel
    noise_measured : bool
        ``noise`` was measured on these frames (else the real RCA run's values).
    """

    static: np.ndarray
    anatomy: np.ndarray
    weight: np.ndarray
    exposed: np.ndarray
    fov: np.ndarray
    noise: NoiseModel
    noise_measured: bool


def _push_pull(img: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Smooth fill of the invalid pixels from the valid ones (pyramid push-pull)."""
    a = [np.where(valid, img, 0.0).astype(np.float32)]
    w = [valid.astype(np.float32)]
    while min(a[-1].shape) > 8:
        a.append(cv2.pyrDown(a[-1]))
        w.append(cv2.pyrDown(w[-1]))
    top = w[-1] > 1e-6
    mean = float(a[-1][top].sum() / w[-1][top].sum()) if top.any() else 0.0
    est = np.where(top, a[-1] / np.maximum(w[-1], 1e-6), mean).astype(np.float32)
    for lvl in range(len(a) - 2, -1, -1):
        hh, ww = a[lvl].shape
        up = cv2.pyrUp(est, dstsize=(ww, hh))
        wl = np.clip(w[lvl], 0.0, 1.0)
        mean_l = a[lvl] / np.maximum(w[lvl], 1e-6)
        est = (wl * mean_l + (1.0 - wl) * up).astype(np.float32)
    return np.where(valid, img, est).astype(np.float32)


def _extend(img: np.ndarray, valid: np.ndarray, decay: float) -> np.ndarray:
    """Extend ``img`` beyond ``valid``: mirror across the nearest valid pixel, then smooth."""
    smooth = _push_pull(img, valid)
    src = np.where(valid, 0, 255).astype(np.uint8)
    dist, labels = cv2.distanceTransformWithLabels(src, cv2.DIST_L2, 5,
                                                   labelType=cv2.DIST_LABEL_PIXEL)
    ys, xs = np.nonzero(valid)
    lut_x = np.zeros(int(labels.max()) + 1, np.float32)
    lut_y = np.zeros_like(lut_x)
    lut_x[labels[ys, xs]] = xs
    lut_y[labels[ys, xs]] = ys
    gy, gx = np.mgrid[0:img.shape[0], 0:img.shape[1]].astype(np.float32)
    mx = 2.0 * lut_x[labels] - gx
    my = 2.0 * lut_y[labels] - gy
    mirrored = cv2.remap(smooth, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
    ok = cv2.remap(valid.astype(np.float32), mx, my, cv2.INTER_LINEAR,
                   borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    beta = (np.exp(-dist / decay) * np.clip(ok, 0.0, 1.0)).astype(np.float32)
    out = beta * mirrored + (1.0 - beta) * smooth
    return np.where(valid, img, out).astype(np.float32)


def unshadowed_fov(frames: np.ndarray, *, penumbra_px: float = _SHADOW_PX) -> np.ndarray:
    """Where the patient is seen unshadowed, by default: the exposure less its penumbra.

    Parameters
    ----------
    frames : ndarray, shape (K, H, W)
        Real frames before contrast.
    penumbra_px : float
        Width of the collimator penumbra removed from the exposed region, pixels.

    Returns
    -------
    ndarray, shape (H, W), bool
        The exposed region (:func:`mrc.fov.detect_field_of_view`) eroded by ``penumbra_px``.
    """
    from mrc.fov import detect_field_of_view

    return inside_by(detect_field_of_view(frames, margin_px=0), penumbra_px)


def inside_by(region: np.ndarray, px: float) -> np.ndarray:
    """The pixels of ``region`` more than ``px`` from its border (the image edge is not one).

    Parameters
    ----------
    region : ndarray, shape (H, W), bool
    px : float
        Euclidean distance in pixels.

    Returns
    -------
    ndarray, shape (H, W), bool
    """
    depth = ndi.distance_transform_edt(np.pad(region, 1, constant_values=True))[1:-1, 1:-1]
    return depth > px


def prepare_background(frames: np.ndarray, fov: np.ndarray | None, *, pad: int,
                       scale: float) -> Background:
    """Static anatomy, collimator transmission and noise model of a real background.

    Parameters
    ----------
    frames : ndarray, shape (K, H, W), float32
        Grey levels in [0, 255].
    fov : ndarray, shape (H, W), bool, optional
        Where the patient is seen unshadowed: inside the collimator and inside any
        semi-transparent leaf or wedge filter. Default: the detected exposed region eroded
        by ``_SHADOW_PX`` (the width of a collimator penumbra).
    pad : int
        Canvas padding of the phantom.
    scale : float
        ``size / 512``.

    Returns
    -------
    Background

    Notes
    -----
    Outside ``fov`` but inside the exposure, a tube-fixed structure (leaf, penumbra, wedge)
    multiplies the moving anatomy by a static transmission: ``weight`` there is the smoothed
    ratio of the background to the anatomy extended from ``fov`` (clipped to [0, 1]), so
    that ``static + weight * (moved - anatomy)`` is the background at zero motion and the
    shadow stays where the tube puts it while the anatomy under it moves.
    """
    from mrc.fov import detect_field_of_view

    k, h, w = frames.shape
    integer_valued = bool(np.all(frames == np.round(frames)))
    exposed = detect_field_of_view(frames, margin_px=0)
    if fov is None:
        fov = inside_by(exposed, _SHADOW_PX * scale)
        if fov.sum() < 0.05 * h * w:
            fov = exposed
    exposed = exposed | fov
    inner = inside_by(exposed, 15)
    region = inner if inner.sum() > 2000 else exposed
    if k >= 2:
        first = np.median(frames, axis=0).astype(np.float32)
        matched = match_gain(frames, first, region)
        # Gain-matched inside the exposure; the collimator as recorded.
        static = np.where(exposed, np.median(matched, axis=0), first).astype(np.float32)
    else:
        matched = frames
        static = frames[0].astype(np.float32)
    if k <= 2:
        img8 = np.clip(np.rint(static), 0, 255).astype(np.uint8)
        denoised = cv2.fastNlMeansDenoising(img8, None, h=2.0, templateWindowSize=7,
                                            searchWindowSize=21).astype(np.float32)
        # Denoise the patient only; keep the collimator exactly as given.
        static = np.where(exposed, denoised, static).astype(np.float32)
    static = np.clip(static, 0.0, 255.0).astype(np.float32)

    noise = estimate_noise(matched, exposed, integer_valued=integer_valued) if k >= 3 else None
    measured = noise is not None
    if noise is None:
        noise = NoiseModel(RCA_NOISE.gain, RCA_NOISE.offset,
                           (RCA_NOISE.sigmas[0] * scale, RCA_NOISE.sigmas[1] * scale),
                           RCA_NOISE.weight)

    hp, wp = h + 2 * pad, w + 2 * pad
    canvas = np.zeros((hp, wp), np.float32)
    crop = (slice(pad, pad + h), slice(pad, pad + w))
    canvas[crop] = static
    valid = np.zeros((hp, wp), bool)
    valid[crop] = fov
    anatomy = _extend(canvas, valid, _MIRROR_DECAY_PX * scale)
    s = _SHADOW_SMOOTH_PX * scale
    ratio = cv2.GaussianBlur(static, (0, 0), s) / np.maximum(
        cv2.GaussianBlur(anatomy[crop], (0, 0), s), 1.0)
    weight = np.where(fov, 1.0, np.where(exposed, np.clip(ratio, 0.0, 1.0), 0.0))
    return Background(static=static, anatomy=anatomy, weight=weight.astype(np.float32),
                      exposed=exposed, fov=fov, noise=noise, noise_measured=measured)
