"""The network reproduces the reference computation stage by stage (shared/fixtures)."""
import numpy as np
import pytest
import torch

from hregnet_core.checkpoint import load_weights
from hregnet_core.kabsch import robust_kabsch, weighted_kabsch
from hregnet_core.network import HRegNet, PaperSolve, transform_points
from hregnet_core.sampling import farthest_point_sample, fps_weights_from_sigmas, group_points
from hregnet_core.solvers import (
    SHIPPED,
    CandidateSolve,
    candidate_pose,
    keypoint_normals,
    plane_pose,
    sweep_pose,
    symmetric_normals,
)
from hregnet_core.sweep import deskew, revolution_fraction

# Teacher-forced detector and descriptor: float32 rounding of a correct implementation stays
# well inside these; a change of the arithmetic (e.g. the 1e-3 added to the sigmas) does not.
DETECTOR_ATOL, DETECTOR_RTOL = 1e-4, 1e-5
# HRegNet.match on the fixture's pyramids: the fixture's rotations and translations to the
# rounding of three chained float32 Kabsch steps (translations of about a metre).
MATCH_ROTATION_ATOL, MATCH_TRANSLATION_ATOL_M = 1e-5, 2e-5


@pytest.fixture(scope="module")
def fixture(shared_dir):
    return dict(np.load(shared_dir / "fixtures" / "parity_kitti.npz"))


@pytest.fixture(scope="module")
def net(fixture_checkpoint):
    return fixture_model(fixture_checkpoint)


def fixture_model(checkpoint, layer1_keypoints: int = 0, **solve) -> HRegNet:
    """An ``HRegNet`` with the fixture's weights, in eval mode; ``solve``: the settings of
    its ``CandidateSolve`` (none: the paper's solve)."""
    model = HRegNet(layer1_keypoints=layer1_keypoints,
                    solve=CandidateSolve(**solve) if solve else PaperSolve())
    load_weights(model, checkpoint)
    return model.eval()


def t(fixture, key):
    return torch.from_numpy(fixture[key]).unsqueeze(0)


def fixture_pyramids(fixture, normals: bool = False):
    """The fixture's source and target pyramids (keypoints, descriptors, sigmas per layer);
    ``normals`` adds both scans' layer-1 normals that the plane solve reads."""
    src, dst = ({f"{key}_{layer}": t(fixture, f"{side}_{key}_{layer}")
                 for key in ("xyz", "desc", "sigmas") for layer in (1, 2, 3)}
                for side in ("src", "dst"))
    if normals:
        for side, scan in (("src", src), ("dst", dst)):
            scan["normals_1"] = keypoint_normals(scan["xyz_1"], t(fixture, f"{side}_points"))
    return src, dst


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_exact_fps_reproduces_fixture_indices(fixture, backend, request):
    if backend == "numba":
        request.getfixturevalue("numba_installed")
    idx = farthest_point_sample(t(fixture, "src_points"), 1024, backend=backend)
    np.testing.assert_array_equal(idx[0].numpy(), fixture["src_l1_fps_idx"])


@pytest.mark.parametrize("backend", ["torch", "numba"])
@pytest.mark.parametrize("side", ["src", "dst"])
def test_weighted_fps_reproduces_fixture_indices(fixture, side, backend, request):
    if backend == "numba":
        request.getfixturevalue("numba_installed")
    for layer, m in ((2, 512), (3, 256)):
        xyz = t(fixture, f"{side}_xyz_{layer - 1}")
        weights = fps_weights_from_sigmas(t(fixture, f"{side}_sigmas_{layer - 1}"))
        np.testing.assert_allclose(weights[0].numpy(), fixture[f"{side}_fps_weights_{layer}"],
                                   rtol=1e-5)
        idx = farthest_point_sample(xyz, m, weights, backend=backend)
        np.testing.assert_array_equal(idx[0].numpy(), fixture[f"{side}_l{layer}_fps_idx"])


def test_feature_pyramid_matches_fixture_end_to_end(fixture, net):
    with torch.no_grad():
        out = net.feature_extraction(t(fixture, "src_points"))
    for layer, min_fraction in ((1, 0.99), (2, 0.95), (3, 0.85)):
        err = np.linalg.norm(out[f"xyz_{layer}"][0].numpy() - fixture[f"src_xyz_{layer}"], axis=1)
        assert (err < 1e-3).mean() >= min_fraction, f"layer {layer}: {(err < 1e-3).mean():.3f}"


