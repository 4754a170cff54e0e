"""The package's shape: a cheap ``import graphfit``, no import circle, no private name imported
across modules. The modules are read as source (ast), never imported, so optional packages need
not be installed."""

import ast
import importlib.util
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

import graphfit

PACKAGE_ROOT = Path(graphfit.__file__).resolve().parent
# What `import graphfit` must not load besides the package's other modules (each public name is
# imported on first use): torch (a second or two, during which the command line could not catch
# Ctrl-C), numpy, and trimesh (half a second, for meshes only).
NOT_AT_IMPORT = ("torch", "numpy", "trimesh")


def _modules() -> dict[str, Path]:
    """Every module of graphfit, by dotted name, found with pkgutil on the source folders."""
    modules = {"graphfit": PACKAGE_ROOT / "__init__.py"}
    folders = [("graphfit", PACKAGE_ROOT)]
    while folders:
        package, folder = folders.pop()
        for info in pkgutil.iter_modules([str(folder)]):
            name = f"{package}.{info.name}"
            if info.ispkg:
                modules[name] = folder / info.name / "__init__.py"
                folders.append((name, folder / info.name))
            else:
                modules[name] = folder / f"{info.name}.py"
    return {name: path for name, path in modules.items() if path.is_file()}


MODULES = _modules()


def _is_module(name: str) -> bool:
    """Whether ``name`` is a module: a source file here, or a compiled one (graphfit._C)."""
    if name in MODULES:
        return True
    try:
        return importlib.util.find_spec(name) is not None
    except ImportError:  # a module's attribute, not a submodule
        return False


def _is_private(part: str) -> bool:
    return part.startswith("_") and not (part.startswith("__") and part.endswith("__"))


def _imports(name: str, tree: ast.Module, top_level: bool):
    """(imported module, imported names) of each import of graphfit in a module's source.

    ``top_level``: only the statements that run at import time (function bodies and
    ``if TYPE_CHECKING:`` blocks left out), else every import.
    """
    if top_level:
        nodes, pending = [], list(tree.body)
        while pending:
            node = pending.pop()
            if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
                continue
            if isinstance(node, ast.If | ast.Try):
                pending.extend([*node.body, *node.orelse, *getattr(node, "handlers", [])])
                pending.extend(getattr(node, "finalbody", []))
            elif isinstance(node, ast.ExceptHandler):
                pending.extend(node.body)
            else:
                nodes.append(node)
    else:
        nodes = list(ast.walk(tree))
    is_package = MODULES[name].name == "__init__.py"
    for node in nodes:
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "graphfit":
                    yield alias.name, []
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: from the importer's package
                base = name.split(".")
                base = base[: len(base) - node.level + (1 if is_package else 0)]
                module = ".".join([*base, *([node.module] if node.module else [])])
            else:
                module = node.module or ""
            if module.split(".")[0] == "graphfit":
                yield module, [alias.name for alias in node.names]


def _targets(module: str, names: list[str]) -> list[str]:
    """The graphfit modules an import runs: the submodules it names, else the module itself."""
    submodules = [f"{module}.{n}" for n in names if f"{module}.{n}" in MODULES]
    return submodules if submodules and len(submodules) == len(names) else [module, *submodules]


def _graph() -> dict[str, set[str]]:
    """Every module's imports of other modules of graphfit, those inside functions included
    (they are dependencies all the same), but for the package's own lazy public names."""
    graph = {}
    for name, path in MODULES.items():
        tree = ast.parse(path.read_text(), str(path))
        edges = set()
        for module, names in _imports(name, tree, top_level=name == "graphfit"):
            edges.update(t for t in _targets(module, names) if t in MODULES and t != name)
        graph[name] = edges
    return graph


# The layers of the README's architecture, bottom first, by module name or package prefix: a
# module imports only from its own layer (without a circle) and the layers below.
LAYERS = (
    ("graphfit._version", "graphfit.validation", "graphfit.exit_codes"),
    ("graphfit.ops",),
    (
        "graphfit.nn",
        "graphfit.data",
        "graphfit.losses",
        "graphfit.metrics",
        "graphfit.inputs",
        "graphfit.synthetic",
        "graphfit.support",
        "graphfit.network_passes",
        "graphfit.orient",
        "graphfit.baselines",
        "graphfit.io",
        "graphfit.render",
    ),
    (
        "graphfit.training",
        "graphfit.evaluation",
        "graphfit.evaluation_report",
        "graphfit.plots",
        "graphfit.demo",
        "graphfit.inference",
        "graphfit.files",
        "graphfit.distributed",
    ),
    ("graphfit.cli",),
    ("graphfit._entry", "graphfit.__main__"),
)


def _layer(module: str) -> int:
    for rank, members in enumerate(LAYERS):
        if any(module == m or module.startswith(m + ".") for m in members):
            return rank
    raise AssertionError(f"{module} is in no layer of LAYERS: place it there and in the README")


def _loaded_by(statement: str) -> list[str]:
    """The modules that ``statement`` imports in a fresh interpreter (``-X importtime``), in
    the order their imports finish."""
    done = subprocess.run(
        [sys.executable, "-P", "-X", "importtime", "-c", statement],
        capture_output=True,
        text=True,
        check=True,
    )
    # Lines are "import time: self | cumulative | <indent>module".
    return [line.rsplit("|", 1)[-1].strip() for line in done.stderr.splitlines() if "|" in line]


