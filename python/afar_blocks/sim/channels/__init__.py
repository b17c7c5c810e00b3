"""Plug-in channel models for both twins: the interface, the registry of shipped models, and the checks.

The interface (what the reading-level twin ``ReadingTwin`` and the IQ-level twin ``IqTwin`` ask of a channel)
--------------------------------------------------------------------------------------------------------------
A channel is the rover-to-drone link of ONE simulated flight. It is built from the rover's position and the
mission's seed, draws whatever random state it needs (a shadowing field, a link budget ...) from that seed at
construction, and is then evaluated many times, always on whole arrays:

- ``ecn0_db(e, n, alt, yaw_deg, pitch_deg, roll_deg, t=None) -> ndarray``: the received pilot's power as
  Ec/N0 (dB: the pilot's chip energy over the noise density, i.e. its power over the noise in the 125 kHz chip
  band) at the receiver's input, for drone positions ``e, n`` (ENU metres of ``AFAR_FIELD.frame``), ``alt``
  (m above the rover's ground), attitude (degrees) and times ``t`` (s on the mission clock). Arrays of any
  equal (or broadcastable) shape; the result has their broadcast shape and is finite everywhere. The IQ twin
  asks for a whole chunk (knots every 2 ms), the reading twin for a second of readings (~31).
- the rest of what the sounder needs comes from :class:`~afar_blocks.sim.channel.LinkGeometry` (a base of
  every model): the code phase (``delay_samples``: start phase + propagation delay + clock drift), the Doppler,
  and the per-flight draw ``draw`` (:class:`~afar_blocks.sim.channel.FlightDraw`: ``cfo_hz``, ``ppm``,
  ``delay0_samples``, ``phase0``, ``power_offset_db``); the amplitude is ``noise_dbfs + ecn0_db`` (the twins
  scale it). The receiver (thermal noise, I/Q clipping, interference spells, fast fading, the sounder's
  constants) is ``params["receiver"]``, ``params["fast_fading"]``, ``params["sounder"]``: the B210's as
  calibrated (``afar_channel.json``) unless a model's parameters say otherwise.
- ``bound_model() -> dict``: the Gaussian log-distance model closest to this channel (arguments of
  ``core.bound.position_crlb``), for the Cramér-Rao bound of ``afar_bench closed-loop``;
  ``gaussian_equivalent()`` and ``describe()`` for the logs.

Write a model by subclassing :class:`ChannelModel` (it draws the receiver's per-flight values in a fixed
order, then calls your :meth:`ChannelModel.setup` with the generator for your own) and overriding ``ecn0_db``;
give it as ``module:Class`` (``afar_sim --channel mypkg.mymod:MyChannel``, ``afar_bench closed-loop --channel
...``, or ``channel: {model: mypkg.mymod:MyChannel, ...parameters}`` in the config). Its parameters are the
config's ``channel`` section less ``model``, merged over the class's ``DEFAULTS``.

Shipped models (``CHANNELS``): ``afar`` (the default: the twin calibrated on the four testbed flights,
``sim/channel.py``), ``free-space-clipping`` (fitted on AERPAW's emulator flight), ``two-ray`` (direct and
ground-reflected rays, antenna pattern, log-normal shadowing) and ``field`` (a gridded map from a file).
"""
from __future__ import annotations

import copy
import importlib

import numpy as np

from ..channel import AfarChannel, FlightDraw, LinkGeometry, _merge, load_params

CHANNELS = {
    "afar": "afar_blocks.sim.channel:AfarChannel",
    "free-space-clipping": "afar_blocks.sim.channels.free_space:FreeSpaceClipping",
    "two-ray": "afar_blocks.sim.channels.two_ray:TwoRay",
    "field": "afar_blocks.sim.channels.field:FieldMap",
}
DEFAULT_CHANNEL = "afar"
# What a plug-in model inherits from the calibrated twin: the carrier, the rover's antenna height, the receiver.
RECEIVER_KEYS = ("carrier_hz", "samp_rate", "chip_rate", "rover_height_m", "receiver", "fast_fading", "sounder")


