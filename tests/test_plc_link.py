"""PlcClient against the real asyncua simulator on 127.0.0.1, secured, with a username."""

from __future__ import annotations

import asyncio
import dataclasses
from pathlib import Path

import numpy as np
import pytest
from asyncua import ua

from plc_fixtures import (
    PASSWORD,
    READER,
    READER_PASSWORD,
    Pki,
    Running,
    client_settings,
    default_site,
    make_pki,
    sim_options,
    with_sim,
)
from roadtwin.plc.client import PlcClient, PlcError
from roadtwin.plc.sim_server import PlcSim
from roadtwin.plc_variables import VARIABLES, vendor_numeric_id
from roadtwin.sim.machine_dynamics import working_data

pytestmark = pytest.mark.integration

SITE = default_site()


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    return make_pki(tmp_path_factory.mktemp("pki"))


def expected(sim: PlcSim, t_ns: int, **kw: object) -> dict[str, float]:
    st = sim.machines["RH1"]
    out = working_data(np.array([t_ns]), sim.start_ns, sim.lap_s, st.trajectory,
                       seed=sim.options.seed, **kw)  # type: ignore[arg-type]  # fmt: skip
    return {k: v[0].item() for k, v in out.items()}


@pytest.mark.parametrize("policy", ["Basic256Sha256", "Aes256_Sha256_RsaPss"])
@pytest.mark.parametrize("mode", ["Sign", "SignAndEncrypt"])
def test_samples_carry_the_plc_source_time_and_values(pki: Pki, policy: str, mode: str) -> None:
    async def body(sim: PlcSim) -> None:
        s = client_settings(sim.options.endpoint, pki, security_policy=policy, security_mode=mode)
        async with Running(s) as run:
            assert await run.wait_for(lambda: len(run.samples) >= 20)
        samples = run.samples
        t = np.array([x.t_ns for x in samples])
        assert np.all(np.diff(t) > 0)  # strictly increasing: no sample twice
        # at the configured rate: one sample per 100 ms scan of the PLC (source time)
        assert np.median(np.diff(t)) == 100_000_000
        assert t[0] % 100_000_000 == 0
        for x in samples[1:]:
            assert x.quality == "good" and x.flags == [] and x.machine == "RH1"
            assert set(x.values) == {v.name for v in VARIABLES}
            want = expected(sim, x.t_ns)  # the values of exactly that source time
            for name in ("boom_swing_deg", "cutter_current_a", "inclinometer_pitch_deg",
                         "track_left_speed_mps", "methane_pct"):  # fmt: skip
                assert x.values[name] == pytest.approx(want[name], abs=1e-9), name
            assert x.values["cutter_speed_setpoint_rpm"] == 46.0
        assert run.client.counters["duplicates"] + run.client.counters["samples"] >= 20

    asyncio.run(with_sim(SITE, sim_options(SITE, pki), body))


def test_anonymous_wrong_password_and_untrusted_certificates_are_refused(pki: Pki) -> None:
    async def refused(sim: PlcSim, **over: object) -> str:
        client = PlcClient(client_settings(sim.options.endpoint, pki, **over), lambda s: None)
        with pytest.raises(PlcError) as info:
            await client.connect()
        assert not client.connected
        return str(info.value)

    async def body(sim: PlcSim) -> None:
        assert "BadIdentityTokenRejected" in await refused(sim, username="", password="")
        assert "BadUserAccessDenied" in await refused(sim, password=PASSWORD + "x")
        assert "BadUserAccessDenied" in await refused(sim, username="nobody")
        f = pki.foreign
        why = await refused(sim, certificate=str(f.client), private_key=str(f.client_key))
        assert "BadCertificateUntrusted" in why or "BadSecurityChecksFailed" in why, why
        # the collector refuses a server it does not trust: another CA's trust folder ...
        assert "BadCertificateUntrusted" in await refused(sim, trusted_dir=str(f.trusted_dir))
        # ... or a pinned certificate that is not the server's (the request, encrypted for the
        # pinned key, cannot be read by the real server: no answer)
        why = await refused(sim, trusted_dir="", server_certificate=str(f.server),
                            request_timeout_s=1.0)  # fmt: skip
        assert "mismatch" in why or "TimeoutError" in why, why
        assert sim.users is not None
        assert sim.users.refused == {"anonymous": 0, "unknown_user": 1, "bad_password": 1}
        # the same client with the right credentials gets in
        ok = PlcClient(client_settings(sim.options.endpoint, pki), lambda s: None)
        await ok.connect()
        assert ok.connected
        await ok.disconnect()

    asyncio.run(with_sim(SITE, sim_options(SITE, pki), body))


