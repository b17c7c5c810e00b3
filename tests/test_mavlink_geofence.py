"""The geofence alone (no sockets): every target that may be sent is inside, as encoded on the wire; anything
else is refused or clipped, never passed through. Property-based with hypothesis."""
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from afar_blocks.core.field import AFAR_FIELD, Box
from afar_blocks.core.geofence import E7, Geofence
from afar_blocks.core.mavlink_transport import parse_connection, signing_key_bytes

BOX = AFAR_FIELD.drone_box
CLIP = Geofence(AFAR_FIELD, mode="clip")
REFUSE = Geofence(AFAR_FIELD, mode="refuse")

# Values around and far from the box, with the nasty ones (NaN, inf, huge, tiny, integers, bools, strings).
near_lat = st.floats(BOX.lat_min - 0.002, BOX.lat_max + 0.002)
near_lon = st.floats(BOX.lon_min - 0.002, BOX.lon_max + 0.002)
any_float = st.floats(allow_nan=True, allow_infinity=True)
weird = st.one_of(st.none(), st.booleans(), st.text(max_size=3), st.integers(-10**12, 10**12), any_float)
lat_s = st.one_of(near_lat, near_lat, any_float, weird)
lon_s = st.one_of(near_lon, near_lon, any_float, weird)
alt_s = st.one_of(st.floats(-50, 200), any_float, weird)


def _wire_ok(fence, d):
    return fence.allows_wire(d.lat_e7, d.lon_e7, d.alt_m)


