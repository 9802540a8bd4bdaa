"""The front-end on the real KITTI 06 frames of shared/data (kitti/06_frames), read with the project's reader.

- Scale corrector: on the pair 12 -> 13 (the only frame with a right image is 12) the stereo scale
  of the whole VO path (`load_config('kitti')` -> `build_vo` -> `StereoVO.forward`), fed the
  ground-truth rotation and translation direction, is within 5 % of the true 1.19 m.
- Shipped pose network (skipped until islam_gtsam/checkpoints/posenet.pt exists): rotation and
  translation-direction errors on 12 -> 13 and 435 -> 436, and on the reversed pairs 13 -> 12 and
  436 -> 435; and with it (not the ground truth) the stereo-scaled step of 12 -> 13 within 5 %. Both forward pairs are nearly straight driving (0.12 and 0.05 deg of rotation, 1.3 and
  1.7 deg from +z), so the untrained prior (identity, +z) would pass them; the reversed pairs
  (the car seen driving backwards, direction -z) are what an untrained or collapsed network fails
  by ~178 deg.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from islam_gtsam.config import load_config
from islam_gtsam.geometry.lie import invert_se3, so3_log

pytestmark = pytest.mark.data

# Bounds relative to the checkpoint's own held-out synthetic errors (meta.report.heldout: the DIS
# pairs at the working resolution, rooms and streets, never seen in training). Real KITTI adds a
# domain gap (real photometry, a camera of another field of view than most training pairs), and
# 4 pairs are a small sample of a distribution whose mean is quoted, hence a factor of 3; the
# floors keep the bound above the DIS-flow noise floor of a near-zero rotation; the caps keep a
# badly trained checkpoint (huge held-out errors) from making the check vacuous. The first shipped
# checkpoint (regression only; held-out 0.88 deg rotation, 19.4 deg direction) measured 0.28-0.67 deg
# rotation and 0.57-2.2 deg direction error here; the second (regression + epipolar refinement,
# docs/pretraining.md) measures a few hundredths of a degree of rotation error.
HELDOUT_FACTOR = 3.0
ROTATION_BOUND_DEG = (0.25, 2.0)  # (floor, cap)
DIRECTION_BOUND_DEG = (3.0, 30.0)


class FixedPose(nn.Module):
    """A pose 'network' that returns the given camera motion T_cam0k_cam0k+1 as (omega, unit t)."""

    def __init__(self, T_cam0k_cam0k1: np.ndarray):
        super().__init__()
        t = T_cam0k_cam0k1[:3, 3]
        self.omega = torch.tensor(so3_log(T_cam0k_cam0k1[:3, :3])[None], dtype=torch.float32)
        self.t_unit = torch.tensor((t / np.linalg.norm(t))[None], dtype=torch.float32)

    def forward(self, flow, intrinsics):
        return self.omega.expand(flow.shape[0], 3), self.t_unit.expand(flow.shape[0], 3)


def _kitti06(real_data):
    """(sequence of the excerpt, {frame number: index in it}, T_world_cam0 of the whole sequence)."""
    from islam_gtsam.data.detect import open_sequence

    seq = open_sequence(real_data("kitti/06_frames"), load_config("kitti").data)
    index = {int(n): i for i, n in enumerate(seq.metadata["frame_index"])}
    return seq, index, seq.groundtruth.T_world_body  # body = cam0 for KITTI odometry


def _vo_pair_12_13(seq, index, cfg, posenet):
    """StereoVO output (batch of 1) of KITTI 06 frames 12 -> 13 with this config and pose network."""
    from islam_gtsam.frontend.vo import PairInputs, build_vo

    vo = build_vo(cfg, seq, posenet)
    left12, right12 = seq.stereo(index[12])
    inputs = vo.pair_inputs(left12, seq.left(index[13]), right12)
    dt = torch.tensor([(seq.t_ns[index[13]] - seq.t_ns[index[12]]) * 1e-9])
    with torch.no_grad():
        return vo.forward(PairInputs.stack([inputs]), dt)


def test_stereo_scale_from_ground_truth_motion_is_within_5_percent(real_data):
    seq, index, T_wc = _kitti06(real_data)
    T_true = invert_se3(T_wc[12]) @ T_wc[13]
    true_len = float(np.linalg.norm(T_true[:3, 3]))
    assert 1.1 < true_len < 1.3  # the ground truth was read right (KITTI 06, 10 Hz, ~43 km/h)
    out = _vo_pair_12_13(seq, index, load_config("kitti"), FixedPose(T_true))
    assert bool(out.valid[0]), "the scale fit flagged a well-textured real pair"
    s = float(out.scale[0])
    assert abs(s - true_len) / true_len < 0.05, f"stereo scale {s:.3f} m vs true {true_len:.3f} m"
    assert int(out.num_pixels[0]) > 1000 and 0 < float(out.rms_px[0]) < 5.0
    # the scaled motion is the ground-truth motion up to that scale error
    assert np.linalg.norm(out.T_cam[0, :3, 3].double().numpy() - T_true[:3, 3]) < 0.05 * true_len


def test_stereo_scale_follows_the_stereo_depth(real_data):
    """The scale comes from the stereo depth: a calibration claiming twice the baseline doubles it
    (fx b / d doubles every depth; flow and pixels are unchanged)."""
    import dataclasses

    from islam_gtsam.frontend.vo import PairInputs, build_vo

    seq, index, T_wc = _kitti06(real_data)
    T_true = invert_se3(T_wc[12]) @ T_wc[13]
    left12, right12 = seq.stereo(index[12])
    scales = []
    for factor in (1.0, 2.0):
        wide = dataclasses.replace(seq, baseline_m=seq.baseline_m * factor)
        vo = build_vo(load_config("kitti"), wide, FixedPose(T_true))
        inputs = vo.pair_inputs(left12, seq.left(index[13]), right12)
        with torch.no_grad():
            scales.append(float(vo.forward(PairInputs.stack([inputs]), torch.tensor([0.1])).scale[0]))
    assert scales[1] / scales[0] == pytest.approx(2.0, rel=1e-3)


def _shipped_posenet():
    from islam_gtsam.frontend.posenet import PoseNet
    from islam_gtsam.learning.checkpoint import load_checkpoint, shipped_checkpoint

    path = shipped_checkpoint("posenet")
    if path is None:
        pytest.skip(
            "no shipped pose-net checkpoint yet (islam_gtsam/checkpoints/posenet.pt; made by "
            "`islam-gtsam pretrain`): nothing trained to check on real frames"
        )
    payload = load_checkpoint(path, "posenet")
    config = dict(payload.get("model_config") or {})
    if "channels" in config:
        config["channels"] = tuple(config["channels"])
    model = PoseNet(**config)
    model.load_state_dict(payload["state_dict"])
    heldout = payload.get("meta", {}).get("report", {}).get("heldout", {}).get("model")
    assert heldout, f"{path} carries no held-out metrics (meta.report.heldout.model); re-create it with pretrain"
    return model.eval(), heldout


def _bound(heldout_mean_deg: float, floor_cap: tuple[float, float]) -> float:
    return float(np.clip(HELDOUT_FACTOR * heldout_mean_deg, *floor_cap))


@pytest.mark.parametrize("a, b", [(12, 13), (435, 436), (13, 12), (436, 435)])
def test_shipped_posenet_on_real_pairs(real_data, a, b):
    from islam_gtsam.frontend.flow import flow_on_grid
    from islam_gtsam.frontend.posenet import intrinsics_layer
    from islam_gtsam.frontend.torch_lie import so3_exp
    from islam_gtsam.frontend.vo import build_vo, resize_to

    model, heldout = _shipped_posenet()
    seq, index, T_wc = _kitti06(real_data)
    T_true = invert_se3(T_wc[a]) @ T_wc[b]  # T_cam0a_cam0b, what the network predicts
    vo = build_vo(load_config("kitti"), seq, model)
    W, H = vo.working_size
    # the chain of StereoVO.pair_inputs: flow on the images shrunk by the compute scale, pooled to 1/4
    flow_q = flow_on_grid(
        vo.flow, resize_to(seq.left(index[a]), W, H), resize_to(seq.left(index[b]), W, H), vo.factor, vo.flow_scale
    )
    K = torch.as_tensor(vo.camera_q.K, dtype=torch.float32)[None]
    with torch.no_grad():
        omega, t_unit = model(flow_q, intrinsics_layer(K, *flow_q.shape[-2:]))
    R_hat = so3_exp(omega.double())[0].numpy()
    rot_err = float(np.degrees(np.linalg.norm(so3_log(R_hat.T @ T_true[:3, :3]))))
    t_hat, t_true = t_unit[0].double().numpy(), T_true[:3, 3] / np.linalg.norm(T_true[:3, 3])
    dir_err = float(np.degrees(np.arctan2(np.linalg.norm(np.cross(t_hat, t_true)), t_hat @ t_true)))
    rot_bound = _bound(heldout["rotation_deg"]["mean"], ROTATION_BOUND_DEG)
    dir_bound = _bound(heldout["direction_deg"]["mean"], DIRECTION_BOUND_DEG)
    assert rot_err < rot_bound, f"{a}->{b}: rotation error {rot_err:.3f} deg >= {rot_bound:.3f}"
    assert dir_err < dir_bound, f"{a}->{b}: direction error {dir_err:.2f} deg >= {dir_bound:.2f}"


@pytest.mark.parametrize(
    "overrides",
    [
        {},  # the kitti preset as shipped: 640 x 448, flow computed at half of it
        # KITTI's aspect kept, as tests/test_pipeline.py runs it; with the flow at the full working size,
        # since at half of 640 x 192 the scale fit itself is 5.5 % short even with the TRUE rotation and
        # direction (benchmarks/frontend.py, row (b)): this case measures the pose network alone
        {"data.image_height_px": 192, "frontend.vo.flow_compute_scale": 1},
    ],
    ids=["640x448", "640x192-full-res-flow"],
)
def test_shipped_posenet_with_stereo_scale_is_within_5_percent_on_real_pair(real_data, overrides):
    """The issue's acceptance: on real KITTI 06 12 -> 13 the whole VO path with the SHIPPED pose
    network (its rotation and direction, not the truth's) gives a step within 5 % of the true length."""
    model, _ = _shipped_posenet()
    seq, index, T_wc = _kitti06(real_data)
    T_true = invert_se3(T_wc[12]) @ T_wc[13]
    true_len = float(np.linalg.norm(T_true[:3, 3]))
    out = _vo_pair_12_13(seq, index, load_config("kitti", overrides), model)
    assert bool(out.valid[0]), "the VO flagged a well-textured real pair"
    s = float(out.scale[0])
    assert abs(s - true_len) / true_len < 0.05, f"VO step {s:.3f} m vs true {true_len:.3f} m"
    assert np.linalg.norm(out.T_cam[0, :3, 3].double().numpy() - T_true[:3, 3]) < 0.05 * true_len
