"""The layers of docs/DESIGN.md ("Layers"), checked: no module imports one of a layer it may not use.

Every module of sinvig_jax/, data_pipelines/, configs/, benchmarks/ and analysis/ is parsed with `ast`
(no import runs), and every import in it, at module level or inside a function, is resolved to the
project module it names. A module's layer is the row of LAYERS whose pattern matches its name most
closely (an exact name before a wildcard: `sinvig_jax.llm.questioner` plays a role beside the agent,
the rest of `llm/` is a library below it); a layer may import its own modules and those of the layers it
lists. A project module that matches no row is an error too, so a new module is placed in a layer when
it is written. Imports by name through a registry (`sinvig_jax.evaluators.worlds`) are not imports, by
design.
"""

from __future__ import annotations

import ast
import fnmatch
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("sinvig_jax", "data_pipelines", "benchmarks", "analysis", "configs")

# (layer, module patterns, layers it may import besides itself), bottom-up; see docs/DESIGN.md.
LAYERS: tuple[tuple[str, tuple[str, ...], tuple[str, ...]], ...] = (
    ("foundation", ("sinvig_jax", "sinvig_jax.constants", "sinvig_jax.tasks", "sinvig_jax.cli", "sinvig_jax.malloc",
                    "sinvig_jax.xla_cpu", "sinvig_jax.config_lib", "data_pipelines", "data_pipelines.records",
                    "data_pipelines.dialogue_meta"), ()),
    ("host", ("sinvig_jax.boxes", "sinvig_jax.metrics", "sinvig_jax.images", "sinvig_jax.fingerprint",
              "sinvig_jax.compile_cache", "sinvig_jax.metric_writers", "sinvig_jax.chunked", "data_pipelines._common",
              "data_pipelines.convert",
              "data_pipelines.detection", "data_pipelines.guesswhat", "data_pipelines.invig", "data_pipelines.refcoco",
              "data_pipelines.sa1b", "data_pipelines.pools", "data_pipelines.samples",
              "data_pipelines.visdial", "data_pipelines.tfds_records"), ("foundation",)),
    ("text", ("sinvig_jax.tokenizer", "sinvig_jax.prompts", "sinvig_jax.answer_words"), ("foundation", "host")),
    ("model", ("sinvig_jax.models", "sinvig_jax.models.*", "sinvig_jax.optim"), ("foundation", "host", "text")),
    ("configs", ("configs", "configs.*"), ("foundation", "model")),
    ("decoding", ("sinvig_jax.decoding", "sinvig_jax.inference", "sinvig_jax.llm", "sinvig_jax.llm.*"),
     ("foundation", "host", "text", "model")),
    ("checkpoint", ("sinvig_jax.checkpoint", "sinvig_jax.loading"), ("foundation", "host", "text", "model")),
    ("pipeline", ("sinvig_jax.input_pipeline", "sinvig_jax.input_pipeline.*"), ("foundation", "host", "text")),
    ("training", ("sinvig_jax.train", "sinvig_jax.losses", "sinvig_jax.losses.*", "sinvig_jax.train_eval",
                  "sinvig_jax.train_budget", "sinvig_jax.proj", "sinvig_jax.proj.*"),
     ("foundation", "host", "text", "model", "decoding", "checkpoint", "pipeline")),
    ("agent", ("sinvig_jax.agent", "sinvig_jax.selfplay_engine", "sinvig_jax.llm.questioner"),
     ("foundation", "host", "text", "model", "decoding", "checkpoint")),
    ("evaluation", ("sinvig_jax.evaluators", "sinvig_jax.evaluators.*", "sinvig_jax.selfplay"),
     ("foundation", "host", "text", "model", "decoding", "checkpoint", "agent")),
    ("world", ("data_pipelines.tabletop", "data_pipelines.tabletop.*"),
     ("foundation", "host", "text", "model", "decoding", "checkpoint", "agent", "evaluation")),
    ("apps", ("sinvig_jax.evaluate", "sinvig_jax.chat", "sinvig_jax.summary", "sinvig_jax.client",
              "sinvig_jax.hri_app", "sinvig_jax.serve", "sinvig_jax.serve.*", "sinvig_jax.polish",
              "sinvig_jax.polish.*", "sinvig_jax.evolve", "sinvig_jax.evolve.*"),
     ("foundation", "host", "text", "model", "configs", "decoding", "checkpoint", "pipeline", "training", "agent",
      "evaluation", "world")),
    ("tools", ("benchmarks", "benchmarks.*", "analysis", "analysis.*"),
     ("foundation", "host", "text", "model", "configs", "decoding", "checkpoint", "pipeline", "training", "agent",
      "evaluation", "world", "apps")),
)


