"""The embedded demo dataset: procedurally generated indoor rooms with posed RGB-D frames.

Each room is an axis-aligned box (floor, four walls, ceiling, optionally skirting boards and
a pillar, all labelled by their class) furnished by small shape grammars, one per class of
:data:`logosp.data.classes.DEMO_CLASSES`:

- ``table``: a top (box or disc) on four legs, or on a pedestal; dining tables, desks
  against a wall and low coffee tables;
- ``chair``: seat, back and four legs, or an office chair on a five-spoke base;
- ``bed``: frame, mattress, headboard, optional footboard, pillows and a blanket;
- ``sofa``: base, seat cushions, back and two arms;
- ``cabinet``: a body with door or drawer panels and handles, low or tall;
- ``door``, ``window``, ``picture``: leaf, frame and handle; frame, glass and sill; frame and
  canvas, all mounted on a wall;
- ``bookshelf``: sides, back, shelves and rows of books of random colours.

Small boxes and cylinders on tables, cabinets and the floor, and a ceiling lamp, are
clutter and labelled ``-1``. Every part is a box or a vertical cylinder that may be turned
about the vertical axis. Each part carries a material: a colour drawn from a class-typical
palette (the palettes overlap between classes, so colour alone is ambiguous) and a texture
(paint blotches, wood grain, fabric weave, floor tiles, a painted canvas, glass) evaluated
as a function of the 3D position on the part. Light is view independent (ambient, one
directional light and one ceiling point light with a Lambert term), so a surface point has
the same colour in the point cloud as in every image that sees it, up to sensor noise and
each frame's exposure.

Points are sampled uniformly by area on the visible surfaces: a sample is dropped where the
space just in front of it is inside another part (a box standing on the floor hides both its
bottom and the floor under it; a picture hides the wall behind it). The frames are rendered
by casting one ray per pixel centre against every part (the nearest hit wins, which is
exactly what a z-buffer computes), so occlusion in the frames is real and a projection depth
test matters. Generation is vectorised numpy and deterministic from the seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from logosp.data.classes import DEMO_CLASSES
from logosp.data.scene import Frame, Scene
from logosp.exceptions import InputError
from logosp.utils.progress import progress
from logosp.utils.random import check_random_state, derive_seed
from logosp.utils.validation import check_int as _check_int

__all__ = ["make_room", "make_dataset", "SyntheticReader", "SCANNET_DEPTH_FOCAL"]

#: Focal length in pixels of ScanNet's depth camera at 640x480; the frames use it rescaled.
SCANNET_DEPTH_FOCAL = 577.870605

_CLS = {name: i for i, name in enumerate(DEMO_CLASSES)}
_CLUTTER = -1

_BOX, _CYL = 0, 1
_PLAIN, _WOOD, _FABRIC, _TILE, _CANVAS, _GLASS = range(6)

# Layout of a material row (one row per material, float64).
_BASE, _ALT, _ALT2 = slice(0, 3), slice(3, 6), slice(6, 9)
_KIND, _AMP, _FREQ, _SIZE = 9, 10, 11, 12
_DIRS, _PHASE, _WFREQ = slice(13, 25), slice(25, 29), slice(29, 33)
_MAT_WIDTH = 33

_NEAR = 0.05          # metres; rays and projections closer than this are ignored
_HIDE_EPS = 0.004     # metres; how far in front of a sample the hiding test looks
_SHELL_T = 0.1        # thickness of the floor/wall/ceiling slabs, outside the room

# Colour palettes (linear RGB in [0, 1]). They overlap on purpose: white is a wall, a
# ceiling, a cabinet, a door, a table; brown is a floor, a table, a chair, a sofa, a shelf.
_WHITE = [(0.93, 0.93, 0.91), (0.89, 0.88, 0.85), (0.95, 0.94, 0.90)]
_GREYS = [(0.62, 0.62, 0.62), (0.48, 0.49, 0.50), (0.75, 0.76, 0.77), (0.30, 0.30, 0.31)]
_WOODS = [(0.55, 0.38, 0.22), (0.70, 0.54, 0.36), (0.40, 0.26, 0.15), (0.78, 0.64, 0.46),
          (0.60, 0.33, 0.20)]
_DARK = [(0.12, 0.12, 0.13), (0.20, 0.18, 0.17)]
_FABRICS = [(0.25, 0.34, 0.58), (0.58, 0.20, 0.20), (0.30, 0.48, 0.34), (0.52, 0.52, 0.54),
            (0.76, 0.70, 0.58), (0.42, 0.27, 0.17), (0.35, 0.30, 0.45), (0.70, 0.60, 0.30)]
_PASTELS = [(0.85, 0.80, 0.70), (0.78, 0.81, 0.83), (0.74, 0.84, 0.78), (0.88, 0.80, 0.76),
            (0.80, 0.78, 0.88), (0.86, 0.84, 0.66)]
_PALETTES = {
    "wall": _WHITE + _PASTELS + _GREYS[2:3],
    "ceiling": _WHITE + _PASTELS[1:2] + _GREYS[2:3],
    "floor_wood": _WOODS,
    "floor_tile": _GREYS[:3] + [(0.80, 0.74, 0.63), (0.66, 0.60, 0.52)],
    "floor_carpet": _FABRICS + _GREYS,
    "table": _WOODS + _WHITE[:1] + _DARK[:1] + _GREYS[:2],
    "chair": _WOODS[:3] + _DARK + _GREYS[:2] + _FABRICS[:4],
    "bed_frame": _WOODS + _WHITE[:1] + _GREYS[1:2] + _DARK[1:],
    "bedding": _WHITE + _PASTELS + _FABRICS,
    "sofa": _FABRICS + _GREYS[:2] + _DARK[1:] + [(0.45, 0.28, 0.16)],
    "cabinet": _WOODS + _WHITE + _GREYS[:3],
    "door": _WOODS + _WHITE[:2] + _GREYS[:1],
    "window_frame": _WHITE[:2] + _GREYS[2:] + _WOODS[:1] + _DARK[:1],
    "glass": [(0.70, 0.80, 0.90), (0.85, 0.88, 0.90), (0.62, 0.72, 0.78)],
    "bookshelf": _WOODS + _WHITE[:1] + _DARK[:1] + _GREYS[:1],
    "picture_frame": _DARK + _WOODS[:3] + _WHITE[:1] + [(0.75, 0.60, 0.25)],
    "metal": _GREYS + _DARK + [(0.75, 0.60, 0.25)],
    "skirting": _WHITE[:1] + _WOODS[:2] + _GREYS[1:2] + _DARK[:1],
}


# --------------------------------------------------------------------------------------
# Scene description: parts and materials
# --------------------------------------------------------------------------------------

@dataclass
class _Parts:
    """All parts of a room as parallel arrays (built by :class:`_Builder`)."""

    kind: np.ndarray      # (P,) int: _BOX or _CYL
    center: np.ndarray    # (P, 3) world centre
    half: np.ndarray      # (P, 3) half extents in the part's frame (cylinder: r, r, h/2)
    yaw: np.ndarray       # (P,) rotation about +z
    label: np.ndarray     # (P,) int64 class id or -1
    mat: np.ndarray       # (P,) material row
    faces: np.ndarray     # (P,) faces to sample, bits (box: +x -x +y -y +z -z; cyl: side top bot)
    obj: np.ndarray       # (P,) object id (parts of one piece of furniture share it)
    shell: np.ndarray     # (P,) bool: floor / wall / ceiling slab of the room box
    materials: np.ndarray  # (M, _MAT_WIDTH)
    room: np.ndarray      # (3,) room extents; the room is [0, Lx] x [0, Ly] x [0, Lz]
    light: dict

    def __post_init__(self):
        # Texture axes of each part, longest first (see _surface_colour).
        self.axis_order = np.argsort(-self.half, axis=1, kind="stable")
        # Appearance is computed in float32: twice as fast, and far more precise than 8 bits.
        self.materials32 = self.materials.astype(np.float32)
        self.half32 = self.half.astype(np.float32)


class _Builder:
    """Accumulates parts and materials while a room is laid out."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.rows: list = []
        self.mats: list = []
        self.n_obj = 0

    # materials ------------------------------------------------------------------------
    def colour(self, palette: str, jitter: float = 0.035) -> np.ndarray:
        pal = _PALETTES[palette]
        base = np.asarray(pal[int(self.rng.integers(len(pal)))], dtype=np.float64)
        # Per-instance variation: brightness and a small per-channel shift.
        base = base * self.rng.uniform(0.9, 1.1) + self.rng.normal(0.0, jitter, 3)
        return np.clip(base, 0.03, 0.98)

    def material(self, kind: int, base, *, alt=None, alt2=None, amp: float = 0.0,
                 freq: float = 1.0, size: float = 0.0, noise_freq=(0.5, 2.0)) -> int:
        rng = self.rng
        row = np.zeros(_MAT_WIDTH)
        base = np.asarray(base, dtype=np.float64)
        row[_BASE] = base
        row[_ALT] = base * 0.7 if alt is None else alt
        row[_ALT2] = row[_ALT] if alt2 is None else alt2
        row[_KIND], row[_AMP], row[_FREQ], row[_SIZE] = kind, amp, freq, size
        dirs = rng.normal(size=(4, 3))
        row[_DIRS] = (dirs / np.linalg.norm(dirs, axis=1, keepdims=True)).ravel()
        row[_PHASE] = rng.uniform(0.0, 2.0 * np.pi, 4)
        row[_WFREQ] = rng.uniform(*noise_freq, 4)
        self.mats.append(row)
        return len(self.mats) - 1

    def plain(self, palette: str, amp=(0.02, 0.06)) -> int:
        return self.material(_PLAIN, self.colour(palette), amp=self.rng.uniform(*amp),
                             noise_freq=(0.4, 2.5))

    def wood(self, palette: str, plank: float = 0.0) -> int:
        """Wood grain; ``plank`` > 0 lays it out as floor boards of that width."""
        base = self.colour(palette)
        return self.material(_WOOD, base, amp=self.rng.uniform(0.1, 0.28),
                             freq=self.rng.uniform(10.0, 30.0), size=plank,
                             noise_freq=(1.0, 4.0))

    def fabric(self, palette: str) -> int:
        base = self.colour(palette)
        return self.material(_FABRIC, base, alt=base * self.rng.uniform(0.75, 0.9),
                             amp=self.rng.uniform(0.06, 0.15), freq=self.rng.uniform(12.0, 30.0),
                             noise_freq=(0.8, 3.0))

    def surface(self, palette: str, p_wood: float = 0.5) -> int:
        """Wood grain or plain paint, for furniture that comes in both."""
        return self.wood(palette) if self.rng.random() < p_wood else self.plain(palette)

    # parts ----------------------------------------------------------------------------
    def new_object(self) -> int:
        self.n_obj += 1
        return self.n_obj - 1

    def add(self, kind, obj, label, mat, center, half, yaw=0.0, faces=None, shell=False):
        if faces is None:
            faces = 0b111111 if kind == _BOX else 0b111
        self.rows.append((kind, obj, label, mat, tuple(center), tuple(half), float(yaw),
                          faces, shell))

    def finish(self, room, light) -> _Parts:
        kind, obj, label, mat, center, half, yaw, faces, shell = zip(*self.rows)
        return _Parts(kind=np.asarray(kind, np.int64), center=np.asarray(center, np.float64),
                      half=np.asarray(half, np.float64), yaw=np.asarray(yaw, np.float64),
                      label=np.asarray(label, np.int64), mat=np.asarray(mat, np.int64),
                      faces=np.asarray(faces, np.int64), obj=np.asarray(obj, np.int64),
                      shell=np.asarray(shell, bool), materials=np.stack(self.mats),
                      room=np.asarray(room, np.float64), light=light)


