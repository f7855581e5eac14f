"""KeyframeGate: when the evidence tools run, aligned with the policy's decisions."""
from __future__ import annotations

from typing import Literal

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite

from talker_rl import schema
from talker_rl.transforms._base import (
    _check_batch,
    _numpy,
    _EvidenceTransform,
    _get_many,
    _leaf_spec,
    _require,
    _reset_rows,
    _set_many,
    _set_spec,
    _spec_shape,
    _store,
)

__all__ = ["KeyframeGate", "GATING_SCHEDULES"]

#: The paper's gating sweep, each adding a trigger to the previous one:
#: the first decision only; + gripper open/close changes; + every ``period``
#: decisions; every decision.
GATING_SCHEDULES: tuple[str, ...] = ("initial", "gripper_change", "periodic", "every_decision")


# batches up to this many rows step on Python numbers (see KeyframeGate._step_small)
_SMALL_BATCH = 8
_STATE_DTYPES = (torch.int64, torch.int64, torch.int64, torch.bool)


def _flat(rows, n: int) -> list:
    """The ``n`` leaves of a nested ``tolist()`` of ``[*B, 1]`` values, in row order."""
    while n and isinstance(rows[0], list):
        rows = [x for row in rows for x in row]
    return rows


_SMALL_DTYPES = frozenset((torch.bool, torch.float32, torch.float64, torch.int64, torch.int32, torch.uint8))


def _small_rows(value, batch_size: torch.Size) -> list | None:
    """A ``[*B, A]`` CPU tensor as ``n`` lists of ``A`` Python numbers (None: not one)."""
    dims = len(batch_size)
    if type(value) is not torch.Tensor or not value.is_cpu or value.dim() != dims + 1:
        return None
    if value.dtype not in _SMALL_DTYPES or (dims and value.shape[:dims] != batch_size) or value.numel() == 0:
        return None
    rows = value.tolist()
    for _ in range(dims - 1):
        rows = [r for row in rows for r in row]
    return rows if dims else [rows]


