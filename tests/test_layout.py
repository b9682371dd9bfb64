"""The floor plan, checked from the code itself.

Every module is imported as ``driftswarm.<package>``, and a package imports only from
the floors below its own (read from each module's ``import`` statements with ``ast``,
deferred imports and ``TYPE_CHECKING`` blocks included). Third-party libraries that
carry a role stay in the room that has that role. The theory package, walked whole,
loads no bus, serializer, recording, viewer or plotting library. The wheel installs
one top-level name.
"""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
import tomllib
import venv
from pathlib import Path

import pytest

from tests.procs import ROOT

FLOORS = {"schema": 1, "theory": 2, "runtime": 3, "agents": 4, "world": 4,
          "analysis": 5, "viz": 5, "deploy": 6, "cli": 7}
"""Package → floor: a package may import its own modules and those of lower floors."""

ROLE_LIBRARIES = {
    "msgpack": {"schema.codec"},
    "mcap": {"runtime.recorder"},
    "rerun": {"viz.rerun_sink"},
    "matplotlib": {"analysis.report", "analysis.robustness_map", "analysis.body_maps"},
    "pandas": {"runtime.run_data"},
    "pyarrow": {"analysis.export"},
    "foxglove": {"analysis.foxglove"},
    "cryptography": {"deploy.certs"},
    "zenoh": {"runtime.bus", "agents.node", "world.node", "viz.view", "deploy.supervisor",
              "deploy.inject"},
}
"""Library → the only modules allowed to import it."""

THEORY_MAY_IMPORT = {"numpy", "scipy"}


def project_modules() -> dict[str, Path]:
    """``package.module`` → file, for every module of every package (no whitelist)."""
    out = {}
    for pkg in FLOORS:
        for path in sorted((ROOT / pkg).glob("*.py")):
            name = pkg if path.stem == "__init__" else f"{pkg}.{path.stem}"
            out[name] = path
    return out


def imports_of(path: Path) -> list[tuple[str, int]]:
    """Every absolute module name ``path`` imports, with its line."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{path}:{node.lineno}: relative import"
            base = node.module or ""
            out.append((base, node.lineno))
            # `from driftswarm import theory` imports the package driftswarm.theory
            if base == "driftswarm":
                out += [(f"driftswarm.{a.name}", node.lineno) for a in node.names]
    return out


def test_every_package_is_on_the_floor_plan() -> None:
    found = {p.parent.name for p in ROOT.glob("*/__init__.py")} - {"tests", "bench", "api"}
    assert found == set(FLOORS), "a package is missing from (or not on) the floor plan"


def test_each_folder_is_installed_under_the_one_namespace() -> None:
    """pyproject maps ``driftswarm`` to ``api/`` and ``driftswarm.<pkg>`` to ``<pkg>/``."""
    conf = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    want = {"driftswarm": "api", **{f"driftswarm.{p}": p for p in FLOORS}}
    assert conf["package-dir"] == want
    assert sorted(conf["packages"]) == sorted(want)


def test_no_tracked_symlinks() -> None:
    """Every module exists at one path under one name."""
    out = subprocess.run(["git", "ls-files", "-s"], cwd=ROOT, capture_output=True, text=True,
                         check=True).stdout
    links = [line.split("\t", 1)[1] for line in out.splitlines() if line.startswith("120000")]
    assert not links, f"tracked symlinks: {links}"


PAIRED_NAMES = {"__init__", "__main__", "core", "node"}
"""Names more than one package may use: the package files, and agents'/world's "a pure
core each, and a thin Zenoh node around it" (one floor, one pattern)."""


def test_no_two_modules_share_a_name() -> None:
    """A module's file name says what it holds, once in the whole tree (bench included)."""
    seen: dict[str, list[str]] = {}
    for mod, path in all_modules().items():
        seen.setdefault(path.stem, []).append(mod)
    dup = {k: v for k, v in seen.items() if len(v) > 1 and k not in PAIRED_NAMES}
    assert not dup, f"modules sharing a name: {dup}"


