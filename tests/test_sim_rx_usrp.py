"""afar_rx_usrp's mission for the real drone, against the vehicle emulator over a real loopback socket.

There is no B210 here: the USRP source is swapped for a file source (a recording of the pilot made with the
IQ-level twin, played at 2 Msps through a throttle), through RxUsrp's make_source() hook; everything after it
(sounder, filter, mission, bridge, files) is the app's own. With --dry-run the bridge connects and the mission
runs on its telemetry, but no command and no target reaches the autopilot; without it the mission takes over."""
import numpy as np
import pytest

from afar_blocks.core.jsonlog import read_jsonl
from afar_blocks.core.readings import read_readings_csv
from afar_blocks.sim.vehicle import VehicleSim

ROVER = (35.72807, -78.6973)
# MAV_CMD ids the mission would send: DO_SET_MODE, COMPONENT_ARM_DISARM, NAV_TAKEOFF, DO_CHANGE_SPEED
MISSION_COMMANDS = {176, 400, 22, 178}


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """2 s of the pilot as the drone's B210 would get it 60 m from the rover at 40 m (a strong, clean link)."""
    from afar_blocks.sim.twin_iq import IqTwin
    tw = IqTwin(*ROVER, seed=3, start_lat=ROVER[0] + 60 / 111_000, start_lon=ROVER[1], start_alt_m=40.0,
                overrides={"receiver": {"interference": {"duty": 0.0}}}, link_db=None)
    x, _ = tw.generate(4_000_000)
    path = tmp_path_factory.mktemp("rec") / "pilot.cfile"
    x.astype(np.complex64).tofile(path)
    return path


def _file_rx(path):
    import time

    from gnuradio import blocks, gr

    from afar_blocks.apps.rx_usrp import RxUsrp

    class FileRx(RxUsrp):
        """The B210 swapped for a recording played in real time (the test's stand-in; see the module doc)."""

        def make_source(self):
            self.stream_start_time = time.time()  # what set_time_now() gives a B210's rx_time tags
            self._file = blocks.file_source(gr.sizeof_gr_complex, str(path), True)
            self._throttle = blocks.throttle(gr.sizeof_gr_complex, self.options.samp_rate)
            self.connect(self._file, self._throttle)
            return self._throttle
    return FileRx


def _fly(recording, tmp_path, *extra, seconds=6.0):
    from afar_blocks.apps import rx_usrp
    from afar_blocks.core.clock import WallClock
    veh = VehicleSim("tcp:127.0.0.1:0", clock=WallClock(), seed=1, ready_delay_s=0).start()  # 6 s of real time
    try:
        out = tmp_path / "flight"
        rc = rx_usrp.main(["--autopilot", veh.address, "--out", str(out), "--zmq", "none", "-q",
                           "--duration", str(seconds), *extra], flowgraph=_file_rx(recording))
        return rc, veh, out
    finally:
        veh.stop()


def test_dry_run_connects_but_sends_nothing(recording, tmp_path):
    rc, veh, out = _fly(recording, tmp_path, "--dry-run")
    assert rc == 0
    # nothing but the bridge's own stream requests reached the autopilot: no target, no mode, arm, take-off
    assert list(veh.received_targets) == []
    sent = {c[1] for c in veh.commands_received}
    assert not (sent & MISSION_COMMANDS), sent
    st = veh.state()
    assert st.mode == "STABILIZE" and not st.armed
    recs = read_jsonl(out / "mission.jsonl")
    assert recs[0]["kind"] == "run" and recs[0]["dry_run"] is True
    # the link worked: telemetry reached the mission (positions logged), and it said what it would have sent
    assert sum(1 for r in recs if r["kind"] == "position") >= 3
    would = [r for r in recs if r["kind"] == "dry_run"]
    assert would and would[0]["would_send"] == "command" and would[0]["action"] == "guided"
    # the receive chain worked: readings of the recorded pilot, one per PN period, with the pilot found
    rd = read_readings_csv(out / "readings.csv")
    assert rd["t"].size >= 100 and np.nanmedian(rd["quality_db"]) > 65
    assert abs(np.median(rd["t"]) - recs[0]["started_unix"]) < 30  # readings on UNIX time, as the telemetry
    # a flight's records are never overwritten: the same --out again is refused
    from afar_blocks.apps import rx_usrp
    assert rx_usrp.main(["--autopilot", "tcp:127.0.0.1:9", "--out", str(out), "--zmq", "none", "-q"],
                        flowgraph=_file_rx(recording)) == 1


def test_without_dry_run_the_mission_takes_over(recording, tmp_path):
    rc, veh, out = _fly(recording, tmp_path, seconds=6.0)
    assert rc == 0
    sent = {c[1] for c in veh.commands_received}
    # its first command, GUIDED, reached the autopilot and took effect (arm and take-off follow in turn)
    assert 176 in sent and veh.state().mode == "GUIDED", sent
    assert not any(r["kind"] == "dry_run" for r in read_jsonl(out / "mission.jsonl"))


def test_dry_run_needs_an_autopilot(capsys):
    from afar_blocks.apps import rx_usrp
    assert rx_usrp.main(["--dry-run"]) == 2
    assert "needs --autopilot" in capsys.readouterr().err