def test_detector_and_descriptor_teacher_forced(fixture, net):
    fe = net.feature_extraction
    with torch.no_grad():
        for layer in (1, 2, 3):
            xyz = t(fixture, "src_points") if layer == 1 else t(fixture, f"src_xyz_{layer - 1}")
            feats = None if layer == 1 else t(fixture, f"src_attentive_feature_{layer - 1}")
            weights = None if layer == 1 else t(fixture, f"src_fps_weights_{layer}")
            det = getattr(fe, f"detector_{layer}")(xyz, feats, weights)
            desc = getattr(fe, f"desc_extractor_{layer}")(det["grouped"], det["mlp_out"],
                                                          det["attention"])
            np.testing.assert_array_equal(det["fps_idx"][0].numpy(),
                                          fixture[f"src_l{layer}_fps_idx"])
            for got, key in ((det["xyz"], "xyz"), (det["sigmas"], "sigmas"),
                             (det["attentive_feature"], "attentive_feature")):
                np.testing.assert_allclose(got[0].numpy(), fixture[f"src_{key}_{layer}"],
                                           atol=DETECTOR_ATOL, rtol=DETECTOR_RTOL, err_msg=key)
            # A descriptor pools over a keypoint's neighbours: a near-tie among them, flipped
            # by rounding, changes that one keypoint's descriptor. Count keypoints, not values.
            close = np.isclose(desc[0].numpy(), fixture[f"src_desc_{layer}"],
                               atol=DETECTOR_ATOL, rtol=DETECTOR_RTOL).all(axis=0)
            assert close.mean() >= 0.995, f"layer {layer}: {close.mean():.4f} of the keypoints"


def test_coarse_matcher_teacher_forced(fixture, net):
    with torch.no_grad():
        corres, weights, *_ = net.coarse_corres(*(t(fixture, k) for k in (
            "src_xyz_3", "src_desc_3", "dst_xyz_3", "dst_desc_3", "src_sigmas_3", "dst_sigmas_3")))
    np.testing.assert_allclose(corres[0].numpy(), fixture["coarse_corres_xyz_3"], atol=5e-4)
    np.testing.assert_allclose(weights[0].numpy(), fixture["coarse_weights_3"], atol=2e-5)


@pytest.mark.parametrize("layer", [2, 1])
def test_fine_matchers_teacher_forced(fixture, net, layer):
    matcher = getattr(net, f"fine_corres_{layer}")
    with torch.no_grad():
        corres, weights, *_ = matcher(t(fixture, f"fine_src_xyz_{layer}_transformed"), *(
            t(fixture, f"{k}_{layer}")
            for k in ("src_desc", "dst_xyz", "dst_desc", "src_sigmas", "dst_sigmas")))
    np.testing.assert_allclose(corres[0].numpy(), fixture[f"fine_corres_xyz_{layer}"], atol=5e-4)
    np.testing.assert_allclose(weights[0].numpy(), fixture[f"fine_weights_{layer}"], atol=2e-5)


def test_kabsch_reproduces_the_coarse_stage(fixture):
    rot, trans = weighted_kabsch(*(t(fixture, k) for k in (
        "src_xyz_3", "coarse_corres_xyz_3", "coarse_weights_3")))
    np.testing.assert_allclose(rot[0].numpy(), fixture["rotation_3"], atol=1e-5)
    np.testing.assert_allclose(trans[0].numpy(), fixture["translation_3"], atol=1e-5)


def test_match_chains_coarse_and_fine_stages_as_the_reference_does(fixture, net):
    def pyramid(side):
        return {f"{key}_{layer}": t(fixture, f"{side}_{key}_{layer}")
                for key in ("xyz", "desc", "sigmas") for layer in (1, 2, 3)}

    with torch.no_grad():
        out = net.match(pyramid("src"), pyramid("dst"))
    for layer in (3, 2, 1):
        np.testing.assert_allclose(out[f"rotation_{layer}"][0].numpy(),
                                   fixture[f"rotation_{layer}"], atol=MATCH_ROTATION_ATOL)
        np.testing.assert_allclose(out[f"translation_{layer}"][0].numpy(),
                                   fixture[f"translation_{layer}"], atol=MATCH_TRANSLATION_ATOL_M)


