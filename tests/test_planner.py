"""The planners: never a target outside the drone box (less the margin) or the altitude limits, the paper
preset's published sequence and triggers, and where the default preset's information is."""
import math

import numpy as np
import pytest

from afar_blocks.core.field import AFAR_FIELD
from afar_blocks.core.geodesy import distance_m
from afar_blocks.core.planner import PAPER_WAYPOINTS, make_planner, planner_config
from afar_blocks.core.radio_map import make_radio_map

from test_radio_map import synthetic

F = AFAR_FIELD


def _random_drone(rng):
    """Anywhere around the field (often outside the box), sometimes garbage."""
    r = rng.random()
    if r < 0.02:
        return {"lat": math.nan, "lon": -78.697, "alt_m": 40.0}
    if r < 0.04:
        return {"lat": None, "lon": "x", "alt_m": 40.0}
    if r < 0.05:
        return {}
    lat = rng.uniform(F.drone_box.lat_min - 0.003, F.rover_box.lat_max + 0.003)
    lon = rng.uniform(F.drone_box.lon_min - 0.003, F.drone_box.lon_max + 0.003)
    return {"lat": lat, "lon": lon, "alt_m": rng.uniform(-5, 150)}


@pytest.fixture(scope="module")
def maps():
    """A few map states of each preset: empty, a transmitter inside the box, one north of it (outside)."""
    out = {"default": [make_radio_map("default")], "paper": [make_radio_map("paper")]}
    for seed, tx, n in ((1, (60.0, 40.0), 120), (2, (150.0, 360.0), 200)):
        samples, _ = synthetic(n, seed=seed, tx=tx)
        for preset in out:
            m = make_radio_map(preset)
            if preset == "paper":
                for s in samples[::8]:
                    m.add_sample(s)
            else:
                m._batch_add(samples)
            out[preset].append(m)
    return out


@pytest.mark.parametrize("preset", ["default", "paper"])
def test_thousands_of_random_states_never_give_a_target_outside_the_box(maps, preset):
    rng = np.random.default_rng(11)
    n_checked = 0
    for k, m in enumerate(maps[preset]):
        # the planner's own altitude setting may be anything: the field's limits still hold
        for alt in (None, 5.0, 250.0, math.nan):
            pl = make_planner(preset, {"alt_m": alt, "seed": k})
            for i in range((600 if preset == "default" else 2000) if alt is None else 30):
                drone = _random_drone(rng)
                t = float(rng.uniform(-10, 900))
                hist = {"samples": [{"accepted": bool(rng.random() < 0.5)} for _ in range(int(rng.integers(0, 30)))]}
                tgt, events = pl.next_target(m, drone, t, hist)
                assert F.safe_target(tgt["lat"], tgt["lon"], tgt["alt_m"]), (preset, drone, tgt)
                assert 0 <= tgt["heading_deg"] < 360 and 1.0 <= tgt["speed_mps"] <= F.speed_cap_mps
                assert isinstance(tgt["reason"], str) and tgt["hover_s"] >= 0
                n_checked += 1
    assert n_checked >= 2000   # x 2 presets


def test_paper_sequence_first_sample_then_the_three_waypoints_then_ucb_steps(maps):
    m = maps["paper"][1]
    pl = make_planner("paper")
    drone = {"lat": 35.72737, "lon": -78.69622, "alt_m": 40.0}
    tgt, _ = pl.next_target(m, drone, 5.0)
    assert tgt["reason"] == "first sample" and tgt["heading_deg"] == 315.0 and tgt["hover_s"] == 6.0
    lat, lon, _ = pl.safe(drone["lat"], drone["lon"])
    assert (tgt["lat"], tgt["lon"]) == (lat, lon)       # hover where it is (clipped into the box)
    for wp in PAPER_WAYPOINTS:
        tgt, _ = pl.next_target(m, drone, 20.0)
        assert distance_m(wp[0], wp[1], tgt["lat"], tgt["lon"]) < 0.01 and tgt["hover_s"] == 6.0
        drone = {"lat": tgt["lat"], "lon": tgt["lon"], "alt_m": 40.0}
    for _ in range(15):
        tgt, ev = pl.next_target(m, drone, 100.0, {"samples": []})
        if ev:
            break
        step = distance_m(drone["lat"], drone["lon"], tgt["lat"], tgt["lon"])
        # 10..30 m steps: a longer one is cut to 30 m, a shorter one nudged by 10 m (up to clipping at the box)
        assert step <= 30.0 + 0.01
        if "nudged" in tgt["reason"]:
            assert step <= 10.0 + 0.01
        else:
            assert step >= 10.0 - 0.01 or not F.drone_box.contains(tgt["lat"], tgt["lon"], F.margin_m + 0.1)
        drone = {"lat": tgt["lat"], "lon": tgt["lon"], "alt_m": 40.0}


