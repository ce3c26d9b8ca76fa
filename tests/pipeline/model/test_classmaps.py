import json
import re
from pathlib import Path

import numpy as np
import pytest
from conftest import OAKLAND, need
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.classes import CLASSES, code_to_index
from pipeline.errors import ConfigError, InputError
from pipeline.model.classmaps import (
    BUILTIN_CLASS_MAPS,
    OAKLAND5,
    THESIS,
    ClassMap,
    load_class_map,
)

# ------------------------------------------------------------------ built-ins


def test_thesis_is_the_default_and_matches_pipeline_classes():
    assert load_class_map(None) is THESIS
    assert load_class_map("thesis") is THESIS
    assert THESIS.classes == ("vegetation", "trunk", "man-made", "pathway", "terrain")
    assert THESIS.codes == (5, 64, 6, 11, 2)
    assert THESIS.mapping == {5: 0, 64: 1, 6: 2, 11: 3, 2: 4}
    assert THESIS.n_classes == 5
    codes = np.arange(256, dtype=np.uint8)
    assert (THESIS.index_of(codes) == code_to_index(codes)).all()
    assert THESIS.classes == tuple(c.name for c in CLASSES)


def test_oakland5_mapping():
    m = load_class_map("oakland5")
    assert m is OAKLAND5 and set(BUILTIN_CLASS_MAPS) == {"thesis", "oakland5"}
    assert m.classes == ("vegetation", "wire", "pole/trunk", "ground", "facade")
    assert m.codes == (5, 14, 64, 2, 6)
    assert [m.inputs_of(i) for i in range(5)] == [
        (1300, 1306),
        (1101, 1102),
        (1103, 1110, 1302, 1303),
        (1200, 1202, 1203, 1206, 1301),
        (1400, 1401, 1412),
    ]


def _source_md() -> str:
    return need(OAKLAND / "SOURCE.md").read_text(encoding="utf-8")


def test_oakland5_agrees_with_the_table_of_source_md():
    text = _source_md()
    section = text.split("## Mapping to the 5 classes")[1].split("\n## ")[0]
    table = {}
    for row in re.findall(r"^\| ([a-z/]+) \(\d{4}\) \| (.+?) \|$", section, flags=re.M):
        table[row[0]] = tuple(int(c) for c in re.findall(r"\b(\d{4})\b", row[1]))
    assert list(table) == list(OAKLAND5.classes)
    for i, name in enumerate(OAKLAND5.classes):
        assert OAKLAND5.inputs_of(i) == tuple(sorted(table[name]))


def _fine_labels() -> dict[int, tuple[str, int]]:
    text = _source_md()
    block = text.split("## Fine labels")[1].split("```")[1]
    found = re.findall(r"(\d{4}) (\w+) (\d+)", block)
    return {int(c): (name, int(n)) for c, name, n in found}


def test_oakland5_on_every_fine_code_of_source_md():
    fine = _fine_labels()
    assert len(fine) == 44
    codes = np.array(sorted(fine), dtype=np.int32)
    idx = OAKLAND5.index_of(codes)
    got = {int(c): int(i) for c, i in zip(codes, idx, strict=True)}
    kept = {c for c, i in got.items() if i >= 0}
    assert kept == set(OAKLAND5.mapping)
    for name in ("vehicle", "curb", "sign", "undet", "thick_branch", "stairs", "legacy"):
        code = next(c for c, (n, _) in fine.items() if n == name)
        assert got[code] == -1, name
    assert got[1303] == 2 and got[1301] == 3 and got[1412] == 4


def test_oakland5_gives_the_published_test_set_counts():
    """SOURCE.md: the 15 test blocks give v 267,325, w 3,794, p 7,933, g 934,146, f 111,112."""
    stats = need(OAKLAND / "stats")
    counts = np.zeros(5, np.int64)
    files = sorted(p for p in stats.glob("oakland_part*.stats") if "3_an" not in p.name)
    files = [p for p in files if "3_am" not in p.name]
    assert len(files) == 15
    for p in files:
        for code, n in re.findall(r"^\s*(\d+) -- \S+ -- (\d+)", p.read_text(), flags=re.M):
            i = int(OAKLAND5.index_of(np.array([int(code)]))[0])
            if i >= 0:
                counts[i] += int(n)
    assert counts.tolist() == [267_325, 3_794, 7_933, 934_146, 111_112]


