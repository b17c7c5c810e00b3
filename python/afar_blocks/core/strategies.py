"""Search strategies for the mission controller: a radio map and a planner working together, or a sweep.

- ``paper``: the published method (DESIGN.md): the scikit-learn GP radio map and the UCB planner, 6-s hover
  samples judged by the variance of quality, the auxiliary circle.
- ``default``: ours: the transmitter posterior (physics mean, correlated shadowing, censored and saturated
  samples as bounds) and the information planner, samples taken all along the path.
- ``lawnmower``: a plain sweep of the drone box (lanes ``lane_m`` apart), continuous sampling, and the
  log-distance maximum-likelihood estimate (exponent 2): the baseline a careful engineer would fly.

:func:`make_strategy` builds one from a preset name and a config dict whose sections override any parameter:
``{"map": {...}, "planner": {...}, "strategy": {...}, "filter": {...}, "mission": {...}}`` (the filter and
mission sections are read by whoever builds those; :func:`filter_preset_for` says which filter preset goes
with each strategy).
"""
from __future__ import annotations

import math
import threading

import numpy as np

from .baselines import mle_logdistance, samples_arrays
from .credible import posterior_credible
from .field import AFAR_FIELD, Field
from .geodesy import distance_m
from .mission import Leg, Strategy
from .planner import make_planner
from .radio_map import BackgroundRefit, PhysicsRadioMap, make_radio_map

PRESETS = ("default", "paper", "lawnmower")


def filter_preset_for(preset: str) -> str:
    return "paper" if preset == "paper" else "default"


def _leg(target: dict) -> Leg:
    return Leg(float(target["lat"]), float(target["lon"]), float(target["alt_m"]),
               float(target.get("heading_deg", math.nan)), float(target.get("hover_s", 0.0)),
               str(target.get("reason", "")), float(target.get("speed_mps", math.nan)),
               float(target.get("replan_s", 0.0)))


class RadioMapStrategy(Strategy):
    """A radio map (``make_radio_map``) steered by a planner (``make_planner``).

    ``replan_s``: for continuous sampling, ask the planner again after this long on a leg even if the drone
    is not there yet (the posterior moves as samples come in). ``refit_every``: refit the map's
    hyperparameters every that many measured samples (default map only; 0 = never); in ``background`` they are
    refitted in a thread and swapped in (the GNU Radio block), otherwise synchronously (deterministic
    Monte Carlo)."""

    def __init__(self, preset: str = "default", config: dict | None = None, field: Field = AFAR_FIELD,
                 background: bool = False):
        cfg = dict(config or {})
        st = dict(cfg.get("strategy") or {})
        known = {"replan_s", "refit_every", "name"}
        bad = sorted(set(st) - known)
        if bad:
            raise ValueError(f"unknown strategy option(s): {', '.join(bad)} (known: {', '.join(sorted(known))})")
        self.name = st.get("name", preset)
        self.preset = preset
        self.field = field
        self.map = make_radio_map(preset, cfg.get("map"), field)
        self.planner = make_planner(preset, cfg.get("planner"), field)
        self.sampling = "hover" if preset == "paper" else "continuous"
        self.replan_s = float(st.get("replan_s", 0.0 if preset == "paper" else 12.0))
        self.refit_every = int(st.get("refit_every", 0 if preset == "paper" else 150))
        self.background = bool(background)
        self.lock = threading.RLock()
        self._refit = BackgroundRefit(self) if background else None
        self.samples = []
        self.events = []
        self._measured_at_refit = 0
        self.refits = 0

    def add_sample(self, sample: dict) -> None:
        with self.lock:
            self.samples.append(sample)
            self.map.add_sample(sample)
        self._maybe_refit()

    def _maybe_refit(self):
        if not self.refit_every or not isinstance(self.map, PhysicsRadioMap):
            return
        n = self.map.n_measured
        if n - self._measured_at_refit < self.refit_every:
            return
        self._measured_at_refit = n
        self.refits += 1
        if self._refit is not None:
            self._refit.start()
        else:
            with self.lock:
                self.map = self.map.refit_hyper()

    def next_leg(self, drone: dict, t_mission: float) -> Leg | None:
        with self.lock:
            target, events = self.planner.next_target(self.map, drone, t_mission, {"samples": self.samples})
        for ev in events or ():
            self.events.append(dict(ev, t_mission=t_mission))
        if target is None:
            return None
        leg = _leg(target)
        if self.sampling == "continuous" and not leg.replan_s:
            leg.replan_s = self.replan_s
        return leg

    def estimate(self, t_mission: float) -> dict:
        with self.lock:
            return self.map.estimate()

    def snapshot(self, t_mission: float) -> dict | None:
        with self.lock:
            pred = self.map.predict("rover")
            cred = posterior_credible(self.map) if pred is not None else None
        if pred is None:
            return None
        msg = _map_message(t_mission, self.field.rover_box, pred, self.map)
        if msg is not None and cred is not None:
            msg["credible"] = cred  # the posterior's HPD levels, for the monitor's 50/90 % regions
        return msg

    def state(self) -> dict:
        return {"preset": self.preset, "samples": len(self.samples), "refits": self.refits,
                "events": len(self.events)}


def _map_message(t_mission, box, pred, radio_map) -> dict | None:
    """A coarse ``map`` message (rows south to north) from a map's prediction on a box."""
    mu = sigma = None
    if isinstance(pred, dict):
        mu, sigma = pred.get("mu"), pred.get("sigma")
    elif isinstance(pred, (tuple, list)) and len(pred) >= 2:
        mu, sigma = pred[0], pred[1]
    if mu is None:
        return None
    mu = np.asarray(mu, float)
    sigma = np.asarray(sigma, float) if sigma is not None else np.full(mu.shape, np.nan)
    if mu.ndim != 2:
        return None
    step = max(1, int(math.ceil(mu.shape[0] / 50)))
    mu, sigma = mu[::step, ::step], sigma[::step, ::step]
    return {"t_mission": float(t_mission), "box": box.as_dict(), "quantity": "power_db",
            "mu": np.round(mu, 2).tolist(), "sigma": np.round(sigma, 2).tolist()}


