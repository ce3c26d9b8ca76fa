"""The default viewer layout sent with every job recording (``rerun.blueprint``).

Opened in the rerun viewer, ``recording.rrd`` shows (issue 23):

* the **scene** (a 3-D view of ``world``, about 60 % of the window): the points
  coloured by the classifier's class, the division grid and the blocks visible;
  the scan colours, the ground truth, the errors, the super-voxels, the patches
  and the planes one click away (the eye icons of the blueprint panel, left);
* a **side column**: the job report (markdown: per-stage times, accuracy,
  counts), and in tabs the per-class confusion, the DTM and the DSM (elevation
  images in metres with a hillshade over them);
* a **bottom row** of time series: the seconds and points/s of each block and
  the IGMM's log-likelihood and clusters per Gibbs sweep.

Every time series is on its own timeline (``block``, ``sweep``) and also on the
shared sequence timeline :data:`STEP_TIMELINE` (the block id or the sweep), which
the time panel selects. The viewer plots every time series view against the one
timeline its time panel selects (rerun 0.41: a view cannot choose its timeline,
rerun issue 6828), so series on two timelines could never show at once; on
``step`` all four do, and switching the time panel to ``block`` or ``sweep``
still shows each on its own.

The layout depends only on which entities the recording holds
(:func:`job_blueprint`); the viewer's "reset blueprint" returns to it.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence

import numpy as np
import rerun.blueprint as rrb

from pipeline.report.recording import STEP_TIMELINE

__all__ = [
    "BLOCK_TIMELINE",
    "HIDDEN_BY_DEFAULT",
    "STEP_TIMELINE",
    "SWEEP_TIMELINE",
    "SeriesView",
    "job_blueprint",
    "series_views",
]

BLOCK_TIMELINE = "block"
"""Sequence timeline of the per-block series: the block id."""

SWEEP_TIMELINE = "sweep"
"""Sequence timeline of the IGMM's series: the Gibbs sweep."""

HIDDEN_BY_DEFAULT = (
    "world/points",
    "world/truth",
    "world/errors",
    "world/supervoxels",
    "world/patches",
    "world/planes",
    "world/moving",
)
"""Scene entities hidden when the recording opens (one click away); ``world/points``
is visible when there is no ``world/predicted``."""


class SeriesView:
    """A time series pane of the bottom row: its name, entities and own timeline."""

    def __init__(self, name: str, entities: Sequence[str], timeline: str) -> None:
        self.name = name
        self.entities = tuple(entities)
        self.timeline = timeline

    def __repr__(self) -> str:
        return f"SeriesView({self.name!r}, {self.entities!r}, {self.timeline!r})"


def series_views(entities: Collection[str]) -> list[SeriesView]:
    """The bottom row's time series panes for the entities a recording holds."""
    have = set(entities)
    out = []
    for name, ents, timeline in (
        ("seconds per block", ("blocks/seconds", "blocks/failed"), BLOCK_TIMELINE),
        ("points/s per block", ("blocks/points_per_second",), BLOCK_TIMELINE),
        ("IGMM log-likelihood per sweep", ("planes/convergence/loglik",), SWEEP_TIMELINE),
        ("IGMM clusters per sweep", ("planes/convergence/clusters",), SWEEP_TIMELINE),
    ):
        present = [e for e in ents if e in have]
        if present:
            out.append(SeriesView(name, present, timeline))
    return out


def _whole(timeline: str) -> rrb.VisibleTimeRange:
    return rrb.VisibleTimeRange(
        timeline, start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite()
    )


def _eye(bounds: tuple[np.ndarray, np.ndarray] | None) -> rrb.EyeControls3D | None:
    """An oblique look at the scene from the south-west, above (positions relative to
    the world origin, as logged)."""
    if bounds is None:
        return None
    lo, hi = (np.asarray(b, dtype=np.float64) for b in bounds)
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        return None
    centre = (lo + hi) / 2
    size = float(max(hi[0] - lo[0], hi[1] - lo[1], 1.0))
    position = centre + np.array([-0.45 * size, -0.75 * size, 0.55 * size])
    return rrb.EyeControls3D(
        position=position.tolist(), look_target=centre.tolist(), eye_up=[0.0, 0.0, 1.0]
    )


def job_blueprint(
    entities: Collection[str],
    *,
    scene_bounds: tuple[np.ndarray, np.ndarray] | None = None,
) -> rrb.Blueprint:
    """The default layout of a job recording holding ``entities``.

    Parameters
    ----------
    entities : collection of str
        Entity paths logged (``world/predicted``, ``blocks/seconds``, ...); panes of
        absent entities are left out.
    scene_bounds : (mins, maxs), optional
        The scene's box relative to the world origin, for the 3-D view's camera.

    Returns
    -------
    rerun.blueprint.Blueprint
    """
    have = set(entities)
    hidden = [
        e for e in HIDDEN_BY_DEFAULT if e in have or any(h.startswith(e + "/") for h in have)
    ]
    if "world/predicted" not in have and "world/points" in hidden:
        hidden.remove("world/points")
    scene = rrb.Spatial3DView(
        origin="world",
        name="scene",
        overrides={e: rrb.EntityBehavior(visible=False) for e in hidden},
        eye_controls=_eye(scene_bounds),
    )

    side: list[rrb.Container | rrb.View] = []
    if "report" in have:
        side.append(rrb.TextDocumentView(origin="report", name="report"))
    tabs: list[rrb.View] = []
    if "evaluation/confusion" in have:
        tabs.append(rrb.Spatial2DView(origin="evaluation/confusion", name="confusion"))
    for name in ("dtm", "dsm"):
        if f"rasters/{name}" in have:
            tabs.append(rrb.Spatial2DView(origin=f"rasters/{name}", name=f"{name.upper()} (m)"))
    if "blocks/events" in have:
        tabs.append(rrb.TextLogView(origin="blocks/events", name="failed blocks"))
    if tabs:
        side.append(rrb.Tabs(*tabs, active_tab=0))

    top: rrb.Container | rrb.View = scene
    if side:
        column = rrb.Vertical(*side, row_shares=[3, 2]) if len(side) == 2 else side[0]
        top = rrb.Horizontal(scene, column, column_shares=[7, 3])

    series = [
        rrb.TimeSeriesView(
            origin="/",
            contents=[f"+ {e}" for e in sv.entities],
            name=sv.name,
            time_ranges=[_whole(sv.timeline), _whole(STEP_TIMELINE)],
            plot_legend=rrb.PlotLegend(visible=False),
        )
        for sv in series_views(have)
    ]
    root: rrb.Container | rrb.View = top
    if series:
        root = rrb.Vertical(top, rrb.Horizontal(*series), row_shares=[4, 1])
    return rrb.Blueprint(
        root,
        rrb.BlueprintPanel(state="expanded"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=STEP_TIMELINE, state="collapsed"),
        auto_layout=False,
        auto_views=False,
    )
