"""Where to fly next: the published Bayesian-optimisation planner ("paper") and ours ("default").

Both are driven by the mission controller the same way::

    planner = make_planner("default")                 # or "paper", with a dict of overrides
    target, events = planner.next_target(radio_map, drone, t_mission, history)

``drone`` is a dict with lat, lon, alt_m (a telemetry message will do); ``t_mission`` is seconds since takeoff;
``history`` is optional: ``{"samples": [...]}`` (the sample dicts so far; the paper preset counts accepted and
rejected ones from it). ``target`` is a DESIGN.md target dict (lat, lon, alt_m, heading_deg, speed_mps, reason)
plus ``hover_s`` (how long to hover and sample there: the mission asks the sample filter for it; 0 = keep
flying, continuous sampling); ``events`` is a list of dicts such as ``{"event": "aux_circle", "trigger": ...}``.

Every target returned lies inside the drone box less the field's margin and within its altitude limits: it goes
through :meth:`Planner.safe` (clip, and the box centre for anything non-finite), whatever the map says.

Paper preset (:class:`PaperPlanner`), as the team flew it (DESIGN.md): a first 6-s hover sample facing
north-west (315 degrees), the three fixed waypoints, then the argmax over the drone-box grid of
UCB = mu + 0.5^n sigma (n accepted samples), steps of 10..30 m (a longer step is cut to 30 m, a shorter one
nudged 10 m toward a random grid point), and the auxiliary circle (r = 50 m, 18 points around the estimate,
clipped to the box) when the 9-minute mark is reached, the estimate is within 20 m of the drone, 5
consecutive estimates lie within 20 m of each other after 3 minutes, 3 nudges came in a row, or 10 samples
have been rejected.

Default preset (:class:`InfoPlanner`): aims at the transmitter position itself. For candidate targets on the
drone-box grid it scores the expected information about the transmitter's position that the samples taken on
the way there would bring, per second of flight: with the posterior's most probable positions as particles
(weights w_k) and each one's predicted sample power mu_k(x) (its physical mean plus the shadowing kriged from
the samples so far), a sample at x carries about ``0.5 log(1 + Var_w[mu_k(x)] / v(x))`` nats, v(x) the
predictive variance of the sample. The particles disagree most where the predicted power changes fastest with
the transmitter's position: on a ring of radius ~h around the estimate (the slope of the log-distance law
and the edge of the antenna null), and on the box edge nearest to posterior mass that lies outside the drone
box (the north edge, for the rover box's northern strip). The drone flies there and samples all the way.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np

from .field import AFAR_FIELD, Field
from .geodesy import distance_m

PAPER_WAYPOINTS = ((35.727753, -78.696723), (35.727764, -78.697129), (35.728132, -78.696719))


@dataclass(frozen=True)
class PlannerConfig:
    preset: str = "default"
    alt_m: float | None = None          # None: the field's search altitude
    speed_mps: float = 5.0
    # paper
    first_heading_deg: float = 315.0
    waypoints: tuple = PAPER_WAYPOINTS
    hover_s: float = 6.0
    beta_base: float = 0.5
    step_min_m: float = 10.0
    step_max_m: float = 30.0
    nudge_m: float = 10.0
    circle_r_m: float = 50.0
    circle_n: int = 18
    aux_time_s: float = 540.0
    aux_near_m: float = 20.0
    aux_consec: int = 5
    aux_consec_m: float = 20.0
    aux_consec_after_s: float = 180.0
    aux_nudges: int = 3
    aux_rejects: int = 10
    # default
    n_particles: int = 100
    particle_temper: float = 1.0        # draw the particles from posterior^(1/temper): > 1 explores more
    target_stride: int = 2              # every k-th node of the map's drone grid is a candidate target
    min_step_m: float = 15.0
    horizon_m: float = 100.0            # a farther target is cut to this distance along its direction
    path_step_m: float = 10.0
    overhead_s: float = 4.0
    keep_ratio: float = 0.8             # keep the current target while it scores >= keep_ratio x the best
    explore_mix: float = 0.5            # share of the particles drawn from the posterior^(1/explore_temper)
    explore_temper: float = 4.0         # (the rival modes a confident peak hides keep particles: see InfoPlanner)
    alt_choices: tuple = ()             # altitudes (m) the default may fly (empty: alt_m only), within the limits
    climb_mps: float = 2.5              # vertical speed for the time of a leg that changes altitude
    alt_gate: float = 0.0               # alt_choices only while this share of the particles' weight lies
                                        # outside the drone box (0: always)
    seed: int = 0

    def __post_init__(self):
        for name in ("speed_mps", "hover_s", "step_min_m", "step_max_m", "nudge_m", "circle_r_m", "path_step_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"planner {name} must be a positive number, got {v!r}")
        if self.step_min_m > self.step_max_m:
            raise ValueError("step_min_m must not exceed step_max_m")
        if self.circle_n < 3 or self.n_particles < 2 or self.target_stride < 1:
            raise ValueError("circle_n >= 3, n_particles >= 2 and target_stride >= 1 are required")
        if not 0.0 <= self.explore_mix <= 1.0:
            raise ValueError(f"explore_mix must be in [0, 1], got {self.explore_mix!r}")
        for name in ("explore_temper", "particle_temper", "climb_mps"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"planner {name} must be a positive number, got {v!r}")
        try:
            alts = [float(a) for a in self.alt_choices]
        except (TypeError, ValueError):
            raise ValueError(f"alt_choices must be a list of altitudes in metres, got {self.alt_choices!r}") from None
        if not all(math.isfinite(a) for a in alts):
            raise ValueError(f"alt_choices must be finite altitudes, got {self.alt_choices!r}")

    def as_dict(self) -> dict:
        return asdict(self)


PLANNER_PRESETS = {"default": {"preset": "default"}, "paper": {"preset": "paper"}}


def planner_config(preset: str = "default", overrides: dict | None = None) -> PlannerConfig:
    if preset not in PLANNER_PRESETS:
        raise ValueError(f"unknown planner preset {preset!r} (have {', '.join(PLANNER_PRESETS)})")
    cfg = dict(PLANNER_PRESETS[preset])
    if overrides:
        known = {f.name for f in fields(PlannerConfig)}
        bad = sorted(set(overrides) - known)
        if bad:
            raise ValueError(f"unknown planner option(s): {', '.join(bad)}")
        cfg.update({k: (tuple(tuple(x) if isinstance(x, list) else x for x in v) if isinstance(v, list) else v)
                    for k, v in overrides.items()})
    return PlannerConfig(**cfg)


def make_planner(preset: str = "default", overrides: dict | None = None, field: Field = AFAR_FIELD):
    cfg = planner_config(preset, overrides)
    return PaperPlanner(cfg, field) if cfg.preset == "paper" else InfoPlanner(cfg, field)


def _bearing_deg(lat0, lon0, lat1, lon1) -> float:
    dn = (lat1 - lat0) * 110_950.0
    de = (lon1 - lon0) * 111_320.0 * math.cos(math.radians(lat0))
    if not (math.isfinite(dn) and math.isfinite(de)) or (dn == 0 and de == 0):
        return 0.0
    return math.degrees(math.atan2(de, dn)) % 360.0


class Planner:
    """Shared parts: the safety clip and the target dict."""

    preset = "base"

    def __init__(self, config: PlannerConfig, field: Field = AFAR_FIELD):
        self.cfg = config
        self.field = field
        self.frame = field.frame
        self.rng = np.random.default_rng(config.seed)
        self.n_targets = 0

    @property
    def alt_m(self) -> float:
        a = self.cfg.alt_m
        try:
            a = float(a)
        except (TypeError, ValueError):
            a = math.nan
        if not math.isfinite(a):
            a = self.field.search_alt_m
        return float(min(max(a, self.field.alt_min_m), self.field.alt_max_m))

    def safe(self, lat, lon, alt_m=None):
        """(lat, lon, alt) clipped into the drone box less the margin (a hair inside it, so that rounding keeps
        it in) and the altitude limits; the box centre for a non-finite position."""
        f = self.field
        alt = self.alt_m if alt_m is None else alt_m
        try:
            lat, lon, alt = float(lat), float(lon), float(alt)
        except (TypeError, ValueError):
            lat = lon = alt = math.nan
        if not (math.isfinite(lat) and math.isfinite(lon)):
            lat, lon = f.drone_box.centre
        if not math.isfinite(alt):
            alt = self.alt_m
        lat, lon = f.drone_box.clip(lat, lon, f.margin_m + 0.01)
        alt = min(max(alt, f.alt_min_m), f.alt_max_m)
        return float(lat), float(lon), float(alt)

    def _target(self, lat, lon, drone, reason, hover_s=0.0, heading=None, alt_m=None):
        lat, lon, alt = self.safe(lat, lon, alt_m)
        if heading is None:
            heading = _bearing_deg(float(drone.get("lat", lat)), float(drone.get("lon", lon)), lat, lon) \
                if _finite_pos(drone) else 0.0
        self.n_targets += 1
        return {"lat": lat, "lon": lon, "alt_m": alt, "heading_deg": float(heading) % 360.0,
                "speed_mps": float(min(self.cfg.speed_mps, self.field.speed_cap_mps)), "reason": reason,
                "hover_s": float(hover_s)}


def _finite_pos(d) -> bool:
    try:
        return math.isfinite(float(d["lat"])) and math.isfinite(float(d["lon"]))
    except (KeyError, TypeError, ValueError):
        return False


def _drone_enu(frame, drone, default):
    if _finite_pos(drone):
        e, n = frame.to_en(float(drone["lat"]), float(drone["lon"]))
        return float(e), float(n)
    return default


# ---------------------------------------------------------------------------------------------- paper

class PaperPlanner(Planner):
    preset = "paper"

    def __init__(self, config: PlannerConfig | None = None, field: Field = AFAR_FIELD):
        super().__init__(config or planner_config("paper"), field)
        self.phase = "first"
        self._wp = 0
        self._circle = []
        self._circle_done_9min = False
        self.nudges_in_row = 0
        self._rejects_at_circle = 0
        self.estimates = []        # (t, lat, lon) computed at each search step
        self.events = []

    def _counts(self, history):
        samples = (history or {}).get("samples") or []
        acc = sum(1 for s in samples if s.get("accepted"))
        rej = sum(1 for s in samples if not s.get("accepted"))
        return acc, rej

    def next_target(self, radio_map, drone: dict, t_mission: float, history: dict | None = None):
        cfg = self.cfg
        events = []
        if self.phase == "first":
            self.phase = "waypoints"
            lat, lon = (drone["lat"], drone["lon"]) if _finite_pos(drone) else self.field.drone_box.centre
            return self._target(lat, lon, drone, "first sample", cfg.hover_s, heading=cfg.first_heading_deg), events
        if self.phase == "waypoints":
            if self._wp < len(cfg.waypoints):
                lat, lon = cfg.waypoints[self._wp]
                self._wp += 1
                return self._target(lat, lon, drone, f"waypoint {self._wp}", cfg.hover_s), events
            self.phase = "search"
        if self.phase == "circle":
            if self._circle:
                lat, lon = self._circle.pop(0)
                return self._target(lat, lon, drone, "auxiliary circle", cfg.hover_s), events
            self.phase = "search"
        # search: check the auxiliary-circle triggers first
        acc, rej = self._counts(history)
        est = radio_map.estimate() if radio_map is not None else None
        if est is not None:
            self.estimates.append((float(t_mission), est["lat"], est["lon"]))
        trigger = self._trigger(est, drone, t_mission, rej)
        if trigger is not None and est is not None:
            self._start_circle(est)
            ev = {"event": "aux_circle", "trigger": trigger, "t_mission": float(t_mission),
                  "centre_lat": est["lat"], "centre_lon": est["lon"]}
            events.append(ev)
            self.events.append(ev)
            lat, lon = self._circle.pop(0)
            return self._target(lat, lon, drone, f"auxiliary circle ({trigger})", cfg.hover_s), events
        return self._ucb_step(radio_map, drone, acc), events

    def _trigger(self, est, drone, t, rejected):
        cfg = self.cfg
        if est is None:
            return None
        if t >= cfg.aux_time_s and not self._circle_done_9min:
            self._circle_done_9min = True
            return "9-minute mark"
        if _finite_pos(drone) and distance_m(drone["lat"], drone["lon"], est["lat"], est["lon"]) <= cfg.aux_near_m:
            return "estimate within 20 m of the drone"
        if t >= cfg.aux_consec_after_s and len(self.estimates) >= cfg.aux_consec:
            last = np.array(self.estimates[-cfg.aux_consec:])[:, 1:]
            d = distance_m(last[:, 0][:, None], last[:, 1][:, None], last[:, 0][None, :], last[:, 1][None, :])
            if np.all(d <= cfg.aux_consec_m):
                self.estimates.clear()
                return f"{cfg.aux_consec} consecutive estimates within 20 m"
        if self.nudges_in_row >= cfg.aux_nudges:
            self.nudges_in_row = 0
            return f"{cfg.aux_nudges} nudges in a row"
        if rejected - self._rejects_at_circle >= cfg.aux_rejects:
            self._rejects_at_circle = rejected
            return f"{cfg.aux_rejects} samples rejected"
        return None

    def _start_circle(self, est):
        cfg = self.cfg
        ce, cn = self.frame.to_en(est["lat"], est["lon"])
        ang = np.arange(cfg.circle_n) * 2 * np.pi / cfg.circle_n
        la, lo = self.frame.to_latlon(ce + cfg.circle_r_m * np.sin(ang), cn + cfg.circle_r_m * np.cos(ang))
        la, lo = self.field.drone_box.clip(la, lo, self.field.margin_m + 0.01)
        self._circle = list(zip(np.atleast_1d(la).tolist(), np.atleast_1d(lo).tolist()))
        self.phase = "circle"

    def _ucb_step(self, radio_map, drone, n_accepted):
        cfg = self.cfg
        mu, sd = radio_map.predict("drone")
        v = radio_map.views["drone"]
        beta = cfg.beta_base ** n_accepted
        ucb = np.where(np.isfinite(mu), mu, -np.inf) + beta * sd
        inside = self.field.drone_box.contains(v["lat"], v["lon"], self.field.margin_m)
        ucb = np.where(inside, ucb, -np.inf)
        if not np.isfinite(ucb).any():
            ucb = np.where(inside, sd, -np.inf)
        k = np.unravel_index(int(np.argmax(ucb)), ucb.shape)
        de, dn = _drone_enu(self.frame, drone, self.frame.to_en(*self.field.drone_box.centre))
        te, tn = self.frame.to_en(v["lat"][k], v["lon"][k])
        dx, dy = float(te) - de, float(tn) - dn
        d = math.hypot(dx, dy)
        reason = "UCB"
        if d > cfg.step_max_m:
            te, tn = de + dx / d * cfg.step_max_m, dn + dy / d * cfg.step_max_m
            self.nudges_in_row = 0
            reason = "UCB (step cut to 30 m)"
        elif d < cfg.step_min_m:
            # nudge 10 m toward a random grid point
            ok = np.flatnonzero(inside.ravel())
            j = int(self.rng.choice(ok))
            re_, rn_ = self.frame.to_en(v["lat"].ravel()[j], v["lon"].ravel()[j])
            ddx, ddy = float(re_) - de, float(rn_) - dn
            dd = math.hypot(ddx, ddy) or 1.0
            te, tn = de + ddx / dd * cfg.nudge_m, dn + ddy / dd * cfg.nudge_m
            self.nudges_in_row += 1
            reason = "UCB (nudged 10 m)"
        else:
            self.nudges_in_row = 0
        lat, lon = self.frame.to_latlon(te, tn)
        return self._target(lat, lon, drone, reason, cfg.hover_s)


# ---------------------------------------------------------------------------------------------- default

class InfoPlanner(Planner):
    """The default preset: expected information about the transmitter position per second of flight."""

    preset = "default"

    def __init__(self, config: PlannerConfig | None = None, field: Field = AFAR_FIELD):
        super().__init__(config or planner_config("default"), field)
        self.current = None
        self.last_scores = None

    def _nodes(self, radio_map):
        """The strided sub-grid of the map's drone grid the planner works on: (flat node indices, shape)."""
        v = radio_map.views["drone"]
        s = self.cfg.target_stride
        idx = np.arange(v["lat"].size).reshape(v["lat"].shape)[::s, ::s]
        return idx.ravel(), idx.shape

    def particles(self, radio_map):
        """The particles the information is computed over: ``n_particles`` drawn from the posterior (tempered by
        ``particle_temper``), a share ``explore_mix`` of them from the posterior tempered by ``explore_temper``
        instead, with that share of the weight. A confident peak takes every particle of the exact posterior;
        the tempered draw keeps particles on the rival modes the data have not ruled out (a rover north of the
        drone box, the other side of a symmetric path), so the planner also flies where those hypotheses and
        the favourite disagree, until the data settle it (then the tempered posterior is one peak too)."""
        cfg = self.cfg
        kx = int(round(cfg.explore_mix * cfg.n_particles))
        k0 = cfg.n_particles - kx
        if kx < 1:
            return radio_map.particles(cfg.n_particles, cfg.particle_temper)
        px = radio_map.particles(kx, cfg.explore_temper)
        if k0 < 1:
            return px
        p0 = radio_map.particles(k0, cfg.particle_temper)
        out = {k: np.concatenate([p0[k], px[k]]) for k in ("e", "n", "beta", "cov", "idx")}
        out["w"] = np.concatenate([p0["w"] * (k0 / cfg.n_particles), px["w"] * (kx / cfg.n_particles)])
        return out

    def information(self, radio_map, alt_m=None, nodes=None, parts=None):
        """Expected information (nats) of one sample at nodes of the map's drone grid (all of them by default,
        flattened) and the nodes' ENU coordinates."""
        v = radio_map.views["drone"]
        alt = self.alt_m if alt_m is None else alt_m
        nodes = np.arange(v["e"].size) if nodes is None else nodes
        parts = self.particles(radio_map) if parts is None else parts
        mean, coef_var, var = radio_map.predict_particles_view("drone", alt, parts, nodes)
        w = parts["w"][:, None]
        m = (w * mean).sum(0)
        between = (w * (mean - m) ** 2).sum(0)
        within = var + (w * coef_var).sum(0)
        return 0.5 * np.log1p(between / within), v["e"][nodes], v["n"][nodes]

    def altitudes(self, parts=None) -> list[float]:
        """The altitudes the planner chooses from: ``alt_choices`` clipped to the limits (and the search
        altitude), while at least ``alt_gate`` of the particles' weight lies outside the drone box; else alt_m.
        Higher, a transmitter beyond the box's edge is seen at a steeper elevation, on the slope of the
        antenna's overhead null, where the power tells its distance; over the box the null's edge is wider and
        the search altitude serves."""
        f = self.field
        alts = sorted({float(min(max(float(a), f.alt_min_m), f.alt_max_m)) for a in self.cfg.alt_choices})
        if not alts:
            return [self.alt_m]
        if parts is not None and self.cfg.alt_gate > 0:
            la, lo = self.frame.to_latlon(parts["e"], parts["n"])
            out = float(parts["w"] @ ~np.asarray(f.drone_box.contains(la, lo), bool))
            if out < self.cfg.alt_gate:
                return [self.alt_m]
        return sorted(set(alts) | {self.alt_m})

    def next_target(self, radio_map, drone: dict, t_mission: float, history: dict | None = None):
        cfg = self.cfg
        events = []
        de, dn = _drone_enu(self.frame, drone, self.frame.to_en(*self.field.launch))
        try:
            dh = float(drone.get("alt_m", math.nan))
        except (TypeError, ValueError):
            dh = math.nan
        nodes, shape = self._nodes(radio_map)
        v = radio_map.views["drone"]
        inside = self.field.drone_box.contains(v["lat"].ravel()[nodes], v["lon"].ravel()[nodes], self.field.margin_m)
        idx = np.flatnonzero(inside)
        if idx.size == 0:
            lat, lon = self.field.drone_box.centre
            return self._target(lat, lon, drone, "no candidate target: box centre"), events
        parts = self.particles(radio_map)
        alts = self.altitudes(parts)
        ge = gn = None
        infos = []
        for alt in alts:
            info, ge, gn = self.information(radio_map, alt_m=alt, nodes=nodes, parts=parts)
            infos.append(info)
        te, tn = np.asarray(ge)[idx], np.asarray(gn)[idx]
        full = np.hypot(te - de, tn - dn)
        # receding horizon: a farther target is cut to horizon_m along its direction (re-planned on arrival)
        cut = np.minimum(1.0, cfg.horizon_m / np.maximum(full, 1e-9))
        te, tn = de + (te - de) * cut, dn + (tn - dn) * cut
        dist = full * cut
        # information along the straight path to each target (points every path_step_m, snapped to the grid)
        npts = max(2, int(math.ceil(cfg.horizon_m / cfg.path_step_m)) + 1)
        frac = np.linspace(0.0, 1.0, npts)[None, :]
        node = self._nearest_node(ge, gn, shape, de + (te - de)[:, None] * frac, dn + (tn - dn)[:, None] * frac)
        scores = []
        for alt, info in zip(alts, infos):
            climb = abs(alt - dh) / cfg.climb_mps if math.isfinite(dh) else 0.0
            # the mean along the path times the number of samples it takes = the information gathered on the way
            t_leg = np.maximum(dist / max(cfg.speed_mps, 0.1), climb) + cfg.overhead_s
            sc = info[node].mean(1) * np.maximum(1.0, np.maximum(dist, climb * cfg.speed_mps) / cfg.path_step_m) / t_leg
            moved = (dist >= cfg.min_step_m) | (climb * cfg.climb_mps >= cfg.min_step_m)
            scores.append(np.where(moved, sc, -np.inf))
        score = np.stack(scores)                     # altitudes x targets
        if not np.isfinite(score).any():
            score = np.tile(-dist, (len(alts), 1))   # everything is close: the nearest different node
        a, k = np.unravel_index(int(np.argmax(score)), score.shape)
        best = float(score[a, k])
        reason = "information"
        if self.current is not None:
            clat, clon, calt = self.current
            ce, cn = self.frame.to_en(clat, clon)
            j = int(np.argmin(np.hypot(te - ce, tn - cn)))
            ca = int(np.argmin([abs(x - calt) for x in alts]))
            if math.hypot(ce - de, cn - dn) >= cfg.min_step_m and score[ca, j] >= cfg.keep_ratio * best:
                a, k = ca, j
                reason = "information (kept)"
        la, lo = self.frame.to_latlon(te, tn)
        self.last_scores = {"lat": la, "lon": lo, "score": score[a], "alt_m": alts[a]}
        lat, lon = float(la[k]), float(lo[k])
        self.current = (lat, lon, alts[a])
        tgt = self._target(lat, lon, drone, reason, alt_m=alts[a])
        tgt["info_nats"] = float(infos[a][node[k]].mean())
        return tgt, events

    @staticmethod
    def _nearest_node(ge, gn, shape, pe, pn):
        """Index (into the flattened sub-grid of ``shape``, lat-major) of the node nearest to each point."""
        ny, nx = shape
        e0, n0 = ge[0], gn[0]
        de_ = (ge[1] - ge[0]) if nx > 1 else 1.0        # the grid is lat-major (ij): along lon first
        dn_ = (gn[nx] - gn[0]) if ny > 1 else 1.0
        j = np.clip(np.rint((pe - e0) / de_), 0, nx - 1).astype(np.int64)
        i = np.clip(np.rint((pn - n0) / dn_), 0, ny - 1).astype(np.int64)
        return i * nx + j
