"""``free-space-clipping``: free space to a receiver that clips, as AERPAW's emulator (its digital twin of the
AFAR field) gives it on the emulator flight of ``../shared/data/afar-testbed/2023-11-09-emulator.csv``.

    Ec/N0 = link_db - 10 exponent log10(d),   d the 3-D distance to the rover's antenna (rover_height_m up)

then the calibrated receiver: thermal noise, I and Q clipped at full scale (the plateau of power_db), the
stream's power offset. The emulator's record is clean (quality ~72 dB on every reading in flight: no noise
floor, no interference spell), its power falls as free space beyond ~60 m and is flat at 42.8 dB closer in:
the clipper. ``bench/fit_free_space_clipping.py`` fits ``link_db``, the ``power_offset_db`` that puts the
twin's clipping plateau where the record's is, and the reading-to-reading spread (``fast_fading.std_db``) on
that record with the exponent held at 2 (free space; fitted freely it comes out within a few hundredths of 2,
see the script's report), and writes ``free_space_clipping.json`` beside this file. No shadowing, no antenna
pattern, no interference: the emulator has none of them.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from . import ChannelModel

PARAMS_PATH = Path(__file__).with_name("free_space_clipping.json")


def fitted_defaults() -> dict:
    d = {"link_db": 68.5, "exponent": 2.0, "rover_height_m": 1.5,
         "receiver": {"power_offset_db_mean": 0.0, "power_offset_db_std": 0.0, "interference": {"duty": 0.0}},
         "fast_fading": {"std_db": 0.5, "hover_std_db": 0.5}}
    if PARAMS_PATH.is_file():
        fit = json.loads(PARAMS_PATH.read_text())
        for k in ("link_db", "exponent", "rover_height_m"):
            if k in fit:
                d[k] = fit[k]
        d["receiver"].update(fit.get("receiver", {}))
        d["fast_fading"].update(fit.get("fast_fading", {}))
    return d


class FreeSpaceClipping(ChannelModel):
    name = "free-space-clipping"
    DEFAULTS = fitted_defaults()

    def setup(self, rng):
        link = float(self.params["link_db"] if self._link_fixed is None else self._link_fixed)
        self.link_db = link
        exponent = float(self.params["exponent"])
        if not exponent > 0:
            raise ValueError(f"exponent {exponent!r} must be positive")
        return {"link_db": link, "exponent": exponent}

    def ecn0_db(self, e, n, alt, yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0, t=None):
        _, d3, _ = self.geometry(e, n, alt)
        return self.link_db - 10.0 * self.draw.exponent * np.log10(d3)
