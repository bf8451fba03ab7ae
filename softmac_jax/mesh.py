"""Host-side triangle meshes for the cloth simulator: builders, loading, validation.

Everything here is plain numpy and runs once on the host, before anything is traced.
:func:`build_topology` derives the static tables the cloth step needs (edges, hinge
quadruples, per-triangle rest frames, lumped vertex areas) and :func:`validate_mesh`
rejects meshes the simulator cannot handle.

Procedural builders:

* :func:`grid` -- a rectangular sheet of ``nx × ny`` vertices (the towel of the
  push-towel task: 12 × 12 vertices, 242 faces, 0.5 m × 0.5 m).
* :func:`hex_disc` -- a disc of concentric rings, ring ``r`` holding ``6 r`` vertices
  (the tortilla of the taco task: 8 rings, 217 vertices, 384 faces).  Vertex 0 is the
  centre; ring ``r`` starts at index ``1 + 3 r (r - 1)`` on the ``+z`` axis and walks
  towards ``+x``, so on the 8-ring disc 169 / 181 / 193 / 205 are the ``+z / +x / -z /
  -x`` rim points, matching the attachment indices of the taco task.
* :func:`mobius` -- a Möbius strip (non-orientable: the cloth step needs no consistent winding).

Meshes from files go through :func:`load_mesh` (trimesh, OBJ/PLY/..., loaded with
``process=False`` so the vertex order of the file is kept: attachment indices refer to
it).
"""

from __future__ import annotations

import dataclasses
from collections import defaultdict

import numpy as np

# Triangles whose area is below this fraction of (mean edge length)^2 are degenerate.
DEGENERATE_AREA_RTOL = 1e-10


@dataclasses.dataclass(frozen=True)
class ClothMesh:
    """A triangle mesh on the host (numpy, float64 / int64).

    Attributes:
      vertices: (n_vertices, 3) rest (and initial) positions [m].
      faces:    (n_faces, 3) vertex indices of each triangle.
    """

    vertices: np.ndarray
    faces: np.ndarray

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    def transformed(self, scale=1.0, translation=(0.0, 0.0, 0.0)) -> "ClothMesh":
        """The mesh scaled about the origin, then translated [m]."""
        v = np.asarray(self.vertices, np.float64) * np.asarray(scale, np.float64)
        return ClothMesh(v + np.asarray(translation, np.float64), self.faces)


@dataclasses.dataclass(frozen=True)
class Topology:
    """Static tables derived from a mesh (numpy), built once by :func:`build_topology`.

    Attributes:
      edges:       (n_edges, 2) unique undirected edges, sorted vertex pairs.
      hinges:      (n_hinges, 4) interior edges as (x0, x1, x2, x3): the edge x0-x1,
                   x2 opposite in one face, x3 opposite in the other.  Triangles
                   (x0, x1, x2) and (x1, x0, x3) are consistently oriented whatever the
                   stored winding, so non-orientable meshes work.
      tri_dm_inv:  (n_faces, 2, 2) inverse of the rest edge matrix in each triangle's
                   own orthonormal 2D frame [1/m].
      tri_area:    (n_faces,) rest areas [m^2].
      vert_area:   (n_vertices,) lumped rest area, a third of each adjacent face [m^2].
      hinge_weight:(n_hinges,) 3 |e|^2 / (A_1 + A_2) of the rest shape [-].
      hinge_angle: (n_hinges,) rest dihedral angles [rad] (0 for a flat rest shape).
    """

    edges: np.ndarray
    hinges: np.ndarray
    tri_dm_inv: np.ndarray
    tri_area: np.ndarray
    vert_area: np.ndarray
    hinge_weight: np.ndarray
    hinge_angle: np.ndarray


# --------------------------------------------------------------------------- builders


