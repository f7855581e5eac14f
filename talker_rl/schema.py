"""The TensorDict key contract of talker_rl.

Every env wrapper, transform, policy and loss takes its keys as constructor
arguments; the defaults live here and only here. The VLA keys of torchrl
(:mod:`torchrl.data.vla.schema`) are re-exported unchanged so that talker_rl
data is readable by torchrl's VLA transforms, policies and losses.

Shapes below omit the batch dimensions. ``A`` is the number of arms, ``K`` the
number of task objects (padded with a mask where it varies), ``T`` the number
of tools, ``L`` the prompt length, ``P`` the prompt positions a loss supervises.
"""
from __future__ import annotations

from tensordict.utils import NestedKey
from torchrl.data.vla.schema import (
    ACTION_CHUNK_KEY,
    ACTION_IS_PAD_KEY,
    ACTION_KEY,
    ACTION_TOKENS_KEY,
    IMAGE_KEY,
    INSTRUCTION_KEY,
    OBSERVATION_KEY,
    STATE_KEY,
    VLA_ACTION_KEY,
    validate_vla_tensordict,
)

__all__ = [
    # torchrl VLA schema
    "OBSERVATION_KEY",
    "IMAGE_KEY",
    "STATE_KEY",
    "INSTRUCTION_KEY",
    "ACTION_KEY",
    "VLA_ACTION_KEY",
    "ACTION_CHUNK_KEY",
    "ENSEMBLE_KEY",
    "SEED_TAG_KEY",
    "STEP_TAG_KEY",
    "EXPERT_ACTION_KEY",
    "EXECUTED_ACTION_KEY",
    "ENSEMBLE_PREDICTIONS_KEY",
    "ENSEMBLE_VALID_KEY",
    "ACTION_IS_PAD_KEY",
    "ACTION_TOKENS_KEY",
    "RELATIVE_ACTION_CHUNK_KEY",
    "validate_vla_tensordict",
    # environment outputs
    "DEPTH_KEY",
    "SEGMENTATION_KEY",
    "CAMERA_KEY",
    "INTRINSICS_KEY",
    "EXTRINSICS_KEY",
    "ROBOT_KEY",
    "EEF_POS_KEY",
    "GRIPPER_OPEN_KEY",
    "PRIVILEGED_KEY",
    "OBJECT_POS_KEY",
    "OBJECT_IDS_KEY",
    "OBJECT_NAMES_KEY",
    "SUCCESS_KEY",
    "REWARD_KEY",
    "DONE_KEY",
    "TERMINATED_KEY",
    "TRUNCATED_KEY",
    # evidence
    "EVIDENCE_KEY",
    "KEYFRAME_KEY",
    "GRIPPER_UV_KEY",
    "GRIPPER_VISIBLE_KEY",
    "GRIPPER_DEPTH_KEY",
    "OBJECTS_UV_KEY",
    "OBJECTS_DEPTH_KEY",
    "OBJECTS_SCORE_KEY",
    "OBJECTS_SOURCE_KEY",
    "OBJECTS_MASK_KEY",
    "CAPTION_KEY",
    "TOOL_CALLS_KEY",
    "SOURCE_NONE",
    "SOURCE_DETECTOR",
    "SOURCE_VLM",
    "OBJECT_QUERIES_KEY",
    "OBJECT_DESCRIPTIONS_KEY",
    "LOCATOR_TEXT_KEY",
    "DEPTH_MAP_KEY",
    "OBJECTS_MATCHES_UV_KEY",
    "OBJECTS_MATCHES_SCORE_KEY",
    "OBJECTS_MATCHES_MASK_KEY",
    "STEPS_SINCE_KEYFRAME_KEY",
    "TOOL_TIME_KEY",
    "TOOL_NAMES",
    "RELATIONS_KEY",
    "GRIPPER_OBJECT_OFFSET_KEY",
    "GRIPPER_OBJECT_DEPTH_DIFF_KEY",
    "GRIPPER_OBJECT_RELATION_KEY",
    "OBJECT_OBJECT_OFFSET_KEY",
    "OBJECT_OBJECT_DEPTH_DIFF_KEY",
    "OBJECT_OBJECT_RELATION_KEY",
    "DECISION_KEY",
    "DECISIONS_SINCE_KEYFRAME_KEY",
    "CHUNK_STEP_KEY",
    "KEYFRAME_PENDING_KEY",
    "EPISODE_SEED_KEY",
    "EPISODE_STEP_KEY",
    "TRAJ_IDS_KEY",
    "PROMPT_KEY",
    "INPUT_IDS_KEY",
    "ATTENTION_MASK_KEY",
    "LABELS_KEY",
    "LABEL_MASK_KEY",
    "SEGMENT_IDS_KEY",
    "PROMPT_TRUNCATED_KEY",
    "GENERATED_CAPTION_KEY",
    # GRPO stage
    "ACTION_LOGITS_KEY",
    "TARGET_UV_KEY",
    "ACTION_LOG_PROBS_KEY",
    "REF_LOG_PROBS_KEY",
    "GENERATED_TOKEN_MASK_KEY",
    "ADVANTAGE_KEY",
    "GROUP_ID_KEY",
    "GRPO_KEY",
    "GROUP_REWARD_STD_KEY",
    "ZERO_VARIANCE_GROUP_KEY",
    "TOOL_CALL_PARSED_KEY",
    "FORMAT_OK_KEY",
    "EPISODE_REWARD_KEY",
    "EVIDENCE_READ_KEY",
    # policy-driven tool calls (talker_rl.modules.ToolCallingPolicy)
    "TOOL_CALL_ROOT_KEY",
    "TOOL_CALL_LOGITS_KEY",
    "TOOL_CALL_KEY",
    "TOOL_CALL_LOG_PROB_KEY",
    "TOOL_CALL_COUNT_KEY",
    "REF_TOOL_CALL_LOG_PROB_KEY",
    "TOOL_CALL_MASK_KEY",
    "TOOL_CALL_TEXT_KEY",
    "TOOL_CALL_TARGET_KEY",
    # prompt codes shared by the prompt builder and the losses
    "TEXT_LOGITS_KEY",
    "TEXT_LOGITS_POSITIONS_KEY",
    "SELECTED_TEXT_LOGITS_KEY",
    "SEGMENT_PAD",
    "SEGMENT_INSTRUCTION",
    "SEGMENT_IMAGE",
    "SEGMENT_STATE",
    "SEGMENT_EVIDENCE",
    "SEGMENT_SEPARATOR",
    "SEGMENT_ACTION",
    "SCHEMES",
]

