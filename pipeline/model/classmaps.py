"""Class maps: input label codes -> the model's class indices -> output LAS codes.

A :class:`ClassMap` says which classes the model learns (``classes``, in index
order), which LAS classification code is written for each (``codes``) and which
input label codes belong to each class (``mapping``). Input codes not in the
mapping get index -1: they are ignored in training and evaluation.

Built-in maps
-------------
``thesis`` (the default)
    The five classes of the thesis (``pipeline.classes``): vegetation 5,
    trunk 64, man-made 6, pathway 11, terrain 2. Input codes are the same LAS
    codes (a labelled LAS scan in the thesis's class scheme).
``oakland5``
    The 5 classes of the Oakland 3-D benchmark (Munoz et al., CVPR 2009) from
    the fine Oakland label codes, exactly as in
    ``/work/shared/data/oakland3d/SOURCE.md`` (verified there against the
    published test-set class counts):

    ==========  ==============================================  =========
    class       input (fine) codes                              LAS code
    ==========  ==============================================  =========
    vegetation  1300 foliage, 1306 shrub                        5
    wire        1101 wire_bundle, 1102 isolated_wire            14
    pole/trunk  1103 utility_pole, 1110 post, 1302 small_trunk, 64
                1303 large_trunk
    ground      1200 load_bearing, 1202 ground, 1203 paved_road, 2
                1206 walkway, 1301 grass
    facade      1400 facade, 1401 wall, 1412 column              6
    ==========  ==============================================  =========

    Every other code (vehicle, curb, sign, undet, ...) is ignored. The output
    codes are ASPRS LAS codes: 5 high vegetation, 14 wire conductor (phase),
    2 ground, 6 building; pole/trunk takes the project's trunk code 64 (user
    range), since ASPRS has no pole class (15, transmission tower, is a
    lattice structure).

TOML class maps
---------------
A file given to :func:`load_class_map`::

    name = "my-map"

    [[class]]
    name = "vegetation"
    code = 5               # LAS code written for this class, 0..255 (not 1)
    inputs = [1300, 1306]  # input label codes, 0..65535

    [[class]]
    ...

Classes are indexed in file order. An input code may belong to one class
only; output codes and class names must be distinct. Output code 1 is
reserved: the pipeline writes it (ASPRS "unclassified") for points with no
class.
"""

from __future__ import annotations

import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.classes import CLASSES, UNCLASSIFIED
from pipeline.errors import ConfigError, InputError

__all__ = [
    "BUILTIN_CLASS_MAPS",
    "MAX_INPUT_CODE",
    "MAX_OUTPUT_CODE",
    "OAKLAND5",
    "THESIS",
    "ClassMap",
    "load_class_map",
]

MAX_INPUT_CODE = 65535  # input codes are looked up in a table of this size + 1
MAX_OUTPUT_CODE = 255  # LAS 1.4 point formats 6-10: 8-bit classification


def _is_int(v: Any) -> bool:
    return not isinstance(v, bool | np.bool_) and isinstance(v, int | np.integer)


