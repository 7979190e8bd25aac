"""Every job's own error estimate: an fp64 re-render of a sample of its pixels.

After an fp32 render, :func:`estimate_error` re-renders a deterministic sample
of the pixels with the fp64 kernel (``Renderer.render_pixels``) and compares
them on display values, ``clamp(v, 0, 1)``.  A pixel is *bad* when a channel
differs by more than 2/255 (a NaN or an infinity is bad), as the hard-case
judge counts them (``benchmarks/hard_cases_judge.py``).

What is estimated: the share of *all* pixels of the image whose fp32 value is
beyond 2/255 of the fp64 kernel's, as a proxy for the float64 reference
(docs/accuracy.md, "Error estimate", compares the two on the hard cases).

The sample has two strata, which partition the image:

``edge``
    every pixel of the *edge blocks*: the ``block`` x ``block`` blocks whose grid
    pixel (below) differs from a 4-neighbouring block's by more than
    ``block_threshold`` in a channel, or is not finite (silhouettes, shadow
    edges, highlights: where float32 goes wrong).  A seeded simple random
    sample of at most ``edge_cap`` of them, or all of them (a census: their
    share is exact).
``rest``
    every other pixel, sampled on a stratified grid: one pixel per
    ``block`` x ``block`` block, at an offset given by a hash of the block
    and the seed (deterministic, no pattern aligned with the scene).

The combined share weights each stratum's share by its size; its 95 % upper
bound adds the strata's one-sided 97.5 % Clopper–Pearson bounds, weighted the
same way (Bonferroni: both hold together with probability >= 95 %).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the CLI client imports describe() without the scene model
    from kernels.scene import Scene

__all__ = [
    "DEFAULT_ESTIMATE",
    "EstimateSettings",
    "at_precision",
    "describe",
    "display_values",
    "error_stats",
    "estimate_error",
    "sample_pixels",
    "upper_bound",
    "with_error_options",
]

LSB = 1 / 255
BAD_LEVEL = 2 * LSB  # a channel beyond this (display values) makes a pixel bad


@dataclass(frozen=True)
class EstimateSettings:
    """How the sample is drawn; the defaults are the service's."""

    block: int = 8  # one grid pixel per block x block pixels (1 in 64)
    edge_cap: int = 4096  # at most this many edge pixels re-rendered
    # neighbouring blocks whose grid pixels are this far apart (a channel, display
    # values) are edge blocks; smooth shading changes by 16/255 over a block or two
    block_threshold: float = 64 * LSB
    seed: int = 0

    def __post_init__(self):
        if not 1 <= self.block <= 256:
            raise ValueError(f"block must be in 1..256, got {self.block!r}")
        if self.edge_cap < 0:
            raise ValueError(f"edge_cap must be >= 0, got {self.edge_cap!r}")


DEFAULT_ESTIMATE = EstimateSettings()


def at_precision(scene: Scene, precision: str) -> Scene:
    """``scene`` rendered at ``precision`` ("fp32" or "fp64"), all else the same."""
    render = scene.render.model_copy(update={"precision": precision})
    return scene.model_copy(update={"render": render})


def with_error_options(scene: Scene, max_error: float | None, estimate: bool = True) -> Scene:
    """``scene`` with a job's ``?max_error=`` (None: the scene's own) and opt-out."""
    update = {} if max_error is None else {"max_error": float(max_error)}
    if not estimate:
        update["error_estimate"] = False
    if not update:
        return scene
    return scene.model_copy(update={"render": scene.render.model_copy(update=update)})


def display_values(image: np.ndarray) -> np.ndarray:
    return np.clip(np.nan_to_num(image.astype(np.float64), nan=0.0, posinf=1.0, neginf=0.0), 0, 1)


def _hash(a: np.ndarray, b: np.ndarray, seed: int) -> np.ndarray:
    """uint64 per (a, b): splitmix64 of the pair and the seed."""
    with np.errstate(over="ignore"):
        x = (a.astype(np.uint64) << np.uint64(32)) ^ b.astype(np.uint64)
        x = x + np.uint64(seed & 0xFFFFFFFF) * np.uint64(0x9E3779B97F4A7C15)
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return x ^ (x >> np.uint64(31))


