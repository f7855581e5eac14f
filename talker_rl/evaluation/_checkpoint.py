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

import hashlib
import json
import logging
import os
import re
from collections.abc import Sequence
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
    "DIGEST_FILE",
    "write_checkpoint_digest",
    "verify_checkpoint",
    "load_latest_intact",
]

POLICY_DIR = "policy"
EVIDENCE_FILE = "evidence.json"
CHECKPOINTS_DIR = "checkpoints"
#: Prefix of the torchrl CheckpointRotation entries (``step-<12 digits>``).
CHECKPOINT_PREFIX = "step"
_POLICY_CONFIG = "config.json"
#: Sizes and SHA-256 of a checkpoint's files, written next to its manifest once it is in place.
DIGEST_FILE = "digest.json"
#: Prefix a corrupt checkpoint is renamed with (kept on disk, ignored by the rotation).
CORRUPT_PREFIX = "corrupt-"
_log = logging.getLogger("talker_rl")
_FORMAT = "talker_rl.evidence_record"
_KINDS = ("in-context", "bc", "gen-cot")


def _candidates(out: str | Path) -> list[Path]:
    """The ``step-N`` entries of ``<out>/checkpoints``, newest step first."""
    root = Path(out) / CHECKPOINTS_DIR
    if not root.is_dir():
        return []
    pattern = re.compile(rf"^{CHECKPOINT_PREFIX}-(\d+)$")
    found = [(int(m.group(1)), p) for p in root.iterdir() if (m := pattern.match(p.name)) and p.is_dir()]
    return [p for _, p in sorted(found, reverse=True)]


