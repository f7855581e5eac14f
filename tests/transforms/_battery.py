"""The TorchRL transform battery, adapted from pytorch/rl's ``TransformBase``.

A test class sets ``make_transform`` (a module-level, picklable factory of the
transform under test, with whatever it needs before it in a Compose),
``out_keys`` (what it must write) and optionally ``env_factory``; it inherits
the battery:

* ``check_env_specs`` on ``TransformedEnv(env, t)``, ``SerialEnv(2, ...)`` and
  ``ParallelEnv(2, ...)`` of transformed envs, and on ``TransformedEnv`` of a
  serial and of a parallel env (batched transform);
* the transform called on a TensorDict without an env, alone and inside a
  ``Compose``;
* inside an ``nn.Module`` pipeline (``TensorDictSequential``) whose next module
  reads its output;
* appended to a replay buffer: ``extend`` raw env data, ``sample`` annotated data;
* no inverse: ``inv`` leaves the data unchanged;
* rows independent: every row of a random replay-buffer sample holds exactly
  (values, NaN-aware) what the transform writes on that row alone;
* state in the TensorDict: the same (input, output) pair of an env step (and
  of a reset) stepped N times through the transform gives the same output;
* seeding: two envs with the same ``set_seed`` give bit-identical rollouts;
  for random transforms (``noise_key``) the same episode seed gives the same
  noise on the same data and another seed other noise; ``ParallelEnv``
  workers draw distinct episode seeds (``EpisodeSeed`` in the pipeline),
  reproducibly.

ParallelEnv workers are started with ``forkserver`` (preloaded with torch,
torchrl and talker_rl): ``fork`` deadlocks once the test process holds an EGL
context, and ``spawn`` costs ~25 s per env on the project machine.
"""
from __future__ import annotations

import functools
import multiprocessing

import pytest
import torch
from tensordict import NonTensorData, NonTensorStack, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import Compose, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from talker_rl import schema
from talker_rl.testing import PointTabletopEnv
from talker_rl.testing._mock_envs import TwoArmTabletopEnv

MP_START = "forkserver"
multiprocessing.set_forkserver_preload(
    ["torch", "torchrl.envs", "mujoco", "talker_rl.transforms", "talker_rl.testing", "_battery"]
)


def point_env(image_size: int = 48) -> PointTabletopEnv:
    return PointTabletopEnv(image_size=image_size)


def two_arm_env(image_size: int = 48) -> TwoArmTabletopEnv:
    return TwoArmTabletopEnv(image_size=image_size)


def transformed(env_factory, transform_factory) -> TransformedEnv:
    return TransformedEnv(env_factory(), transform_factory())


def leaf(td: TensorDictBase, key):
    value = td.get(key)
    assert value is not None, key
    return value


@functools.lru_cache(maxsize=4)
def raw_rollout(env_factory=point_env, steps: int = 6, seed: int = 0) -> TensorDictBase:
    """A rollout of the bare env (no evidence), for the env-free tests."""
    env = env_factory()
    env.set_seed(seed)
    data = env.rollout(steps, break_when_any_done=False)
    env.close()
    return data


