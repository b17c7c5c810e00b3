"""afar_monitor as an operator sees it: a short mission of each level flown by `afar_sim` (a process of its own)
publishing on a loopback ZMQ socket, recorded by `afar_monitor --record` (another process) to JSON lines once
per module, then replayed into the renderer; the frame's matplotlib artists are inspected for every element
the view promises (drone and heading, path, samples coloured by power with a colour bar, both boxes in colours
that show on white, axes in metres of the launch point, the 50/90 % credible regions, the estimate and its
sigma circle, the truth, the time, phase, link and pilot status, the marks). The mark PNGs' figure is checked
for the same style."""
import json
import math
import os
import signal
import socket
import subprocess
import time

import numpy as np
import pytest
from matplotlib.colors import to_rgb

from afar_blocks.apps import plots
from afar_blocks.apps.monitor import LiveView, MonitorState, read_stream
from afar_blocks.core import messages
from afar_blocks.core.credible import credible_grid, credible_payload, hpd_levels
from afar_blocks.core.field import AFAR_FIELD

# ArduCopter's default climb (2.5 m/s) would be a third of a short mission: brisker here, as test_sim_e2e does
BRISK = {"speed_up": 5.0, "speed_dn": 3.0, "land_speed": 1.0, "rtl_loit_time": 1.0}


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _record(repo, venv_python, tmp, sim_args, timeout):
    """Fly `afar_sim SIM_ARGS` publishing on a free loopback port while `afar_monitor --record` keeps the stream;
    returns (stream, summary, out folder)."""
    endpoint = f"tcp://127.0.0.1:{_free_port()}"
    stream = tmp / "stream.jsonl"
    env = {k: v for k, v in os.environ.items() if k != "DISPLAY"}
    mon = subprocess.Popen([venv_python, str(repo / "apps" / "afar_monitor"), "--connect", endpoint, "--record",
                            str(stream)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.monotonic() + 30
        while not stream.exists() and time.monotonic() < deadline:  # created just before it subscribes
            time.sleep(0.05)
        time.sleep(0.3)
        out = tmp / "sim"
        r = subprocess.run([venv_python, str(repo / "apps" / "afar_sim"), *map(str, sim_args), "--zmq", endpoint,
                            "--out", str(out), "-q"], capture_output=True, text=True, timeout=timeout)
        assert r.returncode == 0, r.stdout + r.stderr
        time.sleep(0.5)
    finally:
        mon.send_signal(signal.SIGINT)
        _, err = mon.communicate(timeout=20)
    assert mon.returncode == 0, err
    return read_stream(stream), json.loads((out / "summary.json").read_text()), out


@pytest.fixture(scope="module")
def reading_stream(tmp_path_factory, repo, venv_python):
    tmp = tmp_path_factory.mktemp("mon_readings")
    return _record(repo, venv_python, tmp, ["--readings", "--seed", 3, "--marks", "20,40", "--speedup", 25],
                   timeout=120)


@pytest.fixture(scope="module")
def iq_stream(tmp_path_factory, repo, venv_python):
    tmp = tmp_path_factory.mktemp("mon_iq")
    cfg = tmp / "short.json"
    cfg.write_text(json.dumps({"mission": {"marks_s": [15.0, 30.0], "end_action": "hold"}, "vehicle": BRISK}))
    return _record(repo, venv_python, tmp, ["--iq", "--seed", 7, "--config", cfg], timeout=400)


def _topics(stream):
    out = {}
    for topic, msg, _ in stream:
        out.setdefault(topic, []).append(msg)
    return out


def test_the_reading_level_publishes_what_the_iq_level_does(reading_stream, iq_stream):
    rd, iq = _topics(reading_stream[0]), _topics(iq_stream[0])
    assert set(rd) == set(iq) == {"telemetry", "status", "sample", "estimate", "map", "target"}
    for level in (rd, iq):
        for topic in ("telemetry", "sample", "estimate", "map", "target"):
            for m in level[topic]:
                messages.check(topic, m)  # the message contract, on both levels
        for m in level["status"]:  # the bridge's status (on both levels) names no source
            messages.check("status", m, required=("t", "event"))
    # the same schema: every key one level's messages carry, the other's carry too (the bridge's status
    # events name different details of what it did, so only the shared events are compared there)
    for topic in ("telemetry", "sample", "map", "target"):
        assert set().union(*map(set, rd[topic])) == set().union(*map(set, iq[topic])), topic
    for level, summary in ((rd, reading_stream[1]), (iq, iq_stream[1])):
        marks = sorted(m["mark"] for m in level["estimate"] if m["mark"] != "live")
        assert marks == sorted(m["mark"] for m in summary["marks"])
        truth = [m for m in level["status"] if m.get("event") == "truth"]
        assert truth and (truth[-1]["lat"], truth[-1]["lon"]) == tuple(summary["rover"])
        phases = [m["phase"] for m in level["status"] if m.get("event") == "phase"]
        assert phases[-1] == "done" and "search" in phases
        # the default preset's map carries the posterior's credible levels, small
        cred = [m["credible"] for m in level["map"] if "credible" in m]
        assert cred and all(len(json.dumps(c)) < 5000 for c in cred)
        # telemetry at the bridge's 10 Hz over the mission (from the first takeoff status to the end)
        tel = level["telemetry"]
        assert len(tel) >= 8 * (tel[-1]["t"] - tel[0]["t"])


def _frame(stream):
    """The state part-way into the search: after the first mark, a map with its credible region and the truth."""
    st = MonitorState()
    after = None
    for i, (topic, msg, tw) in enumerate(stream):
        st.add(topic, msg, tw)
        if after is None and st.marks and st.map and st.map.get("credible") and st.truth and st.phase == "search":
            after = i + 30
        if after is not None and i >= after:
            break
    assert after is not None, "the stream never had a mark, a map and the truth during the search"
    return st


def _rendered(stream):
    st = _frame(stream)
    view = LiveView(interactive=False)
    view.draw(st)
    view.fig.canvas.draw()
    return st, view


def _lines(ax):
    return {ln.get_label(): ln for ln in ax.get_lines()}


@pytest.mark.parametrize("level", ["readings", "iq"])
def test_a_frame_draws_every_element(level, reading_stream, iq_stream):
    stream, summary, _ = reading_stream if level == "readings" else iq_stream
    st, view = _rendered(stream)
    ax, fr = view.ax, view.frame
    lines = _lines(ax)

    def en(lat, lon):
        return tuple(float(v) for v in fr.to_en(lat, lon))

    # axes in metres of the launch point, no offset ("-7.869e1") on either axis; the launch at (0, 0)
    assert ax.get_xlabel() == "east of launch (m)" and ax.get_ylabel() == "north of launch (m)"
    for axis in (ax.xaxis, ax.yaxis):
        assert axis.get_major_formatter().get_offset() == ""
        ticks = [float(t.get_text().replace("\u2212", "-")) for t in axis.get_ticklabels() if t.get_text()]
        assert ticks and max(abs(t) for t in ticks) < 1000  # metres across a 300 m field, not degrees
    assert np.allclose(lines["launch"].get_xydata(), [[0, 0]])
    # both boxes drawn, in colours that show on a white background, and where the boxes are
    for name, box in (("drone box", AFAR_FIELD.drone_box), ("rover box", AFAR_FIELD.rover_box)):
        ln = lines[name]
        assert sum(to_rgb(ln.get_color())) < 2.4, (name, ln.get_color())  # white is 3.0
        e, n = ln.get_xdata(), ln.get_ydata()
        w, h = box.size_m()
        assert abs((e.max() - e.min()) - w) < 1.0 and abs((n.max() - n.min()) - h) < 1.0  # the box's size in metres
    assert to_rgb(lines["drone box"].get_color()) != to_rgb(lines["rover box"].get_color())
    # the drone now, where the last telemetry says, with a heading arrow pointing its way
    tel = st.tel
    assert np.allclose(lines["drone"].get_xydata()[0], en(tel["lat"], tel["lon"]), atol=0.01)
    arrow = [p for p in ax.patches if p.get_gid() == "heading"]
    assert len(arrow) == 1
    xy = arrow[0].get_xy()
    tip = xy[np.argmax(np.hypot(*(xy - en(tel["lat"], tel["lon"])).T))] - en(tel["lat"], tel["lon"])
    bearing = math.degrees(math.atan2(tip[0], tip[1])) % 360
    assert abs((bearing - tel["heading_deg"] + 180) % 360 - 180) < 2.0  # the arrow's tip lies along the heading
    # the path: every telemetry position so far
    assert len(lines["path"].get_xdata()) == len(st.path)
    # samples coloured by power, on the colour bar's scale
    sc = [c for c in ax.collections if c.get_label() == "samples (power)"]
    assert len(sc) == 1
    meas = [s for s in st.samples if s.get("kind") in ("measured", "saturated")]
    assert np.allclose(sorted(sc[0].get_array()), sorted(s["power_db"] for s in meas))
    assert "power (dB)" in view.cax.get_ylabel()
    assert sc[0].norm.vmin < sc[0].norm.vmax and view.cax.collections + view.cax.images  # the bar is drawn
    # the credible regions: two contour sets (50 %, 90 %), the 50 % region inside the 90 % one
    labels = set(lines)
    assert {"50 % region", "90 % region"} <= labels
    _, ce, cn, lev = credible_grid(st.map["credible"])
    assert (lev <= 0.5).sum() < (lev <= 0.9).sum()
    purple = [c for c in ax.collections if len(c.get_paths()) and c.get_edgecolor().size
              and np.allclose(c.get_edgecolor()[0, :3], to_rgb(plots.CREDIBLE_COLOR))]
    assert len(purple) >= 2  # a contour line per level, drawn
    # the estimate with its sigma circle, and the truth
    e = st.live
    assert np.allclose(lines[[k for k in lines if k.startswith("estimate")][0]].get_xydata()[0],
                       en(e["lat"], e["lon"]), atol=0.01)
    circ = [p for p in ax.patches if p.get_gid() == "sigma_circle"]
    assert len(circ) == 1 and abs(circ[0].get_radius() - e["sigma_m"]) < 1e-6
    assert np.allclose(circ[0].center, en(e["lat"], e["lon"]), atol=0.01)
    assert np.allclose(lines["truth (twin)"].get_xydata()[0], en(*summary["rover"]), atol=0.01)
    # the zoom, centred on the estimate, holds its sigma circle and the truth too
    zx, zy = view.zax.get_xlim(), view.zax.get_ylim()
    assert np.allclose((np.mean(zx), np.mean(zy)), en(e["lat"], e["lon"]), atol=0.01)
    assert zx[1] - zx[0] >= min(2 * e["sigma_m"], 50.0) - 1e-6  # the circle's width (within the zoom's limits)
    assert {"truth (twin)", "estimate"} <= {k.split(" (")[0] if k.startswith("estimate") else k
                                            for k in _lines(view.zax)}
    # the title says the mission time and the phase; the panel the rest
    title = view.fig._suptitle.get_text()
    tm = st.t_mission()
    assert f"mission time {tm:.1f} s" in title and "phase SEARCH" in title
    panel = "\n".join(t.get_text() for t in view.pax.texts)
    for word in ("MISSION", "DRONE", "GPS", "LINK", "PILOT", "SAMPLES", "ESTIMATE", "MARKS", "TRUTH"):
        assert word in panel, word
    assert f"alt {tel['alt_m']:5.1f} m" in panel and "3D fix" in panel and "up" in panel
    first = sorted(st.marks.values(), key=lambda m: m["t_mission"])[0]
    assert f"{first['mark']:<5s} given" in panel
    view.close()


def test_the_same_elements_at_both_levels(reading_stream, iq_stream):
    kinds = []
    for stream in (reading_stream[0], iq_stream[0]):
        st, view = _rendered(stream)
        kinds.append((sorted(ln.get_label().split(" (")[0] for ln in view.ax.get_lines()
                             if not ln.get_label().startswith("_")),
                      sorted(p.get_gid() for p in view.ax.patches if p.get_gid()),
                      [t.get_text() for t in view.pax.texts][::2]))
        view.close()
    assert kinds[0][:2] == kinds[1][:2]
    assert [h for h in kinds[0][2] if h] == [h for h in kinds[1][2] if h]  # the panel's headings


def test_replay_writes_a_png(reading_stream, repo, venv_python, tmp_path):
    _, _, out = reading_stream
    stream = out.parent / "stream.jsonl"
    png = tmp_path / "frame.png"
    r = subprocess.run([venv_python, str(repo / "apps" / "afar_monitor"), "--replay", str(stream), "--png", str(png),
                        "--until", "30"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20000
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"topic": "status", "msg": {}}\nnot json\n')
    r = subprocess.run([venv_python, str(repo / "apps" / "afar_monitor"), "--replay", str(bad), "--png",
                        str(tmp_path / "x.png")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "bad.jsonl:2" in r.stderr and not (tmp_path / "x.png").exists()


def test_the_mark_pictures_share_the_style(reading_stream):
    """map_figure (the PNGs at the marks) on a real map built from the recorded mission's samples."""
    from afar_blocks.core.mission_record import map_layers
    from afar_blocks.core.radio_map import make_radio_map
    stream, summary, out = reading_stream
    samples = _topics(stream)["sample"]
    rm = make_radio_map("default")
    for s in samples:
        rm.add_sample(s)
    est = rm.estimate()
    fig = plots.map_figure("test", AFAR_FIELD, map_layers(rm), samples, est, tuple(summary["rover"]))
    fig.canvas.draw()
    axes = [a for a in fig.axes if a.get_xlabel()]
    assert len(axes) == 3  # mean, sigma, posterior
    for ax in axes:
        lines = _lines(ax)
        assert ax.get_xlabel() == "east of launch (m)" and ax.xaxis.get_major_formatter().get_offset() == ""
        assert lines["drone box"].get_color() == plots.DRONE_BOX["color"]
        assert lines["rover box"].get_color() == plots.ROVER_BOX["color"]
        assert {"50 % region", "90 % region", "truth (twin)", "estimate"} <= set(lines)
        circ = [p for p in ax.patches if p.get_gid() == "sigma_circle"]
        assert len(circ) == 1 and abs(circ[0].get_radius() - est["sigma_m"]) < 1e-6
        assert any(c.get_label() == "samples (power)" for c in ax.collections)
    bars = [a.get_ylabel() for a in fig.axes if not a.get_xlabel()]
    assert any("power (dB)" in b for b in bars) and any("log10 P" in b for b in bars)
    assert fig.legends  # one legend, under the panels
    import matplotlib.pyplot as plt
    plt.close(fig)
    assert sorted(p.name for p in out.glob("map_*.png")) == ["map_20s.png", "map_40s.png"]


def test_hpd_levels_of_a_gaussian():
    # a 2-D isotropic Gaussian: the HPD region of mass q is the disc of radius sigma sqrt(-2 ln(1 - q)),
    # 1.177 sigma at 50 %, 2.146 sigma at 90 %; on a grid of 0.05 sigma the cell count matches the disc's
    # area to within the cells its rim cuts (2 pi r / 0.05 cells, ~1.5 % of the area here)
    x = np.arange(-5, 5.0001, 0.05)
    X, Y = np.meshgrid(x, x)
    p = np.exp(-(X ** 2 + Y ** 2) / 2)
    lev = hpd_levels(p)
    for q in (0.5, 0.9):
        area = (lev <= q).sum() * 0.05 ** 2
        r = math.sqrt(-2 * math.log(1 - q))
        assert abs(area - math.pi * r * r) / (math.pi * r * r) < 0.03, q
    assert lev.min() > 0 and lev.max() <= 1.0 and lev[100, 100] == lev.min()  # the peak is in every region
    with pytest.raises(ValueError):
        hpd_levels(np.zeros((3, 3)))
    with pytest.raises(ValueError):
        hpd_levels([[1.0, -1.0]])
    with pytest.raises(ValueError):
        hpd_levels([[1.0, math.nan]])


def test_credible_payload_round_trip():
    e = np.linspace(0, 280, 115)
    n = np.linspace(0, 285, 113)
    E, N = np.meshgrid(e, n)
    p = np.exp(-((E - 100) ** 2 + (N - 200) ** 2) / (2 * 30.0 ** 2))
    pay = credible_payload(p, e, n, (35.7, -78.7), stride=2)
    assert len(json.dumps(pay)) < 5000  # a few kB beside the map's ~30 kB of mu and sigma
    origin, ce, cn, lev = credible_grid(json.loads(json.dumps(pay)))
    assert origin == (35.7, -78.7) and lev.shape == (57, 58) and np.allclose(ce, e[::2], atol=0.05)
    assert abs(lev - hpd_levels(p)[::2, ::2]).max() <= 0.01 + 1e-9  # steps of 2 %
    with pytest.raises(ValueError):
        credible_payload(p, e[:-1], n, (35.7, -78.7))
    with pytest.raises(ValueError):
        credible_grid({"origin": [1, 2], "e_m": [0, 1], "n_m": [0, 1], "step": 0.02, "rows": ["###"]})
    with pytest.raises(ValueError):
        credible_grid({"origin": [1, 2], "e_m": [0, 1], "n_m": [0, 1], "step": 0.02, "rows": ["##", "#~"]})
    with pytest.raises(ValueError):
        credible_grid({"e_m": []})
