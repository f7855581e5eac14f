"""Numbers frozen by an artifact: a seeded tiny InContextVLA's logits, losses, gradients and actions.

The artifact ``tests/artifacts/in_context_vla_tiny.safetensors`` holds the
outputs of :func:`compute` for the seeded model and inputs below. A change
that alters any of them (initialisation, prompt layout, tokenizer, loss) fails
this test on purpose. When the change is intended, regenerate the artifact and
commit it with the change::

    .venv/bin/python tests/modules/test_regression.py --regenerate

(The shipped tokenizer is part of the inputs: regenerate after
``scripts/make_tokenizer.py`` changes it.)
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from tensordict import NonTensorStack, TensorDict

ARTIFACT = Path(__file__).resolve().parents[1] / "artifacts" / "in_context_vla_tiny.safetensors"
CAPTION = "<spatial>The gripper is at (12,30), depth 0.71; the red cube is at (40,52), depth 0.50.</spatial>"


def compute() -> dict[str, torch.Tensor]:
    """Outputs of the seeded tiny model on fixed inputs (runs on one thread, CPU, float32)."""
    from talker_rl import schema
    from talker_rl.modules import InContextVLA, PromptTransform
    from talker_rl.objectives import MaskedBCLoss

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(1234)
        policy = InContextVLA(action_dim=3, chunk_size=2, state_dim=2, hidden_size=32, num_layers=2, num_heads=2,
                              image_patch_size=4, image_grid_size=2, return_logits=True).eval()
        g = torch.Generator().manual_seed(5)
        td = TensorDict(
            {
                "observation": {
                    "image": torch.randint(0, 256, (2, 3, 16, 16), dtype=torch.uint8, generator=g),
                    "state": torch.randn(2, 2, generator=g),
                },
                "language_instruction": NonTensorStack("pick up the red cube", "put the mug on the plate"),
                "vla_action": {"tokens": torch.randint(0, 256, (2, 2, 3), generator=g)},
                "action_is_pad": torch.tensor([[False, False], [False, True]]),
            },
            batch_size=[2],
        ).set(schema.CAPTION_KEY, NonTensorStack(CAPTION, ""))
        prompts = PromptTransform(policy.prompt_builder, scheme="inject-supervise-text")(td.clone())
        loss = MaskedBCLoss(policy, scheme="inject-supervise-text")(prompts)
        (loss["loss_action"] + loss["loss_text"]).backward()
        with torch.no_grad():
            acted = policy(td.exclude("vla_action").clone())
        grads = {name: p.grad for name, p in policy.named_parameters()}
        return {
            "action_logits": acted["vla_action", "logits"].contiguous(),
            "action_tokens": acted["vla_action", "tokens"].contiguous(),
            "log_probs": acted["vla_action", "log_probs"].contiguous(),
            "loss_action": loss["loss_action"].detach(),
            "loss_text": loss["loss_text"].detach(),
            "grad_token_head_weight": grads["token_head.weight"].contiguous(),
            "grad_action_queries": grads["action_queries"].contiguous(),
            "grad_state_proj": grads["state_proj.0.weight"].contiguous(),
            "grad_vision_stem": grads["vision.stem.weight"].contiguous(),
            "grad_embed_tokens": grads["model.model.embed_tokens.weight"].norm(dim=-1).contiguous(),
        }


def test_matches_the_committed_artifact():
    from safetensors.torch import load_file

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        actual = compute()
    finally:
        torch.set_num_threads(threads)
    expected = load_file(str(ARTIFACT))
    assert actual.keys() == expected.keys()
    for name, value in expected.items():
        if value.dtype == torch.int64:
            assert torch.equal(actual[name], value), name
        else:
            torch.testing.assert_close(actual[name], value, rtol=1e-4, atol=1e-5, msg=name)


def _regenerate() -> None:
    from safetensors.torch import save_file

    torch.set_num_threads(1)
    ARTIFACT.parent.mkdir(parents=True, exist_ok=True)
    save_file(compute(), str(ARTIFACT))
    sys.stdout.write(f"wrote {ARTIFACT} ({ARTIFACT.stat().st_size} bytes)\n")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description="Regenerate the InContextVLA regression artifact.")
    parser.add_argument("--regenerate", action="store_true", help="overwrite the committed artifact")
    if parser.parse_args().regenerate:
        _regenerate()
    else:
        parser.print_help()
