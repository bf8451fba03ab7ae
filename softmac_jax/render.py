"""Headless host-side renderer (numpy) for particles and triangle meshes.

Nothing here needs a display or a GPU, and nothing is traced: inputs may be jax
arrays and are converted with ``np.asarray``.  The output of :func:`render_frame`
is an ``(H, W, 3)`` ``uint8`` sRGB image that :func:`save_png` / :func:`write_gif`
write with imageio; :func:`plot_curve` draws loss curves and benchmark plots with
matplotlib's Agg canvas (no pyplot, so no backend is switched).

Algorithm (a small deferred rasteriser):

1. **Camera.**  A look-at frame (right, up, forward) built from ``eye``, ``target``
   and ``up``.  Perspective projection with a vertical field of view, or an
   orthographic one of a given world height.  Depth is the distance along the view
   direction [m].  Pixel ``(i, j)`` (row ``i`` from the top, column ``j`` from the
   left) covers ``[j, j + 1) x [i, i + 1)`` in continuous image coordinates.
2. **Fragments.**  Each primitive type emits fragments ``(pixel, depth, payload)``
   with whole-array numpy operations (no Python loop over particles or faces; the
   loops run over a handful of size buckets and memory chunks):
   * particles are sphere impostors: a particle of world radius ``r`` at depth
     ``z`` covers a disc of ``f r / sqrt(z^2 - r^2)`` pixels (exact silhouette
     of a sphere on the optical axis; ``f r`` pixels/m in orthographic), and each
     covered pixel gets depth ``z - r sqrt(1 - d^2)`` and the sphere normal, ``d``
     being the distance to the disc centre in units of the disc radius;
   * triangles are rasterised over their screen boxes by homogeneous
     rasterisation (one 3x3 inverse per face turns a pixel's ray into
     perspective-correct barycentrics and depth, so faces crossing the near plane
     need no clipping), interpolating smooth vertex normals and vertex colours;
   * the optional floor is an analytic plane, one ray-plane intersection per
     pixel, with a checkerboard.
3. **Z-buffer.**  ``np.minimum.at`` takes the nearest depth per pixel, and the
   fragments that equal it win; the winners of each layer are composited by depth.
4. **Shading.**  Lambert + ambient with a fixed directional light, in linear RGB
   (sRGB palette colours are linearised, and the result is encoded back to sRGB),
   and optionally a shadow map: the casters are splatted depth-only into an
   orthographic light-space depth map, and a visible point is in shadow when it
   lies behind that map (normal-offset + constant bias against acne).

2D scenes: particles of shape ``(n, 2)`` are lifted to the plane ``z = 0`` and,
with :func:`default_camera` given 2D bounds, viewed orthographically along
``-z`` (x to the right, y up), drawn as flat discs by default.

Units: positions and radii in metres, angles in degrees, colours as RGB in [0, 1]
(floats) or [0, 255] (``uint8``).  The world is y-up by default (the simulator's
gravity acts along -y), which only matters for :func:`default_camera`'s view
direction, the default light and the default :class:`Floor` axis.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from softmac_jax import _raster

__all__ = [
    "MATERIAL_NAMES",
    "MATERIAL_COLORS",
    "PALETTE",
    "Camera",
    "Floor",
    "Mesh",
    "default_camera",
    "project_points",
    "material_colors",
    "material_palette",
    "render_frame",
    "render_frames",
    "save_png",
    "write_gif",
    "plot_curve",
]

# Material ids index this tuple (and PALETTE).  The simulator's own material enum may
# order things differently: pass ``palette=`` (array or {id: rgb}) to remap.
MATERIAL_NAMES = ("elastic", "plasticine", "liquid", "sand", "rigid", "cloth")
MATERIAL_COLORS: dict[str, tuple[float, float, float]] = {
    "elastic": (0.93, 0.42, 0.28),
    "plasticine": (0.40, 0.72, 0.42),
    "liquid": (0.22, 0.50, 0.92),
    "sand": (0.88, 0.76, 0.48),
    "rigid": (0.58, 0.60, 0.66),
    "cloth": (0.72, 0.38, 0.70),
}
PALETTE = np.array([MATERIAL_COLORS[m] for m in MATERIAL_NAMES], np.float32)

_DEFAULT_RGB = (0.80, 0.80, 0.82)
_EPS = _raster.EPS


@dataclasses.dataclass(frozen=True)
class Camera:
    """A look-at camera.

    Attributes:
      eye:          (3,) camera position [m].
      target:       (3,) point looked at; it projects to the image centre [m].
      up:           (3,) approximate up direction (need not be orthogonal).
      fov_y:        vertical field of view [deg] (perspective only).
      orthographic: orthographic projection instead of perspective.
      ortho_height: world height covered by the image [m] (orthographic only).
      near:         depth below which geometry is dropped [m].
    """

    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    fov_y: float = 40.0
    orthographic: bool = False
    ortho_height: float = 1.0
    near: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("eye", "target", "up"):
            v = np.asarray(getattr(self, name), np.float64).reshape(-1)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise ValueError(f"Camera.{name} must be 3 finite numbers, got {v}")
            object.__setattr__(self, name, tuple(float(c) for c in v))
        for name in ("fov_y", "ortho_height", "near"):
            object.__setattr__(self, name, float(getattr(self, name)))
        object.__setattr__(self, "orthographic", bool(self.orthographic))
        fwd = np.subtract(self.target, self.eye)
        if np.linalg.norm(fwd) < _EPS:
            raise ValueError("Camera.eye and Camera.target must differ")
        if np.linalg.norm(np.cross(fwd, self.up)) < 1e-9 * np.linalg.norm(fwd):
            raise ValueError("Camera.up must not be parallel to target - eye")
        if not 0.0 < self.fov_y < 180.0:
            raise ValueError(f"Camera.fov_y must be in (0, 180) deg, got {self.fov_y}")
        if self.ortho_height <= 0.0:
            raise ValueError(
                f"Camera.ortho_height must be > 0, got {self.ortho_height}")

    def basis(self) -> np.ndarray:
        """(3, 3) rows (right, up, forward), orthonormal, in world coordinates."""
        f = np.subtract(self.target, self.eye)
        f = f / np.linalg.norm(f)
        r = np.cross(f, self.up)
        r = r / np.linalg.norm(r)
        return np.stack([r, np.cross(r, f), f])

    def focal(self, height: int) -> float:
        """Pixels per unit of (x/z) in perspective, pixels per metre in ortho."""
        if self.orthographic:
            return height / self.ortho_height
        return 0.5 * height / math.tan(math.radians(0.5 * self.fov_y))


@dataclasses.dataclass(frozen=True)
class Floor:
    """An infinite (or bounded) checkerboard ground plane.

    Attributes:
      height: plane position along ``axis`` [m].
      axis:   world axis normal to the plane (1 = y-up).
      extent: ((lo_a, lo_b), (hi_a, hi_b)) bounds on the other two axes in
              increasing axis order [m]; None = infinite.
      tile:   checker square size [m]; 0 gives a plain floor.
      color:  RGB in [0, 1] of the light squares.
      color2: RGB in [0, 1] of the dark squares.
    """

    height: float = 0.0
    axis: int = 1
    extent: tuple[tuple[float, float], tuple[float, float]] | None = None
    tile: float = 0.1
    color: tuple[float, float, float] = (0.86, 0.86, 0.84)
    color2: tuple[float, float, float] = (0.74, 0.74, 0.72)


@dataclasses.dataclass(frozen=True)
class Mesh:
    """A triangle mesh to draw.

    Attributes:
      vertices:  (n_vert, 3) positions [m] (or (n_vert, 2) in a 2D scene).
      faces:     (n_face, 3) vertex indices.
      color:     (3,) RGB for the whole mesh, or (n_vert, 3) per vertex.
      smooth:    interpolate area-weighted vertex normals (else flat faces).
      wireframe: darken pixels within ``line_px / 2`` pixels of a triangle edge.
      line_px:   wireframe line width [px].
    """

    vertices: Any
    faces: Any
    color: Any = (0.72, 0.38, 0.70)
    smooth: bool = True
    wireframe: bool = False
    line_px: float = 1.0


def default_camera(
    bounds_lo: Any,
    bounds_hi: Any,
    *,
    direction: Sequence[float] = (0.55, 0.6, 1.0),
    up: Sequence[float] = (0.0, 1.0, 0.0),
    fov_y: float = 35.0,
    aspect: float = 1.0,
    margin: float = 0.05,
    orthographic: bool = False,
) -> Camera:
    """A camera that frames the box ``[bounds_lo, bounds_hi]``.

    3D bounds: the camera looks at the box centre from ``direction`` (target to
    eye), far enough that the box's bounding sphere fits the narrower field of
    view.  2D bounds (length 2): an orthographic camera looking along -z at the
    plane z = 0, x to the right, y up, fitting the rectangle.

    Args:
      bounds_lo, bounds_hi: (3,) or (2,) box corners [m].
      direction: (3,) direction from the target towards the eye (3D only).
      up: (3,) up direction (3D only).
      fov_y: vertical field of view [deg].
      aspect: image width / height that the camera will render.
      margin: fractional empty border around the box (0 frames it exactly).
      orthographic: orthographic projection in 3D too.
    Returns:
      A :class:`Camera`.
    """
    lo = np.asarray(bounds_lo, np.float64).reshape(-1)
    hi = np.asarray(bounds_hi, np.float64).reshape(-1)
    if lo.shape != hi.shape or lo.shape not in ((2,), (3,)):
        raise ValueError(f"bounds_lo/bounds_hi must both be (2,) or (3,), got "
                         f"{lo.shape} and {hi.shape}")
    if np.any(hi <= lo):
        raise ValueError("bounds_hi must exceed bounds_lo on every axis")
    if aspect <= 0.0:
        raise ValueError(f"aspect must be > 0, got {aspect}")
    centre, ext = 0.5 * (lo + hi), hi - lo
    if lo.shape == (2,):
        height = max(ext[1], ext[0] / aspect) * (1.0 + 2.0 * margin)
        return Camera(eye=(centre[0], centre[1], max(ext) + 1.0),
                      target=(centre[0], centre[1], 0.0), up=(0.0, 1.0, 0.0),
                      orthographic=True, ortho_height=height)
    d = np.asarray(direction, np.float64)
    d = d / np.linalg.norm(d)
    radius = 0.5 * np.linalg.norm(ext) * (1.0 + 2.0 * margin)
    half = math.radians(0.5 * fov_y)
    half = min(half, math.atan(math.tan(half) * aspect))  # narrower half-angle
    dist = radius / math.sin(half)
    return Camera(eye=tuple(centre + dist * d), target=tuple(centre), up=tuple(up),
                  fov_y=fov_y, orthographic=orthographic,
                  ortho_height=2.0 * radius / min(1.0, aspect),
                  near=max(1e-4, 1e-3 * dist))


def project_points(camera: Camera, points: Any, size: tuple[int, int]):
    """Projects world points to continuous pixel coordinates.

    Args:
      camera: the :class:`Camera`.
      points: (n, 3) world positions [m] ((n, 2) are lifted to z = 0).
      size: (H, W) image size [px].
    Returns:
      cols (n,), rows (n,) continuous pixel coordinates (the image centre is
      (W/2, H/2); pixel (i, j) has its centre at (j + 0.5, i + 0.5)), and depth
      (n,) along the view direction [m].  Points behind the eye get depth <= 0 and
      meaningless pixel coordinates.
    """
    h, w = size
    cam = _to_camera(camera, _as_points(points, "points"))
    f = camera.focal(h)
    if camera.orthographic:
        sx, sy = cam[:, 0] * f, cam[:, 1] * f
    else:
        z = np.where(np.abs(cam[:, 2]) > _EPS, cam[:, 2], _EPS)
        sx, sy = f * cam[:, 0] / z, f * cam[:, 1] / z
    return 0.5 * w + sx, 0.5 * h - sy, cam[:, 2]


def _to_camera(camera: Camera, p: np.ndarray) -> np.ndarray:
    """(n, 3) world points -> (n, 3) camera coordinates (right, up, forward) [m]."""
    # einsum, not matmul: BLAS threading costs more than it saves at this shape.
    return np.einsum("nj,ij->ni", p - np.asarray(camera.eye), camera.basis())


_KIND_ALIASES = {"neo_hookean": "elastic", "corotated": "elastic",
                 "plastic": "plasticine", "elastoplastic": "plasticine",
                 "water": "liquid", "fluid": "liquid", "granular": "sand"}


def material_palette(kinds: Iterable[Any]) -> np.ndarray:
    """(K, 3) palette for K material slots from their kinds.

    ``kinds``: names from :data:`MATERIAL_NAMES` (or aliases such as
    "neo_hookean", "plastic"), or enum members whose ``.name`` is one, e.g.
    ``[mpm.Material.PLASTIC, mpm.Material.ELASTIC]``.  Pass the result as
    ``palette=`` with per-particle slot ids as ``material_ids=``.
    """
    out = []
    for k, kind in enumerate(kinds):
        name = str(getattr(kind, "name", kind)).lower()
        name = _KIND_ALIASES.get(name, name)
        if name not in MATERIAL_COLORS:
            raise ValueError(f"kinds[{k}]: unknown material {kind!r}; expected one "
                             f"of {MATERIAL_NAMES} or {tuple(_KIND_ALIASES)}")
        out.append(MATERIAL_COLORS[name])
    return np.asarray(out, np.float32).reshape(-1, 3)


def material_colors(material_ids: Any, palette: Any = None) -> np.ndarray:
    """(n,) integer material ids -> (n, 3) float32 RGB in [0, 1].

    ``palette``: None (:data:`PALETTE`, indexed by :data:`MATERIAL_NAMES`), a
    (K, 3) array, or a mapping {id: rgb}.
    """
    ids = np.asarray(material_ids)
    if ids.ndim != 1 or not np.issubdtype(ids.dtype, np.integer):
        raise ValueError(f"material_ids must be a 1-D integer array, got "
                         f"{ids.dtype} {ids.shape}")
    if palette is None:
        table = PALETTE
    elif isinstance(palette, Mapping):
        n_ids = max(int(k) for k in palette) + 1 if palette else 0
        table = np.tile(np.asarray(_DEFAULT_RGB, np.float32), (n_ids, 1))
        for k, rgb in palette.items():
            table[int(k)] = _as_rgb(rgb, "palette entry")
    else:
        table = _as_rgb(palette, "palette").reshape(-1, 3)
    if ids.size and (ids.min() < 0 or ids.max() >= len(table)):
        raise ValueError(f"material_ids must lie in [0, {len(table)}), got "
                         f"[{ids.min()}, {ids.max()}]")
    return table[ids]


# ----------------------------------------------------------------------------- input


def _as_points(x: Any, name: str) -> np.ndarray:
    p = np.asarray(x, np.float64)
    if p.ndim != 2 or p.shape[1] not in (2, 3):
        raise ValueError(f"{name} must have shape (n, 3) or (n, 2), got {p.shape}")
    if p.shape[1] == 2:
        p = np.concatenate([p, np.zeros((len(p), 1))], axis=1)
    return p


def _as_rgb(c: Any, name: str) -> np.ndarray:
    a = np.asarray(c)
    if a.shape[-1:] != (3,):
        raise ValueError(f"{name} must be RGB with last axis 3, got {a.shape}")
    if np.issubdtype(a.dtype, np.integer):
        return a.astype(np.float32) / 255.0
    return np.clip(a.astype(np.float32), 0.0, 1.0)


def _to_linear(c: np.ndarray) -> np.ndarray:
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _to_srgb(c: np.ndarray) -> np.ndarray:
    c = np.clip(c, 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1 / 2.4) - 0.055)


def _particle_albedo(n, particle_colors, material_ids, palette) -> np.ndarray:
    if particle_colors is not None and material_ids is not None:
        raise ValueError("give particle_colors or material_ids, not both")
    if material_ids is not None:
        rgb = material_colors(material_ids, palette)
        if len(rgb) != n:
            raise ValueError(
                f"material_ids must have shape ({n},), got {rgb.shape[:1]}")
        return rgb
    rgb = _as_rgb(_DEFAULT_RGB if particle_colors is None else particle_colors,
                  "particle_colors")
    if rgb.ndim == 1:
        return np.broadcast_to(rgb, (n, 3))
    if rgb.shape != (n, 3):
        raise ValueError(f"particle_colors must be (3,) or ({n}, 3), got {rgb.shape}")
    return rgb


# ------------------------------------------------------------------------- fragments


@dataclasses.dataclass
class _Layer:
    """Winning fragments of one primitive type: one entry per covered pixel."""

    pix: np.ndarray     # (k,) flat pixel index
    depth: np.ndarray   # (k,) [m]
    normal: np.ndarray  # (k, 3) world unit normal (any value if unlit)
    albedo: np.ndarray  # (k, 3) linear RGB
    lit: np.ndarray     # (k,) bool: apply Lambert shading


def _particle_screen(camera, p, radius, size):
    """Projected centres, depths and pixel radii; drops culled particles."""
    h, w = size
    cx, cy, z = project_points(camera, p, size)
    f = camera.focal(h)
    if camera.orthographic:
        rpx = f * radius
    else:
        rpx = f * radius / np.sqrt(np.maximum(z * z - radius * radius, _EPS))
    rpx = np.minimum(rpx, float(max(h, w)))  # a sphere around the eye
    vis = ((z - radius > camera.near) & (cx + rpx >= 0) & (cx - rpx <= w)
           & (cy + rpx >= 0) & (cy - rpx <= h) & (rpx > 0))
    return np.flatnonzero(vis), cx, cy, z, rpx


def _particle_layer(camera, p, radius, albedo, size, shading, basis) -> _Layer:
    h, w = size
    keep, cx, cy, z, rpx = _particle_screen(camera, p, radius, size)
    if not len(keep):
        return _empty_layer()
    zbuf, owner = _raster.splat_zbuffer(cx[keep], cy[keep], z[keep], rpx[keep],
                                        radius[keep], size)
    pix = np.flatnonzero(owner >= 0)
    dep, src = zbuf[pix], keep[owner[pix]]
    jj, ii = pix % w + 0.5, pix // w + 0.5
    du = np.clip((jj - cx[src]) / rpx[src], -1, 1)
    dv = np.clip((ii - cy[src]) / rpx[src], -1, 1)
    nz = np.sqrt(np.maximum(1.0 - du * du - dv * dv, 0.0))
    normal = du[:, None] * basis[0] - dv[:, None] * basis[1] - nz[:, None] * basis[2]
    lit = np.full(len(pix), shading != "flat")
    return _Layer(pix, dep, normal, albedo[src], lit)


def _mesh_arrays(meshes):
    """Concatenates meshes: vertices, faces, per-vertex albedo, per-face flags."""
    verts, faces, albedo, smooth, wire = [], [], [], [], []
    offset = 0
    for k, m in enumerate(meshes):
        if not isinstance(m, Mesh):
            if not isinstance(m, (tuple, list)) or len(m) not in (2, 3):
                raise ValueError(f"meshes[{k}] must be a Mesh or a tuple "
                                 "(vertices, faces[, rgb])")
            m = Mesh(*m)
        v = _as_points(m.vertices, f"meshes[{k}].vertices")
        f = np.asarray(m.faces)
        if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
            raise ValueError(f"meshes[{k}].faces must be an (m, 3) integer array, "
                             f"got {f.dtype} {f.shape}")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError(f"meshes[{k}].faces index outside [0, {len(v)})")
        c = _as_rgb(m.color, f"meshes[{k}].color")
        if c.ndim == 1:
            c = np.broadcast_to(c, (len(v), 3))
        elif c.shape != (len(v), 3):
            raise ValueError(f"meshes[{k}].color must be (3,) or ({len(v)}, 3), "
                             f"got {c.shape}")
        verts.append(v)
        faces.append(f.astype(np.int64) + offset)
        albedo.append(_to_linear(c))
        smooth.append(np.full(len(f), bool(m.smooth)))
        wire.append(np.full(len(f), float(m.line_px) if m.wireframe else 0.0))
        offset += len(v)
    return (np.concatenate(verts), np.concatenate(faces), np.concatenate(albedo),
            np.concatenate(smooth), np.concatenate(wire))


def _mesh_layer(camera, mesh_data, size, basis) -> _Layer:
    h, w = size
    v, f, alb, smooth, wire = mesh_data
    parts = list(_raster.triangle_fragments(_to_camera(camera, v), f, size,
                                            camera.focal(h), camera.near,
                                            camera.orthographic))
    if not parts:
        return _empty_layer()
    pix, dep, tri, bary, edge = (np.concatenate(a) for a in zip(*parts))
    if not len(pix):
        return _empty_layer()
    win = _raster.resolve(pix, dep, h * w)
    pix, dep, bary, edge = pix[win], dep[win], bary[win], edge[win]
    face = tri[win]
    tv = f[face]  # (k, 3)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # area-weighted
    vn = np.zeros_like(v)
    for c in range(3):
        np.add.at(vn, f[:, c], fn)
    n_flat = fn[face]
    n_smooth = np.einsum("kc,kcd->kd", bary, vn[tv])
    normal = np.where(smooth[face, None], n_smooth, n_flat)
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), _EPS)
    # Two-sided: turn every normal towards the viewer.
    if camera.orthographic:
        view = np.broadcast_to(-basis[2], normal.shape)
    else:
        pos = np.einsum("kc,kcd->kd", bary, v[tv])
        view = np.asarray(camera.eye) - pos
    normal *= np.where(np.sum(normal * view, 1) < 0, -1.0, 1.0)[:, None]
    albedo = np.einsum("kc,kcd->kd", bary, alb[tv])
    line = (wire[face] > 0) & (edge < 0.5 * wire[face])  # edge < 0 on an edge: no line without wireframe
    albedo[line] *= 0.25
    return _Layer(pix, dep, normal, albedo, np.ones(len(pix), bool))


def _pixel_rays(camera, size, basis):
    """Per-pixel ray origins and directions with unit forward component."""
    h, w = size
    f = camera.focal(h)
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    a = ((jj - 0.5 * w) / f).ravel()[:, None]
    b = ((0.5 * h - ii) / f).ravel()[:, None]
    eye = np.asarray(camera.eye)
    if camera.orthographic:
        return eye + a * basis[0] + b * basis[1], np.broadcast_to(basis[2], (h * w, 3))
    return np.broadcast_to(eye, (h * w, 3)), a * basis[0] + b * basis[1] + basis[2]


def _floor_layer(camera, floor: Floor, size, basis) -> _Layer:
    ax = floor.axis
    if ax not in (0, 1, 2):
        raise ValueError(f"Floor.axis must be 0, 1 or 2, got {ax}")
    org, dirs = _pixel_rays(camera, size, basis)
    dz = dirs[:, ax]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (floor.height - org[:, ax]) / dz
    hit = np.isfinite(t) & (t > camera.near)
    pos = org + np.where(hit, t, 0.0)[:, None] * dirs
    other = [a for a in range(3) if a != ax]
    if floor.extent is not None:
        (lo_a, lo_b), (hi_a, hi_b) = floor.extent
        hit &= ((pos[:, other[0]] >= lo_a) & (pos[:, other[0]] <= hi_a)
                & (pos[:, other[1]] >= lo_b) & (pos[:, other[1]] <= hi_b))
    pix = np.flatnonzero(hit)
    pos = pos[pix]
    c1 = _to_linear(_as_rgb(floor.color, "Floor.color"))
    c2 = _to_linear(_as_rgb(floor.color2, "Floor.color2"))
    if floor.tile > 0:
        cell = np.floor(pos[:, other] / floor.tile).astype(np.int64).sum(1)
        albedo = np.where((cell % 2 == 0)[:, None], c1, c2)
        # Fade the checker to its mean as a tile shrinks from 6 to 2 px (moire).
        tile_px = np.full(len(pix), floor.tile * camera.focal(size[0]))
        if not camera.orthographic:
            tile_px = tile_px / np.maximum(t[pix], _EPS)
        keep = np.clip(0.25 * (tile_px - 2.0), 0.0, 1.0)[:, None]
        albedo = keep * albedo + (1.0 - keep) * (0.5 * (c1 + c2))
    else:
        albedo = np.broadcast_to(c1, (len(pix), 3))
    normal = np.zeros((len(pix), 3))
    normal[:, ax] = 1.0 if camera.eye[ax] >= floor.height else -1.0
    return _Layer(pix, t[pix].astype(np.float32), normal, albedo,
                  np.ones(len(pix), bool))


def _empty_layer() -> _Layer:
    z = np.zeros(0)
    return _Layer(z.astype(np.int64), z.astype(np.float32), np.zeros((0, 3)),
                  np.zeros((0, 3)), z.astype(bool))


# ---------------------------------------------------------------------------- shadow


def _shadow_factor(pos, normal, light, casters, shadow_res):
    """1 where a world point sees the light, 0 where a caster is in front."""
    p, radius, mverts, mfaces = casters
    pts = [a for a in (p, mverts) if a is not None and len(a)]
    if not pts:
        return np.ones(len(pos))
    allp = np.concatenate(pts)
    lo, hi = allp.min(0), allp.max(0)
    if p is not None and len(p):
        lo, hi = lo - radius.max(), hi + radius.max()
    centre, diam = 0.5 * (lo + hi), max(np.linalg.norm(hi - lo), 1e-6)
    up = (0.0, 0.0, 1.0) if abs(light[1]) > 0.9 else (0.0, 1.0, 0.0)
    cam = Camera(eye=tuple(centre + diam * light), target=tuple(centre), up=up,
                 orthographic=True, ortho_height=diam)
    size = (shadow_res, shadow_res)
    n_pix = shadow_res * shadow_res
    zmap = np.full(n_pix, np.inf, np.float32)
    if p is not None and len(p):
        keep, cx, cy, z, rpx = _particle_screen(cam, p, radius, size)
        if len(keep):
            zmap, _ = _raster.splat_zbuffer(cx[keep], cy[keep], z[keep],
                                            rpx[keep], radius[keep], size,
                                            want_owner=False)
    if mverts is not None and len(mfaces):
        frags = _raster.triangle_fragments(_to_camera(cam, mverts), mfaces, size,
                                           cam.focal(shadow_res), cam.near, True)
        for pix, dep, *_ in frags:
            np.minimum.at(zmap, pix, dep)
    texel = diam / shadow_res
    q = pos + normal * (1.5 * texel)  # normal offset against acne
    cx, cy, z = project_points(cam, q, size)
    j, i = np.floor(cx).astype(np.int64), np.floor(cy).astype(np.int64)
    inside = (j >= 0) & (j < shadow_res) & (i >= 0) & (i < shadow_res)
    occl = np.full(len(pos), np.inf)
    occl[inside] = zmap[i[inside] * shadow_res + j[inside]]
    return np.where(z > occl + 1.5 * texel, 0.0, 1.0)


# ---------------------------------------------------------------------------- render


def render_frame(
    particles: Any = None,
    particle_colors: Any = None,
    radius: Any = 0.005,
    meshes: Iterable[Any] = (),
    camera: Camera | None = None,
    size: tuple[int, int] = (320, 320),
    *,
    material_ids: Any = None,
    palette: Any = None,
    particle_shading: str | None = None,
    floor: Floor | None = None,
    background: Sequence[float] = (1.0, 1.0, 1.0),
    light_dir: Sequence[float] = (0.35, 1.0, 0.55),
    ambient: float = 0.3,
    shadows: bool = False,
    shadow_res: int = 256,
    ssaa: int = 1,
) -> np.ndarray:
    """Renders particles (sphere impostors or 2D discs) and meshes to an image.

    Args:
      particles: (n, 3) positions [m], or (n, 2) for a 2D scene (lifted to z = 0);
        None for no particles.
      particle_colors: (3,) or (n, 3) RGB, floats in [0, 1] or uint8 in [0, 255].
      radius: particle radius [m], scalar or (n,).
      meshes: sequence of :class:`Mesh` or tuples ``(vertices (v, 3), faces (m, 3)
        int[, rgb (3,) or (v, 3)])``; smooth shaded, no wireframe.
      camera: the :class:`Camera`; None frames the particles and meshes with
        :func:`default_camera` (2D bounds for a 2D scene).
      size: (H, W) output size [px].
      material_ids: (n,) int material ids coloured through ``palette`` (instead of
        ``particle_colors``).
      palette: see :func:`material_colors`.
      particle_shading: "sphere" (Lambert-shaded spheres) or "flat" (unlit
        discs); default "flat" for 2D particles, "sphere" otherwise.
      floor: a :class:`Floor` ground plane, or None.
      background: RGB in [0, 1] of empty pixels.
      light_dir: (3,) direction towards the directional light (world).
      ambient: fraction of the albedo lit without the light, in [0, 1].
      shadows: cast shadows of particles and meshes from the light (shadow map).
      shadow_res: shadow map size [texels].
      ssaa: supersampling factor per axis (1 = off, 2 = 4 samples per pixel).
    Returns:
      (H, W, 3) uint8 sRGB image.
    Raises:
      ValueError: naming the argument whose shape or value is wrong.
    """
    h, w = (int(s) for s in size)
    if h <= 0 or w <= 0:
        raise ValueError(f"size must be positive (H, W), got {size}")
    if ssaa < 1 or int(ssaa) != ssaa:
        raise ValueError(f"ssaa must be a positive integer, got {ssaa}")
    if not 0.0 <= ambient <= 1.0:
        raise ValueError(f"ambient must be in [0, 1], got {ambient}")
    if shadows and int(shadow_res) < 1:
        raise ValueError(f"shadow_res must be a positive integer, got {shadow_res}")
    meshes = list(meshes)
    is_2d = particles is not None and np.shape(particles)[-1:] == (2,)
    p = None if particles is None else _as_points(particles, "particles")
    if p is not None:
        rad = np.asarray(radius, np.float64)
        if rad.shape not in ((), (len(p),)) or np.any(rad <= 0) or not np.all(
                np.isfinite(rad)):
            raise ValueError(f"radius must be a positive scalar or ({len(p)},), got "
                             f"shape {rad.shape}")
        rad = np.broadcast_to(rad, (len(p),))
        albedo_p = _to_linear(_particle_albedo(len(p), particle_colors, material_ids,
                                               palette))
    if particle_shading is None:
        particle_shading = "flat" if is_2d else "sphere"
    if particle_shading not in ("sphere", "flat"):
        raise ValueError(f"particle_shading must be 'sphere' or 'flat', got "
                         f"{particle_shading!r}")
    mesh_data = _mesh_arrays(meshes) if meshes else None
    if camera is None:
        camera = _auto_camera(p, rad if p is not None else None, mesh_data, is_2d,
                              w / h)
    hs, ws = h * int(ssaa), w * int(ssaa)
    basis = camera.basis()
    layers = []
    if p is not None and len(p):
        layers.append(_particle_layer(camera, p, rad, albedo_p, (hs, ws),
                                      particle_shading, basis))
    if meshes:
        layers.append(_mesh_layer(camera, mesh_data, (hs, ws), basis))
    if floor is not None:
        layers.append(_floor_layer(camera, floor, (hs, ws), basis))
    n_pix = hs * ws
    depth = np.full(n_pix, np.inf, np.float32)
    normal = np.zeros((n_pix, 3))
    albedo = np.zeros((n_pix, 3))
    lit = np.zeros(n_pix, bool)
    for lay in layers:
        m = lay.depth < depth[lay.pix]
        pix = lay.pix[m]
        depth[pix], normal[pix] = lay.depth[m], lay.normal[m]
        albedo[pix], lit[pix] = lay.albedo[m], lay.lit[m]
    light = np.asarray(light_dir, np.float64)
    light = light / max(np.linalg.norm(light), _EPS)
    cov = np.flatnonzero(np.isfinite(depth))
    diffuse = np.maximum(np.einsum("nj,j->n", normal[cov], light), 0.0)
    if shadows and len(cov):
        org, dirs = _pixel_rays(camera, (hs, ws), basis)
        pos = org[cov] + depth[cov, None].astype(np.float64) * dirs[cov]
        casters = (p, rad if p is not None else None,
                   None if mesh_data is None else mesh_data[0],
                   None if mesh_data is None else mesh_data[1])
        diffuse = diffuse * _shadow_factor(pos, normal[cov], light, casters,
                                           int(shadow_res))
    shade = np.where(lit[cov], ambient + (1.0 - ambient) * diffuse, 1.0)
    out = np.tile(_to_linear(_as_rgb(background, "background")), (n_pix, 1))
    out[cov] = albedo[cov] * shade[:, None]
    out = out.reshape(h, int(ssaa), w, int(ssaa), 3).mean(axis=(1, 3))
    return np.round(_to_srgb(out) * 255.0).astype(np.uint8)


def _auto_camera(p, rad, mesh_data, is_2d, aspect) -> Camera:
    pts = []
    if p is not None and len(p):
        pts += [p - rad[:, None], p + rad[:, None]]
    if mesh_data is not None:
        pts.append(mesh_data[0])
    if not pts:
        return default_camera((-1, -1, -1), (1, 1, 1), aspect=aspect)
    allp = np.concatenate(pts)
    lo, hi = allp.min(0), allp.max(0)
    pad = np.where(hi - lo < 1e-9, max(1e-3, 0.05 * float(np.max(hi - lo))), 0.0)
    lo, hi = lo - pad, hi + pad
    if is_2d:
        return default_camera(lo[:2], hi[:2], aspect=aspect)
    return default_camera(lo, hi, aspect=aspect)


def render_frames(trajectory: Any, camera: Camera | None = None, **kwargs) -> list:
    """Renders a particle trajectory (T, n, 3) or (T, n, 2) with one fixed camera.

    The camera defaults to one framing all frames.  ``kwargs`` go to
    :func:`render_frame` (``particle_colors``, ``radius``, ``size``, ...).
    Returns a list of T (H, W, 3) uint8 images.
    """
    traj = np.asarray(trajectory)
    if traj.ndim != 3 or traj.shape[-1] not in (2, 3):
        raise ValueError(f"trajectory must be (T, n, 3) or (T, n, 2), got {traj.shape}")
    if camera is None:
        size = kwargs.get("size", (320, 320))
        rad = float(np.max(kwargs.get("radius", 0.005)))
        flat = traj.reshape(-1, traj.shape[-1])
        camera = _auto_camera(_as_points(flat, "trajectory"),
                              np.full(len(flat), rad), None, traj.shape[-1] == 2,
                              size[1] / size[0])
    return [render_frame(x, camera=camera, **kwargs) for x in traj]


# ---------------------------------------------------------------------------- output


def save_png(img: Any, path: str | Path) -> Path:
    """Writes an (H, W, 3) or (H, W, 4) uint8 image as PNG; returns the path."""
    import imageio.v3 as iio

    a = np.asarray(img)
    if a.ndim != 3 or a.shape[2] not in (3, 4) or a.dtype != np.uint8:
        raise ValueError(f"img must be (H, W, 3|4) uint8, got {a.dtype} {a.shape}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, a, extension=".png")
    return path


def write_gif(frames: Any, path: str | Path, fps: float = 20.0) -> Path:
    """Writes frames (T, H, W, 3) uint8 as a looping GIF at ``fps`` frames/s.

    Pillow merges consecutive identical frames (adding up their durations), so a
    reader may count fewer frames than were written when the scene is static.
    """
    import imageio.v3 as iio

    a = np.asarray(frames)
    if a.ndim != 4 or a.shape[3] != 3 or a.dtype != np.uint8 or len(a) == 0:
        raise ValueError(f"frames must be (T, H, W, 3) uint8 with T >= 1, got "
                         f"{a.dtype} {a.shape}")
    if fps <= 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, a, extension=".gif", duration=1000.0 / fps, loop=0)
    return path


def plot_curve(
    xs: Any,
    ys: Any,
    path: str | Path,
    xlabel: str = "",
    ylabel: str = "",
    title: str = "",
    labels: Sequence[str] | None = None,
    *,
    logx: bool = False,
    logy: bool = False,
    marker: str | None = None,
    figsize: tuple[float, float] = (6.0, 4.0),
) -> Path:
    """Line plot of one or several curves to a PNG (or any matplotlib format).

    Args:
      xs: (N,) shared x values, or a sequence of per-curve x arrays.
      ys: (N,) one curve, or a sequence of curves / a (K, N) array.
      path: output file; the suffix picks the format.
      xlabel, ylabel, title: axis labels and title.
      labels: K legend entries (legend drawn when given).
      logx, logy: logarithmic axes.
      marker: matplotlib marker for the points (e.g. "o"), None for lines only.
      figsize: figure size [in].
    Returns:
      The path written.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    ys_list = _curves(ys, "ys")
    if isinstance(xs, (list, tuple)) and len(xs) and np.ndim(xs[0]) == 1:
        xs_list = [np.asarray(x, np.float64) for x in xs]
    else:
        xs_list = [np.asarray(xs, np.float64)] * len(ys_list)
    if len(xs_list) != len(ys_list):
        raise ValueError(f"xs has {len(xs_list)} curves, ys has {len(ys_list)}")
    for k, (x, y) in enumerate(zip(xs_list, ys_list)):
        if x.shape != y.shape:
            raise ValueError(f"curve {k}: xs shape {x.shape} != ys shape {y.shape}")
    if labels is not None and len(labels) != len(ys_list):
        raise ValueError(f"labels must have {len(ys_list)} entries, got {len(labels)}")
    fig = Figure(figsize=figsize, dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for k, (x, y) in enumerate(zip(xs_list, ys_list)):
        ax.plot(x, y, marker=marker, label=None if labels is None else labels[k])
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    if logx:
        ax.set_xscale("log")
    if logy:
        ax.set_yscale("log")
    ax.grid(True, alpha=0.3)
    if labels is not None:
        ax.legend()
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def _curves(ys: Any, name: str) -> list[np.ndarray]:
    if isinstance(ys, (list, tuple)) and len(ys) and np.ndim(ys[0]) == 1:
        out = [np.asarray(y, np.float64) for y in ys]
    else:
        a = np.asarray(ys, np.float64)
        if a.ndim not in (1, 2):
            raise ValueError(f"{name} must be (N,) or (K, N), got {a.shape}")
        out = list(a) if a.ndim == 2 else [a]
    return out
