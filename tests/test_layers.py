"""The layering rule, read from the source: the library never imports ``train`` or ``app``,
``train`` never imports ``app``, and every ``triags`` import names a module that exists."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "triags"
LIBRARY = {
    "cameras",
    "errors",
    "outputs",
    "native",
    "render",
    "data",
    "model",
    "losses",
    "mesh",
    "eval",
    "capture",
}
RANK = {**dict.fromkeys(LIBRARY, 0), "train": 1, "app": 2}


def _module_name(path: Path, root: Path = ROOT) -> str:
    parts = path.relative_to(root.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, root: Path = ROOT):
    """Absolute names of every triags module ``path`` imports (relative imports resolved)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    pkg = _module_name(path, root).split(".")
    if path.name != "__init__.py":
        pkg = pkg[:-1]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "triags":
                    yield node.lineno, a.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg[: len(pkg) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod.split(".")[0] != "triags":
                continue
            yield node.lineno, mod
            for a in node.names:  # "from triags.x import y" may import the module triags.x.y
                yield node.lineno, f"{mod}.{a.name}"


def _layer(module: str):
    parts = module.split(".")
    return RANK.get(parts[1]) if len(parts) > 1 else None


def _exists(module: str) -> bool:
    p = ROOT.parent.joinpath(*module.split("."))
    return p.with_suffix(".py").is_file() or (p / "__init__.py").is_file()


SOURCES = sorted(p for p in ROOT.rglob("*.py"))


def test_every_package_has_a_layer():
    top = {p.relative_to(ROOT).parts[0].removesuffix(".py") for p in SOURCES}
    assert top - {"__init__", "__main__"} <= set(RANK), top - set(RANK)


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_upward_or_dangling_imports(path):
    here = _layer(_module_name(path))
    bad = []
    for line, mod in _imports(path):
        parent = mod.rsplit(".", 1)[0]
        if not (_exists(mod) or _exists(parent)):
            bad.append(f"line {line}: {mod} does not exist")
        there = _layer(mod)
        if here is not None and there is not None and there > here:
            bad.append(f"line {line}: imports {mod} from a lower layer")
    assert not bad, f"{path}: " + "; ".join(bad)


def test_the_checker_sees_an_upward_import(tmp_path):
    """The rule can fail: a library module importing the pipeline is caught."""
    assert "triags.render" in [m for _, m in _imports(ROOT / "mesh" / "extract.py")]
    root = tmp_path / "triags"
    (root / "mesh").mkdir(parents=True)
    bad = root / "mesh" / "bad.py"
    bad.write_text("from ..app.pipeline import run_pipeline\n")
    assert _layer(_module_name(bad, root)) == 0
    assert [m for _, m in _imports(bad, root)][0] == "triags.app.pipeline"
    assert _layer("triags.app.pipeline") == 2
