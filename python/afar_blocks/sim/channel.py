"""The radio channel between the rover and the drone, calibrated on the real AFAR flight records.

Everything the twin needs to know about the link, in one place and in dB, for any number of drone positions
at once (numpy arrays, ENU metres of ``AFAR_FIELD.frame``):

- log-distance path loss on the 3-D distance: ``link_db - 10 * exponent * log10(d)``, where ``link_db`` is the
  Ec/N0 (dB, pilot power over the noise in the 125 kHz chip bandwidth) at 1 m: the per-flight link budget;
- the elevation pattern of the two vertical antennas: a null straight up, ``-depth_db * |sin el|^sharpness``
  per end (fitted: flat to ~45 deg, then the null), the mean of the rover's and the drone's; the drone's side
  is taken in its body frame, so that its yaw, pitch and roll tilt the null;
- a two-ray ground reflection (Fresnel coefficient of a vertical-polarised wave on soil, reduced by roughness);
- correlated shadowing with blockage (the air-to-ground line-of-sight model): where the line of sight is
  clear, ``std_db`` times a Gaussian random field over the drone's horizontal position with exponential
  covariance ``exp(-r / corr_m)`` (Gudmundson); where it is blocked, ``block_db`` lower with ``block_std_db``;
  blocked where a second correlated field (``block_corr_m``) falls below a probability that decreases with the
  elevation angle and rises with distance (logistic, fitted on the records). Both fields are drawn
  once per seed on a periodic grid by circulant embedding and interpolated bilinearly, so a revisit sees the
  same value; the records' abrupt 20..30 dB drop-outs lasting seconds are this blockage;
- fast fading (the reading-to-reading spread; drawn by the twins, see ``twin_readings.ReadingTwin``):
  Gaussian in dB, ``hover_std_db`` correlated over ``tau_s`` while hovering, ``std_db`` white while moving;
- the drone's heading relative to the bearing of the rover (body shadowing): a first/second harmonic in dB;
- the receiver: thermal noise at ``noise_dbfs`` per complex sample, I/Q clipping at full scale (saturation),
  a per-flight power offset of ``power_db`` (uncalibrated, tens of dB), the B210's oscillator error (+-2 ppm:
  carrier offset and sample-clock offset from the same crystal), Doppler.

All random draws come from one ``numpy.random.Generator`` seeded by ``seed``: the same seed gives the same
flight (offset, CFO, shadowing field, fading). Parameters live in ``afar_channel.json`` beside this file,
written by ``bench/calibrate_twin.py``; :func:`load_params` reads it and applies overrides.
"""
from __future__ import annotations

import copy
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.field import AFAR_FIELD

C_LIGHT = 299_792_458.0
PARAMS_PATH = Path(__file__).with_name("afar_channel.json")

# Physical defaults, used where the JSON is silent (the calibration overwrites the fitted ones).
DEFAULTS = {
    "carrier_hz": 3.24e9,
    "samp_rate": 2e6,
    "chip_rate": 125e3,
    "rover_height_m": 1.5,
    "path_loss": {"exponent": 2.5, "link_db_mean": 120.0, "link_db_std": 6.0},
    "pattern": {"shape": "power", "depth_db": 15.0, "sharpness": 4.0},
    "ground": {"eps_r": 15.0, "roughness_m": 0.05, "enabled": True},
    "shadowing": {"std_db": 5.0, "corr_m": 30.0, "block_db": 25.0, "block_std_db": 10.0, "block_c0": -2.5,
                  "block_c1": -1.0, "block_corr_m": 15.0, "grid_m": 2.5, "grid_n": 512},
    "fast_fading": {"std_db": 0.7, "hover_std_db": 0.2, "tau_s": 0.13, "corr_m": 1.0},
    "yaw": {"harmonics": [[0.0, 0.0], [0.0, 0.0]]},
    "receiver": {"noise_dbfs": -30.0, "clip": 1.0, "power_offset_db_mean": 0.0, "power_offset_db_std": 10.0,
                 "rx_gain_db": 0.0, "ppm_max": 2.0},
    "sounder": {},
}


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in (over or {}).items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def load_params(path=None, overrides: dict | None = None) -> dict:
    """The channel parameters: DEFAULTS, then the JSON file (``afar_channel.json`` unless ``path``; a missing
    default file gives a warning and the uncalibrated defaults, a missing given file an error), then ``overrides`` (nested dicts merge, so
    ``{"shadowing": {"std_db": 0}}`` changes only that value)."""
    params = copy.deepcopy(DEFAULTS)
    p = PARAMS_PATH if path is None else Path(path)
    if p.is_file():
        try:
            params = _merge(params, json.loads(p.read_text()))
        except json.JSONDecodeError as exc:
            raise ValueError(f"{p}: not valid JSON ({exc})") from exc
    elif path is not None:
        raise ValueError(f"{p}: no such channel parameter file")
    else:
        import warnings
        warnings.warn(f"{p} is missing: the twin runs on uncalibrated defaults (run bench/calibrate_twin.py)",
                      RuntimeWarning, stacklevel=2)
    return _merge(params, overrides or {})


