"""``urbanmodel train``: fit the classifier (thesis ch. 5, eq 5-10) on labelled scans.

The labelled scans go through the same tiled service as a run: ingest into a
store, then a Dask graph whose blocks grow super-voxels (with the halo) and
compute the classifier's features and graphs on the workers (stage
``mcrf_train``). The driver gathers every block's super-voxel and local nodes,
keeps the labelled ones (the class map decides which input codes are which
class; other codes are ignored) and fits the regional CRF, its logistic
regression, the local CRF and the point-level CRF with L-BFGS, then writes the
model file. The four fits are independent: they run as four tasks on the same
cluster (:func:`cluster_fit`, the training sets scattered once, largest first),
with a progress line per finished sub-model; each fit is a pure function
(:func:`workers.mcrf.fit_task`), so the weights are those of the sequential
fit (``tests/pipeline/model/test_train_fit.py``).
"""

from __future__ import annotations

import os
import sys
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from distributed import as_completed

from pipeline.config import JobConfig, as_plain
from pipeline.engine.cluster import dask_client
from pipeline.engine.graph import Progress, plan_blocks, raise_for_failures, run_graph
from pipeline.engine.ingest import ingest, open_sources
from pipeline.engine.outdir import OutputLock, check_out_dir
from pipeline.errors import InputError
from pipeline.model.classifier import ClassifierModel, fit_model, save_model
from pipeline.model.classmaps import load_class_map
from workers.mcrf import FitMap, FitTask, MCRFParams, SubModel, fit_task
from workers.mcrf_inputs import feature_names

__all__ = ["cluster_fit", "train"]


def cluster_fit(client: Any, *, progress: bool = True, stream: Any = None) -> FitMap:
    """A :data:`workers.mcrf.FitMap` that runs the sub-model fits as tasks on ``client``.

    Each training set is scattered once (the regional CRF and its logistic
    regression share one); the fits are submitted largest first (the order of
    :func:`workers.mcrf.fit_tasks`), so the longest starts at once and the others
    fill the remaining workers. A progress bar (``fit [###...] k/n``, on
    ``stream``, default stderr) names each sub-model as it finishes; ``progress``
    False turns it off. A failed fit raises its error here.
    """

    def run(
        tasks: list[FitTask],
        sets: dict[str, Any],
        n_classes: int,
        params: MCRFParams,
    ) -> Iterator[tuple[str, SubModel]]:
        bar = Progress(len(tasks), progress, stream, label="fit", every=0.0)
        token = uuid.uuid4().hex[:12]  # two trainings on one scheduler never share keys
        data = {
            g: client.scatter([sets[g]], hash=False)[0] for g in sorted({t.graph for t in tasks})
        }
        futures = [
            client.submit(
                fit_task,
                t,
                data[t.graph],
                n_classes,
                params,
                key=f"fit-{t.name}-{token}",
                pure=False,
                priority=len(tasks) - i,
            )
            for i, t in enumerate(tasks)
        ]
        names = {f.key: t.name for f, t in zip(futures, tasks, strict=True)}
        t0 = time.perf_counter()
        try:
            for fut in as_completed(futures):
                sm = fut.result()  # a failed fit raises its own error
                bar.step(note=f"{names[fut.key]} {time.perf_counter() - t0:.0f} s")
                yield names[fut.key], sm
        finally:
            for f in futures:
                f.release()
            for d in data.values():
                d.release()

    return run


def train(
    inputs: Sequence[str | os.PathLike[str]],
    model_out: str | os.PathLike[str],
    config: JobConfig,
    *,
    work_dir: str | os.PathLike[str] | None = None,
    log: Callable[[str], None] | None = None,
    client: Any = None,
) -> ClassifierModel:
    """Train on ``inputs`` and write the model to ``model_out`` (also returned)."""
    say = log or (lambda m: print(m, file=sys.stderr))
    t0 = time.perf_counter()
    out = Path(model_out)
    cmap = load_class_map(config.mcrf.class_map or None)
    sources = open_sources(inputs, config)
    work = Path(work_dir) if work_dir else out.with_name(out.name + ".work")
    for s in sources:  # the model file and the work folder must not be, or hold, an input
        if s.info.path.resolve() == out.resolve() or (
            out.exists() and os.path.samefile(s.info.path, out)
        ):
            raise InputError(
                f"--out {out}: is the input {s.info.path}; the model file would overwrite it"
            )
    if out.exists() and not out.is_file():
        raise InputError(f"--out {out}: is a folder; give the path of the model file to write")
    check_out_dir(work, [s.info.path for s in sources])
    with OutputLock(work):
        return _train_locked(inputs, out, work, config, sources, cmap, say, t0, client)


