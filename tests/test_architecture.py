"""The architecture as docs/architecture.md states it, checked on the source:

* the layers import one way only (function-local imports included):
  ``mbrig`` base (errors, fileio, imagesize, formats) < calibrate < capture < sim < train < tools;
* each on-disk name is a string constant of exactly one product module (its format's owner);
* no product file over 500 lines, no function over 80 lines;
* wide signatures counted: functions over 8 parameters may only become fewer;
* imports at the top: a function-local import only for what may load lazily (matplotlib, the
  optional extras, torch's heavy subsystems) or to break a load-time cycle, under 40 in all.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: top-level package -> (folder, layer); a package may import only its own layer and those below
LAYERS: dict[str, tuple[str, int]] = {
    "base": ("mbrig", 0),
    "calibrate": ("calibrate", 1),
    "capture": ("capture", 2),
    "sim": ("sim", 3),
    "train": ("train", 4),
    "tools": ("tools", 5),
}
#: the entry point ``python -m mbrig`` is the command line's, not the base layer's
ENTRY_POINTS = {ROOT / "mbrig" / "__main__.py"}

ON_DISK_NAMES = ("rig.json", "session.json", "journal.jsonl", "meta.json", "rectified",
                 # the run folder's (mbrig/formats/run.py)
                 "last.pt", "model.pt", "summary.json", "log.csv", "val.csv", "split.json", "train_config.json",
                 # the rectified set's disparity ground truth (mbrig/formats/rectified.py), the import record (import_record.py)
                 "disparity.png", "import.json")


def _product_files() -> list[Path]:
    files: list[Path] = []
    for folder, _ in LAYERS.values():
        files.extend(p for p in sorted((ROOT / folder).rglob("*.py")) if "__pycache__" not in p.parts)
    return files


def _layer_of_module(name: str) -> int | None:
    """The layer of an absolute module name ``mbrig.X...`` (None: not mbrig's)."""
    parts = name.split(".")
    if parts[0] != "mbrig":
        return None
    if len(parts) > 1 and parts[1] in LAYERS and parts[1] != "base":
        return LAYERS[parts[1]][1]
    return 0


def _layer_of_file(path: Path) -> int:
    top = path.relative_to(ROOT).parts[0]
    return next(layer for folder, layer in LAYERS.values() if folder == top)


def _imports(tree: ast.AST) -> list[tuple[int, str]]:
    """Every ``import mbrig...`` and ``from mbrig... import`` in the tree, nested ones included
    (relative imports stay inside their package, so they cannot cross a layer)."""
    found: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.extend((node.lineno, a.name) for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module))
            if node.module == "mbrig":  # from mbrig import calibrate
                found.extend((node.lineno, f"mbrig.{a.name}") for a in node.names)
    return found


def test_the_source_tree_is_found():
    files = _product_files()
    assert len(files) > 50 and all(f.exists() for f in files)


def test_imports_go_one_way_only():
    violations = []
    for path in _product_files():
        if path in ENTRY_POINTS:
            continue
        own = _layer_of_file(path)
        for lineno, name in _imports(ast.parse(path.read_text(), str(path))):
            layer = _layer_of_module(name)
            if layer is not None and layer > own:
                violations.append(f"{path.relative_to(ROOT)}:{lineno} imports {name}")
    assert not violations, "imports against the layer order:\n" + "\n".join(violations)


def test_the_layer_check_sees_a_function_local_import(tmp_path):
    bad = "def f():\n    from mbrig.tools.cli import main\n    return main\n"
    names = [n for _, n in _imports(ast.parse(bad))]
    assert names == ["mbrig.tools.cli"] and _layer_of_module(names[0]) == 5 > LAYERS["calibrate"][1]


def _docstring_nodes(tree: ast.AST) -> set[int]:
    ids: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = getattr(node, "body", [])
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                ids.add(id(body[0].value))
    return ids


@pytest.mark.parametrize("name", ON_DISK_NAMES)
def test_each_on_disk_name_is_spelled_in_one_module(name):
    owners = []
    for path in _product_files():
        tree = ast.parse(path.read_text(), str(path))
        docs = _docstring_nodes(tree)
        for node in ast.walk(tree):
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs:
                if node.value == name:
                    owners.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    modules = {o.split(":")[0] for o in owners}
    assert len(modules) == 1, f"{name!r} is spelled as a string in {len(modules)} modules: {sorted(owners)}"


def test_files_and_functions_are_short():
    long_files, long_functions = [], []
    for path in _product_files():
        text = path.read_text()
        if text.count("\n") > 500:
            long_files.append(f"{path.relative_to(ROOT)}: {text.count(chr(10))} lines")
        for node in ast.walk(ast.parse(text, str(path))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > 80:
                    long_functions.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name}: {n} lines")
    assert not long_files and not long_functions, "\n".join(long_files + long_functions)


#: what a function may import lazily: matplotlib (figures only), the optional extras (onnx,
#: onnxruntime, tensorboard), torch's compiler, and a same-folder helper of docs/bench/experiments
LAZY_OK = ("matplotlib", "onnx", "onnxruntime", "torch._inductor", "torch.utils.tensorboard", "tools_eval")
#: (file, module): a load-time cycle broken on purpose (formats/session.py imports session_check)
CYCLE_BREAKS = {("mbrig/formats/session_check.py", "mbrig.formats.session")}
MAX_LOCAL_IMPORTS = 40


