"""gnuradio-companion itself, as a GRC user opens it: every example grc/*.grc loaded in the real GRC application
(gnuradio.grc.gui: Platform, Application, MainWindow, one page per flowgraph) under Xvfb, with the installed
package and blocks (a fresh prefix, tests/test_install.py's fixture) and the system interpreter /usr/bin/python3.

From inside the running application (this file run as a script with --probe) we read what GRC computed:
FlowGraph.is_valid(), every block's get_error_messages(), and the canvas geometry GRC draws (block sizes come
from the rendered labels, so they exist only once GTK has laid them out): no block, port or comment may cover
another block or its ports. The console (stdout/stderr of gnuradio-companion) is captured and must hold no
error line. `--shots DIR` also renders each canvas to DIR/<name>.png, to look at.

    xvfb-run -a /usr/bin/python3 tests/test_grc_gui.py --probe out.json --shots out/grc grc/*.grc
"""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FLOWGRAPHS = sorted((REPO / "grc").glob("*.grc"))
SYSPY = "/usr/bin/python3"
# What GRC prints when something is wrong (Messages.send_fail_load, flowgraph errors, Python tracebacks, a
# block's import failing while the flowgraph is evaluated, GTK's own criticals).
ERROR_MARKS = ("Error", "error:", "Traceback", "Exception", "CRITICAL", "Failed", "No module named", "Warning:")


def _probe(paths, out_json, shots=None):
    """Runs inside gnuradio-companion's process: the application as main() builds it, then, once every page is
    loaded, records validity, errors and geometry, renders the canvases and exits."""
    import gi
    gi.require_version("Gtk", "3.0")
    gi.require_version("PangoCairo", "1.0")
    import cairo
    from gi.repository import GLib, Gtk
    from gnuradio import gr
    from gnuradio.grc.gui.Platform import Platform  # before Application: the order main() imports them in
    from gnuradio.grc.gui.Application import Application

    platform = Platform(version=gr.version(), version_parts=(gr.major_version(), gr.api_version(),
                        gr.minor_version()), prefs=gr.prefs(), install_prefix=gr.prefix())
    platform.build_library()
    app = Application(paths, platform)
    result = {"pages": []}

    def rect(r):
        return [float(v) for v in r]

    def collect():
        mw = getattr(app, "main_window", None)
        if mw is None or len(mw.get_pages()) < len(paths):
            return True  # not yet: GRC opens the files on APPLICATION_INITIALIZE
        for i, page in enumerate(mw.get_pages()):
            mw.notebook.set_current_page(i)
            while Gtk.events_pending():
                Gtk.main_iteration()
            fg = page.flow_graph
            surface = cairo.ImageSurface(cairo.FORMAT_RGB24, 10, 10)
            cr = cairo.Context(surface)
            fg.create_labels(cr)
            fg.create_shapes()
            blocks = []
            for b in fg.blocks:
                x, y = b.coordinate
                w, h = (b.width, b.height) if b.is_horizontal() else (b.height, b.width)
                blocks.append({
                    "name": b.name, "key": b.key, "enabled": bool(b.enabled), "valid": bool(b.is_valid()),
                    "errors": [str(e) for e in b.get_error_messages()],
                    "body": rect((x, y, x + w, y + h)), "extent": rect(b.get_extents()),
                    "comment": rect(b.get_extents_comment()) if b.comment else None,
                    "ports": [rect((x + p.get_extents()[0], y + p.get_extents()[1],
                                    x + p.get_extents()[2], y + p.get_extents()[3])) for p in b.active_ports()],
                })
            result["pages"].append({"file": page.file_path, "valid": bool(fg.is_valid()),
                                    "errors": [str(e) for e in fg.get_error_messages()], "blocks": blocks})
            if shots:
                x0 = min(b["extent"][0] for b in blocks) - 20
                y0 = min(b["extent"][1] for b in blocks) - 20
                x1 = max(max(b["extent"][2], (b["comment"] or b["extent"])[2]) for b in blocks) + 20
                y1 = max(max(b["extent"][3], (b["comment"] or b["extent"])[3]) for b in blocks) + 20
                img = cairo.ImageSurface(cairo.FORMAT_RGB24, int(x1 - x0), int(y1 - y0))
                cr = cairo.Context(img)
                cr.set_source_rgb(1, 1, 1)
                cr.paint()
                cr.translate(-x0, -y0)
                fg.create_labels(cr)
                fg.create_shapes()
                fg.draw(cr)
                img.write_to_png(str(Path(shots) / (Path(page.file_path).stem + ".png")))
        Path(out_json).write_text(json.dumps(result))
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)

    GLib.timeout_add(500, collect)
    app.run()
    return 1  # the window was closed before the pages were loaded