class KeyframeGate(_EvidenceTransform):
    """Marks the steps at which the evidence tools run: keyframes, on decision steps.

    A policy acting in chunks of ``H`` actions reads its prompt (and so the
    evidence) every ``H`` steps: the *decision steps*, 0, H, 2H, ... of each
    episode (``decision_every=H``; every step when 1). Keyframes fall on
    decision steps only, so every keyframe's evidence is read by a decision.
    A decision step is a keyframe when

    * it is the first of the episode (``initial``);
    * a gripper opened or closed since the previous step, including at any
      step inside the last chunk (``on_gripper_change``): the change makes the
      *next* decision a keyframe;
    * ``period`` decisions have passed since the last keyframe (the periodic
      check counts decisions, not steps);
    * the policy asked for fresh evidence (``request_key`` set in a step's
      input, e.g. by a policy that learnt when to call the tools).

    Writes (all ``[*B, 1]``)::

        ("evidence", "keyframe")                  bool   the tools run
        ("evidence", "decision")                  bool   a decision step
        ("evidence", "steps_since_keyframe")      int64  0 on a keyframe
        ("evidence", "decisions_since_keyframe")  int64  0 on a keyframe
        ("evidence", "chunk_step")                int64  steps since the last decision
        ("evidence", "keyframe_pending")          bool   a trigger waits for the next decision

    The four last entries are the gate's state: an env step reads them (and
    the previous gripper state, from the step's input) from the input
    TensorDict and writes the next ones, like :class:`~torchrl.envs.StepCounter`.
    They are declared in the observation spec, so ``step_mdp`` carries them,
    and ``"_reset"`` masks restart exactly the rows they mark. A step whose
    input lacks the state (a TensorDict built by hand, the first row of stored
    data) starts an episode there.

    ``forward`` (replay-buffer samples, stored data): in row mode (default)
    each row is read alone, as the first step of its episode (a keyframe when
    ``initial``); with ``time_dim`` (the batch dim that is time) or
    ``traj_key`` (trajectory ids, e.g. ``("collector", "traj_ids")``) the same
    update rule runs along time, restarting after ``("next", "done")`` rows,
    where the trajectory id changes and at the first row of each series.

    Keyword Args:
        period (int | None): a keyframe at the latest every ``period``
            decisions; None disables the periodic trigger. Default 10.
        on_gripper_change (bool): see above. Default True.
        initial (bool): the first step of each episode is a keyframe. Default True.
        decision_every (int): the policy's chunk length ``H``: decisions at
            steps 0, H, 2H, ... of an episode. Use 1 when chunks are executed
            inside one env step (a chunking env transform) or the policy acts
            every step. Default 1.
        schedule (str | None): one of :data:`GATING_SCHEDULES`, the paper's
            gating sweep; it sets ``initial``, ``on_gripper_change`` and
            ``period`` (``"every_decision"``: ``period=1``; ``"periodic"``
            keeps ``period``). Default None (use the three arguments).
        request_key (NestedKey | None): optional bool ``[*B, 1]`` request in a
            step's input. Default None.
        time_dim (int | None), traj_key (NestedKey | None): forward's time mode.
        keyframe_key, decision_key, steps_key, decisions_key, chunk_step_key,
        pending_key (NestedKey): outputs, defaults from :mod:`talker_rl.schema`.
        gripper_open_key (NestedKey): the env's gripper state ``[*B, A]``.

    Raises:
        ValueError: ``period`` below 1, ``decision_every`` below 1, an unknown
            ``schedule``, or a step whose input and output batch sizes differ.
        KeyError: when ``on_gripper_change`` is set and the gripper state is
            missing from the data or the env's spec.

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from talker_rl.testing import PointTabletopEnv
        >>> from talker_rl.transforms import KeyframeGate
        >>> def policy(td):  # stays still, gripper open
        ...     return td.set("action", torch.tensor([0.0, 0.0, 0.0, -1.0]))
        >>> env = TransformedEnv(PointTabletopEnv(image_size=32), KeyframeGate(period=3))
        >>> _ = env.set_seed(0)
        >>> rollout = env.rollout(7, policy)
        >>> print(rollout["evidence", "keyframe"].squeeze(-1).tolist())
        [True, False, False, True, False, False, True]
        >>> gate = KeyframeGate(period=2, decision_every=4)  # chunks of 4, a keyframe every 2nd decision
        >>> env = TransformedEnv(PointTabletopEnv(image_size=32), gate)
        >>> rollout = env.rollout(17, policy)
        >>> print([t for t, k in enumerate(rollout["evidence", "keyframe"].squeeze(-1).tolist()) if k])
        [0, 8, 16]
    """

    def __init__(
        self,
        *,
        period: int | None = 10,
        on_gripper_change: bool = True,
        initial: bool = True,
        decision_every: int = 1,
        schedule: Literal["initial", "gripper_change", "periodic", "every_decision"] | None = None,
        request_key: NestedKey | None = None,
        time_dim: int | None = None,
        traj_key: NestedKey | None = None,
        keyframe_key: NestedKey = schema.KEYFRAME_KEY,
        decision_key: NestedKey = schema.DECISION_KEY,
        steps_key: NestedKey = schema.STEPS_SINCE_KEYFRAME_KEY,
        decisions_key: NestedKey = schema.DECISIONS_SINCE_KEYFRAME_KEY,
        chunk_step_key: NestedKey = schema.CHUNK_STEP_KEY,
        pending_key: NestedKey = schema.KEYFRAME_PENDING_KEY,
        gripper_open_key: NestedKey = schema.GRIPPER_OPEN_KEY,
    ) -> None:
        if schedule is not None:
            if schedule not in GATING_SCHEDULES:
                raise ValueError(f"schedule must be one of {list(GATING_SCHEDULES)} or None, got {schedule!r}.")
            initial = True
            on_gripper_change = schedule != "initial"
            if schedule in ("initial", "gripper_change"):
                period = None
            elif schedule == "every_decision":
                period = 1
        if period is not None and int(period) < 1:
            raise ValueError(f"period must be >= 1 or None, got {period}.")
        if int(decision_every) < 1:
            raise ValueError(
                f"decision_every must be >= 1 (the policy's chunk length), got {decision_every}."
            )
        in_keys = [gripper_open_key] if on_gripper_change else []
        self._state_keys = (steps_key, decisions_key, chunk_step_key, pending_key)
        super().__init__(
            in_keys=in_keys,
            out_keys=[keyframe_key, decision_key, *self._state_keys],
            time_dim=time_dim,
            traj_key=traj_key,
        )
        self.period = None if period is None else int(period)
        self.on_gripper_change = bool(on_gripper_change)
        self.initial = bool(initial)
        self.decision_every = int(decision_every)
        self.schedule = schedule
        self.request_key = request_key
        self.keyframe_key = keyframe_key
        self.decision_key = decision_key
        self.steps_key = steps_key
        self.decisions_key = decisions_key
        self.chunk_step_key = chunk_step_key
        self.pending_key = pending_key
        self.gripper_open_key = gripper_open_key

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        if self.on_gripper_change:
            _spec_shape(self, observation_spec, self.gripper_open_key, "gripper_open_key")
        for key in (self.keyframe_key, self.decision_key, self.pending_key):
            _set_spec(observation_spec, key, _leaf_spec(observation_spec, (1,), torch.bool))
        for key in (self.steps_key, self.decisions_key, self.chunk_step_key):
            _set_spec(observation_spec, key, _leaf_spec(observation_spec, (1,), torch.int64))
        return observation_spec

    def restart(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``tensordict`` without the gate's state: the env step that reads it starts a new
        decision timeline, as the first step of an episode does (a decision step, a keyframe
        when ``initial``; the decision steps after it fall every ``decision_every`` steps).

        For steps that the policy does not take, such as the no-op wait after a reset
        (:class:`~talker_rl.evaluation.WaitSteps` calls it before the last one): the
        policy's first decision reads the observation after the wait, and that observation
        gets fresh evidence. Other entries, the tool counters included, are kept.

        Args:
            tensordict (TensorDictBase): the input of the next env step (not modified).

        Returns:
            A shallow copy without the four state entries.

        Examples:
            >>> import torch
            >>> from torchrl.envs import TransformedEnv
            >>> from talker_rl.testing import PointTabletopEnv
            >>> from talker_rl.transforms import KeyframeGate
            >>> gate = KeyframeGate(period=None, decision_every=4)
            >>> env = TransformedEnv(PointTabletopEnv(image_size=16), gate)
            >>> td = env.reset().set("action", torch.tensor([0.0, 0.0, 0.0, -1.0]))
            >>> td = env.step_mdp(env.step(td))  # step 1: inside the first chunk
            >>> print(bool(td["evidence", "decision"]), int(td["evidence", "chunk_step"]))
            False 1
            >>> out = env.step(gate.restart(td))["next"]  # step 2 starts a new timeline
            >>> print(bool(out["evidence", "decision"]), bool(out["evidence", "keyframe"]))
            True True
        """
        return tensordict.exclude(*self._state_keys)

    # -- inputs (flat numpy rows: the gate runs on every env step, numpy is cheaper
    # than torch for a handful of numbers) -----------------------------------------
    def _gripper(self, td: TensorDictBase | None, required: bool) -> np.ndarray | None:
        if not self.on_gripper_change or td is None:
            return None
        if required:
            value = _require(self, td, self.gripper_open_key, "gripper_open_key")
        else:
            value = td.get(self.gripper_open_key, None)
            if not isinstance(value, torch.Tensor) or value.shape[: td.batch_dims] != td.batch_size:
                return None
        return _numpy(value).reshape(td.batch_size.numel(), -1).astype(bool)

    def _request(self, td: TensorDictBase | None) -> np.ndarray | None:
        if self.request_key is None or td is None:
            return None
        value = td.get(self.request_key, None)
        if value is None:
            return None
        return value.reshape(td.batch_size.numel(), -1).cpu().numpy().astype(bool).any(-1)

    def _previous_state(self, td: TensorDictBase | None, n: int):
        """The flat state ``(steps, decisions, chunk, pending)`` and which rows have it."""
        values = _get_many(td, self._state_keys)
        if td is not None:
            batch_dims, batch_size = td.batch_dims, td.batch_size
        if td is None or any(
            not isinstance(v, torch.Tensor) or v.shape[:batch_dims] != batch_size or v.numel() != n
            for v in values
        ):
            zeros = np.zeros(n, dtype=np.int64)
            return (zeros, zeros, zeros, zeros.astype(bool)), np.zeros(n, dtype=bool)
        steps, decisions, chunk, pending = (_numpy(v).reshape(n) for v in values)
        state = (
            steps.astype(np.int64, copy=False),
            decisions.astype(np.int64, copy=False),
            chunk.astype(np.int64, copy=False),
            pending.astype(bool, copy=False),
        )
        return state, np.ones(n, dtype=bool)

    # -- the update rule (env step, reset and forward all use it) -------------
    def _decide(self, state, has_prev, gripper, prev_gripper, request):
        """One step for flat rows: ``has_prev`` False starts an episode."""
        steps, decisions, chunk, pending = state
        start = ~has_prev
        chunk = np.where(start, 0, (chunk + 1) % self.decision_every)
        decision = chunk == 0
        trigger = pending.copy()
        if gripper is not None and prev_gripper is not None and gripper.shape == prev_gripper.shape:
            trigger |= (gripper != prev_gripper).any(-1)
        if request is not None:
            trigger |= request
        trigger &= has_prev
        decisions = np.where(start, 0, decisions + decision)
        due = trigger
        if self.period is not None:
            due = due | (decisions >= self.period)
        keyframe = np.where(start, self.initial, decision & due)
        pending = trigger & ~keyframe
        steps = np.where(start | keyframe, 0, steps + 1)
        decisions = np.where(keyframe, 0, decisions)
        return keyframe, decision, (steps, decisions, chunk, pending)

    def _write(self, td: TensorDictBase, keyframe, decision, state) -> TensorDictBase:
        shape = (*td.batch_size, 1)
        device = td.device
        keys = (self.keyframe_key, self.decision_key, *self._state_keys)
        items = []
        for key, value in zip(keys, (keyframe, decision, *state)):
            value = torch.from_numpy(np.ascontiguousarray(value).reshape(shape))  # numpy's reshape: cheaper
            items.append((key, value if device is None else value.to(device)))
        # fresh [*B, 1] tensors on td's device: nothing for TensorDict.set to validate
        return _set_many(td, items, validated=True)

    # -- torchrl hooks ----------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None, tensordict_reset: TensorDictBase) -> TensorDictBase:
        _check_batch(self, tensordict, tensordict_reset)
        n = tensordict_reset.batch_size.numel()
        reset = _reset_rows(tensordict, tensordict_reset.batch_size).numpy()
        gripper = self._gripper(tensordict_reset, required=True)
        state, has_prev = self._previous_state(tensordict, n)
        keep = has_prev & ~reset
        keyframe, decision, new_state = self._decide(state, keep, gripper, None, None)
        # rows not reset keep their state (torchrl also restores them from the input)
        old_keyframe, old_decision = _get_many(tensordict, (self.keyframe_key, self.decision_key))
        if keep.any() and isinstance(old_keyframe, torch.Tensor) and isinstance(old_decision, torch.Tensor):
            keyframe = np.where(keep, old_keyframe.reshape(n).cpu().numpy(), keyframe)
            decision = np.where(keep, old_decision.reshape(n).cpu().numpy(), decision)
            new_state = tuple(np.where(keep, old, new) for old, new in zip(state, new_state))
        return self._write(tensordict_reset, keyframe, decision, new_state)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_size != next_tensordict.batch_size:
            _check_batch(self, tensordict, next_tensordict)
        n = next_tensordict.batch_size.numel()
        if n <= _SMALL_BATCH:
            out = self._step_small(tensordict, next_tensordict, n)
            if out is not None:
                return out
        state, has_prev = self._previous_state(tensordict, n)
        gripper = self._gripper(next_tensordict, required=True)
        prev_gripper = self._gripper(tensordict, required=False)
        keyframe, decision, state = self._decide(state, has_prev, gripper, prev_gripper, self._request(tensordict))
        return self._write(next_tensordict, keyframe, decision, state)

    def _step_small(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase, n: int):
        """:meth:`_step` for a few rows on Python ints and bools (the same rule as
        :meth:`_decide`, value for value): on a fast env the gate runs on every step,
        and numpy's per-call cost on 1-element arrays dominated it. None (use the
        numpy path) unless the state, the gripper states and the request are plain
        CPU tensors of the dtypes and shapes the gate writes and the env declares."""
        device = next_tensordict.device
        if device is not None and device.type != "cpu":
            return None
        batch_size = next_tensordict.batch_size
        shape = (*batch_size, 1)
        # the state and the previous gripper state in one look-up (one per parent node)
        found = _get_many(tensordict, (*self._state_keys, self.gripper_open_key))
        state = found[:4]
        has_prev = True
        for value, dtype in zip(state, _STATE_DTYPES):
            if value is None:
                has_prev = False
            elif not (type(value) is torch.Tensor and value.dtype is dtype and value.is_cpu and value.shape == shape):
                return None
        gripper = prev_gripper = None
        if self.on_gripper_change:
            gripper = _small_rows(_require(self, next_tensordict, self.gripper_open_key, "gripper_open_key"), batch_size)
            if gripper is None:
                return None
            value = found[4]
            if value is not None:
                if not isinstance(value, torch.Tensor) or value.shape[: tensordict.batch_dims] != tensordict.batch_size:
                    value = None  # the numpy path ignores it too
                else:
                    prev_gripper = _small_rows(value, tensordict.batch_size)
                    if prev_gripper is None:
                        return None
            if prev_gripper is not None and len(prev_gripper[0]) != len(gripper[0]):
                prev_gripper = None  # another shape: no change seen (as in _decide)
        request = None
        if self.request_key is not None:
            value = tensordict.get(self.request_key, None)
            if value is not None:
                request = _small_rows(value, tensordict.batch_size)
                if request is None:
                    return None
        if any(v is None for v in state):
            has_prev = False
        steps, decisions, chunk, pending = (
            ([0] * n, [0] * n, [0] * n, [False] * n) if not has_prev else (_flat(v.tolist(), n) for v in state)
        )
        period, every, initial = self.period, self.decision_every, self.initial
        out_kf, out_dec, out_steps, out_decisions, out_chunk, out_pending = [], [], [], [], [], []
        for i in range(n):
            if not has_prev:  # an episode starts (``start`` in _decide)
                c, d, kf = 0, 0, initial
                dec = True
                trigger = False
                s = 0
            else:
                c = (chunk[i] + 1) % every
                dec = c == 0
                trigger = bool(pending[i])
                if gripper is not None and prev_gripper is not None:
                    trigger = trigger or any(bool(a) != bool(b) for a, b in zip(gripper[i], prev_gripper[i]))
                if request is not None:
                    trigger = trigger or any(bool(r) for r in request[i])
                d = decisions[i] + dec
                kf = dec and (trigger or (period is not None and d >= period))
                s = 0 if kf else steps[i] + 1
            out_kf.append(bool(kf))
            out_dec.append(dec)
            out_pending.append(trigger and not kf)
            out_steps.append(s)
            out_decisions.append(0 if kf else d)
            out_chunk.append(c)
        # flat lists: numpy builds them faster than nested sequences
        ints = np.array(out_steps + out_decisions + out_chunk, dtype=np.int64).reshape(3, *shape)
        flags = np.array(out_kf + out_dec + out_pending, dtype=bool).reshape(3, *shape)
        keys = (self.keyframe_key, self.decision_key, *self._state_keys)
        # fresh [*B, 1] CPU tensors (rows of two new arrays): nothing for TensorDict.set to validate
        values = (flags[0], flags[1], ints[0], ints[1], ints[2], flags[2])
        return _store(next_tensordict, keys, [torch.from_numpy(v) for v in values])

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self.forward(next_tensordict)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Keyframes of stored data: rows alone (row mode) or along declared time."""
        n = tensordict.batch_size.numel()
        gripper = self._gripper(tensordict, required=True)
        timeline = self._timeline(tensordict)
        zeros = np.zeros(n, dtype=np.int64)
        state = (zeros, zeros, zeros, zeros.astype(bool))
        if timeline is None:
            keyframe, decision, state = self._decide(state, np.zeros(n, dtype=bool), gripper, None, None)
            return self._write(tensordict, keyframe, decision, state)
        order, starts = timeline.order.numpy(), timeline.starts.numpy()
        request = self._request(tensordict)
        series, steps = order.shape
        keyframe = np.zeros(n, dtype=bool)
        decision = np.zeros(n, dtype=bool)
        out_state = [np.zeros(n, dtype=np.int64) for _ in range(3)] + [np.zeros(n, dtype=bool)]
        current = tuple(s[:series] for s in state)
        for t in range(steps):
            rows = order[:, t]
            prev_rows = order[:, t - 1] if t else rows
            kf, dec, current = self._decide(
                current,
                ~starts[:, t],
                None if gripper is None else gripper[rows],
                None if (gripper is None or t == 0) else gripper[prev_rows],
                None if (request is None or t == 0) else request[prev_rows],
            )
            keyframe[rows], decision[rows] = kf, dec
            for target, value in zip(out_state, current):
                target[rows] = value
        return self._write(tensordict, keyframe, decision, tuple(out_state))
