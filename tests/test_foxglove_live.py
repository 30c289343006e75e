"""`roadtwin service foxglove` over a REAL zenoh router: a Foxglove WebSocket client written
from the protocol spec (tests/foxglove_client.py) receives /tf, /scene and the pose channel,
checked against the official @foxglove/schemas JSON Schemas from node_modules."""

from __future__ import annotations

import dataclasses
import json
import threading
import time
import tomllib
from importlib import resources

import pytest

from foxglove_client import collect, errors, official_schemas
from netutil import free_port
from roadtwin import messages as m
from roadtwin.archive_format.foxglove import SCENE_TOPIC, TF_TOPIC
from roadtwin.bus import Bus, BusConfig
from roadtwin.config import ConfigError, load_site, parse_site
from roadtwin.foxglove_live.service import main, url_of
from roadtwin.schemas_gen import schema_for
from test_archive_service import site_file

pytestmark = pytest.mark.integration

#: Upper bound of any wait (a hang guard, not a speed assertion).
WAIT_S = 30.0
SWING_DEG = 12.5


def _site(tmp_path, router_endpoint):
    path = site_file(tmp_path, router_endpoint)
    port = free_port()
    text = path.read_text(encoding="utf-8")
    assert text.count("port = 8765") == 1  # the [foxglove] port of the default site
    path.write_text(text.replace("port = 8765", f"port = {port}"), encoding="utf-8")
    return load_site(path), port


def _pose(i: int) -> m.MachinePose:
    return m.MachinePose(site="lab", machine="RH1", t_ns=time.time_ns(), x_m=1.0 + 0.01 * i,
                         y_m=1.5, z_m=0.8, heading_deg=10.0 + i, pitch_deg=2.0, roll_deg=-1.0,
                         fit_rms_m=0.01, tags=["E", "F", "G"], quality="ok", flags=[])  # fmt: skip


def _entities(client) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for r in client.on(SCENE_TOPIC):
        for e in r.json()["entities"]:
            out.setdefault(e["id"], []).append(e)
    return out


def test_client_receives_tf_scene_and_poses_with_official_schemas(
    tmp_path, router_endpoint, main_thread
):
    site, port = _site(tmp_path, router_endpoint)
    service = main_thread(main, site).start()
    assert service.ready.wait(WAIT_S), "the foxglove service did not come up"
    live = service.handle
    assert live.port == port
    pose_key = _pose(0).key()
    published: dict[int, m.MachinePose] = {}
    stop = threading.Event()

    with Bus(BusConfig(mode="client", connect=(router_endpoint,))) as bus:
        pub = bus.publisher(pose_key, m.MachinePose)
        plc = m.PlcSample(site="lab", machine="RH1", t_ns=0, values={}, quality="good")
        plc_pub = bus.publisher(plc.key(), m.PlcSample)

        def publish() -> None:  # poses at 20 Hz and the boom's swing, until the client is done
            i = 0
            while not stop.wait(0.05):
                pose = _pose(i)
                published[pose.t_ns] = pose
                pub.put(pose)
                plc_pub.put(dataclasses.replace(plc, t_ns=pose.t_ns, values={
                    "boom_swing_deg": SWING_DEG, "boom_lift_deg": 5.0}))  # fmt: skip
                i += 1

        def done(c) -> bool:
            ents = _entities(c)
            booms = ents.get("machine/RH1/boom", [])
            return (len(c.on(TF_TOPIC)) >= 3 and len(c.on(pose_key)) >= 3
                    and "roadway" in ents and "anchor/A" in ents
                    and any(b["metadata"][0]["value"] == f"{SWING_DEG:.2f}" for b in booms))  # fmt: skip

        sender = threading.Thread(target=publish, daemon=True)
        sender.start()
        try:
            client = collect(url_of("127.0.0.1", port), lambda _c: {TF_TOPIC, SCENE_TOPIC,
                                                                     pose_key}, done, WAIT_S)  # fmt: skip
        finally:
            stop.set()
            sender.join(WAIT_S)

    assert client.server_info["name"] == "roadtwin lab"
    assert "clientPublish" not in client.server_info.get("capabilities", [])
    official = official_schemas()
    for topic, name in ((TF_TOPIC, "foxglove.FrameTransform"),
                        (SCENE_TOPIC, "foxglove.SceneUpdate")):  # fmt: skip
        ch = client.channel(topic)
        assert ch is not None and ch["encoding"] == "json" and ch["schemaName"] == name
        assert ch["schemaEncoding"] == "jsonschema"
        assert json.loads(ch["schema"]) == official[name]  # the official schema, verbatim
        for r in client.on(topic):
            assert errors(name, r.json()) == [], topic
    ch = client.channel(pose_key)
    assert ch["schemaName"] == "roadtwin.MachinePose" and ch["encoding"] == "json"
    assert json.loads(ch["schema"]) == schema_for(m.MachinePose)

    # The pose channel carries the published poses, stamped with their source time.
    for r in client.on(pose_key):
        pose = m.MachinePose.from_json(r.payload)
        assert published[pose.t_ns] == pose and r.timestamp_ns == pose.t_ns
    # /tf: roadway -> machine/RH1 at a published pose.
    for r in client.on(TF_TOPIC):
        tf = r.json()
        t_ns = tf["timestamp"]["sec"] * 10**9 + tf["timestamp"]["nsec"]
        pose = published[t_ns]
        assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("roadway", "machine/RH1")
        assert tf["translation"] == {"x": pose.x_m, "y": pose.y_m, "z": pose.z_m}
    ents = _entities(client)
    assert {f"anchor/{a}" for a in "ABCD"} <= set(ents)
    road = ents["roadway"][0]
    assert len(road["cubes"]) == 4 and len(road["lines"]) == 1  # floor, 2 walls, roof; axis
    body = ents["machine/RH1/body"][-1]
    assert body["frame_id"] == "machine/RH1" and body["frame_locked"]
    boom = ents["machine/RH1/boom"][-1]
    assert len(boom["cubes"]) == 1 and len(boom["cylinders"]) == 1  # boom and cutting head

    counters = live.health_counters()
    assert counters["subscribes"] >= 3 and counters["published"] >= len(client.messages)
    assert counters["channels"] >= 4  # /tf, /scene, pose, plc
    assert service.close(WAIT_S) == 0