def _searching(m):
    pl = make_planner("paper")
    pl.phase = "search"
    return pl


def test_paper_auxiliary_circle_triggers(maps):
    m = maps["paper"][1]
    est = m.estimate()
    far = {"lat": F.drone_box.lat_min + 0.0002, "lon": F.drone_box.lon_max - 0.0002, "alt_m": 40}
    if distance_m(far["lat"], far["lon"], est["lat"], est["lon"]) < 25:
        far = {"lat": F.drone_box.lat_max - 0.0002, "lon": F.drone_box.lon_min + 0.0002, "alt_m": 40}
    # the 9-minute mark: once
    pl = _searching(m)
    _, ev = pl.next_target(m, far, 541.0)
    assert ev and ev[0]["trigger"] == "9-minute mark"
    circle = [pl._circle.pop(0) for _ in range(len(pl._circle))]
    assert len(circle) == 17                    # 18 points, the first already returned
    # r = 50 m around the estimate unless clipped into the box
    ce, cn = F.frame.to_en(est["lat"], est["lon"])
    for la, lo in circle:
        pe, pn = F.frame.to_en(la, lo)
        r = math.hypot(pe - ce, pn - cn)
        inside_margin = F.drone_box.contains(la, lo, F.margin_m + 0.1)
        assert abs(r - 50.0) < 0.05 or not inside_margin
    pl.phase = "search"
    _, ev = pl.next_target(m, far, 560.0)
    assert not ev or ev[0]["trigger"] != "9-minute mark"
    # the estimate within 20 m of the drone
    pl = _searching(m)
    _, ev = pl.next_target(m, {"lat": est["lat"], "lon": est["lon"], "alt_m": 40}, 100.0)
    assert ev and ev[0]["trigger"] == "estimate within 20 m of the drone"
    # 10 rejected samples
    pl = _searching(m)
    _, ev = pl.next_target(m, far, 100.0, {"samples": [{"accepted": False}] * 10})
    assert ev and ev[0]["trigger"] == "10 samples rejected"
    # 5 consecutive estimates within 20 m of each other, after 3 minutes (the map does not change here)
    pl = _searching(m)
    trig = []
    for i in range(5):
        _, ev = pl.next_target(m, far, 181.0 + i, {"samples": []})
        trig += [e["trigger"] for e in ev]
        pl.phase = "search"
    assert trig and trig[0] == "5 consecutive estimates within 20 m"
    # 3 nudges in a row
    pl = _searching(m)
    pl.nudges_in_row = 3
    _, ev = pl.next_target(m, far, 100.0, {"samples": []})
    assert ev and ev[0]["trigger"] == "3 nudges in a row"


class _TightPosterior:
    """A stand-in for the map with the posterior concentrated within 3 m of a transmitter: the information
    criterion alone, no shadowing."""

    def __init__(self, tx, pattern, alt=40.0):
        from afar_blocks.core.pathloss import ElevationPattern
        real = make_radio_map("default")
        self.views = real.views
        self.pattern = ElevationPattern.from_config(pattern)
        a = np.arange(8) * np.pi / 4
        self.pe = np.r_[tx[0], tx[0] + 3 * np.cos(a)]
        self.pn = np.r_[tx[1], tx[1] + 3 * np.sin(a)]
        self.n_measured = 1

    def particles(self, k, temper=1.0):
        m = self.pe.size
        beta = np.tile([60.0, 2.6, 1.0], (m, 1))
        return {"e": self.pe, "n": self.pn, "w": np.full(m, 1 / m), "beta": beta, "cov": np.zeros((m, 3, 3)),
                "idx": np.arange(m)}

    def predict_particles_view(self, view, alt, parts, nodes=None):
        from afar_blocks.core.pathloss import features
        v = self.views[view]
        nodes = np.arange(v["e"].size) if nodes is None else nodes
        ve, vn = v["e"][nodes], v["n"][nodes]
        u, g = features(parts["e"], parts["n"], ve, vn, np.full(ve.size, alt), self.pattern, 1.5)
        b = parts["beta"]
        mean = b[:, :1] + b[:, 1:2] * u + b[:, 2:3] * g
        return mean, np.zeros_like(mean), np.full(ve.size, 16.0)


def _ring_profile(info, ge, gn, tx, width=5.0, rmax=150.0):
    r = np.hypot(ge - tx[0], gn - tx[1])
    edges = np.arange(0.0, rmax, width)
    return edges + width / 2, np.array([info[(r >= a) & (r < a + width)].mean() for a in edges])


