"""Mapping the reference vessel mask onto a live frame from sparse vascular flows.

The sparse predicted flows of the vascular corners are turned into a smooth dense
displacement by normalised Gaussian convolution on a coarse grid (far from every corner the
field tends to the weighted mean flow), and the mask is warped backwards through it, so the
mapped roadmap has no holes and no speckle.

Convention: points are ``(x, y)`` pixels, origin top-left; flows and displacements go
reference -> frame; dense fields are ``(H, W, 2)`` of ``(dx, dy)`` at reference pixels.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from mrc.config import MASK_MAPPINGS
from mrc.engine.checks import check_image, check_points
from mrc.errors import InputError

__all__ = ["MaskMapper", "SparseField", "dense_displacement", "map_mask"]

# Weight (relative to the densest cell) of the global mean flow in normalised convolution:
# it only matters where no corner is near.
_PRIOR_WEIGHT = 1e-3


@dataclass(frozen=True)
class SparseField:
    """A smooth displacement interpolated from sparse flows, stored on a coarse grid.

    Attributes
    ----------
    coarse : ndarray, shape (gh, gw, 2), float32
        ``(dx, dy)`` at the grid nodes; node ``(i, j)`` sits at pixel
        ``(j * step, i * step)``.
    step : int
        Grid step in pixels.
    shape : tuple of int
        ``(H, W)`` of the full-resolution image.
    """

    coarse: np.ndarray
    step: int
    shape: tuple[int, int]

    @classmethod
    def from_points(
        cls,
        points: np.ndarray,
        flows: np.ndarray,
        shape: tuple[int, int],
        *,
        sigma_px: float = 24.0,
        step: int = 8,
    ) -> SparseField:
        """Interpolate sparse ``flows`` at ``points`` (both (N, 2), no NaN) on a grid."""
        pts = check_points(points, "points")
        fl = check_points(flows, "flows", len(pts))
        if len(pts) == 0 or not np.isfinite(fl).all() or not np.isfinite(pts).all():
            raise InputError("SparseField needs at least one point with a finite flow")
        h, w = shape
        gh, gw = (h - 1) // step + 2, (w - 1) // step + 2
        # Bilinear splatting onto the grid nodes: the four neighbours of every point at once.
        gx = np.clip(pts[:, 0] / step, 0, gw - 1.000001)
        gy = np.clip(pts[:, 1] / step, 0, gh - 1.000001)
        x0 = np.floor(gx).astype(np.int64)
        y0 = np.floor(gy).astype(np.int64)
        fx, fy = gx - x0, gy - y0
        base = y0 * gw + x0
        idx = np.concatenate([base, base + 1, base + gw, base + gw + 1])
        wgt = np.concatenate([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy])
        n = gh * gw
        acc = np.empty((gh, gw, 3), np.float32)
        acc[..., 0] = np.bincount(idx, weights=wgt * np.tile(fl[:, 0], 4), minlength=n).reshape(
            gh, gw
        )
        acc[..., 1] = np.bincount(idx, weights=wgt * np.tile(fl[:, 1], 4), minlength=n).reshape(
            gh, gw
        )
        acc[..., 2] = np.bincount(idx, weights=wgt, minlength=n).reshape(gh, gw)
        s = sigma_px / step
        ksize = 2 * int(np.ceil(3 * s)) + 1
        acc = cv2.GaussianBlur(acc, (ksize, ksize), s, borderType=cv2.BORDER_CONSTANT)
        den = acc[..., 2:3]
        # Far from every corner the field tends to the mean flow (normalised convolution
        # with a weak constant prior).
        eps = np.float32(_PRIOR_WEIGHT * max(float(den.max()), 1e-12))
        mean = fl.mean(axis=0).astype(np.float32)
        coarse = (acc[..., :2] + eps * mean) / (den + eps)
        return cls(
            coarse=np.ascontiguousarray(coarse, np.float32), step=step, shape=(int(h), int(w))
        )

    def sample(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Displacement at pixel coordinates ``x``, ``y`` (float32 arrays of one shape)."""
        inv = np.float32(1.0 / self.step)
        d = cv2.remap(
            self.coarse, x * inv, y * inv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
        return d[..., 0], d[..., 1]

    def sample_box(self, r0: int, r1: int, c0: int, c1: int) -> tuple[np.ndarray, np.ndarray]:
        """Displacement on the pixel box ``[r0:r1, c0:c1]``: dx, dy, each (r1-r0, c1-c0).

        One single-channel warp per axis: OpenCV's two-channel paths are several times
        slower here (measured).
        """
        inv = 1.0 / self.step
        m = np.float32([[inv, 0, c0 * inv], [0, inv, r0 * inv]])
        size = (c1 - c0, r1 - r0)
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        return tuple(
            cv2.warpAffine(self._channel(a), m, size, flags=flags, borderMode=cv2.BORDER_REPLICATE)
            for a in (0, 1)
        )

    def _channel(self, axis: int) -> np.ndarray:
        return np.ascontiguousarray(self.coarse[..., axis])

    def dense(self) -> np.ndarray:
        """Full-resolution field, shape (H, W, 2), float32."""
        h, w = self.shape
        return np.stack(self.sample_box(0, h, 0, w), axis=-1)


@functools.lru_cache(maxsize=8)
def _node_grid(gh: int, gw: int) -> np.ndarray:
    """Read-only (gh, gw, 2) float32 map of the node coordinates ``(j, i)``, cached."""
    yy, xx = np.mgrid[0:gh, 0:gw].astype(np.float32)
    grid = np.stack([xx, yy], axis=-1)
    grid.flags.writeable = False
    return grid


def dense_displacement(
    points: np.ndarray,
    flows: np.ndarray,
    shape: tuple[int, int],
    *,
    sigma_px: float = 24.0,
    step: int = 8,
) -> np.ndarray:
    """Smooth dense displacement interpolated from sparse flows.

    Parameters
    ----------
    points : ndarray, shape (N, 2)
        Reference positions ``(x, y)``.
    flows : ndarray, shape (N, 2)
        Their flows ``(dx, dy)``; rows with NaN are ignored.
    shape : tuple of int
        ``(H, W)``.
    sigma_px : float
        Spatial scale of the interpolation.
    step : int
        Coarse grid step.

    Returns
    -------
    ndarray, shape (H, W, 2), float32

    Convention
    ----------
    ``(x, y)`` pixels, reference -> frame, field stored at reference pixels ``[row, col]``.

    Examples
    --------
    >>> f = dense_displacement(np.array([[10.0, 10.0], [50.0, 40.0]]),
    ...                        np.array([[2.0, -1.0], [2.0, -1.0]]), (64, 64))
    >>> np.allclose(f, [2.0, -1.0], atol=1e-4)
    True
    """
    pts, fl = _finite(points, flows)
    return SparseField.from_points(pts, fl, shape, sigma_px=sigma_px, step=step).dense()


def _finite(points: np.ndarray, flows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pts = check_points(points, "points")
    fl = check_points(flows, "flows", len(pts))
    keep = np.isfinite(fl).all(axis=1) & np.isfinite(pts).all(axis=1)
    return pts[keep], fl[keep]


# Sub-pixel bits of the contour vertices handed to cv2.fillPoly (1/16 px).
_SHIFT = 4


class MaskMapper:
    """Maps one reference vessel mask onto live frames; precomputes what never changes.

    Parameters
    ----------
    mask : ndarray, shape (H, W), bool
        Reference vessel mask M_r.
    sigma_px, step : float, int
        Interpolation scale and coarse grid step of the displacement.
    method : {"remap", "contour"}
        ``"remap"``: every pixel of the mask's bounding box (grown by the largest flow) is
        sampled backwards through the interpolated field, bilinearly, and thresholded at
        one half. ``"contour"``: the boundary pixels of the mask (its outer and hole
        contours, found once) are moved forwards through the field and the moved polygons
        are filled at 1/16 pixel precision; its cost grows with the contour length, not
        with the box's area, so a 1024x1024 frame costs less than twice a 512x512 one
        (``benchmarks/bench_engine.py``). Both reproduce the mask exactly for an
        integer shift; they differ by about a pixel's worth along the boundary otherwise
        (``docs/ENGINE.md``, "Mask mapping").

    Convention
    ----------
    ``(x, y)`` pixels, reference -> frame.
    """

    def __init__(
        self, mask: np.ndarray, *, sigma_px: float = 24.0, step: int = 8, method: str = "remap"
    ) -> None:
        if method not in MASK_MAPPINGS:
            raise InputError(
                f"MaskMapper method: expected one of {', '.join(MASK_MAPPINGS)}, got {method!r}"
            )
        self.mask = check_image(mask, "mask").astype(bool)
        self.sigma_px = float(sigma_px)
        self.step = int(step)
        self.method = method
        self._src = np.where(self.mask, np.uint8(255), np.uint8(0))
        rows, cols = np.nonzero(self.mask)
        self._bbox = (
            (int(rows.min()), int(rows.max()), int(cols.min()), int(cols.max()))
            if rows.size
            else None
        )
        if method == "contour":
            self._outlines = _Outlines.of(self._src)

    def __call__(self, points: np.ndarray, flows: np.ndarray) -> np.ndarray:
        """The mapped mask, (H, W) bool; all False when no flow is finite."""
        h, w = self.mask.shape
        pts, fl = _finite(points, flows)
        if len(pts) == 0 or self._bbox is None:
            return np.zeros((h, w), bool)
        if self.method == "contour":
            forward = SparseField.from_points(
                pts, fl, self.mask.shape, sigma_px=self.sigma_px, step=self.step
            )
            return self._outlines.fill(forward)
        out = np.zeros((h, w), bool)
        # The backward field is interpolated directly where each corner lands (p + u, with
        # value -u): no inversion of the forward field is needed.
        backward = SparseField.from_points(
            pts + fl, -fl, self.mask.shape, sigma_px=self.sigma_px, step=self.step
        )
        reach = int(np.ceil(np.abs(backward.coarse).max())) + 2
        rmin, rmax, cmin, cmax = self._bbox
        r0, r1 = max(rmin - reach, 0), min(rmax + reach + 1, h)
        c0, c1 = max(cmin - reach, 0), min(cmax + reach + 1, w)
        # Bilinear interpolation reproduces the node positions exactly, so sampling
        # "node position + displacement" gives the absolute source map in one pass.
        gh, gw, _ = backward.coarse.shape
        absolute = SparseField(
            coarse=backward.coarse + _node_grid(gh, gw) * np.float32(backward.step),
            step=backward.step,
            shape=backward.shape,
        )
        map_x, map_y = absolute.sample_box(r0, r1, c0, c1)
        sampled = cv2.remap(
            self._src, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
        )
        np.greater_equal(sampled, 128, out=out[r0:r1, c0:c1])
        return out


@dataclass(frozen=True)
class _Outlines:
    """The boundary pixels of a mask as polygons: outer contours, then hole contours.

    ``x`` and ``y`` are (1, M) float32 rows of every vertex (one row, as ``cv2.remap``
    samples them in one call); ``splits`` are the offsets where each polygon after the
    first starts, and the first ``n_outer`` polygons are the outer ones.
    """

    x: np.ndarray
    y: np.ndarray
    splits: np.ndarray
    n_outer: int
    shape: tuple[int, int]

    @classmethod
    def of(cls, mask8: np.ndarray) -> _Outlines:
        shape = (int(mask8.shape[0]), int(mask8.shape[1]))
        contours, hierarchy = cv2.findContours(mask8, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
        if not contours:
            empty = np.zeros((1, 0), np.float32)
            return cls(empty, empty.copy(), np.zeros(0, np.int64), 0, shape)
        # RETR_CCOMP: a contour without a parent is an outer boundary, one with a parent
        # the boundary of a hole (traced along the mask pixels around it).
        parents = hierarchy[0, :, 3]
        outers = [c.reshape(-1, 2) for c, p in zip(contours, parents, strict=True) if p < 0]
        holes = [c.reshape(-1, 2) for c, p in zip(contours, parents, strict=True) if p >= 0]
        xy = np.concatenate(outers + holes).astype(np.float32)
        return cls(
            x=np.ascontiguousarray(xy[None, :, 0]),
            y=np.ascontiguousarray(xy[None, :, 1]),
            splits=np.cumsum([len(c) for c in outers + holes])[:-1],
            n_outer=len(outers),
            shape=shape,
        )

    def fill(self, forward: SparseField) -> np.ndarray:
        """The polygons moved by ``forward`` (reference -> frame) and filled, (H, W) bool."""
        dx, dy = forward.sample(self.x, self.y)
        scale = np.float32(1 << _SHIFT)
        moved = np.empty((self.x.shape[1], 2), np.int32)
        np.rint((self.x[0] + dx[0]) * scale, out=moved[:, 0], casting="unsafe")
        np.rint((self.y[0] + dy[0]) * scale, out=moved[:, 1], casting="unsafe")
        polygons = np.split(moved, self.splits)
        outers, holes = polygons[: self.n_outer], polygons[self.n_outer :]
        out = np.zeros(self.shape, np.uint8)
        # One call per outer polygon: fillPoly fills a list by the even-odd rule, so two
        # polygons that the field pushed into each other would cancel where they overlap.
        for polygon in outers:
            cv2.fillPoly(out, [polygon], 1, lineType=cv2.LINE_8, shift=_SHIFT)
        if holes:
            # A hole's contour runs along the mask pixels around it: clear what its polygon
            # covers, then draw that boundary back.
            hole = np.zeros(self.shape, np.uint8)
            for polygon in holes:
                cv2.fillPoly(hole, [polygon], 1, lineType=cv2.LINE_8, shift=_SHIFT)
            cv2.polylines(hole, holes, True, 0, lineType=cv2.LINE_8, shift=_SHIFT)
            out[hole.view(bool)] = 0
        return out.view(bool)


def map_mask(
    mask: np.ndarray,
    points: np.ndarray,
    flows: np.ndarray,
    *,
    sigma_px: float = 24.0,
    step: int = 8,
    method: str = "remap",
) -> np.ndarray:
    """Map the reference vessel mask onto a live frame (the paper's M(M_r, F~^v_q)).

    The backward displacement is interpolated from the vascular flows at the positions the
    corners move to (value ``-flow`` at ``point + flow``), so no inversion is needed, and the
    mask is sampled bilinearly through it and thresholded at one half. Only the bounding box
    of the mask grown by the largest flow is computed. For many frames of one mask,
    :class:`MaskMapper` avoids repeated set-up.

    Parameters
    ----------
    mask : ndarray, shape (H, W), bool
        Reference vessel mask M_r.
    points : ndarray, shape (N, 2)
        Reference positions of the vascular corners ``(x, y)``.
    flows : ndarray, shape (N, 2)
        Their predicted flows; NaN rows are ignored.
    sigma_px, step : float, int
        Interpolation scale and grid step.
    method : {"remap", "contour"}
        How the mask is mapped (:class:`MaskMapper`): by default as described above.

    Returns
    -------
    ndarray, shape (H, W), bool
        The mapped mask; all False when no flow is finite.

    Convention
    ----------
    ``(x, y)`` pixels, reference -> frame.

    References
    ----------
    .. [1] Yang et al., Sec. III-D, last paragraph.

    Examples
    --------
    >>> m = np.zeros((64, 64), bool); m[20:30, 10:40] = True
    >>> out = map_mask(m, np.array([[20.0, 25.0]]), np.array([[3.0, 5.0]]))
    >>> bool((out == np.roll(np.roll(m, 5, axis=0), 3, axis=1)).all())
    True
    """
    return MaskMapper(mask, sigma_px=sigma_px, step=step, method=method)(points, flows)