class ChannelError(ValueError):
    """A channel model that cannot be found, built, or that returned something other than finite Ec/N0 of the
    asked shape. The message names the model."""


def channel_name(ch) -> str:
    return str(getattr(ch, "name", None) or type(ch).__name__)


def resolve_channel(spec):
    """The channel class for a registered name (``CHANNELS``) or an importable ``module:Class`` path; a class
    is returned as it is."""
    if spec is None or spec == "":
        spec = DEFAULT_CHANNEL
    if isinstance(spec, type):
        cls = spec
        label = cls.__name__
    else:
        label = str(spec)
        path = CHANNELS.get(label, label)
        if ":" not in path:
            raise ChannelError(f"unknown channel model {label!r}: a name ({', '.join(CHANNELS)}) or an importable "
                               "module:Class")
        mod_name, _, cls_name = path.partition(":")
        try:
            mod = importlib.import_module(mod_name)
        except ImportError as exc:
            raise ChannelError(f"channel model {label!r}: cannot import module {mod_name!r} ({exc})") from exc
        cls = getattr(mod, cls_name, None)
        if cls is None:
            raise ChannelError(f"channel model {label!r}: module {mod_name!r} has no {cls_name!r}")
    if not isinstance(cls, type) or not callable(getattr(cls, "ecn0_db", None)):
        raise ChannelError(f"channel model {label!r}: {cls!r} is not a channel class (it needs an ecn0_db method; "
                           "subclass afar_blocks.sim.channels.ChannelModel)")
    return cls


def split_config(section) -> tuple:
    """(model, parameters) from a config's ``channel`` section (a dict with ``model`` and the parameters), a
    bare name/path string, or None (the default model)."""
    if section is None:
        return DEFAULT_CHANNEL, {}
    if isinstance(section, str):
        return section or DEFAULT_CHANNEL, {}
    if not isinstance(section, dict):
        raise ChannelError(f"channel section must be a mapping with 'model' and its parameters, not {section!r}")
    params = dict(section)
    return params.pop("model", None) or DEFAULT_CHANNEL, params


def make_channel(spec=None, rover=(0.0, 0.0), *, seed=0, frame=None, params: dict | None = None, **draws):
    """One flight's channel: model ``spec`` (name, ``module:Class``, a class, or a config section dict with
    ``model``), rover at ``rover`` (east, north m), per-flight draws from ``seed``, the model's ``params``.
    ``draws`` fix per-flight values where the model has them (``link_db``, ``power_offset_db``, ``ppm``).
    Probes the model once at the rover's surroundings, so a model that gives NaN or the wrong shape is named
    now rather than mid-mission."""
    if isinstance(spec, dict):
        spec, p2 = split_config(spec)
        params = _merge(p2, params or {})
    cls = resolve_channel(spec)
    label = spec if isinstance(spec, str) and spec else cls.__name__
    make = getattr(cls, "from_config", None)
    try:
        if make is not None:
            ch = make(rover, seed=seed, frame=frame, params=params or None, **draws)
        else:
            ch = cls(rover, seed=seed, frame=frame, params=params or None, **draws)
    except ChannelError:
        raise
    except (TypeError, ValueError, KeyError, OSError) as exc:
        raise ChannelError(f"channel model {label!r}: cannot build it ({type(exc).__name__}: {exc})") from exc
    for attr in ("rover", "rover_h", "draw", "params", "fast_seed", "wavelength"):
        if not hasattr(ch, attr):
            raise ChannelError(f"channel model {label!r}: has no {attr!r} (subclass "
                               "afar_blocks.sim.channels.ChannelModel)")
    if not getattr(ch, "name", None):
        ch.name = label
    r = ch.rover
    probe = (np.array([r[0], r[0] + 50.0, r[0] - 120.0]), np.array([r[1], r[1] - 80.0, r[1] + 30.0]),
             np.array([40.0, 20.0, 100.0]))
    ecn0(ch, *probe, np.zeros(3), np.zeros(3), np.zeros(3), t=np.zeros(3))
    return ch


