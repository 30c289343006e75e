"""Archives written with an older version of a message schema still read (issue 12 changed
MachineCommand, CommandResult and PlcSample): the channel's schema record says its version
(``x-schema-version``), and the reader upgrades what an older version lacks. Files are written
here with mcap's own writer, as an older roadtwin wrote them."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from mcap.writer import Writer

from roadtwin import keys
from roadtwin.archive_format.reader import iter_file
from roadtwin.errors import InputError
from roadtwin.messages import EXAMPLE_T_NS, CommandResult, MachineCommand, PlcSample
from roadtwin.schemas_gen import render, schema_for

V1_COMMAND = {"site": "lab", "machine": "RH1", "command_id": "c-7", "t_ns": EXAMPLE_T_NS,
              "operator": "alice", "target": "cutter_speed_setpoint_rpm", "value": 44.0,
              "reason": "v1 archive"}  # fmt: skip
V1_RESULT = {"site": "lab", "machine": "RH1", "command_id": "c-7", "t_ns": EXAMPLE_T_NS + 1,
             "status": "executed", "message": "44.0 (read back)"}  # fmt: skip
V1_PLC = {"site": "lab", "machine": "RH1", "t_ns": EXAMPLE_T_NS, "values": {"methane_pct": 0.2},
          "quality": "good"}  # fmt: skip


def write(path: Path, rows: list[tuple[type, int, str, dict]]) -> None:
    """One channel per row: (message class, schema version written, topic, payload)."""
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start("x-roadtwin", "roadtwin.archive 0.0 (test: an older writer)")
        for i, (cls, version, topic, payload) in enumerate(rows):
            schema = json.loads(render(schema_for(cls)))
            schema["x-schema-version"] = version
            sid = w.register_schema(cls.SCHEMA_NAME, "jsonschema", json.dumps(schema).encode())
            cid = w.register_channel(topic, "json", sid)
            t = EXAMPLE_T_NS + i
            w.add_message(cid, log_time=t, publish_time=t, data=json.dumps(payload).encode(),
                          sequence=1)  # fmt: skip
        w.finish()


def test_v1_command_result_and_plc_sample_decode_with_the_defaults_added_since(
    tmp_path: Path,
) -> None:
    path = tmp_path / "old.mcap"
    write(path, [
        (MachineCommand, 1, keys.cmd_key("lab", "RH1"), V1_COMMAND),
        (CommandResult, 1, keys.cmd_result_key("lab", "RH1"), V1_RESULT),
        (PlcSample, 1, keys.plc_key("lab", "RH1"), V1_PLC),
    ])  # fmt: skip
    got = [m.decode() for m in iter_file(path)]
    assert [m.schema_version for m in iter_file(path)] == [1, 1, 1]
    cmd, result, sample = got
    assert isinstance(cmd, MachineCommand) and cmd.reason == "v1 archive"
    assert (cmd.key_id, cmd.sig_alg, cmd.signature) == ("", "", "")  # unsigned, as v1 was
    assert isinstance(result, CommandResult) and result.check == ""
    assert isinstance(sample, PlcSample) and sample.flags == []


def test_the_current_version_stays_strict_and_an_old_one_is_no_loophole(tmp_path: Path) -> None:
    path = tmp_path / "mixed.mcap"
    write(path, [
        # the current version without its new fields: refused, as on the bus
        (MachineCommand, MachineCommand.SCHEMA_VERSION, keys.cmd_key("lab", "RH1"), V1_COMMAND),
        # an old version does not admit unknown fields, nor lose a required one
        (MachineCommand, 1, keys.cmd_key("lab", "RH1"), {**V1_COMMAND, "extra": 1}),
        (MachineCommand, 1, keys.cmd_key("lab", "RH1"),
         {k: v for k, v in V1_COMMAND.items() if k != "operator"}),
    ])  # fmt: skip
    for m, match in zip(iter_file(path), ("missing field", "unknown field", "missing field"),
                        strict=True):  # fmt: skip
        with pytest.raises(InputError, match=match):
            m.decode()
