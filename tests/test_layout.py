"""The package layout's rules (docs/architecture.md): which subpackage may import which, no import
cycles between files, files and functions of a readable size, nothing set at import."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "fastdp"
# subpackage -> the fastdp subpackages it may import (fastdp itself, fastdp.errors and
# fastdp.progress are open to all); the cli may import everything
ALLOWED = {
    "envs": set(),
    "data": set(),
    "deploy": set(),
    "sources": {"envs", "data"},
    "policy": {"data", "deploy"},  # deploy: the warm-start prior names (numpy only)
    "rollout": {"envs", "deploy"},
    "training": {"envs", "data", "policy", "rollout"},
    "export": {"data", "policy", "deploy"},
    "viz": {"data", "rollout"},  # Rerun recordings of datasets and rollouts
    "bench": {"envs", "data", "sources", "policy", "rollout", "training"},  # fastdp bench
}
SHARED = {"errors", "geometry", "progress"}
MAX_FILE_LINES = 450
MAX_FUNCTION_LINES = 80


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _imports(module: str, path: Path, known: set[str]) -> set[str]:
    """The fastdp modules `module` imports, at the top or inside functions."""
    found = set()
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1])
                base = f"{base}.{node.module}" if node.module else base
            # `from fastdp.x import y`: y may be a module or a name in x
            names = [
                f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names
            ]
        else:
            continue
        found.update(n for n in names if n.split(".")[0] == "fastdp" and n in known)
    return found - {module}


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    known = set(modules)
    return {m: _imports(m, p, known) for m, p in modules.items()}


def _room(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


def test_subpackages_import_only_the_rooms_below_them():
    wrong = []
    for module, imported in _graph().items():
        room = _room(module)
        if room not in ALLOWED:
            continue
        for other in imported:
            other_room = _room(other)
            if other_room in (None, room) or other_room in SHARED:
                continue
            if other_room not in ALLOWED[room]:
                wrong.append(f"{module} imports {other}")
    assert not wrong, "\n".join(sorted(wrong))


def test_no_import_cycle_between_files():
    graph = _graph()
    # package __init__ files re-export their own modules; an edge into a package's own
    # __init__ from inside it is the only kind of back edge that Python resolves lazily
    state: dict[str, int] = {}
    cycles = []

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycles.append(" -> ".join(stack[stack.index(nxt) :] + [nxt]))
            elif nxt not in state:
                visit(nxt, stack)
        stack.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [])
    assert not cycles, "\n".join(cycles)


def test_files_and_functions_are_of_a_readable_size():
    long = []
    for path in sorted(PACKAGE.rglob("*.py")):
        text = path.read_text()
        name = path.relative_to(PACKAGE.parent)
        if text.count("\n") > MAX_FILE_LINES:
            long.append(f"{name}: {text.count(chr(10))} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                # the body: a Typer command's option declarations are its signature
                length = node.end_lineno - node.body[0].lineno + 1
                if length > MAX_FUNCTION_LINES:
                    long.append(f"{name}:{node.lineno} {node.name}() has {length} lines")
    assert not long, "\n".join(long)


@pytest.mark.parametrize(
    "module", ["fastdp.envs", "fastdp.data", "fastdp.policy", "fastdp.deploy", "fastdp.cli.main"]
)
def test_importing_sets_no_environment_variable(module):
    # the libraries underneath set some of their own (e.g. pygame's prompt switch): import them
    # first, so that what changes after is fastdp's doing
    libraries = ["numpy", "torch", "gymnasium", "mujoco", "metaworld", "zarr", "typer", "rich"]
    code = (
        "import importlib, os\n"
        f"for name in {libraries!r}:\n"
        "    try: importlib.import_module(name)\n"
        "    except ImportError: pass\n"
        "before = dict(os.environ); "
        f"importlib.import_module({module!r}); "
        "changed = sorted(k for k in set(before) | set(os.environ) "
        "if before.get(k) != os.environ.get(k)); print(changed)"
    )
    env = {"PATH": "/usr/bin:/bin", "HOME": str(Path.home())}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
    )
    assert out.stdout.strip() == "[]", out.stdout


def test_deploy_never_imports_torch():
    code = (
        "import sys, fastdp.deploy, fastdp.deploy.ops; "
        "print([m for m in sys.modules if m == 'torch' or m.startswith('torch.')][:3])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout
