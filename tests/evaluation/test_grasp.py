"""first_grasp: which object the first closed gripper went for, hand-computed; its rows in both evaluation paths."""
import math

import pytest
import torch

from talker_rl.evaluation import first_grasp, summarize_task


def test_first_closed_gripper_picks_the_nearest_slot():
    eef = torch.tensor([[0.0, 0.0, 0.5], [0.31, 0.0, 0.04], [0.1, 0.1, 0.1]])
    opened = torch.tensor([True, False, True])
    objects = torch.tensor([[[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.3, 0.3, 0.0]]]).expand(3, 3, 3)
    slot, distance = first_grasp(eef, opened, objects)
    assert slot == 1 and distance == pytest.approx(math.hypot(0.01, 0.04))
    # the first closed observation decides, not a later, nearer one
    opened = torch.tensor([False, False, True])
    assert first_grasp(eef, opened, objects) == (0, pytest.approx(0.5))
    assert first_grasp(eef, torch.ones(3, dtype=torch.bool), objects) == (None, None)


def test_two_arms_and_empty_slots():
    # [T=2, A=2]: the left arm (index 1) closes first, next to slot 2; slot 0 is empty (NaN) and never chosen
    eef = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]])
    opened = torch.tensor([[True, True], [True, False]])
    objects = torch.tensor([[math.nan, math.nan, math.nan], [0.0, 0.0, 0.1], [1.0, 0.0, 0.2]]).expand(2, 3, 3)
    assert first_grasp(eef, opened, objects) == (2, pytest.approx(0.2))
    objects = torch.full((2, 2, 3), math.nan)
    assert first_grasp(eef, opened, objects) == (None, None)


def test_mismatched_inputs_are_refused():
    with pytest.raises(ValueError, match=r"first_grasp: eef_pos \(3, 1, 3\), gripper_open \(2, 1\) and object_pos "
                                         r"\(3, 2, 3\) must have the same steps"):
        first_grasp(torch.zeros(3, 3), torch.ones(2, dtype=torch.bool), torch.zeros(3, 2, 3))


def test_summary_counts_grasps_and_target_grasps():
    row = {"success": False, "steps": 10, "decisions": 3, "decisions_with_evidence": 1, "tool_calls": {"depth": 2},
           "timing": {"decision_ms": 5.0, "step_ms": 1.0}}
    rows = [{**row, "first_grasp_slot": 0}, {**row, "first_grasp_slot": 2}, {**row, "first_grasp_slot": None}, row]
    summary = summarize_task(rows)
    assert (summary["first_grasps"], summary["first_grasp_target"]) == (2, 1)


def test_evaluation_rows_report_the_first_grasp_of_their_rollout():
    from talker_rl import schema
    from talker_rl.data import EvidenceConfig
    from talker_rl.evaluation import evaluate_on_collector, save_policy
    from talker_rl.modules import InContextVLA

    torch.manual_seed(3)
    policy = InContextVLA(action_dim=4, chunk_size=4, num_bins=16, state_dim=4, hidden_size=32, num_layers=1,
                          num_heads=2, image_patch_size=8, image_grid_size=2)
    import tempfile
    from pathlib import Path

    path = Path(tempfile.mkdtemp()) / "policy"
    save_policy(policy, path, {"kind": "in-context", "evidence": EvidenceConfig(period=2, seed=0).to_dict(),
                               "env": "testing:point", "image_size": [16, 16]})
    results = evaluate_on_collector(path, backend="local", keep_rollouts=True, env="testing:point", episodes=4,
                                    seed=700, max_steps=24, replan_every=4, progress=False)
    grasped = 0
    for row in results["episodes"]:
        nxt = results["rollouts"]["testing:point"][row["seed"]]["next"][: row["decisions"]]
        expected = first_grasp(nxt[schema.EEF_POS_KEY], nxt[schema.GRIPPER_OPEN_KEY], nxt[schema.OBJECT_POS_KEY])
        assert (row["first_grasp_slot"], row["first_grasp_distance"]) == (
            expected[0], None if expected[1] is None else round(expected[1], 4))
        grasped += row["first_grasp_slot"] is not None
    assert grasped >= 1, "the random policy never closed its gripper: pick another seed"
    task = results["tasks"]["testing:point"]
    assert task["first_grasps"] == grasped and task["first_grasp_target"] == grasped  # one object: slot 0


def test_grasp_fields_without_robot_or_object_entries_are_none():
    from tensordict import TensorDict

    from talker_rl import schema
    from talker_rl.evaluation import grasp_fields

    observations = TensorDict({schema.EEF_POS_KEY: torch.zeros(2, 1, 3),
                               schema.GRIPPER_OPEN_KEY: torch.tensor([[True], [False]])}, batch_size=[2])
    assert grasp_fields(observations) == {"first_grasp_slot": None, "first_grasp_distance": None}
    observations.set(schema.OBJECT_POS_KEY, torch.tensor([[[0.0, 0.0, 0.12345678]]]).expand(2, 1, 3))
    assert grasp_fields(observations) == {"first_grasp_slot": 0, "first_grasp_distance": 0.1235}
