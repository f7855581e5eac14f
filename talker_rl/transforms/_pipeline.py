"""The whole evidence pipeline in one call."""
from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any, Literal

from torchrl.envs.transforms import Compose, Transform

from tensordict.utils import NestedKey

from talker_rl import schema
from talker_rl.transforms._base import _check_batch, _step_carrying
from talker_rl.transforms._depth import DepthEstimation, DepthSampling
from talker_rl.transforms._detection import ObjectDetection, VLMLocator
from talker_rl.transforms._gating import GATING_SCHEDULES, KeyframeGate
from talker_rl.transforms._seeding import EpisodeSeed
from talker_rl.transforms._geometry import GripperProjection
from talker_rl.transforms._language import InstructionParser
from talker_rl.transforms._relations import SpatialRelations
from talker_rl.transforms._robustness import CentroidNoise, DetectorDropout

__all__ = ["make_evidence_pipeline", "EvidencePipeline"]


_IN_KEYS_INV = Transform.in_keys_inv  # the property (reads "_in_keys_inv" from __dict__)
_KEEP_BATCH_SIZE = Transform.transform_env_batch_size  # returns its argument


def _inverse_keys(transform: Transform):
    """``transform.in_keys_inv``, read from the instance's dict unless its class overrides it."""
    if type(transform).in_keys_inv is _IN_KEYS_INV:
        return transform.__dict__.get("_in_keys_inv")
    return transform.in_keys_inv


class EvidencePipeline(Compose):
    """The :class:`~torchrl.envs.Compose` that :func:`make_evidence_pipeline` returns.

    Identical to a ``Compose`` except that its inverse pass (run by
    ``TransformedEnv.step`` on every step's input) skips torchrl's defensive
    shallow copy when no transform inside has an inverse: that copy clones
    every root string entry (``NonTensorStack`` of object names, queries, VLM
    answers), which cost more than the whole evidence pipeline on a fast env.
    None of the evidence transforms writes into the step's input, so there
    is nothing to protect. With an inverse transform appended, ``inv`` is
    ``Compose.inv``. On a step without keyframe, consecutive tool and
    derived transforms copy their outputs from the step's input in one batched
    pass (the values their own ``_step`` would write).
    """

    def inv(self, tensordict):
        if any(_inverse_keys(t) for t in self.transforms._modules.values()):
            return super().inv(tensordict)
        return tensordict

    def transform_env_batch_size(self, batch_size):
        # read twice per env step (TransformedEnv.batch_size): skip the transforms that keep it
        for t in self.transforms._modules.values():
            if type(t).transform_env_batch_size is not _KEEP_BATCH_SIZE:
                batch_size = t.transform_env_batch_size(batch_size)
        return batch_size

    def _step(self, tensordict, next_tensordict):
        _check_batch(self, tensordict, next_tensordict)
        # the carried keys of each run of carrying transforms (configuration: built once)
        plans = self.__dict__.setdefault("_carry_plans", {})
        return _step_carrying(self._modules["transforms"], tensordict, next_tensordict, plans)

_HF_CLASSES = {
    "depth": ("talker_rl.tools._hf_depth", "TransformersDepth"),
    "detector": ("talker_rl.tools._hf_detection", "GroundingDINODetector"),
    "owlv2": ("talker_rl.tools._hf_detection", "OWLv2Detector"),
    "vlm": ("talker_rl.tools._hf_vlm", "TransformersVLMLocator"),
}


def _hf_backend(role: str, options: Any):
    module, name = _HF_CLASSES[role]
    cls = getattr(importlib.import_module(module), name)
    if options is None:
        return cls()
    if isinstance(options, str):
        return cls(model=options)
    if isinstance(options, Mapping):
        return cls(**options)
    return options  # an already built backend


