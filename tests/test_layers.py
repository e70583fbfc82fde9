"""The house's import arrows point down (the repository's layout): read from the source, so a
new arrow upward fails here, naming the module and the import."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def imports(package: str) -> list[tuple[str, str]]:
    """(module file, imported module) for every import in `package`, relative imports resolved."""
    out = []
    for path in sorted((ROOT / package).rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                out += [(str(path.relative_to(ROOT)), a.name) for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = parts[:len(parts) - node.level + (path.name == "__init__.py")]
                    name = ".".join(base + ([node.module] if node.module else []))
                else:
                    name = node.module
                out += [(str(path.relative_to(ROOT)), name)]
    return out


def offenders(package: str, forbidden: tuple[str, ...]) -> list[str]:
    return [f"{m} imports {name}" for m, name in imports(package)
            if any(name == f or name.startswith(f + ".") for f in forbidden)]


@pytest.mark.parametrize("package,forbidden", [
    ("stats", ("sim_clients", "robot_client", "proxy", "perception")),   # readers of other worlds plug in
    ("perception", ("proxy", "sim_clients", "robot_client", "stats")),   # a library under the clients and the proxy
    ("proxy", ("sim_clients", "robot_client")),                          # the product stands alone
])
def test_no_package_imports_one_above_it(package, forbidden):
    assert offenders(package, forbidden) == []


def test_the_guidance_core_does_no_io_and_reads_the_side_channel_as_a_value():
    io = ("asyncio", "socket", "argparse", "picows", "websockets", "time", "threading")
    assert offenders("proxy/guidance", io) == []
    above = {name for _, name in imports("proxy/guidance")
             if name and name.startswith("proxy.") and not name.startswith("proxy.guidance")}
    assert above <= {"proxy.side_channel", "proxy.errors"}, above
