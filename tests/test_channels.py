"""The plug-in channel models (sim/channels): the interface, the shipped models' physics, the checks that name a
bad model, both twins on a plug-in model, and the afar default bit-identical to the channel before the
interface existed."""
import io
import json
from pathlib import Path

import numpy as np
import pytest

from afar_blocks.sim.channel import AfarChannel
from afar_blocks.sim.channels import (CHANNELS, ChannelError, ChannelModel, ecn0, make_channel, resolve_channel,
                                      split_config)
from afar_blocks.sim.channels.field import EXAMPLE_PATH, EXAMPLE_SET, cell_mean_map, map_paths, read_field
from afar_blocks.sim.channels.free_space import PARAMS_PATH as FSC_PARAMS
from afar_blocks.sim.twin_readings import ReadingTwin

GOLDEN = Path(__file__).with_name("data") / "afar_readings_golden.json"


# --- user models for the module:Class path (importable as test_channels:...)
class Flat(ChannelModel):
    """A constant 10 dB Ec/N0 everywhere."""
    name = "flat"

    def ecn0_db(self, e, n, alt, yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0, t=None):
        return np.full(np.broadcast(np.asarray(e), np.asarray(n), np.asarray(alt)).shape, 10.0)


class NanFar(ChannelModel):
    """NaN beyond 300 m east of the rover (a broken ray-tracer map)."""

    def ecn0_db(self, e, n, alt, yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0, t=None):
        e = np.asarray(e, float)
        return np.where(e - self.rover[0] > 300.0, np.nan, 0.0 * e + 5.0)


class WrongShape(ChannelModel):
    def ecn0_db(self, e, n, alt, yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0, t=None):
        return np.zeros(2)


# --- afar: the default, bit-identical
def test_afar_readings_are_the_ones_from_before_the_interface():
    # The golden readings were written by the code before sim/channels existed (same seed, same path): every
    # value must match (NaN stored as -999), so the calibrated twin's results did not move. To the last few
    # bits, not bit for bit: numpy's exp/log take another SIMD path on another CPU (measured: up to 4e-13 dB
    # and 5e-12 Hz between two x86-64 machines), while any change of the model moves readings by far more than
    # the 1e-9 allowed here (a 0.01-dB offset, a re-ordered random draw: whole dB).
    g = json.loads(GOLDEN.read_text())["readings"]
    ch = AfarChannel((30.0, -40.0), seed=1234)
    tw = ReadingTwin(ch)
    t = tw.times(0, 20.0)
    e = 30 + 80 * np.cos(t / 10)
    n = -40 + 80 * np.sin(t / 10)
    r = tw.readings(t, e, n, 40 + 0 * t, (t * 7) % 360, 2 + 0 * t, 1 + 0 * t)
    assert set(r) == set(g)
    for k, v in g.items():
        got = np.nan_to_num(np.asarray(r[k], float), nan=-999.0)
        np.testing.assert_allclose(got, np.asarray(v, float), rtol=1e-12, atol=1e-9, err_msg=k)


def test_afar_by_name_flies_the_same_mission_as_the_default():
    from afar_blocks.core.strategies import filter_preset_for, make_strategy
    from afar_blocks.sim.runner import draw_rover, run_mission

    def fly(**kw):
        r = run_mission(make_strategy("default"), rover=draw_rover(1004), seed=1004,
                        filter_preset=filter_preset_for("default"),
                        mission_cfg={"marks_s": [15.0], "live_every_s": 1e9, "map_every_s": 1e9}, **kw)
        r.pop("wall_s")
        return json.dumps(r, sort_keys=True, default=str)
    base = fly()
    assert fly(channel="afar") == base
    assert fly(channel={"model": "afar"}) == base
    # and its parameters are overrides, as channel_overrides always were
    assert fly(channel={"model": "afar", "shadowing": {"std_db": 0.0}}) == fly(channel_overrides={"shadowing": {"std_db": 0.0}})


