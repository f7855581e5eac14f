"""The text call schema: the parser, abstention of unparsed calls, and the format term of the GRPO reward."""
import pytest
import torch
from tensordict import NonTensorStack
from tensordict.nn import TensorDictModuleBase

from talker_rl import schema
from talker_rl.data import build_evidence
from talker_rl.modules import InContextVLA, ToolCallingPolicy, ToolCallRecord, format_tool_call, parse_tool_call
from talker_rl.rl import collect_groups, make_group_env
from talker_rl.testing import PointTabletopEnv

CONFIG = {"seed": 0}
GOOD = '<call>{"tool": "locate", "objects": ["red cube"]}</call>'


# -- the parser -----------------------------------------------------------------------------------------
def test_parse_a_good_call_and_round_trip():
    call = parse_tool_call(f"  {GOOD}\n", objects=["red cube", ""])
    assert (call.emitted, call.ok, call.format_ok, call.tool, call.objects, call.error) == (
        True, True, True, "locate", ("red cube",), "")
    assert parse_tool_call(GOOD, objects=["Red  Cube"]).ok  # case and whitespace do not matter
    text = format_tool_call("locate", ["red cube", "plate"])
    assert parse_tool_call(text, objects=["plate", "red cube"]).objects == ("red cube", "plate")
    none = parse_tool_call("   ")
    assert (none.emitted, none.ok, none.format_ok, none.error) == (False, False, True, "")


@pytest.mark.parametrize("text, error", [
    ('{"tool": "locate", "objects": ["red cube"]}', "not exactly one <call>...</call> block"),
    (GOOD + " then act", "not exactly one <call>...</call> block"),
    (GOOD + GOOD, "not exactly one <call>...</call> block"),
    ('<call>{"tool": "locate", "objects": ["red cube"]</call>', "malformed JSON"),
    ('<call>["locate"]</call>', "JSON object with keys ['objects', 'tool'], got list"),
    ('<call>{"tool": "locate", "objects": ["red cube"], "why": "x"}</call>', "got ['objects', 'tool', 'why']"),
    ('<call>{"tool": "segment", "objects": ["red cube"]}</call>', "unknown tool 'segment' (known: ['locate'])"),
    ('<call>{"tool": "locate", "objects": []}</call>', "objects must be a non-empty list"),
    ('<call>{"tool": "locate", "objects": ["red cube", 3]}</call>', "objects must be a non-empty list"),
    ('<call>{"tool": "locate", "objects": ["red cube", "Red cube"]}</call>', "objects are named twice"),
    ('<call>{"tool": "locate", "objects": ["blue ball"]}</call>', "object 'blue ball' is not in the instruction"),
])
def test_calls_that_do_not_parse(text, error):
    call = parse_tool_call(text, objects=["red cube"])
    assert call.emitted and not call.ok and not call.format_ok and call.tool is None and call.objects == ()
    assert error in call.error


def test_parser_type_error():
    with pytest.raises(TypeError, match="text must be a str"):
        parse_tool_call(None)


# -- a scripted text-calling policy -------------------------------------------------------------------------
class ScriptedTextCaller(TensorDictModuleBase):
    """Acts with ``policy`` and writes, per row, a call text drawn from ``texts`` with its own generator."""

    def __init__(self, policy, texts, seed=0):
        super().__init__()
        self.policy = policy
        self.texts = list(texts)
        self.generator = torch.Generator().manual_seed(seed)
        self.in_keys = list(policy.in_keys)
        self.out_keys = [*policy.out_keys, schema.TOOL_CALL_TEXT_KEY]
        self._tensor_keys = policy._tensor_keys

    @property
    def tensor_keys(self):
        return self.policy.tensor_keys

    def forward(self, td):
        out = self.policy(td)
        picks = torch.randint(len(self.texts), (td.shape[0],), generator=self.generator).tolist()
        out.set(schema.TOOL_CALL_TEXT_KEY, NonTensorStack(*[self.texts[i] for i in picks]))
        return out


class FixedTexts(ScriptedTextCaller):
    def forward(self, td):
        out = self.policy(td)
        out.set(schema.TOOL_CALL_TEXT_KEY, NonTensorStack(*self.texts[: td.shape[0]]))
        return out


def _policy():
    torch.manual_seed(0)
    return InContextVLA(action_dim=4, chunk_size=2, state_dim=4, hidden_size=32, num_layers=1, num_heads=2,
                        image_patch_size=4, image_grid_size=2).eval()


def _rows(n):
    env = PointTabletopEnv(image_size=16)
    rows = []
    for seed in range(n):
        env.set_seed(seed)
        rows.append(env.reset())
    return torch.stack(rows)


