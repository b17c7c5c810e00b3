"""The GNU Radio out-of-tree build: `cmake -B build && cmake --build build && cmake --install build` puts the
package, the GRC blocks, the example flowgraphs and the apps under the prefix, and what is installed works
from there (no source tree on the path): the package imports with its data, an app runs, gnuradio-companion's
Platform loads the installed blocks."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def prefix(tmp_path_factory):
    build = tmp_path_factory.mktemp("build")
    prefix = tmp_path_factory.mktemp("prefix")
    for cmd in (["cmake", "-S", str(REPO), "-B", str(build), f"-DCMAKE_INSTALL_PREFIX={prefix}"],
                ["cmake", "--build", str(build)], ["cmake", "--install", str(build)]):
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, f"{' '.join(cmd)}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return prefix


def _site(prefix: Path) -> Path:
    found = list(prefix.glob("lib/python3*/*-packages/afar_blocks"))
    assert len(found) == 1, found
    return found[0].parent


def _env(prefix):
    env = dict(os.environ, PYTHONPATH=str(_site(prefix)))
    env.pop("PYTHONHOME", None)
    return env


def test_everything_lands_under_the_prefix(prefix):
    site = _site(prefix)
    pkg = site / "afar_blocks"
    src = REPO / "python" / "afar_blocks"
    for sub in ("", "core", "sim", "apps"):
        want = {p.name for p in (src / sub).glob("*.py")}
        got = {p.name for p in (pkg / sub).glob("*.py")}
        assert want <= got, f"{sub or 'afar_blocks'}: not installed: {sorted(want - got)}"
    assert (pkg / "sim" / "afar_channel.json").is_file()
    blocks = {p.name for p in (prefix / "share/gnuradio/grc/blocks").glob("afar_blocks_*.block.yml")}
    assert blocks == {p.name for p in (REPO / "grc").glob("*.block.yml")}
    examples = {p.name for p in (prefix / "share/gnuradio/afar/examples").glob("*.grc")}
    assert examples == {p.name for p in (REPO / "grc").glob("*.grc")}
    apps = {p.name for p in (prefix / "bin").iterdir()}
    assert apps == {p.name for p in (REPO / "apps").glob("afar_*")}


def test_installed_package_and_app_work_without_the_source_tree(prefix, tmp_path):
    env = _env(prefix)
    code = ("import afar_blocks, afar_blocks.core.waveform as w; from afar_blocks.sim.channel import load_params;"
            "import sys; assert '/python/afar_blocks' not in afar_blocks.__file__, afar_blocks.__file__;"
            "assert load_params()['path_loss']['exponent'] > 1;"
            "from afar_blocks import pn_sounder; print(w.AFAR_PILOT.period_samples, pn_sounder.__name__)")
    r = subprocess.run(["/usr/bin/python3", "-c", code], capture_output=True, text=True, env=env, cwd=tmp_path,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["65520", "pn_sounder"]
    r = subprocess.run([str(prefix / "bin" / "afar_replay"), "--help"], capture_output=True, text=True, env=env,
                       cwd=tmp_path, timeout=60)
    assert r.returncode == 0 and "afar_replay" in r.stdout, r.stderr


def test_gnuradio_companion_loads_the_installed_blocks(prefix, tmp_path):
    code = f"""
from gnuradio import gr
from gnuradio.grc.core.platform import Platform
p = Platform(version=gr.version(), version_parts=(gr.major_version(), gr.api_version(), gr.minor_version()),
             prefs=gr.prefs())
p.build_library(path=list(p.config.block_paths) + [{str(prefix / 'share/gnuradio/grc/blocks')!r}])
ours = sorted(k for k in p.blocks if k.startswith('afar_blocks_'))
print(len(ours))
"""
    r = subprocess.run(["/usr/bin/python3", "-c", code], capture_output=True, text=True, env=_env(prefix),
                       cwd=tmp_path, timeout=120)
    assert r.returncode == 0, r.stderr
    assert int(r.stdout.strip().splitlines()[-1]) == len(list((REPO / "grc").glob("*.block.yml")))
