"""The house's doors, enforced on the source (ast, no imports run).

Layers, lowest first; a module may import its own layer and those below it, never one above:
  ninode_ros.interface (ROS names; imports nothing)  <  plant_sim (but plant_node)  <  model  <  files  <  sessions
  <  training  <  sweeps  <  ros (and plant_sim.plant_node)  <  cli
plus: rclpy and ROS message packages only in the ROS room (ninode_ros.ros, plant_sim.plant_node); ray only in the
sweeps room; no two modules
import each other, directly or in a circle (function-local imports included); a function-local import says why on
its line (`# lazy: <reason>`), the only reason being start-up time.
"""
import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LAYERS = ['ninode_ros.interface', 'ninode_ros._lazy', 'ninode_ros.text', 'plant_sim', 'ninode_ros.model',
          'ninode_ros.files', 'ninode_ros.sessions', 'ninode_ros.training', 'ninode_ros.sweeps', 'ninode_ros.ros',
          'ninode_ros.cli']
ROS_ROOM = ('ninode_ros.ros', 'plant_sim.plant_node')
ROS_PACKAGES = {'rclpy', 'rosidl_runtime_py', 'rcl_interfaces', 'rosgraph_msgs', 'builtin_interfaces', 'std_srvs',
                'sensor_msgs', 'std_msgs', 'geometry_msgs', 'lifecycle_msgs', 'rmw'}
LAZY_MARK = '# lazy:'


def module_files() -> dict[str, Path]:
    out = {}
    for package in ('ninode_ros', 'plant_sim'):
        for path in sorted((REPO / package).rglob('*.py')):
            parts = path.relative_to(REPO).with_suffix('').parts
            out['.'.join(parts[:-1] if parts[-1] == '__init__' else parts)] = path
    return out


MODULES = module_files()


def imports(name: str):
    """(imported module, line, is module level, source line) for every import of module `name`, resolved to the
    project module it names (`from pkg import sub` -> pkg.sub when sub is a module)."""
    path = MODULES[name]
    source = path.read_text()
    tree = ast.parse(source)
    lines = source.split('\n')
    top = {id(node) for node in tree.body}
    package = name if path.name == '__init__.py' else name.rpartition('.')[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ''
            if node.level:
                parent = package.split('.')[:len(package.split('.')) - node.level + 1]
                base = '.'.join(parent + ([base] if base else []))
            targets = [f'{base}.{a.name}' if f'{base}.{a.name}' in MODULES else base for a in node.names]
        else:
            continue
        for target in targets:
            yield target, node.lineno, id(node) in top, lines[node.lineno - 1]


def layer(module: str) -> int | None:
    if module in ROS_ROOM or module.startswith('ninode_ros.ros.'):
        return LAYERS.index('ninode_ros.ros')
    matches = [i for i, prefix in enumerate(LAYERS) if module == prefix or module.startswith(prefix + '.')]
    return max(matches) if matches else None


def project_edges():
    return {name: {t for t, *_ in imports(name) if t in MODULES and t != name} for name in MODULES}


def test_every_module_is_in_a_layer():
    assert [m for m in MODULES if layer(m) is None and m not in ('ninode_ros', 'plant_sim')] == []


@pytest.mark.parametrize('name', sorted(MODULES))
def test_doors_go_one_way(name):
    if layer(name) is None:       # the top-level __init__s name the public API (lazily) and import only _lazy
        assert {t for t, *_ in imports(name)} <= {'ninode_ros._lazy'}
        return
    upward = [f'line {line}: {target}' for target, line, _, _ in imports(name)
              if target in MODULES and layer(target) is not None and layer(target) > layer(name)]
    assert upward == [], f'{name} (layer {LAYERS[layer(name)]}) imports a layer above it'


@pytest.mark.parametrize('name', sorted(MODULES))
def test_ros_only_in_the_ros_room(name):
    in_room = name in ROS_ROOM or name.startswith('ninode_ros.ros')
    ros = [f'line {line}: {target}' for target, line, _, _ in imports(name)
           if target.split('.')[0] in ROS_PACKAGES or target.split('.')[0].endswith(('_msgs', '_srvs'))]
    assert in_room or ros == [], f'{name} imports ROS outside ninode_ros.ros and the plant node'


@pytest.mark.parametrize('name', sorted(MODULES))
def test_ray_only_in_the_sweeps_room(name):
    ray = [f'line {line}: {target}' for target, line, _, _ in imports(name) if target.split('.')[0] == 'ray']
    assert name.startswith('ninode_ros.sweeps') or ray == [], f'{name} imports ray outside ninode_ros.sweeps'


def test_interface_imports_nothing():
    assert list(imports('ninode_ros.interface')) == []


def test_no_import_cycles():
    edges = project_edges()
    state, cycles = {}, []

    def visit(node, stack):
        state[node] = 'open'
        for nxt in sorted(edges[node]):
            if state.get(nxt) == 'open':
                cycles.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt, stack + [nxt])
        state[node] = 'done'

    for node in sorted(edges):
        if node not in state:
            visit(node, [node])
    # a package's own __init__ is imported by its submodules implicitly, never named: edges to it are real imports
    assert cycles == []


