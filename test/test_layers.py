"""The packages form layers: imports run one way only, and no module imports itself back.

Run as a script, it prints the package import graph (modules importing each package).

The order, bottom to top (a package may import only the ones below it)::

    reach_common < ioc_worker < hybrid_predictor < msg_adapters < reach_ros < reach_tools
                              reach_eval (above both cores) < reach_study < reach_tools

Every import counts, also one inside a function: a lazy import is still a dependency.
"""

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# Package -> the packages it may import (besides itself).
ALLOWED = {
    'reach_common': set(),
    'ioc_worker': {'reach_common'},
    'hybrid_predictor': {'reach_common', 'ioc_worker'},
    'msg_adapters': {'reach_common', 'ioc_worker', 'hybrid_predictor'},
    'reach_ros': {'reach_common', 'ioc_worker', 'hybrid_predictor', 'msg_adapters'},
    'reach_eval': {'reach_common', 'ioc_worker', 'hybrid_predictor', 'msg_adapters'},
    'reach_study': {'reach_common', 'ioc_worker', 'hybrid_predictor', 'msg_adapters',
                    'reach_eval'},
    'reach_tools': {'reach_common', 'ioc_worker', 'hybrid_predictor', 'msg_adapters',
                    'reach_ros', 'reach_eval', 'reach_study'},
}


def module_name(path):
    parts = list(path.relative_to(REPO).with_suffix('').parts)
    if parts[-1] == '__init__':
        parts.pop()
    return '.'.join(parts)


def import_graph():
    """Return {module: set of first-party modules it imports}, every import included."""
    modules = {module_name(p): p for package in ALLOWED for p in (REPO / package).rglob('*.py')}
    graph = {}
    for name, path in modules.items():
        targets = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                base = node.module
                for alias in node.names:
                    full = f'{base}.{alias.name}'
                    targets.add(full if full in modules else base)
            elif isinstance(node, ast.Import):
                targets.update(alias.name for alias in node.names)
        graph[name] = {t for t in targets if t in modules and t != name}
    return graph


def test_every_package_is_in_the_layer_table():
    packages = {p.parent.name for p in REPO.glob('*/__init__.py')} - {'test', 'bench'}
    assert packages == set(ALLOWED), 'a new top-level package needs its place in ALLOWED'


def test_packages_import_only_downwards():
    wrong = sorted(f'{module} -> {target}' for module, targets in import_graph().items()
                   for target in targets
                   if target.split('.')[0] != module.split('.')[0]
                   and target.split('.')[0] not in ALLOWED[module.split('.')[0]])
    assert wrong == [], 'imports against the layers:\n' + '\n'.join(wrong)


def find_cycle(graph):
    """Return one import cycle as a list of modules, or None."""
    state = {}
    stack = []

    def visit(module):
        state[module] = 'open'
        stack.append(module)
        for target in sorted(graph[module]):
            if state.get(target) == 'open':
                return stack[stack.index(target):] + [target]
            if target not in state:
                found = visit(target)
                if found:
                    return found
        stack.pop()
        state[module] = 'done'
        return None

    for module in sorted(graph):
        if module not in state:
            found = visit(module)
            if found:
                return found
    return None


def test_no_import_cycle_between_modules():
    cycle = find_cycle(import_graph())
    assert cycle is None, 'import cycle: ' + ' -> '.join(cycle)


@pytest.mark.parametrize('graph, expected', [
    ({'a': {'b'}, 'b': {'c'}, 'c': set()}, None),
    ({'a': {'b'}, 'b': {'c'}, 'c': {'a'}}, ['a', 'b', 'c', 'a']),
])
def test_the_cycle_finder_finds_cycles(graph, expected):
    assert find_cycle(graph) == expected


def package_graph():
    """Return {package: {imported package: number of importing modules}}."""
    out = {package: {} for package in ALLOWED}
    for module, targets in import_graph().items():
        for package in {t.split('.')[0] for t in targets} - {module.split('.')[0]}:
            row = out[module.split('.')[0]]
            row[package] = row.get(package, 0) + 1
    return out


if __name__ == '__main__':
    # The package import graph: python test/test_layers.py
    for package, row in package_graph().items():
        arrows = ', '.join(f'{p} ({n})' for p, n in sorted(row.items())) or '-'
        print(f'{package:17s} -> {arrows}')