class _Object:
    """A local frame (x right, y to the front, z up, origin on the floor) for one object."""

    def __init__(self, b: _Builder, label: int, x: float, y: float, yaw: float, z0: float = 0.0):
        self.b, self.label = b, label
        self.origin = np.array([x, y, z0])
        self.yaw = yaw
        self.c, self.s = math.cos(yaw), math.sin(yaw)
        self.id = b.new_object()

    def _world(self, lc):
        x, y, z = lc
        return self.origin + np.array([self.c * x - self.s * y, self.s * x + self.c * y, z])

    def box(self, mat, lc, size, yaw=0.0):
        """A box of full ``size`` (sx, sy, sz) centred at local ``lc``, turned by ``yaw``."""
        self.b.add(_BOX, self.id, self.label, mat, self._world(lc),
                   np.asarray(size, float) / 2.0, self.yaw + yaw)

    def cyl(self, mat, lc, radius, height):
        """A vertical cylinder centred at local ``lc``."""
        self.b.add(_CYL, self.id, self.label, mat, self._world(lc),
                   (radius, radius, height / 2.0), self.yaw)


# --------------------------------------------------------------------------------------
# Layout: a room and its furniture
# --------------------------------------------------------------------------------------

class _Layout:
    """Free-space bookkeeping: floor footprints (AABBs) and occupied wall intervals."""

    def __init__(self, room):
        self.Lx, self.Ly, self.Lz = room
        self.wall_len = (self.Lx, self.Ly, self.Lx, self.Ly)
        self.foot: list = []                      # (xmin, xmax, ymin, ymax)
        self.wall_occ: list = [[], [], [], []]    # per wall: (s0, s1, z0, z1)

    def wall_pose(self, w: int, s: float, d: float):
        """World (x, y, yaw) of a point ``s`` along wall ``w`` and ``d`` into the room;
        the object's local +y then points into the room."""
        Lx, Ly = self.Lx, self.Ly
        return [(s, d, 0.0), (Lx - d, s, 0.5 * np.pi), (Lx - s, Ly - d, np.pi),
                (d, Ly - s, -0.5 * np.pi)][w]

    @staticmethod
    def aabb(x, y, yaw, w, d, pad=0.0):
        c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
        hx, hy = c * w / 2 + s * d / 2 + pad, s * w / 2 + c * d / 2 + pad
        return (x - hx, x + hx, y - hy, y + hy)

    def free(self, box, margin=0.04, ignore=(), walls=True) -> bool:
        """Whether an AABB is inside the room (when ``walls``) and clear of the footprints
        (except those with an index in ``ignore``)."""
        x0, x1, y0, y1 = box
        if walls and (x0 < 0.0 or y0 < 0.0 or x1 > self.Lx or y1 > self.Ly):
            return False
        for i, (a0, a1, b0, b1) in enumerate(self.foot):
            if i in ignore:
                continue
            if x0 < a1 + margin and a0 < x1 + margin and y0 < b1 + margin and b0 < y1 + margin:
                return False
        return True

    def wall_free(self, w, s0, s1, z0, z1, margin=0.06) -> bool:
        if s0 < 0.03 or s1 > self.wall_len[w] - 0.03:
            return False
        return not any(s0 < b + margin and a < s1 + margin and z0 < d and c < z1
                       for a, b, c, d in self.wall_occ[w])

    def place_on_wall(self, rng, width, depth, z0, z1, gap=0.02, front=0.0, tries=40,
                      walls=None):
        """Find a free spot on a wall; registers it and returns (x, y, yaw, wall, s)."""
        for _ in range(tries):
            w = int(rng.integers(4)) if walls is None else int(rng.choice(walls))
            L = self.wall_len[w]
            if L < width + 0.2:
                continue
            s = rng.uniform(width / 2 + 0.05, L - width / 2 - 0.05)
            if not self.wall_free(w, s - width / 2, s + width / 2, z0, z1):
                continue
            x, y, yaw = self.wall_pose(w, s, gap + depth / 2)
            box = None
            if depth > 0.0:
                fx, fy, _ = self.wall_pose(w, s, gap + (depth + front) / 2)
                box = self.aabb(fx, fy, yaw, width, depth + front)
                if not self.free(box):
                    continue
            self.wall_occ[w].append((s - width / 2, s + width / 2, z0, z1))
            if box is not None:
                self.foot.append(self.aabb(x, y, yaw, width, depth))
            return x, y, yaw, w, s
        return None

    def place_free(self, rng, width, depth, pad=0.0, margin=0.3, tries=40, yaw=None):
        """Find a free floor spot away from the walls; registers the bare footprint."""
        for _ in range(tries):
            a = rng.uniform(0, 2 * np.pi) if yaw is None else yaw
            x = rng.uniform(margin, self.Lx - margin)
            y = rng.uniform(margin, self.Ly - margin)
            bare = self.aabb(x, y, a, width, depth)
            # The bare footprint stays in the room; the padding (room for chairs) only has to
            # stay clear of other furniture.
            if self.free(bare) and self.free(self.aabb(x, y, a, width, depth, pad), walls=False):
                self.foot.append(bare)
                return x, y, a
        return None


def _shell(b: _Builder, lay: _Layout):
    """Floor, ceiling and walls as slabs just outside the room; only the inner face is
    sampled. Returns the wall material (skirting and pillars reuse it)."""
    Lx, Ly, Lz = lay.Lx, lay.Ly, lay.Lz
    T = _SHELL_T
    rng = b.rng
    wall_mat = b.plain("wall", amp=(0.02, 0.05))
    ceil_mat = b.plain("ceiling", amp=(0.01, 0.04))
    r = rng.random()
    if r < 0.4:
        floor_mat = b.wood("floor_wood", plank=rng.uniform(0.09, 0.2))
    elif r < 0.75:
        base = b.colour("floor_tile")
        grout = np.clip(base * rng.uniform(0.6, 1.3), 0.05, 0.95)
        floor_mat = b.material(_TILE, base, alt=grout, amp=rng.uniform(0.05, 0.14),
                               size=rng.uniform(0.3, 0.6), noise_freq=(0.5, 2.0))
    else:
        floor_mat = b.fabric("floor_carpet")
    obj = b.new_object()
    b.add(_BOX, obj, _CLS["floor"], floor_mat, (Lx / 2, Ly / 2, -T / 2), (Lx / 2, Ly / 2, T / 2),
          faces=1 << 4, shell=True)
    b.add(_BOX, obj, _CLS["ceiling"], ceil_mat, (Lx / 2, Ly / 2, Lz + T / 2),
          (Lx / 2, Ly / 2, T / 2), faces=1 << 5, shell=True)
    wall = _CLS["wall"]
    b.add(_BOX, obj, wall, wall_mat, (Lx / 2, -T / 2, Lz / 2), (Lx / 2, T / 2, Lz / 2),
          faces=1 << 2, shell=True)
    b.add(_BOX, obj, wall, wall_mat, (Lx + T / 2, Ly / 2, Lz / 2), (T / 2, Ly / 2, Lz / 2),
          faces=1 << 1, shell=True)
    b.add(_BOX, obj, wall, wall_mat, (Lx / 2, Ly + T / 2, Lz / 2), (Lx / 2, T / 2, Lz / 2),
          faces=1 << 3, shell=True)
    b.add(_BOX, obj, wall, wall_mat, (-T / 2, Ly / 2, Lz / 2), (T / 2, Ly / 2, Lz / 2),
          faces=1 << 0, shell=True)
    return wall_mat


def _on_wall(b, lay, name: str, width, depth, z0, z1, **where):
    """An object of class ``name`` in a free spot on a wall (:meth:`_Layout.place_on_wall`,
    drawing from ``b.rng``): ``(object, (x, y, yaw, wall, s))``, or None when no wall has
    room."""
    spot = lay.place_on_wall(b.rng, width, depth, z0, z1, **where)
    if spot is None:
        return None
    x, y, yaw, _, _ = spot
    return _Object(b, _CLS[name], x, y, yaw), spot


def _door(b, lay):
    rng = b.rng
    w, h = rng.uniform(0.78, 1.0), rng.uniform(1.95, 2.12)
    spot = lay.place_on_wall(rng, w + 0.16, 0.0, 0.0, h + 0.12)
    if spot is None:
        return None
    x, y, yaw, wall, s = spot
    # The swing area in front stays free of furniture.
    fx, fy, _ = lay.wall_pose(wall, s, 0.45)
    lay.foot.append(lay.aabb(fx, fy, yaw, w, 0.85))
    o = _Object(b, _CLS["door"], x, y, yaw)
    leaf = b.surface("door", 0.6)
    trim = leaf if rng.random() < 0.5 else b.plain("door")
    t = rng.uniform(0.025, 0.045)
    o.box(leaf, (0, t / 2, h / 2), (w, t, h))
    ft, fd = rng.uniform(0.04, 0.08), t + rng.uniform(0.01, 0.02)
    o.box(trim, (-(w + ft) / 2, fd / 2, (h + ft) / 2), (ft, fd, h + ft))
    o.box(trim, ((w + ft) / 2, fd / 2, (h + ft) / 2), (ft, fd, h + ft))
    o.box(trim, (0, fd / 2, h + ft / 2), (w, fd, ft))
    metal = b.plain("metal")
    hx = rng.choice([-1.0, 1.0]) * (w / 2 - 0.08)
    o.box(metal, (hx, t + 0.03, 1.0), (0.02, 0.06, 0.02))
    o.box(metal, (hx - np.sign(hx) * 0.05, t + 0.06, 1.0), (0.12, 0.02, 0.02))
    return wall, s - w / 2 - 0.08, s + w / 2 + 0.08