# --- the registry and the checks
@pytest.mark.parametrize("name", sorted(CHANNELS))
def test_every_shipped_model_is_vectorized_finite_and_seeded(name):
    rng = np.random.default_rng(0)
    e = rng.uniform(-300, 300, (7, 11))
    n = rng.uniform(-300, 300, (7, 11))
    alt = rng.uniform(20, 100, (7, 11))
    a = make_channel(name, (10.0, 20.0), seed=5)
    b = make_channel(name, (10.0, 20.0), seed=5)
    va = ecn0(a, e, n, alt, 30.0, 2.0, -1.0, t=np.zeros((7, 11)))
    assert va.shape == (7, 11) and np.isfinite(va).all()
    assert np.array_equal(va, ecn0(b, e, n, alt, 30.0, 2.0, -1.0))  # same seed, same flight
    assert a.draw.power_offset_db == b.draw.power_offset_db and a.fast_seed == b.fast_seed
    c = make_channel(name, (10.0, 20.0), seed=6)
    assert (c.draw.ppm, c.fast_seed) != (a.draw.ppm, a.fast_seed)
    # the readings twin runs on it, and the bound gets its Gaussian model
    tw = ReadingTwin(a)
    t = tw.times(0.0, 2.0)
    r = tw.readings(t, 60.0 + 0 * t, 80.0 + 0 * t, 40.0 + 0 * t)
    assert r["power_db"].shape == t.shape and np.isfinite(r["power_db"]).all()
    assert set(a.bound_model()) >= {"exponent", "sigma_s_db", "corr_m", "sigma_w_db", "tx_h"}


def test_a_bad_name_is_named():
    with pytest.raises(ChannelError, match="'nope'.*afar, free-space-clipping, two-ray, field"):
        make_channel("nope")
    with pytest.raises(ChannelError, match="cannot import module 'no_such_mod'"):
        make_channel("no_such_mod:X")
    with pytest.raises(ChannelError, match="has no 'Missing'"):
        make_channel("test_channels:Missing")
    with pytest.raises(ChannelError, match="not a channel class"):
        resolve_channel("json:JSONDecodeError")
    with pytest.raises(ChannelError, match="mapping"):
        split_config(["two-ray"])


def test_a_user_model_by_import_path():
    ch = make_channel("test_channels:Flat", (0.0, 0.0), seed=1)
    assert ch.name == "flat"
    assert np.all(ecn0(ch, [1.0, 2.0], [3.0, 4.0], 40.0) == 10.0)
    model, params = split_config({"model": "test_channels:Flat", "x": 1})
    assert model == "test_channels:Flat" and params == {"x": 1}


def test_nan_and_wrong_shape_are_named():
    # NaN where the probe looks (120 m west is fine, but the model is NaN 300 m east: not probed) ...
    ch = make_channel("test_channels:NanFar", (0.0, 0.0), seed=1)
    tw = ReadingTwin(ch)
    t = tw.times(0.0, 1.0)
    tw.readings(t, 100.0 + 0 * t, 0 * t, 40.0 + 0 * t)
    with pytest.raises(ChannelError, match=r"NanFar'.*nan at \d+ of \d+ positions \(first at e=350.0"):
        tw.readings(t, 350.0 + 0 * t, 0 * t, 40.0 + 0 * t)
    # a NaN input (no heading yet on the ground) gives NaN out, as it always did: the caller's, not the model's
    afar = make_channel("afar", (0.0, 0.0), seed=1)
    assert np.isnan(ecn0(afar, [300.0], [54.0], [0.0], [np.nan], [0.0], [0.0])).all()
    with pytest.raises(ChannelError, match=r"'test_channels:WrongShape'.*shape \(2,\) for positions of shape \(3,\)"):
        make_channel("test_channels:WrongShape", (0.0, 0.0))


