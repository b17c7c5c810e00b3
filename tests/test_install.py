"""The GNU Radio user's path, from a fresh install prefix (tests/afar_install.py: `cmake -B`, `cmake --build`,
`cmake --install`, then only the README's PYTHONPATH / GRC_BLOCKS_PATH / PATH) with the system interpreter
/usr/bin/python3, as gnuradio-companion, grcc and the generated scripts use it (not the venv):
- the package, its data, the GRC blocks, the examples, the apps and the pinned PyPI packages (pymavlink, fastcrc,
  sigmf, defusedxml) land under the prefix, and Debian's numpy is the one imported;
- every installed app starts; GRC's Platform loads the installed blocks;
- `grcc` compiles every installed example; the generated scripts keep the rover's coordinates to all their digits;
- the generated scripts of the hardware-free flowgraphs run (the two replays and the real-time one here, the mission in
  tests/test_sim_grc.py), and a replay run before its recording is filled in says so in one line and writes
  nothing."""
import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import yaml

from afar_install import SYSPY

REPO = Path(__file__).resolve().parents[1]
FLOWGRAPHS = sorted((REPO / "grc").glob("*.grc"))
PINNED = dict(line.split("==") for line in (REPO / "requirements.txt").read_text().splitlines()
              if "==" in line and not line.startswith("#"))
FS = 2e6
PERIOD = 65520  # samples of one PN period at 2 MS/s (degree-12 m-sequence, 16 samples per chip)


def run(cmd, installed, cwd, timeout=120):
    return subprocess.run([str(c) for c in cmd], capture_output=True, text=True, env=installed.env, cwd=cwd,
                          timeout=timeout)


