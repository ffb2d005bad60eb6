"""Anatomy of the phantom, rendered once as attenuation layers in reference space.

Every layer is a line-integral attenuation map ``mu`` (arbitrary units, transmitted
intensity ``I = I0 exp(-sum mu)``), so attenuating structures (contrasted vessels, bone,
catheter) come out dark, lung bright (MONOCHROME2 display). Moving layers live on a canvas
padded by ``pad`` pixels on every side so that tissue moving into the field of view exists.
Lengths are drawn in "512-pixel units" and multiplied by ``scale = size / 512`` so a 1024
phantom has the same anatomy at half the pixel spacing.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["Diaphragm", "VesselTree", "render_ribs", "render_static", "render_tissue",
           "render_tree", "render_tree_profile", "synthetic_tree", "tree_from_graph"]

_SS = 4  # supersampling factor of the vessel and catheter rasterisation
_SHIFT = 4  # fractional bits of the fixed-point coordinates given to cv2.line


@dataclass(frozen=True)
class Diaphragm:
    """Two parabolic domes joined by a smooth minimum (the more cranial one wins).

    Attributes
    ----------
    apex_x, apex_y : ndarray, shape (2,)
        Dome apices (x, y) in canvas pixels (right hemidiaphragm on the image left).
    curvature : ndarray, shape (2,)
        ``y = apex_y + curvature (x - apex_x)**2`` per dome.
    softness : float
        Pixels of the smooth minimum.
    """

    apex_x: np.ndarray
    apex_y: np.ndarray
    curvature: np.ndarray
    softness: float

    def y_at(self, x: np.ndarray) -> np.ndarray:
        """Canvas row of the diaphragm at canvas columns ``x``; same shape as ``x``."""
        x = np.asarray(x, dtype=np.float64)
        domes = self.apex_y[:, None] + self.curvature[:, None] * (
            x.ravel()[None, :] - self.apex_x[:, None]) ** 2
        s = self.softness
        lo = domes.min(axis=0)
        y = lo - s * np.log(np.exp(-(domes - lo) / s).sum(axis=0))
        return y.reshape(x.shape)


@dataclass(frozen=True)
class VesselTree:
    """A vessel tree as tapered polylines plus the catheter path.

    Attributes
    ----------
    segments : list of (ndarray (n, 2), ndarray (n,))
        Centerline points (x, y) in canvas pixels and the radius at each point.
    catheter : ndarray, shape (m, 2)
        Catheter centerline (x, y) in canvas pixels.
    """

    segments: list[tuple[np.ndarray, np.ndarray]]
    catheter: np.ndarray


def smooth_noise(rng: np.random.Generator, shape: tuple[int, int], sigma: float) -> np.ndarray:
    """Gaussian-smoothed white noise of unit standard deviation, shape ``shape``, float32.

    Large scales are drawn on a coarse grid and upsampled (cheap and equivalent).
    """
    h, w = shape
    factor = max(1, int(sigma // 2))
    hs, ws = h // factor + 8, w // factor + 8
    n = rng.standard_normal((hs, ws)).astype(np.float32)
    n = cv2.GaussianBlur(n, (0, 0), sigma / factor, borderType=cv2.BORDER_REFLECT_101)
    if factor > 1:
        n = cv2.resize(n, (ws * factor, hs * factor), interpolation=cv2.INTER_CUBIC)
    n = n[:h, :w]
    return ((n - n.mean()) / max(float(n.std()), 1e-6)).astype(np.float32)


def render_tissue(rng: np.random.Generator, shape: tuple[int, int], scale: float,
                  diaphragm: Diaphragm, body_center_x: float) -> np.ndarray:
    """Soft-tissue attenuation: body, liver, lung above the diaphragm, multi-scale texture.

    Parameters
    ----------
    rng : numpy.random.Generator
    shape : (int, int)
        Canvas ``(Hp, Wp)``.
    scale : float
        ``size / 512``.
    diaphragm : Diaphragm
    body_center_x : float
        Canvas column of the body midline.

    Returns
    -------
    ndarray, shape (Hp, Wp), float32
    """
    h, w = shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    ydia = diaphragm.y_at(np.arange(w, dtype=np.float64)).astype(np.float32)[None, :]
    below = ys - ydia
    lung = 1.0 / (1.0 + np.exp(np.clip(below / (2.5 * scale), -40, 40)))
    liver = (1.0 - lung) / (1.0 + np.exp(np.clip((xs - body_center_x) / (25 * scale), -40, 40)))
    body = np.exp(-(((xs - body_center_x) / (0.55 * w)) ** 2))
    mu = 0.85 + 0.2 * body + 0.12 * liver - 0.5 * lung
    texture = np.zeros(shape, np.float32)
    for sigma, amp in ((1.6, 0.04), (3.0, 0.065), (6.0, 0.055), (12.0, 0.04), (28.0, 0.05)):
        texture += amp * smooth_noise(rng, shape, sigma * scale)
    # Lung markings: finer and stronger texture above the diaphragm.
    texture += (0.03 * lung) * smooth_noise(rng, shape, 2.0 * scale)
    return (mu + texture).astype(np.float32)


def _fixed_point(pts: np.ndarray) -> np.ndarray:
    """Canvas points ``(n, 2)`` as OpenCV fixed-point coordinates of the supersampled canvas.

    Convention: a canvas pixel centre ``(x, y)`` maps to the centre of its ``_SS x _SS``
    block, in units of ``1 / 2**_SHIFT`` supersampled pixels (``shift=_SHIFT`` in cv2).
    """
    one = 1 << _SHIFT
    return np.round(pts * _SS * one + (_SS - 1) / 2 * one).astype(np.int64)


def _thin_first(tree: VesselTree) -> list[int]:
    """Segment indices by increasing mean radius: a parent drawn last wins at a junction."""
    return sorted(range(len(tree.segments)), key=lambda i: float(tree.segments[i][1].mean()))


def _draw_polyline_tapered(canvas: np.ndarray, pts: np.ndarray, radii: np.ndarray,
                           value: int | np.ndarray) -> None:
    p = _fixed_point(pts)
    values = np.broadcast_to(np.asarray(value), (len(pts),))
    for i in range(len(pts) - 1):
        r = 0.5 * (radii[i] + radii[i + 1])
        thickness = max(1, round(2 * r * _SS))
        cv2.line(canvas, (int(p[i, 0]), int(p[i, 1])), (int(p[i + 1, 0]), int(p[i + 1, 1])),
                 int(values[i]), thickness=thickness, lineType=cv2.LINE_8, shift=_SHIFT)


def render_tree(tree: VesselTree, shape: tuple[int, int], scale: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rasterise the vessel tree and the catheter with 4x supersampling.

    Parameters
    ----------
    tree : VesselTree
    shape : (int, int)
        Canvas ``(Hp, Wp)``.
    scale : float
        ``size / 512``.

    Returns
    -------
    coverage : ndarray, shape (Hp, Wp), float32
        Fraction of each pixel covered by a vessel (the mask is ``coverage >= 0.5``).
    thickness : ndarray, shape (Hp, Wp), float32
        Relative attenuation of the contrasted lumen (thicker vessels darker).
    catheter : ndarray, shape (Hp, Wp), float32
        Fraction of each pixel covered by the catheter.

    Notes
    -----
    Convention: points are (x, y) in canvas pixels, origin at the top-left pixel centre.
    """
    h, w = shape
    big = (h * _SS, w * _SS)
    cov = np.zeros(big, np.uint8)
    thick = np.zeros(big, np.uint8)
    r_max = 5.0 * scale
    for i in _thin_first(tree):
        pts, radii = tree.segments[i]
        _draw_polyline_tapered(cov, pts, radii, 255)
        level = np.round(255 * (0.35 + 0.65 * np.clip(radii / r_max, 0, 1))).astype(np.int64)
        _draw_polyline_tapered(thick, pts, radii, level)
    cath = np.zeros(big, np.uint8)
    cr = np.full(len(tree.catheter), 0.9 * scale)
    _draw_polyline_tapered(cath, tree.catheter, cr, 255)

    def down(a: np.ndarray) -> np.ndarray:
        return cv2.resize(a, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0

    thickness = cv2.GaussianBlur(down(thick), (0, 0), 0.6 * scale)
    return down(cov), thickness, down(cath)


def _curved_branch(rng: np.random.Generator, start: np.ndarray, angle: float, length: float,
                   r0: float, r1: float, scale: float) -> tuple[np.ndarray, np.ndarray, float]:
    n = max(4, int(length / (4 * scale)))
    step = length / n
    pts = [np.asarray(start, np.float64)]
    a = angle
    turn = rng.normal(0.0, 0.03)
    for _ in range(n):
        a += turn + rng.normal(0.0, 0.05)
        pts.append(pts[-1] + step * np.array([np.cos(a), np.sin(a)]))
    pts_a = np.array(pts)
    return pts_a, np.linspace(r0, r1, len(pts_a)), a


def synthetic_tree(rng: np.random.Generator, *, root: np.ndarray, scale: float,
                   diaphragm: Diaphragm, fov_center: np.ndarray, fov_radius: float,
                   pad: float) -> VesselTree:
    """A hepatic-artery-like tree: trunk plus Murray-law bifurcations down to 1.5 px.

    The common hepatic artery leaves the coeliac origin towards the image left (patient
    right), gives the gastroduodenal artery downwards and continues as the proper hepatic
    artery up into the liver, which splits into right and left hepatic arteries; every
    branch then bifurcates (``r^3 = r1^3 + r2^3``) until the radius drops below 1.5 px.

    Parameters
    ----------
    rng : numpy.random.Generator
    root : ndarray, shape (2,)
        Canvas (x, y) of the trunk origin (coeliac region).
    scale : float
        ``size / 512``.
    diaphragm : Diaphragm
        Branches stop below it.
    fov_center, fov_radius
        Frame-coordinate collimator circle; branches stop near its edge.
    pad : float
        Canvas padding (canvas = frame + pad).

    Returns
    -------
    VesselTree
        Radii taper from about 4.5 px (512 scale) to 1.5 px; the catheter runs up the aorta,
        along the common and proper hepatic arteries into the right hepatic artery.
    """
    segments: list[tuple[np.ndarray, np.ndarray]] = []
    r_min = 1.5 * scale
    center = np.asarray(fov_center, np.float64) + pad
    x_max = float(root[0]) + 40 * scale

    def clip(pts: np.ndarray) -> int:
        ok = (np.hypot(pts[:, 0] - center[0], pts[:, 1] - center[1]) < fov_radius - 8 * scale)
        ok &= pts[:, 1] > diaphragm.y_at(pts[:, 0]) + 14 * scale
        ok &= pts[:, 0] < x_max
        return int(np.argmin(ok)) if not ok.all() else len(pts)

    def add(start: np.ndarray, angle: float, length: float, r0: float, r1: float
            ) -> tuple[np.ndarray, float, bool]:
        pts, radii, end_angle = _curved_branch(rng, start, angle, length, r0, r1, scale)
        cut = clip(pts)
        if cut >= 2:
            segments.append((pts[:cut], radii[:cut]))
        return pts[: max(cut, 1)], end_angle, cut == len(pts)

    def grow(start: np.ndarray, angle: float, r: float, depth: int) -> None:
        length = r * rng.uniform(9.0, 14.0) + 14 * scale
        pts, end_angle, whole = add(start, angle, length, r, 0.9 * r)
        if not whole or depth >= 7:
            return
        r_end = 0.9 * r
        r1 = r_end * rng.uniform(0.72, 0.88)
        r2 = max(r_end ** 3 - r1 ** 3, 0.0) ** (1.0 / 3.0)
        sign = 1.0 if rng.uniform() < 0.5 else -1.0
        for rc, da in ((r1, sign * rng.uniform(0.15, 0.4)), (r2, -sign * rng.uniform(0.4, 0.8))):
            if rc >= r_min:
                grow(pts[-1], end_angle + da, rc, depth + 1)

    root = np.asarray(root, np.float64)
    s = scale
    cha, _, _ = add(root, np.pi + rng.uniform(-0.2, 0.05), rng.uniform(45, 60) * s,
                        4.6 * s, 4.3 * s)
    # Gastroduodenal artery, downwards from the end of the common hepatic artery.
    grow(cha[-1], 0.5 * np.pi + rng.uniform(-0.3, 0.1), 2.6 * s, 2)
    pha, _, _ = add(cha[-1], np.pi + rng.uniform(0.75, 1.0), rng.uniform(35, 50) * s,
                        4.2 * s, 4.0 * s)
    rha_angle = np.pi + rng.uniform(0.35, 0.6)
    lha_angle = 1.5 * np.pi + rng.uniform(0.1, 0.4)
    rha, a_rha, _ = add(pha[-1], rha_angle, rng.uniform(35, 45) * s, 3.6 * s, 3.3 * s)
    grow(rha[-1], a_rha + rng.uniform(-0.5, -0.2), 2.8 * s, 1)
    grow(rha[-1], a_rha + rng.uniform(0.2, 0.5), 2.5 * s, 1)
    grow(pha[-1], lha_angle, 3.0 * s, 1)

    # Catheter: up the aorta beside the origin, then along CHA, PHA and into the RHA.
    aorta_x = root[0] + 10 * scale
    ys = np.linspace(root[1] + 2 * pad + 200 * scale, root[1] + 14 * scale, 40)
    aorta = np.stack([np.full_like(ys, aorta_x), ys], axis=-1)
    turn = np.array([[root[0] + 6 * scale, root[1] + 5 * scale]])
    catheter = np.concatenate([aorta, turn, cha, pha[1:], rha[1: max(2, len(rha) * 2 // 3)]])
    return VesselTree(segments, catheter)


def tree_from_graph(nodes: np.ndarray, edges: np.ndarray, radius: np.ndarray, root: int,
                    tip: int, scale: float) -> VesselTree:
    """A vessel tree from a projected centerline graph (realistic mode).

    Parameters
    ----------
    nodes : ndarray, shape (N, 2)
        Canvas (x, y) of the graph nodes.
    edges : ndarray, shape (E, 2), int
    radius : ndarray, shape (N,)
        Radius at each node, canvas pixels (clipped to 1.5-5 px at 512 scale).
    root, tip : int
        The catheter runs along the graph path from ``root`` to ``tip``.
    scale : float

    Returns
    -------
    VesselTree
    """
    r = np.clip(radius, 1.5 * scale, 5.0 * scale)
    segments = [(nodes[[i, j]].astype(np.float64), r[[i, j]].astype(np.float64))
                for i, j in edges]
    adj: dict[int, list[int]] = {}
    for i, j in edges:
        adj.setdefault(int(i), []).append(int(j))
        adj.setdefault(int(j), []).append(int(i))
    parent = {root: -1}
    queue = [root]
    while queue:
        u = queue.pop(0)
        for v in adj.get(u, []):
            if v not in parent:
                parent[v] = u
                queue.append(v)
    path = []
    u = tip if tip in parent else root
    while u != -1:
        path.append(u)
        u = parent[u]
    catheter = nodes[path[::-1]].astype(np.float64)
    lead = catheter[0] + np.array([[0.0, 300.0 * scale], [0.0, 150.0 * scale]])
    return VesselTree(segments, np.concatenate([lead, catheter]))


def render_ribs(rng: np.random.Generator, shape: tuple[int, int], scale: float,
                spine_x: float, top: float) -> np.ndarray:
    """Posterior ribs: curved bone bands (denser cortex) on both sides of the spine.

    Parameters
    ----------
    rng : numpy.random.Generator
    shape : (int, int)
        Canvas ``(Hp, Wp)``.
    scale : float
    spine_x : float
        Canvas column of the spine.
    top : float
        Canvas row of the first rib.

    Returns
    -------
    ndarray, shape (Hp, Wp), float32
    """
    w = shape[1]
    outer = np.zeros(shape, np.float32)
    inner = np.zeros(shape, np.float32)
    spacing = rng.uniform(52, 60) * scale
    width = rng.uniform(15, 19) * scale
    for k in range(7):
        y0 = top + k * spacing
        for side in (-1.0, 1.0):
            xs = np.linspace(0.0, 0.75 * w, 60)
            # Posterior ribs rise from the spine, then curve down laterally.
            ys = y0 - 0.35 * xs * 0.4 + 0.0011 / scale * xs ** 2 + rng.normal(0, 2 * scale)
            pts = np.stack([spine_x + side * (xs + 30 * scale), ys], axis=-1)
            p = np.round(pts * 16).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(outer, [p], False, 1.0, thickness=max(1, round(width)),
                          lineType=cv2.LINE_AA, shift=4)
            cv2.polylines(inner, [p], False, 1.0, thickness=max(1, round(0.6 * width)),
                          lineType=cv2.LINE_AA, shift=4)
    mu = 0.055 * outer - 0.025 * inner
    return cv2.GaussianBlur(mu, (0, 0), 2.5 * scale)


def render_static(rng: np.random.Generator, shape: tuple[int, int], scale: float,
                  spine_x: float, pixel_spacing_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Structures that do not breathe: spine, table edge, radiopaque ruler markers.

    Parameters
    ----------
    rng : numpy.random.Generator
    shape : (int, int)
        Frame ``(H, W)``.
    scale : float
    spine_x : float
        Frame column of the spine.
    pixel_spacing_mm : float
        Ruler markers every 10 mm.

    Returns
    -------
    mu : ndarray, shape (H, W), float32
    static_mask : ndarray, shape (H, W), bool
        Where a static structure makes the image (spine band, table edge, markers).
    """
    h, w = shape
    mu = np.zeros(shape, np.float32)
    xs = np.arange(w, dtype=np.float32)
    half = rng.uniform(28, 33) * scale
    mu += (0.10 * np.exp(-(((xs - spine_x) / (1.6 * half)) ** 2)))[None, :]
    body_h = rng.uniform(33, 38) * scale
    disc = 7 * scale
    y = rng.uniform(-body_h, 0)
    bodies = np.zeros(shape, np.float32)
    rims = np.zeros(shape, np.float32)
    while y < h:
        x0, x1 = round((spine_x - half) * 16), round((spine_x + half) * 16)
        y0, y1 = round(y * 16), round((y + body_h) * 16)
        cv2.rectangle(bodies, (x0, y0), (x1, y1), 1.0, -1, cv2.LINE_AA, 4)
        cv2.rectangle(rims, (x0, y0), (x1, y1), 1.0, max(1, round(2.5 * scale)), cv2.LINE_AA, 4)
        for side in (-1, 1):
            c = (round((spine_x + side * 0.6 * half) * 16), round((y + 0.4 * body_h) * 16))
            axes = (round(5 * scale * 16), round(8 * scale * 16))
            cv2.ellipse(rims, c, axes, 0, 0, 360, 1.0, max(1, round(2 * scale)),
                        cv2.LINE_AA, 4)
        y += body_h + disc
    mu += cv2.GaussianBlur(0.12 * bodies + 0.1 * rims, (0, 0), 1.2 * scale)
    static = np.zeros(shape, np.uint8)
    static[:, max(0, int(spine_x - 1.8 * half)):int(spine_x + 1.8 * half) + 1] = 1

    table_x = rng.uniform(0.1, 0.14) * w
    step = 1.0 / (1.0 + np.exp(np.clip((xs - table_x) / (0.8 * scale), -40, 40)))
    mu += (0.06 * step)[None, :]
    mu += (0.08 * np.exp(-(((xs - table_x) / (1.5 * scale)) ** 2)))[None, :]
    static[:, max(0, int(table_x - 8 * scale)):int(table_x + 8 * scale) + 1] = 1

    ruler_x = rng.uniform(0.8, 0.84) * w
    pitch = 10.0 / pixel_spacing_mm
    markers = np.zeros(shape, np.float32)
    for k in range(int(h / pitch) + 1):
        c = (round(ruler_x * 16), round((k + 0.5) * pitch * 16))
        cv2.circle(markers, c, round(2.5 * scale * 16), 1.0, -1, cv2.LINE_AA, 4)
        big = 5 if k % 5 == 0 else 3
        cv2.line(markers, (round((ruler_x + 6 * scale) * 16), c[1]),
                 (round((ruler_x + (6 + 3 * big) * scale) * 16), c[1]), 1.0,
                 max(1, round(1.5 * scale)), cv2.LINE_AA, 4)
    mu += 0.5 * cv2.GaussianBlur(markers, (0, 0), 0.7 * scale)
    static[:, max(0, int(ruler_x - 8 * scale)):int(ruler_x + 30 * scale) + 1] = 1
    return mu.astype(np.float32), static.astype(bool)


def _path_length(polylines: list[tuple[np.ndarray, np.ndarray]], big: tuple[int, int]
                 ) -> np.ndarray:
    """Chord length through the nearest tube, supersampled pixels, shape ``big``."""
    centre = np.full(big, 255, np.uint8)
    rad = np.zeros(big, np.float32)
    for pts, radii in polylines:
        p = _fixed_point(pts)
        for i in range(len(pts) - 1):
            a, b = (int(p[i, 0]), int(p[i, 1])), (int(p[i + 1, 0]), int(p[i + 1, 1]))
            cv2.line(centre, a, b, 0, thickness=1, lineType=cv2.LINE_8, shift=_SHIFT)
            r = float(0.5 * (radii[i] + radii[i + 1]) * _SS)
            cv2.line(rad, a, b, r, thickness=1, lineType=cv2.LINE_8, shift=_SHIFT)
    if not (centre == 0).any():
        return np.zeros(big, np.float32)
    dist, labels = cv2.distanceTransformWithLabels(centre, cv2.DIST_L2, 5,
                                                   labelType=cv2.DIST_LABEL_PIXEL)
    on = centre == 0
    lut = np.zeros(int(labels.max()) + 1, np.float32)
    lut[labels[on]] = rad[on]
    r_near = lut[labels]
    return 2.0 * np.sqrt(np.maximum(r_near * r_near - dist * dist, 0.0)).astype(np.float32)


def render_tree_profile(tree: VesselTree, shape: tuple[int, int], scale: float,
                        catheter_radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lumen path lengths of the tree and the catheter as round tubes (real-background mode).

    A contrast-filled vessel of radius ``r`` attenuates along its chord, ``2 sqrt(r^2 - d^2)``
    at distance ``d`` from its centreline: darkest on the axis, fading to its edge, as in a
    real angiogram. Rasterised with 4x supersampling (the footprint is that of
    :func:`render_tree`).

    Parameters
    ----------
    tree : VesselTree
    shape : (int, int)
        Canvas ``(Hp, Wp)``.
    scale : float
        ``size / 512``.
    catheter_radius : float
        Catheter radius, canvas pixels.

    Returns
    -------
    vessels : ndarray, shape (Hp, Wp), float32
        Chord length through the lumen, pixels (0 off the tree).
    catheter : ndarray, shape (Hp, Wp), float32
        Chord length through the catheter, pixels.
    catheter_coverage : ndarray, shape (Hp, Wp), float32
        Fraction of each pixel covered by the catheter (its mask is ``>= 0.5``).
    """
    del scale  # the radii are already in canvas pixels
    h, w = shape
    big = (h * _SS, w * _SS)
    vessels = _path_length([tree.segments[i] for i in _thin_first(tree)], big)
    cath_r = np.full(len(tree.catheter), float(catheter_radius))
    catheter = _path_length([(tree.catheter, cath_r)], big)

    def down(a: np.ndarray) -> np.ndarray:
        return cv2.resize(a, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)

    return (down(vessels) / _SS, down(catheter) / _SS,
            down((catheter > 0).astype(np.float32)))