def test_information_ring_radius_is_h_for_log_distance_and_inside_the_null_edge_with_the_antenna():
    """A sample tells most about the transmitter where the predicted power changes fastest with its position.
    For plain log-distance that is the ring r = h (d/dr log(r^2 + h^2) peaks at r = h); the AFAR antenna's
    null overhead makes the power flat on that ring (the null's rise cancels the distance loss) and steep
    inside it, at the null's edge."""
    tx = (150.0, 135.0)
    pl = make_planner("default")
    info, ge, gn = pl.information(_TightPosterior(tx, "none"))
    r, prof = _ring_profile(info, ge, gn, tx)
    peak = r[np.argmax(prof)]
    assert 30.0 <= peak <= 50.0, (peak, np.round(prof, 4))            # h = 40 m (the grid is ~6 m)
    info, ge, gn = pl.information(_TightPosterior(tx, "afar"))
    r, prof = _ring_profile(info, ge, gn, tx)
    inner = prof[(r > 3) & (r < 20)].max()
    ring = prof[(r > 30) & (r < 40)].mean()
    assert inner > 3 * ring, (np.round(prof, 4))


def test_default_information_concentrates_around_the_estimate():
    tx = (150.0, 135.0)
    samples, _ = synthetic(400, seed=3, tx=tx, lawnmower=False)
    m = make_radio_map("default")
    m._batch_add(samples)
    est = m.estimate()
    # the exact posterior's particles: the information is around the estimate (measured 35x)
    info, ge, gn = make_planner("default", {"explore_mix": 0.0}).information(m)
    r = np.hypot(ge - est["e_m"], gn - est["n_m"])
    assert info[r < 60].mean() > 10 * info[r > 150].mean()
    # the default's exploring half keeps some on the far hypotheses (measured 20x more there), less than near
    info2, _, _ = make_planner("default").information(m)
    assert info2[r > 150].mean() > 5 * info[r > 150].mean() and info2[r < 60].mean() > info2[r > 150].mean()


def test_default_goes_to_the_north_edge_when_the_rover_may_be_north_of_the_box():
    tx = (130.0, 345.0)                  # ~75 m north of the drone box, in the rover box
    samples, _ = synthetic(160, seed=9, tx=tx)
    m = make_radio_map("default")
    m._batch_add(samples[:120])          # the lawnmower's southern legs only
    est = m.estimate()
    assert est["n_m"] > 240
    pl = make_planner("default", {"horizon_m": 400.0})
    drone = {"lat": samples[119]["lat"], "lon": samples[119]["lon"], "alt_m": 40.0}
    tgt, _ = pl.next_target(m, drone, 300.0)
    te, tn = F.frame.to_en(tgt["lat"], tgt["lon"])
    north_edge = F.frame.to_en(F.drone_box.lat_max, F.drone_box.lon_min)[1]
    assert tn > north_edge - 40.0, (te, tn)


def test_bad_planner_configuration_is_refused():
    with pytest.raises(ValueError, match="unknown planner preset"):
        make_planner("greedy")
    with pytest.raises(ValueError, match="unknown planner option"):
        planner_config("default", {"speed": 3})
    with pytest.raises(ValueError, match="step_min_m"):
        planner_config("paper", {"step_min_m": 40})


# ------------------------------------------------------------------ the estimate rules (core/estimate.py)
def test_estimate_rules_on_a_split_posterior():
    """Two point masses 0.6 at A and 0.4 at B, 100 m apart. E|x - c| = 0.6 |A - c| + 0.4 |B - c| is least at A
    (moving from A towards B by t costs 0.6 t and saves 0.4 t), so the geometric median is A, with an expected
    error of 0.4 x 100 = 40 m and an RMS one of sqrt(0.4) x 100 = 63.2 m; the mean is the point 40 m from A,
    where neither hypothesis lies; the peak rule keeps A alone (B is log(1.5) = 0.41 nats below it, within the
    credible peak of 3 nats: both, i.e. the mean, unless hpd_nats is below 0.41)."""
    from afar_blocks.core import estimate as E
    e = np.array([0.0, 100.0, 50.0])
    n = np.array([0.0, 0.0, 80.0])
    ll = np.log([0.6, 0.4, 1e-30])
    ge, gn = E.point_estimate("geomedian", ll, e, n)
    assert math.hypot(ge, gn) < 0.5, (ge, gn)                      # Weiszfeld converges to A (tolerance 0.05 m/step)
    me, mn = E.point_estimate("mean", ll, e, n)
    assert abs(me - 40.0) < 1e-6 and abs(mn) < 1e-6
    pe, pn = E.point_estimate("peak", ll, e, n, hpd_nats=0.2)
    assert abs(pe) < 1e-9 and abs(pn) < 1e-9
    exp_err, rms = E.expected_error(E.weights(ll), e, n, 0.0, 0.0)
    assert abs(exp_err - 40.0) < 1e-6 and abs(rms - math.sqrt(0.4) * 100.0) < 1e-6
    # tempering by 2 weighs them sqrt(0.6) : sqrt(0.4) = 0.55 : 0.45: the median still at A, the mean 45 m away
    me2, _ = E.point_estimate("mean", ll, e, n, temper=2.0)
    w = np.sqrt([0.6, 0.4]) / np.sqrt([0.6, 0.4]).sum()
    assert abs(me2 - 100.0 * w[1]) < 1e-6
    # auto: the median while most of the exact posterior lies outside the drone box, else the peak
    out = np.array([False, True, True])
    assert E.point_estimate("auto", ll, e, n, outside=out, hpd_nats=0.2) == (pe, pn)     # 0.4 outside: peak
    ae, an = E.point_estimate("auto", np.log([0.4, 0.6, 1e-30]), e, n, outside=out, temper=1.0)
    assert abs(ae - 100.0) < 0.5 and abs(an) < 0.5                                     # 0.6 outside: median B
    with pytest.raises(ValueError, match="outside"):
        E.point_estimate("auto", ll, e, n)
    with pytest.raises(ValueError, match="unknown estimate rule"):
        E.point_estimate("mode", ll, e, n)
    with pytest.raises(ValueError, match="temper"):
        E.weights(ll, 0.0)
    with pytest.raises(ValueError, match="finite"):
        E.weights([-np.inf, np.nan])