def bound_model(params: dict | None = None, *, exponent: float | None = None, tx_h: float | None = None) -> dict:
    """The Gaussian part of the channel for the Cramér-Rao bound (``core.bound.model_kwargs``): the exponent
    (default: the calibrated mean, else a flight's draw), the clear line-of-sight shadowing (std, correlation),
    the per-reading spread while moving, the rover antenna's height and the antenna pattern (-depth
    |sin el|^sharpness). ``params``: the channel parameters (default: the calibrated ``afar_channel.json``)."""
    p = load_params() if params is None else params
    sh, pp, ff = p["shadowing"], p["pattern"], p["fast_fading"]
    out = {"exponent": float(p["path_loss"]["exponent"] if exponent is None else exponent),
           "sigma_s_db": float(sh["std_db"]), "corr_m": float(sh["corr_m"]), "sigma_w_db": float(ff["std_db"]),
           "tx_h": float(p.get("rover_height_m", 1.5) if tx_h is None else tx_h)}
    if pp.get("shape") == "power":
        out.update(pattern_depth_db=float(pp["depth_db"]), pattern_sharpness=float(pp["sharpness"]))
    return out


def dipole_db(el_rad):
    """Power gain (dB, 0 at the horizon) of a vertical half-wave dipole at elevation ``el_rad``: its null is
    straight up (and down). Clipped at -60 dB."""
    el = np.asarray(el_rad, float)
    c = np.maximum(np.cos(el), 1e-9)
    g = np.abs(np.cos(0.5 * np.pi * np.sin(el))) / c
    return 20.0 * np.log10(np.maximum(g, 1e-3))


def antenna_pattern_db(pp: dict, el_r, el_d):
    """Both vertical antennas' elevation patterns (dB, 0 at the horizon), the mean of the rover's (``el_r``,
    earth frame) and the drone's (``el_d``, body frame), for the ``pattern`` parameters ``pp``: shape "power"
    (fitted): ``-depth_db |sin el|^sharpness`` per end; shape "dipole": weight x a half-wave dipole's, floored
    at null_floor_db."""
    if pp.get("shape", "dipole") == "power":
        k = float(pp["sharpness"])
        return -0.5 * float(pp["depth_db"]) * (np.abs(np.sin(el_r)) ** k + np.abs(np.sin(el_d)) ** k)
    w = float(pp["weight"])
    floor = float(pp["null_floor_db"])
    return 0.5 * w * (np.maximum(dipole_db(el_r), floor) + np.maximum(dipole_db(el_d), floor))


