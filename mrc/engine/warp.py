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
        one half. ``"contour"``: the boundary that sample draws, the level one half of
        the bilinear mask (its outer and hole outlines by marching squares, found once),
        is moved forwards through the interpolated field and filled at the pixel centres
        (non-zero winding); its cost grows with the outline's length, not with the box's
        area, so a 1024x1024 frame costs less than twice a 512x512 one
        (``benchmarks/bench_engine.py``). Both reproduce the mask exactly for an integer
        shift. Otherwise they differ where the forward and the backward interpolation of
        the flows disagree and where marching squares' chords leave the bilinear level
        (by at most 1/16 of the mask's value), a few hundredths of a pixel along the
        boundary (``docs/ENGINE.md``, "Presets").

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
            self._outlines = _Outlines.of(self.mask)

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


# Marching squares on a binary mask. A cell joins pixels (i, j), (i, j+1), (i+1, j+1) and
# (i+1, j) of the mask; its case is TL*8 + TR*4 + BR*2 + BL*1. The level one half crosses
# an edge whose two pixels differ, at its midpoint: T (0.5, 0), R (1, 0.5), B (0.5, 1),
# L (0, 0.5) in the cell's (x, y). _CELL_SEGMENTS[case] lists the case's one or two
# segments as (from edge, to edge), -1 where there is none, all oriented with the mask on
# the same side (the right, as the image is seen, x right and y down): outer outlines and
# holes then wind in opposite senses.
# The two saddles (5, 10) join the mask's pixels through the cell, as the bilinear sample
# does (its value at the centre is one half, which the remap's threshold keeps).
_EDGE_MIDPOINTS = np.array([[0.5, 0.0], [1.0, 0.5], [0.5, 1.0], [0.0, 0.5]])


def _cell_segments() -> np.ndarray:
    corners = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])  # TL TR BR BL
    table = np.full((16, 2, 2), -1, np.int64)
    for case in range(16):
        high = np.array([case & 8, case & 4, case & 2, case & 1], bool)
        crossed = [e for e in range(4) if high[e] != high[(e + 1) % 4]]  # T R B L
        if not crossed:
            continue
        # A point on the mask's side of the segments: the centre in a saddle, else the
        # centroid of the mask's corners.
        if case in (5, 10):
            pairs, inside = ([(3, 0), (1, 2)] if case == 5 else [(0, 1), (2, 3)]), (0.5, 0.5)
        else:
            pairs, inside = [tuple(crossed)], corners[high].mean(axis=0)
        for slot, (e0, e1) in enumerate(pairs):
            d = _EDGE_MIDPOINTS[e1] - _EDGE_MIDPOINTS[e0]
            w = np.asarray(inside) - _EDGE_MIDPOINTS[e0]
            table[case, slot] = (e0, e1) if d[0] * w[1] - d[1] * w[0] > 0 else (e1, e0)
    table.flags.writeable = False
    return table


_CELL_SEGMENTS = _cell_segments()

# The most points in a row of the blocks handed to cv2.remap (it takes fewer than 32767
# columns).
_SAMPLE_COLUMNS = 32000