def test_the_network_solves_as_the_paper_unless_given_another_solve(fixture, fixture_checkpoint,
                                                                    net):
    """``HRegNet()`` solves each layer's pose as the paper does (``PaperSolve``), and a
    ``CandidateSolve`` with every solve off gives the paper's outputs to the bit."""
    assert net.solve == PaperSolve()
    off = fixture_model(fixture_checkpoint, coarse_robust_m=0.0)
    src, dst = fixture_pyramids(fixture)
    with torch.no_grad():
        paper, candidate = net.match(src, dst), off.match(src, dst)
    assert list(paper) == list(candidate)
    for key, value in paper.items():
        assert torch.equal(value, candidate[key]), key


def test_a_robust_coarse_layer_solves_again_from_the_candidates_and_the_fine_layers_follow(
        fixture, fixture_checkpoint):
    """``coarse_robust_m`` changes only the coarse layer's solver: from the paper's pose, it
    solves every keypoint's candidates, weighted by confidence times attention, robustly;
    layers 2 and 1 run from that pose."""
    robust = fixture_model(fixture_checkpoint, coarse_robust_m=6.0)
    src, dst = fixture_pyramids(fixture)
    with torch.no_grad():
        out = robust.match(src, dst)
        corres, weights, attention, cand, _ = robust.coarse_corres(
            src["xyz_3"], src["desc_3"], dst["xyz_3"], dst["desc_3"], src["sigmas_3"],
            dst["sigmas_3"])
        # the virtual points are the attention's blend of the candidates: the paper's input
        torch.testing.assert_close((attention.unsqueeze(-1) * cand).sum(dim=2), corres)
        points = src["xyz_3"].unsqueeze(2).expand_as(cand).flatten(1, 2)
        by_hand = robust_kabsch(points, cand.flatten(1, 2),
                                (weights.unsqueeze(-1) * attention).flatten(1), 6.0,
                                SHIPPED.coarse_robust_iterations,
                                weighted_kabsch(src["xyz_3"], corres, weights))
        fine = robust.fine_layers(src, dst, out["rotation_3"], out["translation_3"])
    np.testing.assert_allclose(out["rotation_3"][0].numpy(), by_hand[0][0].numpy(), atol=1e-5)
    np.testing.assert_allclose(out["translation_3"][0].numpy(), by_hand[1][0].numpy(),
                               atol=1e-4)
    # on this pair the robust solve moves the coarse pose by more than half a metre
    assert np.linalg.norm(out["translation_3"][0].numpy() - fixture["translation_3"]) > 0.5
    np.testing.assert_array_equal(out["translation_1"].numpy(), fine[1].numpy())


def test_robust_fine_layers_solve_each_layer_again_from_its_spatial_candidates(
        fixture, fixture_checkpoint):
    """``fine_robust_m`` leaves the coarse layer the paper's and re-solves layer 2 (and 1)
    from the fine matcher's candidates, from the paper's pose of that layer."""
    robust = fixture_model(fixture_checkpoint, fine_robust_m=2.0)
    src, dst = fixture_pyramids(fixture)
    with torch.no_grad():
        out = robust.match(src, dst)
        rot3, trans3 = out["rotation_3"], out["translation_3"]
        moved = transform_points(src["xyz_2"], rot3, trans3)
        corres, weights, attention, cand, _ = robust.fine_corres_2(
            moved, src["desc_2"], dst["xyz_2"], dst["desc_2"], src["sigmas_2"],
            dst["sigmas_2"])
        d_rot, d_trans = candidate_pose(moved, weights, attention, cand, 2.0,
                                        weighted_kabsch(moved, corres, weights),
                                        SHIPPED.fine_robust_iterations)
    np.testing.assert_allclose(trans3[0].numpy(), fixture["translation_3"],
                               atol=MATCH_TRANSLATION_ATOL_M)
    by_hand = (d_rot @ trans3.unsqueeze(-1)).squeeze(-1) + d_trans
    np.testing.assert_allclose(out["translation_2"].numpy(), by_hand.numpy(), atol=1e-5)
    np.testing.assert_allclose(out["rotation_2"].numpy(), (d_rot @ rot3).numpy(), atol=1e-5)
    # the fixture's heads are random: its virtual points are poor, and the solve moves far
    assert np.abs(out["translation_2"][0].numpy() - fixture["translation_2"]).max() > 0.1


