"""The whole evidence pipeline in one call."""
from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any, Literal

from torchrl.envs.transforms import Compose

from talker_rl.transforms._depth import DepthEstimation, DepthSampling
from talker_rl import schema
from talker_rl.transforms._detection import ObjectDetection, VLMLocator
from talker_rl.transforms._gating import KeyframeGate
from talker_rl.transforms._geometry import GripperProjection
from talker_rl.transforms._language import InstructionParser
from talker_rl.transforms._relations import SpatialRelations
from talker_rl.transforms._robustness import CentroidNoise, DetectorDropout

__all__ = ["make_evidence_pipeline"]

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
    detector: str = "grounding_dino",
    hf_models: Mapping[str, Any] | None = None,
    seed: int | None = 0,
) -> Compose:
    """The evidence pipeline of the method as one :class:`~torchrl.envs.Compose`.

    In order::

        KeyframeGate -> InstructionParser -> GripperProjection -> DepthEstimation
        -> ObjectDetection [-> DetectorDropout] [-> CentroidNoise] -> VLMLocator (fallback)
        -> DepthSampling -> SpatialRelations

    (detection before depth sampling, so that objects get their depth). Use it
    to wrap any env of the key contract (``TransformedEnv(env, pipeline)``),
    or call it on a TensorDict to annotate stored data: a replay-buffer sample
    or a trajectory with batch dims ``[T]`` (``[*B, T]``), the last dim read as
    time (see :class:`KeyframeGate` and the carry-forward of the tools).

    With ``backend="oracle"`` the tools are the simulator oracles
    (:class:`~talker_rl.tools.SimDepth`, :class:`~talker_rl.tools.SegmentationOracle`,
    :class:`~talker_rl.tools.ScriptedVLM`); with ``"hf"`` the transformers models
    (:class:`~talker_rl.tools.TransformersDepth`,
    :class:`~talker_rl.tools.GroundingDINODetector` or
    :class:`~talker_rl.tools.OWLv2Detector`,
    :class:`~talker_rl.tools.TransformersVLMLocator`), imported only then.

    Keyword Args:
        backend (Literal["oracle", "hf"]): which tools. Default ``"oracle"``.
        period (int | None): keyframe period. Default 10.
        on_gripper_change (bool): keyframe on gripper open/close. Default True.
        max_objects (int): object slots ``K``. Default 4.
        max_matches (int): detector matches kept per slot. Default 4.
        detector_threshold (float): VLM fallback below this detector score. Default 0.3.
        cascade (Literal["cascade", "detector", "vlm"]): the perception
            configuration of the paper's cascade table: detector then VLM
            fallback, detector only, or VLM only. Default ``"cascade"``.
        detector_dropout (float): simulated detector failure rate per keyframe.
        centroid_noise_px (float): Gaussian noise on detector centroids (pixels).
        noise_score_decay_px (float | None): joint confidence drop of the noise
            (see :class:`CentroidNoise`). Default None.
        depth_radius (int): patch radius of the depth samples. Default 1.
        pixel_dead_zone, depth_dead_zone (float): of the qualitative relations.
        vlm_noise_px, vlm_describe_prob (float): the oracle VLM's pixel noise
            and probability of a qualitative answer.
        detector (str): with ``"hf"``: ``"grounding_dino"`` or ``"owlv2"``.
        hf_models (Mapping[str, Any] | None): with ``"hf"``, per role
            (``"depth"``, ``"detector"``, ``"vlm"``) a model id or local dir
            (str), a dict of constructor kwargs, or a built backend. Missing
            roles use the classes' default checkpoints.
        seed (int | None): seed of the dropout, the noise and the oracle VLM.

    Returns:
        The :class:`~torchrl.envs.Compose`.

    Raises:
        ValueError: for an unknown ``backend``, ``cascade`` or ``detector``, or
            out-of-range options (from the transforms).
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
    """
    if backend not in ("oracle", "hf"):
        raise ValueError(f"backend must be 'oracle' or 'hf', got {backend!r}.")
    if cascade not in ("cascade", "detector", "vlm"):
        raise ValueError(f"cascade must be 'cascade', 'detector' or 'vlm', got {cascade!r}.")
    if detector not in ("grounding_dino", "owlv2"):
        raise ValueError(f"detector must be 'grounding_dino' or 'owlv2', got {detector!r}.")
    if backend == "oracle":
        from talker_rl.tools._oracle import ScriptedVLM, SegmentationOracle, SimDepth

        depth_backend = SimDepth()
        detector_backend = SegmentationOracle()
        vlm_backend = ScriptedVLM(noise_px=vlm_noise_px, describe_prob=vlm_describe_prob, seed=seed)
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

    transforms = [
        KeyframeGate(period=period, on_gripper_change=on_gripper_change),
        InstructionParser(max_objects=max_objects),
        GripperProjection(),
        DepthEstimation(depth_backend),
    ]
    if cascade in ("cascade", "detector"):
        transforms.append(ObjectDetection(detector_backend, max_objects=max_objects, max_matches=max_matches))
        if detector_dropout > 0:
            transforms.append(DetectorDropout(detector_dropout, seed=seed))
        if centroid_noise_px > 0:
            transforms.append(
                CentroidNoise(centroid_noise_px, seed=seed, score_decay_px=noise_score_decay_px)
            )
    if cascade == "cascade":
        transforms.append(VLMLocator(vlm_backend, threshold=detector_threshold, max_objects=max_objects))
    elif cascade == "vlm":
        transforms.append(VLMLocator(vlm_backend, max_objects=max_objects))
        if centroid_noise_px > 0:
            transforms.append(
                CentroidNoise(
                    centroid_noise_px,
                    seed=seed,
                    sources=(schema.SOURCE_VLM,),
                    score_decay_px=noise_score_decay_px,
                )
            )
    transforms += [
        DepthSampling(radius=depth_radius),
        SpatialRelations(pixel_dead_zone=pixel_dead_zone, depth_dead_zone=depth_dead_zone),
    ]
    return Compose(*transforms)