@settings(max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(lat_s, lon_s, alt_s, st.one_of(any_float, weird), st.one_of(any_float, weird))
def test_no_decision_lets_an_outside_target_through(lat, lon, alt, hdg, spd):
    for fence in (CLIP, REFUSE):
        d = fence.check(lat, lon, alt, hdg, spd)
        if d.ok:
            assert _wire_ok(fence, d)
            assert fence.allows(d.lat, d.lon, d.alt_m)
            assert d.heading_deg is None or 0 <= d.heading_deg < 360
            assert d.speed_mps is None or fence.speed_min_mps <= d.speed_mps <= fence.speed_cap_mps
            assert np.float32(d.speed_mps or 1.0) <= fence.speed_cap_mps
        else:
            assert d.action == "refused" and d.reason
        inside = fence.allows(lat, lon, alt)
        if fence is REFUSE:
            assert d.ok == inside  # refuse mode: exactly the inside targets go
        elif d.ok and inside:
            # an inside target is sent where it was asked, up to the 1e-7 degree wire rounding (~1 cm)
            assert abs(d.lat - lat) <= 1e-7 and abs(d.lon - lon) <= 1e-7 and abs(d.alt_m - alt) < 1e-4
            assert d.action == "pass"


@settings(max_examples=500, deadline=None)
@given(st.floats(-90, 90), st.floats(-180, 180), st.floats(-1e4, 1e4))
def test_clip_mode_sends_the_nearest_allowed_point(lat, lon, alt):
    d = CLIP.check(lat, lon, alt)
    assert d.ok and _wire_ok(CLIP, d)
    inner = BOX.shrunk(CLIP.margin_m)
    # the clipped point is the nearest allowed one: on the boundary where the input was beyond it
    assert abs(d.lat - min(max(lat, inner.lat_min), inner.lat_max)) <= 2e-7
    assert abs(d.lon - min(max(lon, inner.lon_min), inner.lon_max)) <= 2e-7
    assert abs(d.alt_m - min(max(alt, 20.0), 100.0)) < 1e-4


def test_non_finite_and_non_numbers_are_always_refused():
    for fence in (CLIP, REFUSE):
        for bad in (math.nan, math.inf, -math.inf, None, "35.728", True, [1], {}):
            assert not fence.check(bad, -78.698, 40).ok
            assert not fence.check(35.728, bad, 40).ok
            assert not fence.check(35.728, -78.698, bad).ok
        assert not fence.check_target("not a dict").ok
        assert not fence.check_target({"lat": 35.728, "lon": -78.698}).ok  # no altitude


def test_margin_edges_at_wire_resolution():
    inner = BOX.shrunk(CLIP.margin_m)
    for lat, lon in ((inner.lat_min, inner.lon_min), (inner.lat_max, inner.lon_max),
                     (inner.lat_min - 1e-9, inner.lon_max + 1e-9)):
        d = CLIP.check(lat, lon, 20.0)
        assert d.ok and _wire_ok(CLIP, d)
        assert CLIP.allows(d.lat_e7 / E7, d.lon_e7 / E7, d.alt_m)
    # one wire step outside the margin is not allowed on the wire
    lo_e7 = CLIP._lat_e7[0]
    assert CLIP.allows_wire(lo_e7, CLIP._lon_e7[0], 20.0)
    assert not CLIP.allows_wire(lo_e7 - 1, CLIP._lon_e7[0], 20.0)
    assert not CLIP.allows_wire(lo_e7, CLIP._lon_e7[0], 19.999)
    assert not CLIP.allows_wire(lo_e7, CLIP._lon_e7[0], float("nan"))
    assert not CLIP.allows_wire(float(lo_e7), CLIP._lon_e7[0], 40.0)  # floats are not wire integers


def test_altitude_limits_that_float32_cannot_hold_exactly():
    f = Geofence(AFAR_FIELD, alt_min_m=20.3, alt_max_m=99.7, speed_cap_mps=4.3)
    d = f.check(35.728, -78.698, 10.0, None, 9.0)
    assert d.ok and 20.3 <= float(np.float32(d.alt_m)) and d.alt_m >= 20.3
    d = f.check(35.728, -78.698, 1000.0, None, 9.0)
    assert d.ok and float(np.float32(d.alt_m)) <= 99.7
    assert float(np.float32(d.speed_mps)) <= 4.3
    ok, alt, act, _ = f.check_altitude(5.0)
    assert ok and act == "clipped" and alt >= 20.3
    assert Geofence(AFAR_FIELD, mode="refuse").check_altitude(120)[0] is False


def test_speed_is_capped_or_left_alone():
    assert CLIP.check_speed(12)[0] == 5.0
    assert CLIP.check_speed(0.2)[0] == 1.0
    assert CLIP.check_speed(3.5)[0] == pytest.approx(3.5)
    for v in (None, math.nan, -1, 0, "fast"):
        assert CLIP.check_speed(v)[0] is None


def test_bad_fence_configurations_are_refused():
    with pytest.raises(ValueError):
        Geofence(AFAR_FIELD, mode="ignore")
    with pytest.raises(ValueError):
        Geofence(AFAR_FIELD, margin_m=200)  # nothing left of a 270 m box
    with pytest.raises(ValueError):
        Geofence(AFAR_FIELD, alt_min_m=50, alt_max_m=40)
    with pytest.raises(ValueError):
        Geofence(AFAR_FIELD, speed_cap_mps=25)  # above the AERPAW 20 m/s limit
    with pytest.raises(ValueError):
        Geofence(AFAR_FIELD, margin_m=math.nan)
    with pytest.raises(ValueError):
        Box(35.73, 35.72, -78.70, -78.69)


def test_connection_strings_follow_mavutil():
    assert parse_connection("tcp:127.0.0.1:5760").kind == "tcp"
    assert parse_connection("udp:0.0.0.0:14550").kind == "udpin"
    assert parse_connection("udpout:10.0.0.2:14550").port == 14550
    s = parse_connection("/dev/ttyACM0:921600")
    assert (s.kind, s.device, s.baud) == ("serial", "/dev/ttyACM0", 921600)
    assert parse_connection("/dev/ttyUSB0,57600").baud == 57600
    assert parse_connection("serial:/dev/ttyS1").baud == 57600
    for bad in ("", "tcp:5760", "tcp:host:port", "udpin:1.2.3.4:70000", "/dev/ttyS0:12345", "http://x", None):
        with pytest.raises(ValueError):
            parse_connection(bad)


def test_signing_keys():
    assert signing_key_bytes(None) is None and signing_key_bytes("") is None
    assert signing_key_bytes("00" * 32) == bytes(32)
    assert len(signing_key_bytes("a passphrase")) == 32
    with pytest.raises(ValueError):
        signing_key_bytes(b"short")