def grid_sample(width: int, height: int, block: int, seed: int) -> np.ndarray:
    """Pixel indices, one per block x block block (the last ones may be partial), in
    block-row-major order."""
    bx, by = np.meshgrid(np.arange(-(-width // block)), np.arange(-(-height // block)))
    bx, by = bx.ravel(), by.ravel()
    h = _hash(bx, by, seed)
    bw = np.minimum(block, width - bx * block).astype(np.uint64)
    bh = np.minimum(block, height - by * block).astype(np.uint64)
    x = bx * block + (h % bw).astype(np.int64)
    y = by * block + ((h >> np.uint64(32)) % bh).astype(np.int64)
    return y * width + x


def _gather(image: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """The (..., 3) values at flat pixel indices ``pixels`` of an (h, w, 3) image.

    ``np.take`` along the first axis: fancy indexing (``flat[pixels]``) copies each
    3-value row on its own, 17x slower here (4.6 against 0.27 ms for a 1080p grid)."""
    return np.take(image.reshape(-1, 3), pixels, axis=0)


def _finite(v: np.ndarray) -> np.ndarray:
    """bool (...): all three channels of (..., 3) ``v`` finite (or their sum
    overflows: then not). Elementwise adds, 6x faster than ``sum(axis=-1)``."""
    return np.isfinite(v[..., 0] + v[..., 1] + v[..., 2])


def _shown(v: np.ndarray) -> np.ndarray:
    """float32 display values, NaN as 0 (clip takes the infinities to 0 and 1)."""
    v = v.astype(np.float32, copy=False)
    return np.clip(np.where(np.isnan(v), np.float32(0), v), 0, 1)


def _channel_max(d: np.ndarray) -> np.ndarray:
    """The largest channel of (..., 3) ``d`` (faster than max(axis=-1) over 3)."""
    return np.maximum(np.maximum(d[..., 0], d[..., 1]), d[..., 2])


def _blocks_apart(shown: np.ndarray, finite: np.ndarray, threshold) -> np.ndarray:
    """bool (by, bx): blocks whose grid pixel is not finite or differs from a
    4-neighbouring block's by more than ``threshold``, both blocks marked."""
    marked = ~finite
    dx = _channel_max(np.abs(shown[:, 1:] - shown[:, :-1])) > threshold
    dy = _channel_max(np.abs(shown[1:] - shown[:-1])) > threshold
    marked[:, 1:] |= dx
    marked[:, :-1] |= dx
    marked[1:] |= dy
    marked[:-1] |= dy
    return marked


def edge_blocks(image: np.ndarray, grid: np.ndarray, block: int, threshold: float):
    """(by, bx) of the blocks :func:`_blocks_apart` marks from the grid pixels alone."""
    height, width = image.shape[:2]
    nbx, nby = -(-width // block), -(-height // block)
    samples = _gather(image, grid.reshape(nby, nbx))  # grid is block-row-major
    finite = _finite(samples)
    shown = _shown(samples)
    return np.nonzero(_blocks_apart(shown, finite, np.float32(threshold)))


def sample_pixels(image: np.ndarray, settings: EstimateSettings):
    """(rest stratum's grid pixels, edge stratum's sample, edge stratum size).

    The edge stratum is every pixel of the blocks :func:`edge_blocks` marks: the
    host work follows the sample, not the image (a gradient over a 1920 x 1080
    image in numpy takes longer than the seed scene's render).  Its sample is
    drawn uniformly without replacement (seeded), or is all of it if it is small.
    """
    height, width = image.shape[:2]
    block = settings.block
    grid = grid_sample(width, height, block, settings.seed)
    by, bx = edge_blocks(image, grid, block, settings.block_threshold)
    marked = np.zeros(grid.shape, bool)
    marked[by * -(-width // block) + bx] = True
    rest = np.sort(grid[~marked])
    # the marked blocks' sizes (the last column and row may be partial)
    bw = np.minimum(block, width - bx * block)
    bh = np.minimum(block, height - by * block)
    sizes = bw * bh
    population = int(sizes.sum())
    take = min(population, settings.edge_cap)
    if take == 0:
        return rest, np.zeros(0, np.int64), population
    picks = np.random.default_rng(settings.seed).choice(population, take, replace=False)
    # pick -> (block, offset within it), by the blocks' cumulative sizes
    starts = np.cumsum(sizes) - sizes
    k = np.searchsorted(starts, picks, side="right") - 1
    off = picks - starts[k]
    x = bx[k] * block + off % bw[k]
    y = by[k] * block + off // bw[k]
    return rest, np.sort(y * width + x), population


def upper_bound(bad: int, n: int, confidence: float) -> float:
    """One-sided Clopper–Pearson upper bound on a share, from ``bad`` of ``n``."""
    if n == 0:
        return 1.0
    if bad >= n:
        return 1.0
    # the beta quantile, as scipy.stats.beta.ppf computes it, without importing
    # scipy.stats (1 s here, against 0.4 s for scipy.special): only when needed
    from scipy.special import betaincinv

    return float(betaincinv(bad + 1, n - bad, confidence))


def _stratum(err: np.ndarray, population: int) -> dict:
    n, bad = len(err), int((err > BAD_LEVEL).sum())
    census = n >= population
    share = bad / n if n else 0.0
    return {
        "pixels": population,
        "sample": n,
        "bad": bad,
        "share": share,
        "upper": share if census else upper_bound(bad, n, 0.975),
    }


def error_stats(image: np.ndarray, pixels: np.ndarray, values: np.ndarray,
                rest: int, edge_pixels: int, edge_population: int) -> dict:  # fmt: skip
    """The estimate from the fp64 ``values`` at ``pixels``: the first ``rest`` are the
    rest stratum's sample, the next ``edge_pixels`` the edge stratum's."""
    ours = _gather(image, pixels)
    diff = np.abs(_shown(ours) - _shown(values))  # float32: the difference of two floats
    diff[~_finite(ours)] = 1.0
    err = _channel_max(diff).astype(np.float64)
    total = image.shape[0] * image.shape[1]
    strata = {
        "edge": _stratum(err[rest : rest + edge_pixels], edge_population),
        "rest": _stratum(err[:rest], total - edge_population),
    }
    weights = {k: s["pixels"] / total for k, s in strata.items()}
    return {
        "reference": False,
        "sample": len(pixels),
        "max_diff": float(err.max()) if len(err) else 0.0,
        "rms_diff": float(np.sqrt(np.mean(diff.astype(np.float64) ** 2))) if len(err) else 0.0,
        "bad_share": sum(weights[k] * s["share"] for k, s in strata.items()),
        "bad_share_upper95": min(1.0, sum(weights[k] * s["upper"] for k, s in strata.items())),
        "strata": strata,
    }


def estimate_error(renderer, scene: Scene, image: np.ndarray,
                   settings: EstimateSettings | None = None) -> dict:  # fmt: skip
    """``stats.error`` of ``image``, ``scene``'s fp32 render (docs/interfaces.md)."""
    t0 = time.perf_counter()
    settings = settings or DEFAULT_ESTIMATE
    rest, edges, edge_population = sample_pixels(image, settings)
    pixels = np.concatenate([rest, edges])
    values = renderer.render_pixels(at_precision(scene, "fp64"), pixels)
    stats = error_stats(image, pixels, values, len(rest), len(edges), edge_population)
    stats["seconds"] = time.perf_counter() - t0
    return stats


def describe(stats: dict) -> str | None:
    """One line on a job's ``stats.error`` and precision for the CLI; None without them."""
    error = stats.get("error")
    if error is None:
        return None
    why = f"{stats.get('precision', '?')}: {stats.get('precision_reason', '')}"
    if "unavailable" in error:
        return f"  error estimate unavailable ({error['unavailable']}); {why}"
    if error.get("reference"):
        error = error.get("fp32")
        if error is None:
            return f"  error: fp64, the reference itself; {why}"
    return (
        f"  error: {100 * error['bad_share']:.2f} % of pixels beyond 2/255 of fp64 "
        f"(95 % bound {100 * error['bad_share_upper95']:.2f} %), max {error['max_diff']:.4f}, "
        f"{error['sample']} pixels sampled in {error['seconds'] * 1e3:.0f} ms; {why}"
    )
