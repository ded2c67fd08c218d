"""The coarse layer's consensus start (solvers.consensus_pose, CandidateSolve._consensus_start)
and its keeping by the robust solve (solvers.more_agreed)."""
import numpy as np
import pytest
import torch
from torch import nn

from hregnet_core.kabsch import weighted_kabsch
from hregnet_core.metrics import rte_rre
from hregnet_core.network import Correspondences, HRegNet, transform_points
from hregnet_core.registrar import to_matrix
from hregnet_core.solvers import (
    SHIPPED,
    CandidateSolve,
    agreement,
    candidate_pose,
    consensus_pose,
    more_agreed,
)
from hregnet_core.transforms import yaw_matrix

KEYPOINTS, CANDIDATES, TOP_ATTENTION = 256, 8, 0.6
# shares of the keypoints: true match among the candidates, a confident wrong pose's, neither
TRUE_SHARE, WRONG_SHARE, WRONG_WEIGHT = 0.4, 0.25, 4.0


def yaw_pose(deg: float, shift) -> tuple[torch.Tensor, torch.Tensor]:
    """A turn about z and a shift as the batched ``(R [1, 3, 3], t [1, 3])``."""
    rot = torch.as_tensor(yaw_matrix(deg)[:3, :3], dtype=torch.float32).unsqueeze(0)
    return rot, torch.tensor([shift], dtype=torch.float32)


WRONG_POSE = (5.0, [2.0, 0.0, 0.0])  # the turn missed


def sharp_turn_candidates(seed: int = 0, wrong=WRONG_POSE):
    """Coarse candidates as at a sharp turn: 40 % of the keypoints have their true match (a
    35 deg turn, 6 m on) in one of their 8 candidate slots, 0.1 m off; 25 % instead a match
    under a wrong pose (``wrong``: deg, shift), 0.5 m off, and four times the
    confidence; the rest only random candidates. Each keypoint gives its match (or a random
    candidate) 60 % of its attention. Returns keypoints [1, N, 3], weights [1, N], attention
    [1, N, k], candidates [1, N, k, 3], the true pose and how many keypoints have their
    true match."""
    rng = np.random.default_rng(seed)
    box = ([-40.0, -40.0, -2.0], [40.0, 40.0, 3.0])
    src = rng.uniform(*box, (KEYPOINTS, 3))
    cand = rng.uniform(*box, (KEYPOINTS, CANDIDATES, 3))
    group = rng.choice(3, KEYPOINTS, p=[TRUE_SHARE, WRONG_SHARE, 1 - TRUE_SHARE - WRONG_SHARE])
    slots = rng.integers(0, CANDIDATES, KEYPOINTS)
    for kind, (deg, shift, noise_m) in enumerate(((35.0, [6.0, 1.0, 0.0], 0.1),
                                                  (*wrong, 0.5))):
        rot, trans = yaw_pose(deg, shift)
        mine = group == kind
        moved = src[mine] @ rot[0].numpy().T + trans[0].numpy()
        cand[mine, slots[mine]] = moved + rng.normal(0, noise_m, moved.shape)
    weights = np.where(group == 1, WRONG_WEIGHT, 1.0)
    attention = np.full((KEYPOINTS, CANDIDATES), (1 - TOP_ATTENTION) / (CANDIDATES - 1))
    attention[np.arange(KEYPOINTS), slots] = TOP_ATTENTION
    as_tensor = lambda x: torch.as_tensor(x, dtype=torch.float32).unsqueeze(0)  # noqa: E731
    truth = yaw_pose(35.0, [6.0, 1.0, 0.0])
    return (*map(as_tensor, (src, weights, attention, cand)), truth, int((group == 0).sum()))


def pose_error(rot, trans, truth) -> tuple[float, float]:
    return rte_rre(to_matrix(rot, trans), to_matrix(*truth))