def test_oakland5_on_a_real_block():
    path = need(OAKLAND / "oakland_part3_ap.xyz_label_conf")
    labels = np.loadtxt(path, comments="#", usecols=3)  # float64, as numpy reads it
    idx = OAKLAND5.index_of(labels)
    assert idx.dtype == np.int16 and idx.shape == labels.shape
    # SOURCE.md per-file table: part3_ap 40826 = 19393 veg, 258 wire, 0 pole, 19219 g, 1956 f
    assert np.bincount(idx + 1, minlength=6).tolist() == [0, 19393, 258, 0, 19219, 1956]


# ------------------------------------------------------------------ index_of, code_of


def test_index_of_is_vectorised_and_unmapped_is_minus_one():
    codes = np.array([[1300, 7, -1], [70000, 1412, 65535]], dtype=np.int64)
    assert OAKLAND5.index_of(codes).tolist() == [[0, -1, -1], [-1, 4, -1]]
    for dt in (np.uint8, np.uint16, np.int32, np.uint32, np.uint64, np.int8):
        assert THESIS.index_of(np.array([5, 1, 2], dt)).tolist() == [0, -1, 4]
    assert THESIS.index_of(np.array([2**64 - 1], np.uint64)).tolist() == [-1]
    assert THESIS.index_of(np.array([], np.int32)).shape == (0,)
    assert THESIS.index_of(np.array(64)).tolist() == 1  # 0-d
    assert THESIS.index_of(np.array([5.0, 1e9, -3.0])).tolist() == [0, -1, -1]
    with pytest.raises(InputError, match=r"'thesis'.*integers.*1\.5"):
        THESIS.index_of(np.array([5.0, 1.5]))
    with pytest.raises(InputError, match="nan"):
        THESIS.index_of(np.array([np.nan]))
    with pytest.raises(InputError, match="integer array, got bool"):
        THESIS.index_of(np.array([True]))
    with pytest.raises(InputError, match="integer array"):
        THESIS.index_of(np.array(["5"]))


def test_code_of():
    assert OAKLAND5.code_of(np.array([0, 1, 2, 3, 4, -1])).tolist() == [5, 14, 64, 2, 6, 1]
    assert OAKLAND5.code_of(np.array([0, 1])).dtype == np.uint8
    with pytest.raises(InputError, match=r"class index 5 is out of range; valid: -1\.\.4"):
        OAKLAND5.code_of(np.array([5]))


# ------------------------------------------------------------------ dict / JSON


def test_dict_round_trip_and_json_keys_are_strings():
    for m in BUILTIN_CLASS_MAPS.values():
        d = m.to_dict()
        text = json.dumps(d)
        assert all(isinstance(k, str) for k in json.loads(text)["mapping"])
        assert ClassMap.from_dict(json.loads(text)) == m
    assert ClassMap.from_dict({**THESIS.to_dict(), "mapping": dict(THESIS.mapping)}) == THESIS
    assert hash(ClassMap.from_dict(THESIS.to_dict())) == hash(THESIS)


def test_from_dict_errors():
    good = THESIS.to_dict()
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['colour'\]"):
        ClassMap.from_dict({**good, "colour": 1})
    with pytest.raises(ConfigError, match=r"missing key\(s\) \['codes'\]"):
        ClassMap.from_dict({k: v for k, v in good.items() if k != "codes"})
    with pytest.raises(ConfigError, match="mapping key 'x5' must be a decimal input code"):
        ClassMap.from_dict({**good, "mapping": {"x5": 0}})
    with pytest.raises(ConfigError, match="classes = 'abc' must be a list"):
        ClassMap.from_dict({**good, "classes": "abc"})
    with pytest.raises(ConfigError, match="must be a dict"):
        ClassMap.from_dict([1, 2])  # type: ignore[arg-type]


