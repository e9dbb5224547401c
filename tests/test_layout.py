"""The layout holds: every project module imports on its own, the imports between project
modules form no cycle, the model file imports nothing of the project, and neither it nor the
policy file knows the optional adapters."""
import ast
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODULES = {"run_utils": "run_utils.py", "toy_env": "toy_env.py", "intentvla_mini": "intentvla_mini.py",
           "intentvla_policy": "intentvla_policy.py",
           "intentvla_backbones": "intentvla_backbones.py", "evaluation": "evaluation.py",
           "train_plumbing": "train_plumbing.py", "train_toy": "train_toy.py", "lesson_helpers": "notebooks/lesson_helpers.py"}


def project_imports(name: str) -> set[str]:
    """The project modules that module ``name`` imports anywhere in its file."""
    with open(os.path.join(ROOT, MODULES[name])) as f:
        tree = ast.parse(f.read())
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            found.add(node.module.split(".")[0])
    return found & set(MODULES)


def test_project_imports_form_no_cycle():
    graph = {name: project_imports(name) for name in MODULES}
    assert graph["run_utils"] == set()
    assert graph["intentvla_mini"] == set()
    assert graph["intentvla_policy"] == {"intentvla_mini", "run_utils"}
    assert "lesson_helpers" not in set().union(*(graph[m] for m in MODULES if m != "lesson_helpers"))
    state: dict[str, str] = {}

    def visit(node, path):
        if state.get(node) == "open":
            raise AssertionError(f"import cycle: {' -> '.join(path + [node])}")
        if state.get(node) == "done":
            return
        state[node] = "open"
        for nxt in graph[node]:
            visit(nxt, path + [node])
        state[node] = "done"

    for name in graph:
        visit(name, [])


@pytest.mark.parametrize("path", ["intentvla_mini.py", "intentvla_policy.py"])
def test_the_model_and_policy_files_never_name_the_adapters(path):
    with open(os.path.join(ROOT, path)) as f:
        assert "intentvla_backbones" not in f.read()


@pytest.mark.parametrize("name", sorted(MODULES))
def test_each_module_imports_alone(name):
    folder = os.path.dirname(os.path.join(ROOT, MODULES[name])) or ROOT
    code = f"import sys; sys.path[:0] = [{ROOT!r}, {folder!r}]; import {name}"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT, timeout=120)