def two_ray_db(hd, ht, hr, wavelength: float, eps_r: float, roughness_m: float = 0.0,
               polarization: str = "vertical"):
    """Two-ray interference (dB, relative to the direct ray alone): the ground-reflected ray with the Fresnel
    coefficient of a plane ground of relative permittivity ``eps_r`` (vertical or horizontal polarisation),
    reduced by the roughness (Rayleigh factor ``exp(-2 (k h_rms sin psi)^2)``) and by its longer path.
    ``hd``: horizontal distance (m), ``ht``, ``hr``: the two antennas' heights above the ground (m)."""
    hd = np.asarray(hd, float)
    d1 = np.sqrt(hd * hd + (ht - hr) ** 2)
    d2 = np.sqrt(hd * hd + (ht + hr) ** 2)
    sin_psi = (ht + hr) / np.maximum(d2, 1e-9)
    cos2 = 1.0 - sin_psi ** 2
    er = float(eps_r)
    root = np.sqrt(er - cos2)
    if polarization == "vertical":
        gam = (er * sin_psi - root) / (er * sin_psi + root)
    elif polarization == "horizontal":
        gam = (sin_psi - root) / (sin_psi + root)
    else:
        raise ValueError(f"polarization {polarization!r}: vertical or horizontal")
    k = 2 * np.pi / wavelength
    rough = np.exp(-2.0 * (k * float(roughness_m) * sin_psi) ** 2)
    ratio = gam * rough * d1 / np.maximum(d2, 1e-9)
    a = np.abs(1.0 + ratio * np.exp(-1j * k * (d2 - d1)))
    return 20.0 * np.log10(np.maximum(a, 1e-3))


class GaussianField:
    """A stationary Gaussian random field over the plane with exponential covariance
    ``std**2 * exp(-r / corr_m)``, drawn on a periodic ``n x n`` grid of spacing ``grid_m`` by circulant
    embedding (exact covariance at the nodes, up to the period ``n * grid_m``, which is many correlation
    distances) and interpolated bilinearly. Evaluation is O(1) per point and consistent: the same place
    always gets the same value. ``values2`` is a second field, independent of the first (the imaginary part
    of the same draw)."""

    def __init__(self, std: float, corr_m: float, rng: np.random.Generator, grid_m: float = 2.5, n: int = 512,
                 origin=(0.0, 0.0)):
        self.std = float(std)
        self.corr_m = float(corr_m)
        self.grid_m = float(grid_m)
        self.n = int(n)
        self.origin = (float(origin[0]), float(origin[1]))
        if self.std <= 0 or self.corr_m <= 0:
            self._z = np.zeros((2, self.n, self.n))
            return
        k = np.arange(self.n)
        k = np.minimum(k, self.n - k) * self.grid_m  # distance on the torus
        r = np.hypot(k[:, None], k[None, :])
        cov = np.exp(-r / self.corr_m)
        lam = np.fft.fft2(cov).real
        lam = np.maximum(lam, 0.0)  # tiny negative eigenvalues from the periodic wrap
        w = rng.standard_normal((self.n, self.n)) + 1j * rng.standard_normal((self.n, self.n))
        z = np.fft.fft2(np.sqrt(lam / (self.n * self.n)) * w)
        self._z = np.stack([z.real, z.imag])  # two independent unit-variance fields

    def _eval(self, which: int, e, n):
        e = np.asarray(e, float)
        n = np.asarray(n, float)
        x = (e - self.origin[0]) / self.grid_m
        y = (n - self.origin[1]) / self.grid_m
        x0 = np.floor(x)
        y0 = np.floor(y)
        fx = x - x0
        fy = y - y0
        i0 = x0.astype(np.int64) % self.n
        j0 = y0.astype(np.int64) % self.n
        i1 = (i0 + 1) % self.n
        j1 = (j0 + 1) % self.n
        z = self._z[which]
        v = ((1 - fx) * (1 - fy) * z[i0, j0] + fx * (1 - fy) * z[i1, j0]
             + (1 - fx) * fy * z[i0, j1] + fx * fy * z[i1, j1])
        return v

    def unit(self, e, n):
        """The unit-variance field at (e, n)."""
        return self._eval(0, e, n)

    def values(self, e, n):
        return self.std * self._eval(0, e, n)

    def values2(self, e, n):
        return self.std * self._eval(1, e, n)


