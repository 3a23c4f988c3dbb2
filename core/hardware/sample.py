"""The imaged sample: a microchip die with a multi-scale albedo texture, and its 3D mesh.

Coordinate conventions (SI units: metres)
-----------------------------------------
* **Die frame D**: origin at the centre of the die's *top* (imaged) face; ``x`` along the long
  side (``DieSpec.width_m``, 10 mm by default), ``y`` along the short side (``height_m``), ``z``
  the outward normal of the top face (towards the microscope).  The top face spans
  ``x in [-width_m/2, width_m/2]``, ``y in [-height_m/2, height_m/2]`` at ``z = 0``; the die body
  spans ``z in [-thickness_m, 0]``.
* **Texture** ``Die.albedo[i, j]`` (float32, rows x cols): the row index ``i`` increases along
  ``-y`` and the column index ``j`` along ``+x``.  Row 0 is therefore the ``+y`` edge and
  column 0 the ``-x`` edge: an image viewer showing row 0 at the top shows the die as seen from
  above (from ``+z``) with ``+x`` to the right and ``+y`` up, and the printed labels read
  normally (not mirrored).
* **Texel centres are at integer indices** (the convention of ``cv2.remap`` and
  ``scipy.ndimage.map_coordinates``).  Texel ``(i, j)`` is the square cell
  ``x in [-W/2 + j*px, -W/2 + (j+1)*px]``, ``y in [H/2 - (i+1)*py, H/2 - i*py]`` whose centre
  ``(i, j)`` maps to ``x = -W/2 + (j + 0.5)*px``, ``y = H/2 - (i + 0.5)*py`` where ``W, H`` are
  the die width/height and ``(px, py) = Die.pitch_m`` (``= texel_m`` when the die size is an
  integer multiple of the texel, as for the defaults).  The texture always covers exactly the
  die's top face.  Use :meth:`Die.texture_to_die_m` / :meth:`Die.die_m_to_texture`.
* **Mesh** (:func:`die_mesh`): vertices in the die frame D (origin at the top-face centre),
  a box spanning ``z in [-thickness_m, 0]`` whose top face carries the texture with OpenGL
  UVs ``u = (x + W/2)/W``, ``v = (y + H/2)/H`` (``v = 1`` is the image's first row), so the
  texture is not mirrored relative to die coordinates.

Procedural die
--------------
:func:`procedural_die` builds a deterministic, non-periodic, chip-like texture with structure
at every scale a defocus servo needs: a random guillotine floorplan of 0.5-3 mm functional
blocks whose mean albedos differ by >= 0.2 between adjacent blocks; 100 um bond pads in a
pad ring; 10-30 um bus wires in the routing channels and long top-metal traces; 5-10 um
SRAM cells, standard-cell rows, metal fill and power meshes; alignment crosses with 5 um
vernier combs; text labels; band-limited grain at the texel scale and a smooth mm-scale
shading.  The floorplan is drawn (in micrometres) from its own random stream, so the same
seed gives the same layout at any ``texel_m``; only the fine detail changes with resolution.
All feature sizes and albedos are assumptions, chosen to look chip-like.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = [
    "ALBEDO_MIN",
    "ALBEDO_MAX",
    "DieSpec",
    "Die",
    "procedural_die",
    "die_from_image",
    "die_from_grey",
    "grey_image",
    "die_mesh",
]

ALBEDO_MIN = 0.05  # reflectance range of every texture; assumption
ALBEDO_MAX = 0.95
_MIN_IMAGE_PX = 64
_MAX_TEXELS = 100_000_000  # 400 MB of float32: refuse anything bigger

FloatArray = NDArray[np.float32]


# --------------------------------------------------------------------------------------------
# Specification and texture container
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DieSpec:
    """Physical description of a die (all lengths in metres).

    The default 10 mm x 5 mm x 0.5 mm is the paper's microchip (Sec. IV-A); the default
    ``texel_m`` (2.5 µm, two texels per 5 µm object pixel) is an assumption.

    Attributes:
        width_m: extent along the die-frame x axis (long side), metres.
        height_m: extent along the die-frame y axis, metres.
        thickness_m: extent along z (the body spans z in [-thickness_m, 0]), metres.
        texel_m: edge length of one (square) texture texel on the die, metres.
        seed: seed of the procedural texture (ignored by :func:`die_from_image`).
    """

    width_m: float = 10e-3
    height_m: float = 5e-3
    thickness_m: float = 0.5e-3
    texel_m: float = 2.5e-6
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("width_m", "height_m", "thickness_m", "texel_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ValueError(f"DieSpec.{name} must be a finite positive number, got {v!r}")
        rows, cols = self.texture_shape
        if rows < 1 or cols < 1:
            raise ValueError("DieSpec.texel_m is larger than the die")
        if rows * cols > _MAX_TEXELS:
            raise ValueError(f"DieSpec gives a {rows}x{cols} texture (> {_MAX_TEXELS} texels); increase texel_m")

    @property
    def texture_shape(self) -> tuple[int, int]:
        """(rows, cols) of a texture with texels of ``texel_m`` covering the die face."""
        return (
            max(1, int(round(self.height_m / self.texel_m))),
            max(1, int(round(self.width_m / self.texel_m))),
        )


@dataclass(frozen=True, eq=False)
class Die:
    """A die and the albedo texture of its top face.

    Attributes:
        spec: the physical die description.
        albedo: read-only float32 array (rows, cols) in [ALBEDO_MIN, ALBEDO_MAX]; row index
            along -y, column index along +x of the die frame (see module docstring).
        texel_m: nominal texel edge length, metres.  The exact per-axis texel pitch used by
            the coordinate mapping is :attr:`pitch_m` (equal to ``texel_m`` up to rounding
            of the texture size).
    """

    spec: DieSpec
    albedo: FloatArray
    texel_m: float
    _downsampled_cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        a = np.asarray(self.albedo)
        if a.ndim != 2 or a.dtype != np.float32:
            raise ValueError("Die.albedo must be a 2-D float32 array")
        if a.flags.writeable:  # never freeze the caller's array: keep a private copy
            a = a.copy()
            a.flags.writeable = False
        object.__setattr__(self, "albedo", a)

    # -- geometry ------------------------------------------------------------------------

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols) of the texture."""
        return self.albedo.shape

    @property
    def pitch_m(self) -> tuple[float, float]:
        """Exact texel pitch (along x = per column, along y = per row), metres."""
        rows, cols = self.shape
        return self.spec.width_m / cols, self.spec.height_m / rows

    def texture_to_die_m(self, i, j):
        """Texture indices -> die-frame coordinates (metres) on the top face.

        ``i`` (row) and ``j`` (column) may be fractional scalars or arrays; integer values are
        texel centres.  Returns ``(x, y)`` with ``x = -W/2 + (j + 0.5)*px`` and
        ``y = H/2 - (i + 0.5)*py``.
        """
        px, py = self.pitch_m
        x = -0.5 * self.spec.width_m + (np.asarray(j, dtype=np.float64) + 0.5) * px
        y = 0.5 * self.spec.height_m - (np.asarray(i, dtype=np.float64) + 0.5) * py
        return x, y

    def die_m_to_texture(self, x, y):
        """Die-frame coordinates (metres) -> fractional texture indices ``(i, j)``.

        Inverse of :meth:`texture_to_die_m`; integer results are texel centres, so the output
        can be fed directly to ``cv2.remap`` (map_x = j, map_y = i).
        """
        px, py = self.pitch_m
        j = (np.asarray(x, dtype=np.float64) + 0.5 * self.spec.width_m) / px - 0.5
        i = (0.5 * self.spec.height_m - np.asarray(y, dtype=np.float64)) / py - 0.5
        return i, j

    # -- resampling ------------------------------------------------------------------------

    def downsampled(self, texel_m: float) -> Die:
        """Area-averaged copy with texels of about ``texel_m`` metres (cv2.INTER_AREA).

        The new texture still covers exactly the die face, with
        ``round(height_m/texel_m) x round(width_m/texel_m)`` texels.  Never upsamples: if
        ``texel_m`` is not coarser than the current texel, ``self`` is returned (check the
        result's ``texel_m``).  Results are cached per requested size.
        """
        if not (np.isfinite(texel_m) and texel_m > 0):
            raise ValueError(f"texel_m must be a finite positive number, got {texel_m!r}")
        if texel_m <= self.texel_m * (1 + 1e-9):
            return self
        key = float(texel_m)
        hit = self._downsampled_cache.get(key)
        if hit is not None:
            return hit
        rows = max(1, int(round(self.spec.height_m / texel_m)))
        cols = max(1, int(round(self.spec.width_m / texel_m)))
        small = cv2.resize(np.asarray(self.albedo), (cols, rows), interpolation=cv2.INTER_AREA)
        small = np.clip(small, ALBEDO_MIN, ALBEDO_MAX).astype(np.float32, copy=False)
        out = Die(spec=self.spec, albedo=small, texel_m=key)
        self._downsampled_cache[key] = out
        return out


