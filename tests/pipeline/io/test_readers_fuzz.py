"""Fuzzing of the readers (issue 16, "harden the classes").

Every generated input must end in a correct read or a clear :class:`InputError`:
never another exception type, a hang (an alarm turns one into a failure) or a
silent change of points. "Correct" is judged against the points the file was
written with, against laspy for LAS/LAZ files that laspy also reads, and for
ASCII against the values rendered into the text (structured files) or a small
reference parser written from the format's documentation (random text).

LAS sources are read completely twice, through ``open_source(p).chunks(k)`` and
``LasSource.read_into`` (the path of ``pipeline.engine.ingest._load_all``).

``FUZZ_SCALE=10`` multiplies the number of examples for a longer local run; the
counts of cases run and of their outcomes are written to the terminal when the
module ends.
"""

from __future__ import annotations

import math
import os
import re
import signal
import struct
import tempfile
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import laspy
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from laspy.vlrs.vlrlist import VLRList

from pipeline.errors import InputError
from pipeline.io.readers import AsciiSource, LasSource, open_source

SCALE = max(1, int(os.environ.get("FUZZ_SCALE", "1")))
CASES: Counter[str] = Counter()


def fuzz(examples: int) -> settings:
    """Settings of one fuzz test: ``examples`` x FUZZ_SCALE cases, no deadline."""
    return settings(
        max_examples=examples * SCALE,
        deadline=None,
        suppress_health_check=[
            HealthCheck.too_slow,
            HealthCheck.data_too_large,
            HealthCheck.large_base_example,
        ],
    )


@pytest.fixture(scope="module", autouse=True)
def _fuzz_summary(request):
    """Write the number of cases run, by test and outcome, when the module ends."""
    yield
    plugins = request.config.pluginmanager
    tr = plugins.get_plugin("terminalreporter")
    capture = plugins.get_plugin("capturemanager")
    total = sum(v for k, v in CASES.items() if k.endswith(":cases"))
    lines = [f"readers fuzz: {total} cases (FUZZ_SCALE={SCALE})"]
    lines += [f"  {k}: {v}" for k, v in sorted(CASES.items())]
    if tr is not None and capture is not None:
        with capture.global_and_fixture_disabled():
            tr.write_line("\n" + "\n".join(lines))


class Hang(BaseException):
    """A read took longer than the alarm allows (not an Exception: no reader wraps it)."""