def test_layer_one_is_solved_point_to_plane_from_its_candidates_and_both_scans_normals(
        fixture, fixture_checkpoint, net):
    """``plane_m`` leaves layers 3 and 2 the paper's and solves layer 1 point-to-plane,
    its matcher run once per ``SHIPPED.plane_pass_scales`` from layer 2's pose, each plane's normal
    from both scans; without either scan's normals it says what is missing."""
    plane = fixture_model(fixture_checkpoint, plane_m=0.3)
    src, dst = fixture_pyramids(fixture, normals=True)
    with torch.no_grad():
        out, paper = plane.match(src, dst), net.match(src, dst)
        rot, trans = out["rotation_2"], out["translation_2"]
        for factor in SHIPPED.plane_pass_scales:
            moved = transform_points(src["xyz_1"], rot, trans)
            _, weights, attention, cand, cand_idx = plane.fine_corres_1(
                moved, src["desc_1"], dst["xyz_1"], dst["desc_1"], src["sigmas_1"],
                dst["sigmas_1"])
            normals = symmetric_normals(group_points(dst["normals_1"], cand_idx),
                                        src["normals_1"], rot)
            d_rot, d_trans = plane_pose(moved, weights, attention, cand, normals, 0.3 * factor)
            rot = d_rot @ rot
            trans = (d_rot @ trans.unsqueeze(-1)).squeeze(-1) + d_trans
        for scan in (src, dst):  # each scan's normals are needed
            saved = scan.pop("normals_1")
            with pytest.raises(KeyError, match="normals_1"):
                plane.match(src, dst)
            scan["normals_1"] = saved
    np.testing.assert_array_equal(out["translation_2"].numpy(), paper["translation_2"].numpy())
    np.testing.assert_allclose(out["translation_1"].numpy(), trans.numpy(), atol=1e-5)
    np.testing.assert_allclose(out["rotation_1"].numpy(), rot.numpy(), atol=1e-5)
    assert np.abs(out["translation_1"].numpy() - paper["translation_1"].numpy()).max() > 0.01


def test_the_revolution_solve_solves_layer_one_with_each_scans_revolution_motion(
        fixture, fixture_checkpoint):
    """``solve_revolution`` (with ``plane_m``) leaves layers 3 and 2 alone; each layer-1 pass
    matches the keypoints deskewed by the motions that the pass before found, then solves the
    pose and both motions together (``sweep_pose``, from no motion)."""
    rigid, swept = (fixture_model(fixture_checkpoint, plane_m=0.3, solve_revolution=revolution)
                    for revolution in (False, True))
    src, dst = fixture_pyramids(fixture, normals=True)
    with torch.no_grad():
        out, before = swept.match(src, dst), rigid.match(src, dst)
        rot, trans = out["rotation_2"], out["translation_2"]
        fractions = [revolution_fraction(scan["xyz_1"]) for scan in (src, dst)]
        twists = [torch.zeros(1, 6), torch.zeros(1, 6)]
        for factor in SHIPPED.plane_pass_scales:
            src_xyz, dst_xyz = (deskew(scan["xyz_1"], f, w)
                                for scan, f, w in zip((src, dst), fractions, twists))
            _, weights, attention, _, cand_idx = swept.fine_corres_1(
                transform_points(src_xyz, rot, trans), src["desc_1"], dst_xyz, dst["desc_1"],
                src["sigmas_1"], dst["sigmas_1"])
            rot, trans, *twists = sweep_pose(
                src["xyz_1"], fractions[0], weights, attention,
                group_points(dst["xyz_1"], cand_idx),
                group_points(fractions[1].unsqueeze(-1), cand_idx).squeeze(-1),
                symmetric_normals(group_points(dst["normals_1"], cand_idx), src["normals_1"],
                                  rot), (rot, trans, *twists), 0.3 * factor)
    np.testing.assert_array_equal(out["translation_2"].numpy(), before["translation_2"].numpy())
    np.testing.assert_allclose(out["translation_1"].numpy(), trans.numpy(), atol=1e-5)
    np.testing.assert_allclose(out["rotation_1"].numpy(), rot.numpy(), atol=1e-5)
    for found, by_hand in zip(out["sweeps_1"], twists):
        np.testing.assert_allclose(found.numpy(), by_hand.numpy(), atol=1e-5)
    assert np.abs(out["translation_1"].numpy() - before["translation_1"].numpy()).max() > 1e-3