def _window(b, lay):
    rng = b.rng
    w = rng.uniform(0.6, 1.8)
    z0 = rng.uniform(0.7, 1.05)
    h = min(rng.uniform(0.9, 1.5), lay.Lz - 0.25 - z0)
    placed = _on_wall(b, lay, "window", w + 0.1, 0.0, z0 - 0.08, z0 + h + 0.05)
    if placed is None:
        return
    o, (x, y, yaw, _, _) = placed
    frame = b.surface("window_frame", 0.2)
    glass = b.material(_GLASS, b.colour("glass", 0.02), amp=rng.uniform(0.05, 0.15),
                       noise_freq=(0.5, 1.5))
    ft, fd = rng.uniform(0.04, 0.08), rng.uniform(0.04, 0.07)
    zc = z0 + h / 2
    o.box(glass, (0, 0.006, zc), (w, 0.012, h))
    o.box(frame, (-(w - ft) / 2, fd / 2, zc), (ft, fd, h))
    o.box(frame, ((w - ft) / 2, fd / 2, zc), (ft, fd, h))
    o.box(frame, (0, fd / 2, z0 + h - ft / 2), (w - 2 * ft, fd, ft))
    o.box(frame, (0, fd / 2, z0 + ft / 2), (w - 2 * ft, fd, ft))
    if w > 1.0 and rng.random() < 0.7:
        o.box(frame, (0, fd / 2, zc), (ft * 0.7, fd, h - 2 * ft))
    if rng.random() < 0.6:
        sd = rng.uniform(0.08, 0.18)
        o.box(frame, (0, sd / 2, z0 - 0.02), (w + 0.1, sd, 0.04))


def _picture(b, lay):
    rng = b.rng
    w, h = rng.uniform(0.3, 1.1), rng.uniform(0.3, 0.8)
    zc = rng.uniform(1.35, min(1.8, lay.Lz - 0.3 - h / 2))
    placed = _on_wall(b, lay, "picture", w, 0.0, zc - h / 2, zc + h / 2)
    if placed is None:
        return
    o, (x, y, yaw, _, _) = placed
    frame = b.surface("picture_frame", 0.4)
    colours = [np.clip(rng.uniform(0.05, 0.95, 3), 0, 1) for _ in range(3)]
    canvas = b.material(_CANVAS, colours[0], alt=colours[1], alt2=colours[2],
                        freq=rng.uniform(2.0, 9.0), amp=rng.uniform(0.05, 0.15),
                        noise_freq=(3.0, 12.0))
    ft, fd = rng.uniform(0.02, 0.05), rng.uniform(0.02, 0.04)
    o.box(canvas, (0, fd / 2 - 0.005, zc), (w - 2 * ft, fd - 0.01, h - 2 * ft))
    o.box(frame, (-(w - ft) / 2, fd / 2, zc), (ft, fd, h))
    o.box(frame, ((w - ft) / 2, fd / 2, zc), (ft, fd, h))
    o.box(frame, (0, fd / 2, zc + (h - ft) / 2), (w - 2 * ft, fd, ft))
    o.box(frame, (0, fd / 2, zc - (h - ft) / 2), (w - 2 * ft, fd, ft))


def _bed(b, lay):
    rng = b.rng
    w = rng.uniform(0.9, 1.1) if rng.random() < 0.4 else rng.uniform(1.35, 1.85)   # single/double
    L = rng.uniform(1.95, 2.15)
    hb_h = rng.uniform(0.75, 1.25)
    placed = _on_wall(b, lay, "bed", w + 0.06, L + 0.08, 0.0, hb_h, gap=0.02, front=0.4)
    if placed is None:
        return
    o, (x, y, yaw, _, _) = placed
    frame = b.surface("bed_frame", 0.6)
    fh = rng.uniform(0.2, 0.35)
    y0 = -(L + 0.08) / 2                         # back of the bed, at the wall
    o.box(frame, (0, 0.04, fh / 2), (w + 0.06, L, fh))
    o.box(frame, (0, y0 + 0.04, hb_h / 2), (w + 0.06, 0.08, hb_h))
    if rng.random() < 0.4:
        o.box(frame, (0, -y0 - 0.03, (fh + 0.25) / 2), (w + 0.06, 0.06, fh + 0.25))
    mat_h = rng.uniform(0.15, 0.25)
    mattress = b.fabric("bedding") if rng.random() < 0.5 else b.plain("bedding")
    top = fh + mat_h
    o.box(mattress, (0, 0.04, fh + mat_h / 2), (w, L - 0.04, mat_h))
    pillow = b.fabric("bedding")
    n_p = 1 if w < 1.2 else 2
    for i in range(n_p):
        px = 0.0 if n_p == 1 else (i - 0.5) * w / 2
        o.box(pillow, (px, y0 + 0.32, top + 0.06), (min(0.6, w / n_p - 0.08), 0.38, 0.13),
              yaw=rng.uniform(-0.08, 0.08))
    if rng.random() < 0.8:
        blanket = b.fabric("bedding")
        start = y0 + 0.08 + rng.uniform(0.55, 0.8)
        end = -y0 + 0.01
        o.box(blanket, (0, (start + end) / 2, top - 0.08), (w + 0.05, end - start, 0.18))


def _sofa(b, lay):
    rng = b.rng
    w, d = rng.uniform(1.4, 2.4), rng.uniform(0.8, 1.0)
    bh = rng.uniform(0.72, 0.95)
    placed = _on_wall(b, lay, "sofa", w, d, 0.0, bh, gap=rng.uniform(0.03, 0.12), front=0.9)
    if placed is None:
        return None
    o, (x, y, yaw, wall, s) = placed
    cover = b.fabric("sofa") if rng.random() < 0.8 else b.plain("sofa")
    cushion = cover if rng.random() < 0.6 else b.fabric("sofa")
    aw, ah = rng.uniform(0.1, 0.25), rng.uniform(0.55, 0.7)
    bt = rng.uniform(0.15, 0.25)
    base_h, seat_h = rng.uniform(0.2, 0.3), rng.uniform(0.42, 0.48)
    inner = w - 2 * aw
    o.box(cover, (0, 0, base_h / 2), (inner, d, base_h))
    o.box(cover, (0, -d / 2 + bt / 2, bh / 2), (w, bt, bh))
    for sx in (-1, 1):
        o.box(cover, (sx * (w - aw) / 2, 0, ah / 2), (aw, d, ah))
    n_c = 2 if inner < 1.5 else 3
    cw = inner / n_c
    for i in range(n_c):
        o.box(cushion, (-inner / 2 + cw * (i + 0.5), bt / 2, (base_h + seat_h) / 2),
              (cw - 0.01, d - bt, seat_h - base_h))
    # A coffee table in front, sometimes.
    if rng.random() < 0.6:
        tw, td = min(inner * rng.uniform(0.5, 0.8), 1.3), rng.uniform(0.45, 0.7)
        tx, ty, _ = lay.wall_pose(wall, s, d + 0.1 + rng.uniform(0.3, 0.45) + td / 2)
        box = lay.aabb(tx, ty, yaw, tw, td)
        if lay.free(box, margin=0.0):
            lay.foot.append(box)
            _table_parts(b, tx, ty, yaw, tw, td, rng.uniform(0.35, 0.48), round_top=False)
    return True


def _cabinet(b, lay):
    rng = b.rng
    style = rng.choice(["low", "tall", "drawers"], p=[0.45, 0.25, 0.3])
    w = rng.uniform(0.4, 1.2) if style != "tall" else rng.uniform(0.6, 1.2)
    d = rng.uniform(0.35, 0.6)
    h = {"low": rng.uniform(0.5, 0.9), "tall": rng.uniform(1.6, 2.1),
         "drawers": rng.uniform(0.7, 1.2)}[style]
    h = min(h, lay.Lz - 0.2)
    placed = _on_wall(b, lay, "cabinet", w, d, 0.0, h, gap=rng.uniform(0.02, 0.06), front=0.5)
    if placed is None:
        return None
    o, (x, y, yaw, _, _) = placed
    body = b.surface("cabinet", 0.5)
    panel = body if rng.random() < 0.6 else b.surface("cabinet", 0.5)
    metal = b.plain("metal")
    plinth = rng.uniform(0.0, 0.08)
    o.box(body, (0, 0, h / 2), (w, d, h))
    if style == "drawers":
        n = int(rng.integers(3, 6))
        ph = (h - plinth - 0.03) / n
        for i in range(n):
            zc = plinth + ph * (i + 0.5)
            o.box(panel, (0, d / 2 + 0.008, zc), (w - 0.04, 0.016, ph - 0.015))
            o.box(metal, (0, d / 2 + 0.03, zc + ph * 0.2), (min(0.2, w * 0.4), 0.025, 0.02))
    else:
        n = 1 if w < 0.6 else 2
        pw = (w - 0.03) / n
        ph = h - plinth - 0.03
        for i in range(n):
            xc = -w / 2 + 0.015 + pw * (i + 0.5)
            o.box(panel, (xc, d / 2 + 0.008, plinth + ph / 2), (pw - 0.01, 0.016, ph))
            hx = xc + (pw / 2 - 0.05) * (1 if i == 0 else -1) * (1 if n == 2 else -1)
            hz = plinth + ph * (0.85 if style == "low" else 0.5)
            o.box(metal, (hx, d / 2 + 0.03, hz), (0.02, 0.025, min(0.15, ph * 0.3)))
    if h < 1.3:
        _clutter_on(b, lay, x, y, yaw, w, d, h, n=int(rng.integers(0, 3)))
    return True


