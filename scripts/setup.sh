#!/usr/bin/env bash
# One set-up path for a bare Debian 12 machine: Debian packages (GNU Radio 3.10 and the scientific stack),
# then .venv from the system interpreter with --system-site-packages, then the pinned PyPI packages
# without their dependencies. Idempotent: run it as often as you like; it only installs what is missing.
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
cd "$here"

DEBS=(gnuradio gnuradio-dev cmake g++ make pkg-config
      python3-venv python3-pip python3-numpy python3-scipy python3-sklearn python3-zmq python3-matplotlib
      python3-pytest python3-pytest-timeout python3-hypothesis python3-joblib python3-jsonschema python3-lxml
      python3-psutil python3-pyfftw  # pyfftw: FFTW for the sounder (core/fftplan.py; pocketfft without it)
      python3-distributed python3-dask)  # afar_bench closed-loop --backend dask (Debian's: numpy stays Debian's)
# gnuradio-companion's GUI (Gtk 3 and Pango through gi, which Debian's gnuradio only recommends), and Xvfb for the
# tests that open it (tests/test_grc_gui.py)
DEBS+=(gir1.2-gtk-3.0 gir1.2-pango-1.0 python3-gi python3-gi-cairo python3-cairo python3-yaml python3-mako xvfb xauth)

missing=()
for p in "${DEBS[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing Debian packages: ${missing[*]}"
  SUDO=""
  if [ "$(id -u)" -ne 0 ]; then
    command -v sudo >/dev/null || { echo "setup: need root or sudo to install ${missing[*]}" >&2; exit 1; }
    SUDO=sudo
  fi
  export DEBIAN_FRONTEND=noninteractive
  $SUDO apt-get update -q
  $SUDO apt-get install -y -q --no-install-recommends "${missing[@]}"
fi

SYSPY=/usr/bin/python3
"$SYSPY" -c "from gnuradio import gr; assert gr.version().startswith('3.10'), gr.version()" \
  || { echo "setup: GNU Radio 3.10 does not import in $SYSPY" >&2; exit 1; }

if [ ! -x .venv/bin/python ] || ! .venv/bin/python -c "import gnuradio" 2>/dev/null; then
  rm -rf .venv
  # --without-pip: Debian's pip (python3-pip, seen through --system-site-packages) installs into the venv just the
  # same; ensurepip's own copy of pip took 5..9 s of a fresh clone's set-up
  "$SYSPY" -m venv --system-site-packages --without-pip .venv
fi
# The pinned wheels are kept in .venv/wheelhouse: the venv installs from there, and so do the CMake build
# (`make build` passes it as AFAR_WHEELHOUSE) and the install tests, without the network.
.venv/bin/python -m pip wheel -q --no-deps --no-build-isolation -w .venv/wheelhouse -r requirements.txt
# --no-compile, then byte-compile only the modules the package imports: pip compiling all of pymavlink's 43 MB of
# dialects took 10..11 s; the others compile when first imported
.venv/bin/python -m pip install -q --no-deps --no-index --no-compile --find-links .venv/wheelhouse -r requirements.txt

# The package is used from the source tree: a .pth file puts python/ on the path of the venv.
site=$(.venv/bin/python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")
mav="$site/pymavlink"
.venv/bin/python -m compileall -q -l "$mav" "$mav/dialects" "$mav/dialects/v20/__init__.py" \
  "$mav/dialects/v20/ardupilotmega.py" "$mav/dialects/v20/common.py" "$mav/dialects/v10/__init__.py" \
  "$mav/dialects/v10/ardupilotmega.py" "$site/sigmf" "$site/fastcrc" "$site/defusedxml" >/dev/null
echo "$here/python" > "$site/gr_afar_dev.pth"

# Every app gets a wrapper in .venv/bin that runs it with the venv's interpreter.
for app in apps/afar_*; do
  [ -f "$app" ] || continue
  name=$(basename "$app")
  printf '#!/bin/sh\nexec "%s/.venv/bin/python" "%s/%s" "$@"\n' "$here" "$here" "$app" > ".venv/bin/$name"
  chmod +x ".venv/bin/$name"
done

# Guard: numpy must be Debian's, and GNU Radio, pymavlink and sigmf must import from the venv.
.venv/bin/python - <<'PY'
import numpy, sys
assert numpy.__file__.startswith("/usr/lib/python3/dist-packages"), f"numpy from {numpy.__file__}: not Debian's"
from gnuradio import gr, digital, blocks, channels, filter  # noqa: F401
import pymavlink, sigmf, sklearn, scipy, zmq, matplotlib  # noqa: F401
import dask, distributed  # noqa: F401
assert distributed.__file__.startswith("/usr/lib/python3/dist-packages"), f"distributed from {distributed.__file__}"
import afar_blocks.core  # noqa: F401
print(f"setup: ok (GNU Radio {gr.version()}, numpy {numpy.__version__}, python {sys.version.split()[0]})")
PY
