"""The package's layers, read from its imports: data flows one way (common <- data, quantum <- the algorithm's networks
and policies <- the algorithm <- experiments and the command line), and the algorithm module knows the simulator only
through the policy."""

import ast
import pathlib

PACKAGE = pathlib.Path(__file__).parent.parent / "sb3_bcqq"

# what each part of the package may import from the others
ALLOWED = {
    "common": set(),
    "data": {"common"},
    "quantum": {"common"},
    "analysis": {"common", "quantum"},
    "hardware": {"common", "quantum"},
    "evaluation": {"common"},
    "bcqq": {"common", "data", "quantum"},
    "experiments": {"common", "data", "bcqq", "evaluation"},
}


def imported(path: pathlib.Path) -> set[str]:
    """The ``sb3_bcqq`` modules a file imports (at the top or inside functions)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
        elif isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
    return {name for name in names if name.startswith("sb3_bcqq.")}


def part_of(path: pathlib.Path) -> str:
    return path.relative_to(PACKAGE).parts[0].removesuffix(".py")


def test_each_part_imports_only_the_layers_below_it():
    wrong = []
    for path in PACKAGE.rglob("*.py"):
        part = part_of(path)
        if part not in ALLOWED:  # the package's entry points: __init__, cli, __main__
            continue
        for name in imported(path):
            target = name.split(".")[1]
            if target != part and target not in ALLOWED[part]:
                wrong.append(f"{path.relative_to(PACKAGE)} imports {name}")
    assert not wrong, wrong
    assert set(ALLOWED) | {"cli", "__init__", "__main__"} >= {part_of(p) for p in PACKAGE.rglob("*.py")}  # none unlisted


def test_the_algorithm_module_knows_the_simulator_only_through_the_policy():
    for name in ("bcqq.py", "losses.py", "steps.py"):
        quantum = sorted(m for m in imported(PACKAGE / "bcqq" / name) if m.startswith("sb3_bcqq.quantum"))
        assert not quantum, f"bcqq/{name} imports {quantum}"
