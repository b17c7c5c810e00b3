"""A mission's path, estimates, truth and boxes as GeoJSON and KML, to open in QGIS or Google Earth."""
from __future__ import annotations

import json
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np

from .field import Box


def _finite_path(lat, lon, alt):
    lat, lon, alt = (np.asarray(v, float) for v in (lat, lon, alt))
    ok = np.isfinite(lat) & np.isfinite(lon) & np.isfinite(alt)
    return lat[ok], lon[ok], alt[ok]


def to_geojson(path_lat, path_lon, path_alt, *, estimates=(), truth=None, boxes=None, name="gr-afar mission"):
    """A GeoJSON FeatureCollection (dict): the path as a LineString (lon, lat, alt), each estimate as a Point
    with its mark, time and sigma, the truth as a Point, and the boxes as Polygons."""
    lat, lon, alt = _finite_path(path_lat, path_lon, path_alt)
    feats = [{"type": "Feature", "properties": {"name": name, "kind": "path"},
              "geometry": {"type": "LineString",
                           "coordinates": [[round(float(b), 8), round(float(a), 8), round(float(c), 2)]
                                           for a, b, c in zip(lat, lon, alt)]}}]
    for est in estimates:
        props = {k: est.get(k) for k in ("mark", "t_mission", "sigma_m", "error_m", "preset") if k in est}
        props["kind"] = "estimate"
        feats.append({"type": "Feature", "properties": props,
                      "geometry": {"type": "Point", "coordinates": [float(est["lon"]), float(est["lat"])]}})
    if truth is not None:
        feats.append({"type": "Feature", "properties": {"kind": "truth", "name": "rover (truth)"},
                      "geometry": {"type": "Point", "coordinates": [float(truth[1]), float(truth[0])]}})
    for bname, box in (boxes or {}).items():
        ring = [[lo, la] for la, lo in box.polygon()]
        feats.append({"type": "Feature", "properties": {"kind": "box", "name": bname},
                      "geometry": {"type": "Polygon", "coordinates": [ring]}})
    return {"type": "FeatureCollection", "features": feats}


def to_kml(path_lat, path_lon, path_alt, *, estimates=(), truth=None, boxes=None, name="gr-afar mission") -> str:
    """The same content as KML 2.2 (path with relative altitude, placemarks, box outlines)."""
    lat, lon, alt = _finite_path(path_lat, path_lon, path_alt)
    coords = " ".join(f"{b:.8f},{a:.8f},{c:.2f}" for a, b, c in zip(lat, lon, alt))
    parts = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        '<kml xmlns="http://www.opengis.net/kml/2.2"><Document>',
        f"<name>{escape(name)}</name>",
        '<Style id="path"><LineStyle><color>ff00aaff</color><width>2</width></LineStyle></Style>',
        '<Style id="box"><LineStyle><color>ffffffff</color><width>1</width></LineStyle>'
        "<PolyStyle><fill>0</fill></PolyStyle></Style>",
        "<Placemark><name>path</name><styleUrl>#path</styleUrl><LineString><altitudeMode>relativeToGround"
        f"</altitudeMode><coordinates>{coords}</coordinates></LineString></Placemark>",
    ]
    for est in estimates:
        label = f"estimate {est.get('mark', '')}".strip()
        desc = ", ".join(f"{k}={est[k]:.1f}" for k in ("t_mission", "sigma_m", "error_m")
                         if isinstance(est.get(k), (int, float)))
        parts.append(f"<Placemark><name>{escape(label)}</name><description>{escape(desc)}</description>"
                     f"<Point><coordinates>{float(est['lon']):.8f},{float(est['lat']):.8f},0</coordinates>"
                     "</Point></Placemark>")
    if truth is not None:
        parts.append("<Placemark><name>rover (truth)</name><Point><coordinates>"
                     f"{float(truth[1]):.8f},{float(truth[0]):.8f},0</coordinates></Point></Placemark>")
    for bname, box in (boxes or {}).items():
        ring = " ".join(f"{lo:.8f},{la:.8f},0" for la, lo in box.polygon())
        parts.append(f"<Placemark><name>{escape(bname)}</name><styleUrl>#box</styleUrl><Polygon><outerBoundaryIs>"
                     f"<LinearRing><coordinates>{ring}</coordinates></LinearRing></outerBoundaryIs></Polygon>"
                     "</Placemark>")
    parts.append("</Document></kml>")
    return "\n".join(parts)


def write_path_files(out_dir, stem, path_lat, path_lon, path_alt, **kw) -> tuple[Path, Path]:
    """Write ``stem.geojson`` and ``stem.kml`` into out_dir; returns both paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    gj = out_dir / f"{stem}.geojson"
    km = out_dir / f"{stem}.kml"
    gj.write_text(json.dumps(to_geojson(path_lat, path_lon, path_alt, **kw)))
    km.write_text(to_kml(path_lat, path_lon, path_alt, **kw))
    return gj, km


def default_boxes(field) -> dict[str, Box]:
    return {"drone box": field.drone_box, "rover box": field.rover_box}