def test_constructor_validation():
    def make(**kw):
        base = {"name": "m", "classes": ("a", "b"), "codes": (3, 4), "mapping": {10: 0, 11: 1}}
        return ClassMap(**{**base, **kw})

    assert make().n_classes == 2
    cases = {
        "name = ''": {"name": ""},
        "classes is empty": {"classes": (), "codes": (), "mapping": {}},
        "class names must be distinct, repeated: \\['a'\\]": {"classes": ("a", "a")},
        "class name '' must be": {"classes": ("a", "")},
        "codes has 1 entries; classes has 2": {"codes": (3,)},
        "codes = 256 is out of range; valid: 0..255": {"codes": (3, 256)},
        "codes = 1 is reserved": {"codes": (1, 4)},
        "codes = 3.0 must be an integer": {"codes": (3.0, 4)},
        "codes = True must be an integer": {"codes": (True, 4)},
        "output codes must be distinct, repeated: \\[3\\]": {"codes": (3, 3)},
        "mapping input code 70000 must be an integer in 0..65535": {"mapping": {70000: 0, 1: 1}},
        "mapping input code -2": {"mapping": {-2: 0, 1: 1}},
        "mapping\\[11\\] = 2 must be a class index in 0..1": {"mapping": {10: 0, 11: 2}},
        "mapping\\[11\\] = -1 must be": {"mapping": {10: 0, 11: -1, 12: 1}},
        "class\\(es\\) \\['b'\\] have no input codes": {"mapping": {10: 0}},
        "classes and codes must be sequences": {"classes": "ab"},
    }
    for msg, kw in cases.items():
        with pytest.raises(ConfigError, match=msg):
            make(**kw)
    m = make(mapping={11: 1, 10: 0})
    assert list(m.mapping) == [10, 11]  # stored sorted, as a copy


@st.composite
def _maps(draw):
    n = draw(st.integers(1, 8))
    names = draw(
        st.lists(
            st.text(min_size=1, max_size=12).filter(str.strip), min_size=n, max_size=n, unique=True
        )
    )
    codes = draw(
        st.lists(st.integers(0, 255).filter(lambda c: c != 1), min_size=n, max_size=n, unique=True)
    )
    inputs = draw(st.lists(st.integers(0, 65535), min_size=n, max_size=40, unique=True))
    owner = list(range(n)) + draw(
        st.lists(st.integers(0, n - 1), min_size=len(inputs) - n, max_size=len(inputs) - n)
    )
    name = draw(st.text(min_size=1, max_size=20).filter(str.strip))
    return ClassMap(name, tuple(names), tuple(codes), dict(zip(inputs, owner, strict=True)))


@settings(max_examples=40, deadline=None)
@given(_maps())
def test_json_round_trip_of_random_maps(m):
    back = ClassMap.from_dict(json.loads(json.dumps(m.to_dict())))
    assert back == m
    keys = np.array(list(m.mapping), dtype=np.int64)
    assert m.index_of(keys).tolist() == list(m.mapping.values())
    unmapped = np.setdiff1d(np.arange(0, 65536, 97), keys)
    assert (m.index_of(unmapped) == -1).all()


@settings(max_examples=25, deadline=None)
@given(_maps())
def test_toml_round_trip_of_random_maps(tmp_path_factory, m):
    path = tmp_path_factory.mktemp("maps") / "m.toml"
    path.write_text(m.to_toml(), encoding="utf-8")
    assert load_class_map(path) == m


# ------------------------------------------------------------------ TOML files

GOOD = """\
name = "two"

[[class]]
name = "plants"
code = 5
inputs = [1300, 1306]

[[class]]
name = "ground"
code = 2
inputs = [1200]
"""


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "map.toml"
    p.write_text(text, encoding="utf-8")
    return p


def test_toml_file(tmp_path):
    m = load_class_map(_write(tmp_path, GOOD))
    assert m == ClassMap("two", ("plants", "ground"), (5, 2), {1300: 0, 1306: 0, 1200: 1})
    assert load_class_map(str(tmp_path / "map.toml")) == m  # str paths work too
    assert load_class_map(_write(tmp_path, OAKLAND5.to_toml())) == OAKLAND5