def test_agreement_counts_the_keypoints_a_pose_puts_near_one_of_their_candidates():
    src = torch.tensor([[[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 0.0]]])
    cand = torch.zeros(1, 3, 2, 3)
    cand[0, 0, 1] = torch.tensor([1.0, 0.0, 0.0])    # 1 m off at the identity: agrees
    cand[0, 1, 0] = torch.tensor([10.0, 2.0, 0.0])   # 2 m off: does not
    cand[0, 2, 1] = torch.tensor([0.0, 10.0, 0.5])   # 0.5 m off: agrees
    identity, still = torch.eye(3).expand(1, 1, 3, 3), torch.zeros(1, 1, 3)
    assert agreement(identity, still, src, cand, SHIPPED.consensus_m).tolist() == [[2]]
    # moved 2 m along y: only the second keypoint lands on its candidate
    assert agreement(identity, torch.tensor([[[0.0, 2.0, 0.0]]]), src, cand,
                     SHIPPED.consensus_m).tolist() == [[1]]


def test_the_consensus_finds_the_pose_that_a_confident_wrong_minority_hides():
    src, weights, attention, cand, truth, true_count = sharp_turn_candidates()
    virtual = (attention.unsqueeze(-1) * cand).sum(dim=2)
    svd = weighted_kabsch(src, virtual, weights)
    assert pose_error(*svd, truth)[0] > 2.0  # the paper's solve follows the weights
    rot, trans, agreed = consensus_pose(src, weights, attention, cand, 2000)
    rte, rre = pose_error(rot, trans, truth)
    assert rte < 0.5 and rre < 1.0
    # about the keypoints with their true match, and far more than the SVD's pose
    assert abs(int(agreed) - true_count) <= 0.1 * true_count
    assert int(agreed) > 3 * int(agreement(svd[0].unsqueeze(1), svd[1].unsqueeze(1), src,
                                           cand, SHIPPED.consensus_m))


def test_the_consensus_is_seeded_so_a_pair_registers_the_same_every_time():
    src, weights, attention, cand, _, _ = sharp_turn_candidates(seed=3)
    first = consensus_pose(src, weights, attention, cand, 200)
    torch.manual_seed(123)  # the global generator does not enter
    again = consensus_pose(src, weights, attention, cand, 200)
    for a, b in zip(first, again):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


class CannedCoarse(nn.Module):
    """A coarse matcher that returns the given candidates."""

    def __init__(self, src, weights, attention, cand):
        super().__init__()
        self.out = (src, weights, attention, cand)

    def forward(self, *args, with_candidates=False, **kwargs):
        src, weights, attention, cand = self.out
        virtual = (attention.unsqueeze(-1) * cand).sum(dim=2)
        return Correspondences(virtual, weights, attention, cand, None)


def coarse_pose(model: HRegNet, monkeypatch, candidates, clean: bool = False):
    """The coarse layer's pose of ``model.match`` on canned candidates (the fine layers
    skipped); ``clean``: every keypoint's first candidate its true match, confident."""
    src, weights, attention, cand, truth, _ = candidates
    if clean:
        cand = cand.clone()
        cand[:, :, 0] = transform_points(src, *truth)
        attention = torch.zeros_like(attention)
        attention[..., 0] = 1.0
    model.coarse_corres = CannedCoarse(src, weights, attention, cand)
    monkeypatch.setattr(model, "fine_layers", lambda s, d, rot, trans, layers, out: (rot, trans))
    out = model.match({"xyz_3": src, "desc_3": None, "sigmas_3": None},
                      {"xyz_3": None, "desc_3": None, "sigmas_3": None})
    return pose_error(out["rotation_3"], out["translation_3"], truth)


def consensus_started() -> HRegNet:
    """A network whose coarse robust solve (6 m) starts from the consensus of 2000 fits."""
    return HRegNet(solve=CandidateSolve(coarse_robust_m=6.0, coarse_hypotheses=2000))