def grid(nx: int = 12, ny: int = 12, size=(0.5, 0.5), plane: str = "xy") -> ClothMesh:
    """A rectangular sheet of ``nx × ny`` vertices and ``2 (nx-1)(ny-1)`` triangles.

    Vertex ``j * nx + i`` sits at column ``i`` and row ``j``; row 0 is the top edge
    (largest second coordinate), so vertices 0 and ``nx - 1`` are the top corners (the
    towel's attachment points).  The sheet spans ``[0, size[0]] × [0, size[1]]`` in the
    given plane ("xy": hanging, normal +z; "xz": horizontal, normal +y).

    Args:
      nx, ny: vertices per row / column (>= 2).
      size: (width, height) [m].
      plane: "xy" or "xz".
    """
    if nx < 2 or ny < 2:
        raise ValueError(f"grid: nx and ny must be >= 2, got {nx}, {ny}")
    u = np.linspace(0.0, size[0], nx)
    w = np.linspace(size[1], 0.0, ny)  # row 0 on top
    uu, ww = np.meshgrid(u, w)  # (ny, nx)
    zeros = np.zeros_like(uu)
    if plane == "xy":
        v = np.stack([uu, ww, zeros], -1)
    elif plane == "xz":
        v = np.stack([uu, zeros, ww], -1)
    else:
        raise ValueError(f"grid: plane must be 'xy' or 'xz', got {plane!r}")
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)])
    return _orient_to(ClothMesh(v.reshape(-1, 3), faces), _plane_normal(plane))


def hex_disc(n_rings: int = 8, spacing: float = 0.125) -> ClothMesh:
    """A horizontal disc (x–z plane, normal +y) of concentric rings (tortilla).

    Ring ``r`` (1..n_rings) holds ``6 r`` vertices at radius ``r * spacing`` and angles
    ``phi = 2 pi j / (6 r)`` measured from ``+z`` towards ``+x``.  Neighbouring rings
    are stitched by angle, giving ``1 + 3 n (n+1)`` vertices and ``6 n^2`` faces
    (217 and 384 for the taco task's 8 rings, radius 1).
    """
    if n_rings < 1:
        raise ValueError(f"hex_disc: n_rings must be >= 1, got {n_rings}")
    verts = [np.zeros(3)]
    rings = [[0]]
    angles = [[0.0]]
    for r in range(1, n_rings + 1):
        phi = 2 * np.pi * np.arange(6 * r) / (6 * r)
        start = len(verts)
        for p in phi:
            verts.append([r * spacing * np.sin(p), 0.0, r * spacing * np.cos(p)])
        rings.append(list(range(start, start + 6 * r)))
        angles.append(list(phi))
    faces = []
    for r in range(1, n_rings + 1):
        faces += _stitch(rings[r - 1], angles[r - 1], rings[r], angles[r])
    return _orient_to(ClothMesh(np.asarray(verts), np.asarray(faces)), (0, 1, 0))


def _stitch(inner, a_in, outer, a_out):
    """Triangles between two closed rings, merged by angle (inner may be one point)."""
    if len(inner) == 1:
        n = len(outer)
        return [[inner[0], outer[k], outer[(k + 1) % n]] for k in range(n)]
    ni, no = len(inner), len(outer)
    i = o = 0
    faces = []
    while i < ni or o < no:
        next_i = a_in[i + 1] if i + 1 < ni else 2 * np.pi
        next_o = a_out[o + 1] if o + 1 < no else 2 * np.pi
        if o < no and (i >= ni or next_o <= next_i + 1e-12):
            faces.append([inner[i % ni], outer[o], outer[(o + 1) % no]])
            o += 1
        else:
            faces.append([inner[i], outer[o % no], inner[(i + 1) % ni]])
            i += 1
    return faces


