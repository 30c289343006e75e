"""Messages: round trip, strict rejection, generated schemas (and their drift), key space."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest

from roadtwin import keys, schemas_gen
from roadtwin import messages as m
from roadtwin.errors import InputError

REPO = Path(__file__).resolve().parents[1]
SCHEMA_DIR = REPO / "schemas"
T0_NS = m.EXAMPLE_T_NS  # beyond 2**53: must survive JSON exactly
SAMPLES = m.examples()


def load_schema(msg_type: type[m.Message]) -> dict[str, Any]:
    return json.loads((SCHEMA_DIR / schemas_gen.schema_filename(msg_type)).read_text())


def schema_errors(msg_type: type[m.Message], data: Any) -> list[str]:
    validator = jsonschema.Draft202012Validator(load_schema(msg_type))
    return [e.message for e in validator.iter_errors(data)]


# ---------------------------------------------------------------------------- registry


def test_registry_holds_every_message_once_with_its_key_kind():
    assert set(SAMPLES) == set(m.ALL_TYPES)
    assert len(m.REGISTRY) == 7
    for name, cls in m.REGISTRY.items():
        assert cls.SCHEMA_NAME == name and name == f"roadtwin.{cls.__name__}"
        assert isinstance(cls.SCHEMA_VERSION, int) and cls.SCHEMA_VERSION >= 1
        assert keys.type_for_kind(keys.kind_for_type(cls)) is cls
    assert m.message_type("roadtwin.TagFix") is m.TagFix
    with pytest.raises(InputError, match="unknown message schema"):
        m.message_type("roadtwin.Nope")


def test_fields_are_keyword_only_and_frozen():
    fix = SAMPLES[m.TagFix]
    with pytest.raises(TypeError):
        m.TagFix("lab", "E")  # type: ignore[misc]
    with pytest.raises(AttributeError):
        fix.x_m = 3.0  # type: ignore[misc]


# ---------------------------------------------------------------------------- round trip


@pytest.mark.parametrize("msg_type", m.ALL_TYPES, ids=lambda t: t.__name__)
def test_round_trip_is_exact(msg_type):
    msg = SAMPLES[msg_type]
    payload = msg.to_json()
    assert isinstance(payload, bytes)
    back = msg_type.from_json(payload)
    assert back == msg
    assert back.to_json() == payload
    assert json.loads(payload)["t_ns"] == T0_NS  # integer nanoseconds, no float rounding
    assert m.decode(msg_type.SCHEMA_NAME, payload) == msg


@pytest.mark.parametrize("msg_type", m.ALL_TYPES, ids=lambda t: t.__name__)
def test_sample_validates_against_committed_schema(msg_type):
    assert schema_errors(msg_type, json.loads(SAMPLES[msg_type].to_json())) == []


def test_union_values_keep_their_json_type():
    sample = m.PlcSample.from_json(SAMPLES[m.PlcSample].to_json())
    assert [type(v) for v in sample.values.values()] == [float, int, bool, str]
    for value in (True, 3, 2.5):
        cmd = m.MachineCommand.from_dict({**SAMPLES[m.MachineCommand].to_dict(), "value": value})
        assert type(cmd.value) is type(value)


def test_numpy_values_are_normalised_to_plain_python():
    cov = np.array([[1e-4, 2e-6, 0.0], [2e-6, 3e-4, 0.0], [0.0, 0.0, 9e-4]])
    fix = m.TagFix(
        site="lab",
        tag="E",
        seq=np.int64(7),
        t_ns=np.int64(T0_NS),
        x_m=np.float64(1.5),
        y_m=np.float32(2.5),
        z_m=1,
        cov_m2=cov[np.triu_indices(3)],
        solver="chan",
        filter="none",
        n_anchors=np.int32(4),
        residual_m=np.float64(0.0),
    )
    assert type(fix.seq) is int and type(fix.x_m) is float and type(fix.z_m) is float
    assert fix.cov_m2 == [1e-4, 2e-6, 0.0, 3e-4, 0.0, 9e-4]
    assert fix.flags == []
    assert m.TagFix.from_json(fix.to_json()) == fix


# ---------------------------------------------------------------------------- rejection


def _payload(msg_type: type[m.Message], **changes: Any) -> bytes:
    data = SAMPLES[msg_type].to_dict()
    data.update(changes)
    return json.dumps(data).encode()


BAD_TAGFIX = {
    "missing field": (lambda d: d.pop("x_m"), "missing field"),
    "extra field": (lambda d: d.update(speed_mps=1.0), "unknown field"),
    "string for number": (lambda d: d.update(x_m="1.0"), "TagFix.x_m"),
    "bool for number": (lambda d: d.update(x_m=True), "TagFix.x_m"),
    "float for integer": (lambda d: d.update(seq=41.0), "TagFix.seq"),
    "null": (lambda d: d.update(solver=None), "TagFix.solver"),
    "negative t_ns": (lambda d: d.update(t_ns=-1), "TagFix.t_ns"),
    "short covariance": (lambda d: d.update(cov_m2=[1.0] * 5), "TagFix.cov_m2"),
    "negative variance": (lambda d: d.update(cov_m2=[1, 0, 0, -1, 0, 1]), r"cov_m2\[3\]"),
    "id with slash": (lambda d: d.update(tag="E/1"), "TagFix.tag"),
    "id with wildcard": (lambda d: d.update(site="*"), "TagFix.site"),
    "empty id": (lambda d: d.update(tag=""), "TagFix.tag"),
    "flag not a string": (lambda d: d.update(flags=[1]), r"TagFix.flags\[0\]"),
    "negative residual": (lambda d: d.update(residual_m=-0.1), "TagFix.residual_m"),
}


@pytest.mark.parametrize("case", list(BAD_TAGFIX), ids=str)
def test_bad_fields_are_rejected_by_class_and_schema(case):
    mutate, where = BAD_TAGFIX[case]
    data = SAMPLES[m.TagFix].to_dict()
    mutate(data)
    with pytest.raises(InputError, match=where):
        m.TagFix.from_json(json.dumps(data).encode())
    if case == "negative variance":  # a cross-field rule the schema does not express
        return
    if case == "float for integer":  # draft 2020-12 "integer" admits 41.0; we are stricter
        assert schema_errors(m.TagFix, data) == []
        return
    assert schema_errors(m.TagFix, data), f"schema accepted {case}"


@pytest.mark.parametrize(
    "payload, problem",
    [
        (b"", "not valid JSON"),
        (b"{", "not valid JSON"),
        (b"[1, 2]", "expected a JSON object"),
        (b"\xff\xfe", "not UTF-8"),
        (_payload(m.TagFix).replace(b'"x_m": 1.25', b'"x_m": NaN'), "finite"),
        (_payload(m.TagFix).replace(b'"x_m": 1.25', b'"x_m": -Infinity'), "finite"),
        (_payload(m.TagFix).replace(b'"x_m": 1.25', b'"x_m": 1e999'), "finite"),
        (_payload(m.TagFix)[:-1] + b', "x_m": 3.0}', "duplicate field"),
    ],
    ids=["empty", "truncated", "array", "not-utf8", "nan", "-inf", "overflow", "duplicate"],
)
def test_malformed_payloads_are_input_errors(payload, problem):
    with pytest.raises(InputError, match=problem):
        m.TagFix.from_json(payload)


def _wrong_value(value: Any) -> Any:
    """A JSON value of another type than ``value`` (for the type-mismatch sweep)."""
    if isinstance(value, str):
        return 5
    if isinstance(value, (list, dict)):
        return "x"
    return "5"


@pytest.mark.parametrize("msg_type", m.ALL_TYPES, ids=lambda t: t.__name__)
def test_every_field_rejects_a_wrong_type_and_its_absence(msg_type):
    base = SAMPLES[msg_type].to_dict()
    for name, value in base.items():
        wrong = {**base, name: _wrong_value(value)}
        if msg_type is m.MachineCommand and name == "value":
            wrong[name] = "5"  # a command value is never a string
        with pytest.raises(InputError, match=rf"{msg_type.SCHEMA_NAME}\.{name}"):
            msg_type.from_dict(wrong)
        assert schema_errors(msg_type, wrong), f"schema accepted wrong {name}"
        missing = {k: v for k, v in base.items() if k != name}
        with pytest.raises(InputError, match=f"missing field.*{name}"):
            msg_type.from_dict(missing)
        assert schema_errors(msg_type, missing)
    extra = {**base, "extra_field": 1}
    with pytest.raises(InputError, match="unknown field"):
        msg_type.from_dict(extra)
    assert schema_errors(msg_type, extra)


def test_literal_fields_reject_unknown_values():
    with pytest.raises(InputError, match=r"MachinePose\.quality.*ok, degraded, bad"):
        m.MachinePose.from_json(_payload(m.MachinePose, quality="great"))
    with pytest.raises(InputError, match=r"CommandResult\.status"):
        m.CommandResult.from_json(_payload(m.CommandResult, status="done"))
    with pytest.raises(InputError, match=r"Health\.status"):
        m.Health.from_json(_payload(m.Health, status="dead"))
    assert schema_errors(m.Health, json.loads(_payload(m.Health, status="dead")))


def test_plc_values_and_counters_are_checked_element_by_element():
    with pytest.raises(InputError, match=r"PlcSample.values.bad"):
        m.PlcSample.from_json(_payload(m.PlcSample, values={"ok": 1, "bad": [1]}))
    with pytest.raises(InputError, match=r"Health.counters.n"):
        m.Health.from_json(_payload(m.Health, counters={"n": 1.5}))
    with pytest.raises(InputError, match=r"Health.counters"):
        m.Health.from_json(_payload(m.Health, counters={"": 1}))


def test_tdoa_frame_cross_field_rules():
    good = SAMPLES[m.TdoaFrame].to_dict()
    with pytest.raises(InputError, match=r"TdoaFrame\.tdoa_m.*2 values for 3 anchors"):
        m.TdoaFrame.from_dict({**good, "tdoa_m": [0.1, 0.2]})
    with pytest.raises(InputError, match="reference anchor A"):
        m.TdoaFrame.from_dict({**good, "anchor_b": ["A", "C", "D"]})
    with pytest.raises(InputError, match="twice"):
        m.TdoaFrame.from_dict({**good, "anchor_b": ["B", "B", "D"]})
    with pytest.raises(InputError, match="rx_count"):
        m.TdoaFrame.from_dict({**good, "rx_count": 3})
    with pytest.raises(InputError, match="at least 1"):
        m.TdoaFrame.from_dict({**good, "anchor_b": [], "tdoa_m": []})
    one_pair = m.TdoaFrame.from_dict({**good, "anchor_b": ["C"], "tdoa_m": [0.5]})
    assert one_pair.anchor_b == ["C"] and math.isclose(one_pair.tdoa_m[0], 0.5)


# ---------------------------------------------------------------------------- schemas


def test_committed_schemas_match_the_dataclasses():
    generated = schemas_gen.generate()
    on_disk = {p.name for p in SCHEMA_DIR.glob("*.schema.json")}
    assert on_disk == set(generated), "schemas/ has stale or missing files"
    for name, text in generated.items():
        assert (SCHEMA_DIR / name).read_text() == text, (
            f"schemas/{name} drifted: run python -m roadtwin.schemas_gen"
        )
    assert schemas_gen.drift(SCHEMA_DIR) == []


@pytest.mark.parametrize("msg_type", m.ALL_TYPES, ids=lambda t: t.__name__)
def test_schema_shape(msg_type):
    schema = schemas_gen.schema_for(msg_type)
    jsonschema.Draft202012Validator.check_schema(schema)
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    assert schema["$id"] == f"urn:roadtwin:schema:{msg_type.SCHEMA_NAME}:v{msg_type.SCHEMA_VERSION}"
    assert schema["additionalProperties"] is False
    assert schema["required"] == [f.name for f in m.message_fields(msg_type)]
    assert schema["properties"]["t_ns"]["type"] == "integer"
    for name, prop in schema["properties"].items():
        unit = schemas_gen.unit_of(name)
        if unit is not None:
            assert prop["x-unit"] == unit[0] and unit[1] in prop["description"]


def test_units_come_from_field_names():
    props = schemas_gen.schema_for(m.TagFix)["properties"]
    assert props["x_m"]["x-unit"] == "m"
    assert props["cov_m2"]["x-unit"] == "m^2"
    assert props["t_ns"]["x-unit"] == "ns"
    assert schemas_gen.schema_for(m.MachinePose)["properties"]["heading_deg"]["x-unit"] == "deg"
    assert schemas_gen.schema_for(m.Health)["properties"]["uptime_s"]["x-unit"] == "s"
    assert "x-unit" not in props["seq"]


def test_schemas_gen_check_detects_drift(tmp_path):
    assert schemas_gen.main(["--out", str(tmp_path)]) == 0
    assert schemas_gen.main(["--out", str(tmp_path), "--check"]) == 0
    path = tmp_path / "TagFix.schema.json"
    path.write_text(path.read_text().replace('"x_m"', '"x_cm"'))
    assert schemas_gen.drift(tmp_path) == ["TagFix.schema.json"]
    assert schemas_gen.main(["--out", str(tmp_path), "--check"]) == 1


# ---------------------------------------------------------------------------- keys


def test_key_builders_and_parser_agree():
    cases = {
        keys.tdoa_key("lab", "E"): ("tdoa", "E"),
        keys.fix_key("lab", "E"): ("fix", "E"),
        keys.pose_key("lab", "RH1"): ("pose", "RH1"),
        keys.plc_key("lab", "RH1"): ("plc", "RH1"),
        keys.cmd_key("lab", "RH1"): ("cmd", "RH1"),
        keys.cmd_result_key("lab", "RH1"): ("cmd_result", "RH1"),
        keys.health_key("lab", "locator", "E"): ("health", "locator/E"),
    }
    assert list(cases) == [
        "roadtwin/lab/uwb/E/tdoa",
        "roadtwin/lab/tag/E/fix",
        "roadtwin/lab/machine/RH1/pose",
        "roadtwin/lab/machine/RH1/plc",
        "roadtwin/lab/machine/RH1/cmd",
        "roadtwin/lab/machine/RH1/cmd/result",
        "roadtwin/lab/health/locator/E",
    ]
    for key, expected in cases.items():
        assert keys.parse_key(key) == expected
    assert keys.parse_key_full("roadtwin/lab/health/locator/E") == keys.KeyParts(
        "lab", "health", "locator", "E"
    )
    assert keys.site_wildcard("lab") == "roadtwin/lab/**"
    assert keys.kind_wildcard("lab", "fix") == "roadtwin/lab/tag/*/fix"
    assert keys.kind_wildcard("lab", "health") == "roadtwin/lab/health/*/*"


@pytest.mark.parametrize("msg_type", m.ALL_TYPES, ids=lambda t: t.__name__)
def test_message_key_matches_its_kind(msg_type):
    msg = SAMPLES[msg_type]
    parts = keys.parse_key_full(msg.key())
    assert parts.site == "lab" and parts.kind == keys.kind_for_type(msg_type)


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "$x", "q?", "h#", "with space", "tab\t"])
def test_invalid_ids_are_refused(bad):
    assert not keys.is_valid_id(bad)
    with pytest.raises(InputError):
        keys.fix_key("lab", bad)
    with pytest.raises(InputError):
        keys.fix_key(bad, "E")


@pytest.mark.parametrize(
    "key",
    [
        "roadtwin/lab",
        "other/lab/tag/E/fix",
        "roadtwin/lab/tag/E/pose",
        "roadtwin/lab/machine/RH1/cmd/other",
        "roadtwin/lab/tag/*/fix",
        "roadtwin/**",
        "roadtwin/lab/health/locator",
    ],
)
def test_parse_key_refuses_foreign_or_wildcard_keys(key):
    with pytest.raises(InputError):
        keys.parse_key(key)
    assert keys.is_valid_id("RH-1.a_b")
