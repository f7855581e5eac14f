"""Cost of a train-sft step with the text logits at the supervised positions only, against every position.

:class:`~talker_rl.objectives.MaskedBCLoss` asks an
:class:`~talker_rl.modules.InContextVLA` for the next-token logits of the
positions it supervises (``select_text_positions=True``, the default: the
separator, plus the caption under the text schemes) instead of the
``[B, L, vocab]`` logits of every prompt position. This script times the
training step of train-sft (sample a batch, the loss's forward and backward,
AdamW) both ways on the same policy and batches, side by side in one process:
the two losses are stepped in alternating blocks of ``--block`` steps so that
load drift hits them alike, and each one's mean step time over all blocks is
reported, with the ratio.

Data: ``--demos DIR`` (a captioned demo directory, e.g. the quickstart's
``runs/quickstart/demos-annotated``), or by default ``--episodes`` demos of
the point env (``testing:point``) collected and annotated into a temporary
directory. Model: the recipe's (width 64, 2 layers, 4 heads, 8-px patches
unpooled with ``--grid 10`` at 84 px), batch 32.

Printed: prompt length L and vocab, ms/step for each mode, and
``speedup selected / dense = X.XX``. Both modes train the same parameters
from the same state (an independent copy each), so their losses are printed
too: they agree to float rounding.

Run: ``python benchmarks/sft_text_logits.py [--demos DIR] [--scheme inject-action-only] [--steps 40]``.
"""
from __future__ import annotations

import argparse
import copy
import tempfile
import time

import torch


def _demos(args, root: str) -> str:
    if args.demos:
        return args.demos
    from talker_rl.data import EvidenceConfig, annotate_demos
    from talker_rl.scripts.collect import CollectConfig, collect

    raw = f"{root}/demos"
    collect(CollectConfig(env="testing:point", episodes=args.episodes, out=raw, image_size=args.image_size,
                          logger="none", videos=0), progress=False)
    annotate_demos(raw, f"{root}/annotated", EvidenceConfig(period=1, decision_every=8))
    return f"{root}/annotated"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demos", default="", help="captioned demos (default: point-env demos made here)")
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--image-size", type=int, default=84)
    parser.add_argument("--grid", type=int, default=10)
    parser.add_argument("--scheme", default="inject-action-only",
                        choices=["inject-action-only", "inject-supervise-text", "generate"])
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--steps", type=int, default=40, help="timed steps per mode")
    parser.add_argument("--block", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    from talker_rl import schema
    from talker_rl.data import load_episode, make_sft_buffer, read_manifest
    from talker_rl.modules import InContextVLA, PromptTransform
    from talker_rl.objectives import MaskedBCLoss

    with tempfile.TemporaryDirectory() as root:
        demos = _demos(args, root)
        episode = load_episode(demos, read_manifest(demos)["episodes"][0]["index"])
        torch.manual_seed(0)
        policy = InContextVLA(action_dim=int(episode.get(schema.ACTION_KEY).shape[-1]),
                              state_dim=int(episode.get(schema.STATE_KEY).shape[-1]), chunk_size=8, hidden_size=64,
                              num_layers=2, num_heads=4, image_patch_size=8, image_grid_size=args.grid,
                              number_embedding=True, evidence="generate" if args.scheme == "generate" else "inject")
        data = make_sft_buffer(demos, chunk_size=8, action_tokenizer=policy.action_tokenizer,
                               batch_size=args.batch_size, generator=torch.Generator().manual_seed(0),
                               captions="demos", transforms=[PromptTransform(policy.prompt_builder, scheme=args.scheme)])
        modes = {}
        for name, select in (("selected", True), ("dense", False)):
            own = copy.deepcopy(policy)
            loss_fn = MaskedBCLoss(own, scheme=args.scheme, select_text_positions=select)
            modes[name] = {"loss": loss_fn, "opt": torch.optim.AdamW(own.parameters(), lr=1e-3),
                           "seconds": 0.0, "steps": 0, "last": None}
        batches = [data.sample() for _ in range(args.block)]  # the same batches for both modes

        def step(mode, batch):
            loss_fn, opt = mode["loss"], mode["opt"]
            opt.zero_grad(set_to_none=True)
            out = loss_fn(batch)
            total = sum(v for k, v in out.items() if k.startswith("loss_"))
            total.backward()
            opt.step()
            return float(total.detach())

        for mode in modes.values():  # warm-up
            step(mode, batches[0])
        done = 0
        while done < args.steps:
            for mode in modes.values():
                start = time.perf_counter()
                for batch in batches:
                    mode["last"] = step(mode, batch)
                mode["seconds"] += time.perf_counter() - start
                mode["steps"] += len(batches)
            done += len(batches)
        length = batches[0]["prompt", "input_ids"].shape[-1]
        vocab = policy.model.get_output_embeddings().weight.shape[0]
        print(f"demos {demos}  scheme {args.scheme}  batch {args.batch_size}  prompt length L {length}  vocab {vocab}")
        for name, mode in modes.items():
            print(f"{name:9s} {1e3 * mode['seconds'] / mode['steps']:8.1f} ms/step   last loss {mode['last']:.4f}")
        ratio = (modes["dense"]["seconds"] / modes["dense"]["steps"]) / (
            modes["selected"]["seconds"] / modes["selected"]["steps"])
        print(f"speedup selected / dense = {ratio:.2f}")


if __name__ == "__main__":
    main()