@dataclass(frozen=True)
class ClassMap:
    """Input label codes -> model class indices, and the LAS code of each class.

    Attributes
    ----------
    name : str
        Name of the map (recorded in reports).
    classes : tuple of str
        Model class names, in index order; distinct, non-empty.
    codes : tuple of int
        LAS classification code written for each model class; distinct,
        0..255, not 1 (unclassified).
    mapping : dict of int -> int
        Input label code (0..65535) -> model class index (0..n_classes-1).
        Every class has at least one input code. Unmapped codes -> -1.

    Raises
    ------
    ConfigError
        If any of the above does not hold; the message names the map, the
        field and the value.
    """

    name: str
    classes: tuple[str, ...]
    codes: tuple[int, ...]
    mapping: dict[int, int]

    def __post_init__(self) -> None:
        where = f"class map {self.name!r}"
        if not isinstance(self.name, str) or not self.name.strip():
            raise ConfigError(f"class map name = {self.name!r} must be a non-empty string")
        if isinstance(self.classes, str) or isinstance(self.codes, str):
            raise ConfigError(f"{where}: classes and codes must be sequences, not strings")
        classes = tuple(self.classes)
        codes = tuple(self.codes)
        if not classes:
            raise ConfigError(f"{where}: classes is empty; at least one class is needed")
        for c in classes:
            if not isinstance(c, str) or not c.strip():
                raise ConfigError(f"{where}: class name {c!r} must be a non-empty string")
        if len(set(classes)) != len(classes):
            dup = sorted({c for c in classes if classes.count(c) > 1})
            raise ConfigError(f"{where}: class names must be distinct, repeated: {dup}")
        if len(codes) != len(classes):
            raise ConfigError(
                f"{where}: codes has {len(codes)} entries; classes has {len(classes)}"
            )
        for code in codes:
            _check_output_code(where, "codes", code)
        if len(set(codes)) != len(codes):
            dups = sorted({int(x) for x in codes if codes.count(x) > 1})
            raise ConfigError(f"{where}: output codes must be distinct, repeated: {dups}")
        if not isinstance(self.mapping, Mapping):
            raise ConfigError(f"{where}: mapping must be a dict of input code -> class index")
        n = len(classes)
        mapping: dict[int, int] = {}
        for k, v in self.mapping.items():
            if not _is_int(k) or not 0 <= k <= MAX_INPUT_CODE:
                raise ConfigError(
                    f"{where}: mapping input code {k!r} must be an integer in 0..{MAX_INPUT_CODE}"
                )
            if not _is_int(v) or not 0 <= v < n:
                raise ConfigError(
                    f"{where}: mapping[{k}] = {v!r} must be a class index in 0..{n - 1}"
                )
            mapping[int(k)] = int(v)
        used = set(mapping.values())
        empty = [classes[i] for i in range(n) if i not in used]
        if empty:
            raise ConfigError(f"{where}: class(es) {empty} have no input codes in mapping")
        object.__setattr__(self, "classes", classes)
        object.__setattr__(self, "codes", tuple(int(c) for c in codes))
        object.__setattr__(self, "mapping", dict(sorted(mapping.items())))

    def __hash__(self) -> int:
        return hash((self.name, self.classes, self.codes, tuple(self.mapping.items())))

    @property
    def n_classes(self) -> int:
        return len(self.classes)

    def inputs_of(self, index: int) -> tuple[int, ...]:
        """The input codes of class ``index``, ascending."""
        return tuple(k for k, v in self.mapping.items() if v == index)

    def lookup_table(self) -> np.ndarray:
        """(65536,) int16: input code -> class index (-1 unmapped)."""
        lut = np.full(MAX_INPUT_CODE + 1, -1, dtype=np.int16)
        if self.mapping:
            keys = np.fromiter(self.mapping.keys(), dtype=np.int64, count=len(self.mapping))
            vals = np.fromiter(self.mapping.values(), dtype=np.int16, count=len(self.mapping))
            lut[keys] = vals
        return lut

    def index_of(self, codes: np.ndarray) -> np.ndarray:
        """Model class index of each input code (same shape, int16).

        Codes outside 0..65535 (negative, such as the readers' -1 for "no
        label", or too large) and unmapped codes give -1. Float arrays (as
        from ``numpy.loadtxt``) are accepted if every value is a finite
        integer.

        Raises
        ------
        InputError
            If ``codes`` is not numeric, or holds non-integer floats.
        """
        c = np.asarray(codes)
        if c.dtype.kind == "f":
            bad = ~(np.isfinite(c) & (np.round(c) == c))
            if bad.any():
                raise InputError(
                    f"class map {self.name!r}: label codes must be integers, got "
                    f"non-integer values such as {float(c[bad].flat[0])!r}"
                )
            c = np.clip(c, -1, MAX_INPUT_CODE + 1).astype(np.int64)
        elif c.dtype == np.bool_ or not np.issubdtype(c.dtype, np.integer):
            raise InputError(
                f"class map {self.name!r}: label codes must be an integer array, got {c.dtype}"
            )
        lut = self.lookup_table()
        if c.dtype in (np.uint8, np.uint16):
            return lut[c]
        c64 = c.astype(np.int64)  # uint64 >= 2**63 wraps negative: out of range
        out = np.full(c.shape, -1, dtype=np.int16)
        ok = (c64 >= 0) & (c64 <= MAX_INPUT_CODE)
        out[ok] = lut[c64[ok]]
        return out

    def code_of(self, index: np.ndarray) -> np.ndarray:
        """LAS code of each model class index (uint8); 1 (unclassified) for index < 0.

        Raises
        ------
        InputError
            If an index is >= n_classes.
        """
        idx = np.asarray(index).astype(np.int64)
        if idx.size and idx.max() >= self.n_classes:
            raise InputError(
                f"class map {self.name!r}: class index {int(idx.max())} is out of range; "
                f"valid: -1..{self.n_classes - 1}"
            )
        lut = np.array((UNCLASSIFIED, *self.codes), dtype=np.uint8)
        return lut[np.maximum(idx, -1) + 1]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict; mapping keys are decimal strings (JSON objects need them)."""
        return {
            "name": self.name,
            "classes": list(self.classes),
            "codes": list(self.codes),
            "mapping": {str(k): v for k, v in self.mapping.items()},
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ClassMap:
        """Inverse of :meth:`to_dict` (mapping keys may be ints or decimal strings)."""
        if not isinstance(d, Mapping):
            raise ConfigError(f"class map must be a dict, got {type(d).__name__}")
        valid = {"name", "classes", "codes", "mapping"}
        unknown = set(d) - valid
        missing = valid - set(d)
        if unknown or missing:
            raise ConfigError(
                f"class map dict: unknown key(s) {sorted(map(str, unknown))}, missing key(s) "
                f"{sorted(missing)}; valid keys: {sorted(valid)}"
            )
        raw = d["mapping"]
        if not isinstance(raw, Mapping):
            raise ConfigError(f"class map dict: mapping = {raw!r} must be a dict")
        mapping: dict[int, int] = {}
        for k, v in raw.items():
            key = k
            if isinstance(k, str):
                s = k.strip()
                if not s.isdigit():
                    raise ConfigError(
                        f"class map dict: mapping key {k!r} must be a decimal input code"
                    )
                key = int(s)
            mapping[key] = v
        classes, codes = d["classes"], d["codes"]
        for key_name, val in (("classes", classes), ("codes", codes)):
            if not isinstance(val, list | tuple):
                raise ConfigError(f"class map dict: {key_name} = {val!r} must be a list")
        return cls(d["name"], tuple(classes), tuple(codes), mapping)

    def to_toml(self) -> str:
        """The map as TOML text in the :func:`load_class_map` file format."""
        lines = [f"name = {_toml_str(self.name)}", ""]
        for i, (cname, code) in enumerate(zip(self.classes, self.codes, strict=True)):
            inputs = ", ".join(str(k) for k in self.inputs_of(i))
            lines += [
                "[[class]]",
                f"name = {_toml_str(cname)}",
                f"code = {code}",
                f"inputs = [{inputs}]",
                "",
            ]
        return "\n".join(lines)


def _toml_str(s: str) -> str:
    out = s.replace("\\", "\\\\").replace('"', '\\"')
    out = "".join(ch if ch >= " " and ch != "\x7f" else f"\\u{ord(ch):04x}" for ch in out)
    return f'"{out}"'


def _check_output_code(where: str, key: str, c: Any) -> None:
    if not _is_int(c):
        raise ConfigError(f"{where}: {key} = {c!r} must be an integer LAS code in 0..255")
    if not 0 <= c <= MAX_OUTPUT_CODE:
        raise ConfigError(
            f"{where}: {key} = {c!r} is out of range; valid: 0..{MAX_OUTPUT_CODE} "
            "(LAS 1.4 point formats 6-10 classification)"
        )
    if c == UNCLASSIFIED:
        raise ConfigError(
            f"{where}: {key} = {c!r} is reserved: the pipeline writes {UNCLASSIFIED} "
            "(unclassified) for points with no class; choose another code"
        )


def _from_groups(name: str, groups: list[tuple[str, int, tuple[int, ...]]]) -> ClassMap:
    mapping = {code: i for i, (_, _, inputs) in enumerate(groups) for code in inputs}
    return ClassMap(name, tuple(g[0] for g in groups), tuple(g[1] for g in groups), mapping)


THESIS = _from_groups("thesis", [(c.name, c.las_code, (c.las_code,)) for c in CLASSES])

# SOURCE.md of the Oakland data ("Mapping to the 5 classes of the CVPR 2009 benchmark")
OAKLAND5 = _from_groups(
    "oakland5",
    [
        ("vegetation", 5, (1300, 1306)),
        ("wire", 14, (1101, 1102)),
        ("pole/trunk", 64, (1103, 1110, 1302, 1303)),
        ("ground", 2, (1200, 1202, 1203, 1206, 1301)),
        ("facade", 6, (1400, 1401, 1412)),
    ],
)

BUILTIN_CLASS_MAPS: dict[str, ClassMap] = {m.name: m for m in (THESIS, OAKLAND5)}


def load_class_map(spec: str | os.PathLike[str] | None = None) -> ClassMap:
    """The class map named or stored at ``spec``.

    Parameters
    ----------
    spec : None, str or path
        None: the ``thesis`` map. A str equal to a built-in name (``thesis``,
        ``oakland5``): that map (built-in names win over a file of the same
        name; pass a ``Path`` to force a file). Otherwise the path of a TOML
        file in the format of the module notes.

    Raises
    ------
    ConfigError
        If the name is unknown and no such file exists, the file is not valid
        TOML, or a value is invalid; the message names the file, the key, the
        value and what would be valid.
    """
    if spec is None:
        return THESIS
    if isinstance(spec, str) and spec in BUILTIN_CLASS_MAPS:
        return BUILTIN_CLASS_MAPS[spec]
    p = Path(spec)
    if not p.is_file():
        raise ConfigError(
            f"class map {str(spec)!r} is neither a built-in ({', '.join(BUILTIN_CLASS_MAPS)}) "
            "nor an existing TOML file"
        )
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"class map file {p} is not valid TOML: {exc}") from exc
    except OSError as exc:
        raise ConfigError(f"class map file {p} cannot be read: {exc}") from exc
    return _parse_toml(p, data)


_TOP_KEYS = ("name", "class")
_CLASS_KEYS = ("name", "code", "inputs")


def _parse_toml(p: Path, data: dict[str, Any]) -> ClassMap:
    unknown = sorted(set(data) - set(_TOP_KEYS))
    if unknown:
        raise ConfigError(
            f"class map file {p}: unknown key(s) {unknown}; valid top-level keys: "
            f"{list(_TOP_KEYS)}"
        )
    name = data.get("name")
    if not isinstance(name, str) or not name.strip():
        raise ConfigError(
            f"class map file {p}: name = {name!r} must be a non-empty string "
            '(e.g. name = "my-map")'
        )
    tables = data.get("class")
    if not isinstance(tables, list) or not tables or not all(isinstance(t, dict) for t in tables):
        raise ConfigError(
            f"class map file {p}: needs one or more [[class]] tables with keys "
            f"{list(_CLASS_KEYS)}; got class = {tables!r}"
        )
    groups: list[tuple[str, int, tuple[int, ...]]] = []
    owner: dict[int, str] = {}
    names: dict[str, int] = {}
    out_codes: dict[int, str] = {}
    for i, t in enumerate(tables, start=1):
        where = f"class map file {p}: [[class]] #{i}"
        bad = sorted(set(t) - set(_CLASS_KEYS))
        if bad:
            raise ConfigError(f"{where}: unknown key(s) {bad}; valid keys: {list(_CLASS_KEYS)}")
        missing = [k for k in _CLASS_KEYS if k not in t]
        if missing:
            raise ConfigError(
                f"{where}: missing key(s) {missing}; each class needs {list(_CLASS_KEYS)}"
            )
        cname = t["name"]
        if not isinstance(cname, str) or not cname.strip():
            raise ConfigError(f"{where}: name = {cname!r} must be a non-empty string")
        where = f"{where} ({cname!r})"
        if cname in names:
            raise ConfigError(f"{where}: name = {cname!r} repeats [[class]] #{names[cname]}")
        names[cname] = i
        code = t["code"]
        _check_output_code(where, "code", code)
        if code in out_codes:
            raise ConfigError(
                f"{where}: code = {code} is already the code of class {out_codes[code]!r}; "
                "output codes must be distinct"
            )
        out_codes[code] = cname
        inputs = t["inputs"]
        if not isinstance(inputs, list):
            raise ConfigError(f"{where}: inputs = {inputs!r} must be a list of integer codes")
        if not inputs:
            raise ConfigError(
                f"{where}: inputs = [] is empty; a class needs at least one input code"
            )
        for v in inputs:
            if not _is_int(v):
                raise ConfigError(
                    f"{where}: inputs contains {v!r}; input codes must be integers in "
                    f"0..{MAX_INPUT_CODE}"
                )
            if not 0 <= v <= MAX_INPUT_CODE:
                raise ConfigError(
                    f"{where}: inputs contains {v}, out of range; valid: 0..{MAX_INPUT_CODE}"
                )
            if v in owner:
                other = owner[v]
                which = "this class" if other == cname else f"class {other!r}"
                raise ConfigError(
                    f"{where}: input code {v} is already mapped to {which}; an input code "
                    "may belong to one class only"
                )
            owner[v] = cname
        groups.append((cname, code, tuple(inputs)))
    return _from_groups(name, groups)
