"""Triangle-mesh street world with procedural textures and exact ray casting (open3d).

This module owns the *world*: geometry, materials and the ray caster. Sensors, trajectories and
files live in :mod:`lsq_calib.datasets.synthetic`.

Frames and coordinates
----------------------
* ``world``: z up, the road surface at ``z = 0``. The road follows a centre line made of straight
  pieces and circular arcs (:class:`RoadPath`); road coordinates are ``(s, d)``: arc length
  along the centre line (m) and lateral offset, positive to the left (m).
* Every vertex carries a 3D *texture coordinate* ``tc`` (m): road coordinates ``(s, d, z)`` for the
  swept road, kerb and pavement, the object's own body-frame position for boxes, cylinders and
  blobs. Texture coordinates are interpolated with the barycentric coordinates of the ray hit, so
  a texture is a fixed function of the surface point: every view (camera, LiDAR, any frame) sees
  the same texture, and moving objects carry theirs along.
* Moving bodies (:class:`MovingBody`) are rigid meshes placed at each cast's time; their triangles
  follow the static ones in the ray-casting scene, so every hit knows whether (and which) moving
  body it lies on (:attr:`Hits.body`): exact per-ray ground truth of dynamic points.

Appearance
----------
``albedo(material, tc, object)`` is RGB in [0, 1], built from value noise at several octaves,
bricks, tiles, stripes and lane markings. Radiance is ``albedo * (ambient + diffuse * max(0, n.l))``
with a fixed sun direction ``l`` (view independent, so the LiDAR "sees" the same value as the
camera); rays that miss everything get a sky colour that depends on the ray elevation.
"""
from __future__ import annotations

import functools
import logging
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------- materials
class Material(IntEnum):
    """Surface materials; each has its own procedural texture in :func:`albedo`."""

    ASPHALT = 1
    KERB = 2
    PAVEMENT = 3
    GRASS = 4
    BRICK = 5
    PLASTER = 6
    GLASS = 7
    METAL = 8
    SIGN = 9
    CAR_PAINT = 10
    CAR_GLASS = 11
    RUBBER = 12
    FOLIAGE = 13
    BARK = 14
    WOOD = 15
    CONCRETE = 16


SUN_DIRECTION = np.array([0.35, 0.45, 0.82]) / np.linalg.norm([0.35, 0.45, 0.82])
AMBIENT = 0.45
DIFFUSE = 0.55
SKY_HORIZON = np.array([0.82, 0.87, 0.93])
SKY_ZENITH = np.array([0.45, 0.62, 0.88])

# Road layout (m): two driving lanes of 3.5 m, a 1.5 m parking strip each side, kerb, pavement.
LANE_WIDTH = 3.5
ROAD_HALF_WIDTH = 5.0
KERB_WIDTH = 0.25
KERB_HEIGHT = 0.15
PAVEMENT_OUTER = 8.0
GROUND_Z = -0.02  # the open ground sits just below the road, never coplanar with it
CROSS_STREET_HALF_WIDTH = 4.0  # a cross street (``cross_streets`` of :func:`build_world`): 8 m of asphalt
CROSS_STREET_LENGTH = 70.0  # how far a cross street reaches from the road edge, m

_TABLE_SIZE = 64  # value-noise lattice period (cells) per octave; octaves get random offsets


# --------------------------------------------------------------------------------------- noise
def _make_value_noise_kernel():
    """Compile the value-noise kernel with numba (cached on disk); ``None`` when numba is missing."""
    try:
        import numba
    except ImportError:  # pragma: no cover - numba is a dependency, but keep the numpy path usable
        return None

    @numba.njit(cache=True, fastmath=False, nogil=True)
    def kernel(q: np.ndarray, table: np.ndarray, n: int) -> np.ndarray:  # pragma: no cover - compiled
        out = np.empty(q.shape[0], dtype=np.float32)
        m = n - 1
        p = n + 1
        for k in range(q.shape[0]):
            fx0 = np.floor(q[k, 0])
            fy0 = np.floor(q[k, 1])
            fz0 = np.floor(q[k, 2])
            fx = np.float32(q[k, 0] - fx0)
            fy = np.float32(q[k, 1] - fy0)
            fz = np.float32(q[k, 2] - fz0)
            wx = fx * fx * (np.float32(3.0) - np.float32(2.0) * fx)
            wy = fy * fy * (np.float32(3.0) - np.float32(2.0) * fy)
            wz = fz * fz * (np.float32(3.0) - np.float32(2.0) * fz)
            b = ((np.int64(fx0) & m) * p + (np.int64(fy0) & m)) * p + (np.int64(fz0) & m)
            c000, c001 = table[b], table[b + 1]
            c010, c011 = table[b + p], table[b + p + 1]
            c100, c101 = table[b + p * p], table[b + p * p + 1]
            c110, c111 = table[b + p * p + p], table[b + p * p + p + 1]
            x00 = c000 + (c100 - c000) * wx
            x01 = c001 + (c101 - c001) * wx
            x10 = c010 + (c110 - c010) * wx
            x11 = c011 + (c111 - c011) * wx
            y0 = x00 + (x10 - x00) * wy
            y1 = x01 + (x11 - x01) * wy
            out[k] = y0 + (y1 - y0) * wz
        return out

    return kernel


_value_noise_kernel = _make_value_noise_kernel()


class NoiseField:
    """Seeded 3D value noise on a periodic lattice (table lookups, fully vectorised).

    Parameters
    ----------
    seed : selects the random lattice values and the per-octave offsets.
    """

    def __init__(self, seed: int) -> None:
        rng = np.random.default_rng([int(seed), 7919])
        n = _TABLE_SIZE
        core = rng.random((n, n, n), dtype=np.float32)
        # padded by one cell on each axis (periodic copy): the 8 corners of a cell are then
        # fixed offsets from its first corner, no per-corner wrapping
        self.table = np.pad(core, ((0, 1), (0, 1), (0, 1)), mode="wrap").ravel()
        p = n + 1
        self._corner_offsets = np.array([0, 1, p, p + 1, p * p, p * p + 1, p * p + p, p * p + p + 1])
        self.octave_offsets = rng.uniform(0.0, n, size=(16, 3)).astype(np.float32)

    def _index(self, ix: np.ndarray, iy: np.ndarray, iz: np.ndarray) -> np.ndarray:
        m, p = _TABLE_SIZE - 1, _TABLE_SIZE + 1
        return ((ix & m) * p + (iy & m)) * p + (iz & m)

    def hash(self, cells: np.ndarray, salt: int = 0) -> np.ndarray:
        """A random value in [0, 1) per integer cell; ``cells`` (N, k) with k <= 3, integer-valued."""
        c = np.zeros((len(cells), 3), dtype=np.int64)
        c[:, : cells.shape[1]] = np.floor(cells).astype(np.int64)
        c[:, 2] += 17 * salt
        coarse = c // _TABLE_SIZE  # a second lookup on the coarse cell breaks the lattice period
        h = self.table[self._index(c[:, 0], c[:, 1], c[:, 2])] + 0.6180339 * self.table[
            self._index(coarse[:, 0] + 13, coarse[:, 1] + 7, coarse[:, 2] + 3)
        ]
        return np.mod(h, 1.0)

    def value(self, p: np.ndarray, octave: int = 0) -> np.ndarray:
        """Smooth value noise in [0, 1] at points ``p`` (N, 3) given in lattice units (float32 out).

        Runs the compiled kernel when numba is available, else :meth:`value_reference`.
        """
        offset = self.octave_offsets[octave % len(self.octave_offsets)]
        q = np.ascontiguousarray(np.asarray(p, dtype=np.float32) + offset)
        if _value_noise_kernel is not None:
            return _value_noise_kernel(q, self.table, _TABLE_SIZE)
        return self._value_numpy(q)

    def value_reference(self, p: np.ndarray, octave: int = 0) -> np.ndarray:
        """Pure-numpy twin of :meth:`value` (the tests compare the two)."""
        q = np.asarray(p, dtype=np.float32) + self.octave_offsets[octave % len(self.octave_offsets)]
        return self._value_numpy(q)

    def _value_numpy(self, q: np.ndarray) -> np.ndarray:
        i = np.floor(q)
        f = q - i
        w = f * f * (3.0 - 2.0 * f)
        i = i.astype(np.int64)
        base = self._index(i[:, 0], i[:, 1], i[:, 2])
        c = self.table[base[:, None] + self._corner_offsets]  # (N, 8): z fastest, then y, then x
        wx, wy, wz = w[:, 0:1], w[:, 1:2], w[:, 2:3]
        cx = c[:, :4] + (c[:, 4:] - c[:, :4]) * wx  # (N, 4) over (y, z)
        cy = cx[:, :2] + (cx[:, 2:] - cx[:, :2]) * wy  # (N, 2) over z
        return cy[:, 0] + (cy[:, 1] - cy[:, 0]) * wz[:, 0]

    def fbm(self, p: np.ndarray, base_frequency: float, octaves: int, gain: float = 0.5) -> np.ndarray:
        """Fractal sum of ``octaves`` value-noise layers, normalised to [0, 1].

        ``base_frequency`` is in cycles per metre for ``p`` in metres (N, 3); each octave doubles it.
        """
        total = np.zeros(len(p), dtype=np.float32)
        amp, norm, freq = 1.0, 0.0, base_frequency
        for k in range(octaves):
            total += amp * self.value(p * freq, octave=k)
            norm += amp
            amp *= gain
            freq *= 2.0
        return total / norm


