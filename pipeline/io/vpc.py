"""The virtual point cloud index of tiled outputs: ``points.vpc``.

A VPC (the format of PDAL's ``pdal_wrench build_vpc`` and QGIS 3.32+) is a
GeoJSON FeatureCollection of STAC 1.0.0 Items, one per tile file, with the
point cloud (``pc:``) and projection (``proj:``) extensions. Each Item has:

* ``id`` (the tile's name), ``stac_version`` "1.0.0", ``stac_extensions`` (the two
  extensions' schema URLs), ``links`` (empty);
* ``geometry`` (a GeoJSON Polygon of the tile's bounds, x y z corners) and ``bbox``
  (``[minx, miny, minz, maxx, maxy, maxz]``) in WGS 84 longitude/latitude when the
  CRS is known (pyproj); without a CRS ``geometry`` is null and ``bbox`` is left
  out (STAC allows a null geometry; a reader takes the native bounds below);
* ``properties``: ``datetime`` (the file creation date of the LAS header, UTC
  midnight), ``pc:count`` (points), ``pc:type`` "lidar", ``pc:encoding``
  ("laszip" or "las"), ``pc:schemas`` (name, size in bytes, type of every
  dimension), ``proj:bbox`` and ``proj:geometry`` (the same bounds in the file's
  CRS and unit), ``proj:wkt2`` (the CRS as WKT2, "" when unknown, as
  ``pdal_wrench`` writes it) and ``proj:epsg`` (its EPSG code, or null);
* ``assets.data``: ``href`` (the tile's path relative to the VPC, ``./tiles/...``),
  ``roles`` ["data"] and ``type`` (the media type).

The document is written under a temporary name and renamed (:mod:`pipeline.io.atomic`).
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from pipeline.io.atomic import write_bytes

__all__ = ["STAC_EXTENSIONS", "VpcTile", "point_schema", "vpc_document", "write_vpc"]

STAC_EXTENSIONS = (
    "https://stac-extensions.github.io/pointcloud/v1.0.0/schema.json",
    "https://stac-extensions.github.io/projection/v1.1.0/schema.json",
)


@dataclass(frozen=True)
class VpcTile:
    """One tile file of a VPC: its id, path relative to the VPC, points and bounds."""

    id: str
    href: str
    count: int
    mins: tuple[float, float, float]
    maxs: tuple[float, float, float]


def point_schema(point_format: Any) -> list[dict[str, Any]]:
    """``pc:schemas`` of a laspy point format: name, size (bytes) and type of each
    dimension (X, Y, Z as the 8-byte floating point values a reader gives)."""
    out = []
    for d in point_format.dimensions:
        if d.name in ("X", "Y", "Z"):
            out.append({"name": d.name, "size": 8, "type": "floating"})
            continue
        kind = getattr(d.kind, "name", str(d.kind))
        typ = (
            "floating"
            if "Float" in kind
            else "signed"
            if "Signed" in kind and "Unsigned" not in kind
            else "unsigned"
        )
        size = max(1, (int(d.num_bits) * max(1, int(d.num_elements or 1)) + 7) // 8)
        out.append({"name": d.name, "size": size, "type": typ})
    return out


def _polygon(lo: Sequence[float], hi: Sequence[float]) -> dict[str, Any]:
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    ring = [[x0, y0, z0], [x0, y1, z0], [x1, y1, z1], [x1, y0, z1], [x0, y0, z0]]
    return {"type": "Polygon", "coordinates": [ring]}


def vpc_document(
    tiles: Sequence[VpcTile],
    *,
    crs_wkt: str | None,
    date: _dt.date | None,
    schema: list[dict[str, Any]],
    laz: bool,
) -> dict[str, Any]:
    """The VPC FeatureCollection of ``tiles`` (module notes for the fields)."""
    wkt2, epsg, to_wgs84 = "", None, None
    if crs_wkt:
        # pyproj takes ~90 ms to import; only jobs with a CRS and tiled outputs need it
        import pyproj

        crs = pyproj.CRS.from_wkt(crs_wkt)
        wkt2 = crs.to_wkt()
        epsg = crs.to_epsg()
        horizontal = crs.sub_crs_list[0] if crs.is_compound and crs.sub_crs_list else crs
        to_wgs84 = pyproj.Transformer.from_crs(horizontal, "EPSG:4326", always_xy=True)
    when = f"{(date or _dt.date(1970, 1, 1)).isoformat()}T00:00:00Z"
    features = []
    for t in tiles:
        lo = [float(v) for v in t.mins]
        hi = [float(v) for v in t.maxs]
        feature: dict[str, Any] = {
            "type": "Feature",
            "stac_version": "1.0.0",
            "stac_extensions": list(STAC_EXTENSIONS),
            "id": t.id,
            "geometry": None,
        }
        if to_wgs84 is not None:
            xs, ys = to_wgs84.transform([lo[0], lo[0], hi[0], hi[0]], [lo[1], hi[1], hi[1], lo[1]])
            ring = [[float(x), float(y)] for x, y in zip(xs, ys, strict=True)]
            zs = [lo[2], lo[2], hi[2], hi[2]]
            coords = [[x, y, z] for (x, y), z in zip(ring, zs, strict=True)]
            feature["geometry"] = {"type": "Polygon", "coordinates": [[*coords, coords[0]]]}
            feature["bbox"] = [min(xs), min(ys), lo[2], max(xs), max(ys), hi[2]]
        feature["properties"] = {
            "datetime": when,
            "pc:count": int(t.count),
            "pc:type": "lidar",
            "pc:encoding": "laszip" if laz else "las",
            "pc:schemas": schema,
            "proj:wkt2": wkt2,
            "proj:epsg": epsg,
            "proj:bbox": [*lo, *hi],
            "proj:geometry": _polygon(lo, hi),
        }
        feature["links"] = []
        feature["assets"] = {
            "data": {
                "href": t.href,
                "roles": ["data"],
                "type": "application/vnd.laszip" if laz else "application/vnd.las",
            }
        }
        features.append(feature)
    return {"type": "FeatureCollection", "features": features}


def write_vpc(path: str | os.PathLike[str], doc: dict[str, Any]) -> None:
    """Write the VPC document ``doc`` as JSON, atomically (``NAME.part``, rename)."""
    write_bytes(path, (json.dumps(doc, indent=1) + "\n").encode())
