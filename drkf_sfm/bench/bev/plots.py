"""BEV figures: pairs per rotation bin, accuracy curves per method, and match pictures."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

import cv2
import numpy as np

from .geometry import CORRECT_PX


def plot_histogram(counts_real: Sequence[int], counts_synthetic: Sequence[int], bin_deg: float,
                   path: str | Path, title: str = "") -> Path:
    """Stacked bar chart of pairs per rotation bin (real, synthetic)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    edges = np.arange(len(counts_real)) * bin_deg
    fig, ax = plt.subplots(figsize=(9, 3.4), dpi=100)
    ax.bar(edges, counts_real, width=bin_deg * 0.9, align="edge", color="tab:blue", label="real")
    if any(counts_synthetic):
        ax.bar(edges, counts_synthetic, bottom=counts_real, width=bin_deg * 0.9, align="edge",
               color="tab:orange", label="synthetic roll")
    ax.set_xlim(0, 360)
    ax.set_xticks(np.arange(0, 361, 30))
    ax.set_xlabel("relative in-plane rotation [deg]")
    ax.set_ylabel("pairs")
    ax.set_title(title or f"pairs per {bin_deg:g} deg bin", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


def draw_matches(img0: np.ndarray, img1: np.ndarray, kp0: np.ndarray, kp1: np.ndarray,
                 reproj: np.ndarray, path: str | Path, title: str = "",
                 max_width: int = 1800) -> Path:
    """Side-by-side picture: correct matches green, wrong red, no depth not drawn."""
    h = max(img0.shape[0], img1.shape[0])
    canvas = np.zeros((h, img0.shape[1] + img1.shape[1], 3), np.uint8)
    canvas[:img0.shape[0], :img0.shape[1]] = cv2.cvtColor(img0, cv2.COLOR_GRAY2BGR)
    canvas[:img1.shape[0], img0.shape[1]:] = cv2.cvtColor(img1, cv2.COLOR_GRAY2BGR)
    scale = min(1.0, max_width / canvas.shape[1])
    canvas = cv2.resize(canvas, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    off = img0.shape[1]
    for (a, b), e in zip(zip(kp0, kp1), reproj):
        if not np.isfinite(e):
            continue
        color = (0, 200, 0) if e <= CORRECT_PX else (0, 0, 230)
        p0 = tuple(int(round(v * scale)) for v in a)
        p1 = (int(round((b[0] + off) * scale)), int(round(b[1] * scale)))
        cv2.line(canvas, p0, p1, color, 1, cv2.LINE_AA)
    if title:
        cv2.putText(canvas, title, (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), canvas, [cv2.IMWRITE_JPEG_QUALITY, 85])
    return path


def plot_curves(results: Mapping[str, Mapping[str, Any]], path: str | Path) -> Path:
    """Accuracy vs threshold (rotation, translation, both) per method; and mAA per bin."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(18, 3.8))
    panels = (("rot", "thresholds_deg", "rotation error threshold [deg]"),
              ("trans", "thresholds_m", "translation error threshold [m]"),
              ("both", "thresholds_deg", "rotation [deg] and translation [m] threshold"))
    for ax, (key, tkey, xlabel) in zip(axes, panels):
        for m, e in results.items():
            ax.plot(e[tkey], e["curves"][key], marker="o", ms=3,
                    label=f"{m} (mAA {e['maa_' + key]:.3f})")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("accuracy")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    ax = axes[3]
    for m, e in results.items():
        labels = sorted(e["per_bin"], key=float)
        ax.plot([float(b) for b in labels], [e["per_bin"][b]["maa_both"] for b in labels],
                marker="o", ms=3, label=m)
    ax.set_xlabel("rotation bin [deg]")
    ax.set_ylabel("mAA (both)")
    ax.set_xlim(0, 360)
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