# -- Environment outputs ------------------------------------------------------
#: Metric depth of the evidence camera, float32 ``[1, H, W]``, metres (sim only).
DEPTH_KEY: NestedKey = (OBSERVATION_KEY, "depth")
#: Instance segmentation, int64 ``[1, H, W]``: the MuJoCo body id of the geom
#: seen at each pixel (all geoms of a task object carry the object's body id),
#: ``-1`` where no geom is seen. Privileged, sim only.
SEGMENTATION_KEY: NestedKey = (OBSERVATION_KEY, "segmentation")
CAMERA_KEY: NestedKey = "camera"
#: Pinhole intrinsics K, float32 ``[3, 3]``, pixels, OpenCV convention (pixel
#: centres at integer coordinates, u = column, v = row of the upright image).
INTRINSICS_KEY: NestedKey = (CAMERA_KEY, "intrinsics")
#: World -> camera transform, float32 ``[4, 4]``, OpenCV axes (x right, y down,
#: z forward).
EXTRINSICS_KEY: NestedKey = (CAMERA_KEY, "extrinsics")
ROBOT_KEY: NestedKey = "robot"
#: End-effector world positions, float32 ``[A, 3]``, one row per arm.
EEF_POS_KEY: NestedKey = (ROBOT_KEY, "eef_pos")
#: Gripper open state per arm, bool ``[A]``.
GRIPPER_OPEN_KEY: NestedKey = (ROBOT_KEY, "gripper_open")
PRIVILEGED_KEY: NestedKey = "privileged"
#: Task objects' world positions, float32 ``[K, 3]``.
OBJECT_POS_KEY: NestedKey = (PRIVILEGED_KEY, "object_pos")
#: Task objects' instance ids in the segmentation, int64 ``[P]``.
OBJECT_IDS_KEY: NestedKey = (PRIVILEGED_KEY, "object_ids")
#: Task objects' names, one str per slot (NonTensorStack ``[K]``), aligned with
#: the ids. Kept at the root rather than under ``"privileged"``: torchrl 0.14.1's
#: ParallelEnv turns a sub-tensordict holding non-tensor data into a lazy stack
#: that its step_mdp cannot copy (``'TensorDict' object has no attribute 'stack_dim'``).
OBJECT_NAMES_KEY: NestedKey = "object_names"
#: Sparse task success, bool ``[1]`` (read under ``"next"`` after a step).
SUCCESS_KEY: NestedKey = "success"
REWARD_KEY: NestedKey = "reward"
DONE_KEY: NestedKey = "done"
TERMINATED_KEY: NestedKey = "terminated"
TRUNCATED_KEY: NestedKey = "truncated"