def mobius(n_u: int = 40, n_v: int = 5, radius: float = 0.5, width: float = 0.2) -> ClothMesh:
    """A Möbius strip: ``n_u`` columns around the loop, ``n_v`` vertices across.

    The strip is ``(R + s cos(u/2)) (cos u, sin u, 0) + s sin(u/2) e_z`` for
    ``s in [-width/2, width/2]``; the last column is stitched to the first with the
    cross direction reversed, so the mesh is non-orientable (there is no consistent
    winding; the cloth step does not need one).
    """
    if n_u < 3 or n_v < 2:
        raise ValueError(f"mobius: need n_u >= 3 and n_v >= 2, got {n_u}, {n_v}")
    u = 2 * np.pi * np.arange(n_u) / n_u
    s = np.linspace(-width / 2, width / 2, n_v)
    uu, ss = np.meshgrid(u, s, indexing="ij")  # (n_u, n_v)
    rad = radius + ss * np.cos(uu / 2)
    v = np.stack([rad * np.cos(uu), rad * np.sin(uu), ss * np.sin(uu / 2)], -1)
    idx = np.arange(n_u * n_v).reshape(n_u, n_v)
    faces = []
    for i in range(n_u):
        nxt = idx[(i + 1) % n_u] if i + 1 < n_u else idx[0][::-1]
        for j in range(n_v - 1):
            a, b, c, d = idx[i, j], idx[i, j + 1], nxt[j], nxt[j + 1]
            faces += [[a, c, b], [b, c, d]]
    return ClothMesh(v.reshape(-1, 3), np.asarray(faces))


def load_mesh(path: str, scale=1.0, translation=(0.0, 0.0, 0.0)) -> ClothMesh:
    """Load a triangle mesh with trimesh (OBJ, PLY, ...), keeping the file's vertex order.

    Raises:
      ValueError: if the file holds no triangle mesh.
    """
    import trimesh

    tm = trimesh.load(path, process=False, force="mesh")
    if not hasattr(tm, "faces") or len(tm.faces) == 0:
        raise ValueError(f"load_mesh: no triangles in {path!r}")
    mesh = ClothMesh(np.asarray(tm.vertices, np.float64), np.asarray(tm.faces, np.int64))
    return mesh.transformed(scale, translation)


def _plane_normal(plane):
    return (0, 0, 1) if plane == "xy" else (0, 1, 0)


def _orient_to(mesh: ClothMesh, normal) -> ClothMesh:
    """Flip faces of a flat mesh so that every normal points along ``normal``."""
    v, f = mesh.vertices, mesh.faces.copy()
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    flip = n @ np.asarray(normal, np.float64) < 0
    f[flip] = f[flip][:, [0, 2, 1]]
    return ClothMesh(np.asarray(v, np.float64), f.astype(np.int64))


# ------------------------------------------------------------------------- validation


