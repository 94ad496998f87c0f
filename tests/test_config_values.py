"""pcdet_ev.config.values (the typed reads every module checks its config values with) and
pcdet_ev.config.keys (the typed declarations: Key rendering, defaults read from them)."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from pcdet_ev.config import ConfigError, values
from pcdet_ev.config.keys import (
    MODE_KEYS,
    OPTIONAL,
    REQUIRED,
    Key,
    MapOf,
    Section,
    StepList,
    defaults,
    describe_keys,
    markdown_table,
    mode_section,
    read,
    render_value,
    required_keys,
)

NAN, INF = float("nan"), float("inf")

# --------------------------------------------------------------------------- predicates


@pytest.mark.parametrize("value", [0, 1, -3, np.int64(2), np.int8(-1), 2**70])
def test_is_int_takes_python_and_numpy_ints(value):
    assert values.is_int(value)


@pytest.mark.parametrize("value", [True, False, np.bool_(True), 1.0, 2.5, "1", None, [1], NAN])
def test_is_int_refuses_bools_floats_and_the_rest(value):
    assert not values.is_int(value)


def test_is_int_numpy_false_takes_python_ints_only():
    assert values.is_int(3, numpy=False)
    assert not values.is_int(np.int64(3), numpy=False)


@pytest.mark.parametrize(
    "value, numpy, ok",
    [(4.0, False, True), (np.float64(4.0), False, True), (4.5, False, False), (INF, True, False)]
    + [(NAN, True, False), (np.float32(2.0), True, True), (np.float32(2.0), False, False)]
    + [(True, True, False)],
)
def test_is_int_whole_float(value, numpy, ok):
    assert values.is_int(value, numpy=numpy, whole_float=True) is ok


@pytest.mark.parametrize(
    "value, numpy, ok",
    [(1, True, True), (0.5, True, True), (np.float32(0.5), True, True), (np.int64(1), True, True)]
    + [(np.float32(0.5), False, False), (np.int64(1), False, False)]
    + [(np.float64(0.5), False, True), (NAN, True, True), (INF, False, True)]
    + [(True, True, False), (False, False, False), ("1", True, False), (None, True, False)],
)
def test_is_number(value, numpy, ok):
    assert values.is_number(value, numpy=numpy) is ok


def test_in_range_bounds_and_nan():
    assert values.in_range(0.0, 0, 1) and values.in_range(1.0, 0, 1)
    assert not values.in_range(0.0, 0, 1, low_open=True)
    assert not values.in_range(1.0, 0, 1, high_open=True)
    assert values.in_range(NAN) and values.in_range(INF)  # no bound: anything
    assert not values.in_range(NAN, low=0) and not values.in_range(NAN, high=1)
    assert values.in_range(INF, low=0) and not values.in_range(INF, high=1e9)


def test_sequences():
    assert values.is_sequence([1]) and values.is_sequence((1,)) and values.is_sequence(range(2))
    assert not values.is_sequence("ab") and not values.is_sequence(b"ab")
    assert not values.is_sequence(range(2), lists_only=True)
    assert values.is_list((1,)) and not values.is_list({1})


# --------------------------------------------------------------------------- reads


def test_flag():
    assert values.flag(True, "A.B") is True and values.flag(False, "A.B") is False
    for bad in (1, 0, "true", None, np.bool_(True)):
        with pytest.raises(ConfigError, match=r"^A\.B: expected true or false, got "):
            values.flag(bad, "A.B")


def test_integer_bounds_numpy_and_conversion():
    assert values.integer(np.int64(3), "K", low=1) == 3
    assert type(values.integer(np.int64(3), "K")) is int
    assert values.integer(4.0, "K", numpy=False, whole_float=True) == 4
    with pytest.raises(ConfigError, match=r"^K: expected an int >= 1, got 0$"):
        values.integer(0, "K", low=1)
    with pytest.raises(ConfigError, match=r"^K: expected an int in \[1, 3\], got 4$"):
        values.integer(4, "K", low=1, high=3)
    with pytest.raises(ConfigError, match=r"^K: expected an int, got True$"):
        values.integer(True, "K")
    with pytest.raises(ConfigError, match="got np|got 3"):
        values.integer(np.int64(3), "K", numpy=False)
    with pytest.raises(ConfigError, match=r"^K: expected a positive count, got -1$"):
        values.integer(-1, "K", low=0, expected="a positive count")


def test_number_bounds_and_messages():
    assert values.number(1, "X") == 1.0 and type(values.number(1, "X")) is float
    assert values.number(np.float32(0.5), "X", low=0, high=1) == 0.5
    # no config number is NaN or infinite, bound or no bound (issue 30: LR 1e999)
    for bad in (NAN, INF, -INF):
        with pytest.raises(ConfigError, match="X: expected a number"):
            values.number(bad, "X")
    cases = [
        (dict(low=0, low_open=True), 0, "a number > 0"),
        (dict(low=0), -1, "a number >= 0"),
        (dict(high=1, high_open=True), 1, "a number < 1"),
        (dict(low=0, high=1, high_open=True), 1.0, r"a number in \[0, 1\)"),
        (dict(low=0, high=1, low_open=True, high_open=True), 0.0, r"a number in \(0, 1\)"),
        (dict(low=1e-9), 0.0, "a number >= 1e-09"),
        (dict(low=0), NAN, "a number >= 0"),
        (dict(), True, "a number"),
        (dict(numpy=False), np.float32(0.5), "a number"),
    ]
    for kwargs, value, expected in cases:
        with pytest.raises(ConfigError, match=rf"^X: expected {expected}, got "):
            values.number(value, "X", **kwargs)


def test_a_yaml_string_number_gets_a_hint():
    hint = r"got '1e-7'; YAML reads 1e-7 as a string, write 1\.0e-7$"
    with pytest.raises(ConfigError, match=hint):
        values.number("1e-7", "LR", low=0)
    with pytest.raises(ConfigError, match=r"got '2E3'; YAML reads 2E3 as a string, write 2\.0e3$"):
        values.integer("2E3", "N")
    with pytest.raises(ConfigError, match=r"got 'x'$"):  # no hint for a plain string
        values.number("x", "LR")


def test_int_list():
    assert values.int_list([1, np.int64(2)], "L") == [1, 2]
    assert values.int_list((1.0, 2), "L", whole_float=True, numpy=False) == [1, 2]
    assert values.int_list([], "L") == []
    with pytest.raises(ConfigError, match=r"^L: expected a non-empty list of ints >= 1, got \[\]$"):
        values.int_list([], "L", min_length=1, low=1)
    with pytest.raises(ConfigError, match=r"^L: expected 2 ints >= 8, got \[8\]$"):
        values.int_list([8], "L", length=2, low=8)
    with pytest.raises(ConfigError, match=r"^L: expected a list of ints, got \[True, 1\]$"):
        values.int_list([True, 1], "L")
    with pytest.raises(ConfigError, match=r"got '12'$"):
        values.int_list("12", "L")  # a string is not a list of digits
    with pytest.raises(ConfigError):
        values.int_list(range(1, 3), "L", lists_only=True)
    assert values.int_list(range(1, 3), "L") == [1, 2]


def test_number_list():
    assert values.number_list([1, 0.5, np.float32(0.25)], "L") == [1.0, 0.5, 0.25]
    with pytest.raises(ConfigError, match=r"^L: expected 6 numbers, got \[1, 2\]$"):
        values.number_list([1, 2], "L", length=6)
    with pytest.raises(ConfigError, match=r"^L: expected a list of numbers > 0, got \[0\]$"):
        values.number_list([0], "L", low=0, low_open=True)
    with pytest.raises(ConfigError, match=r"2 numbers in \[0, 1\)"):
        values.number_list([0.9, 1.0], "L", length=2, low=0, high=1, high_open=True)
    with pytest.raises(ConfigError):
        values.number_list([np.float32(0.5)], "L", numpy=False)
    for bad in (NAN, INF):  # no config number is NaN or infinite, bound or no bound
        with pytest.raises(ConfigError, match="L: expected a list of numbers"):
            values.number_list([1.0, bad], "L")
    with pytest.raises(ConfigError):
        values.number_list([NAN], "L", low=0)


def test_mapping_and_check_keys():
    assert values.mapping({"A": 1}, "S") == {"A": 1}
    with pytest.raises(ConfigError, match=r"^S: expected a mapping, got list$"):
        values.mapping([1], "S")
    allowed = {"A": 1, "B": 2}
    values.check_keys({"A": 1, "NAME": "x"}, allowed, "S", also=("NAME",))
    with pytest.raises(ConfigError, match=r"^S: unknown key 'C' \(allowed: A, B\)$"):
        values.check_keys({"C": 1}, allowed, "S")
    with pytest.raises(ConfigError, match=r"^S: unknown key 'C' for Head \(allowed: A, B\)$"):
        values.check_keys({"C": 1}, allowed, "S", owner="Head")
    with pytest.raises(ConfigError, match=r"^S: unknown key 'C' \(allowed: none\)$"):
        values.check_keys({"C": 1}, {}, "S")
    with pytest.raises(ConfigError, match=r"^S\.U: not supported by Head: why$"):
        values.check_keys({"U": 1}, allowed, "S", owner="Head", unsupported={"U": "why"})
    with pytest.raises(ConfigError, match=r"^S: missing required key\(s\) A, B$"):
        values.check_keys({}, allowed, "S", required=("A", "B"))


# --------------------------------------------------------------------------- keys


def test_key_renders_the_one_line_description():
    assert str(Key("int", 5, "time bins of the event voxel grid")) == (
        "int, default 5: time bins of the event voxel grid"
    )
    assert str(Key("int >= 1", REQUIRED, "channels")) == "int >= 1, required: channels"
    assert str(Key("bool", OPTIONAL, "read by the tool")) == "bool: read by the tool"
    assert str(Key("float", OPTIONAL, "x", "the x_conv4 width")) == (
        "float, default the x_conv4 width: x"
    )
    annotated = Key("float >= 0", 0.0, "hist", "the paper")
    assert str(annotated) == "float >= 0, default 0.0 (the paper): hist"
    assert str(Key("bool", False)) == "bool, default false"
    assert Key("int", 5, "x").describe() == str(Key("int", 5, "x"))


@pytest.mark.parametrize(
    "value, text",
    [
        (True, "true"),
        (None, "null"),
        (1e-5, "1e-5"),
        (1e-09, "1e-9"),
        (0.1, "0.1"),
        (100000, "100000"),
        ("raw", "raw"),
        ("", "''"),
        ("{seq}/events.h5", "'{seq}/events.h5'"),
        ("true", "'true'"),
        ([1, [2.5, None]], "[1, [2.5, null]]"),
        ((0.9, 0.99), "[0.9, 0.99]"),
        ({"train": "train", "test": "val"}, "{train: train, test: val}"),
    ],
)
def test_render_value(value, text):
    assert render_value(value) == text


def test_read_takes_the_declared_default_once():
    declared = {
        "N": Key("int", 5, "n"),
        "L": Key("list of int", [1, 2], "l"),
        "R": Key("int", REQUIRED, "r"),
        "O": Key("int", OPTIONAL, "o", "derived"),
        "S": Section(Key("mapping", {}, "s"), {"X": Key("int", 1, "x")}),
        "P": "a plain string entry (no typed default)",
    }
    assert read({"N": 3}, declared, "N") == 3
    assert read({}, declared, "N") == 5 and read(None, declared, "N") == 5
    assert read({"N": None}, declared, "N") is None  # present wins, even null
    first = read({}, declared, "L")
    first.append(3)  # a copy: the declaration is not changed
    assert read({}, declared, "L") == [1, 2]
    assert read({}, declared, "R") is None and read({}, declared, "O") is None
    assert read({}, declared, "O", default=7) == 7 and read({"O": 1}, declared, "O", default=7) == 1
    assert read({}, declared, "S") == {} and read({}, declared, "P") is None
    with pytest.raises(TypeError, match="declares its default"):
        read({}, declared, "N", default=6)  # two defaults for one key
    with pytest.raises(KeyError, match="not a declared key"):
        read({}, declared, "Q")
    assert defaults(declared) == {"N": 5, "L": [1, 2], "S": {}}
    assert required_keys(declared) == ["R"]


def test_markers_survive_copies():
    key = Key("int", REQUIRED, "x")
    assert copy.deepcopy(key).default is REQUIRED and copy.copy(OPTIONAL) is OPTIONAL


def test_describe_and_markdown_render_nested_tables():
    declared = {
        "A": Key("int", 1, "a | b"),
        "SEC": Section(Key("mapping", {}, "sec"), {"X": Key("float", 0.5, "x")}),
        "MODE": mode_section(Key("int or {train, test}", REQUIRED, "m")),
        "MAP": MapOf(Key("mapping name -> layer", {}, "layers"), {"W": Key("int", 2, "w")}),
        "STEPS": StepList(
            Key("list", [], "steps"), {"s1": {"K": Key("bool", True, "k")}, "s2": {}}
        ),
        "PLAIN": "str: old prose",
    }
    lines = describe_keys(declared)
    assert "  A: int, default 1: a | b" in lines
    assert "    X: float, default 0.5: x" in lines
    assert "      W: int, default 2: w" in lines and "    <name>:" in lines
    assert "    - NAME: s1" in lines and "        K: bool, default true: k" in lines
    assert "        (no keys besides NAME)" in lines and "  PLAIN: str: old prose" in lines
    assert not any("train: the value" in line for line in lines)  # MODE_KEYS not expanded
    table = markdown_table(declared, unsupported={"U": "not | here"})
    rows = table.splitlines()
    assert rows[0] == "| key | type | default | meaning |"
    assert "| `A` | int | `1` | a \\| b |" in rows
    assert "| `SEC.X` | float | `0.5` | x |" in rows
    assert "| `MAP.<name>.W` | int | `2` | w |" in rows
    assert "| `STEPS[s1].K` | bool | `true` | k |" in rows
    assert "| `MODE` | int or {train, test} | required | m |" in rows
    assert "| `PLAIN` |  |  | str: old prose |" in rows
    assert rows[-1] == "| `U` | | | not supported: not \\| here |"
    assert MODE_KEYS["train"]