def test_unparsed_calls_abstain_and_parsed_calls_inject():
    policy = _policy()
    texts = [GOOD, "", '<call>{"tool": "locate", "objects": ["blue ball"]}</call>', "<call>oops</call>"]
    caller = ToolCallingPolicy(FixedTexts(policy, texts), CONFIG, call_schema="text")
    td = _rows(4)
    with torch.no_grad():
        out = caller(td.clone())
        rendered = list(build_evidence(CONFIG)(td[:1])[schema.CAPTION_KEY])
        called = policy(td[:1].clone().set(schema.CAPTION_KEY, NonTensorStack(*rendered)))
        empty = policy(td.clone().set(schema.CAPTION_KEY, NonTensorStack(*[""] * 4)))
    assert out[schema.TOOL_CALL_PARSED_KEY].squeeze(-1).tolist() == [True, True, False, False]
    assert out[schema.TOOL_CALL_COUNT_KEY].tolist() == [1, 0, 0, 0]  # an unparsed call runs no tool
    assert list(out[schema.CAPTION_KEY]) == [rendered[0], "", "", ""] and rendered[0].startswith("<spatial>")
    assert list(out[schema.TOOL_CALL_TEXT_KEY]) == texts
    assert torch.equal(out["vla_action", "tokens"][:1], called["vla_action", "tokens"])
    assert torch.equal(out["vla_action", "tokens"][1:], empty["vla_action", "tokens"][1:])  # acted without evidence
    assert schema.TOOL_CALL_TEXT_KEY in caller.replay_keys and schema.TOOL_CALL_KEY not in caller.out_keys


def test_text_schema_construction_errors():
    with pytest.raises(ValueError, match="does not list it in its out_keys"):
        ToolCallingPolicy(_policy(), CONFIG, call_schema="text")
    with pytest.raises(ValueError, match="call_schema must be 'token' or 'text'"):
        ToolCallingPolicy(_policy(), CONFIG, call_schema="json")


# -- the format term of the reward ------------------------------------------------------------------------
def test_the_format_reward_follows_the_parsed_calls():
    texts = [GOOD, "", "<call>{malformed</call>"]
    caller = ToolCallingPolicy(ScriptedTextCaller(_policy(), texts, seed=1), CONFIG, call_schema="text")
    env = make_group_env(lambda: PointTabletopEnv(image_size=16), num_envs=4, max_steps=6, tool_calls=True,
                         success_weight=1.0, format_weight=0.5)
    try:
        decisions, episodes = collect_groups(caller, env, seeds=[0, 1], group_size=4, max_steps=6)
    finally:
        env.close()
    stored = list(decisions[schema.TOOL_CALL_TEXT_KEY])
    parsed = [parse_tool_call(t, objects=["red cube"]) for t in stored]
    assert [c != "" for c in decisions[schema.CAPTION_KEY]] == [p.ok for p in parsed]  # evidence only when parsed
    per_episode = decisions[schema.TRAJ_IDS_KEY]
    expected_ok = [all(p.format_ok for p, t in zip(parsed, per_episode.tolist()) if t == traj)
                   for traj in episodes["traj_id"].tolist()]
    expected_calls = [sum(p.ok for p, t in zip(parsed, per_episode.tolist()) if t == traj)
                      for traj in episodes["traj_id"].tolist()]
    assert episodes["format_ok"].tolist() == expected_ok
    assert episodes["tool_calls"].tolist() == expected_calls
    expected = 1.0 * episodes["success"].float() + 0.5 * episodes["format_ok"].float()
    assert torch.equal(episodes["reward"], expected)
    assert 0 < sum(expected_ok) < 8  # the format term differs between episodes: a learning signal
    assert len(set(episodes["reward"].tolist())) > 1


def test_tool_call_record_on_stored_steps():
    from tensordict import TensorDict

    td = TensorDict({schema.TOOL_CALL_PARSED_KEY: torch.tensor([[True], [False]]), "next": {}}, batch_size=[2])
    assert ToolCallRecord()(td)["next", *schema.TOOL_CALL_PARSED_KEY].squeeze(-1).tolist() == [True, False]
    missing = TensorDict({"next": {}}, batch_size=[2])
    assert ToolCallRecord()(missing)["next", *schema.TOOL_CALL_PARSED_KEY].squeeze(-1).tolist() == [True, True]
    with pytest.raises(KeyError, match="ToolCallRecord: forward writes the flag under 'next'"):
        ToolCallRecord()(TensorDict({}, batch_size=[2]))