def _local_imports(path: Path) -> list[tuple[int, str]]:
    """(line, module) of each import statement inside a function of ``path``."""
    found = []
    for fn in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for node in ast.walk(fn):
                if isinstance(node, ast.Import):
                    found.extend((node.lineno, a.name) for a in node.names)
                elif isinstance(node, ast.ImportFrom):
                    found.append((node.lineno, "." * node.level + (node.module or "")))
    return found


def test_imports_are_at_the_top():
    files = _product_files() + sorted((ROOT / "docs" / "bench" / "experiments").glob("*.py"))
    local, wrong = 0, []
    for path in files:
        rel = str(path.relative_to(ROOT))
        for lineno, name in _local_imports(path):
            local += 1
            lazy = any(name == ok or name.startswith(ok + ".") for ok in LAZY_OK)
            if not lazy and (rel, name) not in CYCLE_BREAKS:
                wrong.append(f"{rel}:{lineno} imports {name} inside a function")
    assert not wrong, "move these imports to the top of their module:\n" + "\n".join(wrong)
    assert local < MAX_LOCAL_IMPORTS, f"{local} function-local imports (at most {MAX_LOCAL_IMPORTS - 1})"


def test_the_import_check_sees_a_nested_import(tmp_path):
    bad = tmp_path / "m.py"
    bad.write_text("def f(x):\n    if x:\n        from mbrig.errors import UsageError\n    return x\n")
    assert _local_imports(bad) == [(3, "mbrig.errors")]


#: functions over 8 parameters (self not counted) allowed: none since issue 33 item 6 grouped the last seven into configs
MAX_WIDE_SIGNATURES = 0


def _wide_signatures() -> list[str]:
    found = []
    for path in _product_files():
        for fn in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                a = fn.args
                n = len(a.posonlyargs) + len(a.args) + len(a.kwonlyargs) - (a.args[:1] != [] and a.args[0].arg in ("self", "cls"))
                if n > 8:
                    found.append(f"{path.relative_to(ROOT)}:{fn.lineno} {fn.name} ({n})")
    return found


def test_wide_signatures_only_become_fewer():
    wide = _wide_signatures()
    assert len(wide) <= MAX_WIDE_SIGNATURES, (f"{len(wide)} functions take over 8 parameters (at most "
                                              f"{MAX_WIDE_SIGNATURES}): group some into a config\n" + "\n".join(wide))


#: The classes besides the formats ``Rig`` whose fields hold camera or rig figures, and why each is not a second
#: geometry type. Camera intrinsics and the rectification (K, dist, K_rect, R_rect, view rotations) are held by
#: ``mbrig.formats.rigfile.Rig`` alone.
GEOMETRY_VIEWS = {
    ("train/geometry.py", "RigGeometry"): "the depth view of a Rig at one width (fx, width, baselines): RigInfo.geometry()",
    ("calibrate/intrinsics.py", "IntrinsicsResult"): "a fit (poses, residuals); its camera is a Rig (.camera)",
    ("sim/scene/model.py", "CameraModel"): "the scene file's virtual camera, the truth calibration recovers (.to_rig())",
    ("train/evaluate.py", "EvalConfig"): "the --focal-px / --baselines-mm overrides of a geometry read from the rig",
    ("train/virtual_sets.py", "LayeredPlanes"): "what a synthetic set is made with; it writes its rig.json through save_rig",
}
GEOMETRY_FIELDS = {"K", "K_rect", "R_rect", "dist", "rect_size", "view_rotations", "baselines_mm", "fx", "fx_px", "focal_px"}
CAMERA_FIELDS = {"K", "K_rect", "R_rect", "dist", "view_rotations"}


def _classes_with_fields(names: set[str]) -> dict[tuple[str, str], set[str]]:
    found = {}
    for path in _product_files():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ClassDef):
                fields = {b.target.id for b in node.body if isinstance(b, ast.AnnAssign) and isinstance(b.target, ast.Name)}
                if fields & names:
                    found[(path.relative_to(ROOT).as_posix(), node.name)] = fields & names
    return found


def test_one_rig_geometry_type():
    """The formats Rig is the one type that carries the camera, the rectification and the baselines; the other
    classes with such figures are the views and specs listed in GEOMETRY_VIEWS, and only the Rig holds K or R_rect."""
    found = _classes_with_fields(GEOMETRY_FIELDS)
    rig = ("mbrig/formats/rigfile.py", "Rig")
    assert rig in found and CAMERA_FIELDS | {"rect_size", "baselines_mm"} <= found.pop(rig)
    assert set(found) == set(GEOMETRY_VIEWS), "a new class holds rig geometry: make it a view of the formats Rig"
    with_camera = {k: v & CAMERA_FIELDS for k, v in found.items() if v & CAMERA_FIELDS}
    assert with_camera == {("calibrate/intrinsics.py", "IntrinsicsResult"): {"K", "dist"}}
