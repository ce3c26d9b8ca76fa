"""workers.params: declared parameters, their checks, messages and round trips."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import ClassVar

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from workers.errors import ParameterError
from workers.params import (
    Params,
    choice,
    flag,
    integer,
    list_of,
    nested,
    number,
    optional,
    param,
    text,
)


@dataclass(frozen=True)
class Inner(Params):
    SECTION: ClassVar[str] = "inner"
    tol: float = param(1e-4, number(0, lo_open=True), unit="log units", source="eq 5-11")


@dataclass(frozen=True)
class Demo(Params):
    SECTION: ClassVar[str] = "demo"
    k: int = param(5, integer(2, 256), unit="points", source="Algorithm 4-1", doc="k")
    k_max: int = param(40, integer("k", 512), unit="points", source="beyond the thesis")
    sigma: float = param(0.01, number(0, 10, lo_open=True), unit="metres", source="eq 4-3")
    damping: float = param(0.5, number(0, 1, hi_open=True), source="eq 5-11")
    on: bool = param(True, flag(), source="eq 4-3")
    mode: str = param("pl", choice("pl", "bp"), source="eq 5-10")
    scales: tuple[int, ...] = param((10, 30), list_of(integer(3, 256)), source="3.2")
    cell: float | None = param(None, optional(number(0, lo_open=True)), unit="metres")
    name: str = param("", text())
    inner: Inner = nested(Inner)

    def _check(self) -> None:
        if self.mode == "bp" and not self.on:
            raise self.invalid("mode", 'with on = false is out of range; valid: "pl"')


def test_defaults_are_valid_and_declared_once():
    d = Demo()
    assert d.k == 5 and d.scales == (10, 30) and d.inner == Inner()
    decl = {x.name: x for x in Demo.declarations()}
    assert set(decl) == {f.name for f in fields(Demo)} - {"inner"}
    assert decl["sigma"].unit == "metres" and decl["sigma"].source == "eq 4-3"
    assert decl["sigma"].describe() == "a number > 0 and <= 10"
    assert decl["k"].describe() == "an integer 2..256"
    assert decl["mode"].describe() == '"pl" or "bp"'
    assert decl["cell"].describe() == "absent or a number > 0"
    assert decl["scales"].describe() == "a list of values, each an integer 3..256"


@pytest.mark.parametrize(
    ("kw", "text_"),
    [
        ({"k": 1}, "[demo] k = 1 is out of range; valid: an integer 2..256"),
        ({"k": 2.5}, "[demo] k = 2.5 is out of range"),
        ({"k": True}, "[demo] k = True is out of range"),
        ({"k": "5"}, "[demo] k = '5' is out of range"),
        ({"k": 10, "k_max": 9}, "[demo] k_max = 9 is out of range; valid: an integer 10..512"),
        ({"sigma": 0.0}, "valid: a number > 0 and <= 10"),
        ({"sigma": math.nan}, "[demo] sigma = nan"),
        ({"sigma": math.inf}, "[demo] sigma = inf"),
        ({"damping": 1.0}, "valid: a number >= 0 and < 1"),
        ({"on": 1}, "valid: true or false"),
        ({"mode": "BP"}, 'valid: "pl" or "bp"'),
        ({"scales": (10, 2)}, "[demo] scales = [10, 2] is out of range"),
        ({"scales": "10"}, "[demo] scales = '10'"),
        ({"cell": -1.0}, "valid: absent or a number > 0"),
        ({"name": 3}, "valid: a string"),
        ({"mode": "bp", "on": False}, "[demo] mode = 'bp' with on = false"),
    ],
)
def test_out_of_range_names_section_key_value_and_valid(kw, text_):
    with pytest.raises(ParameterError) as ei:
        Demo(**kw)
    msg = str(ei.value)
    assert text_ in msg
    assert "Demo" not in msg and "Params" not in msg  # no class names


def test_values_are_normalised():
    d = Demo(k=np.int64(7), sigma=np.float32(0.5), scales=[3, 4.0], on=np.bool_(False))
    assert type(d.k) is int and d.k == 7
    assert type(d.sigma) is float
    assert d.scales == (3, 4) and all(type(v) is int for v in d.scales)
    assert d.on is False


def test_round_trip_and_unknown_keys():
    d = Demo(k=9, scales=(5,), cell=0.5, inner=Inner(tol=0.1))
    plain = d.to_dict()
    assert plain["scales"] == [5] and plain["inner"] == {"tol": 0.1}
    assert Demo.from_dict(plain) == d
    with pytest.raises(ParameterError, match=r"\[demo\] unknown key\(s\) \['kk'\]; valid keys"):
        Demo.from_dict({"kk": 3})
    with pytest.raises(ParameterError, match=r"\[inner\] tol = 0.0 is out of range"):
        Demo.from_dict({"inner": {"tol": 0.0}})
    with pytest.raises(ParameterError, match="must be a table"):
        Demo.from_dict([1, 2])  # type: ignore[arg-type]


def test_the_error_class_is_the_section_s():
    class Mine(ValueError):
        pass

    @dataclass(frozen=True)
    class Sec(Params):
        SECTION: ClassVar[str] = "sec"
        ERROR: ClassVar[type[Exception]] = Mine
        n: int = param(1, integer(0, 3))

        def _check(self) -> None:
            if self.n == 2:
                raise self.invalid("n", "is out of range; valid: not 2")

    with pytest.raises(Mine, match=r"\[sec\] n = 9 is out of range; valid: an integer 0..3"):
        Sec(n=9)
    with pytest.raises(Mine, match="valid: not 2"):
        Sec(n=2)
    with pytest.raises(Mine, match="unknown key"):
        Sec.from_dict({"m": 1})


@given(st.integers(-1000, 1000))
def test_integer_bounds_property(v):
    ok = 2 <= v <= 256
    try:
        d = Demo(k=v, k_max=max(v, 40) if ok else 40)
    except ParameterError as exc:
        assert not ok
        assert f"[demo] k = {v} is out of range" in str(exc)
    else:
        assert ok and d.k == v


@given(st.floats(allow_nan=True, allow_infinity=True))
def test_number_bounds_property(v):
    ok = math.isfinite(v) and 0 < v <= 10
    try:
        d = Demo(sigma=v)
    except ParameterError:
        assert not ok
    else:
        assert ok and d.sigma == v


@given(st.lists(st.integers(0, 300), max_size=6))
def test_list_property(vals):
    ok = all(3 <= v <= 256 for v in vals)
    try:
        d = Demo(scales=vals)
    except ParameterError:
        assert not ok
    else:
        assert ok and d.scales == tuple(vals)
        assert Demo.from_dict(d.to_dict()) == d
