"""The built wheel carries the twin view: three.js from node_modules is inside (setup.py).

Builds the wheel from this checkout (``pip wheel . --no-deps``) and reads its file list; slow
(a minute on a loaded machine), so marked ``slow``. Needs node_modules (``npm ci``), as CI has.
"""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
VENDOR = "roadtwin/dashboard/vendor/three/"


def _build(tmp: Path, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "-q", "-w", str(tmp)]
    return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)


@pytest.mark.slow
def test_wheel_carries_the_page(tmp_path: Path) -> None:
    if not (ROOT / "node_modules" / "three" / "build" / "three.module.js").exists():
        pytest.fail("node_modules/three missing: run `npm ci` at the repository root")
    proc = _build(tmp_path, dict(os.environ))
    assert proc.returncode == 0, proc.stderr[-3000:]
    (wheel,) = tmp_path.glob("roadtwin-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for rel in ("build/three.module.js", "build/three.core.js",
                "examples/jsm/controls/OrbitControls.js", "LICENSE"):  # fmt: skip
        assert VENDOR + rel in names, rel
    for rel in ("dist/uPlot.esm.js", "dist/uPlot.min.css", "LICENSE"):  # the charts
        assert "roadtwin/dashboard/vendor/uplot/" + rel in names, rel
    for page in ("index.html", "app.js", "chart.js", "style.css"):
        assert f"roadtwin/dashboard/static/{page}" in names
    # the twin store's migrations (roadtwin.twin_store.migrations falls back to this copy)
    for sql in (ROOT / "schemas" / "sql").glob("*/*.sql"):
        rel = sql.relative_to(ROOT / "schemas" / "sql").as_posix()
        assert f"roadtwin/data/sql/{rel}" in names, rel
    # byte-identical to what npm installed
    z = zipfile.ZipFile(wheel)
    src = (ROOT / "node_modules" / "three" / "build" / "three.module.js").read_bytes()
    assert z.read(VENDOR + "build/three.module.js") == src
    # every module the page imports from three/addons is there
    app = (ROOT / "services/roadtwin/dashboard/static/app.js").read_text()
    for line in app.splitlines():
        if "from 'three/addons/" in line:
            rel = line.split("'three/addons/", 1)[1].split("'", 1)[0]
            assert VENDOR + "examples/jsm/" + rel in names, rel


@pytest.mark.slow
def test_wheel_without_node_modules_fails_loudly(tmp_path: Path) -> None:
    env = {**os.environ, "ROADTWIN_NODE_MODULES": str(tmp_path / "nowhere")}
    proc = _build(tmp_path, env)
    assert proc.returncode != 0
    assert "npm ci" in proc.stderr + proc.stdout
