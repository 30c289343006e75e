"""The Foxglove channels of a fresh archive and of the live server, from a REAL run (router,
services and simulated anchors as `roadtwin up` starts them), against the official JSON
Schemas of @foxglove/schemas read from node_modules; and the archive's site metadata."""

from __future__ import annotations

import json
import time
from collections import defaultdict
from importlib import resources
from pathlib import Path

import pytest
from mcap.reader import make_reader

from foxglove_client import collect, errors, official_schemas, official_version
from helpers import STOP_GUARD_S
from roadtwin import messages as m
from roadtwin.archive.service import REDACTED, site_document
from roadtwin.archive.writer import ArchiveWriter
from roadtwin.archive_format import foxglove
from roadtwin.archive_format.reader import read_archive, read_site_info
from roadtwin.config import load_site
from roadtwin.foxglove_live.service import url_of
from roadtwin.up import Stack, write_local_site
from test_archive import ANCHORS, stream

#: Upper bound of any wait (a hang guard, not a speed assertion).
WAIT_S = 60.0
FOXGLOVE_TOPICS = {foxglove.TF_TOPIC, foxglove.SCENE_TOPIC}


def test_stored_schemas_are_the_official_ones():
    assert foxglove.SCHEMAS_VERSION == official_version()
    official = official_schemas()
    for name in foxglove.SCHEMA_NAMES:
        assert foxglove.official_schema(name) == official[name]
        assert json.loads(foxglove.official_schema_bytes(name)) == official[name]


def test_every_scene_object_fills_the_official_schema():
    # Every builder, including the parts a short run may not reach (boom at an angle, axis).
    pose = next(msg for _, msg, _ in stream(3) if isinstance(msg, m.MachinePose))
    fix = next(msg for _, msg, _ in stream(3) if isinstance(msg, m.TagFix))
    road = foxglove.roadway_of(ANCHORS, (0.0, 1.5, 0.0), (5.0, 2.0, 0.0))
    objs = [
        foxglove.anchors_scene(ANCHORS, 1),
        foxglove.roadway_scene(road, 1),
        foxglove.body_scene(pose),
        foxglove.boom_scene("RH1", 1, 30.0, -10.0),
        foxglove.fix_scene(fix),
    ]
    for obj in objs:
        assert errors(foxglove.SCENE_UPDATE_SCHEMA_NAME, obj) == []
    assert errors(foxglove.FRAME_TRANSFORM_SCHEMA_NAME, foxglove.frame_transform(pose)) == []
    # The roadway bounds every anchor, with the margin; the boom's head sits ahead of the body.
    lab = foxglove.roadway_of(ANCHORS)  # along the x axis: the room x 0..5, y 0..3, z 0.2..2.5
    mg = foxglove.ROADWAY_MARGIN_M
    approx = pytest.approx
    assert [*lab.start, *lab.end] == approx([-mg, 0.0, 5 + mg, 0.0])
    assert [lab.right_m, lab.left_m, lab.floor_z, lab.roof_z] == approx([-mg, 3 + mg, 0, 2.5 + mg])
    floor, left, right, roof = foxglove.roadway_scene(lab, 1)["entities"][0]["cubes"]
    assert floor["pose"]["position"] == approx({"x": 2.5, "y": 1.5, "z": -foxglove.SLAB_M / 2})
    assert floor["size"] == approx({"x": 5 + 2 * mg, "y": 3 + 2 * mg, "z": foxglove.SLAB_M})
    assert left["pose"]["position"]["y"] == approx(3 + mg)
    assert right["pose"]["position"]["y"] == approx(-mg)
    assert roof["pose"]["position"]["z"] == approx(2.5 + mg + foxglove.SLAB_M / 2)
    # A slanted axis: the anchors' lateral offsets from it are within the walls.
    assert road.right_m < 0 < road.left_m and road.width_m > 3.0
    head = objs[3]["entities"][0]["cylinders"][0]["pose"]["position"]
    assert head["x"] > foxglove.DEFAULT_BODY_SIZE_M[0] / 2 and head["y"] > 0  # swung left


def test_the_site_document_keeps_no_secret(tmp_path):
    text = resources.files("roadtwin").joinpath("data/site_default.toml").read_text("utf-8")
    text = text.replace('url = ""', 'url = "mysql://rt:hunter2@db.mine:3306/roadtwin"')
    path = tmp_path / "site.toml"
    path.write_text(text, encoding="utf-8")
    site = load_site(path)
    doc = site_document(site)
    assert doc is not None and "hunter2" not in doc
    data = json.loads(doc)
    assert data["store"]["url"] == f"mysql://rt:{REDACTED}@db.mine:3306/roadtwin"
    assert [a["id"] for a in data["anchors"]] == ["A", "B", "C", "D"]
    # In the archive: metadata and the attachment, in every rotated file.
    with ArchiveWriter(tmp_path / "arch", anchors=ANCHORS, site_name="lab", site_json=doc,
                       site_source=str(path), rotate_bytes=8000, chunk_size=2000) as w:  # fmt: skip
        for key, msg, log in stream(200):
            w.write(key, msg, log)
    assert len(w.files) >= 2
    for f in w.files:
        info = read_site_info(f)
        assert info.site == "lab" and info.anchors() == ANCHORS
        assert info.metadata["roadtwin.site"]["foxglove_schemas"] == foxglove.SCHEMAS_VERSION
        assert info.site_document() == data
        with open(f, "rb") as fh:  # and mcap's own summary reader finds them
            reader = make_reader(fh)
            assert [a.name for a in reader.iter_attachments()] == ["site.json"]
            names = {md.name for md in reader.iter_metadata()}
            assert names == {"roadtwin.site", "roadtwin.anchors"}