def test_the_coarse_robust_solve_starts_from_the_consensus_where_more_keypoints_agree(
        monkeypatch):
    candidates = sharp_turn_candidates(seed=1)
    plain = HRegNet(solve=CandidateSolve(coarse_robust_m=6.0))
    with torch.no_grad():
        assert coarse_pose(plain, monkeypatch, candidates)[0] > 2.0
        rte, rre = coarse_pose(consensus_started(), monkeypatch, candidates)
        # a coarse layer's accuracy (the robust solve at 6 m still feels the wrong matches)
        assert rte < 1.0 and rre < 2.0
        # the paper's solve has no robust stage to start: the consensus does not enter
        assert coarse_pose(HRegNet(solve=CandidateSolve(coarse_hypotheses=2000)), monkeypatch,
                           candidates)[0] > 2.0
        # where the weighted SVD is right already, it stays the start
        rte, rre = coarse_pose(consensus_started(), monkeypatch, candidates, clean=True)
        assert rte < 1e-3 and rre < 1e-3


def test_more_agreed_takes_the_other_pose_only_where_more_keypoints_agree_with_it():
    src = torch.tensor([[[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]]]).expand(3, -1, -1)
    cand = src.unsqueeze(2).clone()  # each keypoint's one candidate: itself
    rot = torch.eye(3).expand(3, 3, 3)
    # per batch item, the pose's and the other's shift and how many keypoints agree:
    # 0 m (2) against 5 m along y (0); 0.1 m (2) against 0 m (2), a tie; 5 m (0) against 0 m (2)
    pose = torch.tensor([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 5.0, 0.0]])
    other = torch.tensor([[0.0, 5.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    _, trans = more_agreed(src, cand, (rot, pose), (rot, other))
    torch.testing.assert_close(trans, torch.stack([pose[0], pose[1], other[2]]), rtol=0, atol=0)


def test_the_coarse_robust_solve_keeps_the_consensus_where_a_near_wrong_pose_pulls_it(
        monkeypatch):
    """A wrong pose 6 deg and 3 m from the true one (the sharp turn's 35 deg and 6 m): its
    confident matches lie within the 6 m robust scale, and the solve from the consensus
    follows them off; the coarse layer keeps the consensus instead."""
    candidates = sharp_turn_candidates(seed=2, wrong=(29.0, [3.0, 0.0, 0.0]))
    src, weights, attention, cand, truth, _ = candidates
    with torch.no_grad():
        start = consensus_pose(src, weights, attention, cand, 2000)[:2]
        rte, rre = pose_error(*start, truth)
        assert rte < 1.0 and rre < 1.5
        drifted = candidate_pose(src, weights, attention, cand, 6.0, start,
                                 SHIPPED.coarse_robust_iterations)
        rte, rre = pose_error(*drifted, truth)
        assert rte > 2.0 and rre > 4.0
        assert coarse_pose(consensus_started(), monkeypatch, candidates) == pytest.approx(
            pose_error(*start, truth), abs=1e-4)


def test_half_the_fits_draw_every_keypoint_as_likely_so_unconfident_true_matches_count():
    """Where the keypoints with their true match are the least confident (a hundredth of
    the others' weight), fits drawn by confidence almost never take three of them; the half
    drawn with every keypoint as likely does."""
    src, weights, attention, cand, truth, _ = sharp_turn_candidates(seed=4)
    true_match = ((cand - transform_points(src, *truth).unsqueeze(2)).norm(dim=-1)
                  < 0.5).any(dim=-1)
    weights = torch.where(true_match, 0.01, weights)
    confident = consensus_pose(src, weights, attention, cand, 1000, even_share=0.0)
    assert pose_error(*confident[:2], truth)[0] > 2.0
    rte, rre = pose_error(*consensus_pose(src, weights, attention, cand, 2000)[:2], truth)
    assert rte < 0.5 and rre < 1.0