def project_modules() -> dict[str, pathlib.Path]:
    """{dotted name: file} of every project module (a package by its __init__.py)."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            if any(p.startswith(".") or p == "__pycache__" for p in parts):
                continue
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = path
    return out


def layer_of(name: str) -> str | None:
    """The layer of the most specific pattern matching `name` (an exact name beats a wildcard)."""
    hits = [(p == name, len(p), layer) for layer, patterns, _ in LAYERS for p in patterns
            if fnmatch.fnmatchcase(name, p)]
    return max(hits)[2] if hits else None


def imports_of(name: str, path: pathlib.Path, known: set[str]) -> list[tuple[int, str]]:
    """(line, project module) of every import in the file, module level and inside functions alike.
    `from pkg import x` names the module pkg.x where that is one, else pkg itself."""
    is_pkg = path.name == "__init__.py"
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the module's package
                pkg = name.split(".") if is_pkg else name.split(".")[:-1]
                pkg = pkg[: len(pkg) - (node.level - 1)]
                base = ".".join(pkg + ([base] if base else []))
            for a in node.names:
                sub = f"{base}.{a.name}"
                out.append((node.lineno, sub if sub in known else base))
    resolved = []
    for line, mod in out:
        while mod and mod not in known:  # `import a.b.c` of a project module, or an outside package
            mod = mod.rpartition(".")[0]
        if mod and mod != name:
            resolved.append((line, mod))
    return resolved


def test_every_project_module_has_a_layer():
    unplaced = [n for n in project_modules() if layer_of(n) is None]
    assert not unplaced, (f"modules in no layer of tests/test_layering.py LAYERS (add each to its layer there and "
                          f"in docs/DESIGN.md 'Layers'): {unplaced}")


def layer_violations(modules: dict[str, pathlib.Path], root: pathlib.Path = ROOT) -> list[str]:
    """'file:line: module (layer) imports module (layer)' for every import against LAYERS."""
    known = set(modules)
    allowed = {layer: {layer, *below} for layer, _, below in LAYERS}
    bad = []
    for name, path in modules.items():
        layer = layer_of(name)
        if layer is None:
            continue
        for line, mod in imports_of(name, path, known):
            target = layer_of(mod)
            if target is not None and target not in allowed[layer]:
                bad.append(f"{path.relative_to(root)}:{line}: {name} ({layer}) imports {mod} ({target})")
    return bad


def test_no_module_imports_a_layer_it_may_not_use():
    bad = layer_violations(project_modules())
    assert not bad, "imports against the layers of docs/DESIGN.md:\n" + "\n".join(bad)


def test_the_check_finds_upward_imports_at_any_depth(tmp_path):
    """On a small made-up tree: an agent importing the trainer inside a function, an evaluator importing
    the tabletop world by a relative-free `from` import, and a model importing the agent are all named."""
    files = {
        "sinvig_jax/__init__.py": "",
        "sinvig_jax/train.py": "",
        "sinvig_jax/agent.py": "import numpy\n\ndef f():\n    from sinvig_jax.train import enable_compile_cache\n",
        "sinvig_jax/evaluators/__init__.py": "",
        "sinvig_jax/evaluators/grounding.py": "from data_pipelines.tabletop.semantics import answer_kind\n"
                                              "from . import __name__ as _n\n",
        "sinvig_jax/models/__init__.py": "from .encdec import x\n",
        "sinvig_jax/models/encdec.py": "class C:\n    def m(self):\n        import sinvig_jax.agent\n",
        "data_pipelines/__init__.py": "",
        "data_pipelines/tabletop/__init__.py": "",
        "data_pipelines/tabletop/semantics.py": "from sinvig_jax.evaluators import grounding\n",
    }
    modules = {}
    for rel, text in files.items():
        path = tmp_path / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        parts = pathlib.Path(rel).with_suffix("").parts
        modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    bad = layer_violations(modules, tmp_path)
    assert bad == [
        "sinvig_jax/agent.py:4: sinvig_jax.agent (agent) imports sinvig_jax.train (training)",
        "sinvig_jax/evaluators/grounding.py:1: sinvig_jax.evaluators.grounding (evaluation) imports "
        "data_pipelines.tabletop.semantics (world)",
        "sinvig_jax/models/encdec.py:3: sinvig_jax.models.encdec (model) imports sinvig_jax.agent (agent)",
    ], bad  # the world importing an evaluator and a package importing its own module are allowed


def test_the_layers_only_look_down():
    """A layer lists only layers above it in LAYERS (bottom-up), so the allowed imports have no cycle."""
    order = [layer for layer, _, _ in LAYERS]
    for i, (layer, _, below) in enumerate(LAYERS):
        later = set(below) - set(order[:i])
        assert not later, f"{layer} may import a layer listed after it: {later}"


def test_no_import_cycles_between_modules():
    """No two project modules import each other, directly or through others (function-level imports count)."""
    modules = project_modules()
    known = set(modules)
    graph = {n: {m for _, m in imports_of(n, p, known)} for n, p in modules.items()}
    cycles = []
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> None:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph[n]):
            if m.startswith(n + ".") or n.startswith(m + "."):
                continue  # a package and its own modules
            if state.get(m) == 1:
                cycles.append(" -> ".join(stack[stack.index(m):] + [m]))
            elif m not in state:
                visit(m)
        stack.pop()
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n)
    assert not cycles, "import cycles:\n" + "\n".join(cycles)