def test_foxglove_settings_are_checked():
    text = resources.files("roadtwin").joinpath("data/site_default.toml").read_text("utf-8")
    base = tomllib.loads(text)
    assert parse_site(base, "t").foxglove.host == "127.0.0.1"  # loopback by default
    for bad in ({"port": 0}, {"port": 70000}, {"tls_certificate": "c.pem"}, {"backlog": 0},
                {"bind": "0.0.0.0"}):  # fmt: skip
        with pytest.raises(ConfigError, match="foxglove"):
            parse_site({**base, "foxglove": bad}, "t")


def test_tls_serves_wss_only(tmp_path, router_endpoint, main_thread):
    import asyncio
    import ssl

    import websockets
    from cryptography.hazmat.primitives import serialization

    from foxglove_client import SUBPROTOCOLS
    from roadtwin.security import opcua_pki as certs

    ca, ca_key = certs.make_ca("lab")
    leaf, key = certs.make_leaf(ca, ca_key, "lab foxglove", "urn:roadtwin:lab:foxglove",
                                ["127.0.0.1", "localhost"], "lab")  # fmt: skip
    pem = serialization.Encoding.PEM
    (tmp_path / "ca.pem").write_bytes(ca.public_bytes(pem))
    (tmp_path / "fox.pem").write_bytes(leaf.public_bytes(pem))
    (tmp_path / "fox.key.pem").write_bytes(key.private_bytes(
        pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))  # fmt: skip
    site, port = _site(tmp_path, router_endpoint)
    site = dataclasses.replace(site, foxglove=dataclasses.replace(
        site.foxglove, port=port, tls_certificate=str(tmp_path / "fox.pem"),
        tls_private_key=str(tmp_path / "fox.key.pem")))  # fmt: skip
    service = main_thread(main, site).start()
    assert service.ready.wait(WAIT_S), "the foxglove service did not come up"
    assert url_of("127.0.0.1", port, True) == f"wss://127.0.0.1:{port}"
    trust = ssl.create_default_context(cafile=str(tmp_path / "ca.pem"))

    async def server_info(url: str, **kw) -> dict:
        async with websockets.connect(url, subprotocols=list(SUBPROTOCOLS), open_timeout=WAIT_S,
                                      **kw) as ws:  # fmt: skip
            return json.loads(await asyncio.wait_for(ws.recv(), WAIT_S))

    info = asyncio.run(server_info(f"wss://127.0.0.1:{port}", ssl=trust))
    assert info["op"] == "serverInfo" and info["name"] == "roadtwin lab"
    with pytest.raises((OSError, websockets.exceptions.WebSocketException, asyncio.TimeoutError)):
        asyncio.run(server_info(f"ws://127.0.0.1:{port}"))  # plain ws:// is refused
    with pytest.raises(ssl.SSLError):  # a client that does not trust the certificate
        asyncio.run(server_info(f"wss://127.0.0.1:{port}", ssl=ssl.create_default_context()))
    assert service.close(WAIT_S) == 0
