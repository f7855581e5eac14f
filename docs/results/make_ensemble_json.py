"""Write docs/results/<NAME>.json and .md: an ensemble's evaluation against each of its members', paired by episode.

Run: ``python docs/results/make_ensemble_json.py NAME ENSEMBLE.json MEMBER.json [MEMBER.json ...] --command "..."
[--member-command "..."]``. ENSEMBLE.json is the ``results.json`` of ``talker-rl eval --policy A --ensemble B ...``
and each MEMBER.json that of ``talker-rl eval --policy A`` (B, ...) on the same seeded episodes (the same --seed,
--episodes, --max-steps and --replan-every; checked). Adds Wilson intervals and, per member and pooled over the
members, the paired outcome counts (both / only ensemble / only member / neither) with the exact McNemar p-value;
the success counts themselves are the evaluations', unchanged.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from talker_rl.evaluation import mcnemar_exact, wilson_interval

_PROTOCOL = ("episodes_per_task", "seeds", "max_steps", "replan_every", "caption_mode", "instructions")


def _successes(results: dict) -> dict[int, bool]:
    return {int(row["seed"]): bool(row["success"]) for row in results["episodes"]}


def _rate(wins: int, n: int) -> dict:
    low, high = wilson_interval(wins, n)
    return {"successes": wins, "episodes": n, "rate": wins / n, "wilson95": [low, high]}


def _paired(ensemble: dict[int, bool], member: dict[int, bool]) -> dict:
    seeds = sorted(ensemble)
    both = sum(ensemble[s] and member[s] for s in seeds)
    only_ensemble = sum(ensemble[s] and not member[s] for s in seeds)
    only_member = sum(member[s] and not ensemble[s] for s in seeds)
    neither = len(seeds) - both - only_ensemble - only_member
    return {"both": both, "only_ensemble": only_ensemble, "only_member": only_member, "neither": neither,
            "mcnemar_p": mcnemar_exact(only_ensemble, only_member)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("name", help="output stem under docs/results/")
    parser.add_argument("ensemble", help="results.json of the ensemble's talker-rl eval")
    parser.add_argument("members", nargs="+", help="results.json of each member's talker-rl eval (same episodes)")
    parser.add_argument("--command", required=True, help="the exact talker-rl eval command of the ensemble")
    parser.add_argument("--member-command", default="", help="the talker-rl eval command of one member")
    parser.add_argument("--out-dir", default=str(Path(__file__).parent))
    args = parser.parse_args()

    ensemble = json.loads(Path(args.ensemble).read_text())
    members = [json.loads(Path(p).read_text()) for p in args.members]
    for path, member in zip(args.members, members):
        for field in _PROTOCOL:
            if member["protocol"].get(field) != ensemble["protocol"].get(field):
                raise ValueError(
                    f"{path} has protocol {field}={member['protocol'].get(field)!r} but the ensemble has "
                    f"{ensemble['protocol'].get(field)!r}: evaluate the members on the same episodes."
                )
    ens = _successes(ensemble)
    own = [_successes(m) for m in members]
    n = len(ens)
    rows = []
    for path, member, outcomes in zip(args.members, members, own):
        rows.append({"checkpoint": member["checkpoint"], "results": path, **_rate(sum(outcomes.values()), n),
                     "paired_with_ensemble": _paired(ens, outcomes)})
    pooled_pairs = {key: sum(r["paired_with_ensemble"][key] for r in rows)
                    for key in ("both", "only_ensemble", "only_member", "neither")}
    pooled_pairs["mcnemar_p"] = mcnemar_exact(pooled_pairs["only_ensemble"], pooled_pairs["only_member"])
    pooled_wins = sum(r["successes"] for r in rows)
    # how episode-specific the failures are: episodes solved by k of the members (k = 0 .. members)
    by_k = [sum(sum(o[s] for o in own) == k for s in ens) for k in range(len(own) + 1)]
    ensemble_by_k = [sum(ens[s] for s in ens if sum(o[s] for o in own) == k) for k in range(len(own) + 1)]
    out = {
        "ensemble": {"members": ensemble["protocol"].get("ensemble"), **_rate(sum(ens.values()), n),
                     "results": args.ensemble},
        "members": rows,
        "members_pooled": {**_rate(pooled_wins, n * len(rows)), "paired_with_ensemble": pooled_pairs},
        "episodes_solved_by_k_members": {str(k): {"episodes": by_k[k], "ensemble_successes": ensemble_by_k[k]}
                                         for k in range(len(own) + 1)},
        "protocol": {k: ensemble["protocol"].get(k) for k in _PROTOCOL},
        "task": ",".join(ensemble["tasks"]),  # results.json: {task: summary}
        "command": args.command,
        "member_command": args.member_command,
        "regenerate": "python docs/results/make_ensemble_json.py " + " ".join([args.name, args.ensemble, *args.members])
        + " --command '...' --member-command '...'",
    }
    out_dir = Path(args.out_dir)
    (out_dir / f"{args.name}.json").write_text(json.dumps(out, indent=2) + "\n")

    def pct(r):
        return f"{r['successes']}/{r['episodes']} = {100 * r['rate']:.0f} % [{100 * r['wilson95'][0]:.0f}, " \
               f"{100 * r['wilson95'][1]:.0f}]"

    lines = [f"# {args.name}", "", f"Ensemble command: `{args.command}`", ""]
    if args.member_command:
        lines += [f"Member command (one of them): `{args.member_command}`", ""]
    lines += ["| policy | successes [95 % CI] | both | only ensemble | only member | neither | McNemar p |",
              "|---|---|---|---|---|---|---|",
              f"| ensemble of {len(rows)} | {pct(out['ensemble'])} | | | | | |"]
    for r in rows:
        p = r["paired_with_ensemble"]
        lines.append(f"| {r['checkpoint']} | {pct(r)} | {p['both']} | {p['only_ensemble']} | {p['only_member']} | "
                     f"{p['neither']} | {p['mcnemar_p']:.3g} |")
    p = pooled_pairs
    lines.append(f"| members pooled | {pct(out['members_pooled'])} | {p['both']} | {p['only_ensemble']} | "
                 f"{p['only_member']} | {p['neither']} | {p['mcnemar_p']:.3g} |")
    lines += ["", "Episodes solved by k of the members (and by the ensemble among them): " + ", ".join(
        f"k={k}: {by_k[k]} ({ensemble_by_k[k]})" for k in range(len(own) + 1)) + "."]
    lines += ["", "Paired by episode seed: the ensemble's episode against the same episode of each member. The pooled "
              "p-value treats the members' pairs as independent, which they are not (one ensemble episode is paired "
              "with every member), so read it as indicative.", ""]
    (out_dir / f"{args.name}.md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