# --- the shipped models' physics
def test_free_space_clipping_falls_as_free_space_and_clips_at_the_emulators_ceiling():
    ch = make_channel("free-space-clipping", (0.0, 0.0), seed=3)
    d = np.array([100.0, 200.0])
    v = ch.ecn0_db(np.zeros(2), d, 1.5 + 0 * d)
    assert v[0] - v[1] == pytest.approx(20 * np.log10(2), abs=1e-9)  # free space: 6.02 dB per doubling
    fit = json.loads(FSC_PARAMS.read_text())
    assert ch.draw.power_offset_db == fit["receiver"]["power_offset_db_mean"]
    # overhead at 10 m the pilot is far above the clipper: the readings sit on the plateau, which the fit put at
    # the record's ceiling (42.80 dB, its 99.9th percentile); the plateau is flat to ~0.1 dB, the fast fading
    # (1.0 dB) is clipped away from above, so the median lies within 0.5 dB of it
    tw = ReadingTwin(ch)
    t = tw.times(0.0, 10.0)
    r = tw.readings(t, 0 * t, 0 * t, 10.0 + 0 * t)
    assert np.median(r["power_db"]) == pytest.approx(42.80, abs=0.5)
    # and 200 m out it is a clean free-space reading: quality ~72 dB as on the emulator's record
    r = tw.readings(t + 10.0, 0 * t, 200.0 + 0 * t, 40.0 + 0 * t)
    assert np.median(r["quality_db"]) == pytest.approx(72.2, abs=2.0)


def test_two_ray_far_field_and_shadowing():
    quiet = {"shadowing": {"std_db": 0.0}, "pattern": {"enabled": False}, "link_ref_db_std": 0.0}
    h = make_channel("two-ray", (0.0, 0.0), seed=1, params=dict(quiet, polarization="horizontal"))
    # beyond the breakpoint 4 ht hr / lambda (2.6 km for 40 m and 1.5 m at 3.24 GHz) the two rays cancel to
    # d^-4: -12.04 dB per doubling (grazing: Gamma -> -1); 20 -> 40 km is far past it (0.1 dB of the limit)
    v = h.ecn0_db(np.zeros(2), np.array([20e3, 40e3]), np.full(2, 40.0))
    assert v[0] - v[1] == pytest.approx(40 * np.log10(2), abs=0.15)
    # close in the reflected ray only adds ripple around free space: within +6 / -inf of it, mean near 0
    f = make_channel("two-ray", (0.0, 0.0), seed=1, params=dict(quiet, eps_r=1.0))  # eps_r 1: no reflection
    d = np.linspace(50, 400, 2000)
    free = f.ecn0_db(np.zeros_like(d), d, np.full_like(d, 40.0))
    assert np.allclose(free, free[0] + 20 * np.log10(np.hypot(d[0], 38.5) / np.hypot(d, 38.5)), atol=1e-9)
    # log-normal shadowing: std_db over many correlation lengths (512 x 2.5 m grid, 28 m: ~2000 independent
    # cells, so the sample std is within ~0.1 dB of 5.17; 0.5 dB is the tolerance)
    s = make_channel("two-ray", (0.0, 0.0), seed=9, params={"pattern": {"enabled": False}, "link_ref_db_std": 0.0})
    g = np.mgrid[-600:600:7.0, -600:600:7.0]
    base = make_channel("two-ray", (0.0, 0.0), seed=9, params=quiet)
    dev = s.ecn0_db(g[0], g[1], 40.0 + 0 * g[0]) - base.ecn0_db(g[0], g[1], 40.0 + 0 * g[0])
    assert np.std(dev) == pytest.approx(5.17, abs=0.5)


def _plane(e, n):
    return 3.0 + 0.02 * e - 0.05 * n + 1e-4 * e * n  # bilinear: interpolation must reproduce it exactly


