"""Base-surface superposition: a fixed detail field added along the normal (SPEC 1.5).

A smooth interpolating surface ``S(u, v)`` cannot show local detail (ridges,
vessels, grooves). The base surface is a scalar displacement field ``b(u, v)``
(data units, e.g. mm, positive = along the surface normal ``S_u x S_v``),
fitted once from a prior measurement and kept fixed while the smooth surface
follows the frames::

    X(u, v) = S(u, v) + b(u, v) n(u, v),      n = (S_u x S_v) / |S_u x S_v|

The field is stored on its own ``(h, w)`` grid, ``heights[a, b]`` at
``u = a/(h-1)``, ``v = b/(w-1)``, and resampled smoothly to any evaluation grid
by an interpolating bicubic spline (``scipy.interpolate.RectBivariateSpline``,
``kx = ky = 3``, ``s = 0``: it passes through the grid values, is C2, and its
FITPACK end conditions keep the slope at the borders; a grid axis with fewer
than 4 values uses degree ``size - 1`` there).

Sources:

* :class:`BaseSurface` directly from an array;
* :meth:`BaseSurface.from_points_file`: CSV or NPY, either scattered points
  ``u, v, h`` (CSV with a header naming the columns ``u,v,h``; NPY of shape
  (K, 3)) or a regular grid (CSV of numbers without header, one grid row per
  line; NPY of any other 2-D shape);
* :meth:`BaseSurface.from_height_image`: a grey PNG (8 or 16 bit), scaled to
  ``scale`` data units;
* :func:`generated_prior`: a deterministic vessel-like ridge plus fine relief
  sized for the built-in sample (a ~6 mm x 6 mm patch).
"""

from __future__ import annotations

import csv
import functools
import io
import warnings
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.interpolate import RectBivariateSpline
from scipy.spatial import cKDTree

from tissue.errors import DataError, ParameterError
from tissue.files import read_file_bytes, read_file_text, read_npy
from tissue.names import MAX_IMAGE_PIXELS

__all__ = ["BaseSurface", "generated_prior"]


