"""Red team, issue 22 items 3 and 5 (history): a stranger cannot lock the operator out; the
history API answers 400 to out-of-range input.

A real twin view (HTTPS, scrypt users file) on a real zenoh router, the client from two
loopback addresses (127.0.0.1 the attacker, 127.0.0.2 the operator's console).
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from dashboard_fixtures import DashRig, rig_fixture
from roadtwin.dashboard.auth import LoginLimiter

pytestmark = pytest.mark.integration

ATTACKER, OPERATOR_HOST = "127.0.0.1", "127.0.0.2"


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DashRig]:
    yield from rig_fixture(tmp_path_factory.mktemp("hostile-login"), with_plc=False)


def _login(rig: DashRig, password: str, source: str) -> int:
    return rig.http("POST", "/api/login", {"user": "operator", "password": password},
                    source=source)[0]  # fmt: skip


def test_wrong_passwords_from_one_source_do_not_lock_out_another(rig: DashRig) -> None:
    attempts = rig.site.dashboard.login_attempts
    for _ in range(attempts):
        assert _login(rig, "guess", ATTACKER) == 401
    # the attacker's address is stopped, before any password hashing
    assert _login(rig, rig.password, ATTACKER) == 429
    assert _login(rig, "guess", ATTACKER) == 429
    # the operator, from a console that has not failed, gets in (delayed, not refused)
    assert _login(rig, rig.password, OPERATOR_HOST) == 200
    c = rig.counters()
    assert c["login.failed"] >= attempts and c["login.limited"] >= 2 and c["login.ok"] >= 1
    assert c["login.delayed"] >= 1  # the account was being guessed at: a backoff, logged


def test_an_account_under_attack_is_slowed_never_locked() -> None:
    now = [0.0]
    lim = LoginLimiter(5, 60.0, lambda: now[0], base_delay_s=0.25, max_delay_s=2.0)
    for i in range(40):  # many sources, each below its own limit
        lim.failed(f"addr:10.0.0.{i // 4}", "user:operator")
    assert not lim.limited("addr:10.0.0.200", "user:operator")  # a clean source: never 429
    assert lim.delay_s("user:operator") == 2.0  # the backoff is capped
    assert lim.limited("addr:10.0.0.0", "user:operator") is False  # 4 < 5 failures
    lim.failed("addr:10.0.0.0", "user:operator")
    assert lim.limited("addr:10.0.0.0", "user:operator")  # that source is now stopped
    now[0] = 61.0  # the window passes
    assert lim.delay_s("user:operator") == 0.0 and not lim.limited("addr:10.0.0.0")


@pytest.mark.parametrize("query", [
    "from_ns=9223372036854775808&to_ns=9223372036854775808",  # 2^63
    "from_ns=9223372036854775807&to_ns=99999999999999999999999",
    "from_ns=-1&to_ns=10", "from_ns=nan", "from_ns=NaN&to_ns=1", "from_ns=inf",
    "from_ns=1e3", "from_ns=abc", "from_ns=&to_ns=", "from_ns=1&to_ns=2&max_points=nan",
    "from_ns=1&to_ns=2&max_points=99999999999999999999", "since_s=1e400", "since_s=-inf",
    "since_s=0x10", "from_ns=0&to_ns=-5",
])  # fmt: skip
def test_history_out_of_range_is_400_not_500(rig: DashRig, query: str) -> None:
    status, _, body = rig.http("GET", f"/api/history?machine=RH1&{query}")
    assert status == 400 and "error" in body, (query, status, body)
