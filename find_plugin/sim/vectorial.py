"""Vectorial confocal PSFs: computed once with ``psfmodels`` on an (r, z) grid, cached on disk.

The confocal PSF is ``excitation(r, z) * (emission(., z) conv pinhole)(r)``: both the
excitation and the emission PSF are the vectorial Gibson-Lanni model of Aguet et al. (Opt.
Express 17, 6829 (2009)) as computed by the `psfmodels` library (the optional extra ``psf``:
``pip install "find-plugin[psf]"``), with the immersion, cover-glass and sample refractive
indices, the cover-glass thickness and its design value and the emitter's depth. The emission
PSF is convolved laterally with the back-projected pinhole disc (diameter in Airy units,
1 AU = 1.22 lambda_em / NA). Both PSFs are cylindrically symmetric (isotropic emitter,
unpolarised light), so the grid is 2D: r >= 0 and z.

Coordinates (µm): the argument of :meth:`VectorialConfocalPSF.weights` is the focus's offset
from the emitter's nominal position. ``z`` is the nominal focus moved by the stage: +z moves the
focal plane deeper into the sample, away from the cover glass (``psfmodels``' focal position
minus the emitter's depth). With an index mismatch the maximum lies off that nominal position:
``peak_offset_um`` (oil into water: deeper, +z).

Grid: an on-axis scout over a wide window locates the peak and the axial extent; the (r, z)
grid then spans the region where the on-axis product of excitation and emission is >= 2e-3 of
its maximum (at least +-6, at most +-8 scout sigmas around the peak; wider when the fitted
sigma asks for more than +-4.5 sigma) and r <= 1.5 lambda_em / NA (>= 6 lateral sigma), is
computed at sigma / 6 axially and lambda_ex / (12 NA) laterally and refined by cubic splines to
a 3x finer grid (interpolation error <= 0.5 % of the peak, rms 0.03 %); outside it the weight
is 0. See docs/psf.md.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

#: Bumped whenever the grid rule or the file layout changes (old cache files are then ignored).
FORMAT_VERSION = 2
CACHE_ENV = "FIND_PLUGIN_CACHE"
DEFAULT_CACHE = Path("~/.cache/find-plugin/psf")
INSTALL_HINT = 'pip install "find-plugin[psf]"'
#: the grid holds every on-axis value of the scout above this (relative to the peak)
EXTENT_LEVEL = 2e-3
REFINE = 3  # the stored grid is this many times finer than the computed one, per axis
LATERAL_STEPS = 12  # computed at dr = lambda_ex / (LATERAL_STEPS * NA)
AXIAL_STEPS = 6  # computed at dz = sigma_z / AXIAL_STEPS (sigma_z from the scout's FWHM)


class PSFUnavailable(ValueError):
    """A realistic PSF needs ``psfmodels``, which is not installed (the message says how)."""


def cache_dir() -> Path:
    """Return the PSF cache directory: ``$FIND_PLUGIN_CACHE``, else ~/.cache/find-plugin/psf."""
    return Path(os.environ.get(CACHE_ENV) or DEFAULT_CACHE).expanduser()


@dataclass(frozen=True)
class ConfocalOptics:
    """The optics of a confocal microscope and its emitter (lengths in µm).

    ``na`` objective NA; ``immersion_index`` (its design value ``immersion_design_index``,
    None: the same); ``sample_index``; ``cover_index`` (design ``cover_design_index``),
    ``cover_thickness_um`` and the objective's design thickness ``cover_design_thickness_um``;
    ``working_distance_um`` the design immersion thickness; ``depth_um`` the emitter's depth
    below the cover glass; ``excitation_um`` / ``emission_um`` wavelengths; ``pinhole_au``
    the pinhole diameter in Airy units (back-projected).
    """

    na: float
    immersion_index: float = 1.515
    immersion_design_index: float | None = None
    sample_index: float = 1.33
    cover_index: float = 1.515
    cover_design_index: float | None = None
    cover_thickness_um: float = 170.0
    cover_design_thickness_um: float = 170.0
    working_distance_um: float = 150.0
    depth_um: float = 0.0
    excitation_um: float = 0.532
    emission_um: float = 0.700
    pinhole_au: float = 1.0

    def __post_init__(self) -> None:
        for key, value in asdict(self).items():
            if value is not None and not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise ValueError(f"{key} must be a finite number, got {value!r}")
        if self.immersion_design_index is None:
            object.__setattr__(self, "immersion_design_index", self.immersion_index)
        if self.cover_design_index is None:
            object.__setattr__(self, "cover_design_index", self.cover_index)
        indices = (self.immersion_index, self.immersion_design_index, self.sample_index,
                   self.cover_index, self.cover_design_index)
        if min(indices) < 1.0 or max(indices) > 4.0:
            raise ValueError(f"refractive indices must be in [1, 4], got {indices}")
        if not 0 < self.na < min(self.immersion_index, self.immersion_design_index):
            raise ValueError(f"na must be in (0, immersion index), got {self.na!r}")
        if min(self.cover_thickness_um, self.cover_design_thickness_um, self.depth_um) < 0:
            raise ValueError("thicknesses and the depth must be >= 0 µm")
        if self.working_distance_um <= 0:
            raise ValueError(f"working_distance_um must be > 0, got {self.working_distance_um!r}")
        for key in ("excitation_um", "emission_um"):
            if not 0.2 <= getattr(self, key) <= 2.0:
                raise ValueError(f"{key} must be in [0.2, 2] µm, got {getattr(self, key)!r}")
        if not 0 < self.pinhole_au <= 10:
            raise ValueError(f"pinhole_au must be in (0, 10] Airy units, got {self.pinhole_au!r}")

    def key(self) -> str:
        """Return the cache key: a hash of every parameter and the format version."""
        rule = {"format": FORMAT_VERSION, "steps": [LATERAL_STEPS, AXIAL_STEPS, REFINE]}
        text = json.dumps({**rule, **asdict(self)}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:20]

    def axial_scale_um(self) -> float:
        """Return lambda_ex / (n - sqrt(n^2 - NA^2)) with n the immersion index (µm), the
        order of the axial FWHM of an aberration-free confocal PSF."""
        n = self.immersion_index
        return self.excitation_um / (n - math.sqrt(n * n - self.na * self.na))


def _library():
    try:
        import psfmodels
    except ImportError:
        raise PSFUnavailable("a realistic PSF needs the psfmodels library, which is not "
                             f"installed: {INSTALL_HINT}") from None
    return psfmodels


def _rz(lib, optics: ConfocalOptics, wavelength_um: float, z_off: np.ndarray, n_r: int,
        dr: float) -> np.ndarray:
    """Return the (len(z_off), n_r) PSF at r = 0, dr, ... (point samples, not normalised)."""
    nx = 2 * n_r - 1
    o = optics
    params = {"NA": o.na, "ni": o.immersion_index, "ni0": o.immersion_design_index,
              "ns": o.sample_index, "ng": o.cover_index, "ng0": o.cover_design_index,
              "tg": o.cover_thickness_um, "tg0": o.cover_design_thickness_um,
              "ti0": o.working_distance_um, "sf": 1, "mode": 1}
    vol = lib.vectorial_psf(zv=np.asarray(z_off, dtype=float) + o.depth_um, nx=nx, dxy=dr,
                            pz=o.depth_um, wvl=wavelength_um, params=params, normalize=False)
    c = n_r - 1
    return np.asarray(vol, dtype=float)[:, c, c:]


def _pinhole_kernel(r: np.ndarray, rho: np.ndarray, radius: float) -> np.ndarray:
    """Return K (len(rho), len(r)) with (f conv disc)(r_i) = sum_j f(rho_j) K[j, i] for a
    radial f: the length of the circle |x| = rho_j inside the disc of ``radius`` centred at
    distance r_i, times the trapezoid weight of rho_j."""
    rr, pp = np.meshgrid(r, rho)
    with np.errstate(divide="ignore", invalid="ignore"):
        cos = (rr * rr + pp * pp - radius * radius) / (2 * rr * pp)
    half = np.arccos(np.clip(np.nan_to_num(cos, nan=-2.0, posinf=2.0, neginf=-2.0), -1, 1))
    half = np.where(rr + pp <= radius, math.pi, np.where(np.abs(rr - pp) >= radius, 0.0, half))
    w = np.full(len(rho), rho[1] - rho[0])
    w[[0, -1]] *= 0.5
    return 2.0 * half * pp * w[:, None]


def _half_width(z: np.ndarray, p: np.ndarray, k: int) -> float:
    """Return the FWHM of the peak of ``p`` (max 1) at index ``k`` (linear crossings)."""
    lo, hi = k, k
    while lo > 0 and p[lo - 1] >= 0.5:
        lo -= 1
    while hi < len(p) - 1 and p[hi + 1] >= 0.5:
        hi += 1
    left = (z[lo] - (p[lo] - 0.5) / max(p[lo] - p[lo - 1], 1e-12) * (z[lo] - z[lo - 1])
            if lo else z[0])
    right = (z[hi] + (p[hi] - 0.5) / max(p[hi] - p[hi + 1], 1e-12) * (z[hi + 1] - z[hi])
             if hi < len(p) - 1 else z[-1])
    return float(right - left)


def _scout(lib, o: ConfocalOptics) -> tuple[float, float, float, float]:
    """Return (peak, lo, hi, sigma_z) µm of the on-axis excitation x emission product (lo, hi:
    where it falls below EXTENT_LEVEL; sigma_z from its FWHM)."""
    scale = o.axial_scale_um()
    mismatch = abs(o.cover_thickness_um - o.cover_design_thickness_um)
    half = 3.0 + 4.0 * scale + 0.3 * o.depth_um + 0.15 * mismatch
    for _ in range(4):
        z = np.arange(-half, half + 1e-9, scale / 15)
        p = (_rz(lib, o, o.excitation_um, z, 1, 0.01)[:, 0]
             * _rz(lib, o, o.emission_um, z, 1, 0.01)[:, 0])
        p = p / p.max()
        k = int(np.argmax(p))
        above = np.nonzero(p >= EXTENT_LEVEL)[0]
        if 0 < above[0] and above[-1] < len(z) - 1 or half > 60:
            break
        half *= 1.6
    sigma = max(_half_width(z, p, k) / 2.3548, scale / 10)
    return float(z[k]), float(z[above[0]]), float(z[above[-1]]), float(sigma)


def compute_grid(optics: ConfocalOptics) -> dict:
    """Compute the normalised confocal PSF of ``optics`` on its (r, z) grid (see the module
    docstring); returns the arrays and numbers a cache file holds. Needs ``psfmodels``.

    The grid is widened (and recomputed) until it holds the peak +- 4.5 fitted sigma_z and
    4.5 fitted lateral sigmas."""
    lib = _library()
    t0 = time.perf_counter()
    scout = _scout(lib, optics)
    widen = 1.0
    for _ in range(4):
        grid = _grid(lib, optics, scout, widen)
        s, peak = grid["sigma"], grid["peak_z"]
        top = grid["z0"] + grid["dz"] * (len(grid["values"]) - 1)
        if (grid["z0"] <= peak - 4.5 * s[2] and top >= peak + 4.5 * s[2]
                and grid["dr"] * (grid["values"].shape[1] - 1) >= 4.5 * s[0]):
            break
        widen *= 1.5
    grid.update(seconds=time.perf_counter() - t0,
                library=f"psfmodels {getattr(lib, '__version__', '?')}")
    return grid


def _grid(lib, o: ConfocalOptics, scout: tuple[float, float, float, float],
          widen: float) -> dict:
    """One computation of the grid: axially the scout's extent, within [6, 8] x ``widen``
    scout sigmas of its peak; laterally 1.5 lambda_em / NA x ``widen``."""
    from scipy.interpolate import CubicSpline, RectBivariateSpline
    from scipy.optimize import minimize_scalar

    peak, lo, hi, sz = scout
    lo = min(max(lo, peak - 8 * widen * sz), peak - 6 * widen * sz)
    hi = max(min(hi, peak + 8 * widen * sz), peak + 6 * widen * sz)
    dz = sz / AXIAL_STEPS
    z = peak + dz * np.arange(math.floor((lo - peak) / dz), math.ceil((hi - peak) / dz) + 1)
    dr = o.excitation_um / (LATERAL_STEPS * o.na)
    airy = 1.22 * o.emission_um / o.na
    n_r = int(math.ceil(1.5 * widen * o.emission_um / o.na / dr)) + 1
    pin = 0.5 * o.pinhole_au * airy
    n_em = int(math.ceil(pin / dr)) + n_r + 2
    ex = _rz(lib, o, o.excitation_um, z, n_r, dr)
    em = _rz(lib, o, o.emission_um, z, n_em, dr)
    r = dr * np.arange(n_r)
    rho = np.linspace(0.0, dr * (n_em - 1), 8 * (n_em - 1) + 1)
    flat = ((1, np.zeros(len(z))), "not-a-knot")  # even in r: zero slope on the axis
    em_fine = CubicSpline(dr * np.arange(n_em), em, axis=1, bc_type=flat)(rho)
    conf = ex * (np.clip(em_fine, 0, None) @ _pinhole_kernel(r, rho, pin))
    # cubic refinement; r mirrored to r < 0 so that the spline is even in r
    spline = RectBivariateSpline(z, np.concatenate([-r[:0:-1], r]),
                                 np.concatenate([conf[:, :0:-1], conf], axis=1))
    zs = np.linspace(z[0], z[-1], 20 * (len(z) - 1) + 1)
    z_peak = float(zs[np.argmax(spline(zs, [0.0])[:, 0])])  # to dz / 20
    z_peak = float(minimize_scalar(lambda q: -spline(q, 0.0)[0, 0], bounds=(
        z_peak - dz / 20, z_peak + dz / 20), method="bounded", options={"xatol": 1e-5}).x)
    dzf = dz / REFINE  # the refined grid has a node on the peak
    zf = z_peak + dzf * np.arange(math.ceil((z[0] - z_peak) / dzf),
                                  math.floor((z[-1] - z_peak) / dzf) + 1)
    rf = np.linspace(0.0, r[-1], REFINE * (n_r - 1) + 1)
    values = np.clip(spline(zf, rf), 0.0, None)
    j = int(np.argmin(np.abs(zf - z_peak)))
    values /= values[j, 0]
    sigma, centre = fit_gaussian(rf, zf, values, zf[j], (0.4 * o.excitation_um / o.na, sz))
    edge = float(max(values[0].max(), values[-1].max(), values[:, -1].max()))
    return {"r0": 0.0, "dr": float(rf[1]), "z0": float(zf[0]), "dz": dzf,
            "values": values.astype(np.float32), "peak_z": float(zf[j]),
            "sigma": sigma, "centre_z": centre, "edge": edge}


def fit_gaussian(r: np.ndarray, z: np.ndarray, values: np.ndarray, peak_z: float,
                 guess: tuple[float, float], window: float = 2.5) -> tuple[np.ndarray, float]:
    """Return ((sx, sy, sz), z0) µm of the least-squares Gaussian A exp(-r^2/2sr^2 -
    (z-z0)^2/2sz^2) fitted to the radial PSF ``values`` (len(z), len(r)) in 3D (each (r, z)
    sample weighted by its volume 2 pi r dr dz) inside the ellipsoid of ``window`` fitted
    sigmas around the peak (iterated from ``guess`` (sr, sz))."""
    from scipy.optimize import least_squares

    zz, rr = np.meshgrid(z, r, indexing="ij")
    vol = np.sqrt(np.maximum(rr, 0.25 * (r[1] - r[0])))
    sr, sz = guess
    p = np.array([1.0, peak_z, sr, sz])
    for _ in range(6):
        inside = (rr / sr) ** 2 + ((zz - peak_z) / sz) ** 2 <= window**2
        rv, zv, v, w = rr[inside], zz[inside], values[inside], vol[inside]

        def residual(q, rv=rv, zv=zv, v=v, w=w):
            a, z0, s_r, s_z = q
            return w * (a * np.exp(-0.5 * (rv / s_r) ** 2 - 0.5 * ((zv - z0) / s_z) ** 2) - v)

        p = least_squares(residual, p, x_scale=[1.0, sz, sr, sz]).x
        done = abs(p[2] / sr - 1) < 1e-3 and abs(p[3] / sz - 1) < 1e-3
        sr, sz = abs(float(p[2])), abs(float(p[3]))
        if done:
            break
    return np.array([sr, sr, sz]), float(p[1])


_MEMORY: dict[str, dict] = {}


def load_or_compute(optics: ConfocalOptics, directory: Path | None = None,
                    use_cache: bool = True) -> tuple[dict, str]:
    """Return (grid, how) for ``optics``: from this process's memory, from the cache file
    ``<dir>/confocal-<key>.npz`` (dir: :func:`cache_dir`), or computed (then written there);
    ``how`` is "memory", "disk" or "computed". Unreadable cache files are recomputed."""
    key = optics.key()
    if use_cache and key in _MEMORY:
        return _MEMORY[key], "memory"
    path = (directory if directory is not None else cache_dir()) / f"confocal-{key}.npz"
    grid, how = None, "disk"
    if use_cache and path.is_file():
        try:
            with np.load(path, allow_pickle=False) as data:
                meta = json.loads(str(data["meta"]))
                grid = {**meta, "values": data["values"], "sigma": np.array(meta["sigma"])}
            if meta.get("optics") != asdict(optics) or meta.get("format") != FORMAT_VERSION:
                grid = None
        except Exception as exc:  # noqa: BLE001 - a damaged file (bad zip, JSON, ...): recompute
            log.warning("ignoring the unreadable PSF cache file %s (%s)", path, exc)
            grid = None
    if grid is None:
        grid, how = compute_grid(optics), "computed"
        if use_cache:
            _write(path, optics, grid)
    if use_cache:
        _MEMORY[key] = grid
    return grid, how


def _write(path: Path, optics: ConfocalOptics, grid: dict) -> None:
    meta = {k: (v.tolist() if isinstance(v, np.ndarray) else v)
            for k, v in grid.items() if k != "values"}
    meta.update(format=FORMAT_VERSION, optics=asdict(optics))
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.stem, suffix=".tmp.npz", dir=path.parent)
        with os.fdopen(fd, "wb") as f:
            np.savez(f, values=grid["values"], meta=np.array(json.dumps(meta)))
        os.replace(tmp, path)
    except OSError as exc:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
        log.warning("could not write the PSF cache file %s (%s); it will be recomputed next "
                    "time", path, exc)


class VectorialConfocalPSF:
    """A vectorial confocal PSF (see the module docstring) behind the ``PSFModel`` interface.

    Keyword parameters are those of :class:`ConfocalOptics` (``na`` first); ``name`` and
    ``description`` label it; ``cache_dir`` overrides :func:`cache_dir`; ``use_cache`` False
    computes afresh and writes nothing. Construction loads the grid from the cache or computes
    it (a few seconds; :class:`PSFUnavailable` without ``psfmodels``). Attributes:
    ``peak_offset_um`` (0, 0, z of the maximum), ``fitted_sigma_um`` and ``fitted_centre_um``
    (the least-squares 3D Gaussian around the peak), ``lateral_reach_um`` (the grid's radius:
    weight 0 beyond), ``edge_value`` (the largest value on the grid's border), ``loaded_from``
    ("computed", "disk" or "memory") and ``compute_seconds``.
    """

    def __init__(self, na: float, *, name: str = "", description: str = "",
                 cache_dir: str | Path | None = None, use_cache: bool = True,
                 **optics) -> None:
        self.optics = ConfocalOptics(na=na, **optics)
        grid, self.loaded_from = load_or_compute(
            self.optics, Path(cache_dir).expanduser() if cache_dir is not None else None,
            use_cache)
        self._values = np.asarray(grid["values"], dtype=float)
        self._flat = self._values.ravel()
        self._nz, self._nr = self._values.shape
        self._dr, self._z0, self._dz = float(grid["dr"]), float(grid["z0"]), float(grid["dz"])
        self._inv_dr, self._inv_dz = 1.0 / self._dr, 1.0 / self._dz
        self._r_cap, self._z_cap = self._nr - 1 - 1e-9, self._nz - 1 - 1e-9  # last cells
        self._list = self._flat.tolist()
        v = np.pad(self._values, ((0, 1), (0, 1)))  # the corners of every cell, for one gather
        self._corners = np.stack([v[:-1, :-1], v[:-1, 1:], v[1:, :-1], v[1:, 1:]],
                                 axis=-1).reshape(-1, 4)
        self.peak_offset_um = np.array([0.0, 0.0, float(grid["peak_z"])])
        self.fitted_sigma_um = np.asarray(grid["sigma"], dtype=float).copy()
        self.fitted_centre_um = np.array([0.0, 0.0, float(grid["centre_z"])])
        self.lateral_reach_um = self._dr * (self._nr - 1)
        self.axial_range_um = (self._z0, self._z0 + self._dz * (self._nz - 1))
        self.edge_value = float(grid["edge"])
        self.compute_seconds = float(grid["seconds"])
        self.library = str(grid.get("library", ""))
        o = self.optics
        self.name = name or f"vectorial-{o.key()[:8]}"
        self.description = description or (
            f"vectorial confocal PSF: NA {o.na:g}, n_i {o.immersion_index:g}, n_s "
            f"{o.sample_index:g}, cover {o.cover_thickness_um:g} µm (design "
            f"{o.cover_design_thickness_um:g}), depth {o.depth_um:g} µm, "
            f"{o.excitation_um * 1e3:g}/{o.emission_um * 1e3:g} nm, pinhole {o.pinhole_au:g} AU")

    def weights(self, offset_um: np.ndarray) -> np.ndarray:
        """Return the (K,) relative intensity (peak 1, 0 off the grid) for (K, 3) offsets (µm)
        of the focus from the emitter's nominal position (bilinear on the refined grid)."""
        d = np.asarray(offset_um, dtype=float).reshape(-1, 3)
        if len(d) == 1:  # the single-emitter case, in plain floats (a few µs)
            return np.array([self._weight(*d[0].tolist())])
        x, y, z = d.T
        fr = np.hypot(x, y) * self._inv_dr
        fz = (z - self._z0) * self._inv_dz
        ok = (fr < self._nr - 1) & (fz >= 0) & (fz < self._nz - 1)  # NaN: False
        fr = np.fmin(fr, self._r_cap)  # fmin/fmax: NaN -> the bound (then weight 0)
        fz = np.fmin(np.fmax(fz, 0.0), self._z_cap)
        i, j = fr.astype(np.intp), fz.astype(np.intp)
        c = self._corners[j * self._nr + i]  # (K, 4): v[j, i], v[j, i+1], v[j+1, i], v[j+1, i+1]
        tr, tz = fr - i, fz - j
        a = c[:, 0] + tr * (c[:, 1] - c[:, 0])
        b = c[:, 2] + tr * (c[:, 3] - c[:, 2])
        return (a + tz * (b - a)) * ok

    def _weight(self, x: float, y: float, z: float) -> float:
        fr = math.sqrt(x * x + y * y) * self._inv_dr
        fz = (z - self._z0) * self._inv_dz
        if not (0 <= fr < self._nr - 1 and 0 <= fz < self._nz - 1):
            return 0.0
        i, j = int(fr), int(fz)
        tr, tz = fr - i, fz - j
        k = j * self._nr + i
        v = self._list
        a = v[k] + tr * (v[k + 1] - v[k])
        b = v[k + self._nr] + tr * (v[k + self._nr + 1] - v[k + self._nr])
        return a + tz * (b - a)

    def __repr__(self) -> str:
        return f"<VectorialConfocalPSF {self.name}: {self.description}>"
