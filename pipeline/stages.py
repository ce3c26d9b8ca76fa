"""The stage registry: what each per-block stage needs and provides.

A stage is a thin adapter from a :class:`BlockContext` (the block's points plus
its halo, as numpy arrays) to a ``workers`` function. It declares the context
fields it ``needs`` and those it ``provides``; the graph builder checks a chain
against the fields the store has and dry-runs it on an empty block before any
task is submitted. Per-point outputs are computed for core and halo points and
kept for the core points only; per-division outputs cover the block's divisions.

Stages: ``division_stats`` (count, bounds, density per division, 5.5),
``normalised_rgb`` (eq 2-3) and ``features`` (TLS normals eq 3-3, normalised
saliency eq 3-2, over k-NN regions until super-voxels exist). Later chapters
add super-voxels, the mCRF and RANSAC here.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from workers.colour import normalised_rgb
from workers.divisions import division_statistics
from workers.features import PointFeatureParams, point_features

from .errors import StageError
from .tiling import Grid

__all__ = ["STAGES", "BlockContext", "Stage", "check_chain", "empty_context", "run_chain"]


@dataclass
class BlockContext:
    """A block's points (core first, then halo) and what stages added.

    ``fields`` always holds ``xyz`` (n, 3), ``core`` (n,) bool and
    ``division`` (n,) int64 (block-major ordinal; halo points carry their own
    division's ordinal), plus whichever of ``rgb``, ``intensity``, ``label``
    the store has.
    """

    block: int
    grid: Grid
    n_core: int
    fields: dict[str, np.ndarray]
    rng: np.random.Generator
    params: dict[str, Any] = field(default_factory=dict)

    @property
    def divisions(self) -> tuple[int, int]:
        return self.grid.block_divisions(self.block)


StageFn = Callable[[BlockContext], dict[str, np.ndarray]]


@dataclass(frozen=True)
class Stage:
    """A per-block stage.

    Attributes
    ----------
    name : str
    needs : tuple of str
        Context fields read.
    provides : tuple of str
        Context fields added (per point, length n) for later stages.
    point_outputs : tuple of str
        Provided per-point fields stored (core points only) in the block group.
    division_outputs : tuple of str
        Per-division arrays (length = the block's divisions) stored.
    laz_dims : tuple of (name, dtype)
        Point outputs written as extra dimensions of ``points.laz``.
    run : callable
        ``run(ctx) -> dict`` of the provided and division outputs.
    """

    name: str
    needs: tuple[str, ...]
    provides: tuple[str, ...]
    run: StageFn
    point_outputs: tuple[str, ...] = ()
    division_outputs: tuple[str, ...] = ()
    laz_dims: tuple[tuple[str, str], ...] = ()


# ------------------------------------------------------------------ stages
def _division_stats(ctx: BlockContext) -> dict[str, np.ndarray]:
    first, last = ctx.divisions
    core = ctx.fields["core"]
    st = division_statistics(
        ctx.fields["xyz"][core],
        ctx.fields["division"][core] - first,
        n_divisions=last - first,
        area=ctx.grid.dx * ctx.grid.dy,
    )
    return {
        "division_count": st.count,
        "division_mins": st.mins,
        "division_maxs": st.maxs,
        "division_density": st.density,
    }


def _normalised_rgb(ctx: BlockContext) -> dict[str, np.ndarray]:
    return {"nrgb": normalised_rgb(ctx.fields["rgb"])}


FEATURE_DIMS = ("normal_x", "normal_y", "normal_z", "clutterness", "surfaceness", "curveness")


def _features(ctx: BlockContext) -> dict[str, np.ndarray]:
    """TLS normals (eq 3-3) and normalised saliency (eq 3-2) over k-NN regions.

    The regions span core and halo points, so features near block borders see
    across them. Super-voxel regions replace the k-NN ones once they exist.
    """
    params = PointFeatureParams.from_dict(dict(ctx.params.get("features", {})))
    ef = point_features(ctx.fields["xyz"], params=params)
    out: dict[str, np.ndarray] = {"normal": ef.normals}
    for j, d in enumerate(FEATURE_DIMS[:3]):
        out[d] = ef.normals[:, j].astype(np.float32)
    for j, d in enumerate(FEATURE_DIMS[3:]):
        out[d] = ef.saliency[:, j].astype(np.float32)
    return out


STAGES: dict[str, Stage] = {
    "division_stats": Stage(
        name="division_stats",
        needs=("xyz", "division", "core"),
        provides=(),
        run=_division_stats,
        division_outputs=("division_count", "division_mins", "division_maxs", "division_density"),
    ),
    "normalised_rgb": Stage(
        name="normalised_rgb",
        needs=("rgb",),
        provides=("nrgb",),
        run=_normalised_rgb,
        point_outputs=("nrgb",),
    ),
    "features": Stage(
        name="features",
        needs=("xyz",),
        provides=("normal", *FEATURE_DIMS),
        run=_features,
        point_outputs=FEATURE_DIMS,
        laz_dims=tuple((d, "float32") for d in FEATURE_DIMS),
    ),
}

BASE_FIELDS = ("xyz", "core", "division")


def check_chain(
    names: Sequence[str], store_fields: Sequence[str]
) -> tuple[list[Stage], dict[str, str]]:
    """Resolve a chain; stages whose input fields are absent are skipped.

    Returns the stages to run and ``{stage: reason}`` for the skipped ones. A
    need that is neither an input field nor provided by an earlier stage of
    the chain is a configuration error.
    """
    have = set(BASE_FIELDS) | (set(store_fields) & {"rgb", "intensity", "label"})
    input_fields = {"rgb", "intensity", "label"}
    run: list[Stage] = []
    skipped: dict[str, str] = {}
    for n in names:
        if n not in STAGES:
            raise StageError(f"unknown stage {n!r}; valid: {sorted(STAGES)}")
        st = STAGES[n]
        missing = [f for f in st.needs if f not in have]
        if missing:
            absent_inputs = [f for f in missing if f in input_fields]
            if absent_inputs and len(absent_inputs) == len(missing):
                skipped[n] = f"the inputs have no {', '.join(absent_inputs)}"
                continue
            raise StageError(
                f"stage {n!r} needs {missing}, which no earlier stage of {list(names)} provides"
            )
        have |= set(st.provides)
        run.append(st)
    return run, skipped


def run_chain(stages: Sequence[Stage], ctx: BlockContext) -> dict[str, np.ndarray]:
    """Run the stages on one block; returns the arrays to store for it."""
    out: dict[str, np.ndarray] = {}
    n = ctx.fields["xyz"].shape[0]
    for st in stages:
        res = st.run(ctx)
        for k in st.provides:
            if k not in res:
                raise StageError(f"stage {st.name!r} did not return its output {k!r}")
            if res[k].shape[0] != n:
                raise StageError(
                    f"stage {st.name!r} returned {k!r} with {res[k].shape[0]} rows for {n} points"
                )
            ctx.fields[k] = res[k]
        for k in st.point_outputs:
            out[k] = np.ascontiguousarray(res[k][: ctx.n_core])
        for k in st.division_outputs:
            out[k] = res[k]
    return out


def empty_context(grid: Grid, store_fields: Sequence[str], block: int = 0) -> BlockContext:
    """A context with zero points, for the dry run of a chain."""
    f: dict[str, np.ndarray] = {
        "xyz": np.zeros((0, 3)),
        "core": np.zeros(0, dtype=bool),
        "division": np.zeros(0, dtype=np.int64),
    }
    if "rgb" in store_fields:
        f["rgb"] = np.zeros((0, 3), dtype=np.uint16)
    if "intensity" in store_fields:
        f["intensity"] = np.zeros(0, dtype=np.uint16)
    if "label" in store_fields:
        f["label"] = np.zeros(0, dtype=np.int32)
    return BlockContext(block, grid, 0, f, np.random.default_rng(0))
