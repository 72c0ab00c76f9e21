"""The package's layers: a module imports only from its own layer or the ones below it, so
each stage can be read, tested and replaced without the stages that use it."""

import ast
from pathlib import Path

from mu2e_ablate.util.provenance import PACKAGE_DIR

LAYERS = [
    "errors",  # the exit codes and the one-line error type
    "util",  # files, processes, provenance
    "config",  # the schema, Hydra's composition, the user's and the package's conf/
    "sim",  # the spill models and their disturbance
    "task",  # the closed loop, its features, rewards, metrics and compiled kernels
    "calibration",  # spill files, the unregulated spill in one pass, the fit of the sim keys
    "envs",  # the gymnasium env
    "controllers",  # the PID and PID+R, their tuning
    "agents",  # the RL and BPTT trainers
    "deploy",  # a controller as fixed point, its emulation and its C
    "experiment",  # a run, its record, the sweep
    "report",  # tables and figures of finished records
    "studies",  # robustness, validation, Optuna, the bench
    "cli",
    "__main__",
]
"""Bottom first."""


def package_imports(root: Path) -> list[tuple[str, str, str]]:
    """(importing file, its layer, the imported layer) for every import of the package by
    itself under ``root`` (the package's directory): absolute, ``from mu2e_ablate import x``
    and relative ones, lazy ones inside functions included."""
    out = []
    for path in sorted(root.rglob("*.py")):
        parts = path.relative_to(root).parts
        layer = parts[0] if len(parts) > 1 else path.stem
        for node in ast.walk(ast.parse(path.read_text())):
            modules = []  # dotted names inside the package, without "mu2e_ablate."
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
                modules = [n.split(".", 1)[1] for n in names if n.startswith("mu2e_ablate.")]
            elif isinstance(node, ast.ImportFrom):
                if node.level:  # relative: from the file's own package, level - 1 up
                    base = list(parts[:-1])[: len(parts) - node.level]
                    stem = ".".join([*base, node.module] if node.module else base)
                elif node.module and node.module.startswith("mu2e_ablate."):
                    stem = node.module.split(".", 1)[1]
                elif node.module == "mu2e_ablate":
                    stem = ""
                else:
                    continue
                modules = [stem] if stem else [a.name for a in node.names]
            for module in modules:
                out.append((str(path.relative_to(root)), layer, module.split(".")[0]))
    return out


def upward(imports: list[tuple[str, str, str]]) -> list[str]:
    """The imports of a layer above the importing file's."""
    rank = {name: i for i, name in enumerate(LAYERS)}
    return [
        f"{path} imports mu2e_ablate.{dst}"
        for path, layer, dst in imports
        if layer in rank and rank[dst] > rank[layer]
    ]


def test_no_import_runs_up_the_stack():
    imports = package_imports(PACKAGE_DIR)
    assert len(imports) > 100  # the walk saw the package's imports, not an empty tree
    layers = {layer for _, layer, _ in imports} | {dst for _, _, dst in imports}
    assert layers <= set(LAYERS) | {"__init__"}, f"a layer without a place: {layers - set(LAYERS)}"
    assert not upward(imports), upward(imports)


def test_the_check_finds_a_lazy_upward_import(tmp_path):
    """The kind the check exists for: an import inside a function, of a higher layer."""
    (tmp_path / "util").mkdir()
    (tmp_path / "util" / "files.py").write_text(
        "from mu2e_ablate.util import provenance\n\n\n"
        "def f():\n    from mu2e_ablate.studies.bench import run_bench\n"
    )
    assert upward(package_imports(tmp_path)) == ["util/files.py imports mu2e_ablate.studies"]


def test_the_check_resolves_package_and_relative_imports(tmp_path):
    (tmp_path / "sim").mkdir()
    (tmp_path / "sim" / "a.py").write_text(
        "from mu2e_ablate import agents\nfrom ..report import table\nfrom . import shifts\n"
        "import mu2e_ablate.config.schema\n"
    )
    assert [dst for _, _, dst in package_imports(tmp_path)] == ["agents", "report", "sim", "config"]
    assert upward(package_imports(tmp_path)) == [
        "sim/a.py imports mu2e_ablate.agents",
        "sim/a.py imports mu2e_ablate.report",
    ]