# --------------------------------------------------------------------------------------- textures
def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Per-row blend ``a * (1 - t) + b * t`` of colours (N, 3) or (3,) with weights (N,)."""
    t = t[:, None]
    return a * (1.0 - t) + b * t


def _mod(x: np.ndarray, period: float) -> np.ndarray:
    return np.mod(x, period)


def _tex_asphalt(noise: NoiseField, tc: np.ndarray, zebra_s: float) -> np.ndarray:
    s, d = tc[:, 0], tc[:, 1]
    grain = noise.fbm(tc, 0.8, 6)
    fine = noise.value(tc * 40.0, octave=9)
    patch = noise.fbm(tc * [1.0, 1.0, 0.0], 0.07, 3) > 0.62  # repair patches with sharp borders
    grey = 0.25 + 0.16 * (grain - 0.5) + 0.07 * (fine - 0.5) - 0.06 * patch
    white = np.zeros(len(tc), dtype=bool)
    ad = np.abs(d)
    white |= (ad < 0.06) & (_mod(s, 9.0) < 3.0)  # dashed centre line
    white |= np.abs(ad - LANE_WIDTH) < 0.075  # solid lane edge lines
    white |= (ad > LANE_WIDTH) & (ad < ROAD_HALF_WIDTH - 0.1) & (_mod(s, 6.0) < 0.12)  # parking bays
    white |= (ad < LANE_WIDTH - 0.3) & (s > zebra_s) & (s < zebra_s + 4.0) & (_mod(d, 1.0) < 0.5)
    wear = noise.value(tc * 6.0, octave=11)
    grey = np.where(white, 0.78 + 0.12 * (wear - 0.5) + 0.05 * (fine - 0.5), grey)
    return np.repeat(grey[:, None], 3, axis=1) * [1.0, 1.0, 1.02]


def _tex_kerb(noise: NoiseField, tc: np.ndarray) -> np.ndarray:
    joint = _mod(tc[:, 0], 1.0) < 0.015
    block = noise.hash(np.floor(tc[:, :1]), salt=3)
    grey = 0.55 + 0.12 * (block - 0.5) + 0.15 * (noise.fbm(tc, 6.0, 3) - 0.5)
    grey = np.where(joint, 0.25, grey)
    return np.repeat(grey[:, None], 3, axis=1)


def _tex_pavement(noise: NoiseField, tc: np.ndarray) -> np.ndarray:
    tile = 0.4
    su, sv = _mod(tc[:, 0], tile), _mod(tc[:, 1], tile)
    joint = (su < 0.012) | (sv < 0.012)
    cell = np.floor(tc[:, :2] / tile)
    tone = noise.hash(cell, salt=5)
    grey = 0.5 + 0.14 * (tone - 0.5) + 0.12 * (noise.fbm(tc, 3.0, 4) - 0.5)
    grey = np.where(joint, 0.3, grey)
    rgb = np.repeat(grey[:, None], 3, axis=1)
    return rgb * [1.02, 1.0, 0.96]


def _tex_grass(noise: NoiseField, tc: np.ndarray) -> np.ndarray:
    g = noise.fbm(tc, 0.15, 6)
    blades = noise.value(tc * 25.0, octave=7)
    dirt = noise.fbm(tc, 0.05, 2) > 0.6
    base = _mix(np.array([0.22, 0.32, 0.10]), np.array([0.40, 0.48, 0.18]), g)
    base = np.where(dirt[:, None], np.array([0.42, 0.35, 0.25]) * (0.7 + 0.6 * g[:, None]), base)
    return base * (0.8 + 0.4 * blades[:, None])


def _tex_brick(noise: NoiseField, tc: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    bw, bh, mortar = 0.25, 0.075, 0.012
    u = tc[:, 0] + tc[:, 1]  # continuous around the corners of an axis-aligned box
    z = tc[:, 2]
    row = np.floor(z / bh)
    uu = u + 0.5 * bw * _mod(row, 2.0)
    col = np.floor(uu / bw)
    is_mortar = (_mod(uu, bw) < mortar) | (_mod(z, bh) < mortar)
    tone = noise.hash(np.stack([col, row], axis=1), salt=11)
    dirt = noise.fbm(tc, 0.3, 4)
    brick = rgb * (0.75 + 0.45 * tone[:, None]) * (0.8 + 0.4 * dirt[:, None])
    return np.where(is_mortar[:, None], np.array([0.7, 0.68, 0.64]) * (0.8 + 0.3 * dirt[:, None]), brick)


def _tex_plaster(noise: NoiseField, tc: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    u = tc[:, 0] + tc[:, 1]
    streak = noise.fbm(np.stack([u * 3.0, tc[:, 2] * 0.2, tc[:, 1]], axis=1), 1.0, 3)
    g = noise.fbm(tc, 0.6, 5)
    return rgb * (0.78 + 0.28 * g[:, None]) * (0.85 + 0.2 * streak[:, None])


def _tex_glass(noise: NoiseField, tc: np.ndarray, spacing: np.ndarray, floor_h: np.ndarray) -> np.ndarray:
    x, z = tc[:, 0], tc[:, 2]
    refl = noise.fbm(tc * [0.3, 1.0, 0.3], 0.5, 3)
    grad = np.clip(_mod(z, floor_h) / floor_h, 0.0, 1.0)
    base = _mix(np.array([0.10, 0.13, 0.18]), np.array([0.35, 0.42, 0.50]), 0.3 * grad + 0.7 * refl)
    cell_x = _mod(x, spacing) / spacing
    mullion = (np.abs(cell_x - 0.5) * spacing < 0.03) | (np.abs(_mod(z, floor_h) - 0.55 * floor_h) < 0.03)
    return np.where(mullion[:, None], np.array([0.85, 0.85, 0.82]), base)


def _tex_metal(noise: NoiseField, tc: np.ndarray) -> np.ndarray:
    z = tc[:, 2]
    g = noise.fbm(tc, 2.0, 4)
    base = np.repeat((0.42 + 0.2 * (g - 0.5))[:, None], 3, axis=1)
    band = (z > 1.0) & (z < 1.75)
    stripe = _mod(z, 0.25) < 0.125
    return np.where((band & stripe)[:, None], np.array([0.85, 0.15, 0.12]), np.where(band[:, None], 0.9, base))


def _tex_sign(noise: NoiseField, tc: np.ndarray, kind: np.ndarray) -> np.ndarray:
    x, z = tc[:, 0], tc[:, 2]
    r = np.hypot(x, z)
    g = noise.value(tc * 20.0, octave=5)
    # kind 0: red ring, white disc, black bar (no entry); kind 1: blue square, white border and arrow
    red_ring = (r > 0.22) & (r < 0.3)
    disc = r <= 0.22
    bar = (np.abs(z) < 0.05) & (np.abs(x) < 0.15)
    out0 = np.full((len(tc), 3), 0.55)
    out0 = np.where(red_ring[:, None], np.array([0.8, 0.1, 0.1]), out0)
    out0 = np.where(disc[:, None], np.array([0.92, 0.92, 0.9]), out0)
    out0 = np.where((disc & bar)[:, None], np.array([0.05, 0.05, 0.05]), out0)
    border = (np.abs(x) > 0.26) | (np.abs(z) > 0.26)
    arrow = ((np.abs(x) < 0.04) & (z < 0.12) & (z > -0.2)) | ((z >= 0.12) & (z < 0.2) & (np.abs(x) < 0.2 - z))
    out1 = np.where(border[:, None], np.array([0.92, 0.92, 0.92]), np.array([0.1, 0.25, 0.7]))
    out1 = np.where(arrow[:, None], np.array([0.95, 0.95, 0.95]), out1)
    out = np.where((kind > 0.5)[:, None], out1, out0)
    return out * (0.93 + 0.1 * g[:, None])


def _tex_car_paint(noise: NoiseField, tc: np.ndarray, rgb: np.ndarray, half_length: np.ndarray) -> np.ndarray:
    x, y, z = tc[:, 0], tc[:, 1], tc[:, 2]
    g = noise.fbm(tc, 1.5, 3)
    out = rgb * (0.88 + 0.2 * g[:, None])
    seam = (np.abs(x - 0.1) < 0.012) | (np.abs(x + 1.0) < 0.012) | (np.abs(z - 0.62) < 0.01)
    out = np.where(seam[:, None], rgb * 0.35, out)
    plate = (np.abs(np.abs(x) - half_length) < 0.03) & (np.abs(y) < 0.26) & (z > 0.42) & (z < 0.54)
    plate_txt = plate & (np.abs(y) < 0.2) & (_mod(y, 0.06) < 0.03) & (z > 0.45) & (z < 0.51)
    out = np.where(plate[:, None], np.array([0.92, 0.92, 0.9]), out)
    out = np.where(plate_txt[:, None], np.array([0.05, 0.05, 0.05]), out)
    lights = (np.abs(np.abs(x) - half_length) < 0.03) & (np.abs(np.abs(y) - 0.65) < 0.15) & (z > 0.7) & (z < 0.85)
    light_rgb = np.where((x > 0)[:, None], np.array([0.95, 0.95, 0.85]), np.array([0.8, 0.05, 0.05]))
    return np.where(lights[:, None], light_rgb, out)


def _tex_car_glass(noise: NoiseField, tc: np.ndarray) -> np.ndarray:
    g = noise.fbm(tc * [0.5, 0.5, 2.0], 1.0, 3)
    pillar = np.abs(_mod(tc[:, 0] + 0.3, 1.1) - 0.55) > 0.5
    out = _mix(np.array([0.06, 0.08, 0.10]), np.array([0.3, 0.35, 0.4]), g)
    return np.where(pillar[:, None], np.array([0.12, 0.12, 0.12]), out)


def _tex_rubber(noise: NoiseField, tc: np.ndarray) -> np.ndarray:
    r = np.hypot(tc[:, 0], tc[:, 2])
    hub = r < 0.18
    spokes = hub & (_mod(np.arctan2(tc[:, 2], tc[:, 0]), np.pi / 3) < 0.35) & (r > 0.05)
    g = noise.value(tc * 30.0, octave=3)
    out = np.repeat((0.06 + 0.04 * g)[:, None], 3, axis=1)
    out = np.where(hub[:, None], np.array([0.6, 0.6, 0.62]), out)
    return np.where(spokes[:, None], np.array([0.2, 0.2, 0.2]), out)


def _tex_foliage(noise: NoiseField, tc: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    g = noise.fbm(tc, 0.8, 5)
    leaves = noise.value(tc * 9.0, octave=6)
    out = rgb * (0.5 + 0.9 * g[:, None])
    return np.where((leaves > 0.6)[:, None], out * 1.5, np.where((leaves < 0.3)[:, None], out * 0.55, out))


def _tex_bark(noise: NoiseField, tc: np.ndarray) -> np.ndarray:
    g = noise.fbm(tc * [8.0, 8.0, 0.7], 1.0, 4)
    return np.array([0.36, 0.26, 0.16]) * (0.55 + 0.8 * g[:, None])


def _tex_wood(noise: NoiseField, tc: np.ndarray) -> np.ndarray:
    z = tc[:, 2]
    plank = np.floor(z / 0.15)
    gap = _mod(z, 0.15) < 0.012
    tone = noise.hash(plank[:, None], salt=23)
    grain = noise.value(tc * [2.0, 2.0, 30.0], octave=4)
    out = np.array([0.62, 0.45, 0.26]) * (0.7 + 0.35 * tone[:, None]) * (0.85 + 0.3 * grain[:, None])
    return np.where(gap[:, None], np.array([0.15, 0.1, 0.06]), out)


def _tex_concrete(noise: NoiseField, tc: np.ndarray) -> np.ndarray:
    g = noise.fbm(tc, 1.0, 5)
    return np.repeat((0.6 + 0.25 * (g - 0.5))[:, None], 3, axis=1)


# --------------------------------------------------------------------------------------- road path
@dataclass(frozen=True)
class RoadPath:
    """Planar centre line: straight pieces and circular arcs joined with continuous heading.

    Attributes
    ----------
    pieces : ``(length_m, curvature_1/m)`` per piece; curvature 0 is a straight, positive turns left.
        Arc length below 0 or beyond the end extends the first / last piece's tangent line.
    """

    pieces: tuple[tuple[float, float], ...]

    def _starts(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        lengths = np.array([p[0] for p in self.pieces], dtype=float)
        curv = np.array([p[1] for p in self.pieces], dtype=float)
        s0 = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
        xy0 = np.zeros((len(self.pieces), 2))
        h0 = np.zeros(len(self.pieces))
        for k in range(1, len(self.pieces)):
            xy, h = self._advance(xy0[k - 1], h0[k - 1], curv[k - 1], np.array([lengths[k - 1]]))
            xy0[k], h0[k] = xy[0], h[0]
        return s0, curv, xy0, h0

    @staticmethod
    def _advance(xy: np.ndarray, heading: float, curvature: float, ds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if abs(curvature) < 1e-12:
            out = xy + ds[:, None] * np.array([np.cos(heading), np.sin(heading)])
            return out, np.full(len(ds), heading)
        h = heading + curvature * ds
        r = 1.0 / curvature
        out = xy + r * np.stack([np.sin(h) - np.sin(heading), np.cos(heading) - np.cos(h)], axis=1)
        return out, h

    @property
    def length(self) -> float:
        return float(sum(p[0] for p in self.pieces))

    def pose(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centre-line points (N, 2) and headings (N,) (rad, from world x) at arc lengths ``s`` (N,) m."""
        s = np.atleast_1d(np.asarray(s, dtype=float))
        s0, curv, xy0, h0 = self._starts()
        last_len = self.pieces[-1][0]
        xy_end, h_end = self._advance(xy0[-1], h0[-1], curv[-1], np.array([last_len]))
        xy = np.empty((len(s), 2))
        heading = np.empty(len(s))
        before, after = s < 0.0, s > self.length
        xy[before], heading[before] = self._advance(xy0[0], h0[0], 0.0, s[before])
        xy[after], heading[after] = self._advance(xy_end[0], h_end[0], 0.0, s[after] - self.length)
        inside = np.flatnonzero(~before & ~after)
        k = np.clip(np.searchsorted(s0, s[inside], side="right") - 1, 0, len(s0) - 1)
        for j in np.unique(k):
            idx = inside[k == j]
            xy[idx], heading[idx] = self._advance(xy0[j], h0[j], curv[j], s[idx] - s0[j])
        return xy, heading

    def to_world(self, s: np.ndarray, d: np.ndarray, z: np.ndarray) -> np.ndarray:
        """World points (N, 3) of road coordinates ``s, d`` (m) and height ``z`` (m), all (N,)."""
        s, d, z = np.broadcast_arrays(np.asarray(s, float), np.asarray(d, float), np.asarray(z, float))
        xy, h = self.pose(s.ravel())
        left = np.stack([-np.sin(h), np.cos(h)], axis=1)
        out = np.empty((s.size, 3))
        out[:, :2] = xy + d.ravel()[:, None] * left
        out[:, 2] = z.ravel()
        return out

    def frame(self, s: float, d: float, z: float = 0.0, yaw: float = 0.0) -> np.ndarray:
        """4x4 ``T_world_local`` of a local frame at road coords (x along the road, y left, z up)."""
        p = self.to_world(np.array([s]), np.array([d]), np.array([z]))[0]
        _, h = self.pose(np.array([s]))
        a = h[0] + yaw
        T = np.eye(4)
        T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
        T[:3, 3] = p
        return T