@pytest.fixture(scope="module")
def generated(installed, tmp_path_factory):
    """`grcc -o OUT <prefix>/share/gnuradio/afar/examples/*.grc`, the grcc on PATH (/usr/bin/python3)."""
    out = tmp_path_factory.mktemp("generated")
    r = run(["grcc", "-o", out, *sorted(installed.examples.glob("*.grc"))], installed, out, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return out


def test_everything_lands_under_the_prefix(installed):
    pkg = installed.site / "afar_blocks"
    src = REPO / "python" / "afar_blocks"
    for sub in ("", "core", "sim", "sim/channels", "apps"):
        for pattern in ("*.py", "*.json", "*.npz"):   # the code and its data (the field example set, for one)
            want = {p.name for p in (src / sub).glob(pattern)}
            got = {p.name for p in (pkg / sub).glob(pattern)}
            assert want <= got, f"{sub or 'afar_blocks'}: not installed: {sorted(want - got)}"
    assert (pkg / "sim" / "afar_channel.json").is_file()
    assert len(list((pkg / "sim" / "channels").glob("field_example*.npz"))) == 10
    blocks = {p.name for p in installed.blocks.glob("afar_blocks_*.block.yml")}
    assert blocks == {p.name for p in (REPO / "grc").glob("*.block.yml")}
    assert {p.name for p in installed.examples.glob("*.grc")} == {p.name for p in FLOWGRAPHS}
    # only our apps in <prefix>/bin: pymavlink's console scripts stay out
    assert {p.name for p in installed.bin.iterdir()} == {p.name for p in (REPO / "apps").glob("afar_*")}
    for name, version in PINNED.items():
        assert list(installed.site.glob(f"{name}-{version}.dist-info")), f"{name}=={version} not installed"
    assert not list(installed.site.glob("numpy*")), "a numpy next to the package would shadow Debian's"


def test_system_interpreter_imports_package_and_dependencies_from_the_prefix(installed, tmp_path):
    code = ("import afar_blocks, afar_blocks.core.waveform as w, numpy, pymavlink, sigmf, fastcrc, defusedxml;"
            "from afar_blocks.sim.channel import load_params; from afar_blocks import pn_sounder;"
            "from pymavlink import mavutil; "
            "assert load_params()['path_loss']['exponent'] > 1;"
            "print(w.AFAR_PILOT.period_samples, numpy.__file__);"
            "[print(m.__file__) for m in (afar_blocks, pymavlink, sigmf, fastcrc, defusedxml)]")
    r = run([SYSPY, "-c", code], installed, tmp_path)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.split("\n")
    assert lines[0].split()[0] == str(PERIOD)
    assert lines[0].split()[1].startswith("/usr/lib/python3/dist-packages/numpy"), "not Debian's numpy"
    for path in lines[1:6]:
        assert path.startswith(str(installed.site)), path


@pytest.mark.parametrize("app", sorted(p.name for p in (REPO / "apps").glob("afar_*")))
def test_installed_app_starts(installed, tmp_path, app):
    r = run([installed.bin / app, "--help"], installed, tmp_path)
    assert r.returncode == 0 and app in r.stdout, r.stderr[-2000:]


def test_gnuradio_companion_platform_loads_the_installed_blocks(installed, tmp_path):
    """GRC_BLOCKS_PATH as the README sets it: GRC's Platform finds every block of ours there."""
    code = """
from gnuradio import gr
from gnuradio.grc.core.platform import Platform
p = Platform(version=gr.version(), version_parts=(gr.major_version(), gr.api_version(), gr.minor_version()),
             prefs=gr.prefs())
p.build_library()
import json
print(json.dumps(sorted(b.loaded_from for k, b in p.blocks.items() if k.startswith('afar_blocks_'))))
"""
    r = run([SYSPY, "-c", code], installed, tmp_path)
    assert r.returncode == 0, r.stderr
    loaded = json.loads(r.stdout.strip().splitlines()[-1])
    assert loaded == sorted(str(installed.blocks / p.name) for p in (REPO / "grc").glob("*.block.yml"))


def test_grcc_compiles_every_installed_example(generated):
    for fg in FLOWGRAPHS:
        fg_id = yaml.safe_load(fg.read_text())["options"]["parameters"]["id"]
        assert (generated / f"{fg_id}.py").is_file(), f"{fg.name}: no {fg_id}.py"


def test_generated_script_keeps_the_rover_coordinates(generated, installed, tmp_path):
    """GRC's Float parameters become eng_notation defaults rounded to 6 significant digits (35.7281: 3.7 m off);
    the rover's lat/lon must reach the script's argparse defaults, and the twin, with every digit of the .grc."""
    data = yaml.safe_load((REPO / "grc" / "afar_sim_mission.grc").read_text())
    want = {b["name"]: float(b["parameters"]["value"].strip("'")) for b in data["blocks"]
            if b["name"] in ("rover_lat", "rover_lon")}
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import afar_sim_mission as m;"
            "a = m.argument_parser().parse_args([]); print(a.rover_lat, a.rover_lon)")
    r = run([SYSPY, "-c", code, generated], installed, tmp_path)
    assert r.returncode == 0, r.stderr
    lat, lon = r.stdout.split()
    for text, name in ((lat, "rover_lat"), (lon, "rover_lon")):
        assert len(text.split(".")[1]) >= 7, f"{name} default {text}: fewer than 7 decimals (1e-7 deg = 1 cm)"
        assert float(text) == pytest.approx(want[name], abs=1e-9)
    src = (generated / "afar_sim_mission.py").read_text()
    assert "twin_source(rover_lat=float(rover_lat), rover_lon=float(rover_lon)" in src


def _pilot(installed, where, seconds=0.5):
    """A SigMF recording of the pilot at 10 dB SNR, made by the installed afar_tx (system interpreter)."""
    r = run([installed.bin / "afar_tx", "--sigmf", where / "pilot", "--duration", seconds, "--snr-db", 10],
            installed, where)
    assert r.returncode == 0, r.stderr[-2000:]
    return where / "pilot.sigmf-meta"


