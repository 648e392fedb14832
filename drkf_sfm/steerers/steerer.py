"""A steerer: linear maps on descriptors that stand for quarter turns of the image.

``matrices[k]`` (D, D) is fitted so that ``desc(rot90^k I, rot90^k x) ~ matrices[k] @ desc(I, x)``
(Bökman et al., "Steerers", CVPR 2024, setting A: fitted to a fixed descriptor). Rotations are
counter-clockwise, as ``np.rot90``; ``matrices[0]`` is the identity. A file is a ``.npz``
(``matrices``, float32) beside a ``.json`` card (the features it belongs to, the data, points,
held-out cosines and command that made it). Shipped steerers live in
``drkf_sfm/models/weights/steerers/`` under the name of their features conf.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..atomic import atomic_path, write_json
from ..errors import UserError

STEERERS_DIR = Path(__file__).resolve().parents[1] / "models" / "weights" / "steerers"


@dataclass
class Steerer:
    """``matrices`` (order, D, D) float32, ``features`` the extractor name it was fitted for."""

    matrices: np.ndarray
    features: str
    card: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        m = np.asarray(self.matrices, np.float32)
        if m.ndim != 3 or m.shape[1] != m.shape[2] or len(m) < 2:
            raise ValueError(f"steerer matrices must be (order >= 2, D, D), got {m.shape}")
        self.matrices = m
        self._torch: dict = {}

    @property
    def order(self) -> int:
        """Number of steps in a full turn (4: quarter turns)."""
        return len(self.matrices)

    @property
    def dim(self) -> int:
        return self.matrices.shape[1]

    def steer(self, desc: torch.Tensor, k: int) -> torch.Tensor:
        """``desc`` (N, D) as it would be described in the image turned ``k`` steps
        counter-clockwise; re-normalised (a least-squares fit is not norm-preserving)."""
        k %= self.order
        if k == 0:
            return desc
        key = (k, desc.device, desc.dtype)
        if key not in self._torch:
            self._torch[key] = torch.from_numpy(self.matrices[k].T.copy()).to(desc.device, desc.dtype)
        return torch.nn.functional.normalize(desc @ self._torch[key], dim=1)

    def save(self, path: str | Path) -> Path:
        """Write ``path`` (.npz) and its card (.json beside it)."""
        path = Path(path).with_suffix(".npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, matrices=self.matrices)
        write_json(path.with_suffix(".json"), {"features": self.features, **self.card})
        return path


def load(path: str | Path) -> Steerer:
    """A steerer file (.npz with its .json card beside it)."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"steerer file {path} does not exist")
    try:
        with np.load(path) as z:
            matrices = z["matrices"]
    except (OSError, ValueError, KeyError) as e:
        raise UserError(f"{path} is not a steerer file ({e})") from None
    card_path = path.with_suffix(".json")
    card = json.loads(card_path.read_text()) if card_path.is_file() else {}
    return Steerer(matrices, str(card.pop("features", "")), card)


def shipped() -> list[str]:
    """Names of the steerers shipped in the package (= the features they belong to)."""
    return sorted(p.stem for p in STEERERS_DIR.glob("*.npz"))


def path_of(spec: str) -> Path | None:
    """The file of a shipped name or a path; None for ``auto`` (not resolved yet)."""
    if spec == "auto":
        return None
    if spec.endswith(".npz") or "/" in spec:
        return Path(spec).expanduser()
    return STEERERS_DIR / f"{spec}.npz"


def resolve(spec: str) -> Steerer:
    """A shipped steerer by features name, or a path to a steerer file."""
    path = path_of(spec)
    if path is None:
        raise UserError("steerer 'auto' must be resolved from the features first")
    if spec.endswith(".npz") or "/" in spec:
        return load(path)
    if not path.is_file():
        raise UserError(f"no shipped steerer for features {spec!r} (shipped: "
                        f"{', '.join(shipped()) or 'none'}); fit one with `drkf-sfm fit-steerer`")
    return load(path)
