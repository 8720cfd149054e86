"""The package's layers import one way: robots <- control <- sim <- experiments, and only the
experiment app imports Hydra, OmegaConf and matplotlib (mujoco only where a file is loaded or stepped)."""
import ast
import subprocess
import sys
from pathlib import Path

import rnnctl
from tests.conftest import ROOT

LAYERS = ["robots", "control", "sim", "experiments"]
APP_ONLY = {"hydra", "omegaconf", "matplotlib"}


def imports_of(path: Path) -> set[str]:
    """Absolute names of the modules a file imports (relative imports resolved)."""
    pkg = path.relative_to(ROOT).with_suffix("").parts[:-1]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = list(pkg[: len(pkg) - node.level + 1]) if node.level else []
            out.add(".".join(base + ([node.module] if node.module else [])))
    return out


def test_layers_import_one_way_and_only_the_app_imports_hydra_and_matplotlib():
    for i, layer in enumerate(LAYERS):
        for path in (ROOT / "rnnctl" / layer).rglob("*.py"):
            names = imports_of(path)
            later = [n for n in names for above in LAYERS[i + 1:] if n.startswith(f"rnnctl.{above}")]
            assert not later, f"{path.relative_to(ROOT)} imports a later layer: {later}"
            if layer != "experiments":
                heavy = {n.split(".")[0] for n in names} & APP_ONLY
                assert not heavy, f"{path.relative_to(ROOT)} imports {heavy}"
            if "mujoco" in {n.split(".")[0] for n in names}:
                assert path.name in ("mjcf.py", "mujoco_plant.py"), f"{path.relative_to(ROOT)} imports mujoco"


def test_importing_rnnctl_loads_no_app_or_engine_modules():
    code = ("import sys, rnnctl; print(sorted({m.split('.')[0] for m in sys.modules} & "
            "{'hydra', 'omegaconf', 'matplotlib', 'mujoco'}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout


def test_no_import_cycle_inside_rnnctl():
    root = Path(rnnctl.__file__).parent
    mods = {p.stem: p for p in root.glob("*.py")}
    graph = {}
    for m, p in mods.items():
        deps = set()
        for n in ast.parse(p.read_text()).body:
            if isinstance(n, ast.ImportFrom) and n.level == 1:
                deps |= {n.module.split(".")[0]} if n.module else {a.name for a in n.names}
        graph[m] = deps & set(mods)

    def reach(start):
        seen, todo = set(), list(graph[start])
        while todo:
            d = todo.pop()
            if d not in seen:
                seen.add(d)
                todo += graph[d]
        return seen

    assert [m for m in graph if m != "__init__" and m in reach(m)] == []
