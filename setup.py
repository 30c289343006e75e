"""Build step of the wheel: the twin view's npm packages go into the package, at build time.

Everything else is in pyproject.toml. A wheel (``python -m build --wheel``, ``pip wheel .``)
gets the files of three.js and uPlot that the page loads (``roadtwin/dashboard/static/app.js`` imports
``three`` and ``three/addons/controls/OrbitControls.js``) copied from ``node_modules/`` (``npm
ci`` puts them there; ``ROADTWIN_NODE_MODULES`` names another folder) into
``roadtwin/dashboard/vendor/three/``; nothing of node_modules is committed. The SQL migrations
of ``schemas/sql`` go into ``roadtwin/data/sql``. A build without
them fails with a message that says so. An editable install (``pip install -e .``) copies
nothing: a source checkout serves node_modules itself (roadtwin.dashboard.app.three_dir).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = Path(__file__).resolve().parent
#: The files of each npm package the page needs, relative to node_modules/<package>/.
VENDOR_FILES = {
    "three": (
        "LICENSE",
        "package.json",
        "build/three.module.js",
        "build/three.core.js",
        "examples/jsm/controls/OrbitControls.js",
    ),
    # the charts (roadtwin/dashboard/static/chart.js imports it; index.html links its CSS)
    "uplot": (
        "LICENSE",
        "package.json",
        "dist/uPlot.esm.js",
        "dist/uPlot.min.css",
    ),
}
#: Where they go inside the package.
VENDOR_DIR = Path("roadtwin", "dashboard", "vendor")
#: The SQL migrations (schemas/sql/<dialect>/NNNN_*.sql), which the twin store applies at its
#: start: into roadtwin/data/sql (roadtwin.twin_store.migrations falls back to that copy).
SQL_SRC, SQL_DIR = HERE / "schemas" / "sql", Path("roadtwin", "data", "sql")


def node_modules() -> Path:
    return Path(os.environ.get("ROADTWIN_NODE_MODULES") or HERE / "node_modules")


class BuildPyWithVendor(build_py):
    """build_py, then the npm files of VENDOR_FILES into the build tree."""

    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):
            return
        src = node_modules()
        missing = [
            f"{pkg}/{rel}"
            for pkg, files in VENDOR_FILES.items()
            for rel in files
            if not (src / pkg / rel).is_file()
        ]
        if missing:
            raise SystemExit(
                f"roadtwin wheel: the twin view's npm files are missing from {src}: "
                f"{', '.join(missing)}. Run `npm ci` at the repository root first "
                "(or set ROADTWIN_NODE_MODULES to a node_modules folder)."
            )
        for pkg, files in VENDOR_FILES.items():
            for rel in files:
                dst = Path(self.build_lib) / VENDOR_DIR / pkg / rel
                dst.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(src / pkg / rel, dst)
        sql = sorted(SQL_SRC.glob("*/*.sql"))
        if not sql:
            raise SystemExit(f"roadtwin wheel: no SQL migrations under {SQL_SRC}")
        for path in sql:
            dst = Path(self.build_lib) / SQL_DIR / path.relative_to(SQL_SRC)
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(path, dst)


setup(cmdclass={"build_py": BuildPyWithVendor})
