"""Services never import one another, nor does shared code import a service
(docs/architecture.md), and the site file loads without a transport or OPC UA library: the
import arrows of the package, walked from the source."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "services" / "roadtwin"
EXAMPLE = ROOT / "deploy" / "site.example.toml"

#: The folders of services (and of the offline stats): none may import another.
SERVICE_FOLDERS = frozenset({
    "archive", "dashboard", "foxglove_live", "locator", "plc", "pose_fusion", "stats",
    "twin_store", "uwb_ingest",
})  # fmt: skip
#: Libraries every service may use (pure numerics; the simulator).
LIBRARY_FOLDERS = frozenset({"geometry", "sim"})
#: The neutral homes of what services share (issue 25, docs/architecture.md "Layout"): any
#: service may import them; they import no launcher.
SHARED_FOLDERS = frozenset({"archive_format", "bus", "commands", "security", "store"})
#: The launcher of the whole site (`roadtwin up`, split out of up.py as cli.py beside it): it
#: provisions and starts the services, so it may import them; no service imports it.
LAUNCHER_FOLDERS = frozenset({"up"})

#: The modules at the package root that front services and may import them (the launcher's
#: folder is in LAUNCHER_FOLDERS): the command line, and `roadtwin evaluate`, which composes the
#: locator's and pose fusion's offline batch chains over a simulated site as `roadtwin locate`
#: and `roadtwin pose` (cli.py) do over files. What it runs is those services' own logic, so it
#: is not moved out of them; like cli.py, no service, library or shared code imports it. Every
#: other module outside the service folders is shared code: it imports no service folder.
FRONT_ENDS = frozenset({"cli", "evaluate"})

#: The arrows left today: none since issue 25 moved the shared code to neutral homes
#: (docs/architecture.md, "Layout"). A new arrow fails the test; should one ever have to be
#: tolerated for a while, list it here (and it fails the test once it is gone).
KNOWN_ARROWS: frozenset[tuple[str, str]] = frozenset()
#: Arrows from shared code (a library, a shared home or a root module) into a service folder
#: left today: none since session 12 moved the simulated PLC's model to sim/machine_dynamics.py
#: (docs/architecture.md, "What is left"). A new arrow fails the test; should one ever have to
#: be tolerated for a while, list it here (and it fails the test once it is gone).
KNOWN_SHARED_ARROWS: frozenset[tuple[str, str]] = frozenset()
#: Arrows issue 25 removed: they must not come back.
REMOVED = {
    ("dashboard", "plc.security"): "roadtwin.security.passwords",
    ("dashboard", "twin_store"): "roadtwin.store.common",
    ("foxglove_live", "archive.writer"): "roadtwin.schemas_gen.message_schema_bytes",
    ("stats", "twin_store"): "roadtwin.store.common",
    ("locator", "archive.reader"): "roadtwin.archive_format.reader",
    ("pose_fusion", "archive.reader"): "roadtwin.archive_format.reader",
    ("stats", "archive.reader"): "roadtwin.archive_format.reader",
    ("foxglove_live", "archive.foxglove"): "roadtwin.archive_format.foxglove",
    ("dashboard", "plc.command_client"): "roadtwin.commands.client",
    ("dashboard", "plc.commands"): "roadtwin.commands.signing",
    ("dashboard", "plc.variables"): "roadtwin.plc_variables",
}


def _imports(path: Path) -> list[str]:
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append(node.module)
            out.extend(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.extend(a.name for a in node.names)
    return out


def arrows() -> dict[tuple[str, str], list[str]]:
    """(from folder, to folder) -> "file imports module" lines, for every cross-folder import
    between two service folders."""
    found: dict[tuple[str, str], list[str]] = {}
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(PKG)
        if len(rel.parts) < 2 or rel.parts[0] not in SERVICE_FOLDERS:
            continue
        for name in _imports(path):
            parts = name.split(".")
            if parts[0] == "roadtwin" and len(parts) > 1 and parts[1] in SERVICE_FOLDERS \
                    and parts[1] != rel.parts[0]:  # fmt: skip
                found.setdefault((rel.parts[0], parts[1]), []).append(f"{rel} imports {name}")
    return found


def shared_arrows() -> dict[tuple[str, str], list[str]]:
    """(from folder or root module, to service folder) -> "file imports module" lines, for every
    import of a service folder by code outside the service folders, the launcher and the front
    ends."""
    found: dict[tuple[str, str], list[str]] = {}
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(PKG)
        src = rel.parts[0] if len(rel.parts) > 1 else rel.stem
        if src in SERVICE_FOLDERS | LAUNCHER_FOLDERS | FRONT_ENDS:
            continue
        for name in _imports(path):
            parts = name.split(".")
            if parts[0] == "roadtwin" and len(parts) > 1 and parts[1] in SERVICE_FOLDERS:
                found.setdefault((src, parts[1]), []).append(f"{rel} imports {name}")
    return found


def test_every_folder_is_classified() -> None:
    folders = {p.name for p in PKG.iterdir() if (p / "__init__.py").exists()}
    assert folders == SERVICE_FOLDERS | LIBRARY_FOLDERS | SHARED_FOLDERS | LAUNCHER_FOLDERS


def test_no_service_imports_another() -> None:
    got = arrows()
    new = {k: v for k, v in got.items() if k not in KNOWN_ARROWS}
    assert not new, "services import one another (move the shared code to a neutral module): " \
        + "; ".join(line for lines in new.values() for line in lines)  # fmt: skip
    gone = KNOWN_ARROWS - set(got)
    assert not gone, f"arrows gone: delete them from KNOWN_ARROWS: {sorted(gone)}"


def test_no_shared_code_imports_a_service() -> None:
    """A library, a shared home (bus/ included: its access control reads the shard layout from
    roadtwin.sharding, not from locator/ or uwb_ingest/) or a root module imports no service
    folder; only the launcher (up/) and the front ends (cli.py) may."""
    got = shared_arrows()
    new = {k: v for k, v in got.items() if k not in KNOWN_SHARED_ARROWS}
    assert not new, "shared code imports a service (move what it needs to a neutral module): " \
        + "; ".join(line for lines in new.values() for line in lines)  # fmt: skip
    gone = KNOWN_SHARED_ARROWS - set(got)
    assert not gone, f"arrows gone: delete them from KNOWN_SHARED_ARROWS: {sorted(gone)}"


def _unit(path: Path) -> str:
    """The folder of a package file, or the stem of a root module."""
    rel = path.relative_to(PKG)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def test_no_service_imports_the_launcher_or_a_front_end() -> None:
    """Nothing but the launcher and the front ends imports the launcher or a front end: a
    service, a library, a shared home or a shared root module that did would import every
    service through it."""
    fronts = LAUNCHER_FOLDERS | FRONT_ENDS
    back = [f"{path.relative_to(PKG)} imports {name}" for path in sorted(PKG.rglob("*.py"))
            if _unit(path) not in fronts
            for name in _imports(path)
            if name.split(".")[0] == "roadtwin" and len(name.split(".")) > 1
            and name.split(".")[1] in fronts]  # fmt: skip
    assert not back, back


def test_no_private_name_crosses_a_folder() -> None:
    """A name with a leading underscore is its folder's (or root module's) own: code elsewhere
    in the package imports a public one (archive/repair.py: the reader's TAIL_ERRORS)."""
    crossing = []
    for path in sorted(PKG.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if not (isinstance(node, ast.ImportFrom) and node.module and node.level == 0):
                continue
            parts = node.module.split(".")
            if parts[0] != "roadtwin" or len(parts) < 2 or parts[1] == _unit(path):
                continue
            crossing += [f"{path.relative_to(PKG)} imports {node.module}.{a.name}"
                         for a in node.names
                         if a.name.startswith("_") and not a.name.startswith("__")]  # fmt: skip
    assert not crossing, crossing


def test_the_removed_arrows_stay_removed() -> None:
    lines = [line for v in arrows().values() for line in v]
    for (src, dst), home in REMOVED.items():
        back = [ln for ln in lines if ln.startswith(f"{src}/") and f"roadtwin.{dst}" in ln]
        assert not back, f"{back}: use {home}"


def test_geometry_imports_no_service_and_no_io() -> None:
    for path in (PKG / "geometry").rglob("*.py"):
        for name in _imports(path):
            parts = name.split(".")
            assert parts[0] != "roadtwin" or parts[1] in ("geometry", "constants", "errors"), \
                f"{path.name} imports {name}"  # fmt: skip


def test_config_loads_without_zenoh_and_asyncua() -> None:
    code = (
        "import sys\n"
        "for m in ('zenoh', 'asyncua'): sys.modules[m] = None\n"
        "import roadtwin.config as c\n"
        f"c.load_site(None); c.load_site({str(EXAMPLE)!r})\n"
        "import roadtwin.security.passwords, roadtwin.store.common, roadtwin.constants\n"
        "import roadtwin.bus, roadtwin.bus.config, roadtwin.bus.anchor_keys\n"
        "from roadtwin.bus import config, anchor_keys\n"
        "assert sys.modules['zenoh'] is None and sys.modules['asyncua'] is None\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT / "services")}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stderr


def test_the_policy_names_of_config_are_the_plc_links() -> None:
    import pytest

    pytest.importorskip("asyncua")
    from roadtwin import config
    from roadtwin.plc import security

    assert set(config.PLC_POLICIES) == {security.POLICY_NONE, *security.POLICIES}
    assert set(config.PLC_MODES) == set(security.MODES)
    for entry in ("None", *security.ALL_SECURE):
        config.check_server_policy(entry)
        security.server_policy_type(entry)
    for bad in ("Basic128Rsa15:Sign", "Basic256Sha256", "Basic256Sha256:Encrypt"):
        with pytest.raises(config.ConfigError) as a:
            config.check_server_policy(bad)
        with pytest.raises(config.ConfigError) as b:
            security.server_policy_type(bad)
        assert str(a.value) == str(b.value)


def test_the_shared_test_modules_import_no_transport_at_module_level() -> None:
    """conftest.py (loaded by every test) and its helpers: zenoh only inside the fixtures that
    need it, so the geometry tests run without zenoh installed."""
    for name in ("conftest.py", "helpers.py", "netutil.py"):
        tree = ast.parse((ROOT / "tests" / name).read_text(encoding="utf-8"))
        top = [n for n in tree.body if isinstance(n, ast.Import | ast.ImportFrom)]
        mods = [a.name for n in top if isinstance(n, ast.Import) for a in n.names]
        mods += [n.module or "" for n in top if isinstance(n, ast.ImportFrom)]
        assert not [m for m in mods if m.split(".")[0] == "zenoh"
                    or m in ("roadtwin.bus", "roadtwin.bus.session")], name  # fmt: skip