def test_anonymous_is_admitted_only_when_the_site_allows_it(pki: Pki) -> None:
    async def body(sim: PlcSim) -> None:
        s = client_settings(sim.options.endpoint, pki, username="", password="")
        async with Running(s) as run:
            assert await run.wait_for(lambda: len(run.samples) >= 2)
            out = await run.client.write_read_back("cutter_speed_setpoint_rpm", 40.0)
        assert not out.ok and out.status == "BadUserAccessDenied"  # anonymous reads only

    asyncio.run(with_sim(SITE, sim_options(SITE, pki, allow_anonymous=True), body))


def test_write_read_back_and_set_points_act_on_the_machine(pki: Pki) -> None:
    async def body(sim: PlcSim) -> None:
        async with Running(client_settings(sim.options.endpoint, pki)) as run:
            assert await run.wait_for(lambda: len(run.samples) >= 2)
            c = run.client
            out = await c.write_read_back("cutter_speed_setpoint_rpm", 40.0)
            assert out.ok and out.status == "Good" and out.value == 40.0
            out = await c.write_read_back("cutter_speed_setpoint_rpm", 99.0)
            assert out.ok and out.value == 60.0  # the PLC clamps to the EURange
            out = await c.write_read_back("cutter_speed_setpoint_rpm", True)
            assert not out.ok and out.status == "BadTypeMismatch"
            out = await c.write_read_back("mode", 2)  # not writable
            assert not out.ok and out.status in ("BadNotWritable", "BadUserAccessDenied")
            out = await c.write_read_back("stop_cutting", True)
            assert out.ok and out.value is True
            n = len(run.samples)
            assert await run.wait_for(lambda: len(run.samples) >= n + 5)
            last = run.samples[-1].values
            assert last["cutter_current_a"] == 0.0 and last["mode"] != 2
            assert last["water_spray_pressure_mpa"] == 0.0
            # a fault, acknowledged through the command node
            sim.inject_fault("RH1", 317)
            assert await run.wait_for(lambda: run.samples[-1].values["fault_code"] == 317)
            out = await c.write_read_back("fault_ack", True)
            assert out.ok
            assert await run.wait_for(lambda: run.samples[-1].values["fault_code"] == 0)
            assert await run.wait_for(lambda: run.samples[-1].values["fault_ack"] is False)
            assert c.counters["write_failures"] == 2

        reader = client_settings(sim.options.endpoint, pki, username=READER,
                                 password=READER_PASSWORD)  # fmt: skip
        async with Running(reader) as run:
            assert await run.wait_for(lambda: len(run.samples) >= 1)
            out = await run.client.write_read_back("cutter_speed_setpoint_rpm", 41.0)
            assert not out.ok and out.status == "BadUserAccessDenied"
        assert sim.value("RH1", "cutter_speed_setpoint_rpm") == 60.0

    asyncio.run(with_sim(SITE, sim_options(SITE, pki), body))


def test_a_bad_node_is_reported_not_dropped(pki: Pki) -> None:
    async def body(sim: PlcSim) -> None:
        nodes = dict(client_settings(sim.options.endpoint, pki).nodes)
        nodes["spare_pressure_mpa"] = "ns=2;s=RH1.Hydraulics.Spare"  # no such node
        s = client_settings(sim.options.endpoint, pki, nodes=nodes)
        async with Running(s) as run:
            assert await run.wait_for(lambda: len(run.samples) >= 3)
            x = run.samples[-1]
            assert x.quality == "bad" and x.flags == ["bad:spare_pressure_mpa:BadNodeIdUnknown"]
            sim.set_status("RH1", "methane_pct", ua.StatusCodes.BadSensorFailure)
            assert await run.wait_for(lambda: "methane_pct" not in run.samples[-1].values)
            x = run.samples[-1]
            assert x.quality == "bad" and "bad:methane_pct:BadSensorFailure" in x.flags
            assert "cutter_current_a" in x.values  # the others still flow
            sim.set_status("RH1", "methane_pct", ua.StatusCodes.UncertainLastUsableValue)
            assert await run.wait_for(
                lambda: "uncertain:methane_pct:UncertainLastUsableValue" in run.samples[-1].flags)
            sim.set_status("RH1", "methane_pct", None)
            assert await run.wait_for(lambda: "methane_pct" in run.samples[-1].values
                                      and len(run.samples[-1].flags) == 1)  # fmt: skip
            assert run.client.counters["nodes_unresolved"] == 1

    asyncio.run(with_sim(SITE, sim_options(SITE, pki), body))


