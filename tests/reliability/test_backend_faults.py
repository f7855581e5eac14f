"""Fault injection in the perception backends: a raising detector and a VLM over its time budget abstain, counted; the episode goes on."""
import logging
import time

import numpy as np
import pytest
import torch
from torchrl.envs import TransformedEnv

from talker_rl import schema
from talker_rl.testing import PointTabletopEnv
from talker_rl.tools import GuardedBackend, LocatorAnswer
from talker_rl.transforms import make_evidence_pipeline
from talker_rl.transforms._detection import ObjectDetection, VLMLocator


class EveryOther:
    """Raises on every other call (the 1st, 3rd, ...), else defers to the real backend."""

    def __init__(self, backend) -> None:
        self.backend, self.calls = backend, 0

    def __call__(self, *args):
        self.calls += 1
        if self.calls % 2:
            raise RuntimeError("injected backend fault")
        return self.backend(*args)


class Slow:
    """Sleeps past any small budget before answering."""

    def __init__(self, seconds: float) -> None:
        self.seconds = seconds

    def __call__(self, image, query, context):
        time.sleep(self.seconds)
        return LocatorAnswer(uv=(1.0, 1.0), confidence=1.0, raw_text="late")


def test_guard_abstentions_by_kind():
    image = np.zeros((8, 6, 3), np.uint8)
    boom = lambda *a: 1 / 0  # noqa: E731
    assert GuardedBackend(boom, "detector")(image, ["a", "b"], {}) == [[], []]
    assert GuardedBackend(boom, "locator")(image, "a", {}).abstained
    depth = GuardedBackend(boom, "depth")(image, {})
    assert depth.shape == (8, 6) and np.isnan(depth).all()
    slow = GuardedBackend(Slow(0.5), "locator", time_budget_s=0.05)
    start = time.perf_counter()
    assert slow(image, "a", {}).abstained and slow.timeouts == 1 and slow.errors == 0
    assert time.perf_counter() - start < 0.4  # the caller did not wait for the late answer
    fast = GuardedBackend(Slow(0.0), "locator", time_budget_s=5.0)
    assert fast(image, "a", {}).uv == (1.0, 1.0) and fast.faults == 0
    with pytest.raises(ValueError, match="time_budget_s must be > 0"):
        GuardedBackend(boom, "depth", time_budget_s=0)
    with pytest.raises(ValueError, match="Unknown backend kind 'sam'"):
        GuardedBackend(boom, "sam")


def test_a_failing_cascade_abstains_and_the_episode_goes_on(caplog):
    pipeline = make_evidence_pipeline(period=1, detector_threshold=0.3)
    detection = next(t for t in pipeline if isinstance(t, ObjectDetection))
    locator = next(t for t in pipeline if isinstance(t, VLMLocator))
    detection.backend = detector = GuardedBackend(EveryOther(detection.backend), "detector")
    locator.backend = vlm = GuardedBackend(Slow(0.2), "locator", time_budget_s=0.02)
    env = TransformedEnv(PointTabletopEnv(image_size=32, max_episode_steps=6), pipeline)
    env.set_seed(0)
    with caplog.at_level(logging.WARNING, logger="talker_rl"), torch.no_grad():
        rollout = env.rollout(6, break_when_any_done=False)
    env.close()
    assert rollout.shape[0] == 6  # every step played
    # every keyframe (period 1: every step, plus the reset) asked the detector; every other call raised
    assert detector.calls == 7 and detector.errors == 4 and detector.timeouts == 0
    # the raising calls left their slot unlocated, so the cascade asked the (slow) VLM there: over budget, abstained
    assert vlm.calls == 4 and vlm.timeouts == 4
    source = rollout.get(("next", *schema.OBJECTS_SOURCE_KEY))[:, 0]
    assert source.tolist() == [schema.SOURCE_DETECTOR if t % 2 else schema.SOURCE_NONE for t in range(1, 7)]
    assert any("detector backend EveryOther raised RuntimeError: injected backend fault" in m for m in caplog.messages)
    assert any("took more than its budget of 0.02 s" in m for m in caplog.messages)


def test_the_pipeline_guards_its_backends_when_asked():
    from talker_rl.transforms._depth import DepthEstimation

    plain = make_evidence_pipeline(period=1)
    assert not any(isinstance(t.backend, GuardedBackend) for t in plain if hasattr(t, "backend"))
    guarded = make_evidence_pipeline(period=1, backend_time_budget_s=0.5)
    backends = {type(t).__name__: t.backend for t in guarded if hasattr(t, "backend")}
    assert set(backends) == {"DepthEstimation", "ObjectDetection", "VLMLocator"}
    assert all(isinstance(b, GuardedBackend) and b.time_budget_s == 0.5 for b in backends.values())
    assert [b.kind for b in backends.values()] == ["depth", "detector", "locator"]
    # a raising detector inside the guarded pipeline abstains; the same env without guard raises
    for pipeline, raises in ((make_evidence_pipeline(period=1, guard_backends=True), False),
                             (make_evidence_pipeline(period=1), True)):
        detection = next(t for t in pipeline if isinstance(t, ObjectDetection))
        inner = detection.backend.backend if isinstance(detection.backend, GuardedBackend) else None
        if inner is not None:
            detection.backend.backend = EveryOther(inner)
        else:
            detection.backend = EveryOther(detection.backend)
        env = TransformedEnv(PointTabletopEnv(image_size=32, max_episode_steps=4), pipeline)
        env.set_seed(0)
        if raises:
            with pytest.raises(RuntimeError, match="injected backend fault"):
                env.reset()
        else:
            rollout = env.rollout(4, break_when_any_done=False)
            assert rollout.shape[0] == 4 and detection.backend.errors == 3  # calls 1, 3, 5 of 5 raised
        env.close()
    assert isinstance(next(t for t in guarded if isinstance(t, DepthEstimation)).backend, GuardedBackend)
    with pytest.raises(ValueError, match=r"backend_time_budget_s must be > 0 seconds or None \(no limit\), got 0"):
        make_evidence_pipeline(backend_time_budget_s=0)