def ecn0(channel, e, n, alt, yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0, *, t=None) -> np.ndarray:
    """``channel.ecn0_db(...)``, checked: the broadcast shape of the positions and finite wherever the inputs
    are, or a :class:`ChannelError` naming the model (what the twins call)."""
    shape = np.broadcast(np.asarray(e), np.asarray(n), np.asarray(alt)).shape
    try:
        v = channel.ecn0_db(e, n, alt, yaw_deg, pitch_deg, roll_deg, t=t)
    except TypeError as exc:
        if "'t'" not in str(exc):
            raise
        v = channel.ecn0_db(e, n, alt, yaw_deg, pitch_deg, roll_deg)  # a model without the time argument
    try:
        v = np.asarray(v, float)
    except (TypeError, ValueError) as exc:
        raise ChannelError(f"channel model {channel_name(channel)!r}: ecn0_db returned {type(v).__name__}, not "
                           "numbers") from exc
    if v.shape != shape:
        if v.ndim == 0 or v.size == 1:
            v = np.broadcast_to(v.reshape(()), shape).astype(float)  # a constant channel
        else:
            raise ChannelError(f"channel model {channel_name(channel)!r}: ecn0_db returned shape {v.shape} for "
                               f"positions of shape {shape}")
    # the model's fault only where its inputs were finite (a NaN attitude in, e.g. no heading yet on the ground,
    # gives NaN out as it always did)
    inputs_ok = np.ones(shape, bool)
    for x in (e, n, alt, yaw_deg, pitch_deg, roll_deg):
        inputs_ok &= np.broadcast_to(np.isfinite(np.asarray(x, float)), shape)
    bad = ~np.isfinite(v) & inputs_ok
    if bad.any():
        i = int(np.flatnonzero(bad.ravel())[0])
        eb, nb, ab = (np.broadcast_to(np.asarray(x, float), shape).ravel()[i] for x in (e, n, alt))
        raise ChannelError(f"channel model {channel_name(channel)!r}: ecn0_db returned {v.ravel()[i]} at "
                           f"{int(bad.sum())} of {v.size} positions (first at e={eb:.1f} n={nb:.1f} alt={ab:.1f} m)")
    return v