@dataclass(frozen=True)
class _Outlines:
    """The level one half of the bilinearly interpolated mask, as oriented segments.

    Marching squares on the mask padded by one background pixel (so every outline closes),
    vectorised, with the saddles joined as the bilinear sample joins them. ``x``, ``y`` are
    the outlines' vertices in a float32 block of at most :data:`_SAMPLE_COLUMNS` columns
    (padded by less than a row; ``cv2.remap`` samples it in one call), ``n`` how many there
    are, and ``nxt`` each vertex's successor: every edge midpoint on the level is where one
    cell's segment ends and the next cell's begins, so the segments are the edges
    ``v -> nxt[v]``. The mask lies on the same side of every segment, so the non-zero
    winding rule fills the mask and leaves its holes.
    """

    x: np.ndarray
    y: np.ndarray
    n: int
    nxt: np.ndarray
    shape: tuple[int, int]

    @classmethod
    def of(cls, mask: np.ndarray) -> _Outlines:
        shape = (int(mask.shape[0]), int(mask.shape[1]))
        rows, cols = np.nonzero(mask)
        if rows.size == 0:
            empty = np.zeros((1, 0), np.float32)
            return cls(empty, empty.copy(), 0, np.zeros(0, np.int64), shape)
        r0, c0 = int(rows.min()), int(cols.min())
        # The mask's box, padded: p[i, j] is the mask's pixel (r0 - 1 + i, c0 - 1 + j).
        p = np.pad(mask[r0 : int(rows.max()) + 1, c0 : int(cols.max()) + 1], 1).view(np.uint8)
        case = (p[:-1, :-1] << 3) | (p[:-1, 1:] << 2) | (p[1:, 1:] << 1) | p[1:, :-1]
        ci, cj = np.nonzero((case != 0) & (case != 15))
        segs = _CELL_SEGMENTS[case[ci, cj]]  # (cells, 2, 2)
        used = segs[:, :, 0] >= 0
        cell = np.nonzero(used)[0]
        e0, e1 = segs[used][:, 0], segs[used][:, 1]
        # Each edge midpoint once: an id per edge of the padded grid (the horizontal edges,
        # then the vertical ones), from the cell and the side.
        nr, nc = case.shape
        def edge_id(i: np.ndarray, j: np.ndarray, e: np.ndarray) -> np.ndarray:
            horizontal = (i + (e == 2)) * nc + j
            vertical = (nr + 1) * nc + i * (nc + 1) + j + (e == 1)
            return np.where((e == 0) | (e == 2), horizontal, vertical)

        i, j = ci[cell], cj[cell]
        ids = np.concatenate([edge_id(i, j, e0), edge_id(i, j, e1)])
        xs = np.concatenate([j + _EDGE_MIDPOINTS[e0, 0], j + _EDGE_MIDPOINTS[e1, 0]])
        ys = np.concatenate([i + _EDGE_MIDPOINTS[e0, 1], i + _EDGE_MIDPOINTS[e1, 1]])
        _, first, index = np.unique(ids, return_index=True, return_inverse=True)
        n = len(first)
        rows_ = -(-n // _SAMPLE_COLUMNS)
        block = (rows_, -(-n // rows_))
        bx = np.zeros(block[0] * block[1], np.float32)
        by = np.zeros_like(bx)
        bx[:n] = xs[first] + (c0 - 1)
        by[:n] = ys[first] + (r0 - 1)
        # Each vertex begins exactly one segment (n equals the number of segments).
        m = len(cell)
        nxt = np.empty(n, np.int64)
        nxt[index[:m]] = index[m:]
        return cls(x=bx.reshape(block), y=by.reshape(block), n=n, nxt=nxt, shape=shape)

    def fill(self, forward: SparseField) -> np.ndarray:
        """The outlines moved by ``forward`` (reference -> frame) and filled, (H, W) bool.

        A pixel is in when its centre is inside (or on) the moved outlines: the scan lines
        are the rows of pixel centres, each segment crosses the rows in
        ``[min(y0, y1), max(y0, y1))``, and a row is filled from ``ceil`` of a crossing
        to ``floor`` of the next wherever the winding number between them is not zero.
        """
        h, w = self.shape
        if self.n == 0:
            return np.zeros((h, w), bool)
        dx, dy = forward.sample(self.x, self.y)
        x = self.x.ravel()[: self.n] + dx.ravel()[: self.n].astype(np.float64)
        y = self.y.ravel()[: self.n] + dy.ravel()[: self.n].astype(np.float64)
        x1, y1 = x[self.nxt], y[self.nxt]
        # The rows each edge crosses, clipped to the image: a row is kept or dropped with
        # all its crossings, so every kept row's winding numbers still add up to zero.
        k0 = np.clip(np.ceil(np.minimum(y, y1)), 0, h).astype(np.int64)
        k1 = np.clip(np.ceil(np.maximum(y, y1)), 0, h).astype(np.int64)
        n = k1 - k0
        edges = np.flatnonzero(n > 0)
        out = np.zeros(h * w, bool)
        if edges.size == 0:
            return out.reshape(h, w)
        n = n[edges]
        ends = np.cumsum(n)
        e = np.repeat(edges, n)
        row = np.repeat(k0[edges] - (ends - n), n) + np.arange(ends[-1])
        xa, ya = x[e], y[e]
        cross = xa + (row - ya) * ((x1[e] - xa) / (y1[e] - ya))
        sense = np.where(y1[e] > ya, 1, -1)
        # Crossings by row, then by x (the rows are integers below h, so the key is exact
        # to far below a pixel); the running winding number is zero at each row's end.
        order = np.argsort(row * (4.0 * w + 8.0) + cross)
        row, cross = row[order], cross[order]
        inside = np.flatnonzero(np.cumsum(sense[order])[:-1] != 0)
        first = np.maximum(np.ceil(cross[inside]), 0).astype(np.int64)
        last = np.minimum(np.floor(cross[inside + 1]), w - 1).astype(np.int64)
        length = last - first + 1
        keep = length > 0
        first, length, span_row = first[keep], length[keep], row[inside][keep]
        if length.size:
            ends = np.cumsum(length)
            start = span_row * w + first - (ends - length)
            out[np.repeat(start, length) + np.arange(ends[-1])] = True
        return out.reshape(h, w)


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
