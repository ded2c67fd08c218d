"""Loading and saving weights: the authors' ``.pth`` files and the project's safetensors.

Official files are plain state_dicts (full model, or the feature extractor alone in
``*_feats.pth``) and are only ever read with ``torch.load(..., weights_only=True)``: a file
that needs arbitrary unpickling is refused, never executed. The project's own checkpoints
are safetensors with string metadata (format version, num_points, voxel size, training
data). Every failure is a ``CheckpointError`` with one line naming the file.
"""
from __future__ import annotations

import json
import pickle
from pathlib import Path

import torch
from torch import nn

from hregnet_core.errors import CheckpointError

FORMAT = "hregnet_core/1"  # written into the metadata of the project's checkpoints
DEFAULT_WEIGHTS = Path(__file__).with_name("weights") / "hregnet_sim.safetensors"
FEATURE_PREFIX = "feature_extraction."


def default_weights_path() -> Path:
    """The shipped default checkpoint, trained by this project (see MODEL_CARD.md)."""
    if not DEFAULT_WEIGHTS.is_file():
        raise CheckpointError(
            f"no default weights are installed ({DEFAULT_WEIGHTS}); pass weights=PATH "
            "(an official HRegNet .pth or a checkpoint from `hregnet train`)")
    return DEFAULT_WEIGHTS


def read_state_dict(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """Read tensors and metadata from ``.safetensors``, ``.pth`` or ``.pt``, executing no code."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such weights file")
    if path.suffix == ".safetensors":
        return _read_safetensors(path)
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else "unsafe pickle"
        raise CheckpointError(f"{path}: refused to load: it holds Python objects, not only "
                              f"tensors ({first[:120]})") from None
    except Exception as exc:  # torch raises many types for non-checkpoint bytes
        raise CheckpointError(f"{path}: not a readable checkpoint (truncated or not a "
                              f"PyTorch file: {type(exc).__name__})") from None
    if isinstance(obj, dict) and isinstance(obj.get("state_dict"), dict):
        obj = obj["state_dict"]
    if not isinstance(obj, dict) or not obj or not all(
            isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in obj.items()):
        raise CheckpointError(f"{path}: not a state_dict of named tensors")
    return obj, {}


def _read_safetensors(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            metadata = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: not a readable safetensors file ({exc})") from None
    return tensors, metadata


def _check_compatible(path: Path, module: nn.Module, state: dict[str, torch.Tensor]) -> None:
    expected = module.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    wrong = [f"{k} {tuple(state[k].shape)} != {tuple(v.shape)}" for k, v in expected.items()
             if k in state and state[k].shape != v.shape]
    problems = []
    for label, names in (("missing", missing), ("unexpected", unexpected), ("wrong shape", wrong)):
        if names:
            more = "..." if len(names) > 3 else ""
            problems.append(f"{len(names)} {label} (" + ", ".join(names[:3]) + more + ")")
    if problems:
        raise CheckpointError(f"{path}: not an HRegNet checkpoint of this architecture: "
                              + "; ".join(problems))


def load_weights(model: nn.Module, path: str | Path,
                 allow_features_only: bool = False) -> dict[str, str]:
    """Load a full-model or feature-only checkpoint into an ``HRegNet``; returns metadata.

    A feature-only file (the authors' ``kitti_feats.pth``, keys without the
    ``feature_extraction.`` prefix) loads into ``model.feature_extraction`` when
    ``allow_features_only`` is set; registration needs the matching heads too.
    """
    path = Path(path)
    state, metadata = read_state_dict(path)
    if any(k.startswith(FEATURE_PREFIX) for k in state):
        target, kind = model, "full"
    elif "detector_1.convs.0.weight" in state:
        if not allow_features_only:
            raise CheckpointError(
                f"{path}: holds only the feature extractor (no matching heads); train heads "
                "on it with `hregnet train --init-features` first")
        target, kind = model.feature_extraction, "features"
    else:
        target, kind = model, "full"
    _check_compatible(path, target, state)
    target.load_state_dict(state, strict=True)
    return {"kind": kind, **metadata}


def save_checkpoint(path: str | Path, model: nn.Module, metadata: dict) -> Path:
    """Write the model's weights as safetensors with JSON-encoded metadata values."""
    return _write_state(path, model.state_dict(), metadata)


def _write_state(path: str | Path, state: dict[str, torch.Tensor], metadata: dict) -> Path:
    """Write ``state`` to ``path`` (through a temporary file) with ``FORMAT`` and ``metadata``,
    its non-string values JSON-encoded."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"format": FORMAT,
            **{k: v if isinstance(v, str) else json.dumps(v) for k, v in metadata.items()}}
    state = {k: v.detach().cpu().contiguous() for k, v in state.items()}
    tmp = path.with_name(path.name + ".tmp")
    save_file(state, str(tmp), metadata=meta)
    tmp.replace(path)
    return path


def blend_checkpoints(start: str | Path, tuned: str | Path, fraction: float,
                      out: str | Path, parts: dict[str, float] | None = None) -> Path:
    """Write ``(1 - fraction) * start + fraction * tuned`` to ``out``, tensor by tensor.

    Weight-space interpolation between a checkpoint and one fine-tuned from it (as in
    Wortsman et al., "Robust fine-tuning of zero-shot models", CVPR 2022): the fine-tuned
    run's gains are kept in part, and so is the start's behaviour on data unlike the
    fine-tuning data. ``parts`` gives some tensors their own fraction, by name prefix (e.g.
    ``{"feature_extraction.detector_": 1.0}``; the longest matching prefix wins). Integer
    tensors (BatchNorm step counters) are ``tuned``'s. The metadata are ``tuned``'s, with
    ``blend`` naming both files (folder and file name), the fraction and any parts.
    """
    parts = dict(parts or {})
    for share in (fraction, *parts.values()):
        if not 0.0 <= share <= 1.0:
            raise CheckpointError(f"blend fraction {share} is outside [0, 1]")
    (a, _), (b, metadata) = read_state_dict(start), read_state_dict(tuned)
    if a.keys() != b.keys() or any(a[k].shape != b[k].shape for k in a):
        raise CheckpointError(f"{tuned}: cannot be blended with {start}: the tensors differ "
                              "in names or shapes")
    unmatched = [p for p in parts if not any(k.startswith(p) for k in b)]
    if unmatched:
        raise CheckpointError(f"no tensor of {tuned} starts with {', '.join(unmatched)}")

    def share_of(name):
        prefixes = [p for p in parts if name.startswith(p)]
        return parts[max(prefixes, key=len)] if prefixes else fraction

    state = {k: torch.lerp(a[k].double(), b[k].double(), share_of(k)).to(b[k].dtype)
             if b[k].is_floating_point() else b[k].clone() for k in b}
    names = [[Path(p).parent.name, Path(p).name] for p in (start, tuned)]  # no machine path
    metadata = {k: v for k, v in metadata.items() if k != "format"}
    blend = {"start": names[0], "tuned": names[1], "fraction": fraction}
    if parts:
        blend["parts"] = parts
    return _write_state(out, state, {**metadata, "blend": blend})