def test_more_layer_one_keypoints_continue_the_papers_and_leave_layers_two_and_three(
        fixture, fixture_checkpoint, net):
    """``layer1_keypoints`` samples on past the paper's 1024 layer-1 keypoints: the first
    1024 and their descriptors are the paper's, the others new points, and layers 2 and 3,
    which read the first 1024 only, are the paper's to the bit."""
    dense = fixture_model(fixture_checkpoint, layer1_keypoints=2048)
    points = t(fixture, "src_points")
    with torch.no_grad():
        paper, more = net.feature_extraction(points), dense.feature_extraction(points)
    assert more["xyz_1"].shape == (1, 2048, 3) and more["desc_1"].shape == (1, 64, 2048)
    assert torch.equal(more["fps_idx_1"][:, :1024], paper["fps_idx_1"])
    assert len(set(more["fps_idx_1"][0].tolist())) == 2048
    assert torch.equal(more["xyz_1"][:, :1024], paper["xyz_1"])
    assert torch.equal(more["desc_1"][..., :1024], paper["desc_1"])
    for layer in (2, 3):
        for key in ("xyz", "desc", "sigmas"):
            assert torch.equal(more[f"{key}_{layer}"], paper[f"{key}_{layer}"])


def test_a_planes_normal_is_the_mean_of_both_scans_normals():
    """``symmetric_normals``: the unit mean of the target's normal and the source's turned
    by the pose, whichever way each eigenvector points."""
    up = torch.tensor([0.0, 0.0, 1.0])
    tilted = torch.tensor([np.sin(0.2), 0.0, np.cos(0.2)], dtype=torch.float32)
    cand = torch.stack([up, up, -up, up]).reshape(1, 4, 1, 3)
    src = torch.stack([up, -up, tilted, tilted]).reshape(1, 4, 3)
    got = symmetric_normals(cand, src, torch.eye(3)[None])[0, :, 0]
    half = torch.tensor([np.sin(0.1), 0.0, np.cos(0.1)], dtype=torch.float32)
    expected = torch.stack([up, up, -half, half])
    np.testing.assert_allclose(got.numpy(), expected.numpy(), atol=1e-6)
    # the source's normal is turned by the pose first: a pose that turns it onto the
    # target's leaves the target's
    turn = torch.tensor([[np.cos(0.2), 0.0, -np.sin(0.2)], [0.0, 1.0, 0.0],
                         [np.sin(0.2), 0.0, np.cos(0.2)]], dtype=torch.float32)
    np.testing.assert_allclose((turn @ tilted).numpy(), up.numpy(), atol=1e-6)
    got = symmetric_normals(up.reshape(1, 1, 1, 3), tilted.reshape(1, 1, 3), turn[None])
    np.testing.assert_allclose(got[0, 0, 0].numpy(), up.numpy(), atol=1e-6)


def test_extract_adds_the_layer_one_normals_only_for_the_plane_solve(fixture,
                                                                      fixture_checkpoint):
    points = t(fixture, "dst_points")
    with torch.no_grad():
        for plane_m in (0.0, 0.3):
            pyramid = fixture_model(fixture_checkpoint, plane_m=plane_m).extract(points)
            assert ("normals_1" in pyramid) == (plane_m > 0)
    normals = pyramid["normals_1"]
    assert normals.shape == pyramid["xyz_1"].shape
    np.testing.assert_allclose(normals.norm(dim=-1).numpy(), 1.0, atol=1e-5)
    # each is the direction of least spread of the keypoint's nearest input points
    expected = keypoint_normals(pyramid["xyz_1"], points)
    assert torch.equal(normals, expected)