class ChannelModel(LinkGeometry):
    """Base of the plug-in models. ``rover``: (east, north) m; ``seed``: int or Generator; ``frame``; ``params``:
    merged over the class's ``DEFAULTS``, which are merged over the calibrated receiver (``RECEIVER_KEYS`` of
    ``afar_channel.json``). Draws, in this order: the stream's power offset (``receiver.power_offset_db_mean``
    +- ``_std``), the oscillator's ppm (uniform +-``receiver.ppm_max``), the code's and the carrier's start
    phases; then :meth:`setup` (the model's own draws); then the seed of the fast fading."""

    name = None  # set by make_channel to the name or module:Class it was asked by, unless the class says
    DEFAULTS: dict = {}

    def __init__(self, rover=(0.0, 0.0), *, seed=0, frame=None, params: dict | None = None,
                 power_offset_db: float | None = None, ppm: float | None = None, link_db: float | None = None):
        from ...core.field import AFAR_FIELD
        base = load_params()
        base = {k: copy.deepcopy(base[k]) for k in RECEIVER_KEYS if k in base}
        self.params = _merge(_merge(base, self.DEFAULTS), params or {})
        p = self.params
        self.frame = AFAR_FIELD.frame if frame is None else frame
        self.rover = (float(rover[0]), float(rover[1]))
        self.rover_h = float(p["rover_height_m"])
        self.carrier_hz = float(p["carrier_hz"])
        self.samp_rate = float(p["samp_rate"])
        self.wavelength = 299_792_458.0 / self.carrier_hz
        self.seed = seed
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        self.rng = rng
        rx = p["receiver"]
        u_off, u_ppm, u_d0, u_ph = rng.standard_normal(), rng.uniform(-1, 1), rng.uniform(), rng.uniform()
        if power_offset_db is None:
            power_offset_db = float(rx["power_offset_db_mean"]) + float(rx["power_offset_db_std"]) * u_off
        if ppm is None:
            ppm = float(rx["ppm_max"]) * u_ppm
        self._link_fixed = link_db
        own = self.setup(rng) or {}
        self.draw = FlightDraw(link_db=float(own.get("link_db", np.nan)), exponent=float(own.get("exponent", 2.0)),
                               power_offset_db=float(power_offset_db), ppm=float(ppm),
                               cfo_hz=float(ppm) * 1e-6 * self.carrier_hz, delay0_samples=float(u_d0) * 65520.0,
                               phase0=2 * np.pi * float(u_ph))
        self.fast_seed = int(rng.integers(2**63 - 1))

    @classmethod
    def from_latlon(cls, lat: float, lon: float, **kw):
        from ...core.field import AFAR_FIELD
        frame = kw.get("frame") or AFAR_FIELD.frame
        e, n = frame.to_en(lat, lon)
        return cls((float(e), float(n)), **kw)

    def setup(self, rng: np.random.Generator) -> dict:
        """The model's per-flight draws (override): return ``link_db`` (Ec/N0 at 1 m, for the logs) and
        ``exponent`` (the log-distance slope closest to the model, for the bound) where they mean something."""
        return {}

    def ecn0_db(self, e, n, alt, yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0, t=None):
        raise NotImplementedError(f"{type(self).__name__}.ecn0_db")

    def shadowing_std_db(self, el_deg=None) -> float:
        return float(self.params.get("shadowing", {}).get("std_db", 0.0))

    @property
    def shadowing_corr_m(self) -> float:
        return float(self.params.get("shadowing", {}).get("corr_m", 1.0))

    def bound_model(self) -> dict:
        """The log-distance Gaussian model for the Cramér-Rao bound: the flight's exponent, the shadowing's std
        and correlation (none: 0 dB), the per-reading spread and the rover antenna's height; the antenna
        pattern where the model has the fitted power-law one."""
        sh = self.params.get("shadowing", {})
        out = {"exponent": float(self.draw.exponent), "sigma_s_db": float(sh.get("std_db", 0.0)),
               "corr_m": float(sh.get("corr_m", 1.0)), "sigma_w_db": float(self.params["fast_fading"]["std_db"]),
               "tx_h": float(self.rover_h)}
        pp = self.params.get("pattern")
        if pp and pp.get("shape") == "power" and pp.get("enabled", True):
            out.update(pattern_depth_db=float(pp["depth_db"]), pattern_sharpness=float(pp["sharpness"]))
        return out

    def gaussian_equivalent(self, el_deg=None) -> dict:
        b = self.bound_model()
        return {"exponent": b["exponent"], "sigma_s_db": b["sigma_s_db"], "corr_m": b["corr_m"],
                "sigma_w_db": b["sigma_w_db"], "tx_h": b["tx_h"]}

    def describe(self) -> dict:
        d = self.draw
        return {"model": channel_name(self), "rover_e": self.rover[0], "rover_n": self.rover[1], "link_db": d.link_db,
                "power_offset_db": d.power_offset_db, "ppm": d.ppm, "cfo_hz": d.cfo_hz, "exponent": d.exponent}


__all__ = ["CHANNELS", "DEFAULT_CHANNEL", "ChannelError", "ChannelModel", "AfarChannel", "make_channel",
           "resolve_channel", "split_config", "ecn0", "channel_name"]