class BaseSurface:
    """Scalar displacement field on (u, v), offsets along the smooth surface's normal.

    Parameters
    ----------
    heights : (h, w) float64, h, w >= 2, finite. ``heights[a, b]`` is the
        offset (data units) at ``u = a/(h-1)``, ``v = b/(w-1)``.
    source : str, names the origin in error messages and ``repr``.
    """

    def __init__(self, heights, source: str = "<array>"):
        try:
            arr = np.array(heights, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise DataError(f"{source}: base-surface heights are not numeric ({exc})") from None
        if arr.ndim != 2 or arr.shape[0] < 2 or arr.shape[1] < 2:
            raise DataError(
                f"{source}: base-surface heights have shape {arr.shape}, "
                f"expected a 2-D grid of at least 2 x 2"
            )
        bad = np.argwhere(~np.isfinite(arr))
        if bad.size:
            a, b = bad[0]
            raise DataError(
                f"{source}: base-surface height at grid row {a}, column {b} is "
                f"{arr[a, b]}: expected a finite number"
            )
        arr.setflags(write=False)
        self._heights = arr
        self.source = source
        h, w = arr.shape
        self._spline = RectBivariateSpline(
            np.linspace(0.0, 1.0, h), np.linspace(0.0, 1.0, w), arr,
            kx=min(3, h - 1), ky=min(3, w - 1), s=0,
        )

    @property
    def heights(self) -> np.ndarray:
        """(h, w) float64 read-only grid of offsets (data units)."""
        return self._heights

    @property
    def shape(self) -> tuple[int, int]:
        return self._heights.shape

    @property
    def amplitude(self) -> float:
        """Peak-to-peak range ``max(h) - min(h)`` of the field (data units)."""
        return float(self._heights.max() - self._heights.min())

    def __repr__(self) -> str:
        return (
            f"BaseSurface(shape={self.shape}, range=[{self._heights.min():.4g}, "
            f"{self._heights.max():.4g}], source={self.source!r})"
        )

    def sample(self, u, v) -> np.ndarray:
        """Offsets at the points ``(u_k, v_k)``: u, v (K,) float64 in [0, 1] -> (K,) float64.

        Bicubic spline interpolation of the grid (parameters clipped to [0, 1]).
        """
        u = np.clip(np.asarray(u, dtype=np.float64), 0.0, 1.0)
        v = np.clip(np.asarray(v, dtype=np.float64), 0.0, 1.0)
        if u.shape != v.shape:
            raise ParameterError(f"sample: u shape {u.shape} != v shape {v.shape}")
        return self._spline.ev(u.ravel(), v.ravel()).reshape(u.shape)

    def offsets(self, u, v) -> np.ndarray:
        """Offsets on the grid u x v: u (Ru,), v (Rv,) float64 -> (Ru, Rv) float64.

        Flatten with ``.ravel()`` to match ``SurfaceOperator.apply``'s (Ru*Rv,) layout.
        """
        u = np.clip(np.asarray(u, dtype=np.float64), 0.0, 1.0)
        v = np.clip(np.asarray(v, dtype=np.float64), 0.0, 1.0)
        if u.ndim != 1 or v.ndim != 1:
            raise ParameterError(f"offsets: u {u.shape}, v {v.shape}, expected 1-D arrays")
        if np.all(np.diff(u) > 0) and np.all(np.diff(v) > 0):
            return self._spline(u, v, grid=True)
        uu, vv = np.meshgrid(u, v, indexing="ij")
        return self.sample(uu, vv)

    # ------------------------------------------------------------------ loaders

    @classmethod
    def from_points_file(cls, path, kind: str = "auto", resolution: int = 64) -> BaseSurface:
        """Load a field from CSV or NPY.

        kind : "auto" | "points" | "grid".
            * points: rows ``u, v, h`` (u, v in [0, 1], h in data units), at
              least 4 points not all on a line; CSV needs a header naming
              the columns ``u``, ``v`` and ``h`` (any order, extra columns
              ignored); NPY shape (K, 3). Scattered points are interpolated
              to a ``resolution x resolution`` grid with a thin-plate-spline
              RBF (``scipy.interpolate.RBFInterpolator``; 64 nearest
              neighbours when K > 2000).
            * grid: a (h, w) array of offsets, ``[a, b]`` at
              ``u = a/(h-1), v = b/(w-1)``; CSV of numbers without header, one
              row per line.
            * auto: CSV with a header -> points, without -> grid; NPY (K, 3)
              -> points, other 2-D shapes -> grid (pass kind="grid" for a
              3-column grid).
        Raises DataError naming the file, the row and the value.
        """
        path = Path(path)
        if kind not in ("auto", "points", "grid"):
            raise ParameterError(f"kind: got {kind!r}, expected 'auto', 'points' or 'grid'")
        if not path.exists():  # not a regular file: refused by the reader, by name
            raise DataError(f"{path}: base-surface file not found")
        suffix = path.suffix.lower()
        try:
            return cls._from_file(path, suffix, kind, resolution)
        except MemoryError:
            raise DataError(f"{path}: too large to load in memory") from None
        except (csv.Error, OverflowError) as exc:
            raise DataError(f"{path}: not a readable base-surface file ({exc})") from None

    @classmethod
    def _from_file(cls, path: Path, suffix: str, kind: str, resolution: int) -> BaseSurface:
        if suffix == ".npy":
            def grid_shape(shape: tuple[int, ...]) -> None:
                if int(np.prod(shape)) > 3 * MAX_IMAGE_PIXELS:
                    raise DataError(f"{path}: NPY array of shape {shape}: expected at most "
                                    f"{MAX_IMAGE_PIXELS} grid values (or points)")

            arr = read_npy(path, "base-surface file", check_shape=grid_shape)
            if arr.dtype.kind not in "biuf":
                raise DataError(f"{path}: NPY dtype {arr.dtype}, expected a real numeric array")
            if arr.ndim != 2:
                raise DataError(
                    f"{path}: NPY array has shape {arr.shape}, expected (K, 3) points "
                    f"u, v, h or a 2-D (h, w) grid"
                )
            if kind == "auto":
                kind = "points" if arr.shape[1] == 3 else "grid"
            if kind == "grid":
                return cls(arr, source=str(path))
            if arr.shape[1] != 3:
                raise DataError(f"{path}: points array has shape {arr.shape}, expected (K, 3)")
            return cls._from_points(arr.astype(np.float64), str(path), resolution, rows=None)
        if suffix in (".csv", ".txt"):
            return cls._from_csv(path, kind, resolution)
        raise DataError(f"{path}: unsupported base-surface file type {suffix!r}: expected .csv or .npy")

    @classmethod
    def _from_csv(cls, path: Path, kind: str, resolution: int) -> BaseSurface:
        text = read_file_text(path, "base-surface file")
        lines = [
            (no, row)
            for no, row in enumerate(csv.reader(text.splitlines()), start=1)
            if row and any(c.strip() for c in row) and not row[0].lstrip().startswith("#")
        ]
        if not lines:
            raise DataError(f"{path}: empty base-surface file, expected points u,v,h or a grid")
        first = [c.strip() for c in lines[0][1]]
        has_header = any(_not_number(c) for c in first)
        if kind == "auto":
            kind = "points" if has_header else "grid"
        if kind == "grid":
            if has_header:
                raise DataError(
                    f"{path}: line {lines[0][0]}: {lines[0][1]!r} is not numeric: a grid "
                    f"file has no header (or use a header u,v,h for points)"
                )
            width = len(first)
            grid = []
            for no, row in lines:
                if len(row) != width:
                    raise DataError(
                        f"{path}: line {no}: {len(row)} values, expected {width} "
                        f"(the width of the first grid row)"
                    )
                grid.append([_number(path, no, c, col) for col, c in enumerate(row)])
            return cls(np.array(grid), source=str(path))
        if not has_header:
            raise DataError(f"{path}: line {lines[0][0]}: expected a header naming columns u,v,h")
        names = [c.lower() for c in first]
        missing = [c for c in ("u", "v", "h") if c not in names]
        if missing:
            raise DataError(
                f"{path}: header {first} lacks column(s) {', '.join(missing)}: "
                f"expected u,v,h"
            )
        iu, iv, ih = names.index("u"), names.index("v"), names.index("h")
        pts, rows = [], []
        for no, row in lines[1:]:
            if len(row) != len(first):
                raise DataError(
                    f"{path}: line {no}: {len(row)} values, expected {len(first)} ({','.join(first)})"
                )
            pts.append([_number(path, no, row[i], first[i]) for i in (iu, iv, ih)])
            rows.append(no)
        return cls._from_points(np.array(pts, dtype=np.float64).reshape(-1, 3), str(path),
                                resolution, rows=rows)

    @classmethod
    def _from_points(cls, pts: np.ndarray, source: str, resolution: int, rows) -> BaseSurface:
        from scipy.interpolate import RBFInterpolator

        if isinstance(resolution, bool) or not isinstance(resolution, int) or resolution < 2:
            raise ParameterError(f"resolution: got {resolution!r}, expected an integer >= 2")

        def where(k: int) -> str:
            return f"line {rows[k]}" if rows is not None else f"row {k}"

        if pts.shape[0] < 4:
            raise DataError(f"{source}: {pts.shape[0]} points, expected at least 4 (u, v, h)")
        for k in range(pts.shape[0]):
            for c, name in enumerate("uvh"):
                val = pts[k, c]
                if not np.isfinite(val):
                    raise DataError(f"{source}: {where(k)}: {name} = {val}: expected a finite number")
                if c < 2 and not 0.0 <= val <= 1.0:
                    raise DataError(f"{source}: {where(k)}: {name} = {val}: expected a value in [0, 1]")
        uv = pts[:, :2]
        if np.linalg.matrix_rank(np.c_[uv, np.ones(len(uv))], tol=1e-9) < 3:
            raise DataError(f"{source}: the points' (u, v) lie on a line: expected them to span an area")
        _, first = np.unique(uv, axis=0, return_index=True)
        if len(first) != len(uv):
            dup = sorted(set(range(len(uv))) - set(first.tolist()))[0]
            raise DataError(f"{source}: {where(dup)}: duplicate (u, v) = ({uv[dup, 0]}, {uv[dup, 1]})")
        neighbors = None if len(uv) <= 2000 else 64
        rbf = RBFInterpolator(uv, pts[:, 2], kernel="thin_plate_spline", neighbors=neighbors)
        g = np.linspace(0.0, 1.0, resolution)
        uu, vv = np.meshgrid(g, g, indexing="ij")
        grid = rbf(np.stack([uu.ravel(), vv.ravel()], axis=1)).reshape(resolution, resolution)
        return cls(grid, source=source)

    @classmethod
    def from_height_image(cls, path, scale: float, zero: str = "mean") -> BaseSurface:
        """Load a field from a grey height image (PNG, 8 or 16 bit; colour is converted).

        ``h = scale * g`` with the grey level ``g`` normalised to [0, 1]
        (white = +scale data units), then shifted so that the ``zero``
        reference is 0: "mean" (default: the field does not move the surface
        on average), "min" (black = 0 everywhere else raised) or "none".
        Orientation matches the texture mapping UV = (u, v): image column
        (left -> right) is u, image row (bottom -> top) is v, so a height image
        drawn over the texture lines up with it. scale: float > 0, data units.
        """
        from PIL import Image, UnidentifiedImageError

        path = Path(path)
        if not (isinstance(scale, int | float) and np.isfinite(scale) and scale > 0):
            raise ParameterError(f"height image scale: got {scale!r}, expected a number > 0 (data units)")
        if zero not in ("mean", "min", "none"):
            raise ParameterError(f"zero: got {zero!r}, expected 'mean', 'min' or 'none'")
        if not path.exists():  # not a regular file: refused by the reader, by name
            raise DataError(f"{path}: height image not found")
        data = read_file_bytes(path, "height image")
        try:
            with warnings.catch_warnings():  # PIL's own bomb warning: our limit is lower
                warnings.simplefilter("ignore", Image.DecompressionBombWarning)
                img = Image.open(io.BytesIO(data))
            with img:
                w, h = img.size  # from the header: refuse before decoding
                if w * h > MAX_IMAGE_PIXELS:
                    raise DataError(f"{path}: image of {w} x {h} pixels: expected at most "
                                    f"{MAX_IMAGE_PIXELS} pixels (e.g. 2048 x 2048)")
                img.load()
                if img.mode in ("I;16", "I;16B", "I;16L", "I"):
                    g = np.asarray(img, dtype=np.float64)
                    full = 65535.0 if img.mode.startswith("I;16") or g.max() > 255 else 255.0
                else:
                    g = np.asarray(img.convert("L"), dtype=np.float64)
                    full = 255.0
        except (OSError, UnidentifiedImageError, Image.DecompressionBombError, ValueError,
                SyntaxError, MemoryError) as exc:  # PIL raises SyntaxError for some bad headers
            detail = ("not an image format PIL knows" if isinstance(exc, UnidentifiedImageError)
                      else f"{type(exc).__name__}: {exc}")  # PIL's own text names the buffer
            raise DataError(f"{path}: not a readable image ({detail})") from None
        if g.ndim != 2 or g.shape[0] < 2 or g.shape[1] < 2:
            raise DataError(f"{path}: image size {g.shape}, expected at least 2 x 2 pixels")
        h = scale * (g / full)
        if zero == "mean":
            h = h - h.mean()
        elif zero == "min":
            h = h - h.min()
        # rows top->bottom = v 1->0, columns = u: heights[a (u), b (v)]
        return cls(h[::-1, :].T, source=str(path))


def _not_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return True
    return False


def _number(path, line: int, text: str, column) -> float:
    try:
        return float(text)
    except ValueError:
        raise DataError(f"{path}: line {line}, column {column}: {text.strip()!r} is not a number") from None


def generated_prior(
    resolution: int = 128,
    ridge_height: float = 0.45,
    branch_height: float = 0.25,
    relief: float = 0.08,
    seed: int = 20230214,
) -> BaseSurface:
    """A deterministic detail field for the built-in sample (a ~6 mm x 6 mm patch, mm).

    The ridges follow the vessels that the tissue texture draws
    (:func:`tissue.texture.vessel_centrelines`), so relief and image agree:

    * each main vessel (level 0) is a ridge ``ridge_height * exp(-d^2 / (2 w^2))``
      (d = distance in (u, v) to its centre line, ``w = max(2.5 r, 0.03)`` with r
      the vessel radius, so the ridge is resolved on a 64 x 64 display grid),
      tapering with the vessel;
    * each first branch (level 1) the same with ``branch_height``;
    * fine relief: seeded Gaussian noise smoothed over ~1/40 of the patch,
      scaled to a peak of ``relief`` and made zero-mean.

    Heights in data units (mm) along the surface normal. Default peak-to-peak
    amplitude ~0.55 mm. Returns a BaseSurface of shape (resolution, resolution),
    ``heights[a, b]`` at ``u = a / (res - 1)``, ``v = b / (res - 1)``; the same
    arguments always give the same field, and the same object: it is built once per
    process for each set of arguments (~0.17 s) and shared, a BaseSurface being read-only
    (every session of a built-in scene would otherwise build its own).
    """
    if isinstance(resolution, bool) or not isinstance(resolution, int) or resolution < 8:
        raise ParameterError(f"prior resolution: got {resolution!r}, expected an integer >= 8")
    return _prior(int(resolution), float(ridge_height), float(branch_height), float(relief),
                  int(seed))


@functools.lru_cache(maxsize=4)
def _prior(resolution: int, ridge_height: float, branch_height: float, relief: float,
           seed: int) -> BaseSurface:
    """:func:`generated_prior`'s field, built (its arguments checked by it)."""
    from tissue.texture import vessel_centrelines

    g = np.linspace(0.0, 1.0, resolution)
    uu, vv = np.meshgrid(g, g, indexing="ij")
    pts = np.stack([uu.ravel(), vv.ravel()], axis=1)
    field = np.zeros(resolution * resolution)
    for uv, radius, level in vessel_centrelines():
        if level > 1:
            continue
        top = ridge_height if level == 0 else branch_height
        dist, k = cKDTree(uv).query(pts)
        width = np.maximum(2.5 * radius[k], 0.03)
        taper = radius[k] / radius.max()
        field = np.maximum(field, top * taper * np.exp(-(dist**2) / (2 * width**2)))
    field = field.reshape(resolution, resolution)

    rng = np.random.default_rng(seed)
    noise = ndimage.gaussian_filter(rng.standard_normal((resolution, resolution)),
                                    sigma=resolution / 40.0, mode="reflect")
    noise -= noise.mean()
    noise *= relief / np.abs(noise).max()
    return BaseSurface(field + noise, source="generated prior (synthetic)")
