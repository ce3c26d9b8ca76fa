"""Declared parameters: each key once, with its default, unit, valid values and source.

Every algorithm's parameters are a frozen dataclass deriving from :class:`Params`
whose fields are made by :func:`param`::

    @dataclass(frozen=True)
    class SupervoxelParams(Params):
        SECTION: ClassVar[str] = "supervoxels"
        k0: int = param(15, integer(2, 256), unit="points", source="Algorithm 4-1",
                        doc="Initial neighbourhood size (thesis: 15).")

The declaration is the one place a key lives: the job configuration
(``pipeline.config``) embeds or derives its sections from these classes, the
commented ``configs/default.toml`` is written from them and a test holds the
two equal. Construction validates every field against its declaration and
normalises it (an integral float to ``int``, a list to a ``tuple``); errors
read ``[section] key = value is out of range; valid: ...``, the format of the
job configuration, so a message never names a Python class.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import MISSING, Field, dataclass, field, fields, is_dataclass
from typing import Any, ClassVar, Self, TypeVar

import numpy as np

from .errors import ParameterError

__all__ = [
    "Declaration",
    "Params",
    "Valid",
    "choice",
    "default_of",
    "flag",
    "integer",
    "list_of",
    "nested",
    "number",
    "optional",
    "param",
    "text",
]

T = TypeVar("T")

Bound = float | int | str | None  # a number, another field's name, or no bound


def _real(v: Any) -> bool:
    """A real number, not a bool or a string."""
    return isinstance(v, int | float | np.integer | np.floating) and not isinstance(v, bool)


@dataclass(frozen=True)
class Valid:
    """The valid values of one parameter.

    kind : {"int", "float", "bool", "str", "choice", "list", "any"}
    lo, hi : number, a field name, or None
        Bounds (a field name: that field's value on the same object).
    lo_open, hi_open : bool
        Exclusive bounds.
    choices : tuple of str
        The values of a ``choice``.
    item : Valid or None
        A ``list``'s item.
    min_len, max_len : int or None
        A ``list``'s length.
    nullable : bool
        ``None`` is valid too (``optional``).
    """

    kind: str
    lo: Bound = None
    hi: Bound = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple[str, ...] = ()
    item: Valid | None = None
    min_len: int | None = None
    max_len: int | None = None
    nullable: bool = False

    # ------------------------------------------------------------ text
    def describe(self, obj: Any = None) -> str:
        """What is valid, in words (``2..256``, ``> 0 and <= 10``, ``"pl" or "bp"``)."""
        pre = "absent or " if self.nullable else ""
        return pre + self._describe(obj)

    def _bound(self, b: Bound, obj: Any) -> Any:
        if isinstance(b, str):
            return getattr(obj, b) if obj is not None else b
        return b

    def _describe(self, obj: Any) -> str:
        lo, hi = self._bound(self.lo, obj), self._bound(self.hi, obj)
        if self.kind == "bool":
            return "true or false"
        if self.kind == "str":
            return "a string"
        if self.kind == "any":
            return "any value"
        if self.kind == "choice":
            qs = [f'"{c}"' for c in self.choices]
            return qs[0] if len(qs) == 1 else ", ".join(qs[:-1]) + " or " + qs[-1]
        if self.kind == "list":
            assert self.item is not None
            n = ""
            if self.min_len is not None and self.min_len == self.max_len:
                n = f"{self.min_len} "
            elif self.min_len:
                n = f"{self.min_len} or more "
            elif self.max_len is not None:
                n = f"at most {self.max_len} "
            return f"a list of {n}values, each {self.item._describe(obj)}"
        if self.kind == "int" and not (self.lo_open or self.hi_open):
            if lo is not None and hi is not None:
                return f"an integer {lo}..{hi}"
            if lo is not None:
                return f"an integer >= {lo}"
            return f"an integer <= {hi}" if hi is not None else "an integer"
        parts = []
        if lo is not None:
            parts.append(f"> {lo}" if self.lo_open else f">= {lo}")
        if hi is not None:
            parts.append(f"< {hi}" if self.hi_open else f"<= {hi}")
        what = "an integer" if self.kind == "int" else "a number"
        return f"{what} " + " and ".join(parts) if parts else f"a finite {what[2:]}"

    # ------------------------------------------------------------ checking
    def check(self, section: str, name: str, value: Any, obj: Any = None) -> Any:
        """``value`` normalised, or :class:`ParameterError` naming ``[section] name``."""
        if value is None and self.nullable:
            return None
        ok, out = self._normalise(value, obj)
        if not ok:
            shown = list(value) if isinstance(value, tuple) else value
            where = f"[{section}] {name}" if section else name
            raise ParameterError(
                f"{where} = {shown!r} is out of range; valid: {self.describe(obj)}"
            )
        return out

    def _normalise(self, v: Any, obj: Any) -> tuple[bool, Any]:
        k = self.kind
        if k == "any":
            return True, v
        if k == "bool":
            return isinstance(v, bool | np.bool_), bool(v) if isinstance(v, bool | np.bool_) else v
        if k == "str":
            return isinstance(v, str), v
        if k == "choice":
            return isinstance(v, str) and v in self.choices, v
        if k == "list":
            if isinstance(v, str | bytes | Mapping) or not isinstance(v, Sequence | np.ndarray):
                return False, v
            n = len(v)
            if (self.min_len is not None and n < self.min_len) or (
                self.max_len is not None and n > self.max_len
            ):
                return False, v
            assert self.item is not None
            items = [self.item._normalise(x, obj) for x in v]
            return all(ok for ok, _ in items), tuple(x for _, x in items)
        # int / float
        if not _real(v) or not math.isfinite(float(v)):
            return False, v
        if k == "int":
            if int(v) != v:
                return False, v
            v = int(v)
        else:
            v = float(v)
        lo, hi = self._bound(self.lo, obj), self._bound(self.hi, obj)
        if lo is not None and (v <= lo if self.lo_open else v < lo):
            return False, v
        if hi is not None and (v >= hi if self.hi_open else v > hi):
            return False, v
        return True, v


def integer(lo: Bound = None, hi: Bound = None) -> Valid:
    """An integer in ``lo..hi`` (either bound may be None or another field's name)."""
    return Valid("int", lo, hi)


def number(
    lo: Bound = None, hi: Bound = None, *, lo_open: bool = False, hi_open: bool = False
) -> Valid:
    """A finite real number in ``[lo, hi]`` (``lo_open``/``hi_open``: exclusive)."""
    return Valid("float", lo, hi, lo_open, hi_open)


def flag() -> Valid:
    """``true`` or ``false``."""
    return Valid("bool")


def text() -> Valid:
    """Any string (a path, an address); a ``_check`` hook says more."""
    return Valid("str")


def choice(*choices: str) -> Valid:
    """One of the strings ``choices``."""
    return Valid("choice", choices=tuple(choices))


def list_of(item: Valid, min_len: int | None = None, max_len: int | None = None) -> Valid:
    """A list (stored as a tuple) of values each valid for ``item``."""
    return Valid("list", item=item, min_len=min_len, max_len=max_len)


def optional(valid: Valid) -> Valid:
    """``valid`` or ``None`` (absent from the TOML)."""
    return Valid(
        valid.kind, valid.lo, valid.hi, valid.lo_open, valid.hi_open, valid.choices,
        valid.item, valid.min_len, valid.max_len, nullable=True,
    )  # fmt: skip


def param(
    default: T,
    valid: Valid,
    *,
    unit: str = "",
    source: str = "",
    doc: str = "",
    inference: bool = False,
) -> T:
    """A dataclass field declared with its default, valid values, unit and source.

    Parameters
    ----------
    default : the default value (immutable: a tuple for a list).
    valid : :class:`Valid`
        Made by :func:`integer`, :func:`number`, :func:`flag`, :func:`choice`,
        :func:`list_of`, :func:`text` or :func:`optional`.
    unit : str
        The unit ("metres", "points", "degrees"); "" for a pure number.
    source : str
        The thesis section or equation ("eq 4-3", "Algorithm 5-1", "5.5"), or
        "beyond the thesis" with the benchmark that chose it.
    doc : str
        One or two sentences: what the key does.
    inference : bool
        A classifier key that applies at inference over the model file's value.
    """
    md = {
        "valid": valid, "unit": unit, "source": source, "doc": doc, "inference": inference,
    }  # fmt: skip
    return field(default=default, metadata=md)


@dataclass(frozen=True)
class Declaration:
    """One declared key, as :meth:`Params.declarations` lists it."""

    section: str
    name: str
    default: Any
    valid: Valid
    unit: str
    source: str
    doc: str
    inference: bool

    def describe(self) -> str:
        return self.valid.describe()


class Params:
    """Base of the frozen parameter dataclasses (see the module notes).

    Subclasses set ``SECTION`` (the TOML table) and may define ``_check`` for
    rules between fields; a field without :func:`param` metadata (a nested
    ``Params``) is checked by its own class.
    """

    SECTION: ClassVar[str] = ""
    #: the error raised (the driver's sections raise its ``ConfigError``)
    ERROR: ClassVar[type[Exception]] = ParameterError

    def __post_init__(self) -> None:
        for f in fields(self):  # type: ignore[arg-type]
            valid = f.metadata.get("valid")
            if valid is not None:
                try:
                    v = valid.check(self.SECTION, f.name, getattr(self, f.name), self)
                except ParameterError as exc:
                    if self.ERROR is ParameterError:
                        raise
                    raise self.ERROR(str(exc)) from None
                object.__setattr__(self, f.name, v)
        self._check()

    def _check(self) -> None:
        """Rules between fields (override); raise :func:`invalid` errors."""

    def invalid(self, name: str, why: str) -> Exception:
        """The class's error (``ERROR``) for ``name``, in the shared format."""
        v = getattr(self, name)
        shown = list(v) if isinstance(v, tuple) else v
        where = f"[{self.SECTION}] {name}" if self.SECTION else name
        return self.ERROR(f"{where} = {shown!r} {why}")

    # ------------------------------------------------------------ dicts
    def to_dict(self) -> dict[str, Any]:
        """Plain values (tuples as lists, nested ``Params`` as dicts; ``None`` kept)."""
        out: dict[str, Any] = {}
        for f in fields(self):  # type: ignore[arg-type]
            v = getattr(self, f.name)
            if isinstance(v, Params):
                v = v.to_dict()
            elif isinstance(v, tuple):
                v = list(v)
            out[f.name] = v
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Self:
        """The inverse of :meth:`to_dict`; unknown keys are an error naming the valid ones."""
        if not isinstance(d, Mapping):
            raise cls.ERROR(f"[{cls.SECTION}] must be a table of keys, got {d!r}")
        fs = {f.name: f for f in fields(cls)}  # type: ignore[arg-type]
        unknown = set(d) - set(fs)
        if unknown:
            raise cls.ERROR(
                f"[{cls.SECTION}] unknown key(s) {sorted(unknown)}; valid keys: {sorted(fs)}"
            )
        kw: dict[str, Any] = {}
        for k, v in d.items():
            sub = _nested_type(fs[k])
            if sub is not None and isinstance(v, Mapping):
                v = sub.from_dict(v)
            kw[k] = v
        try:
            return cls(**kw)
        except TypeError as exc:  # a missing required field of a subclass
            raise cls.ERROR(f"[{cls.SECTION}] {exc}") from exc

    @classmethod
    def declarations(cls) -> list[Declaration]:
        """Every declared key of the class, in field order."""
        out = []
        for f in fields(cls):  # type: ignore[arg-type]
            valid = f.metadata.get("valid")
            if valid is None:
                continue
            out.append(
                Declaration(
                    cls.SECTION, f.name, default_of(f), valid, f.metadata["unit"],
                    f.metadata["source"], f.metadata["doc"], f.metadata["inference"],
                )
            )  # fmt: skip
        return out


def default_of(f: Field[Any]) -> Any:
    """A dataclass field's default (its factory's product), or ``MISSING``."""
    if f.default is not MISSING:
        return f.default
    if f.default_factory is not MISSING:
        return f.default_factory()
    return MISSING


def _nested_type(f: Field[Any]) -> type[Params] | None:
    d = default_of(f)
    if isinstance(d, Params) and is_dataclass(d):
        return type(d)
    return None


def nested(factory: Callable[[], T]) -> T:
    """A nested ``Params`` field (its keys are checked by its own class)."""
    return field(default_factory=factory)
