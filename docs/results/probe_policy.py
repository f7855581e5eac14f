"""The counterfactual-evidence probe of a trained In-Context policy, as the quickstart's report computes it.

Run: ``python docs/results/probe_policy.py POLICY DEMOS``: POLICY a ``talker-rl train-sft`` run (or its policy dir)
trained on captions, DEMOS the annotated demos it was trained on (a data-engine cell's ``out``). At step 0 of every
demo the target object is moved in the evidence to where the next demo had it, the caption re-rendered with the
policy's own annotation settings, and the first action chunk compared (:func:`talker_rl.evaluation.counterfactual_probe`):
prints ``pairs``, ``follow`` (least-squares slope of the policy's translation change on the expert's; 1 = moves as
the expert would, 0 = ignores the caption), ``toward`` (fraction of pairs moved toward the described place),
``response`` and ``expert_shift`` (mean translation change, action units) as JSON.

``--occlude``: the probe with the target object painted over in every probed image
(:class:`talker_rl.data.OccludeTarget`, margin ``--occlude-margin``, fill ``--occlude-fill``): where the image no longer shows the object,
only the caption can move the chunk (the condition ``train-sft --occlude-target`` trains on).

``--by-target``: for tasks whose episodes name different objects (PickPlaceNamed), where moving one episode's target
to where the next episode had *its* target would describe an object that is not in the scene: the demos are grouped
by the instruction's named object and each group (two demos or more) probed on its own
(``counterfactual_probe(..., by_target=True)``); prints the figures over all pairs and each group's.

``--steps S [S ...]``: probe step ``S`` of every demo instead of step 0 (:func:`talker_rl.evaluation.episode_steps`;
episodes shorter than ``S + 1`` are left out): later steps probe the policy on its approach, where the gripper has
moved. The expert's shift is still the next episode's chunk minus this one's at the same step, so it stands for the
direction toward the described place only while the grippers of the two episodes are near each other (early steps).
With more than one step the output is ``{"steps": {"S": result, ...}}``.

``--direction object``: compare the response with the named object's world displacement to the paired episode
(``counterfactual_probe(..., direction="object")``: the place the moved caption describes, at any step) instead of
the expert's shift; ``toward`` is the figure to read (``follow`` is then in action units per metre).
"""
from __future__ import annotations

import argparse
import json


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("policy")
    parser.add_argument("demos")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--occlude", action="store_true", help="paint the target over in every probed image")
    parser.add_argument("--occlude-margin", type=int, default=2)
    parser.add_argument("--occlude-fill", choices=["median", "interpolate"], default="median")
    parser.add_argument("--by-target", action="store_true", help="probe the demos of each named object apart")
    parser.add_argument("--steps", type=int, nargs="+", default=[0], help="the demo steps probed (default 0)")
    parser.add_argument("--direction", choices=["expert", "object"], default="expert",
                        help="compare with the expert's shift (default) or the named object's displacement")
    args = parser.parse_args()

    import torch

    from talker_rl.data import EvidenceConfig, make_sft_buffer
    from talker_rl.evaluation import episode_steps, load_policy

    torch.set_num_threads(args.threads)
    loaded = load_policy(args.policy)
    if not loaded.get("evidence"):
        raise ValueError(f"{args.policy!r} was trained without captions (BC): it reads no evidence to probe.")
    record = loaded["evidence"]
    annotation = EvidenceConfig.from_dict(record.to_dict() if hasattr(record, "to_dict") else dict(record))
    policy = loaded["policy"]
    data = make_sft_buffer(args.demos, chunk_size=policy.chunk_size, action_tokenizer=policy.action_tokenizer,
                           batch_size=1, captions="demos")
    results = {str(step): probe(policy, episode_steps(data, step=step), annotation, args) for step in args.steps}
    print(json.dumps(results[str(args.steps[0])] if len(args.steps) == 1 else {"steps": results}))


def probe(policy, steps, annotation, args) -> dict:
    """The probe's result on the rows ``steps`` (one demo step), as the options ask."""
    from talker_rl import schema
    from talker_rl.data import OccludeTarget
    from talker_rl.evaluation import counterfactual_probe
    from talker_rl.transforms import InstructionParser

    if args.occlude:
        # only the image changes: the queries the parser writes stay out of the probed rows
        hidden = OccludeTarget(1.0, margin=args.occlude_margin, fill=args.occlude_fill)(InstructionParser()(steps.clone()))
        steps.set(schema.IMAGE_KEY, hidden.get(schema.IMAGE_KEY))

    result = counterfactual_probe(policy, steps, annotation, by_target=args.by_target, direction=args.direction)
    if args.by_target:
        return {**_rounded(result), "groups": {name: _rounded(group) for name, group in result["groups"].items()}}
    return _rounded(result)


def _rounded(result: dict) -> dict:
    return {key: (round(value, 4) if isinstance(value, float) else value) for key, value in result.items()
            if key != "groups"}


if __name__ == "__main__":
    main()
