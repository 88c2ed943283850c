"""The procedural template head: one deterministic mesh, its shape keys, jaw weights and tongue.

Everything is built analytically (no randomness), so the head, its fingerprint and the data a
model was trained on are reproducible on any machine. Metres, Blender axes: Z up, the face looks
toward -Y, the character's left is +X. The rig that moves this data lives in `core.rig`.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .channels import FACE_SHAPE_KEYS, JAW_MAX_ANGLE, TONGUE_CHANNELS

MATERIALS: tuple[str, ...] = ("skin", "lip", "mouth", "teeth", "eye", "iris")
SKIN, LIP, MOUTH, TEETH, EYE, IRIS = range(len(MATERIALS))

CLOSE_SEAL_JAW = 0.5  # mouthClose = 1 seals the lips exactly at this jawOpen (mouthClose = jawOpen / 0.5 below it)
PRESS_SEAL = 0.8      # mouthPress (both sides) that seals the lips from rest (_REST_GAP apart) without mouthClose


def seal_to_mouth_close(seal: np.ndarray, jaw_open: np.ndarray) -> np.ndarray:
    """Phone targets give mouthClose as a seal fraction (1 = lips meet); the rig's mouthClose,
    as in ARKit, is relative to the jaw: it cancels the opening of jawOpen = CLOSE_SEAL_JAW at 1.
    So the lips meet, whatever the jaw does, at mouthClose = seal * jawOpen / CLOSE_SEAL_JAW."""
    return np.clip(seal, 0, 1) * np.clip(jaw_open, 0, None) / CLOSE_SEAL_JAW


_CENTRE = np.array([0.0, 0.005, 0.0])  # ray origin for the skin surface
_MOUTH_Z = -0.045
_MOUTH_HALF_WIDTH = 0.025
_REST_GAP = 0.0015  # lips slightly apart at rest, at the centre
_PIVOT = np.array([0.0, -0.015, -0.012])  # temporomandibular joint, behind and above the mouth
_CHIN = np.array([0.0, -0.085, -0.095])
_NECK_BOTTOM = -0.125
_N_COLS = 64
_THETA_MAX = 2.55

_PART_SKIN, _PART_BAG, _PART_TEETH_UP, _PART_TEETH_LO, _PART_EYE = range(5)


@dataclass(frozen=True, eq=False)
class TemplateHead:
    """Rest geometry and rig data of the template head and tongue (arrays are read-only)."""

    face_basis: np.ndarray  # (V, 3) float64 rest positions of the head mesh
    face_indices: np.ndarray  # flat polygon corner vertex indices
    face_counts: np.ndarray  # (F,) corners per polygon
    face_materials: np.ndarray  # (F,) index into MATERIALS
    face_deltas: np.ndarray  # (K, V, 3) one per FACE_SHAPE_KEYS name, same order
    jaw_weights: np.ndarray  # (V,) in [0, 1]
    jaw_pivot: np.ndarray  # (3,) the jaw bone's head
    jaw_axis: np.ndarray  # (3,) the jaw bone's local X axis in world space
    vertex_groups: dict[str, np.ndarray]  # vertex group name -> vertex indices
    tongue_basis: np.ndarray  # (T, 3)
    tongue_face_indices: np.ndarray
    tongue_face_counts: np.ndarray
    tongue_face_materials: np.ndarray
    tongue_deltas: np.ndarray  # (Kt, T, 3) one per TONGUE_CHANNELS name, same order
    jaw_bone_tail: np.ndarray  # (3,)
    jaw_bone_roll: float
    root_bone_head: np.ndarray  # (3,) static bone `head`
    root_bone_tail: np.ndarray
    height: float  # bounding-box height of the head mesh

    def face_lists(self) -> list[list[int]]:
        """Head polygons as index lists (for `Mesh.from_pydata`)."""
        return _split(self.face_indices, self.face_counts)

    def tongue_face_lists(self) -> list[list[int]]:
        """Tongue polygons as index lists."""
        return _split(self.tongue_face_indices, self.tongue_face_counts)

    def face_triangles(self) -> np.ndarray:
        """(F3, 3) fan triangulation of the head polygons (for normals)."""
        return _fan(self.face_indices, self.face_counts)

    def active_vertices(self) -> np.ndarray:
        """Indices of head vertices that any channel moves; the models predict only these."""
        moved = (np.abs(self.face_deltas).max(axis=(0, 2)) > 0.0) | (self.jaw_weights > 0.0)
        return np.nonzero(moved)[0]


def _split(flat: np.ndarray, counts: np.ndarray) -> list[list[int]]:
    return [list(map(int, f)) for f in np.split(flat, np.cumsum(counts)[:-1])]


def _fan(flat: np.ndarray, counts: np.ndarray) -> np.ndarray:
    return np.array([[f[0], f[k], f[k + 1]] for f in _split(flat, counts) for k in range(1, len(f) - 1)], dtype=np.int64)


# ---------------------------------------------------------------- small field helpers

def _smoothstep(e0, e1, x):
    t = np.clip((np.asarray(x, float) - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _bump(r2):
    """Compact smooth bump: 1 at r2 = 0, exactly 0 for r2 >= 1, so masks stay local."""
    return np.where(r2 < 1.0, np.clip(1.0 - r2, 0.0, 1.0) ** 3, 0.0)


def _rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


class _Mesh:
    """Accumulates vertices (with a part label) and polygons (with a material)."""

    def __init__(self):
        self.verts: list[np.ndarray] = []
        self.parts: list[np.ndarray] = []
        self.faces: list[list[int]] = []
        self.mats: list[int] = []
        self.n = 0

    def add_verts(self, pts: np.ndarray, part: int) -> np.ndarray:
        pts = np.asarray(pts, float).reshape(-1, 3)
        self.verts.append(pts)
        self.parts.append(np.full(len(pts), part))
        idx = np.arange(self.n, self.n + len(pts))
        self.n += len(pts)
        return idx

    def add_face(self, f, mat: int) -> None:
        self.faces.append([int(i) for i in f])
        self.mats.append(mat)

    def arrays(self):
        return np.concatenate(self.verts), np.concatenate(self.parts)


# ---------------------------------------------------------------- the skin surface

def _ellipsoid_sdf(p, c, r):
    q = (p - c) / r
    return (np.linalg.norm(q, axis=-1) - 1.0) * r.min()


def _smin(a, b, k):
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b * (1.0 - h) + a * h - k * h * (1.0 - h)


# (amplitude, x, z, sigma_x, sigma_z, mirrored): facial relief added to the base volume
_RELIEF = (
    (0.004, 0.030, 0.036, 0.018, 0.007, True),  # brow ridge
    (-0.010, 0.032, 0.014, 0.014, 0.010, True),  # eye socket
    (0.006, 0.000, 0.020, 0.006, 0.012, False),  # nose bridge
    (0.016, 0.000, -0.004, 0.008, 0.011, False),  # nose body
    (0.008, 0.000, -0.013, 0.008, 0.006, False),  # nose tip
    (0.006, 0.012, -0.018, 0.005, 0.005, True),  # nostril wing
    (0.006, 0.045, -0.002, 0.015, 0.012, True),  # cheekbone
    (0.0045, 0.000, _MOUTH_Z + 0.0045, 0.016, 0.0035, False),  # upper lip
    (-0.0015, 0.000, _MOUTH_Z + 0.012, 0.003, 0.004, False),  # philtrum
    (0.005, 0.000, _MOUTH_Z - 0.0055, 0.015, 0.004, False),  # lower lip
    (-0.0025, 0.000, _MOUTH_Z - 0.016, 0.014, 0.004, False),  # crease under the lower lip
    (0.006, 0.000, -0.080, 0.014, 0.010, False),  # chin
    (-0.002, _MOUTH_HALF_WIDTH, _MOUTH_Z, 0.004, 0.004, True),  # mouth corner
)


def _relief(p):
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    h = np.zeros_like(x)
    for amp, cx, cz, sx, sz, mirrored in _RELIEF:
        xs = np.abs(x) if mirrored else x
        h += amp * np.exp(-0.5 * (((xs - cx) / sx) ** 2 + ((z - cz) / sz) ** 2))
    return h * _smoothstep(-0.03, -0.07, y)


def _head_sdf(p):
    cranium = _ellipsoid_sdf(p, np.array([0.0, 0.01, 0.02]), np.array([0.074, 0.098, 0.095]))
    jaw = _ellipsoid_sdf(p, np.array([0.0, -0.02, -0.032]), np.array([0.058, 0.068, 0.066]))
    neck_r = np.hypot(p[..., 0] / 0.050, (p[..., 1] - 0.015) / 0.054)
    neck = np.maximum((neck_r - 1.0) * 0.05, p[..., 2] + 0.03)
    return _smin(_smin(cranium, jaw, 0.03), neck, 0.02) - _relief(p)


def _ray_dirs(theta, u):
    st = np.sin(theta)
    return np.stack([st * np.sin(u), -st * np.cos(u), np.cos(theta) * np.ones_like(u)], axis=-1)


def _cast(dirs):
    """Surface points along rays from _CENTRE (bisection on the head field)."""
    lo = np.zeros(dirs.shape[:-1])
    hi = np.full(dirs.shape[:-1], 0.25)
    for _ in range(48):
        mid = 0.5 * (lo + hi)
        inside = _head_sdf(_CENTRE + mid[..., None] * dirs) < 0.0
        lo = np.where(inside, mid, lo)
        hi = np.where(inside, hi, mid)
    return _CENTRE + (0.5 * (lo + hi))[..., None] * dirs


def _surface_y(x: float, z: float) -> float:
    """Front surface depth at (x, z), by bisection along +Y."""
    lo, hi = -0.2, 0.0
    for _ in range(48):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _head_sdf(np.array([x, mid, z])) > 0.0 else (lo, mid)
    return 0.5 * (lo + hi)


def _mouth_theta() -> float:
    """Polar angle of the front ray that hits the mouth line."""
    lo, hi = 1.6, 2.4
    for _ in range(48):
        mid = 0.5 * (lo + hi)
        z = _cast(_ray_dirs(np.array(mid), np.array(0.0)))[2]
        lo, hi = (mid, hi) if z > _MOUTH_Z else (lo, mid)
    return 0.5 * (lo + hi)


def _rows(theta_m: float) -> np.ndarray:
    """Row polar angles: denser around the mouth, with one row exactly on the mouth line."""
    def side(a, b, n):
        t = np.linspace(a, b, 4001)
        rho = 1.0 + 1.4 * np.exp(-(((t - theta_m) / 0.16) ** 2))
        cdf = np.concatenate([[0.0], np.cumsum(0.5 * (rho[1:] + rho[:-1]) * np.diff(t))])
        return np.interp(np.linspace(0.0, cdf[-1], n + 1), cdf, t)
    return np.concatenate([side(0.0, theta_m, 44), side(theta_m, _THETA_MAX, 16)[1:]])


def _columns() -> np.ndarray:
    """Column azimuths, u = 0 at the front, about 2.5x denser at the face than at the back."""
    s = np.arange(_N_COLS) / _N_COLS - 0.5
    return 2.0 * np.pi * s - 0.6 * np.sin(2.0 * np.pi * s)


def _skin_grid():
    """(rows, cols, 3) skin points: ray-cast rows, then a neck stub extruded down to _NECK_BOTTOM."""
    theta_m = _mouth_theta()
    theta = _rows(theta_m)
    u = _columns()
    pts = _cast(_ray_dirs(theta[:, None], u[None, :]))
    last = pts[-1]
    neck_xy = np.stack([0.050 * np.sin(u), 0.015 - 0.054 * np.cos(u)], axis=-1)
    rows = [pts]
    for t in np.linspace(0.0, 1.0, 5)[1:]:
        xy = last[:, :2] + _smoothstep(0.0, 0.6, t)[..., None] * (neck_xy - last[:, :2])
        z = last[:, 2] + t * (_NECK_BOTTOM - last[:, 2])
        rows.append(np.concatenate([xy, z[:, None]], axis=-1)[None])
    i_m = int(np.argmin(np.abs(theta - theta_m)))
    return np.concatenate(rows), i_m


# ---------------------------------------------------------------- assembling the head mesh

def _build_skin(mesh: _Mesh):
    """Skin grid with a mouth slit on row i_m; returns the slit loop and lip bookkeeping."""
    grid, i_m = _skin_grid()
    n_rows, n_cols = grid.shape[:2]
    front = n_cols // 2
    x_row = grid[i_m, :, 0]
    m = int(np.max(np.nonzero(np.abs(x_row[front:front + 12]) <= _MOUTH_HALF_WIDTH + 1e-9)[0]))
    j0, j1 = front - m, front + m
    corner_x = float(x_row[j1])

    inner = np.arange(j0 + 1, j1)
    gap = _REST_GAP * np.clip(1.0 - (x_row[inner] / corner_x) ** 2, 0.0, 1.0)
    lower_pts = grid[i_m, inner].copy()
    lower_pts[:, 2] -= 0.5 * gap
    grid[i_m, inner, 2] += 0.5 * gap

    pole = mesh.add_verts(grid[0, 0], _PART_SKIN)  # every column of row 0 is the crown
    idx = np.zeros((n_rows, n_cols), int)
    idx[0] = pole[0]
    idx[1:] = mesh.add_verts(grid[1:].reshape(-1, 3), _PART_SKIN).reshape(n_rows - 1, n_cols)
    lower = mesh.add_verts(lower_pts, _PART_SKIN)
    upper_edge = idx[i_m, inner]

    below = idx.copy()  # row i_m as seen from the row below it: the lower lip's edge
    below[i_m, inner] = lower
    for i in range(n_rows - 1):
        top = below if i == i_m else idx
        for j in range(n_cols):
            jn = (j + 1) % n_cols
            face = [top[i, j], idx[i + 1, j], idx[i + 1, jn], top[i, jn]]
            mesh.add_face(face if i > 0 else face[:3], SKIN)
    _paint_lips(mesh, corner_x)
    loop = np.concatenate([idx[i_m, j0:j1 + 1], lower[::-1]])
    sides = np.concatenate([np.zeros(j1 - j0 + 1), np.ones(len(lower))])
    sides[[0, j1 - j0]] = 0.5
    return dict(loop=loop, loop_side=sides, upper_edge=upper_edge, lower_edge=lower,
                corner_x=corner_x, slit_y=float(grid[i_m, front, 1]))


def _paint_lips(mesh: _Mesh, corner_x: float) -> None:
    """Give the skin polygons of the vermilion (an ellipse around the slit) the lip material."""
    pts = np.concatenate(mesh.verts)
    for k, f in enumerate(mesh.faces):
        x, _, z = pts[f].mean(axis=0)
        dz = z - _MOUTH_Z
        if (x / (corner_x + 0.002)) ** 2 + (dz / (0.008 if dz > 0 else 0.010)) ** 2 < 1.0:
            mesh.mats[k] = LIP


def _build_mouth_bag(mesh: _Mesh, lip: dict, basis_of) -> dict:
    """Inner lip surface and a closed mouth cavity behind the slit, so an open mouth shows darkness."""
    loop = lip["loop"]
    p0 = basis_of(loop)
    a = lip["corner_x"]
    alpha = np.arccos(np.clip(p0[:, 0] / a, -1.0, 1.0))
    alpha = np.where(lip["loop_side"] == 1.0, -alpha, alpha)
    sin_a = np.sin(alpha)
    ring1 = p0 + np.stack([-0.04 * p0[:, 0], np.full(len(p0), 0.004), 0.0045 * sin_a], axis=-1)
    rings = [mesh.add_verts(ring1, _PART_BAG)]
    y0, zm = lip["slit_y"], _MOUTH_Z
    for half_w, c_up, c_lo, depth in ((0.021, 0.011, 0.009, 0.010), (0.026, 0.018, 0.018, 0.025),
                                      (0.027, 0.019, 0.020, 0.040), (0.018, 0.014, 0.016, 0.056)):
        c = np.where(sin_a > 0.0, c_up, c_lo)
        pts = np.stack([half_w * np.cos(alpha), np.full(len(alpha), y0 + depth), zm + c * sin_a], axis=-1)
        rings.append(mesh.add_verts(pts, _PART_BAG))
    back = mesh.add_verts(np.array([0.0, y0 + 0.063, zm - 0.002]), _PART_BAG)[0]
    n = len(loop)
    prev = loop
    for ring in rings:
        for q in range(n):
            qn = (q + 1) % n
            mesh.add_face([prev[qn], prev[q], ring[q], ring[qn]], LIP if prev is loop else MOUTH)
        prev = ring
    for q in range(n):
        mesh.add_face([prev[(q + 1) % n], prev[q], back], MOUTH)
    return dict(ring1=rings[0], deep=np.concatenate(rings[1:] + [[back]]),
                deep_sin=np.concatenate([sin_a] * (len(rings) - 1) + [[0.0]]), ring1_src=loop)


def _add_closed_tube(mesh: _Mesh, sections: np.ndarray, part: int, mat: int) -> None:
    """Closed, outward-facing tube through (n, 4, 3) cross-sections, capped at both ends."""
    n = len(sections)
    idx = mesh.add_verts(sections.reshape(-1, 3), part).reshape(n, 4)
    faces = [idx[0], idx[-1][::-1]]
    for i in range(n - 1):
        for k in range(4):
            kn = (k + 1) % 4
            faces.append([idx[i, k], idx[i + 1, k], idx[i + 1, kn], idx[i, kn]])
    pts = sections.reshape(-1, 3)[np.concatenate(faces) - idx[0, 0]].reshape(-1, 4, 3)
    volume = np.einsum("fi,fi->", pts[:, 0], np.cross(pts[:, 1], pts[:, 2]) + np.cross(pts[:, 2], pts[:, 3]))
    for f in faces:
        mesh.add_face(f if volume > 0.0 else f[::-1], mat)


def _teeth_sections(y_front, radius, z_bottom, z_top, thickness) -> np.ndarray:
    """Arched box cross-sections from the left molars, through the incisors, to the right molars."""
    beta = np.linspace(-1.62, 1.62, 15)
    secs = []
    for b in beta:
        centre = np.array([radius * np.sin(b), y_front + 1.35 * radius * (1.0 - np.cos(b)), 0.0])
        out = np.array([1.35 * np.sin(b), -np.cos(b), 0.0])  # normal of the arch, pointing out
        out /= np.linalg.norm(out)
        c_out, c_in = centre, centre - thickness * out
        secs.append([c_out + [0, 0, z_top], c_out + [0, 0, z_bottom], c_in + [0, 0, z_bottom], c_in + [0, 0, z_top]])
    return np.array(secs)


def _uv_sphere(n_lat: int, n_lon: int):
    """Unit sphere, poles on +-Z, outward polygons; returns points and faces (local indices)."""
    th = np.linspace(0.0, np.pi, n_lat + 1)[1:-1]
    ph = np.linspace(0.0, 2.0 * np.pi, n_lon, endpoint=False)
    ring = np.stack([np.sin(th)[:, None] * np.cos(ph), np.sin(th)[:, None] * np.sin(ph),
                     np.cos(th)[:, None] * np.ones_like(ph)], axis=-1).reshape(-1, 3)
    pts = np.concatenate([[[0.0, 0.0, 1.0]], ring, [[0.0, 0.0, -1.0]]])
    grid = 1 + np.arange(len(ring)).reshape(len(th), n_lon)
    bottom = len(pts) - 1
    faces = [[0, grid[0, j], grid[0, (j + 1) % n_lon]] for j in range(n_lon)]
    for i in range(len(th) - 1):
        for j in range(n_lon):
            jn = (j + 1) % n_lon
            faces.append([grid[i, j], grid[i + 1, j], grid[i + 1, jn], grid[i, jn]])
    faces += [[grid[-1, j], bottom, grid[-1, (j + 1) % n_lon]] for j in range(n_lon)]
    return pts, faces


_Z_TO_MINUS_Y = _rot_x(np.pi / 2.0)  # proper rotation taking a sphere's +Z pole to the front (-Y)


def _add_eyes(mesh: _Mesh) -> None:
    unit, faces = _uv_sphere(10, 14)
    unit = unit @ _Z_TO_MINUS_Y.T
    for side in (1.0, -1.0):
        x, z = 0.032 * side, 0.014
        surf_y = _surface_y(x, z)
        centre = np.array([x, surf_y + 0.0100, z])
        base = mesh.add_verts(centre + 0.012 * unit, _PART_EYE)
        for f in faces:
            front = np.mean(unit[f][:, 1]) < -0.7
            mesh.add_face(base[f], IRIS if front else EYE)


# ---------------------------------------------------------------- rig data

def _lowerness(p, corner_x, band0, growth, line_rise):
    """1 below the mouth line, 0 above; the transition widens away from the mouth corners."""
    out = np.maximum(np.abs(p[:, 0]) - corner_x, 0.0)
    band = band0 + growth * out
    line = _MOUTH_Z + line_rise * out
    return _smoothstep(line + 0.5 * band, line - 0.5 * band, p[:, 2])


def _side_weights(basis, parts, lip, bag, corner_x, band0, growth, line_rise):
    """Per-vertex 'belongs to the lower side' weight, with the slit and mouth bag set topologically."""
    skin = parts == _PART_SKIN
    w = np.zeros(len(basis))
    w[skin] = _lowerness(basis[skin], corner_x, band0, growth, line_rise)
    w[lip["upper_edge"]] = 0.0
    w[lip["lower_edge"]] = 1.0
    w[lip["loop"][lip["loop_side"] == 0.5]] = 0.5
    w[bag["ring1"]] = w[bag["ring1_src"]]
    w[bag["deep"]] = 0.5 - 0.5 * np.tanh(bag["deep_sin"] / 0.3) / np.tanh(1.0 / 0.3)
    return w


def _jaw_weights(basis, parts, lip, bag) -> np.ndarray:
    w = _side_weights(basis, parts, lip, bag, lip["corner_x"], 0.002, 1.0, 0.3)
    skin = parts == _PART_SKIN
    keep = _smoothstep(0.0, -0.025, basis[:, 1]) * _smoothstep(-0.118, -0.096, basis[:, 2])
    w[skin] *= keep[skin]
    w[parts == _PART_TEETH_LO] = 1.0
    return w


def _front_factor(basis, parts, slit_y):
    """How much a vertex takes part in mouth shapes: skin near the face front, the bag near the lips."""
    f = np.zeros(len(basis))
    skin = parts == _PART_SKIN
    f[skin] = _smoothstep(slit_y + 0.07, slit_y + 0.035, basis[skin, 1])
    bag = parts == _PART_BAG
    f[bag] = _bump(((basis[bag, 1] - slit_y) / 0.05) ** 2)
    return f


def _face_deltas(basis, parts, lip, bag, jaw_w) -> np.ndarray:
    """Analytic ARKit-like mouth shapes, each a smooth local displacement field."""
    x, y, z = basis.T
    dz = z - _MOUTH_Z
    a = lip["corner_x"]
    low = _side_weights(basis, parts, lip, bag, a, 0.002, 0.8, 0.0)
    ff = _front_factor(basis, parts, lip["slit_y"])
    ax = np.abs(x)
    lip_x = _bump((np.maximum(ax - a, 0.0) / 0.015) ** 2)
    up_m = (1.0 - low) * lip_x * _bump((np.maximum(dz - 0.008, 0.0) / 0.012) ** 2) * ff
    lo_m = low * lip_x * _bump((np.maximum(-dz - 0.010, 0.0) / 0.016) ** 2) * ff
    lips = up_m + lo_m
    gap = _REST_GAP * np.clip(1.0 - (x / a) ** 2, 0.0, 1.0)
    toward_line = lo_m - up_m  # +1 moves the lower lip up, the upper lip down
    mouth = _bump((x / 0.045) ** 2 + (dz / 0.035) ** 2) * ff
    left = 0.5 + 0.5 * np.tanh(x / 0.008)
    sides = {"Left": left, "Right": 1.0 - left}

    def corner(sign, rx, rz, cz=0.0):
        return _bump(((x - sign * a) / rx) ** 2 + ((dz - cz) / rz) ** 2) * ff

    def vec(dx=0.0, dy=0.0, dzv=0.0):
        return np.stack(np.broadcast_arrays(dx, dy, dzv), axis=-1).astype(float)

    out = {"mouthClose": _close_delta(basis, jaw_w, lips, toward_line * 0.5 * gap)}
    out["mouthFunnel"] = vec(-0.2 * x * lips, -0.006 * lips, 0.003 * (up_m - lo_m))
    out["mouthPucker"] = vec(-0.35 * x * lips, -0.008 * lips, 0.0)
    out["mouthLeft"] = vec(0.008 * mouth)
    out["mouthRight"] = vec(-0.008 * mouth)
    out["mouthRollLower"] = vec(0.0, 0.005 * lo_m, 0.0025 * lo_m)
    out["mouthRollUpper"] = vec(0.0, 0.005 * up_m, -0.0025 * up_m)
    chin = low * _bump((x / 0.03) ** 2 + ((dz + 0.02) / 0.03) ** 2) * ff
    out["mouthShrugLower"] = vec(0.0, -0.002 * chin, 0.004 * chin)
    out["mouthShrugUpper"] = vec(0.0, -0.0015 * up_m, 0.003 * up_m)
    press_z = toward_line * (0.5 * gap + 0.0015 * np.clip(np.abs(dz) / 0.006, 0.0, 1.0))
    for name, sign in (("Left", 1.0), ("Right", -1.0)):
        s = sides[name]
        smile, frown = corner(sign, 0.022, 0.025), corner(sign, 0.02, 0.022)
        cheek = corner(sign, 0.02, 0.02, cz=0.02)
        out[f"mouthSmile{name}"] = vec(sign * 0.004 * smile, 0.004 * smile - 0.002 * cheek, 0.006 * smile + 0.003 * cheek)
        out[f"mouthFrown{name}"] = vec(sign * 0.001 * frown, 0.0, -0.005 * frown)
        stretch = corner(sign, 0.025, 0.025)
        out[f"mouthStretch{name}"] = vec(sign * 0.007 * stretch, 0.002 * stretch, -0.002 * stretch)
        out[f"mouthPress{name}"] = vec(0.0, 0.0015 * lips * s, press_z * s)
        out[f"mouthLowerDown{name}"] = vec(0.0, -0.001 * lo_m * s, -0.006 * lo_m * s)
        out[f"mouthUpperUp{name}"] = vec(0.0, -0.001 * up_m * s, 0.005 * up_m * s)
    out["cheekPuff"] = _cheek_puff(basis, parts, dz)
    return np.stack([out[k] for k in FACE_SHAPE_KEYS])


def _close_delta(basis, jaw_w, mask, meet_offset) -> np.ndarray:
    """mouthClose: the displacement that, under jawOpen = CLOSE_SEAL_JAW, puts the lips where they meet.

    Skinning is affine per vertex, x -> A x + b, so undoing it is exact: d = A^-1 (target - b) - v.
    """
    rot = _rot_x(CLOSE_SEAL_JAW * JAW_MAX_ANGLE)
    w = jaw_w[:, None, None]
    lin = (1.0 - w) * np.eye(3) + w * rot
    off = jaw_w[:, None] * (_PIVOT - rot @ _PIVOT)
    target = basis.copy()
    target[:, 2] += meet_offset
    undo = np.linalg.solve(lin, (target - off)[..., None])[..., 0] - basis
    return mask[:, None] * undo


def _cheek_puff(basis, parts, dz) -> np.ndarray:
    x, y = basis[:, 0], basis[:, 1]
    m = _bump(((np.abs(x) - 0.042) / 0.025) ** 2 + ((dz - 0.012) / 0.03) ** 2)
    m = m * (parts == _PART_SKIN) * (y < _CENTRE[1] - 0.02)
    radial = np.stack([x, y - _CENTRE[1], np.zeros_like(x)], axis=-1)
    radial /= np.maximum(np.linalg.norm(radial, axis=-1, keepdims=True), 1e-9)
    return 0.010 * m[:, None] * radial


# ---------------------------------------------------------------- tongue

def _tongue(slit_y: float):
    """Rounded slab on the mouth floor behind the lower teeth, and its local shape deltas."""
    unit, faces = _uv_sphere(16, 16)
    unit = unit @ _Z_TO_MINUS_Y.T  # tip pole at -Y
    s = 0.5 * (unit[:, 1] + 1.0)  # 0 at the tip, 1 at the back
    length, y_tip, zc = 0.046, slit_y + 0.019, _MOUTH_Z - 0.008
    half_w = 0.017 * (0.8 + 0.2 * s)
    uz = unit[:, 2]
    flat = np.sign(uz) * np.abs(uz) ** 0.6
    basis = np.stack([unit[:, 0] * half_w * 1.15, y_tip + s * length, zc + flat * np.where(uz > 0, 0.0055, 0.0045)],
                     axis=-1)
    x, z = basis[:, 0], basis[:, 2]
    tip = (1.0 - s) ** 2
    deltas = {
        "tongueOut": np.stack([-0.15 * x * (1 - s), -0.034 * (1.0 - 0.6 * s), 0.008 * (1 - s) - 0.3 * (z - zc) * (1 - s)], -1),
        "tongueTipUp": np.stack([0 * x, -0.006 * tip, 0.017 * tip], -1),
        "tongueBodyUp": np.stack([0 * x, 0 * x, 0.010 * _bump(((s - 0.45) / 0.4) ** 2)], -1),
        "tongueBackUp": np.stack([0 * x, 0.002 * _bump(((s - 0.9) / 0.45) ** 2), 0.010 * _bump(((s - 0.9) / 0.45) ** 2)], -1),
        "tongueWide": np.stack([0.3 * x * (1.0 - 0.5 * s), 0 * x, -0.25 * (z - zc) * (1.0 - 0.5 * s)], -1),
    }
    return basis, faces, np.stack([deltas[k] for k in TONGUE_CHANNELS])


# ---------------------------------------------------------------- public API

def _frozen(a) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def _flat(faces):
    return (np.array([i for f in faces for i in f], dtype=np.int64), np.array([len(f) for f in faces], dtype=np.int64))


@lru_cache(maxsize=1)
def template_head() -> TemplateHead:
    """The template head, built once per process."""
    mesh = _Mesh()
    lip = _build_skin(mesh)
    bag = _build_mouth_bag(mesh, lip, lambda i: np.concatenate(mesh.verts)[i])
    y0, zm = lip["slit_y"], _MOUTH_Z
    _add_closed_tube(mesh, _teeth_sections(y0 + 0.0055, 0.024, zm - 0.0015, zm + 0.009, 0.006), _PART_TEETH_UP, TEETH)
    _add_closed_tube(mesh, _teeth_sections(y0 + 0.0120, 0.022, zm - 0.010, zm + 0.0005, 0.006), _PART_TEETH_LO, TEETH)
    _add_eyes(mesh)
    basis, parts = mesh.arrays()
    jaw_w = _jaw_weights(basis, parts, lip, bag)
    deltas = _face_deltas(basis, parts, lip, bag, jaw_w)
    t_basis, t_faces, t_deltas = _tongue(y0)
    front = len(lip["upper_edge"]) // 2
    groups = {
        "lip_upper_center": lip["upper_edge"][front - 1:front + 2],
        "lip_lower_center": lip["lower_edge"][front - 1:front + 2],
        "jaw": np.nonzero(jaw_w > 0.0)[0],
    }
    tail = _PIVOT + 0.06 * (_CHIN - _PIVOT) / np.linalg.norm(_CHIN - _PIVOT)
    fi, fc = _flat(mesh.faces)
    ti, tc = _flat(t_faces)
    return TemplateHead(
        face_basis=_frozen(basis), face_indices=_frozen(fi), face_counts=_frozen(fc),
        face_materials=_frozen(np.array(mesh.mats)), face_deltas=_frozen(deltas),
        jaw_weights=_frozen(jaw_w), jaw_pivot=_frozen(_PIVOT.copy()), jaw_axis=_frozen(np.array([1.0, 0.0, 0.0])),
        vertex_groups={k: _frozen(v.astype(np.int64)) for k, v in groups.items()},
        tongue_basis=_frozen(t_basis), tongue_face_indices=_frozen(ti), tongue_face_counts=_frozen(tc),
        tongue_face_materials=_frozen(np.zeros(len(tc), dtype=np.int64)), tongue_deltas=_frozen(t_deltas),
        jaw_bone_tail=_frozen(tail), jaw_bone_roll=0.0,
        root_bone_head=_frozen(np.array([0.0, 0.015, -0.11])), root_bone_tail=_frozen(np.array([0.0, 0.015, -0.03])),
        height=float(np.ptp(basis[:, 2])),
    )


@lru_cache(maxsize=1)
def fingerprint() -> str:
    """Short hash of the head's geometry and shapes, so a model bundle can check it matches this head."""
    h = template_head()
    sha = hashlib.sha256()
    for a in (h.face_basis, h.face_deltas, h.jaw_weights, h.tongue_basis, h.tongue_deltas):
        sha.update(np.round(np.asarray(a) * 1e6).astype(np.int64).tobytes())
    for a in (h.face_indices, h.face_counts, h.tongue_face_indices, h.tongue_face_counts):
        sha.update(np.asarray(a, dtype=np.int64).tobytes())
    return sha.hexdigest()[:16]


@lru_cache(maxsize=1)
def active_vertices() -> np.ndarray:
    """Indices of the template head's vertices that any channel moves (see TemplateHead.active_vertices)."""
    return _frozen(template_head().active_vertices())
