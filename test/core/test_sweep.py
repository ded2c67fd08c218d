"""Motion during a revolution: the convention, deskewing, and its solve with the pose."""
import math

import numpy as np
import torch

from hregnet_core.kabsch import plane_kabsch, sweep_plane_kabsch
from hregnet_core.simulator.scanner import _seen_from_moved_sensor
from hregnet_core.sweep import deskew, revolution_fraction


def _twist(turn_deg, forward_m, yaw_axis=(0.0, 0.0, 1.0)):
    axis = torch.tensor(yaw_axis, dtype=torch.float64)
    return torch.cat([math.radians(turn_deg) * axis / axis.norm(),
                      torch.tensor([forward_m, 0.1 * forward_m, 0.0], dtype=torch.float64)])


def _matrix(twist):
    from scipy.spatial.transform import Rotation

    mat = np.eye(4)
    mat[:3, :3] = Rotation.from_rotvec(twist[:3].numpy()).as_matrix()
    mat[:3, 3] = twist[3:].numpy()
    return mat


def _recorded(points, twist):
    """``points [N, 3]`` (float64) as a sensor moving by ``twist`` over its revolution
    records them: the simulator's own distortion, each fired at its true azimuth."""
    fraction = revolution_fraction(points).numpy()
    seen = _seen_from_moved_sensor(points.numpy().astype(np.float32), fraction, _matrix(twist))
    return torch.from_numpy(seen.astype(np.float64))


def test_a_revolution_runs_from_behind_through_the_left_to_ahead_and_on():
    xyz = torch.tensor([[-10.0, 1e-9, 0], [0, 10.0, 0], [10.0, 0, 0], [0, -10.0, 0],
                        [-10.0, -1e-9, 0]])
    assert torch.allclose(revolution_fraction(xyz),
                          torch.tensor([-0.5, -0.25, 0.0, 0.25, 0.5]), atol=1e-6)


def test_deskew_undoes_the_simulators_motion_distortion():
    gen = torch.Generator().manual_seed(31)
    points = (torch.rand(2000, 3, generator=gen, dtype=torch.float64) - 0.5) * torch.tensor(
        [80.0, 80.0, 6.0])
    twist = _twist(4.0, 1.5)  # 15 m/s turning at 40 deg/s, recorded at 10 Hz
    seen = _recorded(points, twist)
    assert (seen - points).norm(dim=-1).max() > 1.0  # the distortion is large
    fraction = revolution_fraction(points)
    restored = deskew(seen[None], fraction[None], twist[None])[0]
    assert (restored - points).norm(dim=-1).max() < 1e-4
    # no motion: the points stay where they are
    still = deskew(seen[None], fraction[None], torch.zeros(1, 6, dtype=torch.float64))[0]
    assert torch.equal(still, seen)


def _street(gen, count=400):
    """Points on the ground, both house fronts and two cross walls around the sensor, with
    normals: planes at every azimuth, ``[N, 3]`` each."""
    u = torch.rand(count, 2, generator=gen, dtype=torch.float64) * 60 - 30
    h = torch.rand(count, generator=gen, dtype=torch.float64) * 6 - 1.7
    ground = torch.stack([u[:, 0], u[:, 1] / 5, torch.full_like(h, -1.7)], 1)
    walls = [torch.stack([u[:, 0], torch.full_like(h, y), h], 1) for y in (7.0, -8.0)]
    cross = [torch.stack([torch.full_like(h, x), u[:, 1] / 4, h], 1) for x in (25.0, -22.0)]
    normals = [(0, 0, 1.0), (0, 1.0, 0), (0, 1.0, 0), (1.0, 0, 0), (1.0, 0, 0)]
    return (torch.cat([ground, *walls, *cross]),
            torch.tensor(normals, dtype=torch.float64).repeat_interleave(count, 0))


def test_the_sweep_solve_recovers_the_pose_and_both_revolutions_turn_rates():
    """Two scans of a street, each recorded while its sensor moved at its own speed and
    turn rate, matched point for point: the rigid plane solve is off by the distortion, the
    sweep solve finds the pose and the turn rates."""
    gen = torch.Generator().manual_seed(32)
    world, normals = _street(gen)  # in the source's mid-revolution frame
    yaw = math.radians(12.0)
    rot_gt = torch.tensor([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0],
                           [0, 0, 1.0]], dtype=torch.float64)
    trans_gt = torch.tensor([-9.0, 1.0, 0.1], dtype=torch.float64)
    in_target = world @ rot_gt.T + trans_gt
    src_twist, dst_twist = _twist(3.0, 1.2), _twist(-2.0, 0.8)
    src, dst = _recorded(world, src_twist), _recorded(in_target, dst_twist)
    dst_normals = normals @ rot_gt.T
    weights = torch.ones(1, len(src), dtype=torch.float64)
    # from where a coarser layer would leave it: the pose 0.3 m and 1 deg off
    start_yaw = yaw + math.radians(1.0)
    start_rot = torch.tensor([[math.cos(start_yaw), -math.sin(start_yaw), 0],
                              [math.sin(start_yaw), math.cos(start_yaw), 0], [0, 0, 1.0]],
                             dtype=torch.float64)
    start = (start_rot[None], (trans_gt + torch.tensor([0.3, 0, 0], dtype=torch.float64))[None],
             torch.zeros(1, 6, dtype=torch.float64), torch.zeros(1, 6, dtype=torch.float64))
    rot, trans, src_found, dst_found = sweep_plane_kabsch(
        src[None], revolution_fraction(src)[None], dst[None], revolution_fraction(dst)[None],
        dst_normals[None], weights, start, 0.3, 0.01, 10, (0.05, 0.05, 1.0, 10.0, 10.0, 10.0))

    def errors(rot, trans):
        turn = torch.arccos(((torch.trace(rot.T @ rot_gt) - 1) / 2).clamp(-1, 1))
        return (trans - trans_gt).norm().item(), math.degrees(turn.item())

    found_t, found_r = errors(rot[0], trans[0])
    moved = src @ start_rot.T + start[1][0]
    d_rot, d_trans = plane_kabsch(moved[None], dst[None], dst_normals[None], weights, 0.3, 0.01,
                                  10)
    rigid_t, rigid_r = errors(d_rot[0] @ start_rot, (d_rot[0] @ start[1][0]) + d_trans[0])
    assert found_r < 0.05 < 0.2 < rigid_r
    assert found_t < 0.1 < rigid_t
    # the turn rates are found; a speed common to both scans shows little (the pose takes
    # it up), and the prior keeps it small
    assert abs(src_found[0, 2] - src_twist[2]) < 0.3 * src_twist[2].abs()
    assert abs(dst_found[0, 2] - dst_twist[2]) < 0.1 * dst_twist[2].abs()
    assert src_found[0, :2].abs().max() < 1e-3 and dst_found[0, :2].abs().max() < 1e-3
