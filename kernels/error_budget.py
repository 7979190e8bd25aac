"""A job's error estimate and error budget, after its render (docs/service.md, "Error estimate").

Used by the worker (``jobs/worker.py``) and by ``brass render``, which imports no
``jobs`` module.

:func:`check_error` adds ``stats.error``, ``stats.precision`` and
``stats.precision_reason`` to a render's stats and, when the scene's
``render.max_error`` (which a job's ``?max_error=`` sets) is below the
fp32 estimate's 95 % upper bound, renders the scene again in fp64 and
returns that render instead.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from kernels.error_estimate import DEFAULT_ESTIMATE, EstimateSettings, at_precision, estimate_error
from kernels.render import RenderResult
from kernels.scene import Scene

__all__ = ["check_error"]

log = logging.getLogger(__name__)


def check_error(renderer, scene: Scene, result: RenderResult, settings: EstimateSettings | None,
                render_fp64: Callable[[Scene], RenderResult]) -> RenderResult:  # fmt: skip
    """``result`` (or its fp64 re-render) with the error stats of docs/service.md.

    ``settings`` None turns the estimate off for jobs without a budget; a
    budget always takes an estimate (it cannot be checked without one).
    ``render_fp64(scene)`` renders the escalation (with the job's progress
    and cancel), so a RenderCancelled or RenderError from it is the caller's.
    """
    stats, budget = result.stats, scene.render.max_error
    if scene.render.precision == "fp64":
        # fp64 is what the estimate compares against: the job is its own reference
        stats.update(error={"reference": True}, precision="fp64",
                     precision_reason="the scene asks for fp64")  # fmt: skip
        return result
    wanted = scene.render.error_estimate and settings is not None
    if budget is None and not wanted:
        stats.update(precision="fp32", precision_reason="the scene asks for fp32")
        return result
    try:
        error = estimate_error(renderer, scene, result.image, settings or DEFAULT_ESTIMATE)
    except Exception as exc:  # a measurement of a good image must not fail its job
        log.exception("error estimate failed")
        stats.update(error={"unavailable": f"{type(exc).__name__}: {exc}"}, precision="fp32",
                     precision_reason="the scene asks for fp32; the estimate failed")  # fmt: skip
        return result
    upper = error["bad_share_upper95"]
    if budget is None or upper <= budget:
        reason = "the scene asks for fp32"
        if budget is not None:
            reason = (
                f"the fp32 estimate's 95 % upper bound {upper:.3g} is within max_error {budget:g}"
            )
        stats.update(error=error, precision="fp32", precision_reason=reason)
        return result
    again = render_fp64(at_precision(scene, "fp64"))
    again.stats.update(
        error={"reference": True, "fp32": error},
        precision="fp64",
        precision_reason=f"escalated: the fp32 estimate's 95 % upper bound {upper:.3g} "
        f"exceeds max_error {budget:g}",
        fp32_render_seconds=stats.get("render_seconds"),
    )
    return again