def test_builtin_names_win_over_files(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    Path("thesis").write_text(GOOD, encoding="utf-8")
    assert load_class_map("thesis") is THESIS
    assert load_class_map(Path("thesis")).name == "two"


def _cls(name="c", code="7", inputs="[3]", extra=""):
    return f"[[class]]\nname = {name}\ncode = {code}\ninputs = {inputs}\n{extra}\n"


TOML_ERRORS = {
    # message fragment: file text
    "unknown key\\(s\\) \\['colour'\\]; valid top-level keys": 'name = "x"\ncolour = 1\n'
    + _cls('"c"'),
    "name = None must be a non-empty string": _cls('"c"'),
    "name = 5 must be a non-empty string": "name = 5\n" + _cls('"c"'),
    "needs one or more \\[\\[class\\]\\] tables": 'name = "x"\n',
    "got class = 3": 'name = "x"\nclass = 3\n',
    "#1: unknown key\\(s\\) \\['colour'\\]; valid keys: \\['name', 'code', 'inputs'\\]": 'name = "x"\n'
    + _cls('"c"', extra='colour = "red"'),
    "#1: missing key\\(s\\) \\['code'\\]": 'name = "x"\n[[class]]\nname = "c"\ninputs = [3]\n',
    "#1: name = '' must be a non-empty string": 'name = "x"\n' + _cls('""'),
    "#2 \\('c'\\): name = 'c' repeats \\[\\[class\\]\\] #1": 'name = "x"\n'
    + _cls('"c"')
    + _cls('"c"', code="8", inputs="[4]"),
    "\\('c'\\): code = '7' must be an integer LAS code in 0..255": 'name = "x"\n'
    + _cls('"c"', code='"7"'),
    "code = 7.0 must be an integer": 'name = "x"\n' + _cls('"c"', code="7.0"),
    "code = true must be an integer|code = True must be an integer": 'name = "x"\n'
    + _cls('"c"', code="true"),
    "code = 300 is out of range; valid: 0..255": 'name = "x"\n' + _cls('"c"', code="300"),
    "code = -1 is out of range": 'name = "x"\n' + _cls('"c"', code="-1"),
    "code = 1 is reserved": 'name = "x"\n' + _cls('"c"', code="1"),
    "#2 \\('d'\\): code = 7 is already the code of class 'c'": 'name = "x"\n'
    + _cls('"c"')
    + _cls('"d"', inputs="[4]"),
    "inputs = 3 must be a list of integer codes": 'name = "x"\n' + _cls('"c"', inputs="3"),
    "inputs = \\[\\] is empty": 'name = "x"\n' + _cls('"c"', inputs="[]"),
    "inputs contains 'a'; input codes must be integers in 0..65535": 'name = "x"\n'
    + _cls('"c"', inputs='[3, "a"]'),
    "inputs contains 2.5": 'name = "x"\n' + _cls('"c"', inputs="[2.5]"),
    "inputs contains 70000, out of range; valid: 0..65535": 'name = "x"\n'
    + _cls('"c"', inputs="[70000]"),
    "inputs contains -4, out of range": 'name = "x"\n' + _cls('"c"', inputs="[-4]"),
    "#2 \\('d'\\): input code 3 is already mapped to class 'c'": 'name = "x"\n'
    + _cls('"c"')
    + _cls('"d"', code="8", inputs="[4, 3]"),
    "input code 3 is already mapped to this class": 'name = "x"\n' + _cls('"c"', inputs="[3, 3]"),
    "is not valid TOML": 'name = "x\n',
}


@pytest.mark.parametrize("fragment", list(TOML_ERRORS))
def test_toml_errors_name_the_file_key_and_value(tmp_path, fragment):
    p = _write(tmp_path, TOML_ERRORS[fragment])
    with pytest.raises(ConfigError, match=fragment) as exc:
        load_class_map(p)
    assert str(p) in str(exc.value)


def test_unknown_spec(tmp_path):
    with pytest.raises(
        ConfigError, match="'oakland' is neither a built-in \\(thesis, oakland5\\)"
    ):
        load_class_map("oakland")
    with pytest.raises(ConfigError, match="nor an existing TOML file"):
        load_class_map(tmp_path / "missing.toml")
    (tmp_path / "bin.toml").write_bytes(b"\xff\xfe name")
    with pytest.raises(ConfigError, match="bin.toml is not valid TOML"):
        load_class_map(tmp_path / "bin.toml")
