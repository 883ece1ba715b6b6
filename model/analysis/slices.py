"""The reachable region in a plane and the workspace volume, from a swept joint grid.

The map q -> platform position is known at the grid nodes. Between them it is taken
piecewise linear: every grid cell is split into 6 tetrahedra (Kuhn subdivision, the
diagonal from corner 000 to 111), and each tetrahedron maps linearly onto the
tetrahedron spanned by its corners' computed positions. The workspace is the union of
these image tetrahedra. A plane cuts each of them in a triangle or a quadrilateral; the
union of those polygons is the reachable region in the slice (exact for the
piecewise-linear map, converging to the true region as the grid is refined). Values
(stress, stiffness) are interpolated linearly along the same tetrahedra.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import permutations

import numpy as np
from numba import njit

from ..errors import InvalidRequest

# the 6 Kuhn tetrahedra of the unit cube as corner offsets (4, 3) each
_KUHN = np.array(
    [
        [[0, 0, 0]] + [list(np.sum([np.eye(3, dtype=int)[p[m]] for m in range(r + 1)], axis=0)) for r in range(3)]
        for p in permutations(range(3))
    ]
)
_KUHN = np.array([t if np.linalg.det(t[1:] - t[0]) > 0 else t[[0, 2, 1, 3]] for t in _KUHN])
"""All 6 oriented alike (positive volume in joint space), so image orientations compare."""
_EDGES = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))
AXES = {"x": 0, "y": 1, "z": 2}


def tetrahedra(positions: np.ndarray, valid: np.ndarray, values: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Image tetrahedra of the grid cells whose 8 corners are all ``valid``.

    positions (n1, n2, n3, 3) [m], valid (n1, n2, n3) bool, values (n1, n2, n3, k) or None.
    Returns vertices (T, 4, 3) and vertex values (T, 4, k) (or None).
    """
    n = np.array(valid.shape)
    if positions.shape[:3] != valid.shape or np.any(n < 2):
        raise InvalidRequest("tetrahedra: positions and valid must share a grid shape with >= 2 points per axis")
    cells = np.stack(np.meshgrid(*[np.arange(m - 1) for m in n], indexing="ij"), axis=-1).reshape(-1, 3)
    ok = np.ones(len(cells), dtype=bool)
    for corner in np.ndindex(2, 2, 2):
        c = cells + np.array(corner)
        ok &= valid[c[:, 0], c[:, 1], c[:, 2]]
    cells = cells[ok]
    corners = cells[:, None, None, :] + _KUHN[None, :, :, :]  # (C, 6, 4, 3)
    corners = corners.reshape(-1, 4, 3)
    verts = positions[corners[..., 0], corners[..., 1], corners[..., 2]]
    vals = None if values is None else values[corners[..., 0], corners[..., 1], corners[..., 2]]
    return verts, vals


def signed_volumes(verts: np.ndarray) -> np.ndarray:
    """Signed volumes (T,) [m^3] of tetrahedra (T, 4, 3)."""
    e = verts[:, 1:] - verts[:, :1]
    return np.linalg.det(e) / 6.0


@dataclass(frozen=True)
class Slice:
    """Cut of the piecewise-linear workspace by the plane ``axis = offset``."""

    axis: int
    """0, 1 or 2: the plane is x = offset, y = offset or z = offset."""
    offset: float
    """[m]"""
    polygons: tuple[np.ndarray, ...]
    """Convex polygons (P, 2) in the plane's in-plane coordinates [m], counter-clockwise."""
    values: tuple[np.ndarray, ...]
    """Interpolated values (P, k) at each polygon's vertices."""

    @property
    def plane_axes(self) -> tuple[int, int]:
        """World axes of the in-plane coordinates (u, v)."""
        return tuple(a for a in range(3) if a != self.axis)  # type: ignore[return-value]

    @property
    def area(self) -> float:
        """Area of the union [m^2] (overlaps counted once) by rasterisation at 0.25 mm."""
        if not self.polygons:
            return 0.0
        pts = np.concatenate(self.polygons)
        lo, hi = pts.min(0), pts.max(0)
        h = 0.25e-3
        mask, _, _ = rasterize(self, lo, hi, h)
        return float(mask.sum()) * h * h


