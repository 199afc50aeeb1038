"""The layers import downwards only, and no two files import each other (an AST scan of the sources).

btf_addon/ (pure numpy) < shaders/ (bpy: OSL, node groups, material builders) < operators/ (Blender UI glue).
Every ``import`` statement counts, at module level or inside a function (a lazy import is still a
dependency). Imports by name at run time (``importlib.import_module("…")``) are not dependencies of the
layer: they are how the CLI dispatches to the Blender side; those that name ``operators`` from a lower
layer are listed and checked separately.
"""
import ast
import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGES = ("btf_addon", "shaders", "operators")
LAYER = {"btf_addon": 0, "shaders": 1, "operators": 2}

# run-time imports by name of an operators module from a lower layer, each with why it is there (checked below:
# a new one fails the test until it is moved down or listed here with its reason); none today
KNOWN_DYNAMIC_UPWARD = set()


def _modules():
    """{module name relative to the extension root: file path} for every source file of the three layers."""
    out = {}
    for pkg in PACKAGES:
        for dirpath, dirnames, files in os.walk(os.path.join(ROOT, pkg)):
            dirnames[:] = [d for d in dirnames if d != "__pycache__"]
            for fn in files:
                if not fn.endswith(".py"):
                    continue
                rel = os.path.relpath(os.path.join(dirpath, fn), ROOT)[:-3].split(os.sep)
                if rel[-1] == "__init__":
                    rel = rel[:-1]
                out[".".join(rel)] = os.path.join(dirpath, fn)
    return out


def _imports(name, path, known):
    """The known modules that file ``path`` (module ``name``) imports, and its run-time imports by string."""
    tree = ast.parse(open(path, encoding="utf-8").read(), path)
    is_pkg = os.path.basename(path) == "__init__.py"
    base = name.split(".") if is_pkg else name.split(".")[:-1]
    deps, dynamic = set(), set()

    def add(mod, names=()):
        hit = False
        for n in names:
            if f"{mod}.{n}" in known:
                deps.add(f"{mod}.{n}")
                hit = True
        if not hit:
            parts = mod.split(".")
            while parts and ".".join(parts) not in known:
                parts.pop()
            if parts:
                deps.add(".".join(parts))

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] in PACKAGES:
                    add(a.name)
        elif isinstance(node, ast.ImportFrom):
            names = [a.name for a in node.names]
            if node.level:
                up = base[:len(base) - (node.level - 1)] if node.level > 1 else base
                if node.level - 1 > len(base):
                    continue
                mod = ".".join(up + ([node.module] if node.module else []))
                add(mod, names) if mod else [add(n) for n in names]
            elif node.module and node.module.split(".")[0] in PACKAGES:
                add(node.module, names)
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "import_module":
            for s in ast.walk(node):
                if isinstance(s, ast.Constant) and isinstance(s.value, str):
                    for pkg in PACKAGES:
                        i = s.value.find(f".{pkg}.")
                        if i >= 0 or s.value.startswith(f"{pkg}."):
                            tail = s.value[i + 1:] if i >= 0 else s.value
                            dynamic.add(tail.strip("."))
    deps.discard(name)
    return deps, dynamic


def _graph():
    known = _modules()
    return known, {n: _imports(n, p, known) for n, p in known.items()}


def test_the_scan_sees_imports():
    """The scanner itself: a known relative import, a lazy import inside a function, a package import."""
    known, g = _graph()
    assert len(known) > 60
    assert "btf_addon.errors" in g["shaders.materials"][0]            # from ..btf_addon.errors import BTFError
    assert "shaders.nodegroups" in g["shaders.materials"][0]          # lazy: from . import nodegroups
    assert "shaders.materials" in g["operators.apply_material"][0]    # from ..shaders import materials as M
    assert {"shaders.guard", "shaders.lights"} <= g["shaders"][0]      # the package's register()


def test_no_upward_imports():
    """btf_addon imports neither shaders nor operators; shaders does not import operators."""
    _, g = _graph()
    bad = sorted((m, d) for m, (deps, _) in g.items() for d in deps
                 if LAYER[d.split(".")[0]] > LAYER[m.split(".")[0]])
    assert bad == [], "upward imports: " + ", ".join(f"{m} -> {d}" for m, d in bad)


def test_no_import_loop_between_two_files():
    _, g = _graph()
    loops = sorted({tuple(sorted((a, b))) for a, (deps, _) in g.items() for b in deps
                    if b in g and a in g[b][0]})
    assert loops == [], "import loops: " + ", ".join(f"{a} <-> {b}" for a, b in loops)


def test_run_time_imports_of_operators_from_below_are_the_known_ones():
    _, g = _graph()
    found = {(m, d) for m, (_, dyn) in g.items() if LAYER[m.split(".")[0]] < 2
             for d in dyn if d.startswith("operators")}
    assert found == KNOWN_DYNAMIC_UPWARD, found
