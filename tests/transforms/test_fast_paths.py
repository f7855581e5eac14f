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


def _random_depth_case(rng, trial: int, *, ties: bool):
    """A depth map ``[*B, 1, H, W]`` (NaN holes on odd trials), pixels ``[*B, P, 2]`` (some NaN, some
    off the image) and a radius; ``ties``: medians with ties and pixels on .5 on some trials."""
    batch = [(), (1,), (2,)][trial % 3]
    height, width = [(8, 8), (16, 12), (5, 7)][trial % 3]
    depth = rng.random((*batch, 1, height, width), dtype=np.float32)
    if trial % 2:
        depth[rng.random(depth.shape) < 0.3] = np.nan
    if ties and trial % 4 == 0:
        depth = depth.round(1)  # ties in the median
    uv = (rng.random((*batch, 1 + trial % 5, 2)) * np.array([width + 4, height + 4]) - 2).astype(np.float32)
    if ties and trial % 3 == 0:
        uv = (uv.round() + 0.5 * (rng.random(uv.shape) < 0.5)).astype(np.float32)  # .5: round half to even
    uv[rng.random(uv.shape[:-1]) < 0.2] = np.nan
    return depth, uv, trial % 3


def test_python_depth_patches_match_numpy_and_torch():
    rng = np.random.default_rng(0)
    for trial in range(300):
        depth, uv, radius = _random_depth_case(rng, trial, ties=True)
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


def _general_paths(monkeypatch):
    """Switch off the few-rows fast paths, so that the general (numpy / torch) paths run."""
    import talker_rl.transforms._base as base
    import talker_rl.transforms._depth as depth
    import talker_rl.transforms._geometry as geometry
    import talker_rl.transforms._relations as relations

    monkeypatch.setattr(base, "_FEW_ROWS", -1)
    monkeypatch.setattr(geometry, "_FEW_POINTS", -1)
    monkeypatch.setattr(relations, "_FEW_PAIRS", -1)
    monkeypatch.setattr(depth, "_FEW_POINTS", -1)
    monkeypatch.setattr(gating, "_SMALL_BATCH", -1)


@pytest.mark.parametrize("batch", [(), (1,), (3,), (2, 2)])
def test_few_rows_tool_counters_match_the_numpy_path(batch, monkeypatch):
    from talker_rl.tools import ScriptedVLM, SegmentationOracle, SimDepth
    from talker_rl.transforms import DepthEstimation, ObjectDetection, VLMLocator

    width = len(schema.TOOL_NAMES)
    n = int(np.prod(batch, dtype=np.int64))
    generator = torch.Generator().manual_seed(0)
    tools = [DepthEstimation(SimDepth()), ObjectDetection(SegmentationOracle()), VLMLocator(ScriptedVLM())]
    for trial in range(300):
        tool = tools[trial % 3]
        prev, td = TensorDict({}, batch_size=batch), TensorDict({}, batch_size=batch)
        draw = torch.rand(6, generator=generator)
        if draw[0] < 0.8:
            scale = 10.0 ** float(torch.randint(-6, 3, (), generator=generator))  # float32 sums that round
            prev.set(schema.TOOL_CALLS_KEY, torch.randint(0, 50, (*batch, width), generator=generator))
            prev.set(schema.TOOL_TIME_KEY, torch.rand(*batch, width, generator=generator) * scale)
        if draw[1] < 0.5:  # written by a tool before this one in the step
            td.set(schema.TOOL_CALLS_KEY, torch.randint(0, 50, (*batch, width), generator=generator))
            td.set(schema.TOOL_TIME_KEY, torch.rand(*batch, width, generator=generator))
        if draw[2] < 0.1:  # another shape: ignored by both paths
            prev.set(schema.TOOL_CALLS_KEY, torch.randint(0, 50, (*batch, 2), generator=generator))
        keyframes = torch.rand(n, generator=generator) < 0.6
        if draw[3] < 0.4:
            keyframes[:] = True
        fresh = torch.rand(n, generator=generator) < 0.3
        rows = keyframes.nonzero().squeeze(-1)
        n_kf = int(keyframes.sum())
        calls = torch.randint(0, 3, (n_kf, 1), generator=generator)
        seconds = torch.rand(n_kf, 1, generator=generator) * 1e-3
        if draw[4] < 0.2:
            calls = seconds = None
        args = (td, prev if draw[5] < 0.95 else None, fresh, rows, calls, seconds, n_kf, n_kf == n)
        assert tool._counter_items_few(*args[:-1]) is not None  # the fast path is taken
        fast = tool._counter_items(*args)
        with monkeypatch.context() as patch:
            _general_paths(patch)
            slow = tool._counter_items(*args)
        assert [k for k, _ in fast] == [k for k, _ in slow]
        for (_, a), (_, b) in zip(fast, slow):
            assert a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b)


