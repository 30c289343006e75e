"""ArchiveWriter / reader on REAL .mcap files in tmp_path, read back with mcap's own reader."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from roadtwin import keys
from roadtwin import messages as m
from roadtwin.archive.writer import ArchiveWriter
from roadtwin.archive_format import foxglove
from roadtwin.archive_format.reader import (
    ArchiveReader,
    fix_rows_from_mcap,
    iter_file,
    read_archive,
    tdoa_rows_from_mcap,
)
from roadtwin.errors import ConfigError, InputError

T0_NS = 1_714_564_800_000_000_000  # 2024-05-01T12:00:00Z
MS = 1_000_000
ANCHORS = {"A": (0.0, 0.0, 2.5), "B": (5.0, 0.0, 2.5), "C": (5.0, 3.0, 2.5), "D": (0.0, 3.0, 0.2)}


def stream(n: int, seed: int = 7) -> list[tuple[str, m.Message, int]]:
    """n (key, message, log_time_ns) cycling through every message type, 10 ms apart."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        t = T0_NS + i * 10 * MS
        k = i % 7
        if k == 0:
            msg: m.Message = m.TdoaFrame(
                site="lab",
                tag="EFG"[i % 3],
                seq=i,
                t_ns=t,
                anchor_a="A",
                anchor_b=["B", "C", "D"],
                tdoa_m=rng.normal(0, 1, 3).tolist(),
                rx_count=4,
                source="sim",
            )
        elif k == 1:
            msg = m.TagFix(
                site="lab",
                tag="EFG"[i % 3],
                seq=i,
                t_ns=t,
                x_m=float(rng.uniform(0, 5)),
                y_m=float(rng.uniform(0, 3)),
                z_m=float(rng.uniform(0, 3)),
                cov_m2=[1e-4, 0.0, 0.0, 1e-4, 0.0, 4e-4],
                solver="chan-taylor",
                filter="mckf",
                n_anchors=4,
                residual_m=float(rng.uniform(0, 0.05)),
                flags=[],
            )
        elif k == 2:
            msg = m.MachinePose(
                site="lab",
                machine="RH1",
                t_ns=t,
                x_m=float(rng.uniform(0, 5)),
                y_m=float(rng.uniform(0, 3)),
                z_m=0.8,
                heading_deg=float(rng.uniform(-180, 180)),
                pitch_deg=float(rng.uniform(-20, 20)),
                roll_deg=float(rng.uniform(-10, 10)),
                fit_rms_m=0.01,
                tags=["E", "F", "G"],
                quality="ok",
                flags=[],
            )
        elif k == 3:
            msg = m.PlcSample(
                site="lab",
                machine="RH1",
                t_ns=t,
                values={
                    "cutter_current_a": float(rng.uniform(50, 90)),
                    "running": True,
                    "mode": "auto",
                },
                quality="good",
            )
        elif k == 4:
            msg = m.MachineCommand(
                site="lab",
                machine="RH1",
                command_id=f"c{i}",
                t_ns=t,
                operator="op1",
                target="cutter_speed_setpoint",
                value=float(i),
                reason="test",
            )
        elif k == 5:
            msg = m.CommandResult(
                site="lab",
                machine="RH1",
                command_id=f"c{i}",
                t_ns=t,
                status="executed",
                message="ok",
            )
        else:
            msg = m.Health(
                site="lab",
                service="locator",
                instance="E",
                t_ns=t,
                status="ok",
                uptime_s=float(i),
                counters={"fixes": i},
            )
        # receive time: 1-3 ms after the source time
        out.append((msg.key(), msg, t + int(rng.integers(1, 3)) * MS))
    return out


def write_all(dir: Path, items, **kw) -> ArchiveWriter:
    with ArchiveWriter(dir, "test", anchors=ANCHORS, **kw) as w:
        for key, msg, log in items:
            w.write(key, msg, log)
    return w


def mcap_messages(path: Path):
    """(schema, channel, message) of a complete file via mcap's seeking (summary) reader."""
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None, "complete files have a summary"
        return list(reader.iter_messages(log_time_order=True))


# ---------------------------------------------------------------------------------------------