@pytest.mark.parametrize("pkg", [*FLOORS, "api"])
def test_a_folder_imported_by_its_own_name_is_refused(pkg: str) -> None:
    """From the repository root, ``import agents.node`` would give a second module object
    beside ``driftswarm.agents.node``: it raises ImportError naming the right import."""
    stems = [p.stem for p in sorted((ROOT / pkg).glob("*.py"))]
    module = next((s for s in stems if s not in ("__init__", "__main__")), "__init__")
    right = "driftswarm" if pkg == "api" else f"driftswarm.{pkg}"
    own, good = ((pkg, right) if module == "__init__"
                 else (f"{pkg}.{module}", f"{right}.{module}"))
    res = subprocess.run([sys.executable, "-c", f"import {own}"], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert res.returncode != 0
    last = res.stderr.strip().splitlines()[-1]
    assert last.startswith("ImportError:") and f"import {right}" in last, last
    # and the right import works from the same place, to the one file
    res = subprocess.run([sys.executable, "-c", f"import {good} as m; print(m.__file__)"],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert Path(res.stdout.strip()).resolve() == (ROOT / pkg / f"{module}.py").resolve()


def test_imports_point_down_the_floor_plan() -> None:
    bad = []
    stdlib = set(sys.stdlib_module_names)
    for mod, path in project_modules().items():
        pkg = mod.split(".")[0]
        for name, line in imports_of(path):
            top = name.split(".")[0]
            where = f"{path.relative_to(ROOT)}:{line}: {mod} imports {name}"
            if top in FLOORS:
                bad.append(f"{where} (import it as driftswarm.{name})")
            elif top == "driftswarm" and name != "driftswarm":
                target = name.split(".")[1]
                if target not in FLOORS:
                    bad.append(f"{where} (no such package)")
                elif target != pkg and FLOORS[target] >= FLOORS[pkg]:
                    bad.append(f"{where} (floor {FLOORS[target]} from floor {FLOORS[pkg]})")
            elif name == "driftswarm":
                bad.append(f"{where} (the package root is the public API, not for modules)")
            elif top in ROLE_LIBRARIES and mod not in ROLE_LIBRARIES[top]:
                bad.append(f"{where} ({top} belongs to {sorted(ROLE_LIBRARIES[top])})")
            elif pkg == "theory" and top not in stdlib and top not in THEORY_MAY_IMPORT:
                bad.append(f"{where} (theory imports only numpy, scipy and the stdlib)")
    assert not bad, "\n".join(bad)


def all_modules() -> dict[str, Path]:
    """Full dotted name → file, for every module of the installed namespace and of bench."""
    out = {("driftswarm" if mod == "__init__" else f"driftswarm.{mod}"): path
           for mod, path in [("__init__", ROOT / "api" / "__init__.py")]}
    out |= {f"driftswarm.{mod}": path for mod, path in project_modules().items()}
    for path in sorted((ROOT / "bench").glob("*.py")):
        out["bench" if path.stem == "__init__" else f"bench.{path.stem}"] = path
    return out


def test_no_import_cycle() -> None:
    """No circle of imports anywhere, bench included, counting imports inside functions
    (``imports_of`` walks the whole tree of each module)."""
    modules = all_modules()
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for mod, path in modules.items():
        for name, _ in imports_of(path):
            parts = name.split(".")
            # the module itself if it is one, else the package it names
            target = next((".".join(parts[:k]) for k in range(len(parts), 0, -1)
                           if ".".join(parts[:k]) in modules), None)
            if target is not None and target != mod and not mod.startswith(target + "."):
                graph[mod].add(target)
    state: dict[str, int] = {}

    def visit(node: str, trail: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                raise AssertionError("import cycle: " + " -> ".join([*trail, node, nxt]))
            if nxt not in state:
                visit(nxt, [*trail, node])
        state[node] = 2

    for mod in sorted(graph):
        if mod not in state:
            visit(mod, [])


def test_theory_package_walked_whole_loads_no_io_library() -> None:
    """Import every module of ``driftswarm.theory`` (found by walking the package, not
    listed) in a fresh interpreter, and look at what came along."""
    forbidden = ("zenoh", "msgpack", "mcap", "rerun", "matplotlib")
    code = (
        "import importlib, pkgutil, sys\n"
        "import driftswarm.theory as th\n"
        "names = [m.name for m in pkgutil.walk_packages(th.__path__, 'driftswarm.theory.')]\n"
        "for name in names: importlib.import_module(name)\n"
        f"bad = sorted(m for m in sys.modules if m.split('.')[0] in {forbidden!r})\n"
        "print(len(names), ','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, cwd=ROOT, check=True)
    count, bad = out.stdout.split(" ", 1)
    assert int(count) == len([m for m in project_modules() if m.startswith("theory.")])
    assert bad.strip() == "", f"the theory package pulled in: {bad}"


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_wheel_installs_one_top_level_name(tmp_path: Path) -> None:
    """Build the wheel from a copy of the tree, install it into a fresh venv, and list
    what landed in site-packages."""
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "api", *FLOORS):
        item = ROOT / name
        if item.is_dir():
            shutil.copytree(item, src / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(item, src / name)
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps",
                    "--no-build-isolation", "-w", str(wheels), str(src)],
                   check=True, timeout=240, capture_output=True)
    (wheel,) = wheels.glob("driftswarm-*.whl")
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    py = env_dir / "bin" / "python"
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                          check=True, capture_output=True, text=True).stdout.strip()
    before = set(os.listdir(site))
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target",
                    site, str(wheel)], check=True, timeout=120, capture_output=True)
    added = set(os.listdir(site)) - before
    tops = {a for a in added if not a.endswith((".dist-info", ".pth")) and a != "bin"}
    assert tops == {"driftswarm"}, f"the wheel installs top-level names {sorted(tops)}"
    (info,) = [a for a in added if a.endswith(".dist-info")]
    top_level = Path(site, info, "top_level.txt")
    if top_level.exists():
        assert top_level.read_text().split() == ["driftswarm"]
    # the installed copy is a whole package: every subpackage is there as files
    for pkg in FLOORS:
        assert (Path(site) / "driftswarm" / pkg / "__init__.py").is_file(), pkg
    # and it imports from the fresh environment (its dependencies from this one)
    deps = [p for p in sys.path if p.endswith("site-packages")]
    res = subprocess.run([str(py), "-c", "import driftswarm.schema.scenario as s, driftswarm;"
                          "print(s.__file__); print(sorted(driftswarm.__all__))"],
                         capture_output=True, text=True, timeout=60, cwd=tmp_path,
                         env={"PATH": os.environ.get("PATH", ""),
                              "PYTHONPATH": os.pathsep.join(deps)})
    assert res.returncode == 0, res.stderr
    assert res.stdout.splitlines()[0].startswith(site)
    assert "load_run" in res.stdout and "predict" in res.stdout