# -- Evidence (written by talker_rl.transforms) -------------------------------
EVIDENCE_KEY: NestedKey = "evidence"
#: Tools ran this step, bool ``[1]``.
KEYFRAME_KEY: NestedKey = (EVIDENCE_KEY, "keyframe")
#: Gripper pixel per arm, float32 ``[A, 2]`` (u = column, v = row).
GRIPPER_UV_KEY: NestedKey = (EVIDENCE_KEY, "gripper", "uv")
#: Gripper in front of the camera and inside the image, bool ``[A]``.
GRIPPER_VISIBLE_KEY: NestedKey = (EVIDENCE_KEY, "gripper", "visible")
#: Normalised relative depth at the gripper, float32 ``[A]``, 1 = near.
GRIPPER_DEPTH_KEY: NestedKey = (EVIDENCE_KEY, "gripper", "depth")
#: Object centroids, float32 ``[K, 2]``.
OBJECTS_UV_KEY: NestedKey = (EVIDENCE_KEY, "objects", "uv")
#: Normalised relative depth at the objects, float32 ``[K]``.
OBJECTS_DEPTH_KEY: NestedKey = (EVIDENCE_KEY, "objects", "depth")
#: Localisation confidence in [0, 1], float32 ``[K]``.
OBJECTS_SCORE_KEY: NestedKey = (EVIDENCE_KEY, "objects", "score")
#: Which tool localised the object, int64 ``[P]`` (see ``SOURCE_*``).
OBJECTS_SOURCE_KEY: NestedKey = (EVIDENCE_KEY, "objects", "source")
#: Object slot in use, bool ``[K]``.
OBJECTS_MASK_KEY: NestedKey = (EVIDENCE_KEY, "objects", "mask")
#: ``"<spatial>...</spatial>"`` or ``""`` where nothing is injected (NonTensor).
#: At the root, not under ``"evidence"``, for the ParallelEnv reason given at
#: ``OBJECT_NAMES_KEY``: a string inside a sub-tensordict that also holds
#: tensors breaks torchrl 0.14.1's step_mdp.
CAPTION_KEY: NestedKey = "caption"
#: Cumulative calls per tool this episode, int64 ``[T]``.
TOOL_CALLS_KEY: NestedKey = (EVIDENCE_KEY, "tool_calls")

#: Source codes of ``OBJECTS_SOURCE_KEY``.
SOURCE_NONE: int = 0
SOURCE_DETECTOR: int = 1
SOURCE_VLM: int = 2