@contextmanager
def _alarm(seconds: int = 60) -> Iterator[None]:
    def on_alarm(signum, frame):  # pragma: no cover - only on a hang
        raise Hang(f"a read took more than {seconds} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


@contextmanager
def _tmpdir() -> Iterator[Path]:
    with tempfile.TemporaryDirectory(prefix="fuzz_") as d:
        yield Path(d)


# ------------------------------------------------------------------ LAS/LAZ
def _versions(fmt: int) -> list[str]:
    return ["1.2", "1.3", "1.4"] if fmt <= 3 else (["1.3", "1.4"] if fmt <= 5 else ["1.4"])


@st.composite
def las_specs(draw, min_n: int = 1):
    fmt = draw(st.integers(0, 10))
    version = draw(st.sampled_from(_versions(fmt)))
    return {
        "fmt": fmt,
        "version": version,
        "n": draw(st.integers(min_n, 300)),
        "laz": draw(st.booleans()),
        "scales": draw(
            st.lists(
                st.sampled_from([1e-7, 1e-4, 0.001, 0.01, 0.25, 1.0, 1000.0, -0.001]),
                min_size=3,
                max_size=3,
            )
        ),
        "offsets": draw(
            st.lists(
                st.floats(-1e9, 1e9, allow_nan=False) | st.sampled_from([0.0, -0.5, 1e15]),
                min_size=3,
                max_size=3,
            )
        ),
        "vlrs": draw(st.lists(st.integers(0, 3000), max_size=3)),
        "evlrs": draw(st.lists(st.integers(0, 3000), max_size=2)) if version == "1.4" else [],
        "extra_bytes": draw(st.sampled_from([0, 0, 0, 1, 3])),
        "seed": draw(st.integers(0, 2**32 - 1)),
    }


def _write(spec: dict, d: Path) -> tuple[Path, dict[str, np.ndarray]]:
    """The file for ``spec`` and the points as laspy reads them back."""
    rng = np.random.default_rng(spec["seed"])
    hdr = laspy.LasHeader(point_format=spec["fmt"], version=spec["version"])
    if spec["extra_bytes"]:
        hdr.add_extra_dims([laspy.ExtraBytesParams("fuzz", f"{spec['extra_bytes']}u1")])
    hdr.scales = np.asarray(spec["scales"])
    hdr.offsets = np.asarray(spec["offsets"])
    for i, length in enumerate(spec["vlrs"]):
        hdr.vlrs.append(laspy.VLR("fuzz", i, f"vlr {i}", rng.bytes(length)))
    las = laspy.LasData(hdr)
    n = spec["n"]
    lim = 2**31 - 1
    for dim in ("X", "Y", "Z"):
        las[dim] = rng.integers(-lim, lim, n, dtype=np.int32, endpoint=True)
    las.classification = rng.integers(0, 32 if spec["fmt"] < 6 else 256, n)
    las.intensity = rng.integers(0, 65536, n)
    if "red" in las.point_format.dimension_names:
        for dim in ("red", "green", "blue"):
            las[dim] = rng.integers(0, 65536, n)
    if spec["evlrs"]:
        las.evlrs = VLRList(
            [laspy.VLR("fuzz", 100 + i, "evlr", rng.bytes(k)) for i, k in enumerate(spec["evlrs"])]
        )
    path = d / ("f.laz" if spec["laz"] else "f.las")
    las.write(str(path))
    return path, _laspy_points(path)


def _laspy_points(path: Path) -> dict[str, np.ndarray]:
    las = laspy.read(str(path))
    out = {
        "xyz": np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1),
        "label": np.asarray(las.classification, dtype=np.int32),
        "intensity": np.asarray(las.intensity, dtype=np.uint16),
    }
    if "red" in las.point_format.dimension_names:
        out["rgb"] = np.stack(
            [np.asarray(las.red), np.asarray(las.green), np.asarray(las.blue)], axis=1
        ).astype(np.uint16)
    return out


def _read_las(path: Path, chunk: int, extra_points: str = "error") -> tuple[LasSource, dict]:
    """Every point of ``path`` through chunks() and through read_into(); both must agree."""
    src = open_source(path, extra_points=extra_points)
    assert isinstance(src, LasSource)
    parts = list(src.chunks(chunk))
    got = {"xyz": np.concatenate([c.xyz for c in parts])}
    if src.info.has_label:
        got["label"] = np.concatenate([c.label for c in parts])
    if src.info.has_intensity:
        got["intensity"] = np.concatenate([c.intensity for c in parts])
    if src.info.has_rgb:
        got["rgb"] = np.concatenate([c.rgb for c in parts])
    assert [c.start for c in parts] == list(range(0, len(got["xyz"]), chunk))
    n = int(src.info.count or 0)
    out = {
        "xyz": np.empty((n, 3)),
        "label": np.empty(n, np.int32),
        "intensity": np.empty(n, np.uint16),
        "rgb": np.empty((n, 3), np.uint16),
        "index": np.empty(n, np.int64),
    }
    n_read, lo, hi = src.read_into(out, 0, chunk, source_index=0)
    assert n_read == n == len(got["xyz"])
    np.testing.assert_array_equal(out["xyz"], got["xyz"])
    np.testing.assert_array_equal(out["index"], np.arange(n))
    for name in ("label", "intensity", "rgb"):
        if name in got:
            np.testing.assert_array_equal(out[name], got[name])
    if n:
        finite = np.isfinite(got["xyz"]).all()
        assert finite, "a read returned non-finite coordinates"
        np.testing.assert_allclose(lo, got["xyz"].min(axis=0), rtol=1e-12, atol=1e-6)
        np.testing.assert_allclose(hi, got["xyz"].max(axis=0), rtol=1e-12, atol=1e-6)
    return src, got


