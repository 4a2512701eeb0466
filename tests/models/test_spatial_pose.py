"""Relative camera pose: target construction, frame conventions, the world pose head and old checkpoints."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from savla.envs.perturbations import CameraOffset
from savla.envs.tabletop import camera as cam
from savla.envs.tabletop import rotations as rot
from savla.models.spatial import SpatialEncoderConfig, SpatialHeadsConfig, SpatialPretrainModel, load_spatial_pretrain_model, save_spatial
from savla.models.spatial.geometry import compose_relative, relative_pose, rotation_angle
from savla.train.spatial import SpatialDataset, make_batch

TINY = dict(dim=32, depth=2, heads=2, num_registers=2)


def _rot(axis: tuple[float, float, float], deg: float) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64)
    return rot.quat_to_mat(rot.axis_angle_to_quat(a / np.linalg.norm(a) * math.radians(deg)))


def _dataset(t: np.ndarray) -> SpatialDataset:
    """A dataset holding the camera-to-world poses ``t`` (S, 2, 4, 4); images and depth are blank."""
    s = t.shape[0]
    k = np.array([[60.0, 0, 32], [0, 60.0, 32], [0, 0, 1]], np.float32)
    return SpatialDataset(
        images=np.zeros((s, 2, 64, 64, 3), np.uint8), depth=np.ones((s, 2, 64, 64), np.float32),
        K=np.tile(k, (s, 2, 1, 1)), T=t.astype(np.float32), camera=np.zeros((s, 6), np.float32),
        task=np.zeros(s, np.int16), tasks=["synthetic"],
    )


def _agentview_T(azimuth: float) -> np.ndarray:
    """The env's camera-to-world OpenCV extrinsics of the agentview camera at an azimuth offset."""
    pos, quat = cam.agentview_pose(CameraOffset(azimuth=azimuth))
    t = np.eye(4)
    t[:3, :3] = rot.quat_to_mat(quat) @ np.diag([1.0, -1.0, -1.0])  # MuJoCo camera axes -> OpenCV
    t[:3, 3] = pos
    return t


def _wrist_T() -> np.ndarray:
    """A camera above the table centre looking forward (+y) and down, level (x along world +x)."""
    z = np.array([0.0, 0.6, -0.8])  # optical axis
    x = np.array([1.0, 0.0, 0.0])
    t = np.eye(4)
    t[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)  # columns x, y = z cross x, z
    t[:3, 3] = [0.0, 0.3, 0.4]
    return t


def test_target_of_a_known_pose_pair_has_the_known_angle():
    """View 2 = view 1 turned 40 deg about its own y axis and moved 0.2 m along its own x: the target
    is that rotation and translation in view 1's frame, and the metric reads 40 deg."""
    t0 = _agentview_T(30.0)
    local = np.eye(4)
    local[:3, :3] = _rot((0.0, 1.0, 0.0), 40.0)
    local[:3, 3] = [0.2, 0.0, 0.0]
    t = np.stack([t0, t0 @ local])[None]  # (1, 2, 4, 4)
    _, tgt = make_batch(_dataset(t), np.array([0]), max_depth=10.0)
    assert torch.allclose(tgt.rel_rot[0, 0], torch.eye(3), atol=1e-6)  # view 1 is the frame
    assert torch.allclose(tgt.rel_rot[0, 1].double(), torch.from_numpy(local[:3, :3]), atol=1e-5)
    assert torch.allclose(tgt.rel_trans[0, 1].double(), torch.tensor([0.2, 0.0, 0.0], dtype=torch.float64), atol=1e-5)
    angle = torch.rad2deg(rotation_angle(torch.eye(3).expand(1, 3, 3), tgt.rel_rot[:, 1]))
    assert float(angle) == pytest.approx(40.0, abs=1e-3)
    # the same rotation composed the other way round (world-frame difference) is another rotation
    world_delta = torch.from_numpy((t[0, 1, :3, :3] @ t0[:3, :3].T)).float()
    assert float(torch.rad2deg(rotation_angle(world_delta, tgt.rel_rot[0, 1]))) > 5.0


