"""ZMQ JSON publishing (core and block in a real flowgraph), afar_monitor, GeoJSON/KML export."""
import json
import subprocess
import time
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from afar_blocks.core import geoexport
from afar_blocks.core.field import AFAR_FIELD
from afar_blocks.core.publisher import JsonPublisher, JsonSubscriber, check_endpoint


def test_publisher_refuses_non_loopback_unless_told():
    with pytest.raises(ValueError, match="loopback"):
        check_endpoint("tcp://0.0.0.0:5556")
    assert check_endpoint("tcp://0.0.0.0:5556", allow_remote=True)
    with pytest.raises(ValueError, match="expected"):
        check_endpoint("udp://127.0.0.1:1")


def _roundtrip(pub, sub, topic, msg, tries=50):
    for _ in range(tries):  # PUB/SUB: the first messages are lost until the subscription is in place
        pub.publish(topic, msg)
        got = sub.recv(0.1)
        if got is not None:
            return got
    return None


def test_publish_subscribe_json_roundtrip():
    with JsonPublisher("tcp://127.0.0.1:*") as pub:
        sub = JsonSubscriber(pub.endpoint)
        got = _roundtrip(pub, sub, "estimate", {"mark": "3min", "lat": 35.728, "lon": -78.697, "sigma_m": float("nan")})
        sub.close()
    assert got == ("estimate", {"mark": "3min", "lat": 35.728, "lon": -78.697, "sigma_m": None})


def test_zmq_publisher_block_in_a_flowgraph():
    import pmt
    from gnuradio import blocks, gr

    import afar_blocks
    from afar_blocks.pmtutil import to_pmt

    tb = gr.top_block()
    pubblk = afar_blocks.zmq_publisher("tcp://127.0.0.1:*")
    strobe = blocks.message_strobe(to_pmt({"t": 1.0, "source": "test", "event": "tick"}), 20)
    tb.msg_connect((strobe, "strobe"), (pubblk, "status"))
    sub = JsonSubscriber(pubblk.endpoint, ["status"])
    tb.start()
    try:
        got = None
        deadline = time.monotonic() + 5
        while got is None and time.monotonic() < deadline:
            got = sub.recv(0.2)
    finally:
        tb.stop()
        tb.wait()
        sub.close()
    assert got == ("status", {"t": 1.0, "source": "test", "event": "tick"})
    assert pubblk.sent > 0


def test_monitor_prints_what_is_published(venv_python, repo):
    with JsonPublisher("tcp://127.0.0.1:*") as pub:
        proc = subprocess.Popen([venv_python, str(repo / "apps" / "afar_monitor"), "--connect", pub.endpoint,
                                 "--print", "--count", "3", "--duration", "20"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 20
        while proc.poll() is None and time.monotonic() < deadline:
            pub.publish("estimate", {"mark": "live", "t_mission": 12.0, "lat": 35.7285, "lon": -78.6975,
                                     "sigma_m": 14.0})
            time.sleep(0.1)
        out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    lines = [l for l in out.splitlines() if l.startswith("[estimate live]")]
    assert len(lines) == 3 and "lat=35.728500" in lines[0]


def test_geojson_and_kml(tmp_path):
    lat = np.linspace(35.7275, 35.7285, 5)
    lon = np.linspace(-78.697, -78.698, 5)
    alt = np.full(5, 40.0)
    alt[2] = np.nan  # a missing fix is left out, not written as NaN
    est = [{"mark": "3min", "t_mission": 180.0, "lat": 35.728, "lon": -78.6973, "sigma_m": 12.0, "error_m": 9.5}]
    gj, km = geoexport.write_path_files(tmp_path, "path", lat, lon, alt, estimates=est, truth=(35.72807, -78.6973),
                                        boxes=geoexport.default_boxes(AFAR_FIELD))
    doc = json.loads(gj.read_text())
    kinds = [f["properties"]["kind"] for f in doc["features"]]
    assert kinds == ["path", "estimate", "truth", "box", "box"]
    coords = doc["features"][0]["geometry"]["coordinates"]
    assert len(coords) == 4 and coords[0][:2] == [-78.697, 35.7275]
    root = ET.fromstring(km.read_text())
    names = [el.text for el in root.iter("{http://www.opengis.net/kml/2.2}name")]
    assert "estimate 3min" in names and "rover (truth)" in names and "drone box" in names
