"""Procedural assets of the tasks: particle sampling, grids around a region, shape meshes.

Everything here runs on the host (numpy, trimesh); nothing is traced.

* :func:`sample_box_random` fills a box with a given number of uniform random
  particles (the reference's ``Shapes`` sampling), :func:`sample_cylinder_random`
  a vertical cylinder.
* :func:`grid_around` picks ``domain_lo`` and ``n_grid`` of an MPM grid of
  spacing ``dx`` whose particle interior covers a region (cropped domains keep
  the small scales cheap).
* :func:`shape_mesh` triangulates an :mod:`softmac_jax.sdf` shape in its own
  body frame (the sdf convention: axes of revolution along +y), with trimesh
  primitives or the lathe surfaces of revolution; :func:`pose_vertices` places
  the vertices with a collider's position and orientation.
"""

from __future__ import annotations

import numpy as np

from softmac_jax import sdf


def sample_box_random(lo, hi, n: int, seed: int = 0):
    """(x (n, 3), vol (n,)) uniform random particles in the box [lo, hi] [m]."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    rng = np.random.default_rng(seed)
    x = rng.uniform(lo, hi, (int(n), lo.shape[0]))
    return x, np.full(int(n), float(np.prod(hi - lo)) / int(n))


def sample_cylinder_random(center, radius: float, y_lo: float, y_hi: float, n: int, seed: int = 0):
    """(x (n, 3), vol (n,)) uniform random particles in a vertical cylinder (axis y) [m]."""
    rng = np.random.default_rng(seed)
    r = radius * np.sqrt(rng.uniform(0.0, 1.0, n))
    phi = rng.uniform(0.0, 2 * np.pi, n)
    y = rng.uniform(y_lo, y_hi, n)
    c = np.asarray(center, float)
    x = np.stack([c[0] + r * np.cos(phi), y, c[2] + r * np.sin(phi)], -1)
    return x, np.full(n, np.pi * radius**2 * (y_hi - y_lo) / n)


def grid_around(lo, hi, dx: float, bound: int = 3, margin: float = 0.0):
    """``(domain_lo (3,), n_grid (3,))`` of a grid whose particle interior covers [lo, hi].

    Particles may lie in ``[(bound − 1) dx, (n − bound) dx]`` from ``domain_lo``
    (``mpm.interior_bounds``); the region is grown by ``margin`` [m] on every
    side first.  ``lo`` entries may be given as the wall position itself by
    passing the exact floor height (the grid starts ``bound`` nodes below it).
    """
    lo = np.asarray(lo, float) - margin
    hi = np.asarray(hi, float) + margin
    domain_lo = lo - bound * dx
    n = np.ceil((hi - domain_lo) / dx).astype(int) + bound + 1
    return tuple(float(v) for v in domain_lo), tuple(int(v) for v in n)


_Y_UP = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float)  # maps trimesh's +z axis to +y


def shape_mesh(shape, sections: int = 32):
    """(vertices (v, 3), faces (f, 3)) of an sdf shape in its body frame.

    Boxes, spheres, ellipsoids, capsules and cylinders come from trimesh
    primitives (axes of revolution along +y, as in :mod:`softmac_jax.sdf`); open
    cups and lathes are their profiles revolved (``sdf.lathe_mesh``); a
    half-space is a 2 m square at y = 0.  Mesh SDF grids are drawn as their
    sampled box (an outline of where contact is evaluated).
    """
    import trimesh

    if isinstance(shape, sdf.Collider):
        shape = shape.shape
    if isinstance(shape, sdf.Box):
        m = trimesh.creation.box(extents=2.0 * np.asarray(shape.half_extents, float))
    elif isinstance(shape, sdf.Sphere):
        m = trimesh.creation.icosphere(subdivisions=2, radius=float(shape.radius))
    elif isinstance(shape, sdf.Ellipsoid):
        m = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        m.apply_scale(np.asarray(shape.radii, float))
    elif isinstance(shape, sdf.Capsule):
        m = trimesh.creation.capsule(height=2.0 * float(shape.half_length), radius=float(shape.radius),
                                     count=[sections, sections // 2])
        m.vertices = m.vertices @ _Y_UP.T
    elif isinstance(shape, sdf.Cylinder):
        m = trimesh.creation.cylinder(radius=float(shape.radius), height=2.0 * float(shape.half_height),
                                      sections=sections)
        m.vertices = m.vertices @ _Y_UP.T
    elif isinstance(shape, sdf.OpenCup):
        prof = np.asarray(sdf.cup_profile(float(shape.inner_radius), float(shape.height), float(shape.thickness)))
        m = sdf.lathe_mesh(prof, sections=sections)
    elif isinstance(shape, sdf.Lathe):
        m = sdf.lathe_mesh(np.asarray(shape.profile, float), sections=sections)
    elif isinstance(shape, sdf.HalfSpace):
        v = np.array([[-1, 0, -1], [1, 0, -1], [1, 0, 1], [-1, 0, 1]], float)
        return v, np.array([[0, 2, 1], [0, 3, 2]])
    elif isinstance(shape, sdf.MeshSDF):
        ext = (np.asarray(shape.dist.shape) - 1) * float(shape.dx)
        m = trimesh.creation.box(extents=ext)
        m.apply_translation(np.asarray(shape.lower, float) + 0.5 * ext)
    else:
        raise ValueError(f"shape_mesh: no mesh for shape {type(shape).__name__}")
    return np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)


def quat_to_matrix_np(q) -> np.ndarray:
    """(3, 3) rotation of a (w, x, y, z) quaternion (host, renormalised)."""
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def pose_vertices(vertices, position, orientation) -> np.ndarray:
    """Body-frame vertices (v, 3) placed at ``position`` (3,) with quaternion ``orientation`` (4,)."""
    return np.asarray(vertices, float) @ quat_to_matrix_np(orientation).T + np.asarray(position, float)

# ---------------------------------------------------------------------------
# Cloth assets (taco, towel)
# ---------------------------------------------------------------------------


def sample_cylinder_axis_random(center, radius: float, half_length: float, axis: int, n: int, seed: int = 0):
    """(x (n, 3), vol (n,)) uniform random particles in a cylinder whose axis is world axis ``axis`` [m]."""
    rng = np.random.default_rng(seed)
    r = radius * np.sqrt(rng.uniform(0.0, 1.0, n))
    phi = rng.uniform(0.0, 2 * np.pi, n)
    t = rng.uniform(-half_length, half_length, n)
    u, w = [k for k in range(3) if k != int(axis)]
    x = np.zeros((int(n), 3))
    x[:, int(axis)] = t
    x[:, u] = r * np.cos(phi)
    x[:, w] = r * np.sin(phi)
    x += np.asarray(center, float)
    return x, np.full(int(n), np.pi * radius**2 * 2 * half_length / int(n))


def hex_disc_ring_start(ring: int) -> int:
    """Index of the first vertex (on +z) of ring ``ring`` >= 1 of ``mesh.hex_disc``."""
    return 1 + 3 * ring * (ring - 1)


def hex_disc_rim_points(n_rings: int) -> dict:
    """Rim vertex indices of ``mesh.hex_disc(n_rings)`` on the +z, +x, −z, −x axes (n_rings even).

    For the taco's 8 rings: {"+z": 169, "+x": 181, "-z": 193, "-x": 205}.
    """
    if n_rings < 2 or n_rings % 2:
        raise ValueError(f"n_rings: must be even and >= 2 (rim vertices on the x axis), got {n_rings}")
    s = hex_disc_ring_start(n_rings)
    return {"+z": s, "+x": s + 3 * n_rings // 2, "-z": s + 3 * n_rings, "-x": s + 9 * n_rings // 2}


def hex_disc_centre_line(n_rings: int) -> tuple:
    """Vertices of ``mesh.hex_disc(n_rings)`` on its z axis (x = 0): the centre and every ring's ±z vertex."""
    out = [0]
    for r in range(1, int(n_rings) + 1):
        s = hex_disc_ring_start(r)
        out += [s, s + 3 * r]
    return tuple(sorted(out))