def test_field_map_bilinear_npz_csv_and_dbm(tmp_path):
    ax_e = np.array([-400.0, -100.0, 0.0, 50.0, 400.0])
    ax_n = np.array([-300.0, 0.0, 300.0])
    E, N = np.meshgrid(ax_e, ax_n)
    np.savez(tmp_path / "m.npz", east_m=ax_e, north_m=ax_n, ecn0_db=_plane(E, N))
    rows = ["north_m,east_m,ecn0_db"] + [f"{n},{e},{_plane(e, n)!r}" for e, n in zip(E.ravel()[::-1], N.ravel()[::-1])]
    (tmp_path / "m.csv").write_text("\n".join(rows) + "\n")
    rng = np.random.default_rng(1)
    pe, pn = rng.uniform(-400, 400, 50), rng.uniform(-300, 300, 50)
    for f in ("m.npz", "m.csv"):
        ch = make_channel({"model": "field", "path": str(tmp_path / f)}, (1000.0, 2000.0), seed=0)
        assert np.allclose(ch.ecn0_db(1000.0 + pe, 2000.0 + pn, 40.0), _plane(pe, pn), atol=1e-9)  # relative
    # absolute axes; outside the grid the edge holds
    ch = make_channel({"model": "field", "path": str(tmp_path / "m.npz"), "relative": False}, (1000.0, 2000.0))
    assert ch.ecn0_db(np.array([0.0, 900.0]), np.array([0.0, 0.0]), 40.0) == pytest.approx(
        [_plane(0.0, 0.0), _plane(400.0, 0.0)])
    # a ray tracer's received power in dBm: Ec/N0 = P - (-174 + 10 log10(125 kHz) + NF)
    np.savez(tmp_path / "p.npz", east_m=ax_e, north_m=ax_n, power_dbm=np.full(E.shape, -90.0))
    ch = make_channel({"model": "field", "path": str(tmp_path / "p.npz"), "noise_figure_db": 7.0}, (0.0, 0.0))
    assert ch.ecn0_db(0.0, 0.0, 40.0) == pytest.approx(-90.0 + 174.0 - 10 * np.log10(125e3) - 7.0)
    # the shipped example covers the drone box around any rover
    ex = read_field(EXAMPLE_PATH)
    assert ex["east_m"][0] <= -400 and ex["east_m"][-1] >= 400 and ex["relative"] is True


def test_the_example_map_holds_cell_means_not_aliased_point_samples():
    """Within 50 m of the rover the two rays beat with a period under the 5 m grid step (7.7e-4 d^2 m: 0.3 m at
    20 m out, 1.9 m at 50 m), so the map's nodes must be cell means, as bench/make_field_example.py makes them."""
    ex = read_field(EXAMPLE_PATH)
    ch = make_channel("two-ray", (0.0, 0.0), seed=0, params={"link_ref_db_std": 0.0})
    i = int(np.searchsorted(ex["east_m"], -50.0))
    j = int(np.searchsorted(ex["north_m"], -50.0))
    e, n = ex["east_m"][i:i + 21], ex["north_m"][j:j + 21]
    cell = cell_mean_map(ch, e, n, 40.0)
    assert np.abs(ex["values"][j:j + 21, i:i + 21] - cell).max() < 1e-3       # float32 storage
    assert np.abs(cell_mean_map(ch, e, n, 40.0, sub=40) - cell).max() < 0.1    # converged at 20 x 20 points
    point = cell_mean_map(ch, e, n, 40.0, sub=1)
    # point samples alias the lobing: several dB off (|Gamma| ~0.3..0.6 there: +2.3..+4 / -3..-8 dB swings)
    assert np.sqrt(np.mean((point - cell) ** 2)) > 2.0
    # far out the lobes are wider than a cell: the two agree up to the shadowing's sub-cell roughness
    k = int(np.searchsorted(ex["east_m"], 300.0))
    far = (ex["east_m"][k:k + 5], ex["north_m"][j:j + 5])
    assert np.sqrt(np.mean((cell_mean_map(ch, *far, 40.0, sub=1) - cell_mean_map(ch, *far, 40.0)) ** 2)) < 2.0


