"""Figures of the homography benchmark: MMA against the pixel threshold (D2-Net style)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping, Sequence

import matplotlib

matplotlib.use("Agg")  # files only; never needs a display
import matplotlib.pyplot as plt  # noqa: E402

from ..errors import UserError  # noqa: E402

GROUP_TITLES = {"i": "illumination", "v": "viewpoint"}
# What runs merged into one figure must share: the same generated views and budget.
SAME_VIEWS = ("dataset", "settings.max_keypoints", "settings.seed", "settings.max_images")


def plot_mma(results: dict, path: str | Path) -> Path:
    """One panel per split (plus, for HPatches, its illumination and viewpoint halves), one
    curve per method, MMA over thresholds 1..10 px. Returns ``path``."""
    path = Path(path)
    panels = []
    for split, info in results["splits"].items():
        title = f"{split} ({info['n_pairs']} pairs)"
        panels.append((title, {m: e["mma"] for m, e in info["methods"].items()}))
        groups = sorted({g for e in info["methods"].values() for g in e.get("groups", {})})
        for g in groups:
            curves = {m: e["groups"][g]["mma"] for m, e in info["methods"].items() if g in e.get("groups", {})}
            n = next(iter(e["groups"][g]["n_pairs"] for e in info["methods"].values() if g in e.get("groups", {})))
            panels.append((f"{split}: {GROUP_TITLES.get(g, g)} ({n} pairs)", curves))
    cols = 3 if len(panels) % 3 == 0 and len(panels) > 2 else min(len(panels), 2) or 1
    rows = (len(panels) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.6 * rows), squeeze=False)
    methods = list(dict.fromkeys(m for _, curves in panels for m in curves))
    colors = {m: plt.get_cmap("tab10" if len(methods) <= 10 else "tab20")(i) for i, m in enumerate(methods)}
    for ax, (title, curves) in zip(axes.flat, panels):
        for m, mma in curves.items():
            ts = sorted(int(t) for t in mma)
            ax.plot(ts, [mma[str(t)] for t in ts], marker="o", ms=3, lw=1.8, label=m, color=colors[m])
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("threshold [px]")
        ax.set_ylabel("MMA")
        ax.set_xlim(1, 10)
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=8, loc="lower right")
    fig.suptitle(f"{results.get('dataset', '')}: mutual NN, {results['settings']['max_keypoints']} keypoints",
                 fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _get(d: Any, dotted: str) -> Any:
    for k in dotted.split("."):
        d = d.get(k, {}) if isinstance(d, dict) else {}
    return d


def merge_runs(runs: Sequence[Mapping[str, Any]], names: Sequence[str] | None = None,
               methods: Sequence[str] | None = None, rename: Mapping[str, str] | None = None
               ) -> dict[str, Any]:
    """Homography ``results.json`` contents merged method by method (a later run wins).

    Runs must share ``SAME_VIEWS`` and the pair count of every split, or the figure would
    compare different things (UserError, naming the run by ``names``). ``methods`` picks and
    orders the methods of every split; ``rename`` maps method names to legend names.
    """
    names = list(names) if names is not None else [f"run {i}" for i in range(len(runs))]
    merged = json.loads(json.dumps(runs[0]))
    for name, run in zip(names[1:], runs[1:]):
        for key in SAME_VIEWS:
            if _get(run, key) != _get(merged, key):
                raise UserError(f"{name} differs in {key}")
        for split, info in run["splits"].items():
            if split not in merged["splits"] or info["n_pairs"] != merged["splits"][split]["n_pairs"]:
                raise UserError(f"{name} has other pairs in split {split}")
            merged["splits"][split]["methods"].update(info["methods"])
    rename = rename or {}
    for info in merged["splits"].values():
        found = info["methods"]
        keep = list(methods) if methods else list(found)
        missing = [m for m in keep if m not in found]
        if missing:
            raise UserError(f"no results for {', '.join(missing)}")
        info["methods"] = {rename.get(m, m): found[m] for m in keep}
    return merged
