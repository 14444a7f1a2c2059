"""The folders are the layers: imports run runtime <- tooling <- workbench <- command line."""

import ast
import pathlib

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / 'wta_pruner'
# A room may import its own layer and the ones before it in this order, never after.
LAYERS = ('pruner', 'ros', 'tooling', 'workbench', 'cli')
RUNTIME = ('pruner', 'ros')


def module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix('').parts
    return '.'.join(parts[:-1] if parts[-1] == '__init__' else parts)


def imported_modules(path: pathlib.Path, modules: set) -> set:
    """Every wta_pruner module ``path`` imports, at the top or inside a function."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        names = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f'{node.module}.{alias.name}' for alias in node.names]
        for name in names:
            if name in modules:
                found.add(name)
    return found


def import_graph() -> dict:
    paths = {module_name(path): path for path in PACKAGE.rglob('*.py')}
    modules = set(paths)
    return {name: imported_modules(path, modules) - {name} for name, path in paths.items()}


def layer_of(module: str) -> str:
    parts = module.split('.')
    return parts[1] if len(parts) > 1 else ''


def test_every_module_is_in_a_layer():
    assert {layer_of(m) for m in import_graph()} - {''} == set(LAYERS)


def test_imports_never_run_back_up_the_layers():
    back = []
    for module, imported in import_graph().items():
        rank = LAYERS.index(layer_of(module)) if layer_of(module) else len(LAYERS)
        for other in imported:
            if layer_of(other) and LAYERS.index(layer_of(other)) > rank:
                back.append(f'{module} -> {other}')
    assert not back, 'imports against the layers:\n' + '\n'.join(sorted(back))


def test_the_online_pruner_imports_no_ros_module():
    graph = import_graph()
    assert not [f'{m} -> {o}' for m, imported in graph.items() if layer_of(m) == 'pruner'
                for o in imported if layer_of(o) != 'pruner']


def test_no_import_cycle():
    graph = import_graph()
    state = {}
    cycles = []

    def visit(module, stack):
        state[module] = 'open'
        stack.append(module)
        for other in sorted(graph[module]):
            if state.get(other) == 'open':
                cycles.append(' -> '.join(stack[stack.index(other):] + [other]))
            elif other not in state:
                visit(other, stack)
        stack.pop()
        state[module] = 'done'
    for module in sorted(graph):
        if module not in state:
            visit(module, [])
    assert not cycles, 'import cycles:\n' + '\n'.join(cycles)