def test_left_and_right_azimuths_give_mirrored_targets():
    """A camera right of the table (+45 deg) sees the forward-looking wrist camera's optical axis point
    to its right (+x), one on the left (-45 deg) to its left: opposite signs, same size."""
    t = np.stack([np.stack([_agentview_T(az), _wrist_T()]) for az in (45.0, -45.0)])  # (2, 2, 4, 4)
    _, tgt = make_batch(_dataset(t), np.array([0, 1]), max_depth=10.0)
    axis_x = tgt.rel_rot[:, 1, 0, 2]  # x component (right) of the wrist's optical axis in the agentview frame
    assert float(axis_x[0]) > 0.2 and float(axis_x[1]) < -0.2
    assert float(axis_x[0]) == pytest.approx(-float(axis_x[1]), abs=1e-5)
    pos_x = tgt.rel_trans[:, 1, 0]  # the wrist camera sits right of the +45 camera's axis, left of the -45 one's
    assert float(pos_x[0]) == pytest.approx(-float(pos_x[1]), abs=1e-5) and float(pos_x[0]) != pytest.approx(0.0, abs=1e-3)
    assert float(torch.rad2deg(rotation_angle(tgt.rel_rot[0, 1], tgt.rel_rot[1, 1]))) > 60.0  # a model must tell them apart


def test_compose_relative_matches_relative_pose():
    rng = np.random.default_rng(0)
    t = np.tile(np.eye(4), (3, 2, 1, 1))
    for i in range(3):
        for j in range(2):
            t[i, j, :3, :3] = _rot(tuple(rng.normal(size=3)), float(rng.uniform(10, 170)))
            t[i, j, :3, 3] = rng.normal(size=3)
    tt = torch.from_numpy(t)
    rel = relative_pose(tt[:, :1], tt)
    r, tr = compose_relative(tt[..., :3, :3], tt[..., :3, 3])
    assert torch.allclose(r, rel[..., :3, :3], atol=1e-12) and torch.allclose(tr, rel[..., :3, 3], atol=1e-12)


def _model(pose_head: str) -> SpatialPretrainModel:
    torch.manual_seed(0)
    return SpatialPretrainModel(SpatialEncoderConfig(**TINY), SpatialHeadsConfig(head_dim=16, hook_blocks=2, pose_head=pose_head))


def test_world_head_predicts_camera_poses_and_composes_them():
    model = _model("world").eval()
    with torch.no_grad():
        pred = model(torch.rand(3, 2, 3, 64, 64))
    assert pred.cam_rot is not None and pred.cam_trans is not None
    assert pred.cam_rot.shape == (3, 2, 3, 3) and pred.cam_trans.shape == (3, 2, 3)
    eye = torch.eye(3).expand(3, 2, 3, 3)
    assert torch.allclose(pred.cam_rot @ pred.cam_rot.transpose(-1, -2), eye, atol=1e-5)
    assert torch.allclose(pred.rel_rot[:, 0], torch.eye(3).expand(3, 3, 3), atol=1e-5)
    assert torch.allclose(pred.rel_trans[:, 0], torch.zeros(3, 3), atol=1e-6)
    r, tr = compose_relative(pred.cam_rot, pred.cam_trans)
    assert torch.allclose(pred.rel_rot, r) and torch.allclose(pred.rel_trans, tr)
    assert _model("token")(torch.rand(1, 2, 3, 64, 64)).cam_rot is None


def test_world_head_reads_where_things_are_in_the_image():
    """Mirroring one view's image changes its predicted world pose (the cue for left vs right)."""
    model = _model("world").eval()
    images = torch.rand(1, 2, 3, 64, 64)
    with torch.no_grad():
        a = model(images).cam_trans
        b = model(torch.cat([images[:, :1].flip(-1), images[:, 1:]], dim=1)).cam_trans
    assert not torch.allclose(a[:, 0], b[:, 0], atol=1e-6)


def test_bad_pose_head_is_rejected():
    with pytest.raises(ValueError, match="pose_head"):
        SpatialHeadsConfig(pose_head="camera")


@pytest.mark.parametrize("pose_head", ["token", "world"])
def test_pretrain_checkpoint_round_trip(tmp_path, pose_head):
    model = _model(pose_head).eval()
    save_spatial(model, tmp_path / "ck")
    again = load_spatial_pretrain_model(tmp_path / "ck").eval()
    assert again.head_cfg.pose_head == pose_head
    x = torch.rand(1, 2, 3, 64, 64)
    with torch.no_grad():
        assert torch.equal(model(x).rel_rot, again(x).rel_rot)


def test_checkpoint_from_before_the_pose_head_field_loads_as_token(tmp_path):
    """Checkpoints written before ``heads.pose_head`` existed keep loading with their camera-token head."""
    model = _model("token").eval()
    save_spatial(model, tmp_path / "old")
    meta = json.loads((tmp_path / "old" / "config.json").read_text())
    for key in ("pose_head", "pose_grid_dim"):
        del meta["heads"][key]
    (tmp_path / "old" / "config.json").write_text(json.dumps(meta))
    again = load_spatial_pretrain_model(tmp_path / "old").eval()
    assert again.head_cfg.pose_head == "token"
    x = torch.rand(1, 2, 3, 64, 64)
    with torch.no_grad():
        assert torch.equal(model(x).rel_trans, again(x).rel_trans)
