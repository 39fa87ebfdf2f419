"""trajcert.config: typed keys, key-by-key merge, validation naming the dotted key, TOML round trip."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

from trajcert.config import (
    Bool,
    ConfigError,
    Float,
    FreeTable,
    Int,
    List,
    OneOf,
    Str,
    Table,
    TableList,
    builtin_names,
    diff,
    dump_toml,
    load,
    merge,
    nest,
    read_toml,
    validate,
)

SCHEMA = Table(
    fields={
        "seed": Int(0, lo=0),
        "name": Str("run"),
        "data": Table(
            fields={
                "kind": Str("synthetic", choices=("synthetic", "lgap")),
                "count": Int(10, lo=1),
                "flag": Bool(True),
                "order": OneOf(2, values=(1, 2, "unicycle")),
            }
        ),
        "attack": Table(
            fields={
                "radius": Float(0.5, lo=0.0),
                "sigmas": List([0.25, 0.5], item=Float(lo=0.0, lo_open=True)),
                "radii": List([0.0, 1.0], item=Float(lo=0.0), increasing=True),
                "options": FreeTable(),
                "nested": Table(fields={"depth": Int(1, lo=0)}),
            }
        ),
        "gate": TableList(
            item=Table(fields={"metric": Str(), "max": Float(), "min": Float()}),
            default=[{"metric": "a", "max": 1.0}],
        ),
    }
)


def test_defaults_and_merge_key_by_key() -> None:
    cfg = load(SCHEMA, {"data": {"count": 3}, "attack": {"nested": {"depth": 4}}}, command="x")
    assert cfg["data"] == {"kind": "synthetic", "count": 3, "flag": True, "order": 2}
    assert cfg["attack"]["nested"] == {"depth": 4} and cfg["attack"]["radius"] == 0.5
    assert cfg["gate"] == [{"metric": "a", "max": 1.0}]
    # lists, free tables and arrays of tables replace the default as a whole
    cfg = load(
        SCHEMA,
        {"attack": {"sigmas": [1.0], "options": {"lr": 2}}, "gate": [{"metric": "b", "min": 0}]},
        command="x",
    )
    assert cfg["attack"]["sigmas"] == [1.0] and cfg["attack"]["options"] == {"lr": 2}
    assert cfg["gate"] == [{"metric": "b", "min": 0.0}]
    # dotted overrides apply last
    cfg = load(SCHEMA, {"data": {"count": 3}}, command="x", overrides={"data.count": 7, "seed": 2})
    assert cfg["data"]["count"] == 7 and cfg["seed"] == 2
    assert nest({"a.b.c": 1, "d": 2}) == {"a": {"b": {"c": 1}}, "d": 2}
    # integers are accepted for floats and converted
    assert isinstance(load(SCHEMA, {"attack": {"radius": 1}}, command="x")["attack"]["radius"], float)


BAD = {
    "unknown config key 'data.cont'; expected one of ['count', 'flag', 'kind', 'order']": {
        "data": {"cont": 1}
    },
    "unknown config key 'seeed'": {"seeed": 1},
    "unknown config key 'attack.nested.deep'": {"attack": {"nested": {"deep": 1}}},
    "config key 'data': expected a table": {"data": 3},
    "config key 'seed': expected an integer >= 0, got -1": {"seed": -1},
    "config key 'data.count': expected an integer >= 1, got 2.5": {"data": {"count": 2.5}},
    "config key 'data.count': expected an integer >= 1, got 2.0": {"data": {"count": 2.0}},
    "config key 'data.count': expected an integer >= 1, got True": {"data": {"count": True}},
    "config key 'data.kind': expected one of ['synthetic', 'lgap']": {"data": {"kind": "eth"}},
    "config key 'data.flag': expected true or false, got 'no'": {"data": {"flag": "no"}},
    "config key 'data.order': expected one of 1, 2, 'unicycle', got 3": {"data": {"order": 3}},
    "config key 'data.order'": {"data": {"order": True}},
    "config key 'attack.radius': expected a finite number >= 0, got inf": {"attack": {"radius": math.inf}},
    "config key 'attack.radius': expected a finite number >= 0, got nan": {"attack": {"radius": math.nan}},
    "config key 'attack.sigmas[1]': expected a finite number > 0, got inf": {
        "attack": {"sigmas": [1, math.inf]}
    },
    "config key 'attack.sigmas[0]': expected a finite number > 0, got 0": {"attack": {"sigmas": [0]}},
    "config key 'attack.sigmas': expected a list": {"attack": {"sigmas": []}},
    "config key 'attack.sigmas': expected distinct values": {"attack": {"sigmas": [0.5, 0.5]}},
    "config key 'attack.radii': expected strictly increasing values": {"attack": {"radii": [1.0, 0.0]}},
    "config key 'attack.options': expected a table": {"attack": {"options": 3}},
    "config key 'gate': expected an array of 1 or more tables": {"gate": []},
    "config key 'gate[0].max': expected a finite number, got nan": {
        "gate": [{"metric": "a", "max": math.nan}]
    },
    "unknown config key 'gate[1].maxx'": {"gate": [{"metric": "a"}, {"maxx": 1}]},
}


@pytest.mark.parametrize("message", list(BAD))
def test_errors_name_the_dotted_key(message: str) -> None:
    with pytest.raises(ConfigError, match=re.escape(message)):
        load(SCHEMA, BAD[message], command="x")


def test_config_error_is_a_value_error_and_merge_does_not_validate() -> None:
    assert issubclass(ConfigError, ValueError)
    raw = merge(SCHEMA, {}, {"seed": -5})
    assert raw == {"seed": -5}
    with pytest.raises(ConfigError, match="'seed'"):
        validate(SCHEMA, raw)


def test_toml_round_trip(tmp_path: Path) -> None:
    cfg = load(
        SCHEMA,
        {
            "name": 'quo"te\\s',
            "attack": {"options": {"a b": 1, "lr": 0.1}},
            "gate": [{"metric": "a", "max": 1.0}, {"metric": "b", "min": -2}],
        },
        command="x",
    )
    text = dump_toml(cfg, comment="written by a test")
    assert text.startswith("# written by a test\n")
    path = tmp_path / "c.toml"
    path.write_text(text)
    assert load(SCHEMA, path, command="x") == cfg
    assert read_toml(path, "x")["gate"][1] == {"metric": "b", "min": -2.0}
    with pytest.raises(ConfigError, match="NaN"):
        dump_toml({"a": {"b": math.nan}})


def test_files_and_builtin_names(tmp_path: Path) -> None:
    assert {"paper-lgap", "smoke"} <= set(builtin_names("experiment"))
    assert "default" in builtin_names("audit") and "lgap-certified" in builtin_names("study")
    with pytest.raises(ConfigError, match="unknown config 'nope'"):
        read_toml("nope", "experiment")
    with pytest.raises(ConfigError, match="not found"):
        read_toml(tmp_path / "missing.toml", "experiment")
    bad = tmp_path / "bad.toml"
    bad.write_text("a = [1,\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        read_toml(bad, "experiment")


def test_diff_names_the_differing_keys() -> None:
    a = load(SCHEMA, None, command="x")
    b = load(SCHEMA, {"data": {"count": 4}, "attack": {"nested": {"depth": 0}}}, command="x")
    assert diff(a, b) == ["attack.nested.depth: 1 -> 0", "data.count: 10 -> 4"]
    assert diff(a, a) == []