# -- Evidence transforms: queries, VLM answers, depth map, matches, timing, relations ---
#: Object queries parsed from the instruction, one str per slot (NonTensorStack
#: ``[K]``), ``""`` in unused slots. Target first, then destination, then landmarks.
OBJECT_QUERIES_KEY: NestedKey = "object_queries"
#: Qualitative location given by the VLM locator per slot (NonTensorStack
#: ``[K]``), ``""`` where it gave coordinates, abstained or was not asked.
OBJECT_DESCRIPTIONS_KEY: NestedKey = "object_descriptions"
#: The VLM locator's raw answer per slot (NonTensorStack ``[K]``), kept for
#: diagnosis of abstentions (malformed, truncated or out-of-image answers).
LOCATOR_TEXT_KEY: NestedKey = "object_locator_text"
#: Normalised relative depth map, float32 ``[1, H, W]`` in ``[0, 1]``, 1 = near.
DEPTH_MAP_KEY: NestedKey = (EVIDENCE_KEY, "depth_map")
#: Every match of each query, best first, float32 ``[K, M, 2]`` (NaN where unused).
OBJECTS_MATCHES_UV_KEY: NestedKey = (EVIDENCE_KEY, "objects", "matches_uv")
#: Scores of the matches, float32 ``[K, M]`` (0 where unused).
OBJECTS_MATCHES_SCORE_KEY: NestedKey = (EVIDENCE_KEY, "objects", "matches_score")
#: Match used, bool ``[K, M]``.
OBJECTS_MATCHES_MASK_KEY: NestedKey = (EVIDENCE_KEY, "objects", "matches_mask")
#: Steps since the last keyframe, int64 ``[1]`` (0 on a keyframe).
STEPS_SINCE_KEYFRAME_KEY: NestedKey = (EVIDENCE_KEY, "steps_since_keyframe")
#: Cumulative wall time per tool this episode, float32 ``[T]``, seconds.
TOOL_TIME_KEY: NestedKey = (EVIDENCE_KEY, "tool_time")
#: Tool order of ``schema.TOOL_CALLS_KEY`` and :data:`TOOL_TIME_KEY`.
TOOL_NAMES: tuple[str, ...] = ("depth", "detector", "vlm")

RELATIONS_KEY: NestedKey = (EVIDENCE_KEY, "relations")
#: Object minus gripper pixel offset ``(du, dv)``, float32 ``[A, K, 2]``.
GRIPPER_OBJECT_OFFSET_KEY: NestedKey = (EVIDENCE_KEY, "relations", "gripper_object_offset")
#: Object minus gripper relative depth, float32 ``[A, K]`` (> 0: object nearer).
GRIPPER_OBJECT_DEPTH_DIFF_KEY: NestedKey = (
    EVIDENCE_KEY,
    "relations",
    "gripper_object_depth_diff",
)
#: Qualitative relation of each object to each gripper, int64 ``[A, K, 3]``
#: (horizontal, vertical, depth codes of :mod:`talker_rl.transforms._relations`).
GRIPPER_OBJECT_RELATION_KEY: NestedKey = (EVIDENCE_KEY, "relations", "gripper_object")
#: Object ``i`` minus object ``j`` pixel offset, float32 ``[K, K, 2]``.
OBJECT_OBJECT_OFFSET_KEY: NestedKey = (EVIDENCE_KEY, "relations", "object_object_offset")
#: Object ``i`` minus object ``j`` relative depth, float32 ``[K, K]``.
OBJECT_OBJECT_DEPTH_DIFF_KEY: NestedKey = (
    EVIDENCE_KEY,
    "relations",
    "object_object_depth_diff",
)
#: Qualitative relation of object ``i`` to object ``j``, int64 ``[K, K, 3]``.
OBJECT_OBJECT_RELATION_KEY: NestedKey = (EVIDENCE_KEY, "relations", "object_object")

# -- Gate and seed state (read from the previous step, written for the next) ---
#: This step is a decision step of a policy acting in chunks of ``H``
#: (``KeyframeGate(decision_every=H)``), bool ``[1]``; every step when ``H = 1``.
#: Keyframes fall on decision steps only.
DECISION_KEY: NestedKey = (EVIDENCE_KEY, "decision")
#: Decisions since the last keyframe, int64 ``[1]`` (0 on a keyframe).
DECISIONS_SINCE_KEYFRAME_KEY: NestedKey = (EVIDENCE_KEY, "decisions_since_keyframe")
#: Steps since the last decision step, int64 ``[1]`` in ``[0, H)``.
CHUNK_STEP_KEY: NestedKey = (EVIDENCE_KEY, "chunk_step")
#: A trigger (gripper change, request) seen since the last decision, bool
#: ``[1]``: the next decision step is a keyframe.
KEYFRAME_PENDING_KEY: NestedKey = (EVIDENCE_KEY, "keyframe_pending")
#: Seed of the episode, int64 ``[1]``, written at reset by
#: :class:`~talker_rl.transforms.EpisodeSeed`; random transforms draw from
#: (episode seed, episode step, their own seed).
EPISODE_SEED_KEY: NestedKey = (EVIDENCE_KEY, "episode_seed")
#: Steps since the reset, int64 ``[1]`` (0 at the reset).
EPISODE_STEP_KEY: NestedKey = (EVIDENCE_KEY, "episode_step")
#: Trajectory ids written by torchrl collectors, a ``traj_key`` for forward's time mode.
TRAJ_IDS_KEY: NestedKey = ("collector", "traj_ids")