def cut(verts: np.ndarray, vals: np.ndarray | None, axis: int, offset: float) -> Slice:
    """Intersect image tetrahedra (T, 4, 3) with the plane ``x[axis] = offset``."""
    d = verts[..., axis] - offset
    hit = np.flatnonzero((d.min(axis=1) < 0) & (d.max(axis=1) > 0))
    keep = [a for a in range(3) if a != axis]
    if hit.size == 0:
        return Slice(axis=axis, offset=float(offset), polygons=(), values=())
    ea, eb = np.array(_EDGES).T
    V, D = verts[hit][:, :, keep], d[hit]  # (H, 4, 2), (H, 4)
    da, db = D[:, ea], D[:, eb]  # (H, 6) each
    crosses = ((da < 0) != (db < 0)) & (da != db)
    s = np.where(crosses, da / np.where(crosses, da - db, 1.0), 0.0)[..., None]  # (H, 6, 1)
    pts = V[:, ea] + s * (V[:, eb] - V[:, ea])  # (H, 6, 2): the crossings of every edge
    n = crosses.sum(axis=1)
    centre = (pts * crosses[..., None]).sum(axis=1) / np.maximum(n, 1)[:, None]
    angle = np.where(crosses, np.arctan2(pts[..., 1] - centre[:, 1:2], pts[..., 0] - centre[:, :1]), np.inf)
    order = np.argsort(angle, axis=1)  # counter-clockwise, the non-crossing edges last
    pts = np.take_along_axis(pts, order[..., None], axis=1)
    if vals is not None:
        W = vals[hit]  # (H, 4, k)
        pv = np.take_along_axis(W[:, ea] + s * (W[:, eb] - W[:, ea]), order[..., None], axis=1)
    polys: list[np.ndarray] = []
    pvals: list[np.ndarray] = []
    for i in np.flatnonzero(n >= 3):
        polys.append(pts[i, : n[i]])
        pvals.append(pv[i, : n[i]] if vals is not None else np.zeros((n[i], 0)))
    return Slice(axis=axis, offset=float(offset), polygons=tuple(polys), values=tuple(pvals))


def rasterize(sl: Slice, lo: np.ndarray, hi: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Union of the slice's polygons on a pixel grid: (mask (nv, nu), u centres, v centres).

    A pixel is inside when its centre lies in some polygon (on an edge counts as inside).
    """
    u = np.arange(lo[0] + spacing / 2, hi[0], spacing)
    v = np.arange(lo[1] + spacing / 2, hi[1], spacing)
    mask = np.zeros((v.size, u.size), dtype=np.bool_)
    if sl.polygons and u.size and v.size:
        counts = np.array([len(P) for P in sl.polygons], dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        _fill_convex(np.concatenate(sl.polygons).astype(float), starts, counts, u, v, mask)
    return mask, u, v


@njit(cache=True)
def _fill_convex(points, starts, counts, u, v, mask):  # pragma: no cover - numba
    """Set the pixels (centres ``u`` x ``v``) inside each convex counter-clockwise polygon.
    Compiled (hand-written): a figure rasterises thousands of small polygons per plane, and
    OpenCV's fill also paints the outline's pixels, which would grow every region by one."""
    nu, nv = u.size, v.size
    for p in range(starts.size):
        s, m = starts[p], counts[p]
        x0, x1, y0, y1 = np.inf, -np.inf, np.inf, -np.inf
        for a in range(m):
            x0, x1 = min(x0, points[s + a, 0]), max(x1, points[s + a, 0])
            y0, y1 = min(y0, points[s + a, 1]), max(y1, points[s + a, 1])
        i0, i1 = np.searchsorted(u, x0), np.searchsorted(u, x1)
        j0, j1 = np.searchsorted(v, y0), np.searchsorted(v, y1)
        for j in range(j0, min(j1, nv)):
            for i in range(i0, min(i1, nu)):
                if mask[j, i]:
                    continue
                inside = True
                for a in range(m):
                    px, py = points[s + a, 0], points[s + a, 1]
                    b = a + 1 if a + 1 < m else 0
                    qx, qy = points[s + b, 0], points[s + b, 1]
                    if (qx - px) * (v[j] - py) - (qy - py) * (u[i] - px) < 0:
                        inside = False
                        break
                if inside:
                    mask[j, i] = True


def workspace_volume(verts: np.ndarray) -> tuple[float, float]:
    """(volume [m^3], share of folded tetrahedra) of the piecewise-linear workspace.

    The volume is the sum of |tetrahedron volumes|: the volume of the union when the map
    is one-to-one, which the second figure checks locally (the share of tetrahedra whose
    orientation differs from the majority; 0 means no fold at grid resolution).
    """
    if len(verts) == 0:
        return 0.0, 0.0
    vol = signed_volumes(verts)
    major = np.sign(np.sum(np.sign(vol))) or 1.0
    return float(np.abs(vol).sum()), float(np.mean(np.sign(vol) == -major))
