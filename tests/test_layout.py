"""The house rules that keep what runs in Blender small and separate (docs/pipeline.md).

Runtime code (the add-on, `core/runtime/`, `core/head/`, `weights_io/`) never imports corpus building or
training, so the extension can ship without them; `core/` and `weights_io/` never import bpy (Blender's `aud` decoder is an optional fallback in audio.py).
"""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RUNTIME = ["__init__.py", "operators", "panels", "weights_io", "core/runtime", "core/head"]
BPY_FREE = ["core", "weights_io"]


def _modules(parts):
    for part in parts:
        p = ROOT / part
        yield from ([p] if p.is_file() else sorted(p.rglob("*.py")))


def _imports(path: Path, source: str | None = None):
    """Every module an import statement in `path` names (top-level or inside functions), absolute."""
    pkg = ["voice2face", *path.relative_to(ROOT).parent.parts]
    for node in ast.walk(ast.parse(path.read_text() if source is None else source, str(path))):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = pkg[:len(pkg) - node.level + 1] if node.level else []
            mod = ".".join(base + ([node.module] if node.module else []))
            yield mod
            yield from (f"{mod}.{a.name}" for a in node.names)


def test_runtime_never_imports_corpus_or_training():
    bad = [f"{p.relative_to(ROOT)} imports {m}" for p in _modules(RUNTIME) for m in _imports(p)
           if m.startswith(("voice2face.core.corpus", "voice2face.core.training"))]
    assert not bad, "\n".join(bad)


def test_core_and_weights_io_never_import_bpy():
    bad = [f"{p.relative_to(ROOT)} imports {m}" for p in _modules(BPY_FREE) for m in _imports(p)
           if m.split(".")[0] in ("bpy", "bpy_extras", "mathutils")]
    assert not bad, "\n".join(bad)


def test_the_rule_sees_a_relative_import_of_the_corpus():
    """The checker itself: a lazy relative import from core/runtime into core/corpus is seen as one."""
    probe = ROOT / "core" / "runtime" / "probe.py"
    assert "voice2face.core.corpus.build" in set(_imports(probe, "def f():\n    from ..corpus import build\n"))