# -- Policy prompts (talker_rl.modules) ------------------------------------
PROMPT_KEY: NestedKey = "prompt"
#: Token ids of the prompt, int64 ``[L]``: text ids for the instruction, the
#: evidence and the separator, placeholder ids (``<image>``, ``<state>``,
#: ``<action>``) where the policy inserts image, proprio and action-query
#: embeddings.
INPUT_IDS_KEY: NestedKey = (PROMPT_KEY, "input_ids")
#: Real token (``True``) or left padding (``False``), bool ``[L]``.
ATTENTION_MASK_KEY: NestedKey = (PROMPT_KEY, "attention_mask")
#: Target of each position, int64 ``[L]``: the text id at text positions
#: (predicted from the previous position), the action bin in
#: ``[0, num_bins)`` at action positions (predicted by the action query at
#: that position), ``-100`` where a position has no target.
LABELS_KEY: NestedKey = (PROMPT_KEY, "labels")
#: Supervised position of the scheme, bool ``[L]``.
LABEL_MASK_KEY: NestedKey = (PROMPT_KEY, "label_mask")
#: Segment code of each position, int64 ``[L]`` (``SEGMENT_*`` constants of
#: :mod:`talker_rl.modules`).
SEGMENT_IDS_KEY: NestedKey = (PROMPT_KEY, "segment_ids")
#: Caption tokens dropped to fit the context budget, int64 ``[1]`` (0 when
#: nothing was cut).
PROMPT_TRUNCATED_KEY: NestedKey = (PROMPT_KEY, "truncated_tokens")
#: Evidence written by the policy itself in ``evidence="generate"`` mode
#: (Gen-CoT), str (NonTensor). Kept at the root, like every string of the
#: schema (torchrl 0.14.1's ParallelEnv cannot copy strings in sub-tensordicts).
GENERATED_CAPTION_KEY: NestedKey = "generated_caption"
#: Next-token logits of every prompt position, float ``[L, vocab]`` (position
#: ``i`` predicts the token at ``i + 1``), written by a policy's teacher-forced
#: pass (``InContextVLA(..., logits_only=True)``) and read by
#: :class:`~talker_rl.objectives.MaskedBCLoss`.
TEXT_LOGITS_KEY: NestedKey = (PROMPT_KEY, "text_logits")
#: The prompt positions whose next-token logits a loss needs, int64 ``[P]``
#: (ascending; a row with fewer repeats position 0), written by
#: :class:`~talker_rl.objectives.MaskedBCLoss` before its teacher-forced pass:
#: a policy that reads it writes :data:`SELECTED_TEXT_LOGITS_KEY` instead of
#: :data:`TEXT_LOGITS_KEY`, the LM head applied at ``P`` positions, not ``L``.
TEXT_LOGITS_POSITIONS_KEY: NestedKey = (PROMPT_KEY, "text_logits_positions")
#: Next-token logits at :data:`TEXT_LOGITS_POSITIONS_KEY`, float ``[P, vocab]``.
SELECTED_TEXT_LOGITS_KEY: NestedKey = (PROMPT_KEY, "selected_text_logits")
#: Segment codes of ``SEGMENT_IDS_KEY`` (shared by the prompt builder and the
#: losses, which never import the policy package).
SEGMENT_PAD: int = 0
SEGMENT_INSTRUCTION: int = 1
SEGMENT_IMAGE: int = 2
SEGMENT_STATE: int = 3
SEGMENT_EVIDENCE: int = 4
SEGMENT_SEPARATOR: int = 5
SEGMENT_ACTION: int = 6
#: The three supervision schemes of the paper's ablation, (c), (b), (a).
SCHEMES: tuple[str, ...] = ("inject-action-only", "inject-supervise-text", "generate")