def _same_points(got: dict, ref: dict, what: str) -> None:
    assert len(got["xyz"]) == len(ref["xyz"]), f"{what}: {len(got['xyz'])} != {len(ref['xyz'])}"
    np.testing.assert_array_equal(got["xyz"], ref["xyz"], err_msg=what)
    for name in ("label", "intensity", "rgb"):
        if name in got and name in ref:
            np.testing.assert_array_equal(got[name], ref[name], err_msg=f"{what}: {name}")


def _outcome(test: str, fn) -> object:
    """Run ``fn``; InputError is a valid outcome, counted; anything else propagates."""
    CASES[f"{test}:cases"] += 1
    try:
        with _alarm():
            r = fn()
    except InputError as exc:
        CASES[f"{test}:InputError"] += 1
        assert str(exc).strip(), "an InputError without a message"
        return exc
    CASES[f"{test}:read"] += 1
    return r


def _sections(path: Path) -> dict[str, tuple[int, int]]:
    """Byte ranges of a LAS/LAZ file's sections, from its (valid) header."""
    with laspy.open(str(path)) as r:
        h = r.header
    size = path.stat().st_size
    hsize = int.from_bytes(path.read_bytes()[94:96], "little")
    start = int(h.offset_to_point_data)
    evlr = int(h.start_of_first_evlr) if h.number_of_evlrs else size
    return {
        "header": (0, hsize),
        "vlrs": (hsize, start),
        "points": (start, evlr),
        "evlrs": (evlr, size),
    }


@fuzz(25)
@given(spec=las_specs(), chunk=st.integers(1, 500))
def test_fuzz_las_random_headers_read_exactly(spec, chunk):
    """Random formats, versions, scales, offsets, VLRs, EVLRs, extra bytes: every
    valid file reads, through both paths, exactly as laspy reads it."""
    with _tmpdir() as d:
        path, ref = _write(spec, d)
        r = _outcome("las_valid", lambda: _read_las(path, chunk))
        assert not isinstance(r, InputError), f"a valid file was refused: {r}"
        src, got = r
        _same_points(got, ref, "valid file")
        assert src.info.count == spec["n"] and "ignored_points" not in src.info.extra