def test_python_pixels_match_the_numpy_projection(monkeypatch):
    import talker_rl.transforms._geometry as geometry

    generator = torch.Generator().manual_seed(2)
    for trial in range(600):
        batch = [(), (1,), (3,)][trial % 3]
        dtype = [torch.float32, torch.float64][trial % 2]
        points = torch.randn(*batch, 1 + trial % 3, 3, generator=generator) * [0.5, 3.0][trial % 2]
        points = points + torch.tensor([0.0, 0.0, 1.5])
        if trial % 7 == 0:
            points[..., 0] = float("nan")
        if trial % 11 == 0:
            points[..., 2] = -1.0  # behind the camera
        if trial % 13 == 0:
            points[..., 1] = float("inf")
        extrinsics = torch.eye(4).repeat(*batch, 1, 1)
        extrinsics[..., :3, 3] = torch.randn(*batch, 3, generator=generator) * 0.1
        intrinsics = torch.tensor([[100.0 + trial, 0, 63.5], [0, 101.0, 60.2], [0, 0, 1]]).expand(*batch, 3, 3)
        args = (points.to(dtype), intrinsics.to(dtype), extrinsics.to(dtype))
        fast = geometry._project_np(*args, height=128, width=96)
        with monkeypatch.context() as patch:
            patch.setattr(geometry, "_FEW_POINTS", -1)
            slow = geometry._project_np(*args, height=128, width=96)
        for a, b in zip(fast, slow):
            assert a.dtype == b.dtype and a.shape == b.shape
            assert a.numpy().tobytes() == b.numpy().tobytes()  # NaN bits too


def test_python_relations_match_the_numpy_path(monkeypatch):
    import talker_rl.transforms._relations as relations
    from talker_rl.transforms import SpatialRelations

    rng = np.random.default_rng(0)
    for trial in range(600):
        batch = [(), (1,), (3,), (2, 2)][trial % 4]
        arms, slots = 1 + trial % 2, [1, 2, 4][trial % 3]
        scale = [1, 10, 1e-3, 1e6][trial % 4]
        g_uv = (rng.standard_normal((*batch, arms, 2)) * 20 * scale).astype(np.float32)
        o_uv = (rng.standard_normal((*batch, slots, 2)) * 20 * scale).astype(np.float32)
        g_depth = rng.random((*batch, arms)).astype(np.float32)
        o_depth = rng.random((*batch, slots)).astype(np.float32)
        for array in (g_uv, o_uv, g_depth, o_depth):
            array[rng.random(array.shape) < 0.15] = np.nan
        if trial % 5 == 0:  # on the dead zones' edges
            o_uv[..., 0] = g_uv[..., :1, 0] + 5.0
            o_depth[...] = 0.05
        td = TensorDict(
            {
                "evidence": {
                    "gripper": {"uv": torch.from_numpy(g_uv), "depth": torch.from_numpy(g_depth)},
                    "objects": {
                        "uv": torch.from_numpy(o_uv),
                        "depth": torch.from_numpy(o_depth),
                        "mask": torch.from_numpy(rng.random((*batch, slots)) < 0.7),
                    },
                }
            },
            batch_size=batch,
        )
        if trial % 7 == 0:
            del td["evidence", "objects", "mask"]
        transform = SpatialRelations(
            pixel_dead_zone=[5.0, 0.0, 0.3][trial % 3],
            depth_dead_zone=[0.05, 0.0][trial % 2],
            gripper_depth_key=None if trial % 11 == 0 else schema.GRIPPER_DEPTH_KEY,
        )
        fast = transform._compute_all(td.clone())
        with monkeypatch.context() as patch:
            patch.setattr(relations, "_FEW_PAIRS", -1)
            slow = transform._compute_all(td.clone())
        for key in transform.out_keys:
            a, b = fast.get(key), slow.get(key)
            assert a.dtype == b.dtype and a.shape == b.shape, key
            assert a.numpy().tobytes() == b.numpy().tobytes(), (trial, key)  # NaN bits too