# --------------------------------------------------------------------------------------- speed profiles
def profile_integral(knots: tuple[tuple[float, float], ...], t: float | np.ndarray) -> np.ndarray:
    """Integral from 0 to ``t`` of a piecewise-linear speed factor (exact, vectorised).

    Parameters
    ----------
    knots : ``((time_s, factor), ...)`` with strictly increasing times; the factor is interpolated
        linearly between knots and held constant before the first and after the last one.
    t : time(s) in seconds, scalar or (N,).

    Returns
    -------
    (N,) or scalar float: seconds-at-factor-1 travelled by ``t``; multiply by a speed (m/s) to get
    metres. Where the factor is 0 between two knots the result is exactly constant (a stop).
    """
    k = np.asarray(knots, dtype=float).reshape(-1, 2)
    tk, fk = k[:, 0], k[:, 1]
    g_k = np.concatenate([[0.0], np.cumsum(np.diff(tk) * (fk[:-1] + fk[1:]) / 2.0)])

    def antiderivative(x: np.ndarray) -> np.ndarray:
        j = np.clip(np.searchsorted(tk, x, side="right") - 1, 0, len(tk) - 1)
        return g_k[j] + (x - tk[j]) * (fk[j] + np.interp(x, tk, fk)) / 2.0

    x = np.asarray(t, dtype=float)
    return antiderivative(x) - antiderivative(np.zeros(1))[0]


