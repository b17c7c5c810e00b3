"""The other links a drone uses: UDP both ways (as MAVProxy/SITL --out and mavutil udpin/udpout) and a serial
device (a pty standing in for /dev/ttyACM0 at 115200 baud)."""
import os
import select
import socket
import time
import tty

from afar_blocks.core.autopilot import AutopilotBridge
from afar_blocks.core.clock import ScaledClock
from afar_blocks.core.mavlink_transport import mavlink2 as M, new_mavlink, pack
from afar_blocks.sim.vehicle import VehicleSim
from mavlink_testutil import Recorder, command, wait_until

K = 10.0


def _free_udp_port():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def _fly_a_bit(bridge, rec):
    assert wait_until(lambda: bridge.link_up, 10)
    assert wait_until(lambda: len(rec.telemetry) > 10, 10)
    assert command(bridge, rec, {"action": "guided"}, 10)["ok"]
    assert command(bridge, rec, {"action": "arm"}, 10)["ok"]


def test_udp_vehicle_binds_bridge_sends_first():
    clock = ScaledClock(K)
    with VehicleSim("udpin:127.0.0.1:0", clock=clock) as v:
        assert v.address.startswith("udpout:127.0.0.1:")
        rec = Recorder()
        with AutopilotBridge(v.address, clock=clock, on_status=rec.on_status, on_telemetry=rec.on_telemetry) as b:
            _fly_a_bit(b, rec)
        assert v.state().armed


def test_udp_vehicle_sends_to_a_listening_bridge():
    clock = ScaledClock(K)
    port = _free_udp_port()
    rec = Recorder()
    with AutopilotBridge(f"udpin:127.0.0.1:{port}", clock=clock, on_status=rec.on_status,
                         on_telemetry=rec.on_telemetry) as b:
        with VehicleSim(f"udpout:127.0.0.1:{port}", clock=clock) as v:
            _fly_a_bit(b, rec)
            assert v.state().armed


def test_serial_device():
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    ap = new_mavlink(1, 1)
    parser = new_mavlink(0, 0)
    rec = Recorder()
    got = []
    try:
        with AutopilotBridge(f"{path}:115200", on_status=rec.on_status, on_telemetry=rec.on_telemetry) as b:
            t_end = time.monotonic() + 5
            while time.monotonic() < t_end and not (b.link_up and len(rec.telemetry) > 5 and got):
                os.write(master, pack(ap, ap.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                              1, 4, 3)))
                os.write(master, pack(ap, ap.global_position_int_encode(1000, 357280000, -786980000, 140000, 40000,
                                                                        0, 0, 0, 0)))
                r, _, _ = select.select([master], [], [], 0.05)
                if r:
                    got += parser.parse_buffer(os.read(master, 4096)) or []
            assert b.link_up and rec.last_telemetry()["alt_m"] == 40.0
            assert any(m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 255 for m in got)
    finally:
        os.close(master)
        os.close(slave)