def _norm_cdf(z):
    from scipy.special import ndtr
    return ndtr(z)


@dataclass
class FlightDraw:
    """What is drawn once per flight: the link budget, the power offset, the oscillator error."""

    link_db: float
    exponent: float
    power_offset_db: float
    ppm: float
    cfo_hz: float
    delay0_samples: float
    phase0: float


class LinkGeometry:
    """What every channel model shares (:class:`AfarChannel` and the plug-in models of ``sim/channels``): the
    geometry seen from the rover's antenna (``rover``: east, north m; ``rover_h``: its height), the code phase
    and the Doppler from the 3-D distance, and the receiver's noise level. Needs ``rover``, ``rover_h``,
    ``wavelength``, ``samp_rate``, ``draw`` (a :class:`FlightDraw`) and ``params["receiver"]``."""

    def geometry(self, e, n, alt):
        """Horizontal distance, 3-D distance and elevation angle (rad) of the drone seen from the rover."""
        de = np.asarray(e, float) - self.rover[0]
        dn = np.asarray(n, float) - self.rover[1]
        dz = np.asarray(alt, float) - self.rover_h
        hd = np.hypot(de, dn)
        d3 = np.maximum(np.hypot(hd, dz), 1.0)
        el = np.arctan2(dz, hd)
        return hd, d3, el

    def doppler_hz(self, t, e, n, alt):
        """Doppler shift (Hz) along a path sampled at times t: -(d range / dt) / wavelength."""
        _, d3, _ = self.geometry(e, n, alt)
        t = np.asarray(t, float)
        if t.size < 2:
            return np.zeros(t.shape)
        return -np.gradient(d3, t) / self.wavelength

    def delay_samples(self, t, e, n, alt, period: int = 65520):
        """Code phase (samples, fractional, within the period) of the pilot's arrival: the flight's start
        phase, the propagation delay and the drift from the sample-clock offset (same crystal as the
        carrier: ppm)."""
        _, d3, _ = self.geometry(e, n, alt)
        t = np.asarray(t, float)
        tau = self.draw.delay0_samples + d3 / C_LIGHT * self.samp_rate + self.draw.ppm * 1e-6 * self.samp_rate * t
        return np.mod(tau, period)

    @property
    def noise_dbfs(self) -> float:
        return float(self.params["receiver"]["noise_dbfs"])

    def elevations(self, e, n, alt, yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0):
        """(rover side, drone side) elevation angles (rad): the drone above the rover's horizon, and the rover
        below the drone's body horizon (its yaw, pitch and roll tilt it)."""
        de = np.asarray(e, float) - self.rover[0]
        dn = np.asarray(n, float) - self.rover[1]
        dz = np.asarray(alt, float) - self.rover_h
        hd = np.hypot(de, dn)
        el_r = np.arctan2(dz, hd)
        d = np.maximum(np.sqrt(de * de + dn * dn + dz * dz), 1e-6)
        ux, uy, uz = -de / d, -dn / d, -dz / d  # unit vector from the drone to the rover, ENU
        p = np.radians(np.asarray(pitch_deg, float))
        r = np.radians(np.asarray(roll_deg, float))
        y = np.radians(np.asarray(yaw_deg, float))
        # Body up axis in ENU: earth-up rotated by pitch (nose up) about the right wing, then by roll (right
        # wing down) about the nose: up = cos(r) (cos(p) z - sin(p) fwd) + sin(r) right.
        fx, fy = np.sin(y), np.cos(y)           # nose direction (yaw clockwise from north)
        rx_, ry_ = np.cos(y), -np.sin(y)        # right wing
        cu = np.cos(p) * np.cos(r)
        bx = -np.sin(p) * np.cos(r) * fx + np.sin(r) * rx_
        by = -np.sin(p) * np.cos(r) * fy + np.sin(r) * ry_
        cos_up = ux * bx + uy * by + uz * cu   # cosine between body-up and the direction to the rover
        el_d = np.arcsin(np.clip(-cos_up, -1.0, 1.0))
        return el_r, el_d


