"""The package rules (docs/architecture.md), checked on the source and on what importing loads.

- pigps/ is a function of arrays: no transport, wire, CLI or simulator, none of our others;
- proto/ is the wire contract and stands alone: nothing of ours but itself;
- workers/ never imports services/ (a worker host needs no learner);
- nothing but lab/ imports lab/: the product runs without the lab.
"""

import ast
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
OURS = {"pigps", "proto", "workers", "services", "lab"}
THIRD_PARTY_BANNED = {"pigps": {"zenoh", "msgpack", "typer", "mujoco"}}
# Which of our packages each package may import (itself included).
ALLOWED = {
    "pigps": {"pigps"},
    "proto": {"proto"},
    "workers": {"workers", "pigps", "proto"},
    "services": {"services", "workers", "pigps", "proto"},
    "lab": OURS,
}


def imported_roots(path: pathlib.Path) -> set[str]:
    """The top-level names every import statement of one source file names."""
    roots = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            roots |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            roots.add(node.module.split(".")[0])
    return roots


def offenders(package: str, root: pathlib.Path = ROOT) -> list[str]:
    banned = (OURS - ALLOWED[package]) | THIRD_PARTY_BANNED.get(package, set())
    return [
        f"{path.relative_to(root)} imports {name}"
        for path in sorted((root / package).rglob("*.py"))
        for name in sorted(imported_roots(path) & banned)
    ]


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_no_forbidden_imports_in_source(package):
    assert offenders(package) == []


def test_the_check_catches_a_forbidden_import(tmp_path):
    for package in ("proto", "workers", "services"):
        (tmp_path / package).mkdir()
    (tmp_path / "proto" / "bad.py").write_text("from pigps.policy import GlobalPolicy\n")
    (tmp_path / "workers" / "bad.py").write_text("import services.learner\n")
    (tmp_path / "services" / "bad.py").write_text("def f():\n    from lab import cli\n")
    assert offenders("proto", tmp_path) == ["proto/bad.py imports pigps"]
    assert offenders("workers", tmp_path) == ["workers/bad.py imports services"]
    assert offenders("services", tmp_path) == ["services/bad.py imports lab"]


def _loaded_by_importing(package: str, watched: set[str]) -> list[str]:
    modules = [
        ".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
        for p in (ROOT / package).rglob("*.py")
    ]
    code = (
        "import importlib, sys\n"
        f"for m in {modules!r}: importlib.import_module(m)\n"
        f"print(sorted(set(m.split('.')[0] for m in sys.modules) & {watched!r}))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True
    )
    return ast.literal_eval(out.stdout.strip())


def test_importing_pigps_loads_no_transport_wire_cli_or_simulator():
    assert _loaded_by_importing("pigps", THIRD_PARTY_BANNED["pigps"] | OURS - {"pigps"}) == []


@pytest.mark.parametrize("package", ["proto", "workers", "services"])
def test_importing_the_product_loads_no_lab(package):
    assert _loaded_by_importing(package, {"lab"}) == []