@pytest.mark.parametrize('name', sorted(MODULES))
def test_function_local_imports_say_why(name):
    unexplained = [f'line {line}: {text.strip()}' for _, line, top, text in imports(name)
                   if not top and LAZY_MARK not in text]
    assert unexplained == [], f'{name}: a function-local import without a `{LAZY_MARK} <reason>` comment'


def test_the_node_modules_do_not_import_the_training_room():
    """The nodes start fast and carry no optimiser: nothing the three node executables import reaches training/."""
    edges = project_edges()
    for start in ('ninode_ros.ros.controller_node', 'ninode_ros.ros.recorder_node', 'plant_sim.plant_node'):
        seen, todo = set(), [start]
        while todo:
            for nxt in edges[todo.pop()] - seen:
                seen.add(nxt)
                todo.append(nxt)
        assert sorted(m for m in seen if m.startswith(('ninode_ros.training', 'ninode_ros.cli'))) == [], start


def test_the_input_errors_the_command_turns_into_one_line_exist():
    """cli.INPUT_ERRORS names classes by module path (importing them would load JAX at every start): each name
    must be an exception class, so a move or rename cannot silently let tracebacks through."""
    import importlib

    from ninode_ros.cli import INPUT_ERRORS
    for dotted in sorted(INPUT_ERRORS):
        module, _, name = dotted.rpartition('.')
        cls = getattr(importlib.import_module(module), name, None)
        assert isinstance(cls, type) and issubclass(cls, Exception), dotted


def test_every_subcommand_module_has_the_two_entry_points():
    import importlib

    from ninode_ros.cli import SUBCOMMANDS
    for name, (module, _) in SUBCOMMANDS.items():
        mod = importlib.import_module(module)
        assert module.startswith('ninode_ros.cli.') and callable(mod.add_arguments) and callable(mod.run), name


@pytest.mark.parametrize('package', ['ninode_ros', 'ninode_ros.model', 'ninode_ros.files', 'ninode_ros.training',
                                     'ninode_ros.sessions', 'ninode_ros.sweeps', 'ninode_ros.ros'])
def test_public_api_names_resolve(package):
    """Every name a package's __init__ lists is defined where it says (lazy exports cannot go stale)."""
    import importlib
    mod = importlib.import_module(package)
    for name in mod.__all__:
        assert getattr(mod, name) is not None, f'{package}.{name}'


@pytest.mark.parametrize('name', sorted(m for m in MODULES if not m.endswith('__main__')))
def test_every_module_imports(name):
    """Every module imports (a name moved away from a module that its importers still name fails here, not in a
    node process at run time). `python -m ninode_ros.cli`'s __main__ runs the command, so it is not imported."""
    import importlib
    importlib.import_module(name)
