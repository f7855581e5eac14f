"""The small-batch fast paths give the values of the general paths they shortcut."""
from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from tensordict import TensorDict

import talker_rl.transforms._gating as gating
from talker_rl import schema
from talker_rl.transforms import KeyframeGate
from talker_rl.transforms._depth import _sample_patches_median_np, _sample_patches_median_py, sample_patches
from talker_rl.transforms._geometry import _check_intrinsics, _MIN_DEPTH, project_to_pixels
from talker_rl.transforms._relations import _relation_codes_np, relation_codes


def _random_gate_input(generator, batch, request):
    prev = TensorDict({}, batch_size=batch)
    if torch.rand((), generator=generator) < 0.9:
        prev.set(schema.STEPS_SINCE_KEYFRAME_KEY, torch.randint(0, 12, (*batch, 1), generator=generator))
        prev.set(schema.DECISIONS_SINCE_KEYFRAME_KEY, torch.randint(0, 12, (*batch, 1), generator=generator))
        prev.set(schema.CHUNK_STEP_KEY, torch.randint(0, 5, (*batch, 1), generator=generator))
        prev.set(schema.KEYFRAME_PENDING_KEY, torch.rand(*batch, 1, generator=generator) < 0.3)
    if torch.rand((), generator=generator) < 0.8:
        prev.set(schema.GRIPPER_OPEN_KEY, (torch.rand(*batch, 2, generator=generator) < 0.5).float())
    if request and torch.rand((), generator=generator) < 0.7:
        prev.set("request", torch.rand(*batch, 1, generator=generator) < 0.3)
    nxt = TensorDict({schema.GRIPPER_OPEN_KEY: (torch.rand(*batch, 2, generator=generator) < 0.5).float()}, batch_size=batch)
    return prev, nxt


@pytest.mark.parametrize("batch", [(), (1,), (3,), (2, 2)])
def test_gate_small_batch_matches_numpy_rule(batch, monkeypatch):
    generator = torch.Generator().manual_seed(0)
    for period, every, initial, on_change, request in itertools.product(
        [None, 1, 3], [1, 2], [True, False], [True, False], [None, "request"]
    ):
        gate = KeyframeGate(
            period=period, decision_every=every, initial=initial, on_gripper_change=on_change, request_key=request
        )
        for _ in range(5):
            prev, nxt = _random_gate_input(generator, batch, request)
            assert gate._step_small(prev, nxt.clone(), nxt.batch_size.numel()) is not None
            fast = gate._step(prev, nxt.clone())
            monkeypatch.setattr(gating, "_SMALL_BATCH", -1)
            slow = gate._step(prev, nxt.clone())
            monkeypatch.setattr(gating, "_SMALL_BATCH", 8)
            for key in gate.out_keys:
                a, b = fast.get(key), slow.get(key)
                assert a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b), key


def _torch_projection(points, intrinsics, extrinsics, height, width):
    intrinsics = intrinsics.to(torch.float64)
    _check_intrinsics(intrinsics)
    extrinsics, points = extrinsics.to(torch.float64), points.to(torch.float64)
    camera = points @ extrinsics[..., :3, :3].transpose(-1, -2) + extrinsics[..., :3, 3].unsqueeze(-2)
    z = camera[..., 2]
    pixels = camera @ intrinsics.transpose(-1, -2)
    in_front = z > _MIN_DEPTH
    uv = pixels[..., :2] / torch.where(in_front, z, torch.ones_like(z)).unsqueeze(-1)
    u, v = uv[..., 0], uv[..., 1]
    visible = in_front & (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5) & torch.isfinite(uv).all(-1)
    return torch.where(visible.unsqueeze(-1), uv, torch.full_like(uv, float("nan"))).to(torch.float32), visible


