"""Checkpoints of trained policies: discovery, the evidence record, loading.

A ``train-sft`` run directory holds ``policy/`` (the final policy) and
``checkpoints/step-NNNNNNNNNNNN/``, torchrl :class:`~torchrl.checkpoint.Checkpoint`
directories whose ``policy`` component is a policy directory; every policy directory written by
train-sft also holds ``evidence.json``, the record of what the policy was
trained on: ``kind`` (``"in-context"``, ``"bc"`` or ``"gen-cot"``), the
complete evidence configuration (:class:`~talker_rl.data.EvidenceConfig`
fields, or ``null`` for BC and Gen-CoT), the training env and image size. The
evaluation reads it from the checkpoint itself, never from the demos' folder.
"""
from __future__ import annotations

import json
from pathlib import Path

import torch

__all__ = [
    "POLICY_DIR",
    "EVIDENCE_FILE",
    "CHECKPOINTS_DIR",
    "CHECKPOINT_PREFIX",
    "latest_checkpoint",
    "find_policy_dir",
    "write_evidence_record",
    "read_evidence_record",
    "load_policy",
    "save_policy",
    "training_checkpoint",
    "checkpoint_rotation",
]

POLICY_DIR = "policy"
EVIDENCE_FILE = "evidence.json"
CHECKPOINTS_DIR = "checkpoints"
#: Prefix of the torchrl CheckpointRotation entries (``step-<12 digits>``).
CHECKPOINT_PREFIX = "step"
_POLICY_CONFIG = "config.json"
_FORMAT = "talker_rl.evidence_record"
_KINDS = ("in-context", "bc", "gen-cot")


def latest_checkpoint(out: str | Path) -> Path | None:
    """The newest complete checkpoint directory under ``<out>/checkpoints``, or ``None``.

    Examples:
        >>> latest_checkpoint("runs/nothing") is None
        True
    """
    from torchrl.checkpoint import CheckpointRotation

    root = Path(out) / CHECKPOINTS_DIR
    if not root.is_dir():
        return None
    return CheckpointRotation(root, keep_last=1, prefix=CHECKPOINT_PREFIX).latest()