def test_official_feature_weights_load_strict(official_feats):
    model = HRegNet()
    meta = load_weights(model, official_feats, allow_features_only=True)
    assert meta["kind"] == "features"
    reference = torch.load(official_feats, map_location="cpu", weights_only=True)
    got = model.feature_extraction.state_dict()
    assert set(got) == set(reference)
    assert all(torch.equal(got[k], reference[k].cpu()) for k in reference)


def test_full_model_has_the_official_tensor_count():
    model = HRegNet()
    state = model.state_dict()
    assert len(state) == 312
    assert sum(v.numel() for v in state.values()) == 2_485_110


def test_folded_batchnorm_computes_the_same_pyramid(fixture, fixture_checkpoint):
    from hregnet_core.network import fold_batchnorm

    reference, folded = HRegNet(), HRegNet()
    load_weights(reference, fixture_checkpoint)
    load_weights(folded, fixture_checkpoint)
    fold_batchnorm(folded.eval())
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in folded.modules())
    with torch.no_grad():
        a = reference.eval().feature_extraction(t(fixture, "src_points"))
        b = folded.feature_extraction(t(fixture, "src_points"))
        inputs = (t(fixture, "fine_src_xyz_1_transformed"), a["desc_1"], a["xyz_1"], a["desc_1"],
                  a["sigmas_1"], a["sigmas_1"])
        corres_a, w_a, *_ = reference.fine_corres_1(*inputs)
        corres_b, w_b, *_ = folded.fine_corres_1(*inputs)
    err = np.linalg.norm(a["xyz_1"][0].numpy() - b["xyz_1"][0].numpy(), axis=1)
    assert (err < 1e-3).mean() > 0.99
    assert np.abs(corres_a.numpy() - corres_b.numpy()).max() < 5e-4
    assert np.abs(w_a.numpy() - w_b.numpy()).max() < 2e-5


def test_fused_inference_mlp_is_the_training_mlp():
    # CPU inference runs conv + ReLU as one oneDNN call; it must compute what the
    # differentiable path does.
    from hregnet_core.network import conv2d_stack, fold_batchnorm, pointwise

    torch.manual_seed(0)
    stack = conv2d_stack([6, 32, 64]).eval()
    for bn in stack[1::3]:
        bn.running_mean.uniform_(-1, 1), bn.running_var.uniform_(0.5, 2)
    fold_batchnorm(stack)
    x = torch.randn(1, 300, 16, 6)
    trained = pointwise(stack, x)  # grad mode: F.linear + ReLU
    with torch.inference_mode():
        fused = pointwise(stack, x)
    assert torch.allclose(fused, trained, atol=1e-5)


def test_bf16_inference_without_onednn_bf16_kernels_runs_unfused(monkeypatch):
    # On a CPU without AVX-512 oneDNN has no bf16 kernel: the fused call fails there, so bf16
    # inference must take F.linear + ReLU, which computes in bf16 everywhere.
    import hregnet_core.network as network

    torch.manual_seed(0)
    stack = network.conv2d_stack([6, 32, 64]).eval()
    network.fold_batchnorm(stack)
    x = torch.randn(1, 300, 16, 6)
    with torch.inference_mode():
        reference = network.pointwise(stack, x, dtype=torch.bfloat16)

    def no_bf16_kernel(x, *args):
        if x.dtype == torch.bfloat16:
            raise RuntimeError("could not create a primitive descriptor")
        return real(x, *args)

    real = network._LINEAR_RELU or (
        lambda x, w, b, *rest: torch.relu(torch.nn.functional.linear(x, w, b)))
    monkeypatch.setattr(network, "_LINEAR_RELU", no_bf16_kernel)
    monkeypatch.setattr(network, "_ONEDNN_BF16", False)
    with torch.inference_mode():
        out = network.pointwise(stack, x, dtype=torch.bfloat16)
        exact = network.pointwise(stack, x)  # float32 still takes the fused call
    assert out.dtype == torch.float32 and torch.allclose(out, reference, atol=1e-2, rtol=1e-2)
    assert torch.allclose(out, exact, atol=0.1, rtol=0.05)