def test_every_message_comes_back_identical(tmp_path):
    items = stream(70)
    w = write_all(tmp_path, items)
    assert len(w.files) == 1
    got = [
        (c.topic, s.name, msg)
        for s, c, msg in mcap_messages(w.files[0])
        if c.topic.startswith("roadtwin/")
    ]
    assert len(got) == len(items)
    for (key, msg, log), (topic, schema_name, rec) in zip(items, got, strict=True):
        assert topic == key
        assert schema_name == msg.SCHEMA_NAME
        assert rec.log_time == log
        assert rec.publish_time == msg.t_ns
        assert rec.data == msg.to_json()
        assert type(msg).from_json(rec.data) == msg
    assert w.messages_written == w.messages_on_disk == len(items)


def test_schemas_are_jsonschema_and_validate_payloads(tmp_path):
    w = write_all(tmp_path, stream(30))
    seen = set()
    for schema, channel, rec in mcap_messages(w.files[0]):
        assert channel.message_encoding == "json"
        assert schema is not None and schema.encoding == "jsonschema"
        doc = json.loads(schema.data)
        jsonschema.Draft202012Validator.check_schema(doc)
        jsonschema.Draft202012Validator(doc).validate(json.loads(rec.data))
        seen.add(schema.name)
    assert seen == {t.SCHEMA_NAME for t in m.ALL_TYPES} | {
        "foxglove.FrameTransform",
        "foxglove.SceneUpdate",
    }
    # The stored roadtwin schema is the generated one (the same text as schemas/).
    from roadtwin.schemas_gen import schema_for

    with open(w.files[0], "rb") as fh:
        summary = make_reader(fh).get_summary()
    by_name = {s.name: json.loads(s.data) for s in summary.schemas.values()}
    assert by_name["roadtwin.TagFix"] == schema_for(m.TagFix)


def _rot(h: float, p: float, r: float) -> np.ndarray:
    """R = Rz(h) Ry(-p) Rx(r), built independently of the code under test."""

    def rz(a):
        return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])

    def ry(a):
        return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])

    def rx(a):
        return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])

    return rz(np.radians(h)) @ ry(-np.radians(p)) @ rx(np.radians(r))