def make_evidence_pipeline(
    *,
    backend: Literal["oracle", "hf"] = "oracle",
    period: int | None = 10,
    on_gripper_change: bool = True,
    schedule: Literal["initial", "gripper_change", "periodic", "every_decision"] | None = None,
    decision_every: int = 1,
    max_objects: int = 4,
    max_matches: int = 4,
    detector_threshold: float = 0.3,
    cascade: Literal["cascade", "detector", "vlm"] = "cascade",
    detector_dropout: float = 0.0,
    centroid_noise_px: float = 0.0,
    noise_score_decay_px: float | None = None,
    depth_radius: int = 1,
    pixel_dead_zone: float = 5.0,
    depth_dead_zone: float = 0.05,
    vlm_noise_px: float = 0.0,
    vlm_describe_prob: float = 0.0,
    vlm_confidence: float = 0.8,
    vlm_occlusion_aware: bool = False,
    vlm_min_visible_px: int = 4,
    detector: str = "grounding_dino",
    hf_models: Mapping[str, Any] | None = None,
    seed: int = 0,
    episode_seed: bool = True,
    time_dim: int | None = None,
    traj_key: NestedKey | None = None,
    guard_backends: bool = False,
    backend_time_budget_s: float | None = None,
) -> Compose:
    """The evidence pipeline of the method as one :class:`~torchrl.envs.Compose`.

    In order::

        KeyframeGate -> EpisodeSeed -> InstructionParser -> GripperProjection -> DepthEstimation
        -> ObjectDetection [-> DetectorDropout] [-> CentroidNoise] -> VLMLocator (fallback)
        -> DepthSampling -> SpatialRelations

    (detection before depth sampling, so that objects get their depth). Use it
    to wrap any env of the key contract (``TransformedEnv(env, pipeline)``),
    or call it on a TensorDict to annotate stored data. On stored data each
    row is annotated alone by default (a replay-buffer sample: every row a
    keyframe computed from its own observation); pass ``time_dim`` (e.g. -1
    for a trajectory ``[T]`` or ``[*B, T]``) or ``traj_key`` (e.g.
    ``schema.TRAJ_IDS_KEY``) to gate and carry evidence along time within each
    episode, as the env does.

    Keyframes and decisions: with a policy that acts in chunks of ``H``
    actions and is called every ``H`` env steps, pass ``decision_every=H``:
    keyframes then fall on decision steps only (a gripper change inside a
    chunk makes the next decision a keyframe, ``period`` counts decisions), so
    every keyframe's caption is read. ``schedule`` picks a row of the paper's
    gating sweep (:data:`~talker_rl.transforms.GATING_SCHEDULES`):
    ``"initial"`` (first decision only), ``"gripper_change"`` (+ gripper
    changes), ``"periodic"`` (+ every ``period`` decisions), ``"every_decision"``.
    An eval loop counts decisions with ``("evidence", "decision")`` and fresh
    evidence with ``("evidence", "keyframe")`` (a subset of the decisions).

    Seeds: every random draw (dropout, centroid noise, the oracle VLM's
    noise and descriptions) is a function of ``seed`` and of the episode
    seed that :class:`~talker_rl.transforms.EpisodeSeed` derives from the
    env's reset, so ``env.set_seed`` determines it, bit for bit.

    With ``backend="oracle"`` the tools are the simulator oracles
    (:class:`~talker_rl.tools.SimDepth`, :class:`~talker_rl.tools.SegmentationOracle`,
    :class:`~talker_rl.tools.ScriptedVLM`); with ``"hf"`` the transformers models
    (:class:`~talker_rl.tools.TransformersDepth`,
    :class:`~talker_rl.tools.GroundingDINODetector` or
    :class:`~talker_rl.tools.OWLv2Detector`,
    :class:`~talker_rl.tools.TransformersVLMLocator`), imported only then.

    Keyword Args:
        backend (Literal["oracle", "hf"]): which tools. Default ``"oracle"``.
        period (int | None): keyframe period in decisions. Default 10.
        on_gripper_change (bool): keyframe on gripper open/close. Default True.
        schedule (str | None): a gating-sweep row; overrides ``period``
            (except ``"periodic"``) and ``on_gripper_change``. Default None.
        decision_every (int): the policy's chunk length ``H``. Default 1.
        max_objects (int): object slots ``K``. Default 4.
        max_matches (int): detector matches kept per slot. Default 4.
        detector_threshold (float): VLM fallback below this detector score.
            Default 0.3 (above GroundingDINO's default box threshold 0.25, so
            that boxes it keeps but is unsure of reach the fallback).
        cascade (Literal["cascade", "detector", "vlm"]): the perception
            configuration of the paper's cascade table: detector then VLM
            fallback, detector only, or VLM only. Default ``"cascade"``.
        detector_dropout (float): simulated detector failure rate per keyframe.
        centroid_noise_px (float): Gaussian noise on detector centroids (pixels).
        noise_score_decay_px (float | None): joint confidence drop of the noise
            (see :class:`CentroidNoise`). Default None.
        depth_radius (int): patch radius of the depth samples. Default 1.
        pixel_dead_zone, depth_dead_zone (float): of the qualitative relations.
        vlm_noise_px, vlm_describe_prob, vlm_confidence (float): the oracle
            VLM's pixel noise, probability of a qualitative answer and
            confidence of its coordinates (see :class:`~talker_rl.tools.ScriptedVLM`).
        vlm_occlusion_aware (bool), vlm_min_visible_px (int): the oracle VLM
            abstains when its target shows fewer pixels in the segmentation.
        detector (str): with ``"hf"``: ``"grounding_dino"`` or ``"owlv2"``.
        hf_models (Mapping[str, Any] | None): with ``"hf"``, per role
            (``"depth"``, ``"detector"``, ``"vlm"``) a model id or local dir
            (str), a dict of constructor kwargs, or a built backend. Missing
            roles use the classes' default checkpoints.
        seed (int): mixed into every random draw. Default 0.
        episode_seed (bool): include :class:`EpisodeSeed` (without it the
            draws follow each row's content only). Default True.
        time_dim (int | None), traj_key (NestedKey | None): the time mode of
            every transform's ``forward`` (see above). Default None (rows alone).
        guard_backends (bool): wrap the depth, detector and VLM backends in
            :class:`~talker_rl.tools.GuardedBackend`, so that a backend that
            raises abstains for that call (counted in the guard's ``errors``)
            instead of ending the episode. Default False (errors propagate).
        backend_time_budget_s (float | None): seconds a backend call may take
            before it abstains (counted in ``timeouts``); implies
            ``guard_backends``. Default None (no limit).

    Returns:
        The :class:`EvidencePipeline` (a :class:`~torchrl.envs.Compose`).

    Raises:
        ValueError: for an unknown ``backend``, ``cascade``, ``detector`` or
            ``schedule``; for ``backend_time_budget_s <= 0``; for a cascade whose detector drops every box the
            fallback would catch (its box threshold at or above
            ``detector_threshold``); or out-of-range options (from the transforms).
        ModuleNotFoundError: with ``"hf"`` when transformers is not installed.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from talker_rl.testing import PointTabletopEnv
        >>> from talker_rl.transforms import make_evidence_pipeline
        >>> env = TransformedEnv(PointTabletopEnv(image_size=64), make_evidence_pipeline(max_objects=2))
        >>> _ = env.set_seed(0)
        >>> td = env.reset()
        >>> print(td.get("object_queries").tolist(), td["evidence", "objects", "source"].tolist(),
        ...       td["evidence", "tool_calls"].tolist())
        ['red cube', ''] [1, 0] [1, 1, 0]
        >>> print(td["evidence", "gripper", "depth"], td["evidence", "relations", "gripper_object"][0, 0])
        tensor([0.9290]) tensor([1, 2, 2])
        >>> env = TransformedEnv(PointTabletopEnv(image_size=32), make_evidence_pipeline(
        ...     schedule="initial", decision_every=4))
        >>> r = env.rollout(9)
        >>> print(r["evidence", "decision"].squeeze(-1).tolist())
        [True, False, False, False, True, False, False, False, True]
        >>> print(r["evidence", "keyframe"].squeeze(-1).tolist())
        [True, False, False, False, False, False, False, False, False]
    """
    if backend not in ("oracle", "hf"):
        raise ValueError(f"backend must be 'oracle' or 'hf', got {backend!r}.")
    if cascade not in ("cascade", "detector", "vlm"):
        raise ValueError(f"cascade must be 'cascade', 'detector' or 'vlm', got {cascade!r}.")
    if detector not in ("grounding_dino", "owlv2"):
        raise ValueError(f"detector must be 'grounding_dino' or 'owlv2', got {detector!r}.")
    if schedule is not None and schedule not in GATING_SCHEDULES:
        raise ValueError(f"schedule must be one of {list(GATING_SCHEDULES)} or None, got {schedule!r}.")
    if backend_time_budget_s is not None and not float(backend_time_budget_s) > 0:
        raise ValueError(
            f"backend_time_budget_s must be > 0 seconds or None (no limit), got {backend_time_budget_s!r}."
        )
    time = {"time_dim": time_dim, "traj_key": traj_key}
    if backend == "oracle":
        from talker_rl.tools._oracle import ScriptedVLM, SegmentationOracle, SimDepth

        depth_backend = SimDepth()
        detector_backend = SegmentationOracle()
        vlm_backend = ScriptedVLM(
            noise_px=vlm_noise_px,
            describe_prob=vlm_describe_prob,
            confidence=vlm_confidence,
            occlusion_aware=vlm_occlusion_aware,
            min_visible_px=vlm_min_visible_px,
            seed=seed,
        )
    else:
        models = dict(hf_models or {})
        unknown = set(models) - {"depth", "detector", "vlm"}
        if unknown:
            raise ValueError(
                f"hf_models has unknown roles {sorted(unknown)}. Available: ['depth', 'detector', 'vlm']."
            )
        depth_backend = _hf_backend("depth", models.get("depth"))
        detector_backend = _hf_backend(
            "detector" if detector == "grounding_dino" else "owlv2", models.get("detector")
        )
        vlm_backend = _hf_backend("vlm", models.get("vlm"))
    if cascade == "cascade":
        box_threshold = getattr(detector_backend, "box_threshold", getattr(detector_backend, "threshold", None))
        if isinstance(box_threshold, (int, float)) and float(box_threshold) >= float(detector_threshold):
            raise ValueError(
                f"the detector {type(detector_backend).__name__} keeps boxes scoring >= "
                f"{box_threshold}, which is not below detector_threshold={detector_threshold}: the "
                f"VLM fallback could never fire for an unsure detection. Lower the detector's box "
                f"threshold (hf_models={{'detector': {{'box_threshold': ...}}}}) or raise detector_threshold."
            )
    if guard_backends or backend_time_budget_s is not None:
        # after the threshold check: the guard does not expose the wrapped backend's attributes
        from talker_rl.tools._guard import GuardedBackend

        budget = {"time_budget_s": backend_time_budget_s}
        depth_backend = GuardedBackend(depth_backend, "depth", **budget)
        detector_backend = GuardedBackend(detector_backend, "detector", **budget)
        vlm_backend = GuardedBackend(vlm_backend, "locator", **budget)

    transforms = [
        KeyframeGate(
            period=period,
            on_gripper_change=on_gripper_change,
            schedule=schedule,
            decision_every=decision_every,
            **time,
        )
    ]
    if episode_seed:
        transforms.append(EpisodeSeed(seed=seed, **time))
    transforms += [
        InstructionParser(max_objects=max_objects),
        GripperProjection(**time),
        DepthEstimation(depth_backend, **time),
    ]
    if cascade in ("cascade", "detector"):
        transforms.append(
            ObjectDetection(detector_backend, max_objects=max_objects, max_matches=max_matches, **time)
        )
        if detector_dropout > 0:
            transforms.append(DetectorDropout(detector_dropout, seed=seed, **time))
        if centroid_noise_px > 0:
            transforms.append(
                CentroidNoise(centroid_noise_px, seed=seed, score_decay_px=noise_score_decay_px, **time)
            )
    if cascade == "cascade":
        transforms.append(
            VLMLocator(vlm_backend, threshold=detector_threshold, max_objects=max_objects, seed=seed, **time)
        )
    elif cascade == "vlm":
        transforms.append(VLMLocator(vlm_backend, max_objects=max_objects, seed=seed, **time))
        if centroid_noise_px > 0:
            transforms.append(
                CentroidNoise(
                    centroid_noise_px,
                    seed=seed,
                    sources=(schema.SOURCE_VLM,),
                    score_decay_px=noise_score_decay_px,
                    **time,
                )
            )
    transforms += [
        DepthSampling(radius=depth_radius),
        SpatialRelations(pixel_dead_zone=pixel_dead_zone, depth_dead_zone=depth_dead_zone),
    ]
    return EvidencePipeline(*transforms)