def test_import_graphfit_loads_no_torch_and_no_other_module_of_graphfit():
    loaded = _loaded_by("import graphfit")
    assert "graphfit" in loaded and "graphfit._version" in loaded  # the parse found modules
    found = sorted(m for m in loaded if any(m == n or m.startswith(n + ".") for n in NOT_AT_IMPORT))
    assert found == []
    assert sorted(m for m in loaded if m.startswith("graphfit")) == [
        "graphfit",
        "graphfit._version",
    ]


def test_graphfit_ops_loads_torch_then_the_operator_library():
    loaded = _loaded_by("import graphfit.ops")
    assert {"torch", "graphfit._C", "graphfit.ops._jet"} <= set(loaded)
    assert loaded.index("torch") < loaded.index("graphfit._C")  # torch's import finished first
    # The operators are registered once graphfit.ops is imported, by itself.
    code = "import graphfit.ops, torch; print(torch.ops.graphfit.jet_fit.default.name())"
    done = subprocess.run([sys.executable, "-P", "-c", code], capture_output=True, text=True)
    assert done.stdout.strip() == "graphfit::jet_fit", done.stderr


def test_the_operator_library_runs_its_parallel_loops_on_openmp():
    """at::parallel_for's OpenMP loop is inline in ATen's headers: a library built without
    OpenMP (``-fopenmp-simd`` alone) compiles it to a serial loop and every operator runs on one
    thread whatever torch.set_num_threads says. Built with it, the library imports libgomp's
    parallel-region entry."""
    import graphfit.ops  # noqa: F401, PLC0415 (loads torch, then the library)

    assert b"GOMP_parallel" in Path(sys.modules["graphfit._C"].__file__).read_bytes()


def test_every_public_name_resolves_on_first_use():
    # In a fresh interpreter, where no test has imported the submodules already.
    code = (
        "import sys, graphfit\n"
        "values = {name: getattr(graphfit, name) for name in graphfit.__all__}\n"
        "print(*(getattr(v, '__module__', None) or getattr(v, '__name__', type(v).__name__)\n"
        "        for v in values.values()))\n"
        "print('graphfit._C' in sys.modules, set(graphfit.__all__) <= set(dir(graphfit)))\n"
    )
    done = subprocess.run([sys.executable, "-P", "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    modules, checks = done.stdout.splitlines()
    found = dict(zip(graphfit.__all__, modules.split(), strict=True))
    # Where each name is defined: that module or one inside it.
    expected = {
        "GraphFit": "graphfit.nn",
        "GraphFitConfig": "graphfit.nn",
        "TrainConfig": "graphfit.training",
        "__version__": "str",
        "estimate_file": "graphfit.files",
        "estimate_normals": "graphfit.inference",
        "evaluate": "graphfit.evaluation",
        "load_pretrained": "graphfit.inference",
        "load_train_config": "graphfit.training",
        "losses": "graphfit.losses",
        "nn": "graphfit.nn",
        "ops": "graphfit.ops",
        "orient_normals": "graphfit.orient",
        "patch_sampling": "graphfit.inference",
        "train": "graphfit.training",
    }
    assert found.keys() == expected.keys()
    assert all(found[n] == m or found[n].startswith(m + ".") for n, m in expected.items()), found
    assert checks == "True True"
    with pytest.raises(AttributeError, match="module 'graphfit' has no attribute 'absent'"):
        graphfit.absent  # noqa: B018


def test_no_import_circle():
    graph = _graph()
    assert len(graph) > 40 and "graphfit.training.loop" in graph  # the walk found the package
    cycles = []
    state: dict[str, str] = {}  # "open" while on the path, "done" once every edge is explored

    def visit(module: str, path: list[str]) -> None:
        state[module] = "open"
        for target in sorted(graph[module]):
            if state.get(target) == "open":
                cycles.append([*path[path.index(target) :], target])
            elif target not in state:
                visit(target, [*path, target])
        state[module] = "done"

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])
    assert cycles == []


def test_every_module_imports_only_its_own_layer_and_those_below():
    graph = _graph()
    # The package's facade names every public name lazily; every other module has a layer.
    upward = [
        f"{module} (layer {_layer(module)}) imports {target} (layer {_layer(target)})"
        for module, targets in graph.items()
        if module != "graphfit"
        for target in targets
        if target != "graphfit" and _layer(target) > _layer(module)
    ]
    assert upward == []
    assert {_layer(m) for m in graph if m != "graphfit"} == set(range(len(LAYERS)))


def test_no_private_name_imported_across_modules():
    violations = []
    for name, path in MODULES.items():
        tree = ast.parse(path.read_text(), str(path))
        for module, names in _imports(name, tree, top_level=False):
            parts = module.split(".")
            # A private submodule (graphfit.ops._jet) belongs to its package (graphfit.ops):
            # only that package and the modules inside it may import it or from it.
            for depth, part in enumerate(parts):
                owner = ".".join(parts[:depth])
                if _is_private(part) and name != owner and not name.startswith(owner + "."):
                    violations.append(f"{name}: {module}")
            for imported in names:
                if not _is_private(imported):
                    continue
                submodule = f"{module}.{imported}"
                inside = name == module or name.startswith(module + ".")
                if not _is_module(submodule) or not inside:
                    violations.append(f"{name}: {module}.{imported}")
    assert violations == []