# --------------------------------------------------------------------------------------------
# Procedural generation
# --------------------------------------------------------------------------------------------

_STREAM_LAYOUT, _STREAM_DETAIL, _STREAM_GRAIN = 1, 2, 3
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_METAL = 0.86  # albedo of bright top metal; assumption
_DIELECTRIC = 0.16  # albedo of the dark field between blocks; assumption


@dataclass
class _Block:
    # position in "texture micrometres": v down from the +y edge, u right from the -x edge
    v0: float
    u0: float
    v1: float
    u1: float
    kind: str = "logic"
    level: float = 0.5
    amp: float = 0.3
    label: str = ""


@dataclass
class _Gap:
    v0: float
    u0: float
    v1: float
    u1: float
    horizontal: bool  # True: channel runs along u (a horizontal strip in the image)


def _put_text(img, text, org, fs, ink, thick):
    """cv2.putText for float images (OpenCV >= 5 renders text into 8-bit images only).

    Renders an anti-aliased coverage mask and blends ``ink`` into ``img`` in place;
    ``org`` is the bottom-left corner of the text (x, y) in texels, as for cv2.putText.
    """
    (tw, th), base = cv2.getTextSize(text, _FONT, fs, thick)
    pad = thick + 2
    x0, y0 = org[0] - pad, org[1] - th - pad
    mask = np.zeros((th + base + 2 * pad, tw + 2 * pad), np.uint8)
    cv2.putText(mask, text, (pad, th + pad), _FONT, fs, 255, thick, cv2.LINE_AA)
    H, W = img.shape
    a0, b0 = max(0, y0), max(0, x0)
    a1, b1 = min(H, y0 + mask.shape[0]), min(W, x0 + mask.shape[1])
    if a1 <= a0 or b1 <= b0:
        return
    m = mask[a0 - y0 : a1 - y0, b0 - x0 : b1 - x0].astype(np.float32) * (1.0 / 255.0)
    roi = img[a0:a1, b0:b1]
    roi += m * (ink - roi)


_PAD_RING_UM = 330.0  # scribe + seal ring + pads + IO cells, from each die edge; assumption
_BLOCK_MIN_UM, _BLOCK_MAX_UM = 500.0, 3000.0
_LEVEL_MIN, _LEVEL_MAX, _LEVEL_CONTRAST = 0.16, 0.84, 0.22


def _ring_um(spec: DieSpec) -> float:
    """Width of the pad-ring frame (um); dies under 1.65 mm get a narrower plain frame."""
    return min(_PAD_RING_UM, 0.2e6 * min(spec.width_m, spec.height_m))


def _has_pad_ring(spec: DieSpec) -> bool:
    return _ring_um(spec) >= _PAD_RING_UM