def test_another_namespace_layout_maps_in_through_the_node_map(pki: Pki) -> None:
    """The vendor layout: namespace index 3, numeric ids and vendor browse names."""
    index = {v.name: i for i, v in enumerate(VARIABLES)}
    nodes = {
        "cutter_current_a": "/3:Controller_RH1/3:CUT_MOT_I",  # browse path
        "boom_swing_deg": f"ns=3;i={vendor_numeric_id(0, index['boom_swing_deg'])}",
        "inclinometer_roll_deg": "nsu=urn:vendor:roadheader-controller;i="
        f"{vendor_numeric_id(0, index['inclinometer_roll_deg'])}",
        "cutter_speed_setpoint_rpm": "/3:Controller_RH1/3:CUT_HEAD_N_SP",
    }

    async def body(sim: PlcSim) -> None:
        s = client_settings(sim.options.endpoint, pki, nodes=nodes,
                            security_policy="Basic256Sha256")  # fmt: skip
        async with Running(s) as run:
            assert await run.wait_for(lambda: len(run.samples) >= 5)
            scans = list(run.samples)
            out = await run.client.write_read_back("cutter_speed_setpoint_rpm", 42.5)
            assert out.ok and out.value == 42.5
            assert await run.wait_for(
                lambda: run.samples[-1].values["cutter_speed_setpoint_rpm"] == 42.5)
        for x in scans:
            assert x.quality == "good" and set(x.values) == set(nodes)
            want = expected(sim, x.t_ns)
            for name in ("cutter_current_a", "boom_swing_deg", "inclinometer_roll_deg"):
                assert x.values[name] == pytest.approx(want[name], abs=1e-9)
        # the default layout's ids do not exist on this server
        wrong = client_settings(sim.options.endpoint, pki, nodes={"x_a": "ns=2;s=RH1.Cutter.Current"})
        async with Running(wrong) as run:
            assert await run.wait_for(lambda: len(run.samples) >= 0 and run.client.connected)
        assert run.client.counters["nodes_unresolved"] == 1

    asyncio.run(with_sim(SITE, sim_options(SITE, pki, layout="vendor"), body))


def test_server_gone_and_back_is_survived_with_the_gap_reported(pki: Pki) -> None:
    async def body(sim: PlcSim) -> None:
        async with Running(client_settings(sim.options.endpoint, pki)) as run:
            assert await run.wait_for(lambda: len(run.samples) >= 5)
            await sim.drop_out()
            assert await run.wait_for(lambda: not run.client.connected)
            await asyncio.sleep(1.5)
            # issue 22: the outage is on the record: one bad sample without values, the last
            bad = [i for i, x in enumerate(run.samples) if x.quality == "bad"]
            assert len(bad) == 1 and bad[0] == len(run.samples) - 1
            before = bad[0]
            await sim.come_back()
            assert await run.wait_for(lambda: len(run.samples) >= before + 6)
        c = run.client.counters
        assert c["disconnects"] == 1 and c["gaps"] == 1 and c["connects"] == 2
        assert c["outages"] == 1
        outage = run.samples[before]
        assert outage.quality == "bad" and outage.values == {}
        assert "no_communication" in outage.flags
        assert f"bad:{next(iter(outage_names(run)))}:BadNoCommunication" in outage.flags
        first_after = run.samples[before + 1]
        assert first_after.quality == "good"
        gap = [f for f in first_after.flags if f.startswith("gap_ms:")]
        assert len(gap) == 1
        gap_ms = int(gap[0].split(":")[1])
        assert gap_ms >= 1500
        assert gap_ms == (first_after.t_ns - run.samples[before - 1].t_ns) // 1_000_000
        t = [x.t_ns for x in run.samples]
        assert t == sorted(set(t))  # none duplicated across the reconnect
        assert sum(bool(x.flags) for x in run.samples) == 2  # the outage and its end

    asyncio.run(with_sim(SITE, sim_options(SITE, pki), body))


def outage_names(run: Running) -> list[str]:
    return list(run.client.settings.nodes)


def test_users_file_keeps_hashes_only(pki: Pki) -> None:
    text = Path(pki.users_file).read_text()
    assert PASSWORD not in text and READER_PASSWORD not in text and "scrypt$" in text
    assert Path(pki.users_file).stat().st_mode & 0o777 == 0o600
    assert Path(pki.site.client_key).stat().st_mode & 0o777 == 0o600
    assert PASSWORD not in repr(client_settings("opc.tcp://x:1", pki))
    _ = dataclasses  # (dataclasses used by fixtures)
