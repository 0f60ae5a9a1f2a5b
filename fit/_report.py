"""Report files of a fit: target | fit | difference, the loss curve, a JSON and a text
summary, and the final renders as EXR. Figures use matplotlib's Agg canvas directly (no
pyplot, no global backend)."""

from __future__ import annotations

import json
import os

import numpy as np

from render._image_io import srgb_encode, write_image

from ._result import FitResult


def _display(img, white):
    return np.clip(srgb_encode(np.clip(img / white, 0, 1)), 0, 1)


def _figure(width_in, height_in):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def side_by_side(path, result: FitResult) -> None:
    """PNG: one row per target: target | fit (sRGB, same white point) | difference
    (fit - target) / mean(target), channel mean, signed colour map; masked-out pixels grey."""
    n = len(result.targets)
    fig = _figure(10.5, 3.3 * n)
    axes = fig.subplots(n, 3, squeeze=False)
    for i, (tgt, img, m) in enumerate(zip(result.targets, result.images, result.masks)):
        white = float(np.percentile(tgt[m], 99.5)) or 1.0
        mean = float(np.mean(tgt[m]))
        diff = np.mean(img - tgt, axis=2) / mean
        lim = float(np.percentile(np.abs(diff[m]), 99)) or 1e-6
        diff = np.where(m, diff, np.nan)
        axes[i, 0].imshow(_display(tgt, white), interpolation="nearest")
        axes[i, 0].set_title(f"target {i}")
        axes[i, 1].imshow(_display(img, white), interpolation="nearest")
        axes[i, 1].set_title(f"fit (rel. RMSE {result.rel_rmse[i]:.3f})")
        import matplotlib

        cmap = matplotlib.colormaps["RdBu_r"].with_extremes(bad="0.6")
        im = axes[i, 2].imshow(diff, cmap=cmap, vmin=-lim, vmax=lim, interpolation="nearest")
        axes[i, 2].set_title("(fit - target) / mean(target)")
        fig.colorbar(im, ax=axes[i, 2], fraction=0.046, pad=0.04)
        for a in axes[i]:
            a.set_xticks([])
            a.set_yticks([])
    fig.tight_layout()
    fig.savefig(os.fspath(path))


def loss_curve(path, result: FitResult) -> None:
    """PNG: the loss after every solver step (log scale), stages separated."""
    fig = _figure(6.4, 4.0)
    ax = fig.subplots()
    h = np.asarray(result.loss_history)
    x = np.arange(len(h))
    st = np.asarray(result.history_stage)
    for s in np.unique(st):
        sel = st == s
        info = result.stages[int(s)]
        ax.semilogy(x[sel], np.maximum(h[sel], 1e-300), "o-", ms=3,
                    label=f"stage {int(s)}: {info.width}x{info.height}, {info.spp} spp, {info.sss_samples} sss"
                          + (f" (sampling re-frozen, round {info.round})" if info.round else ""))
    ax.set_xlabel("solver step")
    ax.set_ylabel("loss (0.5 sum of squared relative residuals)" if result.loss == "l2" else f"{result.loss} loss")
    ax.set_title(f"{result.solver}: {'converged' if result.success else 'not converged'} in {result.num_steps} steps")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.fspath(path))


def write_report(directory, result: FitResult, *, inputs: dict | None = None, plots: bool = True) -> list[str]:
    """Write fit_T.exr (the final render of each target, linear), summary.json,
    summary.txt and, with `plots` (they need matplotlib), side_by_side.png and loss.png
    into `directory` (created if missing). Returns the paths written."""
    directory = os.fspath(directory)
    os.makedirs(directory, exist_ok=True)
    paths = []
    for i, img in enumerate(result.images):
        p = os.path.join(directory, f"fit_{i}.exr")
        write_image(p, img)
        paths.append(p)
    data = {"inputs": inputs or {}, **result.as_dict()}
    p = os.path.join(directory, "summary.json")
    with open(p, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=2)
    paths.append(p)
    p = os.path.join(directory, "summary.txt")
    with open(p, "w", encoding="utf-8") as f:
        f.write(result.summary() + "\n")
    paths.append(p)
    if plots:
        p = os.path.join(directory, "side_by_side.png")
        side_by_side(p, result)
        paths.append(p)
        p = os.path.join(directory, "loss.png")
        loss_curve(p, result)
        paths.append(p)
    return paths