@pytest.mark.parametrize("fg_id", ["afar_replay_fg", "afar_replay_cfile_fg"])
def test_generated_replay_runs_with_the_system_interpreter(generated, installed, tmp_path, fg_id):
    meta = _pilot(installed, tmp_path)
    args = ["--recording", meta]
    if fg_id == "afar_replay_cfile_fg":  # cf32_le SigMF data is a raw complex64 file
        cfile = tmp_path / "pilot.cfile"
        shutil.copy(meta.with_suffix(".sigmf-data"), cfile)
        args = ["--recording", cfile, "--samp-rate", FS]
    r = run([SYSPY, generated / f"{fg_id}.py", *args, "--out-prefix", tmp_path / "out"], installed, tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    power = np.fromfile(tmp_path / "out_power_db.f32", np.float32)
    quality = np.fromfile(tmp_path / "out_quality_db.f32", np.float32)
    # one item per whole PN period: 0.5 s at 2 MS/s = 15.26 periods of 65520 samples
    assert power.size == quality.size == int(0.5 * FS) // PERIOD
    assert np.all(quality[2:] > 65)  # locked on a 10 dB pilot: near AERPAW's clean 72 dB


def test_generated_realtime_replay_runs_and_reports_its_losses(generated, installed, tmp_path):
    """grc/afar_realtime_replay.grc: the AFAR Real-Time Source (the pilot made on the wall clock, dropped when not
    taken) through the sounder for 2 s of samples, then the source's counters printed by the flowgraph's snippet.
    No count of losses is asserted (that is a real-time outcome of the machine: tests/test_realtime_mission.py),
    only that the chain ran, read the pilot and said what it lost."""
    r = run([SYSPY, generated / "afar_realtime_replay_fg.py", "--duration", 2, "--ecn0-db", 10, "--out-prefix",
             tmp_path / "out"], installed, tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    m = re.search(r"afar_realtime_replay: (\d+) overflows, (\d+) samples lost, (\d+) made late, (\d+) delivered",
                  r.stdout)
    assert m, r.stdout[-2000:]
    power = np.fromfile(tmp_path / "out_power_db.f32", np.float32)
    quality = np.fromfile(tmp_path / "out_quality_db.f32", np.float32)
    # the head block passes exactly 2 s = 61.05 periods; a gap (an overflow) cuts the period it falls in
    assert 0 < power.size == quality.size <= int(2 * FS) // PERIOD
    # Ec/N0 +10 dB: locked within a few periods, then near AERPAW's clean 72 dB (noise alone gives ~44 +- 8)
    assert np.nanmedian(quality) > 65, quality


@pytest.mark.parametrize("fg_id,label", [("afar_replay_fg", "Recording (.sigmf-meta)"),
                                         ("afar_replay_cfile_fg", "Recording (.cfile, complex64)")])
@pytest.mark.parametrize("recording", [None, "missing.sigmf-meta"])
def test_generated_replay_without_a_recording_says_so_and_writes_nothing(generated, installed, tmp_path, fg_id,
                                                                          label, recording):
    """What a GRC user gets pressing Run before filling in the recording: one line naming the parameter (as an
    argparse usage error: exit status 1), and no empty output files left behind."""
    args = [] if recording is None else ["--recording", recording]
    r = run([SYSPY, generated / f"{fg_id}.py", *args], installed, tmp_path)
    assert r.returncode == 1, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith(f"{fg_id}.py: error: the parameter '{label}' (--recording)"), lines[0]
    assert ("is empty: fill in" if recording is None else "missing") in lines[0]
    assert not list(tmp_path.iterdir()), "output files written"


def test_source_blocks_name_the_empty_parameter():
    from afar_blocks import cfile_source, sigmf_source
    from afar_blocks.core.recording import RecordingError
    for make, label in ((lambda: sigmf_source(""), "Recording (.sigmf-meta)"),
                        (lambda: cfile_source("  ", 2e6), "File (.cfile, complex64)")):
        with pytest.raises(RecordingError, match=re.escape(f"the parameter '{label}' (filename) is empty")):
            make()