def _bookshelf(b, lay):
    rng = b.rng
    w, d = rng.uniform(0.6, 1.2), rng.uniform(0.25, 0.4)
    h = min(rng.uniform(1.0, 2.1), lay.Lz - 0.2)
    placed = _on_wall(b, lay, "bookshelf", w, d, 0.0, h, gap=rng.uniform(0.02, 0.05), front=0.5)
    if placed is None:
        return None
    o, (x, y, yaw, _, _) = placed
    wood = b.surface("bookshelf", 0.7)
    t = rng.uniform(0.018, 0.03)
    o.box(wood, (-(w - t) / 2, 0, h / 2), (t, d, h))
    o.box(wood, ((w - t) / 2, 0, h / 2), (t, d, h))
    o.box(wood, (0, -d / 2 + 0.005, h / 2), (w - 2 * t, 0.01, h))
    o.box(wood, (0, 0, h - t / 2), (w - 2 * t, d, t))
    plinth = rng.uniform(0.04, 0.1)
    o.box(wood, (0, 0, plinth / 2), (w - 2 * t, d, plinth))
    n_levels = max(2, int((h - plinth) // rng.uniform(0.28, 0.38)))
    gap = (h - plinth - t) / n_levels
    # Books: a few palettes of spine colours per shelf so runs of a series look alike.
    book_mats = [b.plain("bedding" if rng.random() < 0.3 else "sofa", amp=(0.02, 0.05))
                 for _ in range(3)]
    book_mats += [b.material(_PLAIN, rng.uniform(0.05, 0.9, 3), amp=0.03) for _ in range(4)]
    inner = w - 2 * t
    for k in range(n_levels):
        z_floor = plinth + k * gap
        if k > 0:
            o.box(wood, (0, 0, z_floor - t / 2), (inner, d - 0.01, t))
        if rng.random() < 0.15:
            continue                            # an empty shelf
        xpos = -inner / 2 + rng.uniform(0.0, 0.1)
        end = inner / 2 - rng.uniform(0.0, 0.25)
        while True:
            bw = rng.uniform(0.02, 0.06)
            if xpos + bw > end:
                break
            if rng.random() < 0.08:             # a gap in the row
                xpos += rng.uniform(0.05, 0.15)
                continue
            bh = min(gap - t - 0.01, gap * rng.uniform(0.55, 0.9))
            bd = d * rng.uniform(0.6, 0.9)
            mat = book_mats[int(rng.integers(len(book_mats)))]
            o.box(mat, (xpos + bw / 2, -d / 2 + 0.01 + bd / 2, z_floor + bh / 2), (bw, bd, bh))
            xpos += bw + rng.uniform(0.0, 0.004)
    return True


def _table_parts(b, x, y, yaw, w, d, h, round_top):
    rng = b.rng
    o = _Object(b, _CLS["table"], x, y, yaw)
    top = b.surface("table", 0.65)
    legs = top if rng.random() < 0.6 else b.plain("metal" if rng.random() < 0.5 else "table")
    t = rng.uniform(0.025, 0.05)
    if round_top:
        r = w / 2
        o.cyl(top, (0, 0, h - t / 2), r, t)
        pr = rng.uniform(0.035, 0.06)
        o.cyl(legs, (0, 0, (h - t) / 2), pr, h - t)
        o.cyl(legs, (0, 0, 0.015), min(0.3, r * 0.6), 0.03)
    else:
        o.box(top, (0, 0, h - t / 2), (w, d, t))
        lw = rng.uniform(0.035, 0.07)
        inset = rng.uniform(0.02, 0.08)
        cyl_legs = rng.random() < 0.4
        for sx in (-1, 1):
            for sy in (-1, 1):
                lc = (sx * (w / 2 - inset - lw / 2), sy * (d / 2 - inset - lw / 2), (h - t) / 2)
                if cyl_legs:
                    o.cyl(legs, lc, lw / 2, h - t)
                else:
                    o.box(legs, lc, (lw, lw, h - t))
        if rng.random() < 0.5 and h > 0.6:
            ah = rng.uniform(0.05, 0.1)
            za = h - t - ah / 2
            o.box(legs, (0, d / 2 - inset - lw / 2, za), (w - 2 * inset - 2 * lw, 0.02, ah))
            o.box(legs, (0, -(d / 2 - inset - lw / 2), za), (w - 2 * inset - 2 * lw, 0.02, ah))
    return o


def _chair(b, x, y, yaw):
    rng = b.rng
    o = _Object(b, _CLS["chair"], x, y, yaw)
    office = rng.random() < 0.3
    sw, sd = rng.uniform(0.4, 0.5), rng.uniform(0.4, 0.48)
    sh = rng.uniform(0.42, 0.5)
    st = rng.uniform(0.03, 0.08)
    seat = b.fabric("chair") if rng.random() < 0.5 else b.surface("chair", 0.6)
    frame = seat if rng.random() < 0.5 else b.surface("chair", 0.5)
    bt = rng.uniform(0.03, 0.07)
    back_h = rng.uniform(0.3, 0.5)
    o.box(seat, (0, 0, sh - st / 2), (sw, sd, st))
    o.box(seat if rng.random() < 0.6 else frame, (0, -sd / 2 + bt / 2, sh + back_h / 2 + 0.04),
          (sw * rng.uniform(0.85, 1.0), bt, back_h), yaw=0.0)
    if office:
        metal = b.plain("metal")
        o.cyl(metal, (0, 0, (sh - st) / 2 + 0.05), 0.03, sh - st - 0.1)
        o.box(metal, (0, -sd / 2 + bt / 2, sh + 0.02), (0.05, bt, 0.1))
        for k in range(5):
            a = 2 * np.pi * k / 5 + 0.3
            c, s = math.cos(a), math.sin(a)
            o.box(metal, (0.15 * c, 0.15 * s, 0.06), (0.3, 0.04, 0.03), yaw=a)
            o.cyl(metal, (0.29 * c, 0.29 * s, 0.025), 0.025, 0.05)
        if rng.random() < 0.5:
            for sx in (-1, 1):
                o.box(metal, (sx * (sw / 2 + 0.02), 0, sh + 0.2), (0.04, sd * 0.7, 0.03))
                o.box(metal, (sx * (sw / 2 + 0.02), 0, sh + 0.1), (0.03, 0.03, 0.2))
    else:
        lw = rng.uniform(0.025, 0.045)
        cyl_legs = rng.random() < 0.4
        for sx in (-1, 1):
            for sy in (-1, 1):
                lc = (sx * (sw / 2 - lw / 2 - 0.01), sy * (sd / 2 - lw / 2 - 0.01), (sh - st) / 2)
                if cyl_legs:
                    o.cyl(frame, lc, lw / 2, sh - st)
                else:
                    o.box(frame, lc, (lw, lw, sh - st))
        for sx in (-1, 1):                        # back posts
            o.box(frame, (sx * (sw / 2 - lw / 2 - 0.01), -sd / 2 + lw / 2 + 0.005,
                          sh + back_h / 2 + 0.02), (lw, lw, back_h + 0.04))


def _tables_and_chairs(b, lay):
    rng = b.rng
    n_tables = 1 + int(rng.random() < 0.45 and lay.Lx * lay.Ly > 16)
    for _ in range(n_tables):
        if rng.random() < 0.35:                  # a desk against a wall with one chair
            w, d, h = rng.uniform(1.0, 1.6), rng.uniform(0.6, 0.8), rng.uniform(0.72, 0.78)
            spot = lay.place_on_wall(rng, w, d, 0.0, h, gap=0.03, front=0.7)
            if spot is None:
                continue
            x, y, yaw, wall, s = spot
            _table_parts(b, x, y, yaw, w, d, h, round_top=False)
            _clutter_on(b, lay, x, y, yaw, w, d, h, n=int(rng.integers(1, 5)))
            cx, cy, _ = lay.wall_pose(wall, s + rng.uniform(-0.2, 0.2), 0.03 + d + 0.3)
            box = lay.aabb(cx, cy, yaw, 0.55, 0.55)
            if lay.free(box, margin=0.0):
                lay.foot.append(box)
                _chair(b, cx, cy, yaw + np.pi + rng.uniform(-0.4, 0.4))
            continue
        round_top = rng.random() < 0.3
        if round_top:
            w = d = 2 * rng.uniform(0.4, 0.6)
        else:
            w, d = rng.uniform(0.9, 1.8), rng.uniform(0.7, 1.0)
        h = rng.uniform(0.7, 0.78)
        spot = lay.place_free(rng, w, d, pad=0.55, margin=0.6,
                              yaw=rng.choice([0.0, 0.5 * np.pi]) + rng.uniform(-0.15, 0.15))
        if spot is None:
            continue
        x, y, yaw = spot
        table_foot = len(lay.foot) - 1
        _table_parts(b, x, y, yaw, w, d, h, round_top)
        _clutter_on(b, lay, x, y, yaw, w, d, h, n=int(rng.integers(1, 6)), round_top=round_top)
        # Chairs around it, each facing the table (its local +y towards the centre): as
        # (angle of the direction from the centre, distance, offset along the side) in the
        # table's frame.
        if round_top:
            n = int(rng.integers(2, 5))
            angles = 2 * np.pi * np.arange(n) / n + rng.uniform(0, 2 * np.pi)
            seats = [(a, w / 2 + 0.28, 0.0) for a in angles]
        else:
            along = [0.0] if w < 1.2 else [-w / 4, w / 4]
            slots = ([(0.5 * np.pi, d / 2 + 0.28, x_) for x_ in along]
                     + [(-0.5 * np.pi, d / 2 + 0.28, x_) for x_ in along]
                     + [(0.0, w / 2 + 0.28, 0.0), (np.pi, w / 2 + 0.28, 0.0)])
            keep = rng.permutation(len(slots))[:int(rng.integers(2, len(slots) + 1))]
            seats = [slots[i] for i in keep]
        c, s = math.cos(yaw), math.sin(yaw)
        for a, dist, off in seats:
            lx = dist * math.cos(a) - off * math.sin(a)
            ly = dist * math.sin(a) + off * math.cos(a)
            px, py = x + c * lx - s * ly, y + s * lx + c * ly
            face = math.atan2(y - py, x - px) - 0.5 * np.pi + rng.uniform(-0.3, 0.3)
            box = lay.aabb(px, py, face, 0.5, 0.5)
            # A chair's box may reach under its own table's top, above the seat.
            if lay.free(box, margin=0.0, ignore=(table_foot,)):
                lay.foot.append(box)
                _chair(b, px, py, face)
    for _ in range(int(rng.integers(0, 3))):     # a few chairs standing anywhere
        spot = lay.place_free(rng, 0.5, 0.5, margin=0.3)
        if spot is not None:
            _chair(b, *spot)


def _clutter_mat(b):
    rng = b.rng
    base = np.clip(rng.uniform(0.05, 0.95, 3), 0, 1)
    if rng.random() < 0.3:
        return b.material(_FABRIC, base, amp=rng.uniform(0.05, 0.12),
                          freq=rng.uniform(15, 30), noise_freq=(1.0, 3.0))
    return b.material(_PLAIN, base, amp=rng.uniform(0.02, 0.08), noise_freq=(1.0, 6.0))


def _clutter_on(b, lay, x, y, yaw, w, d, h, n, round_top=False):
    """``n`` small objects standing on a surface of size ``w`` x ``d`` at height ``h``."""
    rng = b.rng
    o = _Object(b, _CLUTTER, x, y, yaw, z0=h)
    placed = []
    for _ in range(n * 6):
        if len(placed) == n:
            break
        cyl = rng.random() < 0.4
        sx, sy = (rng.uniform(0.05, 0.3), rng.uniform(0.05, 0.3)) if not cyl else (0, 0)
        r = rng.uniform(0.03, 0.1)
        if cyl:
            sx = sy = 2 * r
        sz = rng.uniform(0.03, 0.3)
        if round_top:
            rad = rng.uniform(0, w / 2 - max(sx, sy) / 2 * 1.5)
            a = rng.uniform(0, 2 * np.pi)
            lx, ly = rad * math.cos(a), rad * math.sin(a)
        else:
            if w - sx < 0.04 or d - sy < 0.04:
                continue
            lx = rng.uniform(-(w - sx) / 2 + 0.02, (w - sx) / 2 - 0.02)
            ly = rng.uniform(-(d - sy) / 2 + 0.02, (d - sy) / 2 - 0.02)
        rect = (lx - sx / 2, lx + sx / 2, ly - sy / 2, ly + sy / 2)
        if any(rect[0] < p[1] and p[0] < rect[1] and rect[2] < p[3] and p[2] < rect[3]
               for p in placed):
            continue
        placed.append(rect)
        mat = _clutter_mat(b)
        if cyl:
            o.cyl(mat, (lx, ly, sz / 2), r, sz)
        else:
            o.box(mat, (lx, ly, sz / 2), (sx, sy, sz), yaw=rng.uniform(-0.5, 0.5))


def _floor_clutter(b, lay, n):
    rng = b.rng
    for _ in range(n):
        cyl = rng.random() < 0.35
        s = rng.uniform(0.12, 0.5)
        spot = lay.place_free(rng, s, s, margin=0.15)
        if spot is None:
            continue
        x, y, yaw = spot
        o = _Object(b, _CLUTTER, x, y, yaw)
        hgt = rng.uniform(0.1, 0.6)
        if cyl:
            o.cyl(_clutter_mat(b), (0, 0, hgt / 2), s / 2, hgt)
        else:
            o.box(_clutter_mat(b), (0, 0, hgt / 2), (s, s * rng.uniform(0.5, 1.0), hgt))


def _skirting_and_pillar(b, lay, wall_mat, doors):
    rng = b.rng
    if rng.random() < 0.3:                        # a pillar or a stretch of thicker wall
        pw, pd = rng.uniform(0.3, 0.8), rng.uniform(0.15, 0.5)
        spot = lay.place_on_wall(rng, pw, pd, 0.0, lay.Lz, gap=0.0)
        if spot is not None:
            x, y, yaw, _, _ = spot
            _Object(b, _CLS["wall"], x, y, yaw).box(wall_mat, (0, 0, lay.Lz / 2), (pw, pd, lay.Lz))
    if rng.random() < 0.65:
        mat = b.surface("skirting", 0.4)
        h, t = rng.uniform(0.06, 0.12), rng.uniform(0.01, 0.018)
        for w in range(4):
            L = lay.wall_len[w]
            cuts = sorted((s0, s1) for (dw, s0, s1) in doors if dw == w)
            start = 0.0
            segs = []
            for s0, s1 in cuts:
                segs.append((start, max(start, s0)))
                start = max(start, s1)
            segs.append((start, L))
            for s0, s1 in segs:
                if s1 - s0 < 0.05:
                    continue
                x, y, yaw = lay.wall_pose(w, (s0 + s1) / 2, t / 2)
                _Object(b, _CLS["wall"], x, y, yaw).box(mat, (0, 0, h / 2), (s1 - s0, t, h))


def _build_room(rng: np.random.Generator) -> _Parts:
    Lx, Ly, Lz = rng.uniform(3.6, 7.0), rng.uniform(3.2, 6.0), rng.uniform(2.5, 3.1)
    b = _Builder(rng)
    lay = _Layout((Lx, Ly, Lz))
    wall_mat = _shell(b, lay)
    doors = [d for d in (_door(b, lay) for _ in range(1 + int(rng.random() < 0.3))) if d]
    for _ in range(int(rng.integers(1, 4))):
        _window(b, lay)
    _skirting_and_pillar(b, lay, wall_mat, doors)
    if rng.random() < 0.55:
        _bed(b, lay)
    if rng.random() < 0.65:
        _sofa(b, lay)
    _tables_and_chairs(b, lay)
    if rng.random() < 0.7:
        for _ in range(int(rng.integers(1, 3))):
            _bookshelf(b, lay)
    for _ in range(int(rng.integers(1, 4))):
        _cabinet(b, lay)
    for _ in range(int(rng.integers(1, 4))):
        _picture(b, lay)
    _floor_clutter(b, lay, int(rng.integers(2, 7)))
    if rng.random() < 0.7:                        # a ceiling lamp
        r, t = rng.uniform(0.12, 0.3), rng.uniform(0.04, 0.12)
        o = _Object(b, _CLUTTER, Lx / 2 + rng.uniform(-0.5, 0.5), Ly / 2 + rng.uniform(-0.5, 0.5),
                    0.0, z0=Lz - t)
        o.cyl(b.material(_PLAIN, np.clip(b.colour("ceiling") * 1.05, 0, 1), amp=0.02),
              (0, 0, t / 2), r, t)
    d = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), -1.0])
    light = {
        "ambient": rng.uniform(0.42, 0.52),
        "sun": rng.uniform(0.2, 0.35),
        "sun_dir": d / np.linalg.norm(d),
        "lamp": rng.uniform(0.3, 0.5),
        "lamp_pos": np.array([Lx / 2 + rng.uniform(-0.5, 0.5), Ly / 2 + rng.uniform(-0.5, 0.5),
                              Lz - 0.15]),
    }
    return b.finish((Lx, Ly, Lz), light)