def _file_digest(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as file:
        for block in iter(lambda: file.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def write_checkpoint_digest(path: str | Path) -> Path:
    """Write ``<path>/digest.json``: size and SHA-256 of every file of the checkpoint (atomically).

    Written after the checkpoint is in place: a process killed before it
    leaves a checkpoint without digest, which :func:`verify_checkpoint` checks
    by its manifest and file sizes only.
    """
    path = Path(path)
    files = {
        file.relative_to(path).as_posix(): {"bytes": file.stat().st_size, "sha256": _file_digest(file)}
        for file in sorted(path.rglob("*"))
        if file.is_file() and file.name != DIGEST_FILE and not file.name.startswith(f".{DIGEST_FILE}")
    }
    target = path / DIGEST_FILE
    tmp = path / f".{DIGEST_FILE}.tmp-{os.getpid()}"
    tmp.write_text(json.dumps({"files": files}, indent=1))
    os.replace(tmp, target)
    return target


def verify_checkpoint(path: str | Path) -> str | None:
    """Why the checkpoint at ``path`` cannot be trusted, or ``None`` when it is intact.

    Checks: a valid torchrl manifest with a ``step``; every file the manifest
    lists exists and is not empty; with a ``digest.json``, every file has
    its recorded size and SHA-256. (Loading it, :func:`load_latest_intact`,
    is the last check.)
    """
    from torchrl.checkpoint import Checkpoint, CheckpointError

    path = Path(path)
    try:
        manifest = Checkpoint.manifest(path)
    except (CheckpointError, OSError, ValueError) as error:
        return f"unreadable manifest ({error})"
    if not isinstance(manifest.get("metadata"), dict) or "step" not in manifest["metadata"]:
        return "manifest without a step"
    for record in manifest["components"].values():
        for name in record.get("files", []):
            file = path / record["path"] / name
            if not file.is_file():
                return f"missing file {file}"
            if file.stat().st_size == 0:
                return f"empty file {file}"
    digest = path / DIGEST_FILE
    if digest.is_file():
        try:
            files = json.loads(digest.read_text())["files"]
        except (json.JSONDecodeError, KeyError, TypeError) as error:
            return f"corrupt {DIGEST_FILE} ({error})"
        for name, expected in files.items():
            file = path / name
            if not file.is_file():
                return f"missing file {file}"
            if file.stat().st_size != expected["bytes"]:
                return f"{file} holds {file.stat().st_size} bytes, {expected['bytes']} were written (truncated)"
            if _file_digest(file) != expected["sha256"]:
                return f"{file} does not match its SHA-256 (garbled)"
    return None


def _restore_interrupted(root: Path) -> None:
    """Finish what a killed torchrl checkpoint write left in ``root``.

    ``Checkpoint.save`` stages into ``.<name>.stage-<uuid>`` and, replacing an
    existing entry, moves it to ``.<name>.backup-<uuid>`` first; the rotation
    deletes through ``.<name>.delete-<uuid>``. A backup whose entry is gone is
    renamed back; stages and deletions are removed.
    """
    import shutil

    if not root.is_dir():
        return
    for leftover in root.iterdir():
        match = re.match(r"^\.(.+)\.(stage|backup|delete)-[0-9a-f]+$", leftover.name)
        if match is None:
            continue
        name, kind = match.groups()
        if kind == "backup" and not (root / name).exists():
            leftover.rename(root / name)
        elif leftover.is_dir():
            shutil.rmtree(leftover, ignore_errors=True)
        else:
            leftover.unlink(missing_ok=True)


def latest_checkpoint(out: str | Path) -> Path | None:
    """The newest intact checkpoint directory under ``<out>/checkpoints`` (:func:`verify_checkpoint`), or ``None``.

    Corrupt newer ones are skipped (and left as they are; :func:`load_latest_intact` moves them aside).

    Examples:
        >>> latest_checkpoint("runs/nothing") is None
        True
    """
    for path in _candidates(out):
        if verify_checkpoint(path) is None:
            return path
    return None


def load_latest_intact(checkpoint, out: str | Path, *, map_location=None) -> Path | None:
    """Load the newest intact checkpoint of ``<out>/checkpoints`` into ``checkpoint``; return its path.

    Newest first, each candidate is verified (:func:`verify_checkpoint`) and
    loaded; once one loads, the newer ones that failed are renamed
    ``corrupt-step-N`` (kept on disk for inspection, ignored by the rotation,
    which would otherwise keep them as the newest) with a ``logging``
    warning that names each one, the reason and the checkpoint resumed. Loading an
    older checkpoint restores every component, so what a failed load may
    have restored is overwritten.

    Args:
        checkpoint: the run's :func:`training_checkpoint`.
        out: the run directory.

    Keyword Args:
        map_location (torch.device, optional): where the saved tensors go (a
            checkpoint written on a GPU resumes on the CPU). Default: where they were saved.

    Returns:
        The loaded checkpoint's path, or ``None`` when there is none.

    Raises:
        ValueError: when checkpoints exist but none of them is intact (the
            message names them: start over with ``--overwrite``).
    """
    root = Path(out) / CHECKPOINTS_DIR
    _restore_interrupted(root)
    rejected: list[tuple[Path, str]] = []
    for path in _candidates(out):
        reason = verify_checkpoint(path)
        if reason is None:
            try:
                checkpoint.load(path, map_location=map_location)
            except Exception as error:  # noqa: BLE001 - any failure to load is a corrupt checkpoint
                reason = f"cannot be loaded ({type(error).__name__}: {error})"
        if reason is not None:
            rejected.append((path, reason))
            continue
        for bad, why in rejected:
            corrupt = bad.with_name(f"{CORRUPT_PREFIX}{bad.name}")
            counter = 1
            while corrupt.exists():
                corrupt = bad.with_name(f"{CORRUPT_PREFIX}{bad.name}-{counter}")
                counter += 1
            bad.rename(corrupt)
            _log.warning("checkpoint %s is corrupt: %s; renamed it %s (kept on disk)", bad, why, corrupt.name)
        if rejected:
            _log.warning("resuming from %s, the newest intact checkpoint", path)
        return path
    if rejected:
        raise ValueError(
            f"every checkpoint under {root} is corrupt ({'; '.join(f'{p.name}: {why}' for p, why in rejected)}); "
            "pass --overwrite to move the run aside and start over."
        )
    return None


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


def load_policy(checkpoint: str | Path | Sequence[str | Path]) -> dict:
    """Load a checkpoint and its evidence record (or several, as one ensemble).

    Args:
        checkpoint: a ``train-sft`` output dir, its ``policy/`` dir, a
            ``checkpoints/step_N`` dir, or any ``InContextVLA.save_pretrained`` dir;
            or a list of them: a :class:`~talker_rl.modules.PolicyEnsemble` of
            their policies, whose records must agree on kind, env, image size and
            evidence config (policies of one recipe, e.g. its training seeds).

    Returns:
        ``{"policy": InContextVLA (eval mode), "path", "record" (dict or None),
        "kind" (from the record; ``"gen-cot"`` for a generating policy; None
        without record), "env", "image_size", "evidence" (dict or None)}``;
        for a list, ``"policy"`` is the ensemble, ``"path"`` and the record
        fields are the first checkpoint's and ``"members"`` lists every policy dir.

    Raises:
        FileNotFoundError: when the path does not exist or holds no checkpoint.
        ValueError: when the checkpoint is corrupt (unreadable config, weights or record),
            for an empty list, or for listed checkpoints whose records or policies disagree.

    Examples:
        >>> load_policy("runs/nothing")  # doctest: +IGNORE_EXCEPTION_DETAIL
        Traceback (most recent call last):
        FileNotFoundError: checkpoint 'runs/nothing' does not exist. ...
    """
    from safetensors import SafetensorError

    from talker_rl.modules import InContextVLA

    if not isinstance(checkpoint, (str, Path)):
        return _load_ensemble(list(checkpoint))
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


def _load_ensemble(checkpoints: list) -> dict:
    """:func:`load_policy` of several checkpoints: one PolicyEnsemble of their policies."""
    from talker_rl.modules import PolicyEnsemble

    if not checkpoints:
        raise ValueError("checkpoint is an empty list; pass one checkpoint or several (an ensemble).")
    loaded = [load_policy(str(path)) for path in checkpoints]
    first = loaded[0]
    for other in loaded[1:]:
        for field in ("kind", "env", "image_size", "evidence"):
            if other.get(field) != first.get(field):
                raise ValueError(
                    f"checkpoint {other['path']!r} has {field}={other.get(field)!r} but {first['path']!r} has "
                    f"{field}={first.get(field)!r}; an ensemble is evaluated under one protocol: pass checkpoints "
                    "trained the same way (e.g. one recipe's training seeds)."
                )
    try:
        ensemble = PolicyEnsemble([item["policy"] for item in loaded])
    except ValueError as error:
        paths = [item["path"] for item in loaded]
        raise ValueError(f"checkpoints {paths} cannot act as one ensemble: {error}") from error
    return {**first, "policy": ensemble.eval(), "members": [item["path"] for item in loaded]}


def save_policy(policy, directory: str | Path, record: dict) -> Path:
    """``policy.save_pretrained(directory)`` plus its evidence record (:func:`write_evidence_record`)."""
    policy.save_pretrained(directory)
    write_evidence_record(directory, **record)
    return Path(directory)


class _GeneratorState:
    """A ``torch.Generator`` as a checkpoint component (state_dict / load_state_dict).

    ``state`` (optional) returns the state to save instead of the generator's
    own: a prefetching SFT dataset's :meth:`~talker_rl.data.SFTDataset.generator_state`.
    """

    def __init__(self, generator: torch.Generator, state=None) -> None:
        self.generator = generator
        self.state = state

    def state_dict(self) -> dict:
        return {"state": self.state() if self.state is not None else self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.generator.set_state(state["state"])


def training_checkpoint(policy, optimizer, sampler: torch.Generator, record: dict, *, sampler_state=None,
                        augment: torch.Generator | None = None):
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

    Keyword Args:
        sampler_state (callable, optional): returns the sampler state to save
            (``dataset.generator_state`` of a prefetching dataset, whose
            generator runs one draw ahead). Defaults to the generator's own state.
        augment (torch.Generator, optional): the augmentation's own generator,
            saved as the ``augment`` component (prefetching runs only).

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

    class PortableRNGState(GlobalRNGState):
        """The global RNG states; CUDA generators restored only as far as this machine has them (CPU resume)."""

        def load_state_dict(self, state_dict):
            state = dict(state_dict)
            cuda = state.pop("torch_cuda", None)
            super().load_state_dict(state)
            if cuda is not None and torch.cuda.is_available():
                for index, rng in enumerate(list(cuda)[: torch.cuda.device_count()]):
                    torch.cuda.set_rng_state(rng.cpu(), index)

    components = {"optimizer": optimizer, "sampler": _GeneratorState(sampler, sampler_state), "rng": PortableRNGState()}
    if augment is not None:
        components["augment"] = _GeneratorState(augment)
    checkpoint = Checkpoint(**components)
    checkpoint.register(POLICY_DIR, policy, adapter=PolicyAdapter())
    return checkpoint


def checkpoint_rotation(out: str | Path, keep: int):
    """The :class:`~torchrl.checkpoint.CheckpointRotation` of ``<out>/checkpoints`` keeping ``keep`` (0: all)."""
    from torchrl.checkpoint import CheckpointRotation

    return CheckpointRotation(Path(out) / CHECKPOINTS_DIR, keep_last=int(keep) or 10**9, prefix=CHECKPOINT_PREFIX)