class TransformBattery:
    """Mixin: the TorchRL transform battery."""

    #: picklable factory returning the transform (or a Compose ending in it)
    make_transform = None
    #: keys the transform writes (checked in every test)
    out_keys: list = []
    #: a tensor output read by the module of the model test (default: out_keys[0])
    model_key = None
    env_factory = staticmethod(point_env)
    steps = 4
    #: for a random transform: an output its noise moves (None: deterministic)
    noise_key = None

    def _transform(self):
        return type(self).make_transform()

    def _check(self, td: TensorDictBase) -> None:
        for key in self.out_keys:
            assert td.get(key, None) is not None, f"{key} missing"

    # -- env checks -------------------------------------------------------------
    def test_single_trans_env_check(self):
        env = TransformedEnv(self.env_factory(), self._transform())
        env.set_seed(0)
        check_env_specs(env)
        rollout = env.rollout(self.steps, break_when_any_done=False)
        self._check(rollout)
        self._check(rollout["next"])
        env.close()

    def test_serial_trans_env_check(self):
        env = SerialEnv(2, functools.partial(transformed, self.env_factory, type(self).make_transform))
        env.set_seed(0)
        check_env_specs(env)
        self._check(env.rollout(self.steps, break_when_any_done=False))
        env.close()

    def test_parallel_trans_env_check(self):
        env = ParallelEnv(
            2,
            functools.partial(transformed, self.env_factory, type(self).make_transform),
            mp_start_method=MP_START,
        )
        try:
            env.set_seed(0)
            check_env_specs(env)
            self._check(env.rollout(self.steps, break_when_any_done=False))
        finally:
            env.close()

    def test_trans_serial_env_check(self):
        env = TransformedEnv(SerialEnv(2, self.env_factory), self._transform())
        env.set_seed(0)
        check_env_specs(env)
        rollout = env.rollout(self.steps, break_when_any_done=False)
        self._check(rollout)
        env.close()

    def test_trans_parallel_env_check(self, shared_parallel_env):
        if self.env_factory is not point_env:
            pytest.skip("the shared parallel env runs PointTabletopEnv")
        env = TransformedEnv(shared_parallel_env, self._transform())
        env.set_seed(0)
        check_env_specs(env)
        self._check(env.rollout(self.steps, break_when_any_done=False))

    # -- env-free uses ----------------------------------------------------------
    def test_transform_no_env(self):
        data = raw_rollout(self.env_factory).clone()
        out = self._transform()(data)
        self._check(out)
        single = self._transform()(raw_rollout(self.env_factory)[0].clone())
        self._check(single)

    def test_transform_compose(self):
        data = raw_rollout(self.env_factory).clone()
        out = Compose(self._transform())(data)
        self._check(out)

    def test_transform_model(self):
        key = self.model_key or self.out_keys[0]
        probe = TensorDictModule(
            lambda x: torch.nan_to_num(x.float()).reshape(x.shape[0], -1).sum(-1, keepdim=True),
            in_keys=[key],
            out_keys=["probe"],
        )
        model = TensorDictSequential(self._transform(), probe)
        out = model(raw_rollout(self.env_factory).clone())
        self._check(out)
        assert out["probe"].shape == (out.shape[0], 1)

    def test_transform_rb(self):
        rb = ReplayBuffer(storage=LazyTensorStorage(16), batch_size=3)
        rb.append_transform(self._transform())
        rb.extend(raw_rollout(self.env_factory).clone())
        sample = rb.sample()
        assert sample.shape == (3,)
        self._check(sample)

    def test_transform_inverse(self):
        data = raw_rollout(self.env_factory).clone()
        before = set(data.keys(True, True))
        out = self._transform().inv(data.clone())
        assert set(out.keys(True, True)) == before

    # -- rows, state and seeds ----------------------------------------------------
    def _written(self, data: TensorDictBase, out: TensorDictBase) -> list:
        """Keys the transform wrote (wall times excluded: they are measurements)."""
        before = set(data.keys(True, True, is_leaf=_is_leaf))
        keys = [k for k in out.keys(True, True, is_leaf=_is_leaf) if k not in before]
        keys += [k for k in self.out_keys if k not in keys]
        timing = tuple(schema.TOOL_TIME_KEY)
        as_tuple = lambda k: (k,) if isinstance(k, str) else tuple(k)
        return [k for k in keys if as_tuple(k)[-len(timing):] != timing]

    def test_rb_rows_match_rows_alone(self):
        data = raw_rollout(self.env_factory, steps=8, seed=3).clone()
        rb = ReplayBuffer(storage=LazyTensorStorage(16), batch_size=5)
        rb.append_transform(self._transform())
        rb.extend(data.clone())
        torch.manual_seed(0)
        sample, info = rb.sample(return_info=True)
        index = info["index"]
        index = index.tolist() if isinstance(index, torch.Tensor) else list(index)
        assert len(set(index)) > 1, "the sample must mix rows"
        keys = None
        for i, row in enumerate(index):
            alone = self._transform()(data[row].clone())
            keys = keys or self._written(data, alone)
            assert_same(sample[i], alone, keys, f"row {row} (sample position {i})")

    def test_same_tensordict_stepped_n_times(self):
        env = TransformedEnv(self.env_factory(), self._transform())
        env.set_seed(1)
        td = env.reset()
        for _ in range(3):
            td = env.rand_step(td)["next"]
        td_in = env.rand_action(td.clone())
        raw_next = env.base_env._step(env.transform.inv(td_in.clone()))
        outs = [env.transform._step(td_in.clone(), raw_next.clone()) for _ in range(3)]
        keys = self._written(raw_next, outs[0])
        for out in outs[1:]:
            assert_same(out, outs[0], keys, "second step of the same tensordict")
        raw_reset = env.base_env._reset(None)
        resets = [env.transform._reset(raw_reset.empty(), raw_reset.clone()) for _ in range(3)]
        keys = self._written(raw_reset, resets[0])
        for out in resets[1:]:
            assert_same(out, resets[0], keys, "second reset of the same tensordict")
        env.close()

    def _seeded_rollout(self, seed: int) -> TensorDictBase:
        env = TransformedEnv(self.env_factory(), self._transform())
        env.set_seed(seed)
        torch.manual_seed(seed)  # the random policy
        out = env.rollout(self.steps, break_when_any_done=False)
        env.close()
        return out

    def test_seeding(self):
        a, b = self._seeded_rollout(5), self._seeded_rollout(5)
        keys = self._written(raw_rollout(self.env_factory), a)
        assert_same(a, b, keys, "same env seed")
        if self.noise_key is None:
            return
        # the noise, on fixed data: a function of the episode seed and step only
        row = raw_rollout(self.env_factory, steps=8, seed=3)[2].clone()

        def noisy(episode_seed: int):
            td = row.clone()
            td[schema.EPISODE_SEED_KEY] = torch.tensor([episode_seed])
            td[schema.EPISODE_STEP_KEY] = torch.tensor([4])
            return self._transform()(td)

        first, again = noisy(11), noisy(11)
        assert_same(first, again, [self.noise_key], "same episode seed")
        others = [noisy(s).get(self.noise_key) for s in range(12, 20)]
        assert not all(_equal(first.get(self.noise_key), o) for o in others), "other seeds, the same noise"

    def test_parallel_workers_draw_distinct_seeds(self):
        if self.noise_key is None:
            pytest.skip("a deterministic transform (same-seed reproducibility: test_seeding)")

        def run():
            env = ParallelEnv(
                2,
                functools.partial(transformed, self.env_factory, type(self).make_transform),
                mp_start_method=MP_START,
            )
            try:
                env.set_seed(5)
                torch.manual_seed(5)
                return env.rollout(self.steps, break_when_any_done=False)
            finally:
                env.close()

        a, b = run(), run()
        assert_same(a, b, [self.noise_key], "same ParallelEnv seed")
        if a.get(schema.EPISODE_SEED_KEY, None) is not None:
            seeds = a[schema.EPISODE_SEED_KEY][:, 0, 0]
            assert seeds[0] != seeds[1], "both workers drew the same episode seed"


def _is_leaf(cls) -> bool:
    return issubclass(cls, (torch.Tensor, NonTensorData, NonTensorStack)) or not issubclass(cls, TensorDictBase)


def _equal(a, b) -> bool:
    if isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor):
        return a.shape == b.shape and a.dtype == b.dtype and bool(
            (a == b).all() if not a.is_floating_point() else ((a == b) | (a.isnan() & b.isnan())).all()
        )
    to_list = lambda v: v.tolist() if hasattr(v, "tolist") else v
    return to_list(a) == to_list(b)


def assert_same(a: TensorDictBase, b: TensorDictBase, keys, what: str) -> None:
    """Every key holds the same values in ``a`` and ``b`` (NaN equal to NaN)."""
    assert keys, "nothing to compare"
    for key in keys:
        va, vb = a.get(key, None), b.get(key, None)
        assert va is not None and vb is not None, f"{key} missing ({what})"
        assert _equal(va, vb), f"{key} differs ({what}): {va!r} vs {vb!r}"