@fuzz(30)
@given(
    spec=las_specs(),
    section=st.sampled_from(["header", "vlrs", "points", "evlrs"]),
    where=st.sampled_from(["start", "middle", "end"]),
    delta=st.integers(-3, 3),
    chunk=st.integers(1, 500),
)
def test_fuzz_las_truncated_at_every_section(spec, section, where, delta, chunk):
    """A file cut near the start, middle or end of each section: a clear error, or
    (a cut in trailing EVLRs, or nothing cut) every point, as written."""
    with _tmpdir() as d:
        path, ref = _write(spec, d)
        lo, hi = _sections(path)[section]
        cut = {"start": lo, "middle": (lo + hi) // 2, "end": hi}[where] + delta
        data = path.read_bytes()
        cut = min(max(cut, 0), len(data))
        path.write_bytes(data[:cut])
        r = _outcome("las_truncated", lambda: _read_las(path, chunk))
        if not isinstance(r, InputError):
            _same_points(r[1], ref, f"cut at byte {cut} of {len(data)}")


HEADER_FIELDS = {  # name: (offset, struct format) in the public header block
    "header_size": (94, "<H"),
    "offset_to_point_data": (96, "<I"),
    "number_of_vlrs": (100, "<I"),
    "point_format": (104, "<B"),
    "point_size": (105, "<H"),
    "legacy_count": (107, "<I"),
    "scale_x": (131, "<d"),
    "scale_z": (147, "<d"),
    "offset_y": (163, "<d"),
    "max_x": (179, "<d"),
    "start_of_first_evlr": (235, "<Q"),
    "number_of_evlrs": (243, "<I"),
    "count_14": (247, "<Q"),
}


@st.composite
def field_values(draw, name: str, old: float, n: int):
    fmt = HEADER_FIELDS.get(name, (0, "<H"))[1]
    if fmt == "<d":
        return draw(
            st.sampled_from([0.0, -0.0, math.nan, math.inf, -math.inf, 1e300, 1e-300])
            | st.floats(allow_nan=True, allow_infinity=True)
        )
    bits = struct.calcsize(fmt) * 8
    near = st.integers(-3, 3).map(lambda k: max(0, int(old) + k))
    counts = st.sampled_from([0, 1, max(n - 1, 0), n + 1, 2 * n, 2**31, 2**32 - 1])
    return int(draw(near | counts | st.integers(0, 2**bits - 1)) % 2**bits)


@fuzz(40)
@given(spec=las_specs(), data=st.data(), chunk=st.integers(1, 500))
def test_fuzz_las_header_fields(spec, data, chunk):
    """One header field (counts, sizes, offsets, scales, EVLR fields, format, the
    first VLR's record length) set to a random or boundary value: a clear error,
    or the points laspy reads from the patched file and exactly the number of
    points written."""
    with _tmpdir() as d:
        path, ref = _write(spec, d)
        minor = int(spec["version"][2])
        names = [k for k, (at, _) in HEADER_FIELDS.items() if minor >= 4 or at < 227]
        buf = bytearray(path.read_bytes())
        hsize = struct.unpack_from("<H", buf, 94)[0]
        if struct.unpack_from("<I", buf, 100)[0]:  # the first VLR's record length
            names.append("vlr_record_length")
        name = data.draw(st.sampled_from(names), label="field")
        at, fmt = HEADER_FIELDS.get(name, (hsize + 20, "<H"))
        (old,) = struct.unpack_from(fmt, buf, at)
        new = data.draw(field_values(name, old, spec["n"]), label="value")
        struct.pack_into(fmt, buf, at, new)
        path.write_bytes(bytes(buf))
        r = _outcome("las_header_field", lambda: _read_las(path, chunk))
        if isinstance(r, InputError):
            return
        _, got = r
        assert len(got["xyz"]) == spec["n"], f"{name}={new!r}: points lost or added silently"
        try:
            laspy_ref = _laspy_points(path)
        except Exception:
            laspy_ref = None
        if laspy_ref is not None:
            _same_points(got, laspy_ref, f"{name}={new!r} vs laspy")
        if name in ("max_x", "number_of_evlrs", "start_of_first_evlr", "legacy_count"):
            _same_points(got, ref, f"{name}={new!r} vs as written")


@pytest.mark.parametrize("mode", ["error", "header"])
@fuzz(15)
@given(spec=las_specs(min_n=2), missing=st.integers(1, 50), chunk=st.integers(1, 500))
def test_fuzz_las_extra_records(mode, spec, missing, chunk):
    """A header count below the records held: an error naming both counts, or (mode
    "header") the header's points with the rest counted in ``ignored_points``."""
    with _tmpdir() as d:
        path, ref = _write(spec, d)
        n = spec["n"]
        k = min(missing, n - 1)
        buf = bytearray(path.read_bytes())
        if spec["version"] != "1.4" or spec["fmt"] < 6:
            struct.pack_into("<I", buf, 107, n - k)
        if spec["version"] == "1.4":
            struct.pack_into("<Q", buf, 247, n - k)
        path.write_bytes(bytes(buf))
        r = _outcome(f"las_extra_{mode}", lambda: _read_las(path, chunk, mode))
        if mode == "error":
            assert isinstance(r, InputError), f"{k} extra records read silently"
            assert f"header's count {n - k}" in str(r) and f"({n} records)" in str(r)
            return
        assert not isinstance(r, InputError), r
        src, got = r
        assert src.info.extra["ignored_points"] == k and src.info.extra["ignored_points_exact"]
        _same_points(got, {key: v[: n - k] for key, v in ref.items()}, "header mode")


@fuzz(40)
@given(
    spec=las_specs(),
    flips=st.lists(
        st.tuples(
            st.sampled_from(["header", "vlrs", "points", "evlrs"]),
            st.floats(0, 1, exclude_max=True),
            st.integers(1, 255),
        ),
        min_size=1,
        max_size=3,
    ),
    chunk=st.integers(1, 500),
)
def test_fuzz_las_byte_flips(spec, flips, chunk):
    """Random bytes flipped in any section of LAS and LAZ files: a clear error, or a
    read of exactly the points written whose values laspy also reads."""
    with _tmpdir() as d:
        path, ref = _write(spec, d)
        secs = _sections(path)
        buf = bytearray(path.read_bytes())
        hit = set()
        for section, frac, xor in flips:
            lo, hi = secs[section]
            if hi <= lo:
                continue
            buf[lo + int(frac * (hi - lo))] ^= xor
            hit.add(section)
        path.write_bytes(bytes(buf))
        r = _outcome("las_flips", lambda: _read_las(path, chunk))
        if isinstance(r, InputError):
            return
        _, got = r
        assert len(got["xyz"]) == spec["n"], f"flips {flips}: points lost or added silently"
        try:
            laspy_ref = _laspy_points(path)
        except Exception:
            laspy_ref = None  # laspy refuses: only the count is checked
        if laspy_ref is not None:
            _same_points(got, laspy_ref, f"flips {flips} vs laspy")
        if hit <= {"evlrs"} or (hit <= {"vlrs", "evlrs"} and not spec["laz"]):
            _same_points(got, ref, f"flips {flips} vs as written")


# -------------------------------------------------------------------- ASCII
NUMBER = re.compile(
    r"[+-]?(?:(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|nan|inf|infinity)\Z", re.IGNORECASE
)
DELIMS = [" ", "\t", ",", ";", ", ", " ; ", "  ", "\t\t"]
COLUMN_SETS = {
    3: ("x", "y", "z"),
    4: ("x", "y", "z", "intensity"),
    6: ("x", "y", "z", "r", "g", "b"),
    7: ("x", "y", "z", "r", "g", "b", "intensity"),
    8: ("x", "y", "z", "r", "g", "b", "intensity", "label"),
}
HEADER_NAMES = {
    "x": "X",
    "y": "Y",
    "z": "Z",
    "r": "Red",
    "g": "Green",
    "b": "Blue",
    "intensity": "Intensity",
    "label": "Classification",
}


def _render(v: float, style: str) -> str:
    if style == "repr":
        return repr(float(v))
    if style == "fixed":
        return f"{v:.3f}"
    if style == "exp":
        return f"{v:.6e}"
    return f"{v:g}"


@st.composite
def ascii_files(draw):
    """A structured ASCII export: its bytes, the expected columns and a damage note."""
    ncols = draw(st.sampled_from(sorted(COLUMN_SETS)))
    cols = COLUMN_SETS[ncols]
    n = draw(st.integers(1, 60))
    coord = st.floats(-1e308, 1e308, allow_nan=False, allow_infinity=False) | st.sampled_from(
        [0.0, -0.0, 1e308, -1e308, 5e-324, 123456.789, -0.001]
    )
    rgb_max = draw(st.sampled_from([255, 65535]))
    style = draw(st.sampled_from(["repr", "fixed", "exp", "g"]))
    cells = []  # the tokens of each row, as written
    for _ in range(n):
        row = [_render(draw(coord), style) for _ in range(3)]
        if "r" in cols:
            row += [str(draw(st.integers(0, rgb_max))) for _ in range(3)]
        if "intensity" in cols:
            v = draw(st.floats(-1e6, 1e6, allow_nan=False) | st.integers(0, 65535))
            row.append(_render(v, style) if isinstance(v, float) else str(v))
        if "label" in cols:
            row.append(str(draw(st.integers(-(2**31), 2**31 - 1))))
        cells.append(row)
    rows = [[float(t) for t in row] for row in cells]
    per_line_delims = draw(st.booleans())
    delim = draw(st.sampled_from(DELIMS))
    eol = draw(st.sampled_from(["\n", "\r\n"]))
    lines: list[str] = []
    header = draw(st.sampled_from(["none", "row", "comment", "riscan"]))
    if header == "row":
        lines.append(delim.join(HEADER_NAMES[c] for c in cols))
    elif header == "comment":
        lines.append("# " + " ".join(HEADER_NAMES[c] for c in cols))
    elif header == "riscan":
        lines += ["// RiSCAN PRO export", ",".join(HEADER_NAMES[c] for c in cols)]
    texts = []
    for row in cells:
        d = draw(st.sampled_from(DELIMS)) if per_line_delims else delim
        line = d.join(row)
        if draw(st.integers(0, 9)) == 0:
            line = draw(st.sampled_from([" ", "\t"])) + line
        if draw(st.integers(0, 9)) == 0:
            line += draw(st.sampled_from([",", ";", " ", "\t", ";;"]))
        texts.append(line)
        lines.append(line)
        while draw(st.integers(0, 7)) == 0:
            lines.append(draw(st.sampled_from(["", "  ", "# comment", "// note 1 2 3", "%x"])))
    damage = draw(
        st.sampled_from(
            ["none"] * 6
            + ["drop_token", "add_token", "garbage", "lone_cr", "nul", "nonfinite", "overflow"]
        )
    )
    data_idx = [i for i, ln in enumerate(lines) if ln in texts]
    expect_error = damage != "none"
    if damage != "none":
        li = draw(st.sampled_from(data_idx))
        toks = [t for t in re.split(r"[ \t,;]+", lines[li]) if t]
        if damage in ("drop_token", "add_token") and n == 1:
            expect_error = None  # the one data line sets the column count: any outcome
        if damage == "drop_token":
            toks.pop(draw(st.integers(0, len(toks) - 1)))
            lines[li] = " ".join(toks)
        elif damage == "add_token":
            toks.insert(draw(st.integers(0, len(toks))), "1.5")
            lines[li] = " ".join(toks)
        elif damage == "garbage":
            j = draw(st.integers(0, len(toks) - 1))
            toks[j] = draw(st.sampled_from(["abc", "1.2.3", "--1", "0x10", "1_000", "1e", "."]))
            lines[li] = " ".join(toks)
        elif damage == "lone_cr":
            lines[li] = lines[li] + "\r" + lines[li]
        elif damage == "nul":
            lines[li] = lines[li][:1] + "\x00" + lines[li][1:]
        elif damage in ("nonfinite", "overflow"):
            j = draw(st.integers(0, 2))  # a coordinate: always an error
            toks[j] = (
                draw(st.sampled_from(["nan", "inf", "-inf", "NaN", "Infinity"]))
                if damage == "nonfinite"
                else draw(st.sampled_from(["1e309", "-1e400", "2e308"]))
            )
            lines[li] = " ".join(toks)
    text = eol.join(lines) + (eol if draw(st.booleans()) else "")
    if draw(st.integers(0, 9)) == 0:
        text = "\ufeff" + text
    return {
        "bytes": text.encode("utf-8"),
        "rows": np.asarray(rows),
        "cols": cols,
        "expect_error": expect_error,
        "damage": damage,
        "name": draw(st.sampled_from(["p.txt", "p.xyz", "p.csv", "p.asc", "p.pts"])),
    }


@contextmanager
def _block_bytes(n: int) -> Iterator[None]:
    """Read ASCII files in blocks of ``n`` bytes inside one hypothesis example."""
    old = AsciiSource.BLOCK_BYTES
    AsciiSource.BLOCK_BYTES = n
    try:
        yield
    finally:
        AsciiSource.BLOCK_BYTES = old


def _read_ascii(path: Path, chunk: int) -> dict[str, np.ndarray]:
    src = open_source(path)
    parts = list(src.chunks(chunk))
    assert [c.start for c in parts] == list(range(0, sum(len(c) for c in parts), chunk))
    out = {"xyz": np.concatenate([c.xyz for c in parts]), "columns": src.columns}
    for name in ("rgb", "intensity", "label"):
        if parts[0].__dict__[name] is not None:
            out[name] = np.concatenate([c.__dict__[name] for c in parts])
    assert np.isfinite(out["xyz"]).all(), "a read returned non-finite coordinates"
    return out


@fuzz(80)
@given(f=ascii_files(), chunk=st.integers(1, 100), block=st.sampled_from([64, 1000, 1 << 25]))
def test_fuzz_ascii_structured(f, chunk, block):
    """Delimiters (mixed, repeated, trailing), header rows, comments, blank lines,
    CRLF, BOM, huge and tiny values, in blocks of 64 B to 32 MB: intact files read
    to the values written; damaged lines (a token missing or added, junk, a lone
    CR, a NUL, NaN/inf or overflowing coordinates) are an InputError."""
    with _tmpdir() as d, _block_bytes(block):
        path = d / f["name"]
        path.write_bytes(f["bytes"])
        r = _outcome("ascii_structured", lambda: _read_ascii(path, chunk))
        if f["expect_error"] is None:
            return
        if f["expect_error"]:
            assert isinstance(r, InputError), f"damage {f['damage']} read silently"
            return
        assert not isinstance(r, InputError), f"an intact file was refused: {r}"
        assert tuple(r["columns"]) == f["cols"]
        rows = f["rows"]
        np.testing.assert_array_equal(r["xyz"], rows[:, :3])
        if "r" in f["cols"]:
            factor = 257 if rows[:, 3:6].max() <= 255 else 1
            np.testing.assert_array_equal(r["rgb"], rows[:, 3:6] * factor)
        if "label" in f["cols"]:
            np.testing.assert_array_equal(r["label"], rows[:, -1].astype(np.int32))


# random text, judged by a reference parser written from the format's documentation
SOUP_TOKENS = st.sampled_from(
    ["0", "1", "-2.5", "3e2", ".5", "+7", "1e308", "-1e308", "nan", "inf", "1e400", "255"]
    + ["65535", "70000", "x", "y", "z", "X", "Red", "intensity", "label", "foo", "1.2.3"]
)
SOUP_SEPS = st.sampled_from([" ", ",", ";", "\t", "  ", ", "])
COMMON_NUMBERS = st.sampled_from(["0", "1", "3e2", ".5", "+7", "255", "-0", "1E-5", "12.25"])
RARE_NUMBERS = st.sampled_from(
    ["-2.5", "1e308", "-1e308", "65535", "70000", "nan", "inf", "-inf", "1e400", "2.5"]
)


def _joined(toks: list[str]) -> st.SearchStrategy[str]:
    seps = st.lists(SOUP_SEPS, min_size=len(toks), max_size=len(toks))
    return seps.map(lambda ss: "".join(t + s for t, s in zip(toks, ss, strict=True)).rstrip(" "))


NOISE_LINES = st.one_of(
    st.lists(SOUP_TOKENS, min_size=1, max_size=9).flatmap(_joined),
    st.sampled_from(["", "   ", "# x y z", "# note", "// a b", "%"]),
)


@st.composite
def soup_texts(draw):
    """Lines of ``ncols`` numbers (finite or not), with random noise lines mixed in."""
    ncols = draw(st.sampled_from([2, 3, 3, 4, 5, 6, 7, 8]))
    lines = []
    if draw(st.booleans()):
        lines.append(draw(NOISE_LINES))
    for _ in range(draw(st.integers(1, 25))):
        if draw(st.integers(0, 24)) == 0:
            lines.append(draw(NOISE_LINES))
        else:
            toks = [
                draw(RARE_NUMBERS if draw(st.integers(0, 60)) == 0 else COMMON_NUMBERS)
                for _ in range(ncols)
            ]
            lines.append(draw(_joined(toks)))
    return lines


def _reference(text: str) -> tuple[str, object]:
    """("ok", (xyz, cols)) or ("error", reason) for an ASCII export, per the docs."""
    if text.startswith("\ufeff"):
        text = text[1:]
    lines = text.split("\n")
    header = None
    i = 0
    split = re.compile(r"[ \t,;]+")
    aliases = {"x": "x", "y": "y", "z": "z", "red": "r", "intensity": "intensity"}
    aliases["label"] = "label"
    while i < len(lines):
        s = lines[i].strip(" \t\r")
        toks = [t for t in split.split(s) if t]
        if not toks:
            i += 1
            continue
        if s.startswith(("#", "//", "%")):
            body = [t for t in split.split(s.lstrip("#/% ")) if t]
            if body and all(t.lower() in aliases for t in body):
                header = [aliases[t.lower()] for t in body]
            i += 1
            continue
        numeric = [bool(NUMBER.match(t)) for t in toks]
        if not any(numeric):
            header = [aliases.get(t.lower(), "skip") for t in toks]
            i += 1
            continue
        if not all(numeric):
            return "error", "mixed first row"
        break
    else:
        return "error", "no data"
    ncols = len([t for t in split.split(lines[i].strip(" \t\r")) if t])
    if header is not None and len(header) == ncols:
        cols = tuple(header)
    elif ncols in COLUMN_SETS:
        cols = COLUMN_SETS[ncols]
    else:
        return "error", "columns"
    if not {"x", "y", "z"} <= set(cols):
        return "error", "no xyz"
    rows = []
    for s in lines[i:]:
        s = s.strip(" \t\r")
        toks = [t for t in split.split(s) if t]
        if not toks or s.startswith(("#", "//", "%")):
            continue
        if len(toks) != ncols or not all(NUMBER.match(t) for t in toks):
            return "error", "bad line"
        rows.append([float(t) for t in toks])
    a = np.asarray(rows)
    xyz = a[:, [cols.index(c) for c in "xyz"]]
    if not np.isfinite(xyz).all():
        return "error", "non-finite xyz"
    checked = ["intensity", "label"] + (["r", "g", "b"] if set("rgb") <= set(cols) else [])
    for c in checked:
        if c in cols and not np.isfinite(a[:, cols.index(c)]).all():
            return "error", f"non-finite {c}"
    if set("rgb") <= set(cols):
        rgb = a[:, [cols.index(c) for c in "rgb"]]
        if rgb.min() < 0 or rgb.max() > 65535:
            return "error", "rgb range"
    if "label" in cols:
        v = a[:, cols.index("label")]
        if np.any(v != np.round(v)) or v.min() < -(2**31) or v.max() > 2**31 - 1:
            return "error", "label"
    return "ok", (xyz, cols)


@fuzz(120)
@given(
    lines=soup_texts(),
    eol=st.sampled_from(["\n", "\r\n"]),
    chunk=st.integers(1, 30),
)
def test_fuzz_ascii_random_text(lines, eol, chunk):
    """Random lines of numbers, names, NaN/inf/1e400, comments and delimiters: the
    reader and the reference parser agree on accept or refuse, and on the points."""
    text = eol.join(lines) + eol
    verdict, ref = _reference(text)
    with _tmpdir() as d:
        path = d / "soup.txt"
        path.write_text(text, newline="")
        r = _outcome("ascii_random", lambda: _read_ascii(path, chunk))
    if verdict == "error":
        assert isinstance(r, InputError), f"the reference refuses ({ref}) but the reader read"
        return
    assert not isinstance(r, InputError), f"the reference reads but the reader refused: {r}"
    xyz, cols = ref
    assert tuple(r["columns"]) == cols
    np.testing.assert_array_equal(r["xyz"], xyz)
