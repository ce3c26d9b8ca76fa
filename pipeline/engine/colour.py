"""Colour mapping from calibrated photos in the job (thesis 2.1, 2.5), before the blocks.

The photos and their cameras come from the job manifest's ``[[photo]]`` tables
(:mod:`pipeline.manifest`). The stage runs after the ingest and after the scans'
occlusion removal (so the moving points neither take a colour nor hide anything
in a photo) and before the block chain, so the super-voxels' colour term, the
colour features and the colour model see the mapped colour:

0. **the driver** reads each photo once (OpenCV, ``IMREAD_UNCHANGED``: 8 or 16
   bit, grey or colour; :func:`read_photo`), converts it to RGB on the 16-bit
   scale of LAS colour (8-bit values x 257, grey repeated in the three channels)
   and writes it to ``tiles.zarr/colour/photo_MMMMM_image`` in 512 x 512 chunks;
1. **one task per photo** streams the store's ``xyz`` (and ``moving``) shard by
   shard and builds the photo's z-buffer of every static point
   (:func:`workers.colour_mapping.add_to_zbuffer`), written to
   ``colour/photo_MMMMM_zbuf`` with its 3 x 3 minimum (the occluding-edge test);
   memory: one z-buffer (8 B a cell, ``zbuffer_cell``^2 pixels a cell);
2. **one task per 4 shards** reads the shards' points, finds the photos that see
   each one (:func:`workers.colour_mapping.visible_points` against the whole
   z-buffer), keeps the nearest, reads only the window of that photo its points
   fall in and samples it bilinearly, then writes ``points/rgb`` and
   ``points/photo`` (int16, -1: no photo) for its own shards (one writer per
   shard).

3. **the fill** (when the inputs have no RGB and ``fill_radius`` > 0): the
   round-2 tasks also return their coloured points summed per cell of
   ``fill_cell`` metres and the cells of their unseen points; the driver merges
   them and grows the colours into the unseen cells
   (:func:`workers.colour_mapping.grow_cell_colours`; memory: one row per
   occupied cell), and one task per 4 shards gives each unseen static point its
   cell's colour (``points/rgb`` only).

4. **the classifier's choice**: the packaged colour model was trained on fully
   coloured scans, and on the validation scenes with photos (seeds 201-204: up to
   95.6 % of the static points coloured, filled ones included) it scores below the
   geometry model (``benchmarks/README.md``, *colour mapping in the job*). So when
   the inputs have no RGB, no ``[mcrf] model_file`` is given and fewer than
   ``min_coverage`` of the static points are coloured, ``rgb`` is not put in the
   store's fields: the blocks (super-voxels, features, the packaged model's
   choice) run without colour, while ``points.laz`` still gets the mapped colour.
   ``report.json`` says which (``colour_mapping.coverage``, ``classifier_colour``).

The result equals :func:`workers.colour_mapping.map_colours` (without normals)
on all static points at once. A point no photo sees keeps the input's RGB, or,
when the inputs have none, the fill's colour (the colour model was trained on
coloured scans: a point left 0 would be read as neutral grey), or 0 farther
than ``fill_radius`` from every coloured point; it is counted (``report.json``
``colour_mapping.unseen``, the filled ones ``colour_mapping.filled``) and has
``photo`` -1 in ``points.laz``. The inputs' own RGB is kept aside in
``points/rgb_input`` while ``points/rgb`` holds the mapped colour, and put back
when a later run has the stage off; without input RGB the stage creates
``points/rgb`` (and adds ``rgb`` to the store's fields) and a run with it off
removes it again. The fingerprint (the store's, the occlusion's, the photos'
content and cameras, the parameters) is kept in the store's ``colour_mapping``
attribute: a re-run reuses the colours, and the block chain's fingerprint
includes it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict
from typing import Any

import cv2
import numpy as np

from pipeline.config import JobConfig
from pipeline.engine.ingest import content_hash
from pipeline.engine.store import TileStore, key_digest
from pipeline.errors import ConfigError, InputError, JobError
from pipeline.manifest import Manifest, ManifestPhoto
from workers.colour_mapping import (
    Camera,
    CellColours,
    ColourParams,
    add_to_zbuffer,
    cell_colours,
    cell_keys,
    fill_rounds,
    grow_cell_colours,
    lookup_cell_colours,
    merge_cell_colours,
    sample_photo,
    visible_points,
    zbuffer_near,
    zbuffer_shape,
)

__all__ = [
    "check_colour_mapping",
    "colour_active",
    "colour_will_give_rgb",
    "read_photo",
    "run_colour_mapping",
]

_SHARDS_PER_TASK = 4
_IMAGE_CHUNK = 512


def colour_active(config: JobConfig, manifest: Manifest | None) -> tuple[bool, str]:
    """Whether the stage runs, and why not when it does not."""
    if config.colour_mapping.enabled is False:
        return False, "[colour_mapping] enabled = false"
    if manifest is None or not manifest.photos:
        return False, (
            "no photos: the colour mapping needs calibrated photos ([[photo]] tables with "
            "path and camera in the job manifest, urbanmodel run --manifest FILE)"
        )
    return True, ""


def colour_will_give_rgb(config: JobConfig, manifest: Manifest | None) -> bool:
    """The store may hold ``rgb`` after the stage (the checks before the ingest: the
    colour model is checked; the stage may still leave the colour out of the
    classifier's inputs, ``min_coverage``)."""
    return colour_active(config, manifest)[0]


def read_photo(photo: ManifestPhoto, where: str = "") -> np.ndarray:
    """The photo as (H, W, 3) uint16 RGB on the 16-bit scale (module notes, 0).

    Raises
    ------
    InputError
        The file is missing or not an image, its pixels are not 8 or 16 bit
        integers, or its size is not its camera's (naming the file and the value).
    """
    p = photo.path
    at = f"{where}photo {p}"
    if not p.is_file():
        raise InputError(f"{at}: no such file")
    a = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if a is None:
        raise InputError(f"{at}: cannot be read as an image (not an image file, or corrupt)")
    if a.dtype not in (np.uint8, np.uint16):
        raise InputError(f"{at}: {a.dtype} pixels; valid: 8 or 16 bit integers")
    cam = photo.camera
    if a.shape[:2] != (cam.height, cam.width):
        src = photo.camera_file if photo.camera_file is not None else "the inline camera"
        raise InputError(
            f"{at}: the image is {a.shape[1]} x {a.shape[0]} pixels but its camera ({src}) "
            f"says width = {cam.width}, height = {cam.height}; give the photo's own "
            "calibration (or the photo at the calibrated size)"
        )
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim == 2:
        rgb = np.repeat(a[:, :, None], 3, axis=2)
    elif a.shape[2] in (3, 4):  # OpenCV's BGR (an alpha channel is dropped)
        rgb = np.ascontiguousarray(a[:, :, 2::-1])
    else:
        raise InputError(f"{at}: {a.shape[2]} channels; valid: grey or colour (3 or 4 with alpha)")
    if rgb.dtype == np.uint8:
        return rgb.astype(np.uint16) * np.uint16(257)
    return rgb.astype(np.uint16, copy=False)


def check_colour_mapping(config: JobConfig, manifest: Manifest | None) -> None:
    """Before any work: ``enabled = true`` needs photos; every photo is read once and
    checked against its camera (:func:`read_photo`)."""
    if config.colour_mapping.enabled is True and (manifest is None or not manifest.photos):
        raise ConfigError(
            "[colour_mapping] enabled = true, but the job has no photos; give [[photo]] "
            "tables (path and camera) in the manifest (--manifest FILE) or set "
            'enabled = "auto"'
        )
    if not colour_active(config, manifest)[0]:
        return
    assert manifest is not None
    for i, ph in enumerate(manifest.photos):
        read_photo(ph, f"--manifest {manifest.path} photo {i + 1}: ")


def _key(m: int, what: str) -> str:
    return f"colour/photo_{m:05d}_{what}"


def zbuffer_task(
    store_path: str, m: int, cam: Camera, params: dict[str, Any], use_moving: bool
) -> dict[str, int]:
    """Round 1 (module notes): photo ``m``'s z-buffer of every static point."""
    p = ColourParams.from_dict(params)
    store = TileStore.open(store_path, mode="r+")
    zbuf = np.full(zbuffer_shape(cam, p), np.inf)
    for lo, hi in store.shard_ranges(1):
        if use_moving:
            xyz, mv = store.read_ranges([("xyz", lo, hi), ("moving", lo, hi)])
            xyz = xyz[mv == 0]
        else:
            xyz = store.read_range("xyz", lo, hi)
        add_to_zbuffer(zbuf, xyz, cam, params=p)
    chunks = (min(zbuf.shape[0], 1024), min(zbuf.shape[1], 1024))
    store.write_array(_key(m, "zbuf"), zbuf, chunks=chunks)
    store.write_array(_key(m, "near"), zbuffer_near(zbuf), chunks=chunks)
    return {"photo": m, "cells_hit": int(np.isfinite(zbuf).sum())}


def chunk_task(
    store_path: str,
    lo: int,
    hi: int,
    cams: list[Camera],
    params: dict[str, Any],
    use_moving: bool,
    input_rgb: bool,
) -> dict[str, Any]:
    """Round 2 (module notes): ``points/rgb`` and ``points/photo`` of rows ``lo:hi``;
    returns the points coloured from each photo, the unseen and the moving ones."""
    p = ColourParams.from_dict(params)
    store = TileStore.open(store_path, mode="r+")
    xyz = store.read_range("xyz", lo, hi)
    n = hi - lo
    static = np.ones(n, dtype=bool)
    if use_moving:
        static = store.read_range("moving", lo, hi) == 0
    rgb = store.read_range("rgb_input", lo, hi) if input_rgb else np.zeros((n, 3), np.uint16)
    sidx = np.flatnonzero(static)
    pts = xyz[sidx]
    best = np.full(len(sidx), -np.inf)
    photo = np.full(len(sidx), -1, dtype=np.int16)
    uv = np.zeros((len(sidx), 2))
    for m, cam in enumerate(cams):
        zb = store.read_array(_key(m, "zbuf"))
        nr = store.read_array(_key(m, "near"))
        assert zb is not None and nr is not None
        idx, u, v, z = visible_points(pts, cam, zb[0], nr[0], params=p)
        score = 1.0 / z
        win = score > best[idx]
        g = idx[win]
        best[g] = score[win]
        photo[g] = m
        uv[g, 0], uv[g, 1] = u[win], v[win]
    per_photo = [0] * len(cams)
    for m, cam in enumerate(cams):
        g = np.flatnonzero(photo == m)
        per_photo[m] = int(g.size)
        if not g.size:
            continue
        u, v = uv[g, 0], uv[g, 1]
        j0 = max(0, int(np.floor(u.min())))
        i0 = max(0, int(np.floor(v.min())))
        j1 = min(cam.width, int(np.floor(u.max())) + 2)
        i1 = min(cam.height, int(np.floor(v.max())) + 2)
        win_img = store.read_array_window(_key(m, "image"), (slice(i0, i1), slice(j0, j1)))
        # sample_photo clamps its 2 x 2 neighbourhood inside the window as inside the image
        s = sample_photo(win_img, u - j0, v - i0)
        rgb[sidx[g]] = np.clip(np.rint(s), 0, 65535).astype(np.uint16)
    photo_all = np.full(n, -1, dtype=np.int16)
    photo_all[sidx] = photo
    store.write_ranges(lo, {"rgb": rgb, "photo": photo_all})
    out: dict[str, Any] = {
        "per_photo": per_photo,
        "unseen": int((photo == -1).sum()),
        "moving": int(n - len(sidx)),
    }
    if _fills(p, input_rgb):  # the cells of round 3 (module notes, 3)
        seen = photo >= 0
        out["cells"] = cell_colours(pts[seen], rgb[sidx[seen]], p.fill_cell)
        out["unseen_cells"] = np.unique(cell_keys(pts[~seen], p.fill_cell))
    return out


def _fills(p: ColourParams, input_rgb: bool) -> bool:
    """Round 3 runs: a fill radius, and no input RGB for the unseen points to keep."""
    return p.fill_radius > 0 and not input_rgb


def fill_task(
    store_path: str,
    lo: int,
    hi: int,
    keys: np.ndarray,
    colours: np.ndarray,
    params: dict[str, Any],
    use_moving: bool,
) -> int:
    """Round 3 (module notes): the unseen static points of rows ``lo:hi`` take their
    cell's colour (``keys``, ``colours``: the grown cells); returns how many did."""
    p = ColourParams.from_dict(params)
    store = TileStore.open(store_path, mode="r+")
    xyz, photo, rgb = store.read_ranges([("xyz", lo, hi), ("photo", lo, hi), ("rgb", lo, hi)])
    todo = photo < 0
    if use_moving:
        todo &= store.read_range("moving", lo, hi) == 0
    idx = np.flatnonzero(todo)
    got, found = lookup_cell_colours(xyz[idx], keys, colours, p.fill_cell)
    if not found.any():
        return 0
    rgb = np.array(rgb, copy=True)
    rgb[idx[found]] = np.clip(np.rint(got[found]), 0, 65535).astype(np.uint16)
    store.write_ranges(lo, {"rgb": rgb})
    return int(found.sum())


def _fingerprint(
    store: TileStore, manifest: Manifest, params: dict[str, Any], input_rgb: bool
) -> str:
    key = {
        "store": store.attrs.get("fingerprint"),
        "occlusion": (store.attrs.get("occlusion") or {}).get("fingerprint"),
        "input_rgb": input_rgb,
        "photos": [
            {"image": content_hash(ph.path), "camera": asdict(ph.camera)} for ph in manifest.photos
        ],
        "params": params,
    }
    return key_digest(key)


def _restore(store: TileStore, input_rgb: bool) -> None:
    """The store as the ingest left it: the inputs' RGB in ``rgb`` or no ``rgb``."""
    store.remove_point_field("photo")
    store.remove_group("colour")
    if input_rgb:
        if store.has_point_field("rgb_input"):
            store.rename_point_field("rgb_input", "rgb")
    else:
        store.remove_point_field("rgb")
        store.set_attrs({"fields": [f for f in store.fields if f != "rgb"]})


def run_colour_mapping(
    store: TileStore,
    config: JobConfig,
    manifest: Manifest | None,
    client: Any,
    *,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Colour the store's points from the manifest's photos (module notes); returns the
    report's ``colour_mapping`` section."""
    say = log or (lambda _m: None)
    attrs = store.attrs
    # whether the inputs had RGB: recorded before the stage first changes the store
    input_rgb = bool(attrs.get("colour_input_rgb", "rgb" in store.fields))
    if "colour_input_rgb" not in attrs:
        store.set_attrs({"colour_input_rgb": input_rgb})
    on, why = colour_active(config, manifest)
    if not on:
        _restore(store, input_rgb)
        store.set_attrs({"colour_mapping": None})
        say(f"colour mapping: off ({why})")
        return {"enabled": False, "reason": why}
    assert manifest is not None
    t0 = time.perf_counter()
    params = config.colour_mapping.photos.to_dict()
    fp = _fingerprint(store, manifest, params, input_rgb)
    old = store.attrs.get("colour_mapping") or {}
    if old.get("fingerprint") == fp and old.get("complete") and store.has_point_field("photo"):
        say("colour mapping: reusing the colours of an earlier run")
        return {**old["summary"], "reused": True}
    store.set_attrs({"colour_mapping": None})  # not valid until complete
    if input_rgb and not store.has_point_field("rgb_input"):
        store.rename_point_field("rgb", "rgb_input")
    store.remove_group("colour")
    cams = [ph.camera for ph in manifest.photos]
    for m, ph in enumerate(manifest.photos):
        img = read_photo(ph, f"--manifest {manifest.path} photo {m + 1}: ")
        c = _IMAGE_CHUNK
        store.write_array(
            _key(m, "image"), img, chunks=(min(c, img.shape[0]), min(c, img.shape[1]), 3)
        )
        del img
    use_moving = bool((store.attrs.get("occlusion") or {}).get("complete")) and (
        store.has_point_field("moving")
    )
    path = str(store.path)
    futs = [
        client.submit(
            zbuffer_task,
            path,
            m,
            cam,
            params,
            use_moving,
            pure=False,
            key=f"colour-zbuffer-{fp}-{m}",
        )
        for m, cam in enumerate(cams)
    ]
    cells = [f.result()["cells_hit"] for f in futs]
    store.create_point_field("rgb")
    store.create_point_field("photo")
    ranges = store.shard_ranges(_SHARDS_PER_TASK)
    futs = [
        client.submit(
            chunk_task,
            path,
            lo,
            hi,
            cams,
            params,
            use_moving,
            input_rgb,
            pure=False,
            key=f"colour-chunk-{fp}-{lo}",
        )
        for lo, hi in ranges
    ]
    per_photo = np.zeros(len(cams), dtype=np.int64)
    unseen = moving = 0
    parts: list[CellColours] = []
    want: list[np.ndarray] = []
    for f in futs:
        r = f.result()
        per_photo += np.asarray(r["per_photo"], dtype=np.int64)
        unseen += r["unseen"]
        moving += r["moving"]
        if "cells" in r:
            parts.append(r["cells"])
            want.append(r["unseen_cells"])
    del futs
    store.remove_group("colour")  # the images and z-buffers are not needed any more
    filled = 0
    p = config.colour_mapping.photos
    if _fills(p, input_rgb) and unseen:
        keys, colours = grow_cell_colours(
            merge_cell_colours(parts), np.unique(np.concatenate(want)), fill_rounds(p)
        )
        del parts, want
        if keys.size:
            [k_fut, c_fut] = client.scatter([keys, colours], broadcast=True, hash=False)
            fills = [
                client.submit(
                    fill_task,
                    path,
                    lo,
                    hi,
                    k_fut,
                    c_fut,
                    params,
                    use_moving,
                    pure=False,
                    key=f"colour-fill-{fp}-{lo}",
                )
                for lo, hi in ranges
            ]
            filled = sum(f.result() for f in fills)
    n = store.n_points
    coloured = int(per_photo.sum())
    static = n - moving
    coverage = (coloured + filled) / static if static else 1.0
    # the classifier sees the colour (rgb in the store's fields) unless the packaged
    # model would be chosen on too few coloured points (module notes, 4)
    for_classifier = input_rgb or bool(config.mcrf.model_file) or coverage >= p.min_coverage
    fields = store.fields
    if for_classifier and "rgb" not in fields:
        store.set_attrs({"fields": [*fields[:1], "rgb", *fields[1:]]})
    elif not for_classifier and "rgb" in fields:
        store.set_attrs({"fields": [f for f in fields if f != "rgb"]})
    if coloured + unseen + moving != n:  # every point accounted for
        raise JobError(
            f"{store.path}: the colour mapping accounted for {coloured + unseen + moving} "
            f"points of {n}; re-run the job"
        )
    summary = {
        "enabled": True,
        "manifest": str(manifest.path),
        "photos": [
            {
                **ph.to_dict(),
                "width": ph.camera.width,
                "height": ph.camera.height,
                "centre": [round(float(v), 6) for v in ph.camera.centre],
                "zbuffer_cells_hit": cells[m],
                "points": int(per_photo[m]),
            }
            for m, ph in enumerate(manifest.photos)
        ],
        "points": n,
        "coloured": coloured,
        "unseen": int(unseen),
        "unseen_share": round(unseen / max(n, 1), 6),
        "filled": int(filled),
        "coverage": round(coverage, 6),
        "classifier_colour": for_classifier,
        "moving_not_coloured": int(moving),
        "unseen_rgb": (
            "the inputs' RGB"
            if input_rgb
            else f"the coloured points' mean within {p.fill_radius} m (cells of "
            f"{p.fill_cell} m), else 0 (the inputs have no RGB)"
            if p.fill_radius > 0
            else "0 (the inputs have no RGB)"
        ),
        "tasks": {"photos": len(cams), "chunks": len(ranges)},
        "seconds": round(time.perf_counter() - t0, 4),
    }
    store.set_attrs({"colour_mapping": {"fingerprint": fp, "complete": True, "summary": summary}})
    say(
        f"colour mapping: {summary['coloured']} of {n} points coloured from "
        f"{len(cams)} photos, {unseen} seen by no photo"
        + (f" ({filled} of them filled from the coloured points near them)" if filled else "")
        + (f", {moving} moving points left out" if moving else "")
        + f" ({summary['seconds']:.2f} s)"
    )
    if not for_classifier:
        say(
            f"colour mapping: {coverage:.1%} of the static points coloured (< min_coverage "
            f"{p.min_coverage:.0%}): the classifier uses the geometry model (the colour is "
            "in points.laz)"
        )
    return summary
