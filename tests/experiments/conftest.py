"""A tiny grid on the point env: 1 task x 2 methods x 1 seed, a few training steps and evaluation episodes."""
import json

import pytest

TINY = {
    "name": "tiny",
    "tasks": ["testing:point"],
    "methods": ["bc", "in_context"],
    "demos": [3],
    "seeds": [0],
    "collect": {"image_size": 32, "videos": 0, "logger": "none"},
    "annotate": {"period": 1},
    "train": {"steps": 20, "batch_size": 8, "chunk_size": 4, "hidden_size": 32, "num_layers": 1, "num_heads": 2,
              "image_patch_size": 4, "image_grid_size": 2, "warmup_steps": 1, "checkpoint_every": 10,
              "logger": "none", "threads": 1},
    "eval": {"episodes": 2, "max_steps": 8, "threads": 1},
}


@pytest.fixture
def tiny_config(tmp_path):
    """Write the tiny grid (with ``changes``) as JSON under tmp_path; return its path."""

    def write(**changes):
        data = {**json.loads(json.dumps(TINY)), "root": str(tmp_path / "cells"), "results": str(tmp_path / "results"),
                **changes}
        path = tmp_path / f"{data['name']}.json"
        path.write_text(json.dumps(data))
        return path

    return write
