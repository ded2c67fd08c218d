"""The paper's pair protocol, below the commands and the training that both run it: which
pairs ``(i, i + gap)`` of a KITTI-format sequence, and each pair's registration errors
against the ground truth ``inv(P_{i+gap}) P_i``, every scan's features extracted once."""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np


def sequence_names(root, names: list[str]) -> list[str]:
    """``names``, or with ``['all']`` every sequence of ``root`` that has a poses file."""
    from pathlib import Path

    if names != ["all"]:
        return names
    found = sorted(p.name for p in (Path(root) / "sequences").glob("*")
                   if (Path(root) / "poses" / f"{p.name}.txt").is_file())
    if not found:
        from hregnet_core.errors import DataError

        raise DataError(f"{root}: no sequence with a poses file under sequences/ and poses/")
    return found


def sequence_pairs(sequence, gaps: list[int], limit: int | None):
    """``[(i, j, T_rel, gap, speed_m_s, turn_deg)]``: the pairs of every gap (at most
    ``limit`` each); ``turn_deg`` is the angle of ``T_rel``'s rotation."""
    import numpy as np

    from hregnet_core.kitti import gap_pairs
    from hregnet_core.metrics import rotation_angle_deg

    poses, times = sequence.poses_lidar, sequence.times_or_nominal()
    pairs = []
    for gap in gaps:
        for i, j, t_rel in gap_pairs(poses, gap)[:limit]:
            span_s = max(float(times[j] - times[i]), 1e-6)
            pairs.append((i, j, t_rel, gap, float(np.linalg.norm(t_rel[:3, 3])) / span_s,
                          float(rotation_angle_deg(t_rel[:3, :3]))))
    return pairs


@dataclass
class SequenceErrors:
    """One sequence's pairs: RTE (m) and RRE (deg) of the final pose and of the coarse
    layer's (layer 3), ``[P]`` each, the extraction / matching times (ms), and how many
    pairs the network ran on moved sources for (``retried``) and kept one's pose for."""

    rte: np.ndarray
    rre: np.ndarray
    coarse_rte: np.ndarray
    coarse_rre: np.ndarray
    extract_ms: list[float]
    match_ms: list[float]
    retried: int = 0
    kept_moved: int = 0


def register_sequence(registrar, sequence, pairs, progress) -> SequenceErrors:
    """The errors and times of one sequence's pairs (``SequenceErrors``); a scan's features
    are kept from its first use to its last."""
    import numpy as np

    from hregnet_core.errors import DataError
    from hregnet_core.metrics import rte_rre

    last_use = {}
    for k, (i, j, *_) in enumerate(pairs):
        last_use[i] = last_use[j] = k
    features, errors, coarse, extract_ms, match_ms = {}, [], [], [], []
    retried = kept_moved = 0

    def extract(index):
        if index not in features:
            try:
                features[index] = registrar.extract(sequence.scan(index))
            except ValueError as exc:
                raise DataError(f"{sequence.scan_paths[index]}: {exc}") from None
            extract_ms.append(features[index].extract_ms)
        return features[index]

    for k, (i, j, t_gt, *_) in enumerate(progress(pairs, desc=f"sequence {sequence.name}",
                                                  unit="pair")):
        result = registrar.register(extract(i), extract(j))
        match_ms.append(result.timings_ms["match_ms"] + result.timings_ms.get("retry_ms", 0.0))
        retried += result.retries > 0
        kept_moved += bool(result.source_move)
        errors.append([float(e) for e in rte_rre(result.transform, t_gt)])
        coarse.append([float(e) for e in rte_rre(result.layers[0], t_gt)])
        for frame in (i, j):
            if last_use[frame] == k:
                features.pop(frame, None)
    errors, coarse = np.array(errors).reshape(-1, 2), np.array(coarse).reshape(-1, 2)
    return SequenceErrors(errors[:, 0], errors[:, 1], coarse[:, 0], coarse[:, 1], extract_ms,
                          match_ms, retried, kept_moved)
