"""--device of talker-rl data-engine: validated, handed to the transformers backends, never recorded."""
import json

import pytest
import torch

from talker_rl.scripts.collect import CollectConfig, collect
from talker_rl.scripts.data_engine import DataEngineConfig, run


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos")
    collect(CollectConfig(env="testing:point", episodes=1, out=str(out), image_size=32, logger="none", videos=0),
            progress=False)
    return out


def test_data_engine_device_is_checked(demos):
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match=r"--device='cuda' but this machine has no CUDA device: pass --device=cpu"):
            DataEngineConfig(demos=str(demos), device="cuda")
    with pytest.raises(ValueError, match=r"--device='npu' is not a device"):
        DataEngineConfig(demos=str(demos), device="npu")


def test_the_hf_backends_get_the_device_and_annotation_json_does_not(demos, tmp_path, monkeypatch):
    import talker_rl.transforms._pipeline as pipeline
    from talker_rl.tools._oracle import ScriptedVLM, SegmentationOracle, SimDepth

    seen = {}
    oracle = {"depth": SimDepth, "detector": SegmentationOracle, "vlm": ScriptedVLM}

    def fake_backend(role, options):  # no hub here: record what the real backend would get, run the oracle
        seen[role] = options
        return oracle[role]()

    monkeypatch.setattr(pipeline, "_hf_backend", fake_backend)
    summary = run(DataEngineConfig(demos=str(demos), write_to=str(tmp_path / "annotated"), backend="hf",
                                   device="cpu", period=4))
    assert seen == {"depth": {"device": "cpu"}, "detector": {"device": "cpu"}, "vlm": {"device": "cpu"}}
    assert summary["episodes"] == 1
    annotation = json.loads((tmp_path / "annotated" / "annotation.json").read_text())
    assert annotation["backend"] == "hf" and "device" not in annotation