class AfarChannel(LinkGeometry):
    """The rover-to-drone channel of one simulated flight.

    ``rover``: (east, north) metres in ``frame`` (or use :meth:`from_latlon`); ``params``: a dict from
    :func:`load_params` (default: the calibrated JSON), or a path; ``overrides``: nested dict merged on top;
    ``seed``: int or Generator. Per-flight values are drawn from the fitted spread unless given: ``exponent``
    (path-loss exponent; the flights differ: 2.8..4.9), ``link_db`` (Ec/N0 at 1 m; drawn as the Ec/N0 at
    ``path_loss.ref_m`` = 100 m, which varies less between flights, plus the exponent's slope),
    ``power_offset_db``, ``ppm``. Every method takes arrays (ENU metres, degrees for angles)."""

    def __init__(self, rover=(0.0, 0.0), params=None, *, overrides: dict | None = None, seed=0,
                 frame=None, link_db: float | None = None, power_offset_db: float | None = None,
                 ppm: float | None = None, exponent: float | None = None):
        if params is None or isinstance(params, (str, Path)):
            params = load_params(params, overrides)
        else:
            params = _merge(_merge(DEFAULTS, params), overrides or {})
        self.params = params
        self.frame = AFAR_FIELD.frame if frame is None else frame
        self.rover = (float(rover[0]), float(rover[1]))
        self.rover_h = float(params["rover_height_m"])
        self.rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        self.seed = seed
        self.carrier_hz = float(params["carrier_hz"])
        self.samp_rate = float(params["samp_rate"])
        self.wavelength = C_LIGHT / self.carrier_hz
        pl = params["path_loss"]
        rx = params["receiver"]
        rng = self.rng
        # Draw in a fixed order so that a given seed always gives the same flight.
        u_link, u_off, u_ppm, u_d0, u_ph = rng.standard_normal(), rng.standard_normal(), rng.uniform(-1, 1), \
            rng.uniform(), rng.uniform()
        u_exp = rng.standard_normal()
        if exponent is None:
            exponent = pl["exponent"]
            if link_db is None and pl.get("exponent_std", 0.0) > 0:
                exponent = float(np.clip(pl["exponent"] + pl["exponent_std"] * u_exp, pl.get("exponent_min", 2.0),
                                         pl.get("exponent_max", 5.0)))
        if link_db is None:
            if "link_ref_db_mean" in pl:
                ref = float(pl.get("ref_m", 100.0))
                link_db = pl["link_ref_db_mean"] + pl["link_ref_db_std"] * u_link + 10 * exponent * np.log10(ref)
            else:
                link_db = pl["link_db_mean"] + pl["link_db_std"] * u_link
        if power_offset_db is None:
            power_offset_db = rx["power_offset_db_mean"] + rx["power_offset_db_std"] * u_off
        if ppm is None:
            ppm = rx["ppm_max"] * u_ppm
        self.draw = FlightDraw(link_db=float(link_db), exponent=float(exponent),
                               power_offset_db=float(power_offset_db), ppm=float(ppm),
                               cfo_hz=float(ppm) * 1e-6 * self.carrier_hz,
                               delay0_samples=float(u_d0) * 65520.0, phase0=2 * np.pi * float(u_ph))
        sh = params["shadowing"]
        gm, gn = sh.get("grid_m", 2.5), int(sh.get("grid_n", 512))
        origin = (self.rover[0] - 0.5 * gn * gm, self.rover[1] - 0.5 * gn * gm)
        self.shadow = GaussianField(1.0, sh["corr_m"], rng, gm, gn, origin=origin)
        self.block = GaussianField(1.0, sh.get("block_corr_m", sh["corr_m"]), rng, gm, gn, origin=origin)
        self.fast_seed = int(rng.integers(2**63 - 1))

    name = "afar"

    @classmethod
    def from_latlon(cls, lat: float, lon: float, **kw):
        frame = kw.get("frame") or AFAR_FIELD.frame
        e, n = frame.to_en(lat, lon)
        return cls((float(e), float(n)), **kw)

    @classmethod
    def from_config(cls, rover, *, seed=0, frame=None, params: dict | None = None, **draws):
        """The channel interface's constructor (``sim.channels.make_channel``): ``params`` (the config's
        ``channel`` section less ``model``) are overrides on the calibrated parameters; ``draws`` fix
        per-flight values (``link_db``, ``power_offset_db``, ``ppm``, ``exponent``)."""
        return cls(rover, overrides=params, seed=seed, frame=frame, **draws)

    # --- the parts, each in dB -----------------------------------------------------------------------------
    def path_loss_db(self, d3):
        return -10.0 * self.draw.exponent * np.log10(np.maximum(d3, 1.0))

    def pattern_db(self, e, n, alt, yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0):
        """Both antennas' elevation patterns (dB, 0 at the horizon), the mean of the rover's (earth frame) and
        the drone's (body frame). Shape "power" (fitted): -depth_db * |sin el|^sharpness per end, a null of
        depth_db straight up that opens at high elevation only; shape "dipole": weight x a half-wave
        dipole's, floored at null_floor_db."""
        el_r, el_d = self.elevations(e, n, alt, yaw_deg, pitch_deg, roll_deg)
        return antenna_pattern_db(self.params["pattern"], el_r, el_d)

    def ground_db(self, hd, alt):
        """Two-ray interference (dB, relative to the direct ray alone) for a vertical-polarised wave."""
        gp = self.params["ground"]
        if not gp.get("enabled", True):
            return np.zeros(np.broadcast(np.asarray(hd), np.asarray(alt)).shape)
        return two_ray_db(hd, np.maximum(np.asarray(alt, float), 0.1), self.rover_h, self.wavelength,
                          float(gp["eps_r"]), float(gp["roughness_m"]))

    def yaw_db(self, e, n, yaw_deg):
        """Gain (dB) from the drone's heading relative to the bearing to the rover (body blockage)."""
        hs = self.params["yaw"]["harmonics"]
        bearing = np.arctan2(self.rover[0] - np.asarray(e, float), self.rover[1] - np.asarray(n, float))
        phi = bearing - np.radians(np.asarray(yaw_deg, float))
        g = np.zeros(np.broadcast(phi).shape)
        for k, (a, b) in enumerate(hs, start=1):
            g = g + a * np.cos(k * phi) + b * np.sin(k * phi)
        return g

    def block_probability(self, el_deg, d3=None):
        """Probability that the line of sight is blocked at this elevation (deg) and 3-D distance (m; default:
        that of the search altitude): logistic, falling with elevation and rising with distance (the
        air-to-ground line-of-sight model fitted on the records)."""
        from scipy.special import expit
        sh = self.params["shadowing"]
        el = np.asarray(el_deg, float)
        if sh.get("block_db", 0.0) <= 0:
            return np.zeros(np.shape(el))
        if d3 is None:
            d3 = (AFAR_FIELD.search_alt_m - self.rover_h) / np.maximum(np.sin(np.radians(el)), 1e-3)
        logd = np.log10(np.maximum(np.asarray(d3, float), 1.0))
        return expit(sh["block_c0"] + sh["block_c1"] * (el - 30.0) / 10.0 + sh.get("block_c2", 0.0) * (logd - 2.0))

    def blocked(self, e, n, alt):
        """True where the line of sight is blocked: a second correlated field below the elevation-dependent
        threshold (the same place at the same altitude is always blocked or always clear)."""
        _, d3, el = self.geometry(e, n, alt)
        p = self.block_probability(np.degrees(el), d3)
        return _norm_cdf(self.block.unit(e, n)) < p

    def shadowing_db(self, e, n, alt=None):
        """The shadowing (dB) at the drone's position: clear line of sight: ``std_db`` x a correlated unit
        field; blocked: ``block_db`` lower, with ``block_std_db`` x the same field. ``alt`` (default the
        search altitude) sets the elevation, hence the chance of blockage. Same value on a revisit."""
        sh = self.params["shadowing"]
        alt = AFAR_FIELD.search_alt_m if alt is None else alt
        z = self.shadow.unit(e, n)
        b = self.blocked(e, n, alt)
        return np.where(b, -float(sh.get("block_db", 0.0)) + float(sh.get("block_std_db", sh["std_db"])) * z,
                        float(sh["std_db"]) * z)

    def shadowing_std_db(self, el_deg=None) -> float:
        """The shadowing's overall standard deviation (dB) at an elevation (deg; default: that of 40 m
        altitude at 100 m): the clear std, the blocked std and the blockage step mixed. For a Gaussian bound
        (issue 6) use this with :attr:`shadowing_corr_m`."""
        sh = self.params["shadowing"]
        if el_deg is None:
            el_deg = np.degrees(np.arctan2(AFAR_FIELD.search_alt_m - self.rover_h, 100.0))
        p = float(self.block_probability(el_deg))
        s1, s2, a = float(sh["std_db"]), float(sh.get("block_std_db", sh["std_db"])), float(sh.get("block_db", 0.0))
        return float(np.sqrt((1 - p) * s1 ** 2 + p * s2 ** 2 + p * (1 - p) * a * a))

    @property
    def shadowing_corr_m(self) -> float:
        return float(self.params["shadowing"]["corr_m"])

    def gaussian_equivalent(self, el_deg=None) -> dict:
        """This flight's channel as the Gaussian log-distance model a bound or an estimator assumes (the
        arguments of ``core.bound.position_crlb``): exponent, shadowing std (clear, blocked and the blockage
        step mixed, at ``el_deg``; default 40 m altitude 100 m out) and correlation distance, the
        reading-to-reading std (fast fading while moving) and the rover's antenna height. What it leaves out:
        the blockage's bimodality, the null, the noise floor's censoring, saturation."""
        return {"exponent": self.draw.exponent, "sigma_s_db": self.shadowing_std_db(el_deg),
                "corr_m": self.shadowing_corr_m, "sigma_w_db": float(self.params["fast_fading"]["std_db"]),
                "tx_h": self.rover_h}

    def mean_db(self, e, n, alt, yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0):
        """Ec/N0 (dB) without shadowing or fast fading: path loss, patterns, ground reflection, heading."""
        hd, d3, _ = self.geometry(e, n, alt)
        return (self.draw.link_db + self.path_loss_db(d3) + self.pattern_db(e, n, alt, yaw_deg, pitch_deg, roll_deg)
                + self.ground_db(hd, alt) + self.yaw_db(e, n, yaw_deg))

    def ecn0_db(self, e, n, alt, yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0, t=None):
        """Ec/N0 (dB) of the pilot at the drone, before the receiver (no fast fading). ``t`` (the times, the
        channel interface's argument) is not used: this channel does not change in time."""
        return self.mean_db(e, n, alt, yaw_deg, pitch_deg, roll_deg) + self.shadowing_db(e, n, alt)

    def bound_model(self) -> dict:
        """The Gaussian part of this flight's channel, for the Cramér-Rao bound: the drawn exponent, the clear
        line-of-sight shadowing (std, correlation), the per-reading spread while moving, the rover antenna's
        height and the antenna pattern (-depth |sin el|^sharpness). Blockage, censoring and saturation, which
        only make the twin harder, are left out, so the bound stays a lower bound."""
        return bound_model(self.params, exponent=self.draw.exponent, tx_h=self.rover_h)

    def describe(self) -> dict:
        """The flight's drawn values and the main parameters (for logs)."""
        d = self.draw
        return {"rover_e": self.rover[0], "rover_n": self.rover[1], "link_db": d.link_db,
                "power_offset_db": d.power_offset_db, "ppm": d.ppm, "cfo_hz": d.cfo_hz,
                "shadow_std_db": self.shadowing_std_db(), "shadow_corr_m": self.shadowing_corr_m,
                "exponent": d.exponent}