# --------------------------------------------------------------------------------------
# Appearance: texture and light, shared by the point cloud and the renderer
# --------------------------------------------------------------------------------------

def _rotate_z(v: np.ndarray, c: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Rotate rows of ``v`` (n, 3) about +z by angles with cosines ``c`` and sines ``s``."""
    out = np.empty_like(v)
    out[:, 0] = c * v[:, 0] - s * v[:, 1]
    out[:, 1] = s * v[:, 0] + c * v[:, 1]
    out[:, 2] = v[:, 2]
    return out


def _to_local(parts: _Parts, part: np.ndarray, p: np.ndarray) -> np.ndarray:
    yaw = parts.yaw[part]
    return _rotate_z(p - parts.center[part], np.cos(yaw), -np.sin(yaw))


def _surface_colour(parts: _Parts, part: np.ndarray, p_local: np.ndarray,
                    p_world: np.ndarray, n_world: np.ndarray) -> np.ndarray:
    """Lit colour in [0, 1] of surface points, shape (n, 3).

    The texture is a function of the point in its part's frame, so the point cloud and every
    frame agree on it; the light is Lambertian and therefore independent of the viewpoint.
    """
    m = parts.materials32[parts.mat[part]]
    kind = m[:, _KIND].astype(np.int64)
    half = parts.half32[part]
    p_local = p_local.astype(np.float32)
    p_world = p_world.astype(np.float32)
    n_world = n_world.astype(np.float32)
    dirs = m[:, _DIRS].reshape(-1, 4, 3)
    waves = np.einsum("nkj,nj->nk", dirs, p_local)
    noise = np.sin(2 * np.pi * m[:, _WFREQ] * waves + m[:, _PHASE]).mean(axis=1)
    # Texture coordinates: the part's axes from longest to shortest (grain runs along a
    # plank, tiles lie in the floor's plane).
    order = parts.axis_order[part]
    uvw = np.take_along_axis(p_local, order, axis=1)
    u, v, w = uvw[:, 0], uvw[:, 1], uvw[:, 2]
    amp, freq = m[:, _AMP], m[:, _FREQ]
    base, alt, alt2 = m[:, _BASE], m[:, _ALT], m[:, _ALT2]
    col = base * (1.0 + amp * noise)[:, None]                       # _PLAIN
    sel = kind == _WOOD
    if sel.any():
        uu, vv, ww = u[sel], v[sel], w[sel]
        size = m[sel, _SIZE]
        planks = size > 0
        # Floors: planks of width `size` laid along u, ends staggered, each its own shade.
        sz = np.where(planks, size, 1.0)
        row = np.floor(vv / sz)
        h = np.sin(row * 12.9898 + 4.1) * 43758.5453
        h = h - np.floor(h)
        along = (uu + 1.7 * h) / 1.3
        seam = planks & ((np.abs(vv / sz - np.round(vv / sz)) * sz < 0.002)
                         | (np.abs(along - np.round(along)) * 1.3 < 0.002))
        shade = 1 + np.where(planks, 0.16 * (2 * h - 1), 0.0)
        ring = np.sin(2 * np.pi * freq[sel] * (0.9 * vv + 0.4 * ww + 3.0 * h * planks
                      + 0.012 * np.sin(2 * np.pi * 2.3 * uu + m[sel, _PHASE.start])
                      + 0.008 * noise[sel]))
        dark = ((ring + 1.0) / 2.0) ** 3
        wood = base[sel] * (shade * (1 + 0.05 * noise[sel]) * (1 - amp[sel] * dark))[:, None]
        col[sel] = np.where(seam[:, None], base[sel] * 0.55, wood)
    sel = kind == _FABRIC
    if sel.any():
        f = freq[sel]
        weave = (np.sin(2 * np.pi * f * (u[sel] + v[sel] + w[sel]))
                 * np.sin(2 * np.pi * f * (u[sel] - v[sel] + 0.5 * w[sel])))
        mix = (0.5 + 0.5 * weave)[:, None]
        col[sel] = ((base[sel] * (1 - mix) + alt[sel] * mix)
                    * (1 + amp[sel] * weave + 0.6 * amp[sel] * noise[sel])[:, None])
    sel = kind == _TILE
    if sel.any():
        size = m[sel, _SIZE]
        a, bb = u[sel] / size + 0.5, v[sel] / size + 0.5
        fa, fb = a - np.floor(a), bb - np.floor(bb)
        g = 0.006 / size
        grout = (np.minimum(fa, 1 - fa) < g) | (np.minimum(fb, 1 - fb) < g)
        h = np.sin(np.floor(a) * 12.9898 + np.floor(bb) * 78.233) * 43758.5453
        h = h - np.floor(h)
        tile = base[sel] * (1 + amp[sel] * (2 * h - 1) + 0.03 * noise[sel])[:, None]
        col[sel] = np.where(grout[:, None], alt[sel], tile)
    sel = kind == _CANVAS
    if sel.any():
        f = freq[sel]
        m1 = 0.5 + 0.5 * np.sin(2 * np.pi * f * waves[sel, 0] + m[sel, _PHASE.start])
        m2 = 0.5 + 0.5 * np.sin(2 * np.pi * 1.7 * f * waves[sel, 1] + m[sel, _PHASE.start + 1])
        m2 = (m2 ** 2)[:, None]
        c = base[sel] * m1[:, None] + alt[sel] * (1 - m1)[:, None]
        col[sel] = (c * (1 - m2) + alt2[sel] * m2) * (1 + amp[sel] * noise[sel])[:, None]
    sel = kind == _GLASS
    if sel.any():
        hv = np.maximum(np.take_along_axis(half[sel], order[sel], axis=1)[:, 1], 1e-6)
        streak = (np.sin(2 * np.pi * 2.5 * (u[sel] + v[sel]) + m[sel, _PHASE.start]) > 0.85)
        col[sel] = (base[sel] * (1 + amp[sel] * v[sel] / hv)[:, None]
                    + 0.08 * streak[:, None])
    col = np.clip(col, 0.0, 1.0)
    L = parts.light
    sun = np.clip(-(n_world @ L["sun_dir"]), 0.0, None)
    to_lamp = L["lamp_pos"] - p_world
    dist = np.linalg.norm(to_lamp, axis=1)
    lamp = np.clip(np.einsum("ij,ij->i", n_world, to_lamp) / np.maximum(dist, 1e-6), 0.0, None)
    lamp = lamp / (1.0 + (dist / 3.0) ** 2)
    shade = L["ambient"] + L["sun"] * sun + L["lamp"] * lamp
    return np.clip(col * shade[:, None], 0.0, 1.0)


# --------------------------------------------------------------------------------------
# Point sampling
# --------------------------------------------------------------------------------------

def _face_table(parts: _Parts):
    """Every sampleable face as (part, face, area)."""
    P = len(parts.kind)
    h = parts.half
    box_area = np.stack([4 * h[:, 1] * h[:, 2]] * 2 + [4 * h[:, 0] * h[:, 2]] * 2
                        + [4 * h[:, 0] * h[:, 1]] * 2, axis=1)
    cyl_area = np.stack([2 * np.pi * h[:, 0] * 2 * h[:, 2], np.pi * h[:, 0] ** 2,
                         np.pi * h[:, 0] ** 2, np.zeros(P), np.zeros(P), np.zeros(P)], axis=1)
    area = np.where((parts.kind == _BOX)[:, None], box_area, cyl_area)
    bits = (parts.faces[:, None] >> np.arange(6)[None, :]) & 1
    area = area * bits
    part, face = np.nonzero(area > 0)
    return part, face, area[part, face]


def _sample_surfaces(parts: _Parts, n: int, rng: np.random.Generator):
    """``n`` area-uniform samples on the parts' faces: part, local point, local normal."""
    fpart, fface, farea = _face_table(parts)
    counts = rng.multinomial(n, farea / farea.sum())
    part = np.repeat(fpart, counts)
    face = np.repeat(fface, counts)
    half = parts.half[part]
    r = rng.random((n, 3))
    p = (2 * r - 1) * half
    nrm = np.zeros((n, 3))
    box = parts.kind[part] == _BOX
    # Boxes: face f lies on axis f // 2, on the + side for even f.
    ib = np.nonzero(box)[0]
    ax = face[ib] // 2
    sign = np.where(face[ib] % 2 == 0, 1.0, -1.0)
    p[ib, ax] = sign * half[ib, ax]
    nrm[ib, ax] = sign
    # Cylinders: face 0 is the side, 1 the top, 2 the bottom.
    ic = np.nonzero(~box)[0]
    fc = face[ic]
    theta = 2 * np.pi * r[ic, 0]
    rad = half[ic, 0] * np.where(fc == 0, 1.0, np.sqrt(r[ic, 1]))
    p[ic, 0], p[ic, 1] = rad * np.cos(theta), rad * np.sin(theta)
    p[ic, 2] = np.where(fc == 0, p[ic, 2], np.where(fc == 1, 1.0, -1.0) * half[ic, 2])
    nrm[ic, 0] = np.where(fc == 0, np.cos(theta), 0.0)
    nrm[ic, 1] = np.where(fc == 0, np.sin(theta), 0.0)
    nrm[ic, 2] = np.where(fc == 0, 0.0, np.where(fc == 1, 1.0, -1.0))
    return part, p, nrm


def _world_aabbs(parts: _Parts):
    c, s = np.abs(np.cos(parts.yaw)), np.abs(np.sin(parts.yaw))
    h = parts.half
    ext = np.stack([c * h[:, 0] + s * h[:, 1], s * h[:, 0] + c * h[:, 1], h[:, 2]], axis=1)
    return parts.center - ext, parts.center + ext


def _inside(parts: _Parts, k: int, q: np.ndarray) -> np.ndarray:
    """Which rows of ``q`` lie strictly inside part ``k``."""
    d = q - parts.center[k]
    c, s = math.cos(parts.yaw[k]), math.sin(parts.yaw[k])
    lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    h = parts.half[k]
    inz = np.abs(d[:, 2]) < h[2]
    if parts.kind[k] == _BOX:
        return inz & (np.abs(lx) < h[0]) & (np.abs(ly) < h[1])
    return inz & (lx * lx + ly * ly < h[0] * h[0])


def _visible(parts: _Parts, p_world: np.ndarray, n_world: np.ndarray) -> np.ndarray:
    """False for samples whose outside neighbourhood is inside another part (hidden
    contact faces, the floor under a cabinet, the wall behind a picture) or outside the room."""
    q = p_world + _HIDE_EPS * n_world
    keep = np.all((q > 0.0) & (q < parts.room), axis=1)
    lo, hi = _world_aabbs(parts)
    for obj in np.unique(parts.obj):
        ks = np.nonzero(parts.obj == obj)[0]
        olo, ohi = lo[ks].min(axis=0), hi[ks].max(axis=0)
        cand = np.nonzero(keep & np.all((q > olo) & (q < ohi), axis=1))[0]
        if cand.size == 0:
            continue
        hidden = np.zeros(cand.size, bool)
        qc = q[cand]
        for k in ks:
            hidden |= _inside(parts, k, qc)
        keep[cand[hidden]] = False
    return keep


def _sample_points(parts: _Parts, n_points: int, rng: np.random.Generator):
    """Exactly ``n_points`` visible surface samples: part ids, local xyz, world xyz, normals."""
    chunks = []
    have = 0
    draw = int(n_points * 1.4) + 64
    for _ in range(50):
        part, p_l, n_l = _sample_surfaces(parts, draw, rng)
        c, s = np.cos(parts.yaw[part]), np.sin(parts.yaw[part])
        p_w = _rotate_z(p_l, c, s) + parts.center[part]
        n_w = _rotate_z(n_l, c, s)
        keep = _visible(parts, p_w, n_w)
        chunks.append((part[keep], p_l[keep], p_w[keep], n_w[keep]))
        have += int(keep.sum())
        if have >= n_points:
            break
        draw = max(int((n_points - have) * 1.6), 256)
    else:
        # Unreachable for rooms made by _build_room (most of the shell is always visible).
        raise RuntimeError(f"could not sample {n_points} visible points: only {have} found")
    part, p_l, p_w, n_w = (np.concatenate(a) for a in zip(*chunks))
    pick = rng.choice(part.size, n_points, replace=False)
    return part[pick], p_l[pick], p_w[pick], n_w[pick]


# --------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------

def _intrinsics(height: int, width: int) -> np.ndarray:
    """ScanNet's depth camera (fx = fy = 577.87 at 640x480) rescaled to the frame size."""
    return np.array([[SCANNET_DEPTH_FOCAL * width / 640.0, 0.0, (width - 1) / 2.0],
                     [0.0, SCANNET_DEPTH_FOCAL * height / 480.0, (height - 1) / 2.0],
                     [0.0, 0.0, 1.0]])


def _look_at(eye, target, roll=0.0) -> np.ndarray:
    """Camera-to-world pose with +z towards ``target``, x right and y down (world z up)."""
    f = target - eye
    f = f / np.linalg.norm(f)
    x = np.cross(f, [0.0, 0.0, 1.0])
    x = x / np.linalg.norm(x)
    y = np.cross(f, x)
    if roll:
        c, s = math.cos(roll), math.sin(roll)
        x, y = c * x + s * y, -s * x + c * y
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, y, f, eye
    return pose


def _place_cameras(parts: _Parts, n_frames: int, rng: np.random.Generator) -> list:
    """Poses near the walls at eye height looking into the room: even frames down at the
    furniture, odd frames level or up at the upper walls and ceiling."""
    Lx, Ly, Lz = parts.room
    lo, hi = _world_aabbs(parts)
    solid = ~parts.shell
    lo, hi = lo[solid] - 0.25, hi[solid] + 0.25
    centre = np.array([Lx / 2, Ly / 2])
    theta0 = rng.uniform(0, 2 * np.pi)
    poses = []
    for k in range(n_frames):
        eye = None
        for attempt in range(60):
            spread = 0.35 if attempt < 30 else 1.0
            a = theta0 + 2 * np.pi * (k + rng.uniform(-spread, spread)) / n_frames
            inset = rng.uniform(0.35, 0.8) + (0.0 if attempt < 30 else rng.uniform(0, 1.5))
            xy = centre + np.array([max(Lx / 2 - inset, 0.3) * math.cos(a),
                                    max(Ly / 2 - inset, 0.3) * math.sin(a)])
            xy = np.clip(xy, 0.3, [Lx - 0.3, Ly - 0.3])
            cand = np.array([xy[0], xy[1], rng.uniform(1.3, 1.75)])
            if attempt >= 50:
                cand[2] = min(Lz - 0.35, 2.1)
            if not np.any(np.all((cand > lo) & (cand < hi), axis=1)):
                eye = cand
                break
        if eye is None:
            # Above the middle of the room: furniture there (tables, chairs) stays below
            # 1 m and the lamp hangs higher than Lz - 0.15 m.
            eye = np.array([Lx / 2 + rng.uniform(-0.3, 0.3), Ly / 2 + rng.uniform(-0.3, 0.3),
                            min(Lz - 0.3, 2.2)])
        # Alternate views down at the furniture and floor with level-to-upward views of the
        # upper walls and the ceiling, so that every surface class is seen by some frame.
        z_range = (0.2, 0.9) if k % 2 == 0 else (1.4, Lz + 0.3)
        for _ in range(20):
            target = np.array([Lx / 2 + rng.uniform(-0.25, 0.25) * Lx,
                               Ly / 2 + rng.uniform(-0.25, 0.25) * Ly, rng.uniform(*z_range)])
            if np.linalg.norm((target - eye)[:2]) > 1.2:
                break
        else:
            target = eye + np.array([1.0, 0.0, -0.5])
        poses.append(_look_at(eye, target, roll=rng.uniform(-0.05, 0.05)))
    return poses


_BOX_EDGES = np.array([(a, a | bit) for a in range(8) for bit in (1, 2, 4) if not a & bit])


def _screen_boxes(parts, idx, R, o, K, H, W):
    """Pixel rectangles (u0, u1, v0, v1) covering the image of each part's bounding box
    clipped to the near plane, and a flag for parts out of view."""
    lo, hi = _world_aabbs(parts)
    lo, hi = lo[idx], hi[idx]
    corners = np.stack([np.where(np.array([i & 1, i & 2, i & 4], bool), hi, lo)
                        for i in range(8)], axis=1)              # (n, 8, 3)
    cam = (corners - o) @ R                                     # world -> camera
    # Clip: the box's part in front of the near plane is the hull of its corners there and
    # of the points where its edges cross the plane.
    a, b = cam[:, _BOX_EDGES[:, 0]], cam[:, _BOX_EDGES[:, 1]]
    za, zb = a[..., 2], b[..., 2]
    cross = (za - _NEAR) * (zb - _NEAR) < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.where(cross, (_NEAR - za) / (zb - za), 0.0)
    cut = a + f[..., None] * (b - a)
    pts = np.concatenate([cam, cut], axis=1)                    # (n, 20, 3)
    valid = np.concatenate([cam[..., 2] >= _NEAR, cross], axis=1)
    zs = np.maximum(pts[..., 2], _NEAR)
    u = K[0, 0] * pts[..., 0] / zs + K[0, 2]
    v = K[1, 1] * pts[..., 1] / zs + K[1, 2]
    u0 = np.floor(np.where(valid, u, np.inf).min(axis=1)) - 1
    u1 = np.ceil(np.where(valid, u, -np.inf).max(axis=1)) + 1
    v0 = np.floor(np.where(valid, v, np.inf).min(axis=1)) - 1
    v1 = np.ceil(np.where(valid, v, -np.inf).max(axis=1)) + 1
    empty = ~valid.any(axis=1)
    u0 = np.clip(np.where(empty, 0, u0), 0, W)
    u1 = np.clip(np.where(empty, -1, u1), -1, W - 1)
    v0 = np.clip(np.where(empty, 0, v0), 0, H)
    v1 = np.clip(np.where(empty, -1, v1), -1, H - 1)
    empty |= (u1 < u0) | (v1 < v0)
    return u0.astype(np.int64), u1.astype(np.int64), v0.astype(np.int64), v1.astype(np.int64), empty


def _intersect(parts, part, o, d):
    """Ray parameter of the first hit of rays ``o + t d`` (d per row) with ``part`` per row;
    ``inf`` where they miss."""
    c, s = np.cos(parts.yaw[part]), -np.sin(parts.yaw[part])
    ol = _rotate_z(o[None, :] - parts.center[part], c, s)
    dl = _rotate_z(d, c, s)
    h = parts.half[part]
    t = np.full(part.size, np.inf)
    box = parts.kind[part] == _BOX
    if box.any():
        ob, db, hb = ol[box], dl[box], h[box]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / np.where(db == 0.0, 1e-30, db)
        t1, t2 = (-hb - ob) * inv, (hb - ob) * inv
        tn = np.minimum(t1, t2).max(axis=1)
        tf = np.maximum(t1, t2).min(axis=1)
        t[box] = np.where((tn <= tf) & (tn > _NEAR), tn, np.inf)
    cyl = ~box
    if cyl.any():
        oc, dc, hc = ol[cyl], dl[cyl], h[cyl]
        a = dc[:, 0] ** 2 + dc[:, 1] ** 2
        bq = 2 * (oc[:, 0] * dc[:, 0] + oc[:, 1] * dc[:, 1])
        cq = oc[:, 0] ** 2 + oc[:, 1] ** 2 - hc[:, 0] ** 2
        disc = bq * bq - 4 * a * cq
        with np.errstate(divide="ignore", invalid="ignore"):
            ts = (-bq - np.sqrt(np.maximum(disc, 0.0))) / (2 * a)
            zs = oc[:, 2] + ts * dc[:, 2]
            side = np.where((disc >= 0) & (a > 1e-12) & (ts > _NEAR) & (np.abs(zs) <= hc[:, 2]),
                            ts, np.inf)
            cap_z = np.where(oc[:, 2] > 0, hc[:, 2], -hc[:, 2])
            tc = (cap_z - oc[:, 2]) / dc[:, 2]
            xc, yc = oc[:, 0] + tc * dc[:, 0], oc[:, 1] + tc * dc[:, 1]
            cap = np.where((tc > _NEAR) & (xc * xc + yc * yc <= hc[:, 0] ** 2)
                           & (np.abs(oc[:, 2]) > hc[:, 2]), tc, np.inf)
        t[cyl] = np.minimum(side, cap)
    return t


def _local_normals(parts, part, p_local):
    h = parts.half[part]
    n = np.zeros_like(p_local)
    box = parts.kind[part] == _BOX
    rel = np.abs(p_local) / h
    ax = np.argmax(rel, axis=1)
    rows = np.nonzero(box)[0]
    n[rows, ax[rows]] = np.sign(p_local[rows, ax[rows]])
    rows = np.nonzero(~box)[0]
    pl, hh = p_local[rows], h[rows]
    radial = np.hypot(pl[:, 0], pl[:, 1]) / hh[:, 0]
    on_cap = np.abs(pl[:, 2]) / hh[:, 2] > radial
    rad = np.maximum(np.hypot(pl[:, 0], pl[:, 1]), 1e-12)
    n[rows, 0] = np.where(on_cap, 0.0, pl[:, 0] / rad)
    n[rows, 1] = np.where(on_cap, 0.0, pl[:, 1] / rad)
    n[rows, 2] = np.where(on_cap, np.sign(pl[:, 2]), 0.0)
    return n


def _render(parts: _Parts, pose: np.ndarray, K: np.ndarray, H: int, W: int,
            rng: np.random.Generator):
    """Colour and depth images of the room seen from ``pose``; the nearest hit per pixel."""
    R, o = pose[:3, :3], pose[:3, 3]
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    # Camera rays with unit z, so the ray parameter t is the depth along the optical axis.
    dc = np.stack([(uu.ravel() - K[0, 2]) / K[0, 0], (vv.ravel() - K[1, 2]) / K[1, 1],
                   np.ones(H * W)], axis=1)
    d = dc @ R.T
    # The room box from inside: the exit point tells floor, ceiling or which wall.
    shell_ids = np.nonzero(parts.shell)[0]          # floor, ceiling, y=0, x=Lx, y=Ly, x=0
    with np.errstate(divide="ignore"):
        tx = np.where(d[:, 0] > 0, (parts.room[0] - o[0]) / d[:, 0],
                      np.where(d[:, 0] < 0, -o[0] / d[:, 0], np.inf))
        ty = np.where(d[:, 1] > 0, (parts.room[1] - o[1]) / d[:, 1],
                      np.where(d[:, 1] < 0, -o[1] / d[:, 1], np.inf))
        tz = np.where(d[:, 2] > 0, (parts.room[2] - o[2]) / d[:, 2],
                      np.where(d[:, 2] < 0, -o[2] / d[:, 2], np.inf))
    ts = np.stack([tx, ty, tz], axis=1)
    axis = np.argmin(ts, axis=1)
    t_best = ts[np.arange(H * W), axis]
    positive = d[np.arange(H * W), axis] > 0
    # (axis, leaving through the high side) -> shell part: x=0, x=Lx, y=0, y=Ly, floor, ceiling
    hit = shell_ids[np.array([5, 3, 2, 4, 0, 1])[axis * 2 + positive]]
    # Every other part, tested only on the pixels of its screen rectangle.
    idx = np.nonzero(~parts.shell)[0]
    u0, u1, v0, v1, empty = _screen_boxes(parts, idx, R, o, K, H, W)
    keep = ~empty
    idx, u0, u1, v0, v1 = idx[keep], u0[keep], u1[keep], v0[keep], v1[keep]
    bw, bh = u1 - u0 + 1, v1 - v0 + 1
    counts = bw * bh
    if counts.sum() > 0:
        pair_part = np.repeat(idx, counts)
        start = np.repeat(np.cumsum(counts) - counts, counts)
        off = np.arange(counts.sum()) - start
        bw_r = np.repeat(bw, counts)
        pix = (np.repeat(v0, counts) + off // bw_r) * W + np.repeat(u0, counts) + off % bw_r
        t = _intersect(parts, pair_part, o, d[pix])
        ok = t < t_best[pix]
        pix, t, pair_part = pix[ok], t[ok], pair_part[ok]
        # Nearest hit per pixel (a z-buffer): sort by depth, keep each pixel's first.
        order = np.lexsort((t, pix))
        pix, t, pair_part = pix[order], t[order], pair_part[order]
        first = np.ones(pix.size, bool)
        first[1:] = pix[1:] != pix[:-1]
        t_best[pix[first]] = t[first]
        hit[pix[first]] = pair_part[first]
    p_world = o + t_best[:, None] * d
    p_local = _to_local(parts, hit, p_world)
    n_local = _local_normals(parts, hit, p_local)
    yaw = parts.yaw[hit]
    n_world = _rotate_z(n_local, np.cos(yaw), np.sin(yaw))
    colour = _surface_colour(parts, hit, p_local, p_world, n_world)
    # Camera: exposure per frame, vignetting, read noise; depth: noise growing with range,
    # a few dropouts, many on glass (a sensor often gets no return there; not all, so that
    # window points still get views through the projection's depth test).
    radius2 = ((uu.ravel() - K[0, 2]) / W) ** 2 + ((vv.ravel() - K[1, 2]) / H) ** 2
    gain = rng.uniform(0.9, 1.1) * (1.0 - 0.35 * radius2)
    image = colour * 255.0 * gain[:, None] + rng.normal(0.0, 2.0, colour.shape)
    image = np.clip(np.round(image), 0, 255).astype(np.uint8).reshape(H, W, 3)
    depth = t_best + rng.normal(0.0, 1.0, t_best.shape) * (0.002 + 0.0015 * t_best ** 2)
    glass = parts.materials[parts.mat[hit], _KIND] == _GLASS
    depth[rng.random(depth.size) < np.where(glass, 0.35, 0.003)] = 0.0
    return image, depth.reshape(H, W).astype(np.float32)


# --------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------

def make_room(seed: int, *, n_points: int = 30000, n_frames: int = 8,
              image_size: tuple = (180, 240), name: Optional[str] = None) -> Scene:
    """Generate one furnished room with labelled points and posed RGB-D frames.

    Parameters
    ----------
    seed : int
        Everything (room size, furniture, materials, cameras, noise) follows from it; the
        same seed and arguments give identical arrays.
    n_points : int, default=30000
        Number of points sampled on the visible surfaces (area-uniform; a room of
        4 x 5 x 2.8 m then has a point every 5-6 cm on average).
    n_frames : int, default=8
        Number of RGB-D frames, taken near the walls at eye height looking into the room,
        alternately down (furniture, floor) and level or up (upper walls, ceiling).
        0 gives a scene without frames.
    image_size : tuple of int (H, W), default=(180, 240)
        Frame size in pixels; the intrinsics are ScanNet's depth camera (fx = fy = 577.87 at
        640x480) rescaled to it, with the principal point at the image centre.
    name : str, optional
        Scene name; defaults to ``f"synthetic_{seed}"``.

    Returns
    -------
    scene : Scene
        ``xyz`` float32 (n_points, 3) in metres, the room spanning ``[0, Lx] x [0, Ly] x
        [0, Lz]`` with z up; ``rgb`` uint8 (n_points, 3); ``labels`` int64 (n_points,) indexing
        :data:`~logosp.data.classes.DEMO_CLASSES`, ``-1`` for clutter; ``normals`` float32
        unit surface normals; ``frames``: ``n_frames`` :class:`Frame` objects with an
        ``image`` uint8 (H, W, 3), ``depth`` float32 (H, W) in metres along the optical axis
        (0 = no return: 0.3 % of pixels at random, 35 % on window glass), ``intrinsics``
        (3, 3) and a rigid ``cam_to_world`` (camera +z forward, x right, y down).

    Raises
    ------
    InputError
        When an argument has the wrong type or is out of range.

    Notes
    -----
    ``depth[v, u]`` is the depth of the surface hit by the ray through the pixel centre
    ``(u, v)`` (integer pixel coordinates at pixel centres, as in OpenCV and ScanNet), with
    noise of standard deviation ``0.002 + 0.0015 z^2`` metres. Point colours carry Gaussian
    noise (sigma 3 of 255) and point coordinates 3 mm; each frame has its own exposure gain
    (0.9-1.1), vignetting and read noise.

    Examples
    --------
    >>> scene = make_room(0, n_points=2000, n_frames=2, image_size=(48, 64))
    >>> scene.xyz.shape, scene.labels.dtype, len(scene.frames), scene.frames[0].depth.shape
    ((2000, 3), dtype('int64'), 2, (48, 64))
    """
    seed = _check_int("seed", seed, 0)
    n_points = _check_int("n_points", n_points, 1)
    n_frames = _check_int("n_frames", n_frames, 0)
    try:
        H, W = image_size
    except (TypeError, ValueError):
        raise InputError(f"image_size: expected a pair (H, W), got {image_size!r}") from None
    H = _check_int("image_size[0] (height)", H, 8)
    W = _check_int("image_size[1] (width)", W, 8)
    if name is None:
        name = f"synthetic_{seed}"
    rng = check_random_state(seed)
    layout_rng, point_rng, camera_rng, render_rng = rng.spawn(4)
    parts = _build_room(layout_rng)
    part, p_local, p_world, n_world = _sample_points(parts, n_points, point_rng)
    colour = _surface_colour(parts, part, p_local, p_world, n_world)
    rgb = np.clip(np.round(colour * 255.0 + point_rng.normal(0.0, 3.0, colour.shape)), 0, 255)
    xyz = p_world + point_rng.normal(0.0, 0.003, p_world.shape)
    K = _intrinsics(H, W)
    frames = []
    for k, pose in enumerate(_place_cameras(parts, n_frames, camera_rng)):
        image, depth = _render(parts, pose, K, H, W, render_rng)
        frames.append(Frame(image=image, intrinsics=K.copy(), cam_to_world=pose, depth=depth,
                            name=f"frame_{k:03d}"))
    return Scene(name=name, xyz=xyz.astype(np.float32), rgb=rgb.astype(np.uint8),
                 labels=parts.label[part].astype(np.int64),
                 normals=n_world.astype(np.float32), frames=frames,
                 class_names=DEMO_CLASSES)


def make_dataset(n_scenes: int = 20, seed: int = 0, *, n_points: int = 30000,
                 n_frames: int = 8, image_size: tuple = (180, 240),
                 show_progress: Optional[bool] = None) -> list:
    """Generate ``n_scenes`` rooms named ``room_0000``, ``room_0001``, ...

    Parameters
    ----------
    n_scenes : int, default=20
        Number of rooms.
    seed : int, default=0
        Dataset seed. Room ``i`` is ``make_room(derive_seed(seed, i), name=f"room_{i:04d}",
        ...)``, so a worker can regenerate any single room without the others.
    n_points, n_frames, image_size
        Passed to :func:`make_room`.
    show_progress : bool, optional
        Show a progress bar (default: unless ``LOGOSP_NO_PROGRESS`` is set).

    Returns
    -------
    scenes : list of Scene

    Examples
    --------
    >>> rooms = make_dataset(2, seed=1, n_points=500, n_frames=1, image_size=(24, 32),
    ...                      show_progress=False)
    >>> [r.name for r in rooms]
    ['room_0000', 'room_0001']
    """
    n_scenes = _check_int("n_scenes", n_scenes, 1)
    seed = _check_int("seed", seed, 0)
    disable = None if show_progress is None else not show_progress
    return [make_room(derive_seed(seed, i), n_points=n_points, n_frames=n_frames,
                      image_size=image_size, name=f"room_{i:04d}")
            for i in progress(range(n_scenes), desc="synthetic rooms", disable=disable)]


# --------------------------------------------------------------------------------------
# The demo as a dataset (registry)
# --------------------------------------------------------------------------------------

def _image_size(text) -> tuple:
    """``"HxW"`` (e.g. ``120x160``) or a pair of ints -> ``(H, W)``."""
    if isinstance(text, str):
        try:
            h, w = (int(v) for v in text.lower().split("x"))
        except ValueError:
            raise InputError(f"image_size: expected HxW such as 120x160, got {text!r}") from None
        return h, w
    try:
        h, w = (int(v) for v in text)
    except (TypeError, ValueError):
        raise InputError(f"image_size: expected (H, W) such as [120, 160], got {text!r}") from None
    return h, w


class SyntheticReader:
    """The embedded demo's rooms as a dataset: ``room_0000 ...`` generated on read.

    Room ``i`` is ``make_room(derive_seed(seed, i), name=f"room_{i:04d}", ...)`` (as
    :func:`make_dataset`), so any task can generate any room alone.

    Parameters
    ----------
    root : ignored
        The rooms are generated; there is no dataset folder.
    n_scenes : int, default=20
        Training rooms (split ``train``: rooms ``0 .. n_scenes - 1``).
    n_val : int, optional
        Held-out rooms (split ``val``, the next ones); default ``max(2, n_scenes // 4)``.
    seed : int, default=0
    n_points, n_frames, image_size
        As :func:`make_room` (``image_size`` as ``(H, W)`` or ``"HxW"``).
    """

    dataset = "demo"
    format = "generated"
    splits = ("train", "val", "all")

    def __init__(self, root=None, *, n_scenes: int = 20, n_val: Optional[int] = None,
                 seed: int = 0, n_points: int = 20000, n_frames: int = 6,
                 image_size: tuple = (120, 160)):
        self.root = None if root is None else Path(root)
        self.n_scenes = _check_int("scenes", n_scenes, minimum=2)
        self.n_val = max(2, self.n_scenes // 4) if n_val is None else _check_int(
            "n_val", n_val, minimum=1)
        self.seed = _check_int("seed", seed, minimum=0)
        self.n_points = _check_int("n_points", n_points, minimum=100)
        self.n_frames = _check_int("n_frames", n_frames, minimum=1)
        self.image_size = _image_size(image_size)

    def options(self) -> dict:
        """What shapes the rooms (the room counts only choose which rooms there are)."""
        return {"seed": self.seed, "n_points": self.n_points, "n_frames": self.n_frames,
                "image_size": list(self.image_size)}

    def scene_ids(self, split: str = "all") -> list:
        ranges = {"train": range(self.n_scenes),
                  "val": range(self.n_scenes, self.n_scenes + self.n_val),
                  "all": range(self.n_scenes + self.n_val)}
        if split not in ranges:
            raise InputError(f"split: expected one of {self.splits} for the demo, got {split!r}")
        return [f"room_{i:04d}" for i in ranges[split]]

    def has_frames(self, scene_ids) -> bool:
        return self.n_frames > 0 and bool(list(scene_ids))

    def read(self, scene_id: str) -> Scene:
        try:
            index = int(scene_id.rsplit("_", 1)[1])
        except (IndexError, ValueError):
            raise InputError(f"scene {scene_id!r}: demo rooms are named room_NNNN") from None
        return make_room(derive_seed(self.seed, index), n_points=self.n_points,
                         n_frames=self.n_frames, image_size=self.image_size, name=scene_id)

    def __repr__(self) -> str:
        return f"SyntheticReader(n_scenes={self.n_scenes}, n_val={self.n_val}, seed={self.seed})"


from logosp.data.registry import Dataset, Flag  # noqa: E402  (imported lazily by the registry)

#: The embedded demo in the registry (:mod:`logosp.data.registry`). Purer superpoints on the
#: small rendered rooms (benchmarks/README.md, "Demo preset"); DINOv2 (with --weights) reads
#: the rendered frames at their own size.
DATASET = Dataset(
    name="demo", title="the embedded demo (procedural rooms)",
    formats={"generated": SyntheticReader}, splits=("train", "val"), classes=DEMO_CLASSES,
    frames=True, labels=True, needs_root=False, image_size=None, torch_threads=1,
    superpoints={"seed_resolution": 8.0, "n_refine_iterations": 2, "color_importance": 3.0,
                 "color_threshold": 20.0, "seed_components": True, "n_superpoints": None},
    flags=(Flag("--scenes", "n_scenes", "number of training rooms (default 20)", type=int,
                metavar="N"),
           Flag("--val-scenes", "n_val", "held-out rooms (default scenes // 4, at least 2)",
                type=int, metavar="N"),
           Flag("--points", "n_points", "points per room (default 20000)", type=int,
                metavar="N"),
           Flag("--frames", "n_frames", "RGB-D frames per room (default 6)", type=int,
                metavar="N"),
           Flag("--image-size", "image_size", "rendered frame size (default 120x160)",
                type=_image_size, metavar="HxW")))