def _train_locked(
    inputs: Sequence[str | os.PathLike[str]],
    out: Path,
    work: Path,
    config: JobConfig,
    sources: Sequence[Any],
    cmap: Any,
    say: Callable[[str], None],
    t0: float,
    client: Any,
) -> ClassifierModel:
    """The training proper, with the work folder locked."""

    ing = ingest(inputs, work / "tiles.zarr", config, sources=sources, log=say)
    store = ing.store
    if "label" not in store.fields:
        raise InputError(
            f"{[str(p) for p in inputs]}: no labels to train on (LAS classification, or an "
            "ASCII/Oakland label column)"
        )
    stages = ["supervoxels", "mcrf_train"]
    if config.mcrf.colour:
        if "rgb" not in store.fields:
            raise InputError(
                f"{[str(p) for p in inputs]}: [mcrf] colour = true but the inputs have no RGB"
            )
        stages.insert(0, "normalised_rgb")
    cfg = config.replace(**{"graph.stages": stages})
    if client is not None:
        return _graph_and_fit(inputs, out, config, cfg, store, cmap, say, t0, client)
    with dask_client(cfg, say) as c:
        return _graph_and_fit(inputs, out, config, cfg, store, cmap, say, t0, c)


def _graph_and_fit(
    inputs: Sequence[str | os.PathLike[str]],
    out: Path,
    config: JobConfig,
    cfg: JobConfig,
    store: Any,
    cmap: Any,
    say: Callable[[str], None],
    t0: float,
    client: Any,
) -> ClassifierModel:
    """The block graph, then the sub-models' fits on the same cluster."""
    gres = run_graph(store, cfg, client, log=say)
    raise_for_failures(gres, store.path)
    region, points, point_graph = [], [], []
    for b in plan_blocks(store):
        have = set(store.block_arrays(b))
        if "crf_region_x" not in have:
            continue
        region.append(
            (
                store.read_block(b, "crf_region_x"),
                store.read_block(b, "crf_region_y"),
                store.read_block(b, "crf_region_edges").reshape(-1, 2),
            )
        )
        points.append(
            (
                store.read_block(b, "crf_point_x"),
                store.read_block(b, "crf_point_y"),
                store.read_block(b, "crf_point_edges").reshape(-1, 2),
            )
        )
        point_graph.append(
            (
                store.read_block(b, "crf_pt_x"),
                store.read_block(b, "crf_pt_y"),
                store.read_block(b, "crf_pt_edges").reshape(-1, 2),
            )
        )
    rnames, pnames = feature_names(config.mcrf.colour, config.mcrf.params)
    info = {
        "trained_on": [str(Path(p).resolve()) for p in inputs],
        "points": int(store.n_points),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "graph_seconds": round(gres.seconds, 3),
    }
    model = fit_model(
        region,
        points,
        class_map=cmap,
        params=config.mcrf.params,
        colour=config.mcrf.colour,
        region_names=rnames,
        point_names=pnames,
        config={
            "supervoxels": as_plain(config.supervoxels),
            "mcrf": as_plain(config.mcrf),
            "grid": as_plain(config.grid),
            "seed": config.seed,
        },
        info=info,
        point_graph=point_graph,
        fit=cluster_fit(client, progress=config.graph.progress),
        seed=config.seed,
    )
    save_model(out, model)
    say(
        f"train: {model.info['supervoxels']} super-voxels, {model.info['local_nodes']} local "
        f"nodes, classes {model.info['class_counts']}; fit {model.info['fit_seconds']:.1f} s, "
        f"total {time.perf_counter() - t0:.1f} s -> {out}"
    )
    return model
