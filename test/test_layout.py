"""The layout's rules, read off the tree: a module imports only from layers below it (or
from its own folder), and no module imports itself through others; the math and the
plant import no ROS; importing changes nothing; one job a module (at most 450 lines), no
function of the core over 80 lines; no date in the code's text (figures live in docs/)."""

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# lowest first; a module may import from its own layer's folder and from lower layers
LAYERS = [
    ("kecbf_ros", "kecbf_ros.errors", "kecbf_ros.contract", "kecbf_ros.paths"),
    # the environment names config/fastdds.xml (paths); a table's rules raise errors'
    ("kecbf_ros.environment", "kecbf_ros.param_table", "kecbf_ros.robots"),
    ("kecbf_ros.core",),
    ("kecbf_ros.ros", "sim_bridge"),
    ("kecbf_ros.bags",),
    ("kecbf_ros.offline",),
    ("kecbf_ros.viz",),
    ("kecbf_ros.bringup",),
    ("kecbf_ros.envs",),
    ("kecbf_ros.cli", "kecbf_ros.docs"),
]
ROS_MODULES = ("rclpy", "rcl_interfaces", "builtin_interfaces", "rosgraph_msgs",
               "sensor_msgs", "std_msgs", "geometry_msgs", "diagnostic_msgs")
NO_ROS = ("kecbf_ros.contract", "kecbf_ros.errors", "kecbf_ros.paths", "kecbf_ros.param_table",
          "kecbf_ros.robots",
          "kecbf_ros.environment", "kecbf_ros.core", "kecbf_ros.ros.input_matching",
          "kecbf_ros.ros.filter_cycle", "kecbf_ros.ros.status", "sim_bridge.panda_sim",
          "sim_bridge.disturbances", "sim_bridge.plants", "sim_bridge.mjcf",
          "sim_bridge.command_path", "sim_bridge.faults", "sim_bridge.robot",
          "sim_bridge.parameters", "sim_bridge.collision", "kecbf_ros.offline.collision_analysis")


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _layer(module: str) -> tuple[int, str]:
    """(rank, folder) of the longest layer prefix of ``module``."""
    best = None
    for rank, prefixes in enumerate(LAYERS):
        for prefix in prefixes:
            # the package itself (its __init__) is exact: a new top-level module must be placed
            inside = module.startswith(prefix + ".") and prefix != "kecbf_ros"
            if module == prefix or inside:
                if best is None or len(prefix) > len(best[1]):
                    best = (rank, prefix)
    assert best is not None, f"{module} is in no layer of LAYERS"
    return best


def _imports(path: Path) -> list[str]:
    """Every module a file imports, at the top or inside functions, made absolute."""
    module = _module_name(path)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                base = f"{parent}.{base}" if base else parent
            out.append(base)
    return out


SOURCES = sorted(p for folder in ("kecbf_ros", "sim_bridge") for p in (ROOT / folder).rglob("*.py"))


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_each_module_imports_only_from_its_folder_or_lower_layers(path):
    module = _module_name(path)
    rank, folder = _layer(module)
    for imported in _imports(path):
        if not imported.startswith(("kecbf_ros", "sim_bridge")):
            continue
        other_rank, other_folder = _layer(imported)
        # the sim's node is a node like the others: it may use the ROS layer's helpers
        allowed = other_rank < rank or other_folder == folder or \
            (folder == "sim_bridge" and other_folder == "kecbf_ros.ros")
        assert allowed, f"{module} (layer {folder}) imports {imported} (layer {other_folder})"


@pytest.mark.parametrize("path", [p for p in SOURCES
                                  if _module_name(p).startswith(NO_ROS)],
                         ids=lambda p: str(p.relative_to(ROOT)))
def test_the_math_and_the_plant_import_no_ros(path):
    ros = [m for m in _imports(path) if m.split(".")[0] in ROS_MODULES]
    assert not ros, f"{_module_name(path)} imports {ros}"


def test_importing_the_filter_math_changes_no_environment():
    env = {k: v for k, v in os.environ.items()
           if k not in ("MUJOCO_GL", "ROS_AUTOMATIC_DISCOVERY_RANGE",
                         "FASTRTPS_DEFAULT_PROFILES_FILE")}
    code = ("import os; before = dict(os.environ); import kecbf_ros.core.energy_filter, "
            "kecbf_ros.ros.filter_node, sim_bridge.panda_sim, kecbf_ros.bags.bagfile; "
            "changed = {k for k in set(before) | set(os.environ) "
            "if before.get(k) != os.environ.get(k) and k != 'LD_LIBRARY_PATH'}; "
            "print(sorted(changed))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, timeout=120, check=True).stdout.strip().splitlines()[-1]
    assert out == "[]", f"importing changed the environment: {out}"


def test_the_layout_doc_names_every_module():
    layout = (ROOT / "docs" / "layout.md").read_text().split("```", 2)[1]
    missing = [str(p.relative_to(ROOT)) for p in SOURCES
               if p.name != "__init__.py" and p.name not in layout]
    assert not missing, f"docs/layout.md does not name {missing}"
    folders = {p.parent.relative_to(ROOT).as_posix() + "/" for p in SOURCES}
    assert all(f.split("/")[-2] + "/" in layout for f in folders), folders


def _modules() -> set[str]:
    return {_module_name(p) for p in SOURCES}


def _import_graph() -> dict[str, set[str]]:
    """Each module's imports of the package's own modules (at the top or in functions):
    ``from a.b import c`` is ``a.b.c`` when that is a module, else ``a.b``."""
    modules = _modules()
    graph = {}
    for path in SOURCES:
        edges = set()
        for imported in _imports(path):
            if imported in modules:
                edges.add(imported)
        tree = ast.parse(path.read_text())
        module = _module_name(path)
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parent = package.rsplit(".", node.level - 1)[0] if node.level > 1 \
                        else package
                    base = f"{parent}.{base}" if base else parent
                for alias in node.names:
                    if f"{base}.{alias.name}" in modules:
                        edges.add(f"{base}.{alias.name}")
        edges.discard(module)
        graph[module] = edges
    return graph


def test_no_module_imports_itself_through_others():
    graph = _import_graph()
    state: dict[str, int] = {}  # 1: on the path, 2: done

    def visit(module, path):
        state[module] = 1
        for other in sorted(graph.get(module, ())):
            if state.get(other) == 1:
                cycle = path[path.index(other):] + [other]
                raise AssertionError(f"import circle: {' -> '.join(cycle)}")
            if other not in state:
                visit(other, path + [other])
        state[module] = 2

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_a_module_has_one_job_of_at_most_450_lines(path):
    lines = len(path.read_text().splitlines())
    assert lines <= 450, f"{path.relative_to(ROOT)} has {lines} lines"


def test_no_function_of_the_core_is_over_80_lines():
    long = []
    for path in (ROOT / "kecbf_ros" / "core").glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                length = node.end_lineno - node.lineno + 1
                if length > 80:
                    long.append(f"{path.name}:{node.name} ({length} lines)")
    assert not long, long


def test_no_date_in_the_codes_text():
    """Comments and docstrings say why, never when: measurements go stale there."""
    import re

    dated = [f"{p.relative_to(ROOT)}:{n}" for p in SOURCES
             for n, line in enumerate(p.read_text().splitlines(), 1)
             if re.search(r"20\d\d-\d\d-\d\d", line)]
    assert not dated, dated