def test_numpy_projection_matches_torch():
    generator = torch.Generator().manual_seed(1)
    for trial in range(400):
        batch = [(), (1,), (3,)][trial % 3]
        dtype = [torch.float32, torch.float64][trial % 2]
        points = torch.randn(*batch, 1 + trial % 3, 3, generator=generator) * 0.5 + torch.tensor([0.0, 0.0, 1.5])
        if trial % 7 == 0:
            points[..., 0] = float("nan")
        if trial % 11 == 0:
            points[..., 2] = -1.0
        extrinsics = torch.eye(4).repeat(*batch, 1, 1)
        extrinsics[..., :3, 3] = torch.randn(*batch, 3, generator=generator) * 0.1
        intrinsics = torch.tensor([[100.0 + trial, 0, 63.5], [0, 101.0, 60.2], [0, 0, 1]]).expand(*batch, 3, 3)
        args = (points.to(dtype), intrinsics.to(dtype), extrinsics.to(dtype))
        uv, visible = project_to_pixels(*args, height=128, width=128)
        ref_uv, ref_visible = _torch_projection(*args, 128, 128)
        assert torch.equal(visible, ref_visible)
        torch.testing.assert_close(uv, ref_uv, equal_nan=True, rtol=1e-6, atol=1e-4)


def test_numpy_projection_rejects_singular_intrinsics_after_a_regular_one():
    points, extrinsics = torch.tensor([[0.0, 0.0, 1.0]]), torch.eye(4)
    project_to_pixels(points, torch.eye(3), extrinsics, height=4, width=4)  # cached as regular
    with pytest.raises(ValueError, match="singular"):
        project_to_pixels(points, torch.zeros(3, 3), extrinsics, height=4, width=4)


def test_python_depth_patches_match_numpy_and_torch():
    rng = np.random.default_rng(0)
    for trial in range(300):
        batch = [(), (1,), (2,)][trial % 3]
        height, width = [(8, 8), (16, 12), (5, 7)][trial % 3]
        depth = rng.random((*batch, 1, height, width), dtype=np.float32)
        if trial % 2:
            depth[rng.random(depth.shape) < 0.3] = np.nan
        if trial % 4 == 0:
            depth = depth.round(1)  # ties in the median
        uv = (rng.random((*batch, 1 + trial % 5, 2)) * np.array([width + 4, height + 4]) - 2).astype(np.float32)
        if trial % 3 == 0:
            uv = (uv.round() + 0.5 * (rng.random(uv.shape) < 0.5)).astype(np.float32)  # .5: round half to even
        uv[rng.random(uv.shape[:-1]) < 0.2] = np.nan
        radius = trial % 3
        fast = _sample_patches_median_py(depth, uv, radius=radius)
        assert fast.dtype == np.float32
        np.testing.assert_array_equal(fast, _sample_patches_median_np(depth, uv, radius=radius))
        reference = sample_patches(torch.from_numpy(depth), torch.from_numpy(uv), radius=radius).numpy()
        np.testing.assert_array_equal(fast, reference)


def test_numpy_relation_codes_match_torch():
    rng = np.random.default_rng(0)
    for trial in range(300):
        shape = [(1, 4), (4, 4), (2, 1, 4)][trial % 3]
        offset = (rng.standard_normal((*shape, 2)) * 8).astype(np.float32)
        diff = (rng.standard_normal(shape) * 0.1).astype(np.float32)
        offset[rng.random(offset.shape) < 0.2] = np.nan
        diff[rng.random(diff.shape) < 0.2] = np.nan
        if trial % 3 == 0:  # on the dead zone's edges
            offset[..., 0], offset[..., 1], diff[...] = 5.0, -5.0, 0.05
        codes = _relation_codes_np(offset, diff, pixel_dead_zone=5.0, depth_dead_zone=0.05)
        reference = relation_codes(torch.from_numpy(offset), torch.from_numpy(diff), pixel_dead_zone=5.0, depth_dead_zone=0.05)
        assert codes.dtype == np.int64
        np.testing.assert_array_equal(codes, reference.numpy())