def test_a_set_of_maps_gives_each_mission_one_by_its_seed(tmp_path):
    """Several maps (a list or a glob; the example is a set of ten shadowing draws): mission seed s flies map
    s mod K, ``index`` pins one, and a set changes nothing else of the flight's draws (its offset, oscillator,
    fast-fading seed), so a one-map path flies exactly what it flew before sets existed."""
    ax = np.array([-500.0, 0.0, 500.0])
    for k in range(3):
        np.savez(tmp_path / f"m{k}.npz", east_m=ax, north_m=ax, ecn0_db=np.full((3, 3), 10.0 * k))
    paths = [str(tmp_path / f"m{k}.npz") for k in range(3)]
    assert map_paths(str(tmp_path / "m*.npz")) == paths
    for spec in (paths, str(tmp_path / "m*.npz")):
        got = [float(make_channel({"model": "field", "path": spec}, (0.0, 0.0), seed=s).ecn0_db(0.0, 0.0, 40.0))
               for s in range(7)]
        assert got == [10.0 * (s % 3) for s in range(7)]
    ch = make_channel({"model": "field", "path": paths, "index": 2}, (0.0, 0.0), seed=3)
    assert float(ch.ecn0_db(0.0, 0.0, 40.0)) == 20.0 and ch.describe()["map_path"] == paths[2]
    # a Generator for a seed draws the map from it
    picks = {float(make_channel({"model": "field", "path": paths}, (0.0, 0.0), seed=np.random.default_rng(s))
                   .ecn0_db(0.0, 0.0, 40.0)) for s in range(30)}
    assert picks == {0.0, 10.0, 20.0}
    one = make_channel({"model": "field", "path": str(EXAMPLE_PATH)}, (30.0, -40.0), seed=20)
    setk = make_channel("field", (30.0, -40.0), seed=20)            # the example set, map 20 mod 10 = draw 0
    assert setk.map_path == str(EXAMPLE_PATH) and (one.draw, one.fast_seed) == (setk.draw, setk.fast_seed)
    with pytest.raises(ChannelError, match="no file matches"):
        make_channel({"model": "field", "path": str(tmp_path / "none*.npz")}, (0.0, 0.0))
    with pytest.raises(ChannelError, match="index 3: the path names 3 map"):
        make_channel({"model": "field", "path": paths, "index": 3}, (0.0, 0.0))


def test_the_example_set_is_ten_independent_shadowing_draws_around_one_mean():
    """The example's ten maps are the two-ray mean plus draws 0..9 of its 5.2 dB shadowing. 150..450 m out, two
    draws differ by sqrt(2) x 5.2 = 7.4 dB RMS; one draw is 5.2 dB RMS off the shadowing-free mean, the mean of
    the ten 5.2 / sqrt(10) = 1.6 dB."""
    paths = map_paths(EXAMPLE_SET)
    assert [Path(x).name for x in paths] == ["field_example.npz"] + [f"field_example_{k}.npz" for k in range(1, 10)]
    maps = np.stack([read_field(x)["values"] for x in paths])
    ex = read_field(EXAMPLE_PATH)
    E, N = np.meshgrid(ex["east_m"], ex["north_m"])
    ring = (np.hypot(E, N) > 150) & (np.hypot(E, N) < 450)
    d = [np.sqrt(np.mean((maps[a] - maps[b])[ring] ** 2)) for a, b in ((0, 1), (2, 3), (4, 5), (6, 7), (8, 9))]
    assert all(6.0 < x < 9.0 for x in d), d        # 7.4 dB, the 28-m field spans ~10^3 correlation cells there
    clean = make_channel("two-ray", (0.0, 0.0), seed=0, params={"link_ref_db_std": 0.0,
                                                                 "shadowing": {"std_db": 0.0}})
    sub = (slice(None, None, 8), slice(None, None, 8))   # every 8th node: the mean-free check needs few
    mean0 = cell_mean_map(clean, ex["east_m"][sub[1]], ex["north_m"][sub[0]], 40.0, sub=4)
    r = ring[sub]
    one = np.sqrt(np.mean((maps[0][sub] - mean0)[r] ** 2))
    avg = np.sqrt(np.mean((maps.mean(0)[sub] - mean0)[r] ** 2))
    assert 4.0 < one < 6.5 and avg < 0.5 * one, (one, avg)