def find_policy_dir(path: str | Path) -> Path:
    """The policy directory of a run dir, a ``checkpoints/step_N`` dir or a policy dir itself.

    Raises:
        FileNotFoundError: when the path does not exist or holds no policy.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(
            f"checkpoint {str(path)!r} does not exist. Pass --policy <the --out dir of `talker-rl train-sft`> "
            "(or its policy/ or checkpoints/step_N/ sub-directory)."
        )
    candidates = [path, path / POLICY_DIR]
    if (path / "manifest.json").is_file():  # a torchrl Checkpoint: its policy component
        from torchrl.checkpoint import Checkpoint, CheckpointError

        try:
            record = Checkpoint.manifest(path)["components"].get(POLICY_DIR)
        except (CheckpointError, KeyError, ValueError):
            record = None
        if record is not None:
            candidates.insert(0, path / record["path"])
    for candidate in candidates:
        if (candidate / _POLICY_CONFIG).is_file():
            return candidate
    raise FileNotFoundError(
        f"{str(path)!r} is not a policy checkpoint: neither it nor {str(path / POLICY_DIR)!r} holds {_POLICY_CONFIG}. "
        "Pass the --out directory of `talker-rl train-sft` or a directory written by InContextVLA.save_pretrained."
    )


def write_evidence_record(
    policy_dir: str | Path,
    *,
    kind: str,
    evidence: dict | None,
    env: str | None,
    image_size: list[int] | None,
    demos: str | None = None,
) -> Path:
    """Write ``<policy_dir>/evidence.json`` (see the module docstring).

    Raises:
        ValueError: for an unknown kind, or an In-Context record without evidence config.

    Examples:
        >>> import tempfile
        >>> path = write_evidence_record(tempfile.mkdtemp(), kind="bc", evidence=None, env="testing:point",
        ...                              image_size=[32, 32])
        >>> read_evidence_record(path.parent)["kind"]
        'bc'
    """
    if kind not in _KINDS:
        raise ValueError(f"Unknown kind {kind!r}. Available: {list(_KINDS)}.")
    if kind == "in-context" and evidence is None:
        raise ValueError("an in-context policy needs its evidence config (the annotation of its demos).")
    record = {
        "format": _FORMAT,
        "kind": kind,
        "evidence": evidence,
        "env": env,
        "image_size": None if image_size is None else [int(s) for s in image_size],
        "demos": demos,
    }
    path = Path(policy_dir) / EVIDENCE_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=1))
    return path


def read_evidence_record(policy_dir: str | Path) -> dict | None:
    """The evidence record of a policy directory, or ``None`` when it has none.

    Raises:
        ValueError: when ``evidence.json`` is corrupt.
    """
    path = Path(policy_dir) / EVIDENCE_FILE
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{str(path)!r} is corrupt ({error}); re-run train-sft or remove it.") from error
    if record.get("format") != _FORMAT or record.get("kind") not in _KINDS:
        raise ValueError(f"{str(path)!r} is not an evidence record (format={record.get('format')!r}).")
    return record


def load_policy(checkpoint: str | Path) -> dict:
    """Load a checkpoint and its evidence record.

    Args:
        checkpoint: a ``train-sft`` output dir, its ``policy/`` dir, a
            ``checkpoints/step_N`` dir, or any ``InContextVLA.save_pretrained`` dir.

    Returns:
        ``{"policy": InContextVLA (eval mode), "path", "record" (dict or None),
        "kind" (from the record; ``"gen-cot"`` for a generating policy; None
        without record), "env", "image_size", "evidence" (dict or None)}``.

    Raises:
        FileNotFoundError: when the path does not exist or holds no checkpoint.
        ValueError: when the checkpoint is corrupt (unreadable config, weights or record).

    Examples:
        >>> load_policy("runs/nothing")  # doctest: +IGNORE_EXCEPTION_DETAIL
        Traceback (most recent call last):
        FileNotFoundError: checkpoint 'runs/nothing' does not exist. ...
    """
    from safetensors import SafetensorError

    from talker_rl.modules import InContextVLA

    policy_dir = find_policy_dir(checkpoint)
    try:
        policy = InContextVLA.from_pretrained(policy_dir)
    except FileNotFoundError:
        raise
    except (ValueError, KeyError, TypeError, OSError, RuntimeError, SafetensorError) as error:
        raise ValueError(
            f"checkpoint {str(policy_dir)!r} is corrupt or incomplete ({type(error).__name__}: {error}). "
            "Re-run `talker-rl train-sft` or pass another checkpoint."
        ) from error
    policy.eval()
    record = read_evidence_record(policy_dir)
    kind = None if record is None else record["kind"]
    if policy.evidence == "generate":
        kind = "gen-cot"
    return {
        "policy": policy,
        "path": str(policy_dir),
        "record": record,
        "kind": kind,
        "env": None if record is None else record.get("env"),
        "image_size": None if record is None else record.get("image_size"),
        "evidence": None if record is None else record.get("evidence"),
    }


def save_policy(policy, directory: str | Path, record: dict) -> Path:
    """``policy.save_pretrained(directory)`` plus its evidence record (:func:`write_evidence_record`)."""
    policy.save_pretrained(directory)
    write_evidence_record(directory, **record)
    return Path(directory)


class _GeneratorState:
    """A ``torch.Generator`` as a checkpoint component (state_dict / load_state_dict)."""

    def __init__(self, generator: torch.Generator) -> None:
        self.generator = generator

    def state_dict(self) -> dict:
        return {"state": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.generator.set_state(state["state"])


def training_checkpoint(policy, optimizer, sampler: torch.Generator, record: dict):
    """The torchrl :class:`~torchrl.checkpoint.Checkpoint` of a train-sft run.

    Components: ``policy`` (written as :func:`save_policy` writes it, so a
    checkpoint directory is also an evaluable policy; loaded back into
    ``policy``), ``optimizer``, ``sampler`` (the replay buffer's generator)
    and ``rng`` (Python, NumPy and torch global RNG states). Restoring all of
    them continues a run exactly.

    Args:
        policy: an :class:`~talker_rl.modules.InContextVLA`.
        optimizer (torch.optim.Optimizer): its optimizer.
        sampler (torch.Generator): the SFT dataset's generator.
        record (dict): the evidence record (:func:`write_evidence_record` keyword arguments).

    Examples:
        >>> import tempfile
        >>> from talker_rl.modules import InContextVLA
        >>> policy = InContextVLA(action_dim=2, chunk_size=1, hidden_size=32, num_layers=1, num_heads=2)
        >>> optimizer = torch.optim.AdamW(policy.parameters())
        >>> record = {"kind": "bc", "evidence": None, "env": None, "image_size": None}
        >>> root = tempfile.mkdtemp()
        >>> path = checkpoint_rotation(root, 2).save(training_checkpoint(policy, optimizer, torch.Generator(), record),
        ...                                          step=5, metadata={"step": 5})
        >>> path.name, read_evidence_record(find_policy_dir(path))["kind"]
        ('step-000000000005', 'bc')
    """
    from safetensors.torch import load_model
    from torchrl.checkpoint import Checkpoint, CheckpointAdapter, GlobalRNGState

    class PolicyAdapter(CheckpointAdapter):
        """The policy as ``save_pretrained`` writes it, plus its evidence record (what eval reads)."""

        adapter_id = "talker_rl.in_context_vla"

        def save(self, component, path, *, args, kwargs):
            save_policy(component, Path(path), record)

        def load(self, component, path, *, map_location, tensor_load_kwargs, args, kwargs):
            load_model(component, str(Path(path) / "model.safetensors"), strict=True)

    checkpoint = Checkpoint(optimizer=optimizer, sampler=_GeneratorState(sampler), rng=GlobalRNGState())
    checkpoint.register(POLICY_DIR, policy, adapter=PolicyAdapter())
    return checkpoint


def checkpoint_rotation(out: str | Path, keep: int):
    """The :class:`~torchrl.checkpoint.CheckpointRotation` of ``<out>/checkpoints`` keeping ``keep`` (0: all)."""
    from torchrl.checkpoint import CheckpointRotation

    return CheckpointRotation(Path(out) / CHECKPOINTS_DIR, keep_last=int(keep) or 10**9, prefix=CHECKPOINT_PREFIX)