def validate_speed_profile(knots) -> tuple[tuple[float, float], ...]:
    """``knots`` as a tuple of ``(time_s, factor)`` floats; :class:`ValueError` unless the times are
    finite and strictly increasing and the factors finite and >= 0."""
    try:
        out = tuple((float(a), float(b)) for a, b in knots)
    except (TypeError, ValueError):
        raise ValueError(f"a speed profile is a sequence of (time_s, factor) pairs, got {knots!r}") from None
    arr = np.array(out, dtype=float).reshape(-1, 2)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"speed profile values must be finite, got {out}")
    if np.any(np.diff(arr[:, 0]) <= 0):
        raise ValueError(f"speed profile times must increase strictly, got {out}")
    if np.any(arr[:, 1] < 0):
        raise ValueError(f"speed profile factors must be >= 0, got {out}")
    return out


# --------------------------------------------------------------------------------------- meshes
@dataclass
class SurfaceObject:
    """Appearance of one group of triangles: material, base colour (3,), parameters (4,), noise offset (3,)."""

    material: Material
    rgb: np.ndarray
    params: np.ndarray
    offset: np.ndarray


def _box_mesh(size: np.ndarray, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed box: vertices (8, 3) from ``origin`` to ``origin + size``, triangles (12, 3)."""
    c = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=float)
    V = origin + c * size
    F = np.array(
        [
            [0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5],  # x = 0, x = 1
            [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],  # y = 0, y = 1
            [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3],  # z = 0, z = 1
        ],
        dtype=np.int64,
    )
    return V, F


def _cylinder_mesh(radius: float, height: float, segments: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Closed z-axis cylinder from z = 0 to ``height``: vertices (2k+2, 3), triangles (4k, 3)."""
    a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([radius * np.cos(a), radius * np.sin(a)], axis=1)
    V = np.vstack(
        [np.column_stack([ring, np.zeros(segments)]), np.column_stack([ring, np.full(segments, height)]),
         [[0, 0, 0], [0, 0, height]]]
    )
    k = np.arange(segments)
    k1 = (k + 1) % segments
    side = np.vstack([np.stack([k, k1, k1 + segments], 1), np.stack([k, k1 + segments, k + segments], 1)])
    caps = np.vstack([np.stack([np.full(segments, 2 * segments), k1, k], 1),
                      np.stack([np.full(segments, 2 * segments + 1), k + segments, k1 + segments], 1)])
    return V, np.vstack([side, caps]).astype(np.int64)


@functools.lru_cache(maxsize=4)
def _icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere: vertices (M, 3) on the sphere, triangles (K, 3) (cached: do not modify)."""
    t = (1.0 + 5**0.5) / 2.0
    V = [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t], [0, 1, -t],
         [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]]
    F = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
         [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5],
         [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]
    verts = [np.array(v, float) / np.linalg.norm(v) for v in V]
    faces = [tuple(f) for f in F]
    for _ in range(subdivisions):
        cache: dict[tuple[int, int], int] = {}

        # `mid` is called only within this iteration, so reading this iteration's `cache` is intended.
        def mid(a: int, b: int) -> int:
            key = (min(a, b), max(a, b))
            if key not in cache:  # noqa: B023
                m = verts[a] + verts[b]
                verts.append(m / np.linalg.norm(m))
                cache[key] = len(verts) - 1  # noqa: B023
            return cache[key]  # noqa: B023

        new = []
        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            new += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = new
    return np.array(verts), np.array(faces, dtype=np.int64)


class MeshBuilder:
    """Accumulates triangles with per-vertex texture coordinates and per-triangle object ids."""

    def __init__(self) -> None:
        self.vertices: list[np.ndarray] = []
        self.texcoords: list[np.ndarray] = []
        self.triangles: list[np.ndarray] = []
        self.tri_object: list[np.ndarray] = []
        self.n_vertices = 0

    def add(self, V: np.ndarray, F: np.ndarray, tc: np.ndarray, obj: int) -> None:
        """Add vertices ``V`` (M, 3) world, triangles ``F`` (K, 3), texture coords ``tc`` (M, 3)."""
        self.vertices.append(np.asarray(V, float))
        self.texcoords.append(np.asarray(tc, float))
        self.triangles.append(np.asarray(F, np.int64) + self.n_vertices)
        self.tri_object.append(np.full(len(F), obj, dtype=np.int64))
        self.n_vertices += len(V)

    def add_local(self, V_local: np.ndarray, F: np.ndarray, T_world_local: np.ndarray, obj: int,
                  T_tex_local: np.ndarray | None = None) -> None:
        """Add a mesh given in a local frame; texture coords = ``T_tex_local @ V_local`` (default: local)."""
        V_world = V_local @ T_world_local[:3, :3].T + T_world_local[:3, 3]
        tc = V_local if T_tex_local is None else V_local @ T_tex_local[:3, :3].T + T_tex_local[:3, 3]
        self.add(V_world, F, tc, obj)

    def mark(self) -> tuple[int, int]:
        """A bookmark for :meth:`rollback`: ``(pieces, vertices)`` added so far."""
        return len(self.vertices), self.n_vertices

    def rollback(self, mark: tuple[int, int]) -> None:
        """Drop every piece added after :meth:`mark` gave ``mark``."""
        pieces, n_vertices = mark
        for lst in (self.vertices, self.texcoords, self.triangles, self.tri_object):
            del lst[pieces:]
        self.n_vertices = n_vertices

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(vertices (M, 3), triangles (K, 3), texcoords (M, 3), tri_object (K,))``."""
        if not self.vertices:
            return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3)), np.zeros(0, np.int64)
        return (np.vstack(self.vertices), np.vstack(self.triangles), np.vstack(self.texcoords),
                np.concatenate(self.tri_object))


@dataclass(frozen=True)
class VehicleSpec:
    """A moving vehicle to place in the world (see :func:`build_world`).

    Attributes
    ----------
    kind : ``"car"`` (a random saloon, :meth:`_SceneAssembler.car_mesh`) or ``"truck"`` (a box
        truck of ``size``).
    s0, d0 : road coordinates (arc length, lateral offset to the left) of its centre at t = 0, m.
    speed : m/s along ``heading`` (times the speed-profile factor).
    heading : direction of travel relative to the road tangent, rad: 0 along +s, pi/2 across the
        road towards +d (to the left), pi oncoming. The body faces its direction of travel.
    speed_profile : ``((time_s, factor), ...)`` (:func:`profile_integral`); empty: constant speed.
    size : ``(length, width, height)`` m of a truck (ignored for cars).
    """

    kind: str
    s0: float
    d0: float
    speed: float
    heading: float = 0.0
    speed_profile: tuple[tuple[float, float], ...] = ()
    size: tuple[float, float, float] = (10.0, 2.5, 3.5)

    def __post_init__(self) -> None:
        if self.kind not in ("car", "truck"):
            raise ValueError(f"vehicle kind must be 'car' or 'truck', got '{self.kind}'")
        if self.speed_profile:
            object.__setattr__(self, "speed_profile", validate_speed_profile(self.speed_profile))


