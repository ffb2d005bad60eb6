"""Build ``mrc/phantom/data/liver_tace_dataset1.npz`` from the Ambrosini liver TACE case.

Run once, by a developer, from the repository root::

    python -m mrc.phantom._build_data /work/shared/data/liver-tace-ambrosini

The package never reads the shared folder at run time: realistic mode
(``make_phantom(realistic=True)``) reads only the small npz written here, through
:mod:`importlib.resources`. The script also copies the dataset's ``LICENSE.txt`` next to
the npz as ``LICENSE-liver-tace-ambrosini.txt``.

What the npz holds (all in 1024 x 1024 fluoroscopy detector pixels, origin top-left):

``nodes`` : ndarray, shape (N, 2), float32
    The 3D hepatic arterial tree nodes projected onto the detector, ``(x, y)``.
``edges`` : ndarray, shape (E, 2), int32
    Undirected tree edges ``(i, j)`` with ``i < j``.
``radius`` : ndarray, shape (N,), float32
    Vessel radius at each node, projected to detector pixels (3DRA radius in voxels times
    the voxel size, times the perspective magnification, over the detector pixel size).
``root`` : int
    Index of the root node (the catheter entry).
``catheter_centroid`` : ndarray, shape (74, 2), float32
    Centroid ``(x, y)`` of the catheter centerline in each of the 74 fluoroscopy frames.
``pixel_size_mm`` : float
    Detector pixel size, 0.25355859375 mm.

Projection (dataset SOURCE.md): ``uv = CArmProjection @ WorldToCArm @ Rigid @ PixelToMM @
[x, y, z, 1]``; ``uv[:2] / uv[3]`` is in mm, divided by the pixel size it gives detector
pixels.

References
----------
P. Ambrosini et al., "Continuous roadmapping in liver TACE procedures using 2D-3D
catheter-based registration", IJCARS 10 (2015) 1357-1370; "A hidden Markov model for 3D
catheter tip tracking with 2D X-ray catheterization sequence and 3D rotational
angiography", IEEE TMI 36(3) (2017) 757-768.
"""

from __future__ import annotations

import pathlib
import shutil
import sys

import numpy as np

__all__ = ["build"]

_PIXEL_SIZE_MM = 0.25355859375


def _read_matrix(path: pathlib.Path, name: str) -> np.ndarray:
    lines = path.read_text().splitlines()
    for i, line in enumerate(lines):
        if line.strip() == f"# {name}":
            rows = [[float(v) for v in lines[i + 1 + k].split()] for k in range(4)]
            return np.array(rows, dtype=np.float64)
    raise ValueError(f"{path}: no matrix {name!r}")


def _read_tree(path: pathlib.Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    lines = path.read_text().splitlines()
    n = int(lines[0])
    root = int(lines[1])
    xyz = np.empty((n, 3))
    rad = np.empty(n)
    edges = set()
    for i in range(n):
        vals = [float(v) for v in lines[2 + 2 * i].strip().strip(";").split(";")]
        xyz[i] = vals[:3]
        rad[i] = vals[6]
        for v in lines[3 + 2 * i].strip().strip(";").split(";"):
            if v.strip():
                j = int(v)
                edges.add((min(i, j), max(i, j)))
    return xyz, rad, np.array(sorted(edges), dtype=np.int32), root


def build(source: str | pathlib.Path, out_dir: str | pathlib.Path | None = None) -> pathlib.Path:
    """Project the 3D tree and the catheter trajectory and write the package npz.

    Parameters
    ----------
    source : str or Path
        The ``liver-tace-ambrosini`` folder (holding ``dataset1/`` and ``LICENSE.txt``).
    out_dir : str or Path, optional
        Where to write; default ``mrc/phantom/data`` next to this file.

    Returns
    -------
    Path
        The npz written.

    Notes
    -----
    Convention: points are (x, y) in detector pixels, origin at the top-left pixel centre.
    """
    source = pathlib.Path(source)
    ds = source / "dataset1"
    out = pathlib.Path(out_dir) if out_dir else pathlib.Path(__file__).parent / "data"
    out.mkdir(parents=True, exist_ok=True)

    pixel_to_mm = _read_matrix(ds / "3dra" / "3dra_0001_info.txt", "m_3DRAPixelToMM")
    rigid = _read_matrix(ds / "fusion" / "3dra_0001_0000_fusion.txt",
                         "m_RigidTransform3DInWorldCS[0]")
    tf = ds / "fluoro" / "infoFluoroTransformations.txt"
    world_to_carm = _read_matrix(tf, "m_WorldToCArm")
    projection = _read_matrix(tf, "m_CArmProjection")

    tree_file = ds / "3dra" / "3dra_0001_3.0_vesselsStructCenterline.txt"
    xyz, rad_vox, edges, root = _read_tree(tree_file)
    homog = np.c_[xyz, np.ones(len(xyz))].T
    world = world_to_carm @ rigid @ pixel_to_mm @ homog
    uv = projection @ world
    nodes = (uv[:2] / uv[3]).T / _PIXEL_SIZE_MM
    # Perspective magnification of each node: uv[3] = SDD - depth, so 1113 / uv[3].
    magnification = projection[0, 0] / uv[3]
    voxel_mm = abs(pixel_to_mm[0, 0])
    radius = rad_vox * voxel_mm * magnification / _PIXEL_SIZE_MM

    centroids = []
    for k in range(74):
        pts = np.loadtxt(ds / "fluoro" / "centerlines" / f"{k:04d}_3.0_catheterCenterline.txt")
        centroids.append(pts.reshape(-1, 2).mean(axis=0))

    path = out / "liver_tace_dataset1.npz"
    tmp = out / "liver_tace_dataset1.tmp.npz"
    np.savez_compressed(
        tmp,
        nodes=nodes.astype(np.float32),
        edges=edges,
        radius=radius.astype(np.float32),
        root=np.int32(root),
        catheter_centroid=np.array(centroids, dtype=np.float32),
        pixel_size_mm=np.float64(_PIXEL_SIZE_MM),
    )
    tmp.replace(path)
    shutil.copyfile(source / "LICENSE.txt", out / "LICENSE-liver-tace-ambrosini.txt")
    return path


if __name__ == "__main__":
    print(build(sys.argv[1] if len(sys.argv) > 1 else "/work/shared/data/liver-tace-ambrosini"))
