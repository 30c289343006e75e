"""MachinePose v3's inputs in the twin store (migration 0010): stored as a JSON list."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

from roadtwin.messages import MachinePose
from roadtwin.twin_store.backend import SQLiteBackend
from roadtwin.twin_store.rows import to_row


def pose(t_ns: int, inputs: list[str]) -> MachinePose:
    return MachinePose(site="lab", machine="RH1", t_ns=t_ns, x_m=1.0, y_m=2.0, z_m=0.7,
                       heading_deg=1.0, pitch_deg=0.5, roll_deg=-0.2, fit_rms_m=0.01,
                       tags=["E", "F", "G"], quality="ok", sigma_m=[0.01, 0.01, 0.005],
                       sigma_deg=[0.1, 0.05, 0.05], inputs=inputs)  # fmt: skip


def test_the_inputs_of_a_pose_are_stored_and_a_v2_pose_decodes_without(tmp_path: Path) -> None:
    be = SQLiteBackend(tmp_path / "twin.sqlite")
    be.open()
    assert 10 in be.apply_migrations()
    rows = [to_row(pose(1, ["uwb", "floor", "inclinometer"]))[1], to_row(pose(2, []))[1]]  # type: ignore[index]
    assert be.write_batch("machine_pose", rows) == 2
    be.close()
    con = sqlite3.connect(tmp_path / "twin.sqlite")
    got = con.execute("SELECT t_ns, inputs_json FROM machine_pose ORDER BY t_ns").fetchall()
    con.close()
    assert [(t, json.loads(j)) for t, j in got] == [(1, ["uwb", "floor", "inclinometer"]), (2, [])]
    v2 = pose(3, ["uwb"]).to_dict()
    del v2["inputs"]
    old = MachinePose.from_json_version(json.dumps(v2), 2)
    assert old.inputs == []
