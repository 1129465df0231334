"""The package layout's arrows (README, "What is here"): every import of every module of companion and
sitl_stub, read from its source (ast, lazy imports inside functions included), against the table of
what each part may import. A broken arrow fails here with the module, the line and the import."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# companion's parts, and the modules that belong to none (base: read by every part)
PARTS = ("model", "control", "estimation", "link", "logs", "importers", "service", "analysis", "experiments",
         "fleet")
BASE = {"companion", "companion.config_tables", "companion.os_thread", "companion.__main__"}
ANY_PART = set(PARTS) | {"base", "cli", "sitl_stub"}

# what each part may import, of companion's parts and of the third-party libraries that mark a layer
MAY_IMPORT = {
    "base": {"base", "cli"},
    "model": {"model", "base"},
    "control": {"control", "model", "base"},
    "estimation": {"estimation", "model", "base"},
    "link": {"link", "model", "base", "pymavlink"},
    "logs": {"logs", "base", "mcap"},
    # other autopilots' logs into the service's layout: they build MAVLink frames and write the log's format
    "importers": {"importers", "logs", "link", "base", "pymavlink", "pyulog"},  # link: its MAVLink dialect only
    "service": {"service", "link", "estimation", "logs", "model", "base", "pymavlink"},
    # the offline tools parse logged frames with the link's parser, and replay drives the service's code
    "analysis": {"analysis", "logs", "estimation", "service", "link", "model", "base"},
    "experiments": ANY_PART | {"pymavlink", "mcap", "pyulog", "distributed"},
    # many flights: the offline tools per flight, on Dask
    "fleet": {"fleet", "analysis", "importers", "service", "logs", "model", "base", "distributed", "dask"},
    "cli": ANY_PART - {"sitl_stub"},
    # the SITL is the vehicle: it builds on the physics, the controller and the log writer, never on the
    # service's side (estimation, link, service, analysis)
    "sitl_stub": {"sitl_stub", "model", "control", "logs", "base", "pymavlink"},
}
LAYER_LIBRARIES = {"pymavlink", "mcap", "pyulog", "distributed", "dask"}  # who may import these is in MAY_IMPORT too


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def part_of(module: str) -> str | None:
    """The part a module of ours belongs to, or the layer library it is; None for anything else."""
    top = module.split(".")[0]
    if top == "sitl_stub":
        return "sitl_stub"
    if top in LAYER_LIBRARIES:
        return top
    if top != "companion":
        return None
    if module in BASE:
        return "base"
    if module == "companion.cli":
        return "cli"
    second = module.split(".")[1] if "." in module else ""
    return second if second in PARTS else f"unplaced:{module}"


def imports_of(path: Path):
    """(line, imported module) for every import statement, at any depth."""
    tree = ast.parse(path.read_text(), str(path))
    package = module_name(path) if path.name == "__init__.py" else module_name(path).rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            yield node.lineno, mod
            for alias in node.names:  # `from companion import calibrate`: the submodule is the import
                yield node.lineno, f"{mod}.{alias.name}"


def sources():
    return sorted(p for top in ("companion", "sitl_stub") for p in (ROOT / top).rglob("*.py"))


def violations() -> list[str]:
    out = []
    known = {module_name(p) for p in sources()}
    for path in sources():
        me = part_of(module_name(path))
        if me is None or me.startswith("unplaced:"):
            out.append(f"{path.relative_to(ROOT)}: belongs to no part of the layout")
            continue
        for line, mod in imports_of(path):
            if mod.startswith(("companion", "sitl_stub")) and mod not in known and \
                    mod.rpartition(".")[0] in known:
                continue  # `from package import name`: a name, not a module
            target = part_of(mod)
            if target is None:
                continue
            if target.startswith("unplaced:") or target not in MAY_IMPORT[me]:
                out.append(f"{path.relative_to(ROOT)}:{line}: {me} imports {mod} ({target})")
    return out


def test_every_import_follows_the_arrows_of_the_layout():
    found = violations()
    assert not found, "imports that break the layout:\n" + "\n".join(found)


def test_companion_top_level_holds_only_the_cli_and_the_base():
    top = sorted(p.name for p in (ROOT / "companion").glob("*.py"))
    assert top == ["__init__.py", "__main__.py", "cli.py", "config_tables.py", "os_thread.py"]


def test_the_check_sees_a_broken_arrow(tmp_path, monkeypatch):
    """The check itself can fail: an estimation module that imports the link, and a service module that
    imports the SITL, are both reported."""
    fake = tmp_path / "companion" / "estimation"
    fake.mkdir(parents=True)
    (tmp_path / "companion" / "service").mkdir()
    (fake / "bad.py").write_text("def f():\n    from companion.link.ingest import Ingest\n")
    (tmp_path / "companion" / "service" / "bad.py").write_text("import sitl_stub.simulation\n")
    (tmp_path / "sitl_stub").mkdir()
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    found = violations()
    assert any("estimation imports companion.link.ingest" in v for v in found), found
    assert any("service imports sitl_stub.simulation" in v for v in found), found


@pytest.mark.parametrize("module", ["companion/cli.py", "companion/service/stopping.py",
                                    "companion/config_tables.py"])
def test_what_companion_run_loads_before_its_stop_handlers_is_the_standard_library(module):
    """`companion run` installs its SIGTERM handler before anything slow is imported: these modules'
    top-level imports are the standard library's and companion's own light ones."""
    tree = ast.parse((ROOT / module).read_text())
    for node in tree.body:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
            for name in names:
                top = name.split(".")[0]
                assert top in sys.stdlib_module_names or name in ("companion", "companion.config_tables"), \
                    f"{module}:{node.lineno} imports {name} at the top"