GAP = 8  # px, GRC's grid: closer than that, a port seems to touch the next block and a connection disappears


def _overlap(a, b, gap=GAP):
    """Two rectangles (x0, y0, x1, y1) closer than ``gap`` to each other (or overlapping)."""
    return a[0] < b[2] + gap and b[0] < a[2] + gap and a[1] < b[3] + gap and b[1] < a[3] + gap


@pytest.fixture(scope="module")
def gui_run(installed, tmp_path_factory):
    if shutil.which("xvfb-run") is None:
        pytest.fail("xvfb-run missing: scripts/setup.sh installs xvfb (Debian) for this test")
    tmp = tmp_path_factory.mktemp("grc_gui")
    home = tmp / "home"
    home.mkdir()
    out = tmp / "probe.json"
    env = dict(installed.env, HOME=str(home), XDG_CONFIG_HOME=str(home / ".config"),
               XDG_CACHE_HOME=str(home / ".cache"), XDG_STATE_HOME=str(home / ".state"), NO_AT_BRIDGE="1")
    cmd = ["xvfb-run", "-a", "-s", "-screen 0 1600x1000x24", SYSPY, __file__, "--probe", str(out),
           *[str(installed.examples / p.name) for p in FLOWGRAPHS]]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tmp, timeout=300)
    assert r.returncode == 0 and out.is_file(), r.stdout[-3000:] + r.stderr[-3000:]
    return json.loads(out.read_text()), r.stdout + r.stderr


def test_gnuradio_companion_console_has_no_error(gui_run):
    _, console = gui_run
    assert "Loading:" in console and ">>> Done" in console, console
    bad = [ln for ln in console.splitlines() if any(m in ln for m in ERROR_MARKS)]
    assert not bad, "\n".join(bad)


def test_every_example_opens_valid(gui_run):
    data, _ = gui_run
    assert sorted(Path(p["file"]).name for p in data["pages"]) == [p.name for p in FLOWGRAPHS]
    for page in data["pages"]:
        errs = {b["name"]: b["errors"] for b in page["blocks"] if b["enabled"] and b["errors"]}
        assert page["valid"] and not page["errors"] and not errs, (page["file"], page["errors"], errs)


def test_no_block_covers_another(gui_run):
    """GRC's own geometry after drawing: a block's body with its ports, and its comment, clear of every other
    block's body, ports and comment by at least one grid step."""
    data, _ = gui_run
    bad = []
    for page in data["pages"]:
        blocks = page["blocks"]
        for i, a in enumerate(blocks):
            for b in blocks[i + 1:]:
                for wa, ra in [("block", a["extent"])] + ([("comment", a["comment"])] if a["comment"] else []):
                    for wb, rb in [("block", b["extent"])] + ([("comment", b["comment"])] if b["comment"] else []):
                        if _overlap(ra, rb):
                            bad.append(f"{Path(page['file']).name}: {a['name']} ({wa}) too close to {b['name']} ({wb})")
    assert not bad, "\n".join(bad)


if __name__ == "__main__":
    if len(sys.argv) > 3 and sys.argv[1] == "--probe":
        args = sys.argv[2:]
        out, shots = args[0], None
        if len(args) > 2 and args[1] == "--shots":
            shots = args[2]
            Path(shots).mkdir(parents=True, exist_ok=True)
            args = args[2:]
        sys.exit(_probe([os.path.abspath(p) for p in args[1:]], out, shots))
    sys.exit(pytest.main([__file__, "-q"]))