@dataclass(frozen=True)
class MovingBody:
    """A rigid body moving in road coordinates: local mesh and a straight motion from ``(s0, d)``.

    The body travels ``dist(t) = speed * t`` (or ``speed * profile_integral(speed_profile, t)``)
    along ``heading``: ``s(t) = s0 + dist cos(heading)``, ``d(t) = d + dist sin(heading)``
    (``heading = 0``: along the road at a fixed offset, the motion of the plain moving cars).

    Attributes
    ----------
    V_local : (M, 3) vertices in the body frame (x forward, y left, z up), metres.
    F : (K, 3) triangles; tc_local : (M, 3) texture coords; tri_object : (K,) object ids.
    s0 : arc length at t = 0 (m); d : lateral offset at t = 0 (m); speed : m/s along ``heading``
        (negative: backwards along it; for ``heading = 0`` that is oncoming, the body then faces -s).
    heading : direction of travel relative to the road tangent at ``s0``, rad (pi/2: across the road,
        towards +d); the body faces it.
    speed_profile : ``((time_s, factor), ...)``; empty: constant ``speed``.
    kind : ``"car"`` or ``"truck"`` (a label; the mesh is what counts).
    """

    V_local: np.ndarray
    F: np.ndarray
    tc_local: np.ndarray
    tri_object: np.ndarray
    s0: float
    d: float
    speed: float
    heading: float = 0.0
    speed_profile: tuple[tuple[float, float], ...] = ()
    kind: str = "car"

    def travelled(self, time_s: float | np.ndarray) -> float | np.ndarray:
        """Signed distance travelled along ``heading`` by ``time_s``, m."""
        if not self.speed_profile:
            return self.speed * time_s
        return self.speed * profile_integral(self.speed_profile, time_s)

    @property
    def bounds_local(self) -> np.ndarray:
        """(2, 3) min and max corner of the body's axis-aligned box in its own frame, m."""
        return np.stack([self.V_local.min(axis=0), self.V_local.max(axis=0)])

    def T_world_body(self, path: RoadPath, time_s: float) -> np.ndarray:
        """4x4 pose of the body at ``time_s`` seconds."""
        dist = float(self.travelled(time_s))
        yaw = (np.pi if self.speed < 0 else 0.0) + self.heading
        if self.heading == 0.0:
            return path.frame(self.s0 + dist, self.d, 0.0, yaw)
        c, s = np.cos(self.heading), np.sin(self.heading)
        c, s = (0.0 if abs(c) < 1e-12 else c), (0.0 if abs(s) < 1e-12 else s)  # exact for right angles
        return path.frame(self.s0 + dist * c, self.d + dist * s, 0.0, yaw)


@dataclass
class Hits:
    """Ray-casting result for N rays (misses have ``hit = False`` and undefined other fields).

    Attributes
    ----------
    hit : (N,) bool. distance : (N,) metres along the unit ray. point : (N, 3) world.
    normal : (N, 3) unit world normal facing the ray origin. obj : (N,) object id (-1 for misses).
    tc : (N, 3) texture coordinates.
    body : (N,) int index into ``World.moving`` of the moving body hit, -1 for static hits and misses.
    """

    hit: np.ndarray
    distance: np.ndarray
    point: np.ndarray
    normal: np.ndarray
    obj: np.ndarray
    tc: np.ndarray
    body: np.ndarray