def tortilla_mesh(n_rings: int = 8, radius: float = 1.5, center=(2.5, 2.0, 2.5)):
    """The taco's tortilla: a horizontal ``mesh.hex_disc`` of ``n_rings`` rings scaled to ``radius`` [m], centred.

    The reference's: 8 rings of spacing 0.125 (radius 1) scaled ×1.5 and
    translated to (2.5, 2.0, 2.5): 217 vertices, 384 faces.
    """
    from softmac_jax import mesh

    return mesh.hex_disc(int(n_rings), 1.0 / int(n_rings)).transformed(float(radius), center)


def towel_mesh(n: int = 12, size: float = 0.5, top_left=(0.25, 0.72, 0.42)):
    """The push-towel task's towel: an ``n × n`` ``mesh.grid`` hanging in the x–y plane (normal +z) [m].

    Row 0 is the top edge at ``top_left[1]``; vertices 0 and n − 1 are the top
    corners (the attachments).  The sheet spans x ∈ [x0, x0 + size],
    y ∈ [y0 − size, y0] at z = top_left[2] (flat; the task drapes it).
    """
    from softmac_jax import mesh

    m = mesh.grid(int(n), int(n), size=(float(size), float(size)), plane="xy")
    x0, y0, z0 = (float(c) for c in top_left)
    return m.transformed(1.0, (x0, y0 - float(size), z0))


__all__ = ["sample_box_random", "sample_cylinder_random", "grid_around", "shape_mesh", "quat_to_matrix_np",
           "pose_vertices",
           "sample_cylinder_axis_random", "hex_disc_ring_start", "hex_disc_rim_points", "hex_disc_centre_line",
           "tortilla_mesh", "towel_mesh"]