def _guillotine(rng, rect, gaps_out, leaves_out, depth=0):
    v0, u0, v1, u1 = rect
    h, w = v1 - v0, u1 - u0
    g = rng.uniform(40.0, 130.0)
    can_v = h >= 2 * _BLOCK_MIN_UM + g  # split the rows (horizontal channel)
    can_u = w >= 2 * _BLOCK_MIN_UM + g
    must = max(h, w) > _BLOCK_MAX_UM
    if not (can_v or can_u) or (not must and rng.random() < 0.25 + 0.1 * depth):
        leaves_out.append(rect)
        return
    if can_u and can_v:
        split_u = rng.random() < (0.75 if w >= h else 0.25)
    else:
        split_u = can_u
    size = w if split_u else h
    cut = rng.uniform(_BLOCK_MIN_UM, size - _BLOCK_MIN_UM - g)
    if split_u:
        a, b = (v0, u0, v1, u0 + cut), (v0, u0 + cut + g, v1, u1)
        gaps_out.append(_Gap(v0, u0 + cut, v1, u0 + cut + g, horizontal=False))
    else:
        a, b = (v0, u0, v0 + cut, u1), (v0 + cut + g, u0, v1, u1)
        gaps_out.append(_Gap(v0 + cut, u0, v0 + cut + g, u1, horizontal=True))
    _guillotine(rng, a, gaps_out, leaves_out, depth + 1)
    _guillotine(rng, b, gaps_out, leaves_out, depth + 1)


def _adjacency(rects, tol=140.0):
    n = len(rects)
    nbrs: list[set[int]] = [set() for _ in range(n)]
    for a in range(n):
        av0, au0, av1, au1 = rects[a]
        for b in range(a + 1, n):
            bv0, bu0, bv1, bu1 = rects[b]
            ov_v = min(av1, bv1) - max(av0, bv0)
            ov_u = min(au1, bu1) - max(au0, bu0)
            gap_v = max(av0, bv0) - min(av1, bv1)
            gap_u = max(au0, bu0) - min(au1, bu1)
            if (ov_v > 0 and 0 <= gap_u <= tol) or (ov_u > 0 and 0 <= gap_v <= tol):
                nbrs[a].add(b)
                nbrs[b].add(a)
    return nbrs


def _four_colouring(rng, nbrs):
    """A proper 4-colouring of the (planar) block adjacency graph, or None."""
    for _attempt in range(50):
        colour = _four_colouring_attempt(rng, nbrs)
        if colour is not None:
            return colour
    return None


def _four_colouring_attempt(rng, nbrs):
    """One DSATUR backtracking search with random tie-breaks and a step budget, or None."""
    n = len(nbrs)
    colour: list = [None] * n
    tie = rng.random(n)
    budget = [200 + 50 * n]

    def solve():
        free = [k for k in range(n) if colour[k] is None]
        if not free:
            return True
        # DSATUR: most distinct neighbour colours first, then highest degree
        k = max(free, key=lambda q: (len({colour[m] for m in nbrs[q]} - {None}), len(nbrs[q]), tie[q]))
        for c in rng.permutation(4):
            budget[0] -= 1
            if budget[0] < 0:
                return False
            if all(colour[m] != c for m in nbrs[k]):
                colour[k] = int(c)
                if solve():
                    return True
                colour[k] = None
        return False

    return colour if solve() else None


def _assign_levels(rng, nbrs):
    """Levels in [_LEVEL_MIN, _LEVEL_MAX], adjacent blocks >= _LEVEL_CONTRAST apart.

    Start from a 4-colouring mapped to 4 evenly spaced levels (feasible because the
    floorplan adjacency graph is planar), then randomise: a few sweeps re-draw every block's
    level uniformly among the values compatible with its current neighbours.
    """
    n = len(nbrs)
    grid = np.round(np.linspace(_LEVEL_MIN, _LEVEL_MAX, 69), 6)
    colour = _four_colouring(rng, nbrs)
    if colour is None:  # not expected; fall back to a greedy best effort
        colour = [k % 4 for k in range(n)]
    base = np.linspace(_LEVEL_MIN, _LEVEL_MAX, 4)[rng.permutation(4)]
    level = [float(base[c]) for c in colour]
    for _sweep in range(6):
        for k in rng.permutation(n):
            ok = np.ones(grid.size, bool)
            for m in nbrs[k]:
                ok &= np.abs(grid - level[m]) >= _LEVEL_CONTRAST - 1e-9
            if ok.any():
                level[k] = float(rng.choice(grid[ok]))
    return level


_KINDS = ("logic", "sram", "analog", "fill", "mesh")
_KIND_P = (0.32, 0.28, 0.16, 0.10, 0.14)
_NAMES = {
    "logic": ("CPU", "DSP", "CTRL", "DMA", "USB", "ALU", "GPIO", "SPI"),
    "sram": ("SRAM", "ROM", "CACHE", "FIFO"),
    "analog": ("PLL", "ADC", "DAC", "LDO", "BGAP", "OSC"),
    "fill": ("FILL", "SPARE"),
    "mesh": ("PWR", "DECAP", "VDD"),
}


def _floorplan(spec: DieSpec):
    """Random floorplan in texture micrometres; depends on the seed and die size only."""
    rng = np.random.default_rng([spec.seed, _STREAM_LAYOUT])
    H, W = spec.height_m * 1e6, spec.width_m * 1e6
    ring = _ring_um(spec)
    core = (ring, ring, H - ring, W - ring)
    gaps: list[_Gap] = []
    rects: list[tuple[float, float, float, float]] = []
    _guillotine(rng, core, gaps, rects)
    nbrs = _adjacency(rects)
    levels = _assign_levels(rng, nbrs)
    blocks = []
    counters: dict[str, int] = {}
    for r, lev in zip(rects, levels):
        kind = str(rng.choice(_KINDS, p=_KIND_P))
        margin = min(lev - 0.07, 0.93 - lev)
        amp = float(min(rng.uniform(0.22, 0.4), 2.0 * margin))
        name = str(rng.choice(_NAMES[kind]))
        counters[name] = counters.get(name, -1) + 1
        blocks.append(_Block(*r, kind=kind, level=lev, amp=amp, label=f"{name}{counters[name]}"))
    return blocks, gaps, nbrs


