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


def _reference_sim_depth(depth, segmentation=None):
    """SimDepth's rule written out plainly (per-image near / far, background at 0)."""
    depth = np.asarray(depth, dtype=np.float64)
    finite = np.isfinite(depth)
    background = np.zeros(depth.shape, dtype=bool)
    if segmentation is not None and finite.any():
        background = (segmentation < 0) & (depth >= float(depth[finite].max()) * (1 - 1e-4))
    scene = finite & ~background
    if not scene.any():
        scene = finite
    if not finite.any():
        out = np.full(depth.shape, np.nan)
        out[np.isposinf(depth)] = 0.0
        return out.astype(np.float32)
    near, far = float(depth[scene].min()), float(depth[scene].max())
    if far <= near:
        out = np.where(np.isnan(depth), np.nan, 1.0)
    else:
        with np.errstate(invalid="ignore"):
            out = np.clip((far - depth) / (far - near), 0.0, 1.0)
    return np.where(np.isposinf(depth) | (background & finite), 0.0, out).astype(np.float32)


def test_sim_depth_fast_masks_match_the_plain_rule():
    from talker_rl.tools import SimDepth

    rng = np.random.default_rng(0)
    oracle = SimDepth(invalid="propagate")
    for trial in range(400):
        height, width = [(6, 5), (1, 1), (9, 4), (0, 3)][trial % 4]
        depth = rng.uniform(0.3, 3.0, (height, width)).astype(np.float32)
        segmentation = rng.integers(-1, 3, (height, width))
        if trial % 5 == 1 and depth.size:
            depth.flat[rng.integers(0, depth.size, 2)] = np.inf
        if trial % 5 == 2 and depth.size:
            depth.flat[rng.integers(0, depth.size, 2)] = np.nan
        if trial % 5 == 3:
            depth[:] = 1.5  # flat: far <= near
        if trial % 7 == 0 and depth.size:
            depth[segmentation < 0] = depth.max()  # the renderer's far plane behind the scene
        if trial % 11 == 0:
            segmentation[:] = -1
        context = {"depth": depth} if trial % 3 == 0 else {"depth": depth[None], "segmentation": segmentation[None]}
        expected = _reference_sim_depth(depth, None if trial % 3 == 0 else segmentation)
        out = oracle(np.zeros((height, width, 3), np.uint8), context)
        assert out.dtype == np.float32 and out.shape == (height, width)
        np.testing.assert_array_equal(out, expected)
        np.testing.assert_array_equal(np.signbit(out), np.signbit(expected))
    z = np.array([[0.5, 1.0], [1.5, 3.0]], dtype=np.float32)  # hand-computed: (3 - z) / 2.5
    np.testing.assert_array_equal(
        SimDepth()(np.zeros((2, 2, 3), np.uint8), {"depth": z}), np.float32([[1.0, 0.8], [0.6, 0.0]])
    )
    with pytest.raises(ValueError, match="NaN pixel"):
        SimDepth()(np.zeros((2, 2, 3), np.uint8), {"depth": np.float32([[np.nan, 1.0], [1.0, 1.0]])})


def _leaves(td):
    from tensordict import NonTensorData, NonTensorStack, TensorDictBase

    def leaf(cls):
        return issubclass(cls, (NonTensorData, NonTensorStack)) or not issubclass(cls, TensorDictBase)

    return {key: td.get(key) for key in td.keys(True, True, is_leaf=leaf)}


@pytest.mark.parametrize(
    "options, num_envs",
    [
        ({}, 1),  # a good detector: keyframes where the VLM is never asked (its fast path)
        ({}, 2),
        ({"detector_threshold": 0.99}, 1),  # every used slot falls back to the VLM
        ({"detector_dropout": 0.5, "centroid_noise_px": 2.0, "vlm_noise_px": 1.0, "decision_every": 2}, 2),
    ],
)
def test_evidence_pipeline_matches_its_transforms_one_by_one(options, num_envs):
    """EvidencePipeline's batched carrying and VLMLocator's no-call keyframe write what the
    transforms write applied one by one by a plain Compose, through their general paths."""
    from torchrl.envs import Compose, SerialEnv, TransformedEnv

    from talker_rl.testing import PointTabletopEnv
    from talker_rl.transforms import VLMLocator, make_evidence_pipeline
    from talker_rl.transforms._pipeline import EvidencePipeline

    def env(pipeline):
        make = lambda: PointTabletopEnv(image_size=32, max_episode_steps=13)  # noqa: E731
        return TransformedEnv(make() if num_envs == 1 else SerialEnv(num_envs, make), pipeline)

    fast = env(make_evidence_pipeline(period=3, **options))
    plain = list(make_evidence_pipeline(period=3, **options))
    for transform in plain:
        if isinstance(transform, VLMLocator):
            transform._step_unasked = lambda prev, td: None  # its general path only
    slow = env(Compose(*plain))
    assert isinstance(fast.transform, EvidencePipeline) and type(slow.transform) is Compose
    for e in (fast, slow):
        e.set_seed(7)
    td_fast, td_slow = fast.reset(), slow.reset()
    generator = torch.Generator().manual_seed(0)
    keyframes = []
    for t in range(20):
        action = (torch.rand(fast.action_spec.shape, generator=generator) * 2 - 1) * 0.3
        action[..., -1] = 1.0 if (t // 5) % 2 else -1.0  # gripper changes: keyframes off the period
        out_fast, td_fast = fast.step_and_maybe_reset(td_fast.set("action", action))
        out_slow, td_slow = slow.step_and_maybe_reset(td_slow.set("action", action.clone()))
        keyframes.append(bool(out_fast["next", "evidence", "keyframe"].any()))
        for a, b in ((out_fast, out_slow), (td_fast, td_slow)):
            leaves_a, leaves_b = _leaves(a), _leaves(b)
            assert list(leaves_a) == list(leaves_b), t
            for key, x in leaves_a.items():
                y = leaves_b[key]
                if isinstance(x, torch.Tensor):
                    assert x.dtype == y.dtype and x.shape == y.shape, key
                    if "tool_time" not in str(key):  # wall time: the same entries, other clocks
                        torch.testing.assert_close(x, y, rtol=0, atol=0, equal_nan=True, msg=str(key))
                else:
                    assert x.tolist() == y.tolist(), key
    assert any(keyframes) and not all(keyframes)
    calls = out_fast["next", "evidence", "tool_calls"].reshape(-1, 3).sum(0).tolist()
    assert calls[1] > 0 and (calls[2] > 0) == ("detector_threshold" in options or "detector_dropout" in options)