def _quat_to_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def test_frame_transform_quaternion_is_the_pose_rotation(tmp_path):
    items = stream(140, seed=3)
    w = write_all(tmp_path, items)
    poses = [msg for _, msg, _ in items if isinstance(msg, m.MachinePose)]
    tfs = [
        (rec, json.loads(rec.data)) for s, c, rec in mcap_messages(w.files[0]) if c.topic == "/tf"
    ]
    assert len(tfs) == len(poses) == 20
    for pose, (rec, tf) in zip(poses, tfs, strict=True):
        assert tf["parent_frame_id"] == "roadway"
        assert tf["child_frame_id"] == "machine/RH1"
        assert tf["timestamp"] == {"sec": pose.t_ns // 10**9, "nsec": pose.t_ns % 10**9}
        assert rec.publish_time == pose.t_ns
        assert tf["translation"] == {"x": pose.x_m, "y": pose.y_m, "z": pose.z_m}
        q = tf["rotation"]
        assert np.isclose(q["x"] ** 2 + q["y"] ** 2 + q["z"] ** 2 + q["w"] ** 2, 1.0, atol=1e-12)
        np.testing.assert_allclose(
            _quat_to_matrix(q["x"], q["y"], q["z"], q["w"]),
            _rot(pose.heading_deg, pose.pitch_deg, pose.roll_deg),
            atol=1e-12,
        )


def test_quaternion_batched_and_known_values():
    # 90 deg heading: rotation about +z by 90 deg -> (0, 0, sin 45, cos 45).
    np.testing.assert_allclose(
        foxglove.quaternion_from_euler(90.0, 0.0, 0.0),
        [0, 0, np.sqrt(0.5), np.sqrt(0.5)],
        atol=1e-15,
    )
    # Pitch +30 (nose up) is a rotation by -30 deg about +y.
    np.testing.assert_allclose(
        foxglove.quaternion_from_euler(0.0, 30.0, 0.0),
        [0, -np.sin(np.radians(15)), 0, np.cos(np.radians(15))],
        atol=1e-15,
    )
    rng = np.random.default_rng(11)
    h, p, r = rng.uniform(-180, 180, 50), rng.uniform(-89, 89, 50), rng.uniform(-180, 180, 50)
    q = foxglove.quaternion_from_euler(h, p, r)
    assert q.shape == (50, 4) and np.all(q[:, 3] >= 0)
    for k in range(50):
        np.testing.assert_allclose(_quat_to_matrix(*q[k]), _rot(h[k], p[k], r[k]), atol=1e-12)


def test_scene_has_anchors_body_and_fixes(tmp_path):
    items = stream(21)
    w = write_all(tmp_path, items)
    scenes = [
        json.loads(rec.data) for s, c, rec in mcap_messages(w.files[0]) if c.topic == "/scene"
    ]
    first = scenes[0]["entities"]
    assert {e["id"] for e in first} == {f"anchor/{a}" for a in ANCHORS}
    for e in first:
        pos = e["spheres"][0]["pose"]["position"]
        assert e["frame_id"] == "roadway"
        assert (pos["x"], pos["y"], pos["z"]) == ANCHORS[e["id"].split("/")[1]]
    bodies = [e for s in scenes for e in s["entities"] if e["id"] == "machine/RH1/body"]
    assert len(bodies) == 3 and all(
        b["frame_id"] == "machine/RH1" and b["frame_locked"] for b in bodies
    )
    assert all(len(b["cubes"]) == 1 for b in bodies)
    fixes = [msg for _, msg, _ in items if isinstance(msg, m.TagFix)]
    spheres = [e for s in scenes for e in s["entities"] if e["id"].startswith("tag/")]
    assert [(e["id"], e["spheres"][0]["pose"]["position"]["x"]) for e in spheres] == [
        (f"tag/{f.tag}", f.x_m) for f in fixes
    ]


def test_rotation_by_size_gives_several_files_read_in_order(tmp_path):
    items = stream(400)
    w = write_all(tmp_path, items, rotate_bytes=20_000, chunk_size=4_000)
    assert len(w.files) >= 3
    total = 0
    for path in w.files:  # each file is complete on its own (footer + summary)
        recs = mcap_messages(path)
        total += sum(1 for _, c, _ in recs if c.topic.startswith("roadtwin/"))
        with open(path, "rb") as fh:
            chunks = make_reader(fh).get_summary().chunk_indexes
        # A file is closed at the first chunk that reaches the limit: every chunk started below it.
        assert max(c.chunk_start_offset for c in chunks) < 20_000
    assert total == len(items)
    got, report = read_archive(tmp_path, roadtwin_only=True)
    assert [(g.topic, g.decode(), g.log_time_ns) for g in got] == items
    assert not report.damaged and len(report.files) == len(w.files)


def test_rotation_by_time(tmp_path):
    # Log times 0, 0.3, ..., 2.7 s with rotate_s = 1: files [0..0.9], [1.2..2.1], [2.4, 2.7].
    items = [(k, msg, T0_NS + i * 300 * MS) for i, (k, msg, _) in enumerate(stream(10))]
    w = write_all(tmp_path, items, rotate_s=1.0)
    assert len(w.files) == 3
    counts = [
        sum(1 for _, c, _ in mcap_messages(p) if c.topic.startswith("roadtwin/")) for p in w.files
    ]
    assert counts == [4, 4, 2]
    assert [p.name for p in w.files] == sorted(p.name for p in w.files)
    assert w.files[0].name == "test-20240501T120000.000000Z-0000.mcap"
    got, _ = read_archive(w.files[::-1], roadtwin_only=True)  # order of the arguments is irrelevant
    assert [(g.topic, g.decode(), g.log_time_ns) for g in got] == items


def test_tick_rotates_and_flushes_without_new_messages(tmp_path):
    w = ArchiveWriter(tmp_path, "t", rotate_s=10.0, flush_s=0.5)
    key, msg, log = stream(1)[0]
    w.write(key, msg, log)
    assert w.messages_on_disk == 0  # still in the open chunk
    w.tick(log + 400 * MS)
    assert w.messages_on_disk == 0
    w.tick(log + 500 * MS)
    assert w.messages_on_disk == 1
    w.tick(log + 10_000 * MS)  # rotate_s elapsed: the file is finished
    assert w.path is None
    assert len(mcap_messages(w.files[0])) == 1
    w.close()


def test_merge_interleaves_overlapping_files(tmp_path):
    a = stream(20, seed=1)
    b = [(k, msg, log + 5 * MS) for k, msg, log in stream(20, seed=2)]
    write_all(tmp_path / "a", a)
    write_all(tmp_path / "b", b)
    got, _ = read_archive([tmp_path / "a", tmp_path / "b"], roadtwin_only=True)
    assert [g.log_time_ns for g in got] == sorted(log for _, _, log in a + b)
    assert sorted(g.payload for g in got) == sorted(msg.to_json() for _, msg, _ in a + b)
    everything, full_report = read_archive([tmp_path / "a", tmp_path / "b"])
    assert full_report.messages == len(everything) > len(got) == 40  # /tf and /scene as well
    assert [g.log_time_ns for g in everything] == sorted(g.log_time_ns for g in everything)


def test_backwards_receive_clock_keeps_file_in_log_order(tmp_path):
    items = stream(5)
    items[3] = (items[3][0], items[3][1], items[1][2] - 1)  # receive clock stepped back
    w = write_all(tmp_path, items)
    logs = [
        rec.log_time for _, c, rec in mcap_messages(w.files[0]) if c.topic.startswith("roadtwin/")
    ]
    assert logs == [items[0][2], items[1][2], items[2][2], items[2][2], items[4][2]]


def test_bad_input_is_rejected(tmp_path):
    w = ArchiveWriter(tmp_path, "t")
    fix = m.examples()[m.TagFix]
    with pytest.raises(InputError, match=r"carries roadtwin\.MachinePose"):
        w.write(keys.pose_key("lab", "RH1"), fix, T0_NS)
    with pytest.raises(InputError):
        w.write("not/a/key", fix, T0_NS)
    w.close()
    with pytest.raises(InputError, match="after close"):
        w.write(fix.key(), fix, T0_NS)
    with pytest.raises(ConfigError):
        ArchiveWriter(tmp_path, "t", chunk_size=0)
    with pytest.raises(ConfigError):
        ArchiveWriter(tmp_path, "t", compression="bz2")
    with pytest.raises(InputError, match="no such archive"):
        read_archive(tmp_path / "missing.mcap")


# ---------------------------------------------------------------------------------------------
# Crash safety.

KILL_SCRIPT = textwrap.dedent(
    """
    import sys, time
    sys.path.insert(0, {tests!r})
    from test_archive import stream
    from roadtwin.archive.writer import ArchiveWriter
    # chunk_size: not a multiple of the stream's chunk fill, so the last chunk stays open
    w = ArchiveWriter({dir!r}, "killed", chunk_size=3100, flush_s=3600.0)
    items = stream({n})
    for key, msg, log in items:
        w.write(key, msg, log)
    print(w.messages_written, w.messages_on_disk, flush=True)
    time.sleep(60)  # killed here, with an open chunk in memory and no footer
    """
)


def test_sigkilled_writer_file_is_readable_up_to_last_complete_chunk(tmp_path):
    script = tmp_path / "writer.py"
    out = tmp_path / "out"
    script.write_text(KILL_SCRIPT.format(tests=str(Path(__file__).parent), dir=str(out), n=250))
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    written, on_disk = map(int, line.split())
    assert written == 250 and 0 < on_disk < written  # the last chunk was still in memory
    (path,) = out.glob("*.mcap")

    # mcap's summary reader cannot open it: there is no footer.
    with open(path, "rb") as fh, pytest.raises(Exception):  # noqa: B017 - any mcap failure
        list(make_reader(fh).iter_messages())

    got, report = read_archive(path, roadtwin_only=True)
    items = stream(250)
    assert [(g.topic, g.decode(), g.log_time_ns) for g in got] == items[:on_disk]
    (fr,) = report.files
    assert not fr.complete and fr.error == "no footer" and fr.unread_bytes == 0


def test_file_cut_inside_a_chunk_yields_the_chunks_before_it(tmp_path):
    items = stream(300)
    w = write_all(tmp_path / "full", items, chunk_size=4000)
    full = w.files[0]
    with open(full, "rb") as fh:
        summary = make_reader(fh).get_summary()
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 5
    last = chunks[-2]  # cut in the middle of the second-to-last chunk
    cut = tmp_path / "cut.mcap"
    shutil.copyfile(full, cut)
    os.truncate(cut, last.chunk_start_offset + last.chunk_length // 2)

    expected = [
        (s, c, rec)
        for s, c, rec in mcap_messages(full)
        if rec.log_time <= chunks[-3].message_end_time and c.topic.startswith("roadtwin/")
    ]
    reader = ArchiveReader(cut, roadtwin_only=True)
    got = list(reader)
    assert [(g.topic, g.log_time_ns, g.payload) for g in got] == [
        (c.topic, rec.log_time, rec.data) for _, c, rec in expected
    ]
    (fr,) = reader.report.files
    assert not fr.complete and "unreadable after byte" in fr.error
    assert fr.unread_bytes == last.chunk_length // 2 + (
        last.chunk_start_offset - _end_of(chunks[-3])
    )
    assert "1 without footer" in reader.report.summary()


def _end_of(chunk) -> int:
    """Byte after a chunk and its message indexes."""
    return chunk.chunk_start_offset + chunk.chunk_length + chunk.message_index_length


def test_garbage_and_empty_files_are_reported_not_raised(tmp_path):
    (tmp_path / "empty.mcap").write_bytes(b"")
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    got, report = read_archive(tmp_path)
    assert got == []
    assert len(report.damaged) == 2 and report.unread_bytes == len(b"not an mcap file at all")
    assert list(iter_file(tmp_path / "empty.mcap")) == []


# ---------------------------------------------------------------------------------------------
# Offline command inputs.


def test_tdoa_and_fix_rows_from_mcap(tmp_path):
    items = stream(70)
    write_all(tmp_path, items, rotate_bytes=8000, chunk_size=2000)
    frames = [msg for _, msg, _ in items if isinstance(msg, m.TdoaFrame)]
    rows = tdoa_rows_from_mcap(tmp_path)
    assert len(rows) == 3 * len(frames)
    np.testing.assert_array_equal(rows.t_s, np.repeat([f.t_ns / 10**9 for f in frames], 3))
    assert rows.tag.tolist() == [f.tag for f in frames for _ in range(3)]
    assert rows.anchor_a.tolist() == ["A"] * len(rows)
    assert rows.anchor_b.tolist() == [b for f in frames for b in f.anchor_b]
    np.testing.assert_array_equal(rows.tdoa_m, [d for f in frames for d in f.tdoa_m])

    from roadtwin.formats import AnchorSet

    anchors = AnchorSet("roadway", tuple(ANCHORS), np.array(list(ANCHORS.values())))
    table = rows.to_table(anchors)
    assert table.anchor_b.tolist() == [anchors.index()[b] for b in rows.anchor_b]
    with pytest.raises(InputError, match="unknown anchor"):
        rows.to_table(AnchorSet("roadway", ("A", "B"), np.zeros((2, 3))))

    fixes = [msg for _, msg, _ in items if isinstance(msg, m.TagFix)]
    frows = fix_rows_from_mcap(tmp_path)
    assert frows.tag.tolist() == [f.tag for f in fixes]
    np.testing.assert_array_equal(
        np.stack([frows.x, frows.y, frows.z], -1), [[f.x_m, f.y_m, f.z_m] for f in fixes]
    )
    assert frows.to_table().pos_m.shape == (len(fixes), 3)


def test_rows_from_archive_without_such_messages_is_input_error(tmp_path):
    only_health = [it for it in stream(14) if isinstance(it[1], m.Health)]
    write_all(tmp_path, only_health)
    with pytest.raises(InputError, match="no TdoaFrame"):
        tdoa_rows_from_mcap(tmp_path)
    with pytest.raises(InputError, match="no TagFix"):
        fix_rows_from_mcap(tmp_path)
