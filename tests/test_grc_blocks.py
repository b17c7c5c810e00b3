"""GRC: every grc/*.block.yml passes GRC's own schema check and loads into GRC's Platform with our grc/ folder on
its block path; every example grc/*.grc compiles with grcc. Glob-based: blocks and flowgraphs added later are
covered without touching this file."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
GRC_DIR = REPO / "grc"
BLOCK_YMLS = sorted(GRC_DIR.glob("*.block.yml"))
FLOWGRAPHS = sorted(GRC_DIR.glob("*.grc"))


def _load_yaml(path):
    from gnuradio.grc.core.io import yaml
    with open(path, encoding="utf-8") as f:
        return yaml.safe_load(f)


@pytest.fixture(scope="module")
def platform():
    """GRC's Platform with the installed GNU Radio blocks plus ours (as gnuradio-companion would load them)."""
    from gnuradio import gr
    from gnuradio.grc.core.platform import Platform
    p = Platform(version=gr.version(), version_parts=(gr.major_version(), gr.api_version(), gr.minor_version()),
                 prefs=gr.prefs())
    p.build_library(path=list(p.config.block_paths) + [str(GRC_DIR)])
    return p


def test_there_is_something_to_check():
    assert BLOCK_YMLS and FLOWGRAPHS


@pytest.mark.parametrize("path", BLOCK_YMLS, ids=lambda p: p.name)
def test_block_yml_schema(path):
    from gnuradio.grc.core import schema_checker
    data = _load_yaml(path)
    checker = schema_checker.Validator(schema_checker.BLOCK_SCHEME)
    passed = checker.run(data)
    # warnings too (e.g. "Ignoring extra key", a typo GRC would silently drop)
    assert passed and not checker.messages, [str(m) for m in checker.messages]
    stem = path.name[: -len(".block.yml")]
    assert data["id"] == stem, f"{path.name}: id must be {stem!r}"
    assert stem.startswith("afar_blocks_")
    assert str(data.get("category", "")).startswith("[AFAR]/"), f"{path.name}: category must be [AFAR]/<Sub>"
    assert data["category"].split("/", 1)[1] in ("Sources", "Sounder", "Mapping", "MAVLink", "Simulation",
                                                 "Monitoring")
    assert "import afar_blocks" in data["templates"]["imports"]
    block = stem[len("afar_blocks_"):]
    assert data["templates"]["make"].startswith(f"afar_blocks.{block}("), "make: afar_blocks.<block>(...)"
    assert (REPO / "python" / "afar_blocks" / f"{block}.py").is_file(), f"no python/afar_blocks/{block}.py"


@pytest.mark.parametrize("path", BLOCK_YMLS, ids=lambda p: p.name)
def test_block_loads_into_platform(platform, path):
    data = _load_yaml(path)
    assert data["id"] in platform.blocks, f"GRC did not load {path.name}"
    blk = platform.blocks[data["id"]]
    assert blk.loaded_from == str(path)
    assert blk.category[0] == "AFAR", blk.category


@pytest.mark.parametrize("path", FLOWGRAPHS, ids=lambda p: p.name)
def test_flowgraph_compiles(path, tmp_path):
    env = dict(os.environ, GRC_BLOCKS_PATH=str(GRC_DIR))
    res = subprocess.run([sys.executable, "/usr/bin/grcc", "-o", str(tmp_path), str(path)], env=env,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    assert list(tmp_path.glob("*.py")), res.stdout