def test_a_map_with_an_altitude_axis_is_linear_in_altitude_between_its_layers(tmp_path):
    """A ray tracer's maps at several heights: layers at 20, 50 and 100 m of a function bilinear in (e, n) and
    piecewise linear in altitude, so the interpolation must reproduce it exactly; outside, the edge layers."""
    ax_e = np.array([-400.0, -100.0, 0.0, 50.0, 400.0])
    ax_n = np.array([-300.0, 0.0, 300.0])
    alts = np.array([20.0, 50.0, 100.0])
    E, N = np.meshgrid(ax_e, ax_n)
    slope = {20.0: 0.0, 50.0: -6.0, 100.0: -9.0}                 # dB added per layer
    vals = np.stack([_plane(E, N) + slope[h] for h in alts])
    np.savez(tmp_path / "m3.npz", east_m=ax_e, north_m=ax_n, alt_m=alts, ecn0_db=vals)
    rows = ["alt_m,east_m,north_m,ecn0_db"] + [f"{h},{e},{n},{_plane(e, n) + slope[h]!r}"
                                               for h in alts[::-1] for e, n in zip(E.ravel(), N.ravel())]
    (tmp_path / "m3.csv").write_text("\n".join(rows) + "\n")
    rng = np.random.default_rng(2)
    pe, pn = rng.uniform(-400, 400, 60), rng.uniform(-300, 300, 60)
    h = np.r_[rng.uniform(20, 100, 40), [5.0] * 10, [150.0] * 10]
    add = np.interp(h, alts, [slope[a] for a in alts])          # np.interp clamps at the ends, as the map does
    for f in ("m3.npz", "m3.csv"):
        assert read_field(tmp_path / f)["alt_m"].tolist() == alts.tolist()
        ch = make_channel({"model": "field", "path": str(tmp_path / f)}, (1000.0, 2000.0), seed=0)
        assert np.allclose(ch.ecn0_db(1000.0 + pe, 2000.0 + pn, h), _plane(pe, pn) + add, atol=1e-9)
    # a one-layer map holds at every altitude (its alt_m a scalar: information)
    np.savez(tmp_path / "m1.npz", east_m=ax_e, north_m=ax_n, alt_m=np.array(40.0), ecn0_db=vals[0])
    ch = make_channel({"model": "field", "path": str(tmp_path / "m1.npz")}, (0.0, 0.0))
    assert np.allclose(ch.ecn0_db(pe, pn, h), _plane(pe, pn), atol=1e-9)
    # cell_mean_map makes a layer per altitude from any model
    tr = make_channel("two-ray", (0.0, 0.0), seed=0, params={"link_ref_db_std": 0.0})
    st = cell_mean_map(tr, ax_e, ax_n, [30.0, 60.0], sub=2)
    assert st.shape == (2, 3, 5) and np.allclose(st[1], cell_mean_map(tr, ax_e, ax_n, 60.0, sub=2))


def test_bad_field_files_are_named(tmp_path):
    ax = np.array([0.0, 1.0, 2.0])
    cases = {
        "nomap.npz": dict(east_m=ax, north_m=ax),
        "shape.npz": dict(east_m=ax, north_m=ax, ecn0_db=np.zeros((2, 3))),
        "nan.npz": dict(east_m=ax, north_m=ax, ecn0_db=np.full((3, 3), np.nan)),
        "axis.npz": dict(east_m=ax[::-1], north_m=ax, ecn0_db=np.zeros((3, 3))),
        "alt.npz": dict(east_m=ax, north_m=ax, alt_m=np.array([40.0, 20.0]), ecn0_db=np.zeros((2, 3, 3))),
        "layers.npz": dict(east_m=ax, north_m=ax, alt_m=np.array([20.0, 40.0]), ecn0_db=np.zeros((3, 3))),
    }
    for name, arrays in cases.items():
        np.savez(tmp_path / name, **arrays)
    (tmp_path / "holes.csv").write_text("east_m,north_m,ecn0_db\n0,0,1\n1,0,1\n0,1,1\n")
    (tmp_path / "holes3.csv").write_text("east_m,north_m,alt_m,ecn0_db\n0,0,20,1\n1,0,20,1\n0,0,40,1\n1,0,40,1\n"
                                         "0,1,20,1\n1,1,20,1\n0,1,40,1\n")
    (tmp_path / "cols.csv").write_text("x,y,z\n0,0,1\n")
    for name, msg in (("nomap.npz", "lacks a map"), ("shape.npz", "has shape"), ("nan.npz", "non-finite"),
                      ("axis.npz", "strictly increasing"), ("alt.npz", "alt_m must be.*strictly increasing"),
                      ("layers.npz", r"has shape \(3, 3\), the axes say \(2, 3, 3\) \(altitude"),
                      ("holes.csv", "regular grid"), ("holes3.csv", "regular grid of 2 x 2 x 2"),
                      ("cols.csv", "header"), ("absent.npz", "no such field map")):
        with pytest.raises(ChannelError, match=f"'field'.*{name}.*{msg}"):
            make_channel({"model": "field", "path": str(tmp_path / name)})


