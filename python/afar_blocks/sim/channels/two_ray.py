"""``two-ray``: the direct and the ground-reflected ray over a flat ground, with the antenna pattern and
log-normal shadowing on top.

    Ec/N0 = link_1m - 20 log10(d_direct) + 20 log10|1 + Gamma(psi) (d1/d2) rho e^{-j k (d2 - d1)}|
            + pattern(el_rover, el_drone) + shadowing(e, n)

- ``link_db``: Ec/N0 at 1 m, drawn per flight as ``link_ref_db_mean +- link_ref_db_std`` at ``ref_m`` = 100 m
  plus free space (20 log10 100): the calibrated twin's Ec/N0 at 100 m on the four testbed flights
  (14.2 +- 4.7 dB, ``afar_channel.json`` ``path_loss``);
- ``Gamma``: Fresnel reflection coefficient of a plane ground of relative permittivity ``eps_r`` (15: medium
  dry ground near 3 GHz, ITU-R P.527; wet ground ~30, sea ~70), ``polarization`` vertical (the AFAR
  antennas) or horizontal, ``rho`` the roughness factor ``exp(-2 (k roughness_m sin psi)^2)`` (0: smooth);
- antenna heights: ``rover_height_m`` (the rover's antenna above its ground: 1.5 m, as on the testbed) and
  ``drone_antenna_m`` (the drone's antenna relative to the altitude it reports; 0);
- ``pattern``: the fitted elevation pattern of the two vertical antennas (``-23.2 |sin el|^8.9`` dB per end,
  averaged: the calibrated twin's, ``afar_channel.json``), the drone's in its body frame (its attitude tilts
  it); ``{"enabled": false}`` for isotropic antennas;
- ``shadowing``: ``std_db`` x a Gaussian random field over the drone's horizontal position with exponential
  covariance over ``corr_m`` (Gudmundson), one draw per seed (5.2 dB over 28 m: the calibrated twin's clear
  line-of-sight part; no blockage here).

The receiver (noise, clipping, interference spells, fast fading, power offset, oscillator) is the calibrated
B210's. Per-flight draws from the seed: the receiver's, then the link budget, then the shadowing field.
"""
from __future__ import annotations

import numpy as np

from ..channel import GaussianField, antenna_pattern_db, two_ray_db
from . import ChannelModel


class TwoRay(ChannelModel):
    name = "two-ray"
    DEFAULTS = {
        "link_ref_db_mean": 14.2, "link_ref_db_std": 4.72, "ref_m": 100.0,
        "eps_r": 15.0, "roughness_m": 0.0, "polarization": "vertical",
        "rover_height_m": 1.5, "drone_antenna_m": 0.0,
        "pattern": {"enabled": True, "shape": "power", "depth_db": 23.16, "sharpness": 8.91},
        "shadowing": {"std_db": 5.17, "corr_m": 27.7, "grid_m": 2.5, "grid_n": 512},
    }

    def setup(self, rng):
        p = self.params
        if p["polarization"] not in ("vertical", "horizontal"):
            raise ValueError(f"polarization {p['polarization']!r}: vertical or horizontal")
        if not float(p["eps_r"]) >= 1.0:
            raise ValueError(f"eps_r {p['eps_r']!r}: a ground's relative permittivity is at least 1")
        u = rng.standard_normal()
        link = (float(p["link_ref_db_mean"]) + float(p["link_ref_db_std"]) * u
                + 20.0 * np.log10(float(p["ref_m"])))
        if self._link_fixed is not None:
            link = float(self._link_fixed)
        self.link_db = link
        sh = p["shadowing"]
        gm, gn = float(sh.get("grid_m", 2.5)), int(sh.get("grid_n", 512))
        origin = (self.rover[0] - 0.5 * gn * gm, self.rover[1] - 0.5 * gn * gm)
        self.shadow = GaussianField(1.0, float(sh["corr_m"]), rng, gm, gn, origin=origin)
        return {"link_db": link, "exponent": 2.0}

    def ecn0_db(self, e, n, alt, yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0, t=None):
        p = self.params
        ht = np.maximum(np.asarray(alt, float) + float(p["drone_antenna_m"]), 0.1)
        hd, d3, _ = self.geometry(e, n, ht)
        v = (self.link_db - 20.0 * np.log10(d3)
             + two_ray_db(hd, ht, self.rover_h, self.wavelength, float(p["eps_r"]), float(p["roughness_m"]),
                          p["polarization"]))
        pp = p["pattern"]
        if pp.get("enabled", True):
            el_r, el_d = self.elevations(e, n, ht, yaw_deg, pitch_deg, roll_deg)
            v = v + antenna_pattern_db(pp, el_r, el_d)
        std = float(p["shadowing"]["std_db"])
        if std > 0:
            v = v + std * self.shadow.unit(e, n)
        return v