def _check_sequences(path: Path) -> dict[str, int]:
    """Sequence numbers of each channel run 1, 2, 3, ... in the file; returns the counts."""
    seqs: dict[str, list[int]] = defaultdict(list)
    with open(path, "rb") as fh:
        for _, channel, rec in make_reader(fh).iter_messages(log_time_order=False):
            seqs[channel.topic].append(rec.sequence)
    for topic, s in seqs.items():
        assert s == list(range(1, len(s) + 1)), topic
    return {t: len(s) for t, s in seqs.items()}


@pytest.mark.integration
def test_real_run_archive_and_live_view_validate_against_the_official_schemas(tmp_path, capsys):
    site_path = write_local_site(tmp_path / "site.toml", tmp_path / "var", overrides={
        "ingest": {"clock_epoch_unix_ns": time.time_ns(), "health_interval_s": 1.0},
    })  # fmt: skip
    with Stack(site_path) as stack:
        site = stack.site
        pose_key = f"roadtwin/{site.name}/machine/RH1/pose"
        stack.start_all()
        assert "foxglove" in {p.name for p in stack.procs}
        fox = site.foxglove

        def done(c) -> bool:
            ids = {e["id"] for r in c.on(foxglove.SCENE_TOPIC) for e in r.json()["entities"]}
            return (len(c.on(foxglove.TF_TOPIC)) >= 10 and len(c.on(pose_key)) >= 10
                    and {"roadway", "anchor/A", "machine/RH1/body", "machine/RH1/boom"} <= ids)  # fmt: skip

        client = collect(url_of(fox.host, fox.port), lambda _c: FOXGLOVE_TOPICS | {pose_key},
                         done, WAIT_S)  # fmt: skip
        assert stack.stop(STOP_GUARD_S), "a service did not stop cleanly"

    official = official_schemas()
    # Live: the official schemas verbatim, every message valid, poses as published on the bus.
    for topic in FOXGLOVE_TOPICS:
        ch = client.channel(topic)
        name = foxglove.TOPIC_SCHEMAS[topic]
        assert (ch["schemaName"], ch["encoding"], ch["schemaEncoding"]) == (name, "json",
                                                                            "jsonschema")  # fmt: skip
        assert json.loads(ch["schema"]) == official[name]
        for r in client.on(topic):
            assert errors(name, r.json()) == [], topic
    live_poses = {p.t_ns: p for p in (m.MachinePose.from_json(r.payload)
                                      for r in client.on(pose_key))}  # fmt: skip
    for r in client.on(foxglove.TF_TOPIC):
        tf = r.json()
        pose = live_poses.get(tf["timestamp"]["sec"] * 10**9 + tf["timestamp"]["nsec"])
        if pose is not None:  # the /tf of a pose the client saw
            assert tf["translation"] == {"x": pose.x_m, "y": pose.y_m, "z": pose.z_m}

    # The archive of the same run: every Foxglove message valid, sequences 1, 2, ...
    files = sorted((tmp_path / "var" / "archive").glob("*.mcap"))
    assert files
    n_checked = n_errors = 0
    ids: set[str] = set()
    for path in files:
        _check_sequences(path)
        with open(path, "rb") as fh:
            reader = make_reader(fh)
            for schema, channel, rec in reader.iter_messages():
                if channel.topic not in FOXGLOVE_TOPICS:
                    continue
                assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
                assert json.loads(schema.data) == official[schema.name]
                obj = json.loads(rec.data)
                n_errors += len(errors(schema.name, obj))
                n_checked += 1
                ids |= {e["id"] for e in obj.get("entities", [])}
        info = read_site_info(path)
        assert info.site == site.name
        assert info.anchors() == {a.id: tuple(a.position_m) for a in site.anchors}
        assert info.site_document()["site"]["name"] == site.name
    assert n_errors == 0 and n_checked > 0
    assert {"roadway", "machine/RH1/body", "machine/RH1/boom"} | {
        f"anchor/{a.id}" for a in site.anchors} <= ids  # fmt: skip
    archived, report = read_archive(files, roadtwin_only=True)
    poses = [a for a in archived if a.schema_name == "roadtwin.MachinePose"]
    assert poses and not report.damaged
    with capsys.disabled():
        print(f"\nfoxglove: {n_checked} archived /tf + /scene messages, {n_errors} schema errors;"
              f" live: {len(client.messages)} messages over {client.subprotocol}")  # fmt: skip
