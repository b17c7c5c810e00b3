"""gr-afar as a GNU Radio user installs it: `cmake -S . -B BUILD -DCMAKE_INSTALL_PREFIX=PREFIX`, `cmake --build`,
`cmake --install`, into a fresh prefix, and the environment the README tells a user to set for that prefix
(PYTHONPATH, GRC_BLOCKS_PATH, PATH), without the source tree or the venv: what runs there runs with the system
interpreter /usr/bin/python3, as gnuradio-companion, grcc and the generated scripts do.

The pinned PyPI packages come from a local wheelhouse (no network in tests): $AFAR_WHEELHOUSE (ctest sets it to
the build's), else the one scripts/setup.sh fills, .venv/wheelhouse."""
import os
import subprocess
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SYSPY = "/usr/bin/python3"


@dataclass
class Installed:
    prefix: Path
    site: Path       # <prefix>/lib/python3.X/site-packages: afar_blocks and the pinned PyPI packages
    blocks: Path     # <prefix>/share/gnuradio/grc/blocks
    examples: Path   # <prefix>/share/gnuradio/afar/examples
    bin: Path
    env: dict        # os.environ less the venv and the source tree, plus the README's three variables


def wheelhouse() -> Path:
    for cand in (os.environ.get("AFAR_WHEELHOUSE"), REPO / ".venv" / "wheelhouse"):
        if cand and list(Path(cand).glob("pymavlink-*.whl")):
            return Path(cand)
    pytest.fail("no wheelhouse with the pinned PyPI packages: run scripts/setup.sh (fills .venv/wheelhouse) "
                "or set AFAR_WHEELHOUSE (ctest does)")


def install(root: Path) -> Installed:
    build, prefix = root / "build", root / "prefix"
    for cmd in (["cmake", "-S", str(REPO), "-B", str(build), f"-DCMAKE_INSTALL_PREFIX={prefix}",
                 f"-DAFAR_WHEELHOUSE={wheelhouse()}"],
                ["cmake", "--build", str(build)], ["cmake", "--install", str(build)]):
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, f"{' '.join(cmd)}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    found = list(prefix.glob("lib/python3*/*-packages/afar_blocks"))
    assert len(found) == 1, found
    site = found[0].parent
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONHOME", "VIRTUAL_ENV", "PYTHONPATH")}
    path = [p for p in env.get("PATH", "").split(os.pathsep) if p and ".venv" not in p]
    env.update(PYTHONPATH=str(site), GRC_BLOCKS_PATH=str(prefix / "share/gnuradio/grc/blocks"),
               PATH=os.pathsep.join([str(prefix / "bin")] + path), OPENBLAS_NUM_THREADS="1")
    return Installed(prefix, site, prefix / "share/gnuradio/grc/blocks", prefix / "share/gnuradio/afar/examples",
                     prefix / "bin", env)
