"""What the PLC tests share: a site PKI, a users file, simulator options, a client runner."""

from __future__ import annotations

import asyncio
import dataclasses
import os
import threading
from collections.abc import Awaitable, Callable
from importlib import resources
from pathlib import Path
from typing import Any

from netutil import free_port, wait_until_async
from roadtwin.config import SiteConfig, load_site
from roadtwin.messages import PlcSample
from roadtwin.plc import security as sec
from roadtwin.plc.client import ClientSettings, PlcClient
from roadtwin.plc.sim_server import PlcSim, SimOptions, options_from_site
from roadtwin.plc_variables import default_nodes
from roadtwin.security.opcua_pki import SitePki, create_site_pki

USER, PASSWORD = "collector", "correct horse battery staple"
READER, READER_PASSWORD = "viewer", "only looking"
#: Upper bound of any wait for samples (a hang guard, not a speed assertion).
WAIT_S = 20.0


@dataclasses.dataclass(frozen=True)
class Pki:
    site: SitePki
    foreign: SitePki
    users_file: Path


def make_pki(root: Path) -> Pki:
    site = create_site_pki(root / "site", "lab")
    foreign = create_site_pki(root / "foreign", "lab")  # same names, another CA
    users = root / "users"
    sec.add_user(users, USER, PASSWORD, sec.ROLE_OPERATOR)
    sec.add_user(users, READER, READER_PASSWORD, sec.ROLE_READER)
    return Pki(site, foreign, users)


def default_site() -> SiteConfig:
    return load_site(None)


def sim_options(site: SiteConfig, pki: Pki, **over: Any) -> SimOptions:
    base = dataclasses.replace(
        options_from_site(site),
        endpoint=f"opc.tcp://127.0.0.1:{free_port()}",
        certificate=str(pki.site.server), private_key=str(pki.site.server_key),
        trusted_dir=str(pki.site.trusted_dir), users_file=str(pki.users_file),
        allow_anonymous=False, update_interval_ms=100.0,
    )  # fmt: skip
    return dataclasses.replace(base, **over)


def client_settings(endpoint: str, pki: Pki, **over: Any) -> ClientSettings:
    base = ClientSettings(
        site="lab", machine="RH1", endpoint=endpoint, nodes=default_nodes("RH1"),
        security_policy="Aes256_Sha256_RsaPss", security_mode="SignAndEncrypt",
        username=USER, password=PASSWORD, certificate=str(pki.site.client),
        private_key=str(pki.site.client_key), trusted_dir=str(pki.site.trusted_dir),
        sample_interval_ms=100.0, reconnect_min_s=0.2, reconnect_max_s=1.0,
    )  # fmt: skip
    return dataclasses.replace(base, **over)


async def with_sim(site: SiteConfig, options: SimOptions,
                   body: Callable[[PlcSim], Awaitable[Any]]) -> Any:  # fmt: skip
    sim = PlcSim(site, options)
    await sim.start()
    try:
        return await body(sim)
    finally:
        await sim.stop()


class Running:
    """A PlcClient running its reconnecting loop as a task; samples collected in order."""

    def __init__(self, settings: ClientSettings) -> None:
        self.samples: list[PlcSample] = []
        self.client = PlcClient(settings, self.samples.append)
        self.stop = threading.Event()
        self.task: asyncio.Task[None] | None = None

    async def __aenter__(self) -> Running:
        self.task = asyncio.create_task(self.client.run(self.stop))
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.stop.set()
        assert self.task is not None
        await asyncio.wait_for(self.task, 10.0)

    async def wait_for(self, predicate: Callable[[], bool], timeout_s: float = WAIT_S) -> bool:
        return await wait_until_async(predicate, timeout_s)


def plc_site_text(tmp: Path, pki: Pki, bus_port: int, plc_port: int, extra: str = "") -> str:
    """The embedded default site on bus port ``bus_port`` with a secure [plc] (collector) and
    [plc.sim] section for ``pki`` on ``plc_port``; the password in a 0600 file under ``tmp``;
    ``extra`` goes between them (e.g. a [plc.commands] table)."""
    (tmp / "pw").write_text(PASSWORD + "\n")
    os.chmod(tmp / "pw", 0o600)
    text = resources.files("roadtwin").joinpath("data/site_default.toml").read_text("utf-8")
    text = text.replace('"tcp/127.0.0.1:7447"', f'"tcp/127.0.0.1:{bus_port}"')  # connect, listen
    plc = f"""[plc]
endpoint = "opc.tcp://127.0.0.1:{plc_port}"
machine = "RH1"
security_policy = "Basic256Sha256"
security_mode = "SignAndEncrypt"
username = "{USER}"
password_file = "{tmp / 'pw'}"
certificate = "{pki.site.client}"
private_key = "{pki.site.client_key}"
trusted_dir = "{pki.site.trusted_dir}"
sample_interval_ms = 100.0
reconnect_min_s = 0.2
reconnect_max_s = 1.0
health_interval_s = 0.3
{extra}
[plc.sim]
endpoint = "opc.tcp://127.0.0.1:{plc_port}"
certificate = "{pki.site.server}"
private_key = "{pki.site.server_key}"
trusted_dir = "{pki.site.trusted_dir}"
users_file = "{pki.users_file}"
update_interval_ms = 100.0
"""
    return text.replace("[plc]\n", plc, 1)