def test_map_estimate_reports_the_expected_error_and_follows_its_rule():
    """The map's estimate carries E[distance] beside sigma_m (RMS distance, same tempered posterior), so
    expected_error_m <= sigma_m (Jensen); each rule's point is the one core/estimate.py gives."""
    from afar_blocks.core import estimate as E
    samples, _ = synthetic(120, seed=9, tx=(130.0, 345.0))
    for rule in ("peak", "geomedian", "mean", "auto"):
        m = make_radio_map("default", {"estimate_rule": rule, "estimate_temper": 2.0})
        m._batch_add(samples)
        est = m.estimate()
        assert 0 < est["expected_error_m"] <= est["sigma_m"] + 1e-9
        ll, _ = m.log_posterior()
        e, n = E.point_estimate(rule, ll, m.cand_e, m.cand_n, hpd_nats=m.cfg.hpd_nats, temper=2.0,
                                outside=m.outside_drone_box())
        assert abs(est["e_m"] - e) < 1e-9 and abs(est["n_m"] - n) < 1e-9 and est["rule"] == rule
    with pytest.raises(ValueError, match="estimate_rule"):
        make_radio_map("default", {"estimate_rule": "best"})


def test_exploring_particles_keep_the_rival_hypotheses():
    """With half the particles from the posterior^(1/4), the particle cloud is wider than the exact
    posterior's (a tempered posterior is flatter: its spread can only grow), the weights still sum to 1, the
    tempered half holds half the weight; and the planner still answers inside the box at every altitude it may
    choose."""
    samples, _ = synthetic(120, seed=9, tx=(130.0, 345.0))
    m = make_radio_map("default")
    m._batch_add(samples)
    exact = make_planner("default", {"explore_mix": 0.0}).particles(m)
    mixed = make_planner("default", {"explore_mix": 0.5, "explore_temper": 4.0}).particles(m)

    def spread(p):
        ce, cn = p["w"] @ p["e"], p["w"] @ p["n"]
        return math.sqrt(p["w"] @ ((p["e"] - ce) ** 2 + (p["n"] - cn) ** 2))
    assert abs(mixed["w"].sum() - 1.0) < 1e-12
    k0 = make_planner("default", {"n_particles": 50}).particles(m)["w"].size
    assert abs(mixed["w"][k0:].sum() - 0.5) < 1e-12
    assert spread(mixed) > 1.1 * spread(exact), (spread(mixed), spread(exact))   # measured 50 vs 40 m
    pl = make_planner("default", {"explore_mix": 0.5, "alt_choices": [40, 70, 100, 300]})
    assert pl.altitudes() == [40.0, 70.0, 100.0]               # 300 m clipped to the 100-m limit
    rng = np.random.default_rng(5)
    for _ in range(40):
        tgt, _ = pl.next_target(m, _random_drone(rng), 200.0)
        assert F.safe_target(tgt["lat"], tgt["lon"], tgt["alt_m"]) and tgt["alt_m"] in (40.0, 70.0, 100.0), tgt
    with pytest.raises(ValueError, match="explore_mix"):
        planner_config("default", {"explore_mix": 1.5})
    with pytest.raises(ValueError, match="alt_choices"):
        planner_config("default", {"alt_choices": ["high"]})