# --- the IQ-level twin on a plug-in model
def test_iq_twin_on_a_plug_in_model():
    from afar_blocks.sim.twin_iq import IqTwin
    from afar_blocks.sim.twin_readings import pilot_constants
    tw = IqTwin(35.7285, -78.6980, seed=2, channel="test_channels:Flat",
                overrides={"receiver": {"interference": {"duty": 0.0}}, "fast_fading": {"std_db": 0.0,
                                                                                         "hover_std_db": 0.0}})
    assert tw.channel.name == "flat"
    y, tags = tw.generate(65520)
    assert tags[0][0] == 0 and np.isfinite(y).all()
    # Ec/N0 10 dB, no fading: the pilot's power per sample is noise x Ec/N0 / (samples per chip), so the total
    # power over the noise (both scaled by the same offset) is 1 + 10 / 16 = 1.625 (+-3 %: 65520 noise samples)
    k = pilot_constants()
    g2 = tw.gain ** 2
    p = np.mean(np.abs(y) ** 2) / g2 / 10 ** (tw.noise_dbfs / 10)
    assert k["sps"] == 16 and p == pytest.approx(1 + 10 / 16, rel=0.03)
    bad = IqTwin(35.7285, -78.6980, seed=2, channel="test_channels:NanFar",
                 start_lat=35.7285, start_lon=-78.6900)  # the drone starts 700 m east: NaN there
    with pytest.raises(ChannelError, match="NanFar'"):
        bad.generate(4096)


# --- the apps
def test_afar_sim_and_afar_bench_name_a_bad_channel(tmp_path, capsys):
    from afar_blocks.apps import bench, sim
    assert sim.main(["--readings", "--channel", "nope", "-o", str(tmp_path), "-q"]) == 2
    assert "unknown channel model 'nope'" in capsys.readouterr().err
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"channel": {"model": "field", "path": str(tmp_path / "none.npz")}}))
    assert sim.main(["--readings", "--config", str(cfg), "-o", str(tmp_path), "-q"]) == 2
    assert "none.npz: no such field map" in capsys.readouterr().err
    assert bench.main(["closed-loop", "--missions", "1", "--channel", "test_channels:WrongShape",
                       "-o", str(tmp_path / "x.json")]) == 2
    assert "WrongShape" in capsys.readouterr().err


def test_afar_sim_flies_a_plug_in_channel(tmp_path, repo, venv_python):
    import subprocess
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"channel": {"model": "two-ray", "eps_r": 30.0}}))
    r = subprocess.run([venv_python, str(repo / "apps" / "afar_sim"), "--readings", "--config", str(cfg), "--marks",
                        "15", "--seed", "3", "-o", str(tmp_path), "-q"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    run = next(json.loads(x) for x in (tmp_path / "mission.jsonl").read_text().splitlines()
               if json.loads(x).get("kind") == "run")
    assert run["config"]["channel"] == {"model": "two-ray", "eps_r": 30.0}


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_progress_on_a_terminal_only():
    from afar_blocks.apps.bench import Progress
    quiet = io.StringIO()
    p = Progress(10, "missions", stream=quiet)
    p.update(3)
    p.close()
    assert quiet.getvalue() == ""  # not a terminal: logs and CI stay clean
    tty = _Tty()
    p = Progress(10, "missions", stream=tty)
    p.update(3)
    p.close()
    out = tty.getvalue()
    assert "3/10 missions" in out and "/s" in out and "left" in out and out.endswith("\n")
    off = _Tty()
    Progress(10, stream=off, enabled=False).update(1)
    assert off.getvalue() == ""