@dataclass
class World:
    """The static scene, its moving bodies and object appearances; casts rays at any time.

    Build it with :func:`build_world`. ``cast(origins, directions, time_s)`` runs one open3d
    ``cast_rays`` call for all rays.
    """

    path: RoadPath
    V: np.ndarray
    F: np.ndarray
    tc: np.ndarray
    tri_object: np.ndarray
    objects: list[SurfaceObject]
    moving: list[MovingBody]
    noise: NoiseField
    zebra_s: float
    _scene_cache: dict = field(default_factory=dict, repr=False)

    # ------------------------------------------------------------------ geometry at a time
    def mesh_at(self, time_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(V (M, 3), F (K, 3), tc (M, 3), tri_object (K,))`` with moving bodies placed at ``time_s``."""
        Vs, Fs, tcs, objs = [self.V], [self.F], [self.tc], [self.tri_object]
        n = len(self.V)
        for body in self.moving:
            T = body.T_world_body(self.path, time_s)
            Vs.append(body.V_local @ T[:3, :3].T + T[:3, 3])
            Fs.append(body.F + n)
            tcs.append(body.tc_local)
            objs.append(body.tri_object)
            n += len(body.V_local)
        return np.vstack(Vs), np.vstack(Fs), np.vstack(tcs), np.concatenate(objs)

    def _scene(self, time_s: float):
        import open3d as o3d

        key = round(float(time_s), 9) if self.moving else 0.0
        if key not in self._scene_cache:
            if len(self._scene_cache) > 4:
                self._scene_cache = {k: v for k, v in self._scene_cache.items() if k == "objects"}
            V, F, tc, objs = self.mesh_at(time_s)
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
            self._scene_cache[key] = (scene, V, F, tc, objs)
        return self._scene_cache[key]

    def cast(self, origins: np.ndarray, directions: np.ndarray, time_s: float = 0.0) -> Hits:
        """Cast rays from ``origins`` (N, 3) or (3,) along unit ``directions`` (N, 3), world frame, at ``time_s``."""
        import open3d as o3d

        scene, V, F, tc, objs = self._scene(time_s)
        directions = np.asarray(directions, float)
        origins = np.broadcast_to(np.asarray(origins, float), directions.shape)
        rays = np.hstack([origins, directions]).astype(np.float32)
        ans = scene.cast_rays(o3d.core.Tensor(rays))
        t_hit = ans["t_hit"].numpy().astype(float)
        hit = np.isfinite(t_hit)
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        prim = np.where(hit, prim, 0)
        uv = ans["primitive_uvs"].numpy().astype(float)
        normal = ans["primitive_normals"].numpy().astype(float)
        distance = np.where(hit, t_hit, np.inf)
        point = origins + np.where(hit, t_hit, 0.0)[:, None] * directions
        flip = np.sum(normal * directions, axis=1) > 0
        normal[flip] *= -1.0
        tri = F[prim]
        w0 = 1.0 - uv[:, 0] - uv[:, 1]  # open3d: p = (1 - u - v) v0 + u v1 + v v2
        tex = w0[:, None] * tc[tri[:, 0]] + uv[:, :1] * tc[tri[:, 1]] + uv[:, 1:] * tc[tri[:, 2]]
        obj = np.where(hit, objs[prim], -1)
        n_static = len(self.F)
        if self.moving:  # moving triangles follow the static ones, body after body (mesh_at)
            ends = np.cumsum([len(b.F) for b in self.moving])
            on_body = hit & (prim >= n_static)
            body = np.where(on_body, np.searchsorted(ends, prim - n_static, side="right"), -1)
        else:
            body = np.full(len(hit), -1, dtype=np.int64)
        return Hits(hit, distance, point, normal, obj, tex, body)

    def moving_poses(self, time_s: float) -> np.ndarray:
        """(K, 4, 4) ``T_world_body`` of every moving body at ``time_s`` (K = ``len(moving)``)."""
        return np.array([b.T_world_body(self.path, time_s) for b in self.moving]).reshape(-1, 4, 4)

    # ------------------------------------------------------------------ appearance
    def _object_table(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per-object material (K,), colour (K, 3), parameters (K, 4), noise offset (K, 3) as arrays."""
        if "objects" not in self._scene_cache:
            self._scene_cache["objects"] = (
                np.array([o.material for o in self.objects], dtype=np.int64),
                np.array([o.rgb for o in self.objects], dtype=np.float32),
                np.array([o.params for o in self.objects], dtype=np.float32),
                np.array([o.offset for o in self.objects], dtype=np.float32),
            )
        return self._scene_cache["objects"]

    def albedo(self, hits: Hits) -> np.ndarray:
        """RGB albedo in [0, 1] (N, 3) at the hits (zeros for misses)."""
        out = np.zeros((len(hits.hit), 3), dtype=np.float32)
        if not hits.hit.any():
            return out
        mat_of, rgb_of, par_of, off_of = self._object_table()
        idx = np.flatnonzero(hits.hit)
        obj = hits.obj[idx]
        mat = mat_of[obj]
        for m in np.unique(mat):
            sel = idx[mat == m]
            o = hits.obj[sel]
            tc = (hits.tc[sel] + off_of[o]).astype(np.float32)
            tc_raw = hits.tc[sel].astype(np.float32)
            rgb, par, nz = rgb_of[o], par_of[o], self.noise
            mat_m = Material(int(m))
            if mat_m == Material.ASPHALT:
                # lane markings use raw road coordinates; the noise offset only decorrelates noise
                col = _tex_asphalt(nz, tc_raw, self.zebra_s)
            elif mat_m == Material.KERB:
                col = _tex_kerb(nz, tc_raw)
            elif mat_m == Material.PAVEMENT:
                col = _tex_pavement(nz, tc_raw)
            elif mat_m == Material.GRASS:
                col = _tex_grass(nz, tc)
            elif mat_m == Material.BRICK:
                col = _tex_brick(nz, tc_raw, rgb)
            elif mat_m == Material.PLASTER:
                col = _tex_plaster(nz, tc, rgb)
            elif mat_m == Material.GLASS:
                col = _tex_glass(nz, tc_raw, par[:, 0], par[:, 1])
            elif mat_m == Material.METAL:
                col = _tex_metal(nz, tc_raw)
            elif mat_m == Material.SIGN:
                col = _tex_sign(nz, tc_raw, par[:, 0])
            elif mat_m == Material.CAR_PAINT:
                col = _tex_car_paint(nz, tc_raw, rgb, par[:, 0])
            elif mat_m == Material.CAR_GLASS:
                col = _tex_car_glass(nz, tc)
            elif mat_m == Material.RUBBER:
                col = _tex_rubber(nz, tc_raw)
            elif mat_m == Material.FOLIAGE:
                col = _tex_foliage(nz, tc, rgb)
            elif mat_m == Material.BARK:
                col = _tex_bark(nz, tc)
            elif mat_m == Material.WOOD:
                col = _tex_wood(nz, tc_raw)
            else:
                col = _tex_concrete(nz, tc)
            out[sel] = np.clip(col, 0.0, 1.0)
        return out

    def radiance(self, hits: Hits, directions: np.ndarray) -> np.ndarray:
        """Shaded RGB (N, 3) in [0, 1]: Lambertian albedo under the sun, sky colour for misses."""
        alb = self.albedo(hits)
        lambert = AMBIENT + DIFFUSE * np.clip(hits.normal @ SUN_DIRECTION, 0.0, None)
        shaded = alb * lambert[:, None].astype(np.float32)
        elevation = np.clip(np.asarray(directions)[:, 2] * 2.5, 0.0, 1.0)
        sky = _mix(SKY_HORIZON, SKY_ZENITH, elevation).astype(np.float32)
        return np.where(hits.hit[:, None], shaded, sky)

    def moving_object_ids(self) -> np.ndarray:
        """Object ids (sorted) of every moving body's triangles."""
        if not self.moving:
            return np.zeros(0, np.int64)
        return np.unique(np.concatenate([b.tri_object for b in self.moving]))


# --------------------------------------------------------------------------------------- builder
_BRICK_COLOURS = np.array([[0.62, 0.30, 0.22], [0.55, 0.27, 0.20], [0.70, 0.42, 0.30], [0.48, 0.30, 0.25]])
_PLASTER_COLOURS = np.array([[0.85, 0.80, 0.68], [0.78, 0.78, 0.76], [0.90, 0.86, 0.72], [0.70, 0.75, 0.80],
                             [0.86, 0.72, 0.62], [0.75, 0.80, 0.70]])
_CAR_COLOURS = np.array([[0.75, 0.1, 0.1], [0.1, 0.2, 0.6], [0.85, 0.85, 0.85], [0.1, 0.1, 0.1],
                         [0.5, 0.5, 0.52], [0.2, 0.45, 0.25], [0.9, 0.75, 0.2]])


class _SceneAssembler:
    """Places objects along the road; keeps the object table and one :class:`MeshBuilder`."""

    def __init__(self, path: RoadPath, rng: np.random.Generator) -> None:
        self.path = path
        self.rng = rng
        self.mesh = MeshBuilder()
        self.objects: list[SurfaceObject] = []
        self.blob_noise = NoiseField(int(rng.integers(2**31)))  # shapes of vegetation blobs

    def new_object(self, material: Material, rgb=(1.0, 1.0, 1.0), params=(0.0, 0.0, 0.0, 0.0)) -> int:
        self.objects.append(
            SurfaceObject(material, np.asarray(rgb, float), np.asarray(params, float),
                          self.rng.uniform(-500.0, 500.0, size=3))
        )
        return len(self.objects) - 1

    # ---------------------------------------------------------------- swept road surfaces
    def sweep(
        self, s_min: float, s_max: float, profile: list[tuple[float, float]], obj: int, step: float = 0.5
    ) -> None:
        """Sweep a cross-section polyline ``[(d, z), ...]`` along the road from ``s_min`` to ``s_max``."""
        s = np.linspace(s_min, s_max, max(2, int(np.ceil((s_max - s_min) / step)) + 1))
        prof = np.asarray(profile, float)
        S, D = np.meshgrid(s, prof[:, 0], indexing="ij")
        Z = np.broadcast_to(prof[:, 1], S.shape)
        V = self.path.to_world(S.ravel(), D.ravel(), Z.ravel())
        tc = np.stack([S.ravel(), D.ravel(), Z.ravel()], axis=1)
        m = len(prof)
        i, j = np.meshgrid(np.arange(len(s) - 1), np.arange(m - 1), indexing="ij")
        a = (i * m + j).ravel()
        F = np.vstack([np.stack([a, a + m, a + m + 1], 1), np.stack([a, a + m + 1, a + 1], 1)])
        self.mesh.add(V, F, tc, obj)

    def road(self, s_min: float, s_max: float, with_kerbs: bool, cross_streets: tuple[float, ...] = ()) -> None:
        """The road from ``s_min`` to ``s_max``; with kerbs and pavements, cut open at the cross streets
        (arc lengths of their centre lines), which are laid as asphalt strips at right angles."""
        asphalt = self.new_object(Material.ASPHALT)
        self.sweep(s_min, s_max, [(-ROAD_HALF_WIDTH, 0.0), (0.0, 0.0), (ROAD_HALF_WIDTH, 0.0)], asphalt)
        hw = CROSS_STREET_HALF_WIDTH
        if with_kerbs:
            kerb = self.new_object(Material.KERB)
            pave = self.new_object(Material.PAVEMENT)
            h, w, e = KERB_HEIGHT, ROAD_HALF_WIDTH + KERB_WIDTH, PAVEMENT_OUTER
            pieces = _subtract_intervals(s_min, s_max, [(c - hw, c + hw) for c in cross_streets])
            for side in (1.0, -1.0):
                r = ROAD_HALF_WIDTH
                kerb_prof = [(side * r, 0.0), (side * r, h), (side * w, h)]
                pave_prof = [(side * w, h), (side * e, h), (side * e, GROUND_Z)]
                for lo, hi in pieces:
                    self.sweep(lo, hi, kerb_prof, kerb)
                    self.sweep(lo, hi, pave_prof, pave)
                    for cut in (lo, hi):  # close the kerb's cross-section where a cross street cuts it
                        if any(abs(cut - (c + sgn * hw)) < 1e-9 for c in cross_streets for sgn in (1, -1)):
                            d = np.array([r, r, e, e]) * side
                            z = np.array([0.0, h, h, GROUND_Z])
                            V = self.path.to_world(np.full(4, cut), d, z)
                            tc = np.stack([np.full(4, cut), d, z], axis=1)
                            self.mesh.add(V, np.array([[0, 1, 2], [0, 2, 3]]), tc, kerb)
        for c in cross_streets:
            for side in (1.0, -1.0):
                prof = [(side * ROAD_HALF_WIDTH, 0.0), (side * (PAVEMENT_OUTER + CROSS_STREET_LENGTH), 0.0)]
                self.sweep(c - hw, c + hw, prof, asphalt, step=2.0)

    def ground(self, s_min: float, s_max: float) -> None:
        grass = self.new_object(Material.GRASS)
        pts = self.path.to_world(np.linspace(s_min, s_max, 50), np.zeros(50), np.zeros(50))
        lo, hi = pts[:, :2].min(0) - 150.0, pts[:, :2].max(0) + 150.0
        V = np.array([[lo[0], lo[1], GROUND_Z], [hi[0], lo[1], GROUND_Z], [hi[0], hi[1], GROUND_Z],
                      [lo[0], hi[1], GROUND_Z]])
        self.mesh.add(V, np.array([[0, 1, 2], [0, 2, 3]]), V.copy(), grass)

    # ---------------------------------------------------------------- objects
    def box(self, T_world_local: np.ndarray, lo: np.ndarray, size: np.ndarray, obj: int,
            T_tex_local: np.ndarray | None = None) -> None:
        V, F = _box_mesh(np.asarray(size, float), np.asarray(lo, float))
        self.mesh.add_local(V, F, T_world_local, obj, T_tex_local)

    def building(self, s: float, side: float, width: float, depth: float, height: float, setback: float) -> None:
        """A building whose facade faces the road: recessed windows, floor bands, piers, optional balconies."""
        rng = self.rng
        d_front = side * (PAVEMENT_OUTER + setback)
        # local frame: origin at one bottom corner of the facade, x along the facade, y away from
        # the road, z up; on the right side (d < 0) the frame is turned by pi about z.
        if side > 0:
            T = self.path.frame(s, d_front, GROUND_Z)
        else:
            T = self.path.frame(s + width, d_front, GROUND_Z, yaw=np.pi)
        use_brick = rng.random() < 0.45
        wall_rgb = _BRICK_COLOURS[rng.integers(len(_BRICK_COLOURS))] if use_brick else \
            _PLASTER_COLOURS[rng.integers(len(_PLASTER_COLOURS))]
        floor_h = rng.uniform(2.9, 3.4)
        n_floors = max(1, int(height // floor_h))
        height = n_floors * floor_h + rng.uniform(0.4, 1.2)
        n_win = max(1, int(width // rng.uniform(2.2, 3.0)))
        spacing = width / n_win
        win_w = spacing * rng.uniform(0.45, 0.6)
        sill, lintel = rng.uniform(0.8, 1.0), rng.uniform(2.2, 2.5)
        recess = rng.uniform(0.18, 0.32)
        wall = self.new_object(Material.BRICK if use_brick else Material.PLASTER, wall_rgb)
        glass = self.new_object(Material.GLASS, params=(spacing, floor_h, 0.0, 0.0))
        trim = self.new_object(Material.CONCRETE)
        self.box(T, [0, recess + 0.02, 0], [width, depth - recess, height], wall)  # main body
        self.box(T, [0.01, recess, 0.01], [width - 0.02, 0.02, height - 0.02], glass)  # panes
        # facade frame in front of the panes: bands between window rows, piers between windows
        z_edges = [0.0]
        for k in range(n_floors):
            z_edges += [k * floor_h + sill, k * floor_h + lintel]
        z_edges.append(height)
        for k in range(0, len(z_edges), 2):
            z0, z1 = z_edges[k], z_edges[k + 1]
            self.box(T, [0, 0, z0], [width, recess, z1 - z0], wall)
        for k in range(n_floors):
            z0, z1 = k * floor_h + sill, k * floor_h + lintel
            for j in range(n_win + 1):
                xc = j * spacing
                left = max(0.0, xc - (spacing - win_w) / 2.0)
                right = min(width, xc + (spacing - win_w) / 2.0)
                if right > left:
                    self.box(T, [left, 0, z0], [right - left, recess, z1 - z0], wall)
            # window sills: small ledges that stick out
            for j in range(n_win):
                xc = (j + 0.5) * spacing
                self.box(T, [xc - win_w / 2 - 0.05, -0.06, z0 - 0.06], [win_w + 0.1, 0.08 + recess, 0.06], trim)
        self.box(T, [-0.05, -0.3, height - 0.35], [width + 0.1, 0.3 + recess, 0.35], trim)  # cornice
        if n_floors >= 2 and rng.random() < 0.4:
            rail = self.new_object(Material.METAL)
            for k in range(1, n_floors):
                j = int(rng.integers(n_win))
                xc = (j + 0.5) * spacing
                w = min(width, spacing * 1.4)
                self.box(T, [xc - w / 2, -1.0, k * floor_h - 0.05], [w, 1.0, 0.15], trim)
                self.box(T, [xc - w / 2, -1.0, k * floor_h + 0.1], [w, 0.05, 0.9], rail)

    def pole(self, s: float, d: float, height: float, with_sign: bool, sign_kind: int) -> None:
        metal = self.new_object(Material.METAL)
        T = self.path.frame(s, d, KERB_HEIGHT if abs(d) > ROAD_HALF_WIDTH else 0.0)
        V, F = _cylinder_mesh(0.07, height)
        self.mesh.add_local(V, F, T, metal)
        if with_sign:
            sign = self.new_object(Material.SIGN, params=(float(sign_kind), 0, 0, 0))
            # plate centred on the pole top, facing -s (oncoming traffic sees its face)
            zc = height - 0.35
            T_plate = T @ _translate([-0.1, 0.0, zc]) @ _rot_z(np.pi / 2)
            self.box(T_plate, [-0.33, -0.02, -0.33], [0.66, 0.04, 0.66], sign)
        else:  # street lamp: an arm and a lamp head
            arm = np.sign(-d) if d != 0 else 1.0
            head = self.new_object(Material.CONCRETE)
            T_arm = T @ _translate([0.0, 0.0, height - 0.1])
            self.box(T_arm, [-0.04, min(0.0, arm * 1.5), -0.04], [0.08, 1.5, 0.08], metal)
            self.box(T_arm, [-0.15, arm * 1.5 - 0.25, -0.18], [0.3, 0.5, 0.14], head)

    def tree(self, s: float, d: float) -> None:
        rng = self.rng
        bark = self.new_object(Material.BARK)
        leaves = self.new_object(Material.FOLIAGE, rgb=[0.20, 0.38, 0.12] * rng.uniform(0.8, 1.2, 3))
        T = self.path.frame(s, d, KERB_HEIGHT)
        trunk_h = rng.uniform(2.0, 3.0)
        V, F = _cylinder_mesh(rng.uniform(0.1, 0.18), trunk_h + 0.5, segments=10)
        self.mesh.add_local(V, F, T, bark)
        radius = rng.uniform(1.3, 2.2)
        self.blob(T @ _translate([0, 0, trunk_h + radius * 0.8]), radius * np.array([1.0, 1.0, 0.85]), leaves)

    def blob(self, T_world_local: np.ndarray, radii: np.ndarray, obj: int, roughness: float = 0.3) -> None:
        """An icosphere with radial noise displacement (vegetation); texture coords = undisplaced points."""
        V, F = _icosphere(3)
        seed_pt = self.rng.uniform(-100, 100, 3)
        disp = self.blob_noise.fbm(V * 1.3 + seed_pt, 1.0, 3)
        r = 1.0 + roughness * (disp - 0.5) * 2.0
        V_local = V * r[:, None] * radii
        tc = V * radii
        V_world = V_local @ T_world_local[:3, :3].T + T_world_local[:3, 3]
        self.mesh.add(V_world, F, tc, obj)

    def hedge(self, s: float, d: float, length: float) -> None:
        leaves = self.new_object(Material.FOLIAGE, rgb=[0.18, 0.33, 0.12])
        T = self.path.frame(s + length / 2, d, GROUND_Z)
        self.blob(T @ _translate([0, 0, 0.5]), np.array([length / 2, 0.7, 0.8]), leaves, roughness=0.18)

    def crate(self, s: float, d: float) -> None:
        wood = self.new_object(Material.WOOD)
        size = self.rng.uniform([0.5, 0.5, 0.4], [1.2, 1.0, 1.1])
        T = self.path.frame(s, d, KERB_HEIGHT, yaw=self.rng.uniform(-0.4, 0.4))
        self.box(T, -size * [0.5, 0.5, 0.0], size, wood)

    def car_mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """A car in its body frame (x forward, z up, centred): ``(V, F, tc, tri_object)``."""
        rng = self.rng
        L, W = rng.uniform(3.9, 4.7), rng.uniform(1.7, 1.9)
        paint = self.new_object(Material.CAR_PAINT, _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))],
                                params=(L / 2, 0, 0, 0))
        glass = self.new_object(Material.CAR_GLASS)
        rubber = self.new_object(Material.RUBBER)
        mb = MeshBuilder()
        V, F = _box_mesh(np.array([L, W, 0.8]), np.array([-L / 2, -W / 2, 0.3]))
        mb.add(V, F, V.copy(), paint)
        cab_l = L * rng.uniform(0.48, 0.58)
        V, F = _box_mesh(np.array([cab_l, W - 0.16, 0.55]), np.array([-cab_l / 2 - 0.25, -(W - 0.16) / 2, 1.1]))
        mb.add(V, F, V.copy(), glass)
        Vw, Fw = _cylinder_mesh(0.32, 0.22, segments=14)
        # wheel axis along y: rotate the z-axis cylinder by 90 deg about x
        Rx = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float)
        for xs in (L / 2 - 0.8, -L / 2 + 0.8):
            for ys in (W / 2 - 0.2, -W / 2 - 0.02 + 0.0):
                Vl = Vw @ Rx.T  # axis now along -y..., spans y in [-0.22, 0]
                tc = Vl.copy()
                Vl = Vl + [xs, ys + 0.22, 0.32]
                mb.add(Vl, Fw, tc, rubber)
        V, F, tc, tri_obj = mb.arrays()
        return V, F, tc, tri_obj

    def truck_mesh(self, size: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """A box truck of ``(length, width, height)`` m in its body frame (x forward, z up, centred
        in x and y, wheels on z = 0): cab, windscreen, cargo box, chassis, six wheels."""
        rng = self.rng
        L, W, H = (float(v) for v in size)
        cab_l = min(2.3, 0.4 * L)
        paint = self.new_object(Material.CAR_PAINT, _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))],
                                params=(L / 2, 0, 0, 0))
        glass = self.new_object(Material.CAR_GLASS)
        cargo = self.new_object(Material.METAL)
        rubber = self.new_object(Material.RUBBER)
        wheel_r = min(0.5, 0.15 * H)
        mb = MeshBuilder()
        cab_h = min(H, max(2.0, 0.8 * H))
        V, F = _box_mesh(np.array([cab_l, W, cab_h - wheel_r]), np.array([L / 2 - cab_l, -W / 2, wheel_r]))
        mb.add(V, F, V.copy(), paint)
        V, F = _box_mesh(np.array([0.02, W - 0.3, 0.35 * cab_h]), np.array([L / 2, -(W - 0.3) / 2, 0.6 * cab_h]))
        mb.add(V, F, V.copy(), glass)
        z0 = 2.0 * wheel_r  # cargo box above the wheels
        V, F = _box_mesh(np.array([L - cab_l - 0.1, W, H - z0]), np.array([-L / 2, -W / 2, z0]))
        mb.add(V, F, V.copy(), cargo)
        V, F = _box_mesh(np.array([L - cab_l - 0.4, W - 0.5, z0 - wheel_r]), np.array([-L / 2 + 0.3, -(W - 0.5) / 2, wheel_r]))
        mb.add(V, F, V.copy(), cargo)
        Vw, Fw = _cylinder_mesh(wheel_r, 0.35, segments=14)
        Rx = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float)  # cylinder axis z -> -y: y in [-0.35, 0]
        for xs in (L / 2 - cab_l / 2, -L / 2 + 1.0 + wheel_r, -L / 2 + 1.1 + 3.0 * wheel_r):
            for ys in (W / 2 - 0.33, -W / 2):
                Vl = Vw @ Rx.T
                mb.add(Vl + [xs, ys + 0.35, wheel_r], Fw, Vl.copy(), rubber)
        return mb.arrays()

    def parked_car(self, s: float, d: float) -> None:
        V, F, tc, tri_obj = self.car_mesh()
        yaw = np.pi * (d > 0) + self.rng.uniform(-0.05, 0.05)
        T = self.path.frame(s, d, 0.0, yaw)
        V_world = V @ T[:3, :3].T + T[:3, 3]
        n0 = self.mesh.n_vertices
        self.mesh.vertices.append(V_world)
        self.mesh.texcoords.append(tc)
        self.mesh.triangles.append(F + n0)
        self.mesh.tri_object.append(tri_obj)
        self.mesh.n_vertices += len(V_world)


