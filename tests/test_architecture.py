"""The layering rules of the code base, read from the source with ``ast``.

* ``workers/`` imports no driver, cluster, storage, recording or file-format package;
* no import cycle among the modules of ``pipeline/`` (function-level imports count);
* zarr is imported by the store module only (all zarr access goes through ``TileStore``);
* no module imports another module's private (``_name``) object;
* imports sit at the top of a module, except the few listed in ``LAZY`` with the
  measured reason.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("pipeline", "workers")

WORKERS_MAY_NOT = ("pipeline", "dask", "distributed", "zarr", "rerun", "laspy", "lazrs", "cv2")
#: workers that may use OpenCV's array functions (image algorithms, issue 21); never its
#: file or video I/O (checked below)
CV2_WORKERS = {"workers.occlusion_images", "workers.colour_mapping"}
CV2_IO = (
    "imread",
    "imwrite",
    "imdecode",
    "imencode",
    "VideoCapture",
    "VideoWriter",
    "FileStorage",
)
ZARR_MODULES = {"pipeline.engine.store"}

#: function-level imports that stay, (module, imported module): the reason
LAZY: dict[tuple[str, str], str] = {
    # `urbanmodel --help`, `info` and `config` do not start a cluster: distributed adds
    # about 0.6 s to the start-up (python -X importtime), paid only by the commands that
    # run a job
    ("pipeline.engine.cluster", "distributed"): "start-up time of the CLI (0.6 s)",
    ("pipeline.engine.cluster", "distributed.security"): "start-up time of the CLI",
    ("pipeline.engine.graph", "distributed"): "start-up time of the CLI",
    ("pipeline.cli", "pipeline.job"): "start-up time: job imports rerun, cv2, laspy, distributed",
    ("pipeline.cli", "pipeline.sim"): "start-up time of the CLI",
    ("pipeline.cli", "pipeline.model.train"): "start-up time of the CLI",
    ("pipeline.cli", "pipeline.model.calibrate"): "start-up time of the CLI",
    ("pipeline.cli", "pipeline.images"): "start-up time: images imports cv2",
    ("pipeline.cli", "traceback"): "only on a crash",
    ("pipeline.cli", "tempfile"): "only on a crash",
    # an optional dependency: CRS conversions only when an input has a CRS
    ("pipeline.engine.ingest", "pyproj"): "optional (only for inputs with a CRS)",
    ("pipeline.io.las", "pyproj"): "optional (only for inputs with a CRS)",
    ("pipeline.io.vpc", "pyproj"): "import time (~90 ms): only tiled outputs with a CRS",
    # the store on a URL: fsspec/s3fs are the optional `s3` extra, botocore and aiohttp
    # come with it; a local store never imports them
    ("pipeline.engine.store", "fsspec"): "optional (the s3 extra): only a store on a URL",
    ("pipeline.engine.store", "botocore"): "optional (the s3 extra): its errors named",
    ("pipeline.engine.store", "aiohttp"): "optional (the s3 extra): its errors named",
    ("pipeline.planes", "distributed"): "start-up time of the CLI (as pipeline.engine.graph)",
    ("pipeline.outputs", "distributed"): "start-up time of the CLI (as pipeline.engine.graph)",
}


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for p in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(p.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = p
    return out


MODULES = _modules()


def _imports(path: Path) -> Iterator[tuple[str, list[str], bool, int]]:
    """(module, names, at top level, line) of every import outside ``TYPE_CHECKING``
    (relative imports resolved)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    package = parts[:-1]
    typing_only: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for sub in ast.walk(node):
                typing_only.add(id(sub))
    top = {id(n) for n in tree.body}
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, [], id(node) in top, node.lineno
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - (node.level - 1)] if node.level else []
            mod = ".".join([*base, *([node.module] if node.module else [])])
            yield mod, [a.name for a in node.names], id(node) in top, node.lineno


def _internal(mod: str) -> str | None:
    """The project module an import names (a package's __init__ or a module)."""
    while mod:
        if mod in MODULES:
            return mod
        mod = mod.rpartition(".")[0]
    return None


def test_workers_import_no_driver_or_io_package():
    bad = []
    for mod, path in MODULES.items():
        if not mod.startswith("workers"):
            continue
        for imp, _, _, line in _imports(path):
            if imp.split(".")[0] == "cv2" and mod in CV2_WORKERS:
                continue
            if imp.split(".")[0] in WORKERS_MAY_NOT:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {imp}")
    assert not bad, bad


def test_image_workers_use_no_opencv_file_io():
    bad = []
    for mod in sorted(CV2_WORKERS & set(MODULES)):
        tree = ast.parse(MODULES[mod].read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and node.attr in CV2_IO:
                bad.append(f"{mod}:{node.lineno} uses cv2.{node.attr}")
    assert not bad, bad


def test_zarr_only_in_the_store():
    bad = [
        f"{path.relative_to(ROOT)}:{line}"
        for mod, path in MODULES.items()
        for imp, _, _, line in _imports(path)
        if imp.split(".")[0] == "zarr" and mod not in ZARR_MODULES
    ]
    assert not bad, f"zarr imported outside {sorted(ZARR_MODULES)}: {bad}"


def test_no_private_name_imported_across_modules():
    bad = []
    for mod, path in MODULES.items():
        for imp, names, _, line in _imports(path):
            if _internal(imp) is None or _internal(imp) == mod:
                continue
            priv = [n for n in names if n.startswith("_") and not n.startswith("__")]
            if priv:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {priv} from {imp}")
    assert not bad, bad


def test_no_import_cycle_in_the_packages():
    graph: dict[str, set[str]] = {m: set() for m in MODULES}
    for mod, path in MODULES.items():
        for imp, names, _, _ in _imports(path):
            tgt = _internal(imp)
            # `from pkg import module` names a module, not the package's __init__
            for n in names:
                sub = _internal(f"{imp}.{n}")
                if sub is not None and sub != tgt:
                    graph[mod].add(sub)
                    tgt = None if tgt == imp and tgt not in MODULES else tgt
            if tgt is not None and tgt != mod and not (MODULES[tgt].name == "__init__.py"
                                                       and names):  # fmt: skip
                graph[mod].add(tgt)
    # depth-first search for a back edge
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                cycles.append([*stack[stack.index(n) :], n])
            elif n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)
    assert not cycles, f"import cycles: {cycles}"


def test_imports_are_at_the_top_unless_listed():
    bad = []
    for mod, path in MODULES.items():
        for imp, _, top, line in _imports(path):
            if top:
                continue
            key = next(
                (k for k in LAZY if k[0] == mod and (imp == k[1] or imp.startswith(k[1] + "."))),
                None,
            )
            if key is None:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {imp} inside a function")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("key", sorted(LAZY))
def test_every_listed_lazy_import_exists(key):
    mod, imp = key
    if mod not in MODULES:
        pytest.fail(f"LAZY lists {mod}, which does not exist")
    lazy = [i for i, _, top, _ in _imports(MODULES[mod]) if not top]
    assert any(i == imp or i.startswith(imp + ".") for i in lazy), (
        f"LAZY lists {imp} in {mod}, which imports it at the top or not at all: drop the entry"
    )
