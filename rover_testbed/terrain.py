"""Heightfield terrain: seeded generators, user heightmaps, queries and mesh export.

A :class:`Heightmap` is a regular grid of heights (m) in the global frame: row ``i`` lies
at ``y = y0 + i * res`` and column ``j`` at ``x = x0 + j * res`` (rows run along y, as in
MuJoCo's heightfields). Between grid points the surface is MuJoCo's: two triangles per
cell, split along the cell's (i, j)-(i+1, j+1) diagonal.

Presets live in ``terrains/<name>.toml``: a ``generator`` name, the map ``size_m`` and
``resolution_m``, and the generator's parameters. Generators draw from a
``numpy.random.Generator`` seeded by the scenario's ``world_seed``.
"""

from __future__ import annotations

import math
import tomllib
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError, is_finite_number, not_a_file, short_repr
from .paths import data_dir



@dataclass
class Heightmap:
    """Terrain heights (R, C) in m with grid origin ``(x0, y0)`` and spacing ``res`` (m)."""

    heights: np.ndarray
    origin: tuple[float, float]
    resolution: float

    @property
    def shape(self) -> tuple[int, int]:
        return self.heights.shape

    @property
    def size(self) -> tuple[float, float]:
        """Metric extent ``(sx, sy)`` in m."""
        r, c = self.heights.shape
        return ((c - 1) * self.resolution, (r - 1) * self.resolution)

    @property
    def center(self) -> np.ndarray:
        return np.asarray(self.origin) + 0.5 * np.asarray(self.size)

    def contains(self, xy, margin: float = 0.0) -> np.ndarray:
        """Whether x-y point(s) lie inside the map with ``margin`` m to spare."""
        xy = np.atleast_2d(xy)
        lo = np.asarray(self.origin) + margin
        hi = np.asarray(self.origin) + np.asarray(self.size) - margin
        return np.all((xy >= lo) & (xy <= hi), axis=1)

    def height_at(self, x, y) -> np.ndarray:
        """Terrain height (m) at global x, y (arrays broadcast); clamps at the edge. On the
        surface MuJoCo collides with: each grid cell is two triangles split along its
        (i, j)-(i+1, j+1) diagonal, the triangles of :meth:`to_trimesh` too, so occlusion,
        landmark placement, the ground checks and the exported mesh all see the physics'
        ground (bilinear interpolation differed from it by up to 9 mm on ``rough``)."""
        H = self.heights
        u = (np.asarray(x, dtype=float) - self.origin[0]) / self.resolution
        v = (np.asarray(y, dtype=float) - self.origin[1]) / self.resolution
        u = np.clip(u, 0.0, H.shape[1] - 1.000001)
        v = np.clip(v, 0.0, H.shape[0] - 1.000001)
        j = u.astype(np.intp)
        i = v.astype(np.intp)
        fu, fv = u - j, v - i
        h00, h01 = H[i, j], H[i, j + 1]
        h10, h11 = H[i + 1, j], H[i + 1, j + 1]
        # fu >= fv: triangle (i, j), (i, j+1), (i+1, j+1); else (i, j), (i+1, j+1), (i+1, j)
        return np.where(fu >= fv, h00 + fu * (h01 - h00) + fv * (h11 - h01),
                        h00 + fv * (h10 - h00) + fu * (h11 - h10))

    def slope_deg(self) -> np.ndarray:
        """Local slope angle (deg) at each grid point."""
        gy, gx = np.gradient(self.heights, self.resolution)
        return np.degrees(np.arctan(np.hypot(gx, gy)))

    def line_of_sight(self, eye, targets, end_clearance: float = 0.3) -> np.ndarray:
        """Whether each target (M, 3) is visible from ``eye`` (3,) over the terrain.

        Samples every segment at half the grid spacing against the surface of
        :meth:`height_at`; the last ``end_clearance`` m before a target are not tested (the
        target sits on the ground). Agrees with ``mujoco.mj_ray`` on the heightfield
        (tests/test_sensors.py) at about a tenth of its cost.
        """
        targets = np.atleast_2d(targets)
        if len(targets) == 0:
            return np.zeros(0, dtype=bool)
        seg = targets - eye
        length = np.linalg.norm(seg, axis=1)
        step = 0.5 * self.resolution
        n = max(2, int(np.ceil(length.max() / step)))
        s = np.linspace(0.0, 1.0, n)[None, :]  # (1, n)
        usable = np.maximum(length - end_clearance, 0.0) / np.maximum(length, 1e-9)  # none behind the eye
        seen = np.empty(len(targets), dtype=bool)
        chunk = max(1, LOS_SAMPLES // n)  # targets at a time: memory bounded for long ranges
        for a in range(0, len(targets), chunk):
            frac = s * usable[a : a + chunk, None]  # (m, n) fractions of each segment that are tested
            pts = eye[None, None, :] + frac[..., None] * seg[a : a + chunk, None, :]
            ground = self.height_at(pts[..., 0], pts[..., 1])
            seen[a : a + chunk] = np.all(pts[..., 2] > ground, axis=1)
        return seen

    def decimation_error(self, step: int, percentile: float = 100.0) -> float:
        """Height difference (m) between this surface and the one through every
        ``step``-th grid point (what ``to_trimesh(step)`` draws), at the grid points: the
        largest, or the given percentile of them; inf for a step that leaves fewer than 2
        points on an axis (no surface)."""
        if step <= 1:
            return 0.0
        if min(self.heights.shape) <= step:
            return float("inf")
        coarse = Heightmap(self.heights[::step, ::step], self.origin, self.resolution * step)
        r, c = coarse.heights.shape
        H = self.heights[: (r - 1) * step + 1, : (c - 1) * step + 1]  # the part the coarse grid covers
        y, x = np.mgrid[0 : H.shape[0], 0 : H.shape[1]] * self.resolution
        return float(np.percentile(np.abs(coarse.height_at(x + self.origin[0], y + self.origin[1]) - H), percentile))

    def to_trimesh(self, step: int = 1):
        """The surface as a ``trimesh.Trimesh`` (every ``step``-th grid point)."""
        import trimesh

        H = self.heights[::step, ::step]
        r, c = H.shape
        xs = self.origin[0] + np.arange(c) * self.resolution * step
        ys = self.origin[1] + np.arange(r) * self.resolution * step
        X, Y = np.meshgrid(xs, ys)
        vertices = np.column_stack([X.ravel(), Y.ravel(), H.ravel()])
        idx = np.arange(r * c).reshape(r, c)
        a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
        d, e = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
        faces = np.concatenate([np.column_stack([a, b, e]), np.column_stack([a, e, d])])
        return trimesh.Trimesh(vertices=vertices, faces=faces, process=False)


# -- generators ------------------------------------------------------------------------

def _grid(size, res):
    nx = int(round(size[0] / res)) + 1
    ny = int(round(size[1] / res)) + 1
    x = np.arange(nx) * res
    y = np.arange(ny) * res
    return np.meshgrid(x - x.mean(), y - y.mean())


def _spectral(rng, shape, res, beta, cutoff_m):
    """Isotropic fractal noise: power spectrum ~ k^-beta, wavelengths below ``cutoff_m``
    removed; zero mean, unit standard deviation."""
    ky = np.fft.fftfreq(shape[0], d=res)
    kx = np.fft.rfftfreq(shape[1], d=res)
    k = np.hypot(ky[:, None], kx[None, :])
    k[0, 0] = np.inf
    amp = k ** (-beta / 2.0)
    amp[k > 1.0 / cutoff_m] = 0.0
    spec = amp * (rng.standard_normal(amp.shape) + 1j * rng.standard_normal(amp.shape))
    z = np.fft.irfft2(spec, s=shape)
    z -= z.mean()
    return z / (z.std() + 1e-300)


def _scale_to_slope(z, res, slope_deg, percentile=99.5):
    gy, gx = np.gradient(z, res)
    s = np.percentile(np.hypot(gx, gy), percentile)
    return z * (math.tan(math.radians(slope_deg)) / max(s, 1e-12))


def _add_rocks(rng, Z, res, count, radius_range, height_ratio):
    """Hemi-ellipsoid rocks at uniform positions; returns their (x, y) grid indices."""
    r_lo, r_hi = radius_range
    for _ in range(int(count)):
        i, j = rng.integers(0, Z.shape[0]), rng.integers(0, Z.shape[1])
        rad = rng.uniform(r_lo, r_hi)
        hgt = rad * height_ratio * rng.uniform(0.6, 1.0)
        n = int(np.ceil(rad / res))
        i0, i1, j0, j1 = max(i - n, 0), min(i + n + 1, Z.shape[0]), max(j - n, 0), min(j + n + 1, Z.shape[1])
        yy, xx = np.mgrid[i0:i1, j0:j1]
        rr = np.hypot(yy - i, xx - j) * res / rad
        Z[i0:i1, j0:j1] += hgt * np.sqrt(np.clip(1.0 - rr**2, 0.0, None))


def gen_flat(rng, size, res):
    X, _ = _grid(size, res)
    return np.zeros_like(X)


def gen_slope(rng, size, res, slope_deg=10.0, direction_deg=0.0):
    """A constant incline rising by ``slope_deg`` towards ``direction_deg`` (0 = +x)."""
    X, Y = _grid(size, res)
    a = math.radians(direction_deg)
    return math.tan(math.radians(slope_deg)) * (X * math.cos(a) + Y * math.sin(a))


def gen_gentle(rng, size, res, amplitude_m=0.4, min_wavelength_m=15.0, beta=4.0):
    """Smooth undulations (the paper's gentle terrain): RMS height ``amplitude_m``."""
    X, _ = _grid(size, res)
    return amplitude_m * _spectral(rng, X.shape, res, beta, min_wavelength_m)


def gen_fractal(rng, size, res, max_slope_deg=20.0, beta=3.0, min_wavelength_m=2.0,
                rocks_per_100m2=0.5, rock_radius_m=(0.15, 0.45), rock_height_ratio=0.6):
    """Fractal relief scaled so the 99.5th percentile slope is ``max_slope_deg``, plus rocks."""
    X, _ = _grid(size, res)
    Z = _scale_to_slope(_spectral(rng, X.shape, res, beta, min_wavelength_m), res, max_slope_deg)
    _add_rocks(rng, Z, res, rocks_per_100m2 * size[0] * size[1] / 100.0, rock_radius_m, rock_height_ratio)
    return Z


def gen_craters(rng, size, res, craters_per_1000m2=1.5, radius_m=(1.5, 7.0), radius_exponent=2.0,
                depth_ratio=0.12, rim_ratio=0.04, base_slope_deg=6.0, rocks_per_100m2=0.3,
                rock_radius_m=(0.15, 0.4), rock_height_ratio=0.6):
    """Craters with raised rims at Poisson-process positions (power-law radii), plus rocks."""
    X, Y = _grid(size, res)
    Z = _scale_to_slope(_spectral(rng, X.shape, res, 3.0, 4.0), res, base_slope_deg)
    area = size[0] * size[1]
    n = rng.poisson(craters_per_1000m2 * area / 1000.0)
    r_lo, r_hi = radius_m
    u = rng.uniform(size=n)  # truncated power law N(>R) ~ R^-exponent
    a = -radius_exponent
    radii = (r_lo**a + u * (r_hi**a - r_lo**a)) ** (1.0 / a)
    cx = rng.uniform(X.min(), X.max(), n)
    cy = rng.uniform(Y.min(), Y.max(), n)
    for R, x0, y0 in zip(radii, cx, cy):
        ext = 3.0 * R
        j0 = max(int((x0 - ext - X[0, 0]) / res), 0)
        j1 = min(int((x0 + ext - X[0, 0]) / res) + 1, X.shape[1])
        i0 = max(int((y0 - ext - Y[0, 0]) / res), 0)
        i1 = min(int((y0 + ext - Y[0, 0]) / res) + 1, X.shape[0])
        if j1 <= j0 or i1 <= i0:
            continue
        r = np.hypot(X[i0:i1, j0:j1] - x0, Y[i0:i1, j0:j1] - y0) / R
        depth, rim = depth_ratio * R, rim_ratio * R
        inside = depth * (r**2 - 1.0) + rim
        outside = rim * np.clip(r, 1.0, None) ** -3
        Z[i0:i1, j0:j1] += np.where(r < 1.0, inside, outside)
    _add_rocks(rng, Z, res, rocks_per_100m2 * area / 100.0, rock_radius_m, rock_height_ratio)
    return Z


GENERATORS = {"flat": gen_flat, "slope": gen_slope, "gentle": gen_gentle,
              "fractal": gen_fractal, "craters": gen_craters}


# -- presets and files -------------------------------------------------------------------

def terrain_presets() -> dict[str, Path]:
    return {p.stem: p for p in sorted(data_dir("terrains").glob("*.toml"))}


# What each preset key and generator parameter may be: (kind, lo, hi). "num": a number in
# [lo, hi]; "pair": [a, b] with lo <= a <= b <= hi (a range of sizes); "size": [sx, sy],
# each in [lo, hi]. Beyond these the generators overflow, divide by zero or make terrain
# no rover could drive (slopes are capped at 60 deg).
PARAM_RANGES = {
    "size_m": ("size", 1.0, 1e4), "resolution_m": ("num", 0.01, 100.0),
    "slope_deg": ("num", -60.0, 60.0), "direction_deg": ("num", -360.0, 360.0),
    "amplitude_m": ("num", 0.0, 100.0), "min_wavelength_m": ("num", 1e-3, 1e4), "beta": ("num", 0.0, 10.0),
    "max_slope_deg": ("num", 0.0, 60.0), "base_slope_deg": ("num", 0.0, 60.0),
    "rocks_per_100m2": ("num", 0.0, 100.0), "rock_radius_m": ("pair", 1e-3, 10.0),
    "rock_height_ratio": ("num", 0.0, 10.0), "craters_per_1000m2": ("num", 0.0, 100.0),
    "radius_m": ("pair", 1e-2, 1e3), "radius_exponent": ("num", 1e-3, 10.0),
    "depth_ratio": ("num", 0.0, 10.0), "rim_ratio": ("num", 0.0, 10.0),
}
GRID_KEYS = ("size_m", "resolution_m")  # what every preset has, beside its generator's parameters
LOS_SAMPLES = 1_000_000  # line-of-sight points tested at a time (24 MB of coordinates)
MAX_CELLS = 4_000_000  # 2000 x 2000 cells (2001 x 2001 heights): the largest heightfield we build
MAX_HEIGHT_M = 1e4  # no terrain is higher or deeper than this (m); beyond it, a unit mistake


def _parameters(generator: str) -> tuple[str, ...]:
    gen = GENERATORS[generator]
    return gen.__code__.co_varnames[3: gen.__code__.co_argcount]


def check_param(where: str, value, kind: str, lo: float, hi: float) -> None:
    if kind == "num":
        if not (is_finite_number(value) and lo <= value <= hi):
            raise InputError(f"{where}: expected a number within {lo:g} to {hi:g}, got {short_repr(value)}")
        return
    if not (isinstance(value, (list, tuple)) and len(value) == 2 and all(is_finite_number(v) for v in value)
            and all(lo <= v <= hi for v in value) and (kind == "size" or value[0] <= value[1])):
        shape = "[sx, sy]" if kind == "size" else "[smallest, largest]"
        raise InputError(f"{where}: expected {shape} with values within {lo:g} to {hi:g}, got {short_repr(value)}")


def load_preset_spec(name: str) -> dict:
    """The preset's TOML table, checked: a known generator, its parameters only, each in
    range (:data:`PARAM_RANGES`)."""
    presets = terrain_presets()
    if name not in presets:
        raise InputError(f"terrain preset '{name}' is unknown; use one of {', '.join(presets)} or set terrain.heightmap")
    path = presets[name]
    try:
        spec = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not valid TOML ({exc})") from None
    except RecursionError:
        raise InputError(f"{path}: not a terrain preset (nested too deeply to read)") from None
    generator = spec.get("generator")
    if generator not in GENERATORS:
        raise InputError(f"{path}: generator {generator!r} is unknown; use one of {', '.join(GENERATORS)}")
    for key in GRID_KEYS:
        if key not in spec:
            raise InputError(f"{path}: missing '{key}'")
    known = set(_parameters(generator)) | {"generator", "description", *GRID_KEYS}
    for key, value in spec.items():
        if key not in known:
            raise InputError(f"{path}: '{key}' is not a setting of the '{generator}' generator; "
                             f"known ones are {', '.join(sorted(known))}")
        if key in PARAM_RANGES:
            check_param(f"{path}: {key}", value, *PARAM_RANGES[key])
    return spec


def params_for(preset: str, params: dict) -> dict:
    """``params`` (a scenario's ``terrain.params``) without the parameters of other
    generators that preset ``preset`` does not take; the grid's size and resolution, its
    own parameters and unknown keys (typos, which :func:`generate` reports) stay."""
    taken = set(GRID_KEYS) | set(_parameters(load_preset_spec(preset)["generator"]))
    others = {p for name in GENERATORS for p in _parameters(name)} - taken
    return {k: v for k, v in params.items() if k not in others}


def generate(preset: str, world_seed: int, center, params: dict | None = None) -> Heightmap:
    """Heightmap of preset ``preset`` centred on x-y ``center``, seeded by ``world_seed``.
    ``params`` override the preset's values (the scenario's ``terrain.params``)."""
    spec = load_preset_spec(preset)
    kwargs = {k: v for k, v in spec.items() if k not in ("generator", "description", *GRID_KEYS)}
    for key, value in (params or {}).items():
        if key not in GRID_KEYS and key not in _parameters(spec["generator"]):
            raise InputError(f"terrain.params.{key}: not a parameter of the '{spec['generator']}' generator")
        if key in PARAM_RANGES:
            check_param(f"terrain.params.{key}", value, *PARAM_RANGES[key])
        (spec if key in GRID_KEYS else kwargs)[key] = value
    gen = GENERATORS[spec["generator"]]
    size = tuple(float(v) for v in spec["size_m"])
    res = float(spec["resolution_m"])
    cells = (size[0] / res) * (size[1] / res)
    if not (size[0] >= 2 * res and size[1] >= 2 * res and cells <= MAX_CELLS):
        raise InputError(f"terrain '{preset}': size_m {list(size)} at resolution_m {res} gives {cells:.0f} cells; "
                         f"it needs at least 2 x 2 and at most {MAX_CELLS}")
    rng = np.random.default_rng([world_seed, 0x7E44A1])
    Z = gen(rng, size, res, **kwargs)
    origin = (float(center[0]) - size[0] / 2.0, float(center[1]) - size[1] / 2.0)
    return Heightmap(np.ascontiguousarray(Z, dtype=float), origin, res)


def heightmap_digest(heightmap: str) -> str | None:
    """SHA-256 of a scenario's heightmap file (``terrain.heightmap``), or None for a preset's
    terrain (or a file that cannot be read: loading it says so). A scenario's text holds
    the file's path only; Runs and stress plans hold this too, so that an edited file is
    told apart."""
    import hashlib

    if not heightmap:
        return None
    try:
        return hashlib.sha256(Path(heightmap).read_bytes()).hexdigest()
    except OSError:
        return None


def _check_cells(where: str, shape) -> None:
    """Refuse a heightmap of more than :data:`MAX_CELLS` cells (``shape``: its heights'
    rows and columns), or of another shape than a grid of at least 2 x 2, before it is read."""
    if len(shape) != 2 or min(shape) < 2:
        raise InputError(f"{where}: expected a 2-D grid of at least 2 x 2 heights, got shape {tuple(shape)}")
    if (shape[0] - 1) * (shape[1] - 1) > MAX_CELLS:
        raise InputError(f"{where}: {shape[1]} x {shape[0]} heights is more than the {MAX_CELLS} cells a terrain "
                         "may have; crop or downsample it")


def load_heightmap(path, center, resolution_m=0.25, size_m=(), height_range_m=()) -> Heightmap:
    """A user heightmap: ``.npy`` of heights in m (rows along y) at ``resolution_m``, or a
    16-bit greyscale ``.png`` (8-bit: 256 levels) with its metric ``size_m = [sx, sy]`` and ``height_range_m = [lo, hi]``
    (PNG row 0 is the map's far y edge, so rows are flipped)."""
    path = Path(path)
    where = f"terrain.heightmap '{path}'"
    if path.is_dir():
        raise InputError(f"{where}: is a folder, not a heightmap file")
    if not path.is_file():
        raise InputError(f"{where}: {not_a_file(path) or 'no such file'}")
    if path.suffix.lower() == ".npy":
        with open(path, "rb") as fh:
            if fh.read(6) != b"\x93NUMPY":  # numpy would try it as a pickle, and say so
                raise InputError(f"{where}: not a .npy file (no NumPy header); save the heights with numpy.save")
            try:  # the shape, before the heights are read
                fh.seek(0)
                major, _ = np.lib.format.read_magic(fh)
                read_header = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
                shape, _, dtype = read_header(fh)
            except ValueError:
                shape, dtype = None, None  # np.load below says what is wrong
        if shape is not None and not dtype.hasobject:  # Python objects: np.load below says so first
            _check_cells(where, shape)
        try:
            Z = np.load(path, allow_pickle=False)
        except ValueError as exc:
            if "pickle" in str(exc):  # an array of Python objects
                raise InputError(f"{where}: holds Python objects, not numbers; save a 2-D float array") from None
            raise InputError(f"{where}: not a readable .npy array ({exc})") from None
        except (OSError, EOFError) as exc:
            raise InputError(f"{where}: not a readable .npy array ({exc})") from None
        if Z.ndim != 2 or min(Z.shape) < 2 or Z.dtype.kind not in "fiu":
            raise InputError(f"{where}: expected a 2-D numeric array of heights in m, got shape {Z.shape} dtype {Z.dtype}")
        Z = Z.astype(float)
        res = float(resolution_m)
    elif path.suffix.lower() == ".png":
        from PIL import Image, UnidentifiedImageError

        if len(size_m) != 2 or len(height_range_m) != 2:
            raise InputError(f"{where}: a PNG heightmap needs terrain.size_m = [sx, sy] and terrain.height_range_m = [lo, hi]")
        try:
            with warnings.catch_warnings():  # Pillow's warning of a large image: _check_cells refuses it
                warnings.simplefilter("ignore", Image.DecompressionBombWarning)
                with Image.open(path) as im:
                    if im.mode not in ("I;16", "I;16B", "I", "L"):
                        raise InputError(f"{where}: PNG mode {im.mode}; use a 16-bit (or 8-bit) greyscale PNG")
                    _check_cells(where, im.size[::-1])
                    raw = np.array(im)
        except Image.DecompressionBombError:  # its header declares far more pixels than a terrain may have
            raise InputError(f"{where}: the image is larger than the {MAX_CELLS} cells a terrain may have; crop or "
                             "downsample it") from None
        except (UnidentifiedImageError, OSError, SyntaxError) as exc:
            raise InputError(f"{where}: not a readable PNG ({exc})") from None
        full = 255.0 if raw.dtype == np.uint8 else 65535.0
        lo, hi = float(height_range_m[0]), float(height_range_m[1])
        Z = lo + (hi - lo) * raw[::-1].astype(float) / full
        if Z.ndim != 2 or min(Z.shape) < 2:
            raise InputError(f"{where}: expected a 2-D image of at least 2 x 2 pixels")
        res_x = float(size_m[0]) / (Z.shape[1] - 1)
        res_y = float(size_m[1]) / (Z.shape[0] - 1)
        if not (res_x > 0 and abs(res_x - res_y) < 1e-6 * res_x):
            nx, ny = Z.shape[1] - 1, Z.shape[0] - 1
            raise InputError(f"{where}: size_m {list(size_m)} gives unequal x and y spacing for a {Z.shape[1]} x "
                             f"{Z.shape[0]} image ({res_x:.6g} m and {res_y:.6g} m: size_m spans the first pixel's "
                             f"centre to the last's, (pixels - 1) x spacing); for square cells of d m use "
                             f"size_m = [{nx} d, {ny} d]")
        res = res_x
    else:
        raise InputError(f"{where}: unknown heightmap format '{path.suffix}'; use .npy (metres) or a 16-bit (or 8-bit) greyscale .png")
    _, lo, hi = PARAM_RANGES["resolution_m"]
    if not lo <= res <= hi:
        raise InputError(f"{where}: its grid spacing is {res:.3g} m; it must be within {lo:g} to {hi:g} m "
                         f"({'set by terrain.size_m and the image size' if path.suffix.lower() == '.png' else 'terrain.resolution_m'})")
    if not np.all(np.isfinite(Z)):
        raise InputError(f"{where}: holds non-finite heights")
    if np.max(np.abs(Z)) > MAX_HEIGHT_M:
        raise InputError(f"{where}: holds heights beyond +-{MAX_HEIGHT_M:g} m (largest {np.max(np.abs(Z)):.3g}); "
                         "are they in metres?")
    size = ((Z.shape[1] - 1) * res, (Z.shape[0] - 1) * res)
    origin = (float(center[0]) - size[0] / 2.0, float(center[1]) - size[1] / 2.0)
    return Heightmap(np.ascontiguousarray(Z), origin, res)


def place_landmarks(hm: Heightmap, rng, count: int, region_lo, region_hi, height_m: float) -> np.ndarray:
    """``count`` landmarks uniform in the x-y box [region_lo, region_hi] (clipped to the map),
    ``height_m`` above the local ground. Returns (count, 3) positions in G (m)."""
    lo = np.maximum(region_lo, np.asarray(hm.origin) + 1.0)
    hi = np.minimum(region_hi, np.asarray(hm.origin) + np.asarray(hm.size) - 1.0)
    xy = rng.uniform(lo, hi, size=(count, 2))
    z = hm.height_at(xy[:, 0], xy[:, 1]) + height_m
    return np.column_stack([xy, z])


def rock_meshes(landmarks: np.ndarray, rng, height_m: float):
    """Rock meshes (trimesh icospheres, randomly squashed and jittered) whose tops are at the
    landmarks; one ``trimesh.Trimesh`` for all of them."""
    import trimesh

    rocks = []
    for p in landmarks:
        rock = trimesh.creation.icosphere(subdivisions=1, radius=1.0)
        rock.vertices *= rng.uniform(0.6, 1.0, size=3) * max(height_m, 0.05)
        rock.vertices += rng.normal(0.0, 0.08 * max(height_m, 0.05), size=rock.vertices.shape)
        rock.vertices += p - np.array([0.0, 0.0, rock.vertices[:, 2].max()])
        rocks.append(rock)
    return trimesh.util.concatenate(rocks) if rocks else trimesh.Trimesh()


# glTF's frame is +Y up (glTF 2.0 spec, "Coordinate System and Units"); ours is +Z up:
# (x, y, z) -> (x, z, -y), a rotation, so the triangles keep their winding
Z_UP_TO_GLTF = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def export_terrain(hm: Heightmap, out) -> Path:
    """Write the terrain to ``out``: .obj (text) or .ply (binary, double coordinates): the
    mesh in the world frame, z up, m; .glb: the same mesh in glTF's frame, y up (world
    (x, y, z) is glTF (x, z, -y)), its vertices relative to the grid's origin and that
    origin in the node's transform (glTF vertices are float32); .npy: the heights (m),
    rows along y."""
    from .atomic import atomic_path

    out = Path(out)
    ext = out.suffix.lower()
    if ext not in (".obj", ".ply", ".glb", ".npy"):
        raise InputError(f"--out: unknown format '{out.suffix}'; use .obj, .ply, .glb or .npy")
    with atomic_path(out) as tmp:
        if ext == ".npy":
            with open(tmp, "wb") as fh:
                np.save(fh, hm.heights)
        elif ext == ".ply":
            _write_ply_double(tmp, hm.to_trimesh())
        elif ext == ".glb":
            # glTF stores POSITION as float32 (1 m steps at 1e7 m): the vertices relative to
            # the grid's origin, the origin in the node's transform (JSON doubles)
            import trimesh

            mesh = hm.to_trimesh()
            offset = np.array([*hm.origin, 0.0])
            mesh.apply_translation(-offset)
            mesh.apply_transform(Z_UP_TO_GLTF)
            node = np.eye(4)
            node[:3, 3] = Z_UP_TO_GLTF[:3, :3] @ offset
            scene = trimesh.Scene()
            scene.add_geometry(mesh, transform=node)
            scene.export(str(tmp), file_type="glb")
        else:
            hm.to_trimesh().export(str(tmp), file_type="obj")
    return out


def _write_ply_double(path, mesh) -> None:
    """Binary PLY with double vertex coordinates (trimesh writes float32, which drops the
    0.25 m grid at coordinates past 2e6 m)."""
    v = np.ascontiguousarray(mesh.vertices, dtype="<f8")
    f = np.empty(len(mesh.faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    f["n"], f["i"] = 3, mesh.faces
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(v)}\nproperty double x\n"
            f"property double y\nproperty double z\nelement face {len(f)}\n"
            "property list uchar int vertex_indices\nend_header\n")
    with open(path, "wb") as fh:
        fh.write(head.encode("ascii"))
        fh.write(v.tobytes())
        fh.write(f.tobytes())