def _subtract_intervals(lo: float, hi: float, cuts: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """``[lo, hi]`` minus the union of ``cuts`` (``(a, b)`` each), as sorted ``(lo, hi)`` pieces."""
    pieces = [(lo, hi)]
    for a, b in sorted(cuts):
        out = []
        for p, q in pieces:
            if b <= p or a >= q:
                out.append((p, q))
                continue
            if a > p:
                out.append((p, a))
            if b < q:
                out.append((b, q))
        pieces = out
    return pieces


def _translate(t) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = t
    return T


def _rot_z(a: float) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return T


def build_world(
    seed: int,
    path: RoadPath,
    s_min: float,
    s_max: float,
    kind: str = "street",
    ego_s_range: tuple[float, float] = (0.0, 0.0),
    moving_cars: tuple[tuple[float, float, float], ...] = (),
    vehicles: tuple[VehicleSpec, ...] = (),
    cross_streets: tuple[float, ...] = (),
) -> World:
    """Build the world along ``path`` between arc lengths ``s_min`` and ``s_max`` (m).

    Parameters
    ----------
    seed : all placement, colours and texture noise derive from it.
    kind : ``"street"`` (kerbs, pavements, facades, poles, signs, trees, parked cars, crates) or
        ``"open_road"`` (flat road in open grass, a few sparse poles: few vertical structures).
    ego_s_range : arc-length span the ego drives (the zebra crossing goes just beyond it).
    moving_cars : ``(s0, d, speed)`` per moving car (along the road; :class:`MovingBody`).
    vehicles : further moving vehicles (:class:`VehicleSpec`), placed after ``moving_cars`` in
        ``World.moving``.
    cross_streets : arc lengths (m) of cross streets: 8 m wide asphalt strips at right angles to
        the road, with the kerbs cut open and no buildings, hedges, furniture or parked cars in
        them (everything else is drawn as without them: the rest of the layout stays the same).
    """
    if kind not in ("street", "open_road"):
        raise ValueError(f"unknown scene kind '{kind}' (use 'street' or 'open_road')")
    rng = np.random.default_rng([int(seed), 1])
    asm = _SceneAssembler(path, rng)
    street = kind == "street"
    asm.road(s_min, s_max, with_kerbs=street, cross_streets=tuple(cross_streets))
    asm.ground(s_min, s_max)
    zebra_s = ego_s_range[1] + 14.0

    def clear_cross_streets(mark: tuple[int, int], lo: float, hi: float) -> None:
        """Drop what was added since ``mark`` if its arc-length extent ``[lo, hi]`` reaches into a cross
        street (it was drawn anyway, so the random numbers of everything after stay the same)."""
        if any(lo < c + CROSS_STREET_HALF_WIDTH + 0.5 and hi > c - CROSS_STREET_HALF_WIDTH - 0.5
               for c in cross_streets):
            asm.mesh.rollback(mark)

    if street:
        for side in (1.0, -1.0):
            s = s_min + rng.uniform(0.0, 4.0)
            while s < s_max:
                width = rng.uniform(7.0, 16.0)
                if rng.random() < 0.3:  # a gap between buildings, with a hedge in it
                    gap = rng.uniform(3.0, 7.0)
                    mark = asm.mesh.mark()
                    asm.hedge(s + 0.5, side * (PAVEMENT_OUTER + 1.2), gap - 1.0)
                    clear_cross_streets(mark, s + 0.5, s + gap - 0.5)
                    s += gap
                mark = asm.mesh.mark()
                asm.building(s, side, width, rng.uniform(8.0, 12.0), rng.uniform(6.0, 19.0), rng.uniform(0.0, 0.8))
                clear_cross_streets(mark, s - 0.1, s + width + 0.1)
                s += width + rng.uniform(0.0, 0.3)
            # pavement furniture: lamps, signs, trees, crates
            s = s_min + rng.uniform(0.0, 6.0)
            while s < s_max:
                r = rng.random()
                d = side * rng.uniform(5.8, 6.3)
                mark = asm.mesh.mark()
                if r < 0.35:
                    asm.pole(s, d, rng.uniform(5.0, 7.0), with_sign=False, sign_kind=0)
                elif r < 0.55:
                    asm.pole(s, d, rng.uniform(2.4, 3.0), with_sign=True, sign_kind=int(rng.integers(2)))
                elif r < 0.85:
                    asm.tree(s, side * rng.uniform(6.3, 7.2))
                else:
                    asm.crate(s, side * rng.uniform(6.0, 7.5))
                clear_cross_streets(mark, s - 2.5, s + 2.5)  # tree crowns reach 2.2 m
                s += rng.uniform(6.0, 13.0)
            # parked cars in the parking strip
            s = s_min + rng.uniform(0.0, 5.0)
            while s < s_max:
                if rng.random() < 0.55:
                    mark = asm.mesh.mark()
                    asm.parked_car(s, side * rng.uniform(4.1, 4.4))
                    clear_cross_streets(mark, s - 2.5, s + 2.5)
                s += rng.uniform(5.5, 8.0)
    else:
        s = s_min + rng.uniform(0.0, 10.0)
        while s < s_max:
            mark = asm.mesh.mark()
            asm.pole(s, -rng.uniform(6.0, 7.0), rng.uniform(4.0, 6.0), with_sign=rng.random() < 0.3,
                     sign_kind=int(rng.integers(2)))
            clear_cross_streets(mark, s - 0.5, s + 0.5)
            s += rng.uniform(35.0, 50.0)
    moving = []
    for s0, d, speed in moving_cars:
        V, F, tc, tri_obj = asm.car_mesh()
        moving.append(MovingBody(V, F, tc, tri_obj, float(s0), float(d), float(speed)))
    for spec in vehicles:
        V, F, tc, tri_obj = asm.car_mesh() if spec.kind == "car" else asm.truck_mesh(spec.size)
        moving.append(MovingBody(V, F, tc, tri_obj, float(spec.s0), float(spec.d0), float(spec.speed),
                                 heading=float(spec.heading), speed_profile=spec.speed_profile, kind=spec.kind))
    V, F, tc, tri_obj = asm.mesh.arrays()
    log.debug("world: %d static triangles, %d objects, %d moving bodies", len(F), len(asm.objects), len(moving))
    return World(path, V, F, tc, tri_obj, asm.objects, moving, NoiseField(int(seed)), zebra_s)