# -- temporal ensembling (talker_rl.transforms.TemporalEnsembling) ----------
ENSEMBLE_KEY: NestedKey = "temporal_ensemble"
#: The action chunks of the last ``H`` decisions, aligned to the current env
#: step, float ``[H, H, A]``: entry ``[age, t]`` is what the decision ``age``
#: steps ago predicted for step ``now + t`` (an observation, carried by ``step_mdp``).
ENSEMBLE_PREDICTIONS_KEY: NestedKey = (ENSEMBLE_KEY, "predictions")
#: Which entries of ``ENSEMBLE_PREDICTIONS_KEY`` hold a prediction, bool ``[H, H]``.
ENSEMBLE_VALID_KEY: NestedKey = (ENSEMBLE_KEY, "valid")


# -- relative actions (talker_rl.modules.RelativeActionChunk) -----------------
#: The action chunk relative to the state at its first step, float ``[H, A]``:
#: ``(chunk - state) / scale`` on the relative dimensions (clamped to the
#: action bounds), the chunk itself on the others; what the policy's action
#: tokens encode when it is built with ``relative_action_dims``.
RELATIVE_ACTION_CHUNK_KEY: NestedKey = ("relative_action", "chunk")


# -- seeded collection (talker_rl.collectors) -------------------------------
#: Observation entry of ``ScheduledSeeds``, int64 ``[1]``: the episode's seed (``-1``: a filler episode).
SEED_TAG_KEY: NestedKey = "scheduled_seed"
#: Observation entry of ``ScheduledSeeds``, int64 ``[1]``: steps since the episode's reset.
STEP_TAG_KEY: NestedKey = "scheduled_step"
#: Observation entry of ``ExpertAction``: the scripted expert's next action (also where ``PerturbedExpert``
#: keeps the expert's own action before ``relabel`` makes it the stored ``"action"``).
EXPERT_ACTION_KEY: NestedKey = "expert_action"
#: The action a ``PerturbedExpert`` rollout executed (expert action plus noise), after ``relabel``.
EXECUTED_ACTION_KEY: NestedKey = "executed_action"


# -- GRPO stage (talker_rl.objectives.GRPOLoss) ----------------------------
#: Action-token logits a token policy writes, float ``[H, A, V]`` (torchrl's
#: ``VLAWrapperBase`` convention); any policy read by the losses writes them here.
ACTION_LOGITS_KEY: NestedKey = (VLA_ACTION_KEY, "logits")
#: The policy's estimate of the named object's pixel (auxiliary target head,
#: ``InContextVLA(target_head=True)``), float ``[2]``: ``(u, v)`` normalised to
#: ``[-1, 1]`` over the image's width and height (``2 * u / W - 1``).
TARGET_UV_KEY: NestedKey = (VLA_ACTION_KEY, "target_uv")
#: Per-token log-probs of the sampled action tokens under the behaviour
#: policy, float ``[H, A]`` (written at sampling time, torchrl's convention).
ACTION_LOG_PROBS_KEY: NestedKey = (VLA_ACTION_KEY, "log_probs")
#: The same tokens' log-probs under the frozen reference (SFT) policy, float ``[H, A]``.
REF_LOG_PROBS_KEY: NestedKey = (VLA_ACTION_KEY, "ref_log_probs")
#: Tokens the policy produced and that enter the GRPO ratio, bool ``[H, A]``
#: (optional; without it every token of a non-padded chunk step counts).
GENERATED_TOKEN_MASK_KEY: NestedKey = (VLA_ACTION_KEY, "generated_mask")
#: Group-relative advantage of the trajectory a decision belongs to, float ``[1]``.
ADVANTAGE_KEY: NestedKey = "advantage"
#: Group of a trajectory (rollouts from one instruction and initial state), int64 ``[1]``.
GROUP_ID_KEY: NestedKey = "group_id"
GRPO_KEY: NestedKey = "grpo"
#: Sample standard deviation of the rewards of the row's group, float ``[1]``.
GROUP_REWARD_STD_KEY: NestedKey = (GRPO_KEY, "group_reward_std")
#: The row's group has all-equal rewards (advantage 0), bool ``[1]``.
ZERO_VARIANCE_GROUP_KEY: NestedKey = (GRPO_KEY, "zero_variance_group")
#: The tool call the policy emitted this step parsed (or none was emitted), bool ``[1]``.
TOOL_CALL_PARSED_KEY: NestedKey = (EVIDENCE_KEY, "tool_call_parsed")
#: Every tool call of the episode so far parsed, bool ``[1]`` (state of
#: :class:`~talker_rl.transforms.SparseTaskReward`, the format term of Eq. 5).
FORMAT_OK_KEY: NestedKey = (EVIDENCE_KEY, "format_ok")
#: Running sum of the episode's reward, float ``[1]`` (torchrl ``RewardSum``'s default key): an
#: observation, so it survives an episode that ends inside an action chunk (the group env's outer step
#: then carries the last executed step's observations, not its reward).
EPISODE_REWARD_KEY: NestedKey = "episode_reward"
#: Written by :class:`~talker_rl.evaluation.EvalPolicy` at every decision: the
#: policy read (or wrote) non-empty evidence, bool ``[1]``.
EVIDENCE_READ_KEY: NestedKey = ("eval", "evidence_read")