def validate_mesh(vertices, faces) -> None:
    """Reject meshes the cloth simulator cannot handle.

    Raises:
      ValueError: naming the problem -- wrong shapes, non-finite coordinates, face
        indices out of range or repeated within a face, degenerate (zero-area)
        triangles, non-manifold edges (shared by more than two faces), or unreferenced
        vertices.
    """
    v = np.asarray(vertices)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] == 0:
        raise ValueError(f"vertices: expected shape (n_vertices, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
        raise ValueError(f"faces: expected shape (n_faces, 3), got {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces: expected an integer array, got dtype {f.dtype}")
    bad = ~np.isfinite(v).all(1)
    if bad.any():
        raise ValueError(f"vertices: non-finite (NaN/inf) coordinates at vertices "
                         f"{np.flatnonzero(bad)[:10].tolist()}")
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise ValueError(f"faces: indices must lie in [0, {v.shape[0]}), got range "
                         f"[{f.min()}, {f.max()}]")
    rep = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    if rep.any():
        raise ValueError(f"faces: repeated vertex within faces {np.flatnonzero(rep)[:10].tolist()}")
    e = np.linalg.norm(v[f[:, [1, 2, 0]]] - v[f], axis=-1)
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    degen = area <= DEGENERATE_AREA_RTOL * np.mean(e) ** 2
    if degen.any():
        raise ValueError(f"faces: degenerate (zero-area) triangles {np.flatnonzero(degen)[:10].tolist()}")
    count = defaultdict(int)
    for tri in f.tolist():
        for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
            count[(min(a, b), max(a, b))] += 1
    nonman = [k for k, c in count.items() if c > 2]
    if nonman:
        raise ValueError(f"faces: non-manifold edges (shared by > 2 faces) {nonman[:10]}")
    unref = np.setdiff1d(np.arange(v.shape[0]), np.unique(f))
    if unref.size:
        raise ValueError(f"vertices: unreferenced vertices {unref[:10].tolist()}")


# --------------------------------------------------------------------------- topology


def dihedral_angle_np(x0, x1, x2, x3):
    """Signed dihedral angle of hinges (numpy, batched over leading axis) [rad]."""
    e = x1 - x0
    na = np.cross(e, x2 - x0)
    nb = np.cross(x0 - x1, x3 - x1)
    eh = e / np.linalg.norm(e, axis=-1, keepdims=True)
    s = np.sum(np.cross(na, nb) * eh, -1)
    c = np.sum(na * nb, -1)
    return np.arctan2(s, c)


def build_topology(mesh: ClothMesh) -> Topology:
    """Validate ``mesh`` and derive edges, hinges and rest-shape data (see Topology)."""
    validate_mesh(mesh.vertices, mesh.faces)
    v = np.asarray(mesh.vertices, np.float64)
    f = np.asarray(mesh.faces, np.int64)
    edge_faces = defaultdict(list)
    for fi, tri in enumerate(f.tolist()):
        for k in range(3):
            a, b, opp = tri[k], tri[(k + 1) % 3], tri[(k + 2) % 3]
            edge_faces[(min(a, b), max(a, b))].append(opp)
    edges = np.asarray(sorted(edge_faces), np.int64)
    hinges = np.asarray(
        [(a, b, o[0], o[1]) for (a, b), o in sorted(edge_faces.items()) if len(o) == 2],
        np.int64).reshape(-1, 4)

    x0, x1, x2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    d1, d2 = x1 - x0, x2 - x0
    n = np.cross(d1, d2)
    area = 0.5 * np.linalg.norm(n, axis=1)
    t1 = d1 / np.linalg.norm(d1, axis=1, keepdims=True)
    t2 = np.cross(n / np.linalg.norm(n, axis=1, keepdims=True), t1)
    dm = np.stack([np.stack([np.sum(t1 * d1, 1), np.sum(t1 * d2, 1)], -1),
                   np.stack([np.sum(t2 * d1, 1), np.sum(t2 * d2, 1)], -1)], -2)
    dm_inv = np.linalg.inv(dm)
    vert_area = np.zeros(v.shape[0])
    np.add.at(vert_area, f.ravel(), np.repeat(area / 3.0, 3))

    if len(hinges):
        h = hinges
        e2 = np.sum((v[h[:, 1]] - v[h[:, 0]]) ** 2, 1)
        aa = 0.5 * np.linalg.norm(np.cross(v[h[:, 1]] - v[h[:, 0]], v[h[:, 2]] - v[h[:, 0]]), axis=1)
        ab = 0.5 * np.linalg.norm(np.cross(v[h[:, 1]] - v[h[:, 0]], v[h[:, 3]] - v[h[:, 0]]), axis=1)
        weight = 3.0 * e2 / (aa + ab)
        angle = dihedral_angle_np(v[h[:, 0]], v[h[:, 1]], v[h[:, 2]], v[h[:, 3]])
    else:
        weight = angle = np.zeros(0)
    return Topology(edges=edges, hinges=hinges, tri_dm_inv=dm_inv, tri_area=area,
                    vert_area=vert_area, hinge_weight=weight, hinge_angle=angle)