class _Px:
    """Micrometre -> texel converter."""

    def __init__(self, texel_um: float):
        self.t = texel_um

    def __call__(self, um: float) -> int:
        return max(1, int(round(um / self.t)))

    def pos(self, um: float) -> int:
        return int(round(um / self.t))


# --- block interiors (each returns a float32 pattern in [0, 1]) ------------------------------


def _pat_logic(rng, h, w, px):
    rh = px(rng.uniform(7.5, 15.0))  # standard-cell row pitch
    nrows = -(-h // rh)
    avg_cell = max(1.5, rng.uniform(4.0, 12.0) / px.t)
    starts = rng.random((nrows, w), dtype=np.float32) < (1.0 / avg_cell)
    ids = np.cumsum(starts, axis=1)
    vals = rng.random((nrows, w + 1), dtype=np.float32)
    vals = (vals > 0.5).astype(np.float32) * 0.7 + vals * 0.3
    rows = np.take_along_axis(vals, ids, axis=1)
    img = np.repeat(rows, rh, axis=0)[:h]
    img[::rh] = 1.0  # power rails
    if rh >= 4:
        img[rh // 2 :: rh] *= 0.5  # well / diffusion boundary: another pixel-scale feature
    # sparse vertical M2 wires
    for _ in range(int(w * h * px.t * px.t / 2500.0)):
        c = int(rng.integers(0, w))
        r0 = int(rng.integers(0, h))
        r1 = min(h, r0 + px(rng.uniform(20, 200)))
        img[r0:r1, c : c + 1] = 0.95
    return img


def _pat_sram(rng, h, w, px):
    ch, cw = px(rng.choice([5.0, 7.5, 10.0])), px(rng.choice([5.0, 7.5, 10.0, 12.5]))
    tile = (rng.random((ch, cw)) > 0.5).astype(np.float32)
    tile[0, :] = 1.0  # bit line / word line metal
    tile = np.concatenate([tile, tile[:, ::-1]], axis=1)  # mirrored cell pairs, as in SRAM
    tile = np.concatenate([tile, tile[::-1]], axis=0)
    img = np.tile(tile, (-(-h // tile.shape[0]), -(-w // tile.shape[1])))[:h, :w].copy()

    # irregular banks separated by periphery (decoders / sense amplifiers)
    def cuts(n):
        out: list[tuple[int, int]] = []
        p = 0
        while True:
            p += px(rng.uniform(120.0, 450.0))
            if p >= n - px(60.0):
                return out
            out.append((p, px(rng.uniform(15.0, 45.0))))
            p += out[-1][1]

    for c, cwid in cuts(w):
        img[:, c : c + cwid] = _pat_logic(rng, h, min(cwid, w - c), px)[:, : min(cwid, w - c)]
    for r, rwid in cuts(h):
        img[r : r + rwid, :] = _pat_logic(rng, min(rwid, h - r), w, px)
    return img


def _pat_fill(rng, h, w, px):
    pitch = px(rng.uniform(5.0, 12.5))
    size = max(1, int(round(pitch * rng.uniform(0.4, 0.7))))
    ny, nx = -(-h // pitch), -(-w // pitch)
    keep = (rng.random((ny, nx)) > 0.15).astype(np.float32)
    cell = np.zeros((pitch, pitch), np.float32)
    cell[:size, :size] = 1.0
    img = np.kron(keep, cell)[:h, :w]
    img = 0.15 + 0.85 * img
    # a few larger fill shapes of a second metal layer
    for _ in range(int(w * h * px.t * px.t / 40000.0)):
        r, c = int(rng.integers(0, h)), int(rng.integers(0, w))
        s = px(rng.uniform(10.0, 30.0))
        img[r : r + s, c : c + s] = 0.6
    return np.ascontiguousarray(img)


def _pat_mesh(rng, h, w, px):
    img = 0.3 + 0.4 * _pat_fill(rng, h, w, px) * 0.5
    for horizontal in (True, False):
        n = h if horizontal else w
        p = int(rng.integers(0, px(20.0)))
        while p < n:
            wid = px(rng.uniform(2.5, 7.5))
            if horizontal:
                img[p : p + wid, :] = 1.0
            else:
                img[:, p : p + wid] = np.maximum(img[:, p : p + wid], 0.85)
            p += wid + px(rng.uniform(10.0, 30.0))
    return img


def _pat_analog(rng, h, w, px):
    img = np.full((h, w), 0.45, np.float32)
    area_mm2 = h * w * (px.t * 1e-3) ** 2
    for _ in range(int(60 * area_mm2) + 3):
        r, c = int(rng.integers(0, h)), int(rng.integers(0, w))
        hh, ww = px(rng.uniform(10.0, 220.0)), px(rng.uniform(10.0, 220.0))
        val = float(rng.random())
        thick = -1 if rng.random() < 0.7 else px(rng.uniform(3.0, 10.0))
        cv2.rectangle(img, (c, r), (c + ww, r + hh), val, thick)
    for _ in range(int(rng.integers(0, 3))):  # square spiral inductors
        size = px(rng.uniform(150.0, 400.0))
        r, c = int(rng.integers(0, max(1, h - size))), int(rng.integers(0, max(1, w - size)))
        tw, sp = px(rng.uniform(10.0, 20.0)), px(rng.uniform(8.0, 15.0))
        cv2.rectangle(img, (c, r), (c + size, r + size), 0.1, -1)
        pts, k, lo, hi = [], 0, 0, size
        while hi - lo > 2 * (tw + sp):
            pts += [(c + lo, r + lo + (k and tw + sp)), (c + hi, r + lo), (c + hi, r + hi), (c + lo, r + hi)]
            lo += tw + sp
            hi -= tw + sp
            k = 1
        if len(pts) > 1:
            cv2.polylines(img, [np.array(pts, np.int32)], False, 0.95, tw)
    if rng.random() < 0.7:  # MIM capacitor array
        rows, cols = int(rng.integers(3, 12)), int(rng.integers(3, 12))
        s, p = px(rng.uniform(15.0, 30.0)), px(rng.uniform(5.0, 10.0))
        r0, c0 = int(rng.integers(0, h)), int(rng.integers(0, w))
        for a in range(rows):
            for b in range(cols):
                rr, cc = r0 + a * (s + p), c0 + b * (s + p)
                img[rr : rr + s, cc : cc + s] = 0.8
    return img


_PATTERNS = {
    "logic": _pat_logic,
    "sram": _pat_sram,
    "analog": _pat_analog,
    "fill": _pat_fill,
    "mesh": _pat_mesh,
}


def _paint_block(img, blk: _Block, k: int, spec: DieSpec, px: _Px):
    rng = np.random.default_rng([spec.seed, _STREAM_DETAIL, k])
    r0, c0, r1, c1 = px.pos(blk.v0), px.pos(blk.u0), px.pos(blk.v1), px.pos(blk.u1)
    h, w = r1 - r0, c1 - c0
    if h < 1 or w < 1:
        return
    pat = _PATTERNS[blk.kind](rng, h, w, px)
    # sub-macros (0.1-0.5 mm) of another kind at a slightly different level
    for _ in range(int(rng.integers(0, 4)) if blk.kind in ("logic", "fill", "mesh") else 0):
        sh, sw = min(h, px(rng.uniform(100.0, 450.0))), min(w, px(rng.uniform(100.0, 450.0)))
        sr, sc = int(rng.integers(0, h - sh + 1)), int(rng.integers(0, w - sw + 1))
        sub = _PATTERNS[str(rng.choice(("sram", "analog")))](rng, sh, sw, px)
        pat[sr : sr + sh, sc : sc + sw] = 0.25 + 0.5 * sub
        edge = px(5.0)
        cv2.rectangle(pat, (sc, sr), (sc + sw - 1, sr + sh - 1), 1.0, edge)
    pat -= float(pat.mean())
    region = img[r0:r1, c0:c1]
    np.multiply(pat, blk.amp, out=region)
    region += blk.level
    # power straps across the block
    if rng.random() < 0.6:
        vertical = rng.random() < 0.5
        n = w if vertical else h
        p = px(rng.uniform(30.0, 150.0))
        while p < n:
            wid = px(rng.uniform(10.0, 30.0))
            val = min(ALBEDO_MAX, blk.level + 0.22)
            if vertical:
                region[:, p : p + wid] = val
            else:
                region[p : p + wid, :] = val
            p += wid + px(rng.uniform(120.0, 450.0))
    # block outline (keep-out ring)
    cv2.rectangle(region, (0, 0), (w - 1, h - 1), _DIELECTRIC, px(5.0))
    # label
    scale_h = px(rng.uniform(50.0, 130.0))  # cap height in texels
    thick = max(1, int(round(scale_h / 7)))
    fs = scale_h / 22.0
    (tw, th), _ = cv2.getTextSize(blk.label, _FONT, fs, thick)
    if tw < w - 2 * px(20.0) and th < h - 2 * px(20.0):
        tr = int(rng.integers(px(20.0) + th, h - px(20.0) + 1))
        tc = int(rng.integers(px(20.0), w - px(20.0) - tw + 1))
        ink = 0.08 if blk.level > 0.5 else 0.95
        _put_text(region, blk.label, (tc, tr), fs, ink, thick)


def _paint_channels(img, gaps, spec, px):
    rng = np.random.default_rng([spec.seed, _STREAM_DETAIL, 100000])
    for g in gaps:
        r0, c0, r1, c1 = px.pos(g.v0), px.pos(g.u0), px.pos(g.v1), px.pos(g.u1)
        n = (r1 - r0) if g.horizontal else (c1 - c0)
        length = (c1 - c0) if g.horizontal else (r1 - r0)
        p = px(rng.uniform(3.0, 12.0))
        while p < n - px(3.0):
            wid = min(px(rng.uniform(10.0, 30.0)), n - p - 1)
            if wid < 1:
                break
            # a bus wire made of a few segments with breaks (not every track is used)
            s = 0
            while s < length:
                seg = px(rng.uniform(200.0, 2500.0))
                if rng.random() < 0.8:
                    val = float(rng.uniform(0.7, 0.92))
                    if g.horizontal:
                        img[r0 + p : r0 + p + wid, c0 + s : c0 + s + seg] = val
                    else:
                        img[r0 + s : r0 + s + seg, c0 + p : c0 + p + wid] = val
                s += seg + px(rng.uniform(10.0, 80.0))
            p += wid + px(rng.uniform(5.0, 15.0))


def _paint_traces(img, spec, px, rng):
    H, W = img.shape
    ring = px.pos(_ring_um(spec))
    for _ in range(int(rng.integers(18, 30))):
        side = int(rng.integers(0, 4))
        t = px(rng.uniform(10.0, 30.0))
        if side in (0, 1):  # from the top / bottom IO ring, vertical first
            c = int(rng.integers(ring, W - ring))
            r = ring if side == 0 else H - ring
            pts = [(c, r)]
        else:
            r = int(rng.integers(ring, H - ring))
            c = ring if side == 2 else W - ring
            pts = [(c, r)]
        vertical = side in (0, 1)
        for _ in range(int(rng.integers(2, 5))):
            c, r = pts[-1]
            if vertical:
                r = int(np.clip(r + rng.integers(-px(1500.0), px(1500.0)), ring, H - ring))
            else:
                c = int(np.clip(c + rng.integers(-px(3000.0), px(3000.0)), ring, W - ring))
            pts.append((c, r))
            vertical = not vertical
        arr = np.array(pts, np.int32)
        cv2.polylines(img, [arr], False, float(rng.uniform(0.78, 0.92)), t)
        v = px(rng.uniform(8.0, 15.0))
        for c, r in pts:  # via stacks at the bends
            cv2.rectangle(img, (c - v, r - v), (c + v, r + v), 0.3, -1)
            cv2.rectangle(img, (c - v // 2, r - v // 2), (c + v // 2, r + v // 2), 0.95, -1)


def _paint_pad_ring(img, spec, px, rng):
    H, W = img.shape
    if not _has_pad_ring(spec):
        return
    ring = px.pos(_PAD_RING_UM)
    # IO cells band (logic-like), drawn per side
    io0, io1 = px(180.0), ring
    band = io1 - io0
    img[io0:io1, io0 : W - io0] = 0.42 + 0.3 * (_pat_logic(rng, band, W - 2 * io0, px) - 0.5)
    img[H - io1 : H - io0, io0 : W - io0] = 0.42 + 0.3 * (_pat_logic(rng, band, W - 2 * io0, px) - 0.5)
    side = np.rot90(_pat_logic(rng, band, H - 2 * io0, px))
    img[io0 : H - io0, io0:io1] = 0.42 + 0.3 * (side - 0.5)
    side = np.rot90(_pat_logic(rng, band, H - 2 * io0, px))
    img[io0 : H - io0, W - io1 : W - io0] = 0.42 + 0.3 * (side - 0.5)
    # outer frame: scribe remnant, seal ring with two thin dark lines, dark gap
    frame = [
        (0.0, 15.0, 0.12),
        (15.0, 45.0, 0.72),
        (22.0, 24.5, 0.3),
        (36.0, 38.5, 0.3),
        (45.0, 70.0, 0.2),
        (170.0, 180.0, 0.2),
    ]
    for a, b, val in frame:
        a, b = px.pos(a), px.pos(b)
        img[a:b, a : W - a] = val
        img[H - b : H - a, a : W - a] = val
        img[a : H - a, a:b] = val
        img[a : H - a, W - b : W - a] = val
    img[px.pos(70.0) : px.pos(170.0), px.pos(70.0) : W - px.pos(70.0)] = _DIELECTRIC
    img[H - px.pos(170.0) : H - px.pos(70.0), px.pos(70.0) : W - px.pos(70.0)] = _DIELECTRIC
    img[px.pos(70.0) : H - px.pos(70.0), px.pos(70.0) : px.pos(170.0)] = _DIELECTRIC
    img[px.pos(70.0) : H - px.pos(70.0), W - px.pos(170.0) : W - px.pos(70.0)] = _DIELECTRIC
    # bond pads: 100 um squares, per-side pitch, some missing, some double (power) pads
    p0, p1 = px.pos(70.0), px.pos(170.0)
    pad = p1 - p0
    inset = px(8.0)
    for s in range(4):
        length = W if s < 2 else H
        pitch = px(float(rng.choice([130.0, 150.0, 175.0])))
        pos = px.pos(_PAD_RING_UM + 40.0)
        while pos + pad < length - px.pos(_PAD_RING_UM + 40.0):
            double = rng.random() < 0.1
            along = pad * (2 if double else 1) + (pitch - pad if double else 0)
            if rng.random() > 0.08:
                tile = np.full((pad, along), 0.72, np.float32)
                tile[inset:-inset, inset:-inset] = 0.92
                if rng.random() < 0.7:  # probe mark
                    cy = int(rng.integers(inset, pad - inset))
                    cx = int(rng.integers(inset, along - inset))
                    ax = (px(rng.uniform(6.0, 14.0)), px(rng.uniform(4.0, 9.0)))
                    cv2.ellipse(tile, (cx, cy), ax, float(rng.uniform(0, 180)), 0, 360, 0.45, -1)
                # connection to the IO cell
                tw = px(rng.uniform(15.0, 30.0))
                a = pos + along // 2 - tw // 2
                if s == 0:
                    img[p0:p1, pos : pos + along] = tile
                    img[p1:io0, a : a + tw] = _METAL
                elif s == 1:
                    img[H - p1 : H - p0, pos : pos + along] = tile[::-1]
                    img[H - io0 : H - p1, a : a + tw] = _METAL
                elif s == 2:
                    img[pos : pos + along, p0:p1] = tile.T
                    img[a : a + tw, p1:io0] = _METAL
                else:
                    img[pos : pos + along, W - p1 : W - p0] = tile.T[:, ::-1]
                    img[a : a + tw, W - io0 : W - p1] = _METAL
            pos += along + (pitch - pad)


def _randint(rng, lo: int, hi: int) -> int:
    """Uniform integer in [lo, hi) or the midpoint when the range is empty (tiny dies)."""
    return int(rng.integers(lo, hi)) if hi > lo else (lo + hi) // 2


def _cross(img, r, c, px, rng):
    box, arm, t = px(rng.uniform(180.0, 260.0)), px(rng.uniform(60.0, 100.0)), px(12.0)
    cv2.rectangle(img, (c - box // 2, r - box // 2), (c + box // 2, r + box // 2), 0.08, -1)
    cv2.rectangle(img, (c - arm, r - t // 2), (c + arm, r + t // 2), 0.95, -1)
    cv2.rectangle(img, (c - t // 2, r - arm), (c + t // 2, r + arm), 0.95, -1)
    # vernier combs (5 um lines at 10 um pitch) below and right of the cross
    lw, lp = px(5.0), max(2, px(10.0))
    for k in range(-5, 6):
        y0 = r + arm + px(10.0)
        x = c + k * lp
        cv2.rectangle(img, (x, y0), (x + lw - 1, y0 + px(25.0 if k == 0 else 15.0)), 0.9, -1)
        x0 = c + arm + px(10.0)
        y = r + k * lp
        cv2.rectangle(img, (x0, y), (x0 + px(25.0 if k == 0 else 15.0), y + lw - 1), 0.9, -1)


def _paint_marks(img, spec, px, rng, blocks):
    H, W = img.shape
    ring = px.pos(_ring_um(spec))
    corner = ring // 2
    if _has_pad_ring(spec):
        # corner alignment crosses (3 corners) and the die name in the 4th corner region
        for r, c in ((corner, corner), (corner, W - corner), (H - corner, W - corner)):
            _cross(img, r, c, px, rng)
        text = f"HVS{spec.seed % 10000:04d}"
        # in the dark band between seal ring and IO cells of the -x/-y corner
        fs, thick = px(40.0) / 22.0, max(1, px(6.0))
        _put_text(img, text, (px(80.0), H - px(98.0)), fs, 0.9, thick)
    # crosses inside routing channels / blocks at a few random places
    for _ in range(int(rng.integers(3, 7))):
        r = _randint(rng, ring + px(200.0), H - ring - px(200.0))
        c = _randint(rng, ring + px(200.0), W - ring - px(200.0))
        _cross(img, r, c, px, rng)
    # a big chip title and a copyright line in random blocks
    if blocks:
        for text, h_um in (
            (f"HVSLAB-{chr(65 + spec.seed % 26)}{spec.seed % 97:02d}", 250.0),
            ("(C) 2015 ICRA DEFOCUS", 60.0),
        ):
            b = blocks[int(rng.integers(0, len(blocks)))]
            fs, thick = px(h_um) / 22.0, max(1, px(h_um / 7.0))
            (tw, th), _ = cv2.getTextSize(text, _FONT, fs, thick)
            r0, c0, r1, c1 = px.pos(b.v0), px.pos(b.u0), px.pos(b.v1), px.pos(b.u1)
            if tw < c1 - c0 and th < r1 - r0:
                r = int(rng.integers(r0 + th, r1 + 1))
                c = int(rng.integers(c0, c1 - tw + 1))
                ink = 0.06 if b.level > 0.5 else 0.94
                _put_text(img, text, (c, r), fs, ink, thick)


def _add_grain(img, spec, px):
    rng = np.random.default_rng([spec.seed, _STREAM_GRAIN])
    H, W = img.shape
    # band-limited grain at the 3-5 um scale
    noise = rng.standard_normal((H, W), dtype=np.float32)
    sigma = max(0.5, 1.5 / px.t)
    noise = cv2.GaussianBlur(noise, (0, 0), sigma)
    est = float(noise[::7, ::7].std()) or 1.0
    img += noise * (0.02 / est)
    # smooth, non-periodic mm-scale shading (uneven planarisation / illumination of the wafer)
    lo = rng.standard_normal((max(2, int(spec.height_m / 1e-3) + 2), max(2, int(spec.width_m / 1e-3) + 2))).astype(
        np.float32
    )
    shade = cv2.resize(lo, (W, H), interpolation=cv2.INTER_CUBIC)
    img += 0.03 * shade


def procedural_die(spec: DieSpec = DieSpec()) -> Die:
    """Deterministic procedural chip texture for ``spec`` (cached per spec; read-only array).

    The result depends only on ``spec`` (seed included): equal specs return the same cached
    :class:`Die` object (an LRU cache of the last 4 specs).  See the module docstring for
    the content; albedo values are in [ALBEDO_MIN, ALBEDO_MAX].
    """
    if not isinstance(spec, DieSpec):
        raise TypeError(f"spec must be a DieSpec, got {type(spec).__name__}")
    return _procedural_die_cached(spec)


@functools.lru_cache(maxsize=4)
def _procedural_die_cached(spec: DieSpec) -> Die:
    return _generate(spec)


def _generate(spec: DieSpec) -> Die:
    """Uncached generator behind :func:`procedural_die`."""
    rows, cols = spec.texture_shape
    px = _Px(spec.texel_m * 1e6)
    blocks, gaps, _ = _floorplan(spec)
    img = np.full((rows, cols), _DIELECTRIC, np.float32)
    for k, blk in enumerate(blocks):
        _paint_block(img, blk, k, spec, px)
    _paint_channels(img, gaps, spec, px)
    rng = np.random.default_rng([spec.seed, _STREAM_DETAIL, 200000])
    _paint_traces(img, spec, px, rng)
    _paint_pad_ring(img, spec, px, rng)
    _paint_marks(img, spec, px, rng, blocks)
    _add_grain(img, spec, px)
    # straps, labels, traces, marks and shading shifted the block means: restore each block's
    # assigned level so that adjacent blocks keep their >= 0.2 contrast
    for blk in blocks:
        region = img[px.pos(blk.v0) : px.pos(blk.v1), px.pos(blk.u0) : px.pos(blk.u1)]
        if region.size:
            region += blk.level - float(region.mean(dtype=np.float64))
    np.clip(img, ALBEDO_MIN, ALBEDO_MAX, out=img)
    img.flags.writeable = False
    return Die(spec=spec, albedo=img, texel_m=spec.texel_m)


# --------------------------------------------------------------------------------------------
# External textures
# --------------------------------------------------------------------------------------------


def die_from_image(path: str | Path, spec: DieSpec = DieSpec()) -> Die:
    """Load an external texture (PNG, PGM, JPEG, ... grey or colour) as a die albedo.

    The image is taken as the die's top face seen from above (first row = +y edge, first
    column = -x edge), converted to grey, linearly stretched so its min/max map to
    [ALBEDO_MIN, ALBEDO_MAX] (a constant image becomes mid-grey) and resampled to the spec's
    texel grid ``spec.texture_shape`` (area averaging when shrinking, cubic when enlarging;
    the aspect ratio is forced to the die's).

    Raises:
        ValueError: missing or unreadable file, or an image smaller than 64x64 pixels.
    """
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"die texture {str(p)!r}: no such file")
    try:
        data = np.frombuffer(p.read_bytes(), np.uint8)
    except OSError as exc:
        raise ValueError(f"die texture {str(p)!r}: cannot read ({exc})") from exc
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise ValueError(f"die texture {str(p)!r}: not a readable image")
    return die_from_grey(grey_image(img, f"die texture {str(p)!r}"), spec)


def grey_image(img: NDArray, name: str) -> NDArray:
    """A decoded image (``cv2.imdecode``'s BGR, BGRA or grey) as one grey channel; ValueError
    (one line, starting with ``name``) for another layout or one smaller than 64x64 pixels."""
    if img.ndim == 3:
        if img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY)
        elif img.shape[2] == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        else:
            img = img[:, :, 0]
    if img.ndim != 2:
        raise ValueError(f"{name}: unsupported image layout {img.shape}")
    if img.shape[0] < _MIN_IMAGE_PX or img.shape[1] < _MIN_IMAGE_PX:
        raise ValueError(
            f"{name}: {img.shape[1]}x{img.shape[0]} px is smaller than the minimum {_MIN_IMAGE_PX}x{_MIN_IMAGE_PX}"
        )
    return img


def die_from_grey(img: NDArray, spec: DieSpec = DieSpec()) -> Die:
    """A grey image (from :func:`grey_image`) stretched to [ALBEDO_MIN, ALBEDO_MAX] and resampled
    to the spec's texel grid, as :func:`die_from_image` describes."""
    g = img.astype(np.float32)
    if not np.all(np.isfinite(g)):
        g = np.nan_to_num(g, nan=0.0, posinf=0.0, neginf=0.0)
    lo, hi = float(g.min()), float(g.max())
    if hi > lo:
        g = ALBEDO_MIN + (ALBEDO_MAX - ALBEDO_MIN) * (g - lo) / (hi - lo)
    else:
        g = np.full_like(g, 0.5 * (ALBEDO_MIN + ALBEDO_MAX))
    rows, cols = spec.texture_shape
    interp = cv2.INTER_AREA if (cols < g.shape[1] and rows < g.shape[0]) else cv2.INTER_CUBIC
    g = cv2.resize(g, (cols, rows), interpolation=interp)
    g = np.clip(g, ALBEDO_MIN, ALBEDO_MAX).astype(np.float32, copy=False)
    return Die(spec=spec, albedo=g, texel_m=spec.texel_m)


# --------------------------------------------------------------------------------------------
# Mesh
# --------------------------------------------------------------------------------------------


def die_mesh(die: Die, max_texture_px: int = 2048):
    """Textured box mesh of the die (trimesh.Trimesh, vertices in metres, die frame D).

    The box spans ``x in [-W/2, W/2]``, ``y in [-H/2, H/2]``, ``z in [-thickness_m, 0]``: the
    origin is the top-face centre.  The top face (z = 0) carries the albedo texture (an RGB
    PIL image, area-downsized so its longer side is at most ``max_texture_px``) with UVs
    ``u = (x + W/2)/W``, ``v = (y + H/2)/H`` (OpenGL convention, v = 1 is the image's first
    row = the die's +y edge), i.e. not mirrored.  Sides and bottom map into a sub-texel of
    the image's first texel (the -x/+y corner, dark scribe for procedural dies).  Faces are
    not merged (24 vertices, 12 triangles) so every face keeps its own UVs.
    """
    import trimesh
    from PIL import Image

    if int(max_texture_px) < 1:
        raise ValueError("max_texture_px must be >= 1")
    a = np.asarray(die.albedo)
    rows, cols = a.shape
    scale = min(1.0, int(max_texture_px) / max(rows, cols))
    if scale < 1.0:
        size = (max(1, int(round(cols * scale))), max(1, int(round(rows * scale))))
        a = cv2.resize(a, size, interpolation=cv2.INTER_AREA)
    grey = np.clip(np.rint(a * 255.0), 0, 255).astype(np.uint8)
    image = Image.fromarray(np.ascontiguousarray(np.repeat(grey[:, :, None], 3, axis=2)), "RGB")
    th, tw = grey.shape

    W, H, T = die.spec.width_m, die.spec.height_m, die.spec.thickness_m
    x0, x1, y0, y1, z0, z1 = -W / 2, W / 2, -H / 2, H / 2, -T, 0.0
    # corner sub-texel for sides/bottom
    cu0, cu1 = 0.2 / tw, 0.8 / tw
    cv0, cv1 = 1.0 - 0.8 / th, 1.0 - 0.2 / th
    corner_uv = [(cu0, cv0), (cu1, cv0), (cu1, cv1), (cu0, cv1)]

    quads = [
        # (4 corners counter-clockwise seen from outside, uvs)
        (
            [(x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)],
            [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)],
        ),  # top, +z
        ([(x0, y0, z0), (x0, y1, z0), (x1, y1, z0), (x1, y0, z0)], corner_uv),  # bottom, -z
        ([(x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1)], corner_uv),  # -y
        ([(x1, y1, z0), (x0, y1, z0), (x0, y1, z1), (x1, y1, z1)], corner_uv),  # +y
        ([(x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1)], corner_uv),  # +x
        ([(x0, y1, z0), (x0, y0, z0), (x0, y0, z1), (x0, y1, z1)], corner_uv),  # -x
    ]
    vertices: list[tuple[float, float, float]] = []
    uvs: list[tuple[float, float]] = []
    faces: list[tuple[int, int, int]] = []
    for corners, quv in quads:
        b = len(vertices)
        vertices += corners
        uvs += quv
        faces += [(b, b + 1, b + 2), (b, b + 2, b + 3)]
    visual = trimesh.visual.TextureVisuals(uv=np.array(uvs, dtype=np.float64), image=image)
    return trimesh.Trimesh(
        vertices=np.array(vertices, dtype=np.float64),
        faces=np.array(faces, dtype=np.int64),
        visual=visual,
        process=False,
    )