def test_python_depth_patches_apply_the_mask_as_np_where():
    rng = np.random.default_rng(1)
    for trial in range(300):
        depth, uv, radius = _random_depth_case(rng, trial, ties=False)
        mask = rng.random(uv.shape[:-1]) < 0.6
        if trial % 4 == 0:  # a non-bool mask: its truth value, as astype(bool)
            mask = mask * rng.choice(np.float32([0.5, np.nan, 1.0]), size=mask.shape)
        fast = _sample_patches_median_py(depth, uv, radius=radius, mask=mask)
        expected = np.where(mask.astype(bool), _sample_patches_median_np(depth, uv, radius=radius), np.float32("nan"))
        assert fast.dtype == np.float32 and fast.shape == expected.shape
        np.testing.assert_array_equal(fast, expected)


@pytest.mark.parametrize(
    "options, lengths",
    [
        ({}, (13,)),
        ({}, (13, 7)),  # batch 2, the second env resets alone ("_reset" masks)
        ({"detector_threshold": 0.99}, (9,)),  # the VLM asked on every used slot
        ({"detector_dropout": 0.5, "centroid_noise_px": 2.0, "vlm_noise_px": 1.0, "decision_every": 2}, (13, 7)),
    ],
)
def test_evidence_pipeline_fast_paths_match_the_general_paths(options, lengths, monkeypatch):
    """A rollout through every few-rows fast path (and the pipeline's batched carrying)
    writes exactly what the general paths write: a plain Compose with the fast paths off."""
    from torchrl.envs import Compose, SerialEnv, TransformedEnv

    from talker_rl.testing import PointTabletopEnv
    from talker_rl.transforms import VLMLocator, make_evidence_pipeline

    def env(pipeline):
        makers = [lambda n=n: PointTabletopEnv(image_size=32, max_episode_steps=n) for n in lengths]
        base = makers[0]() if len(makers) == 1 else SerialEnv(len(makers), makers)
        return TransformedEnv(base, pipeline)

    def rollout(e):
        e.set_seed(3)
        td = e.reset()
        generator = torch.Generator().manual_seed(0)
        steps = []
        for t in range(24):
            action = (torch.rand(e.action_spec.shape, generator=generator) * 2 - 1) * 0.3
            action[..., -1] = 1.0 if (t // 5) % 2 else -1.0
            out, td = e.step_and_maybe_reset(td.set("action", action))
            steps.append((_leaves(out), _leaves(td)))
        return steps

    fast = rollout(env(make_evidence_pipeline(period=3, **options)))
    with monkeypatch.context() as patch:
        _general_paths(patch)
        patch.setattr(VLMLocator, "_step_unasked", lambda self, prev, td: None)
        slow = rollout(env(Compose(*make_evidence_pipeline(period=3, **options))))
    resets = 0
    for t, (pair_fast, pair_slow) in enumerate(zip(fast, slow)):
        for a, b in zip(pair_fast, pair_slow):
            assert list(a) == list(b), t
            for key, x in a.items():
                y = b[key]
                if isinstance(x, torch.Tensor):
                    assert x.dtype == y.dtype and x.shape == y.shape, key
                    if "tool_time" not in str(key):  # wall time: other clocks
                        torch.testing.assert_close(x, y, rtol=0, atol=0, equal_nan=True, msg=str(key))
                else:
                    assert x.tolist() == y.tolist(), key
        done = pair_fast[0][("next", "done")]
        resets += int(done.any() and not done.all())
    assert resets > 0 or len(lengths) == 1