def lawnmower_legs(field: Field = AFAR_FIELD, lane_m: float = 40.0, margin_m: float | None = None,
                   start=None) -> list[tuple[float, float]]:
    """The corners of a boustrophedon sweep of the drone box less the margin: east-west lanes ``lane_m`` apart,
    from the lane nearest ``start`` (lat, lon; default the launch point)."""
    m = field.margin_m + 1.0 if margin_m is None else margin_m
    box = field.drone_box.shrunk(m)
    f = field.frame
    e0, n0 = (float(v) for v in f.to_en(box.lat_min, box.lon_min))
    e1, n1 = (float(v) for v in f.to_en(box.lat_max, box.lon_max))
    k = max(1, int(math.floor((n1 - n0) / lane_m)))
    lanes = np.linspace(n0, n1, k + 1)
    sl = start if start is not None else field.launch
    se, sn = (float(v) for v in f.to_en(*sl))
    if abs(sn - n1) < abs(sn - n0):
        lanes = lanes[::-1]
    east_first = abs(se - e1) < abs(se - e0)
    pts = []
    for i, n in enumerate(lanes):
        a, b = (e1, e0) if (i % 2 == 0) == east_first else (e0, e1)
        pts += [(a, n), (b, n)]
    out = []
    for e, n in pts:
        lat, lon = f.to_latlon(e, n)
        out.append((float(lat), float(lon)))
    return out


class LawnmowerStrategy(Strategy):
    """A sweep of the drone box with the log-distance ML estimate (exponent 2) on the measured samples."""

    sampling = "continuous"

    def __init__(self, config: dict | None = None, field: Field = AFAR_FIELD):
        st = dict((config or {}).get("strategy") or {})
        known = {"lane_m", "exponent", "grid_m", "name", "alt_m"}
        bad = sorted(set(st) - known)
        if bad:
            raise ValueError(f"unknown lawnmower option(s): {', '.join(bad)} (known: {', '.join(sorted(known))})")
        self.name = st.get("name", "lawnmower")
        self.field = field
        self.lane_m = float(st.get("lane_m", 40.0))
        self.exponent = float(st.get("exponent", 2.0))
        self.grid_m = float(st.get("grid_m", 2.5))
        self.alt_m = float(st.get("alt_m", field.search_alt_m))
        self.samples = []
        self._legs = None
        self._cache = (-1, None)

    def start(self, mission) -> None:
        d = mission._drone()
        start = (d["lat"], d["lon"]) if math.isfinite(d.get("lat", math.nan)) else None
        self._legs = lawnmower_legs(self.field, self.lane_m, start=start)

    def add_sample(self, sample: dict) -> None:
        self.samples.append(sample)

    def next_leg(self, drone: dict, t_mission: float) -> Leg | None:
        if self._legs is None:
            self._legs = lawnmower_legs(self.field, self.lane_m)
        if not self._legs:  # swept: go over it again
            self._legs = lawnmower_legs(self.field, self.lane_m, start=(drone.get("lat"), drone.get("lon"))
                                        if math.isfinite(drone.get("lat", math.nan)) else None)
        lat, lon = self._legs.pop(0)
        return Leg(lat, lon, self.alt_m, math.nan, 0.0, "lawnmower")

    def estimate(self, t_mission: float) -> dict:
        n = len(self.samples)
        if self._cache[0] == n:
            return self._cache[1]
        e, n_, alt, p = samples_arrays(self.samples, self.field)
        est = mle_logdistance(e, n_, alt, p, self.field, exponent=self.exponent, grid_m=self.grid_m)
        out = {"lat": est["lat"], "lon": est["lon"], "sigma_m": math.nan, "n": est.get("n", 0)}
        self._cache = (n, out)
        return out


class WaypointStrategy(LawnmowerStrategy):
    """A fixed list of (lat, lon, alt_m) waypoints flown in order and again from the start until the mission
    ends (a calibration flight: core/calibration.py), with the lawnmower's estimate. Every waypoint must be one
    the autopilot may be sent (``Field.safe_target``)."""

    def __init__(self, waypoints, field: Field = AFAR_FIELD, name: str = "waypoints"):
        super().__init__({"strategy": {"name": name}}, field)
        self.waypoints = [tuple(float(v) for v in w) for w in waypoints]
        if not self.waypoints:
            raise ValueError("a waypoint strategy needs at least one waypoint")
        bad = [w for w in self.waypoints if len(w) != 3 or not field.safe_target(*w)]
        if bad:
            raise ValueError(f"waypoints outside the drone box or the altitude limits: {bad[:3]}")
        self._i = 0

    def start(self, mission) -> None:
        self._i = 0

    def next_leg(self, drone: dict, t_mission: float) -> Leg | None:
        lat, lon, alt = self.waypoints[self._i % len(self.waypoints)]
        self._i += 1
        return Leg(lat, lon, alt, math.nan, 0.0, self.name)


def make_strategy(preset: str = "default", config: dict | None = None, field: Field = AFAR_FIELD,
                  background: bool = False) -> Strategy:
    if preset not in PRESETS:
        raise ValueError(f"unknown strategy preset {preset!r} (have {', '.join(PRESETS)})")
    if preset == "lawnmower":
        return LawnmowerStrategy(config, field)
    return RadioMapStrategy(preset, config, field, background=background)