# -- Policy-driven tool calls (InContextVLA(tool_calls=True), ToolCallingPolicy) ---
TOOL_CALL_ROOT_KEY: NestedKey = "tool_call"
#: Logits of the policy's call decision, float ``[2]`` (index 0: act directly,
#: 1: call the evidence tools first), computed from the prompt positions
#: before the evidence segment (the decision cannot see the caption it asks for).
TOOL_CALL_LOGITS_KEY: NestedKey = (TOOL_CALL_ROOT_KEY, "logits")
#: The call token the policy emitted, int64 ``[]`` per row (0 or 1): greedy
#: under ``InteractionType.DETERMINISTIC``, sampled under ``RANDOM``.
TOOL_CALL_KEY: NestedKey = (TOOL_CALL_ROOT_KEY, "token")
#: Log-probability of that call token under the behaviour policy, float ``[]`` per row.
TOOL_CALL_LOG_PROB_KEY: NestedKey = (TOOL_CALL_ROOT_KEY, "log_prob")
#: Evidence-tool invocations at this decision, int64 ``[]`` per row (0 or 1 in
#: the single-call-token form: 1 where the policy called, or where the
#: heuristic keyframe gate forced the tools); sum it over an episode for the
#: paper's tool calls per episode.
TOOL_CALL_COUNT_KEY: NestedKey = (TOOL_CALL_ROOT_KEY, "count")
#: The same call token's log-probability under the frozen reference (SFT) policy, float ``[]`` per row.
REF_TOOL_CALL_LOG_PROB_KEY: NestedKey = (TOOL_CALL_ROOT_KEY, "ref_log_prob")
#: The call decision enters the GRPO ratio and KL, bool ``[]`` per row (optional; without it every
#: stored call token enters).
TOOL_CALL_MASK_KEY: NestedKey = (TOOL_CALL_ROOT_KEY, "mask")
#: A tool call written as text in the schema ``<call>{"tool": "locate", "objects": [...]}</call>``, str
#: per row, ``""`` when the policy acts directly. At the root (strings in a sub-tensordict that holds
#: tensors break torchrl 0.14.1's ParallelEnv, see ``OBJECT_NAMES_KEY``).
TOOL_CALL_TEXT_KEY: NestedKey = "tool_call_text"
#: SFT label of the call decision, bool ``[1]``: the demo step's stored caption is non-empty (the tools ran
#: there), written by :class:`~talker_rl.modules.CallTargetFromCaption` for ``train-sft --call-coef``.
TOOL_CALL_TARGET_KEY: NestedKey = (TOOL_CALL_ROOT_KEY, "target")
