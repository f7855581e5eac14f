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
* no inverse: ``inv`` leaves the data unchanged.

ParallelEnv workers are started with ``forkserver`` (preloaded with torch,
torchrl and talker_rl): ``fork`` deadlocks once the test process holds an EGL
context, and ``spawn`` costs ~25 s per env on the project machine.
"""
from __future__ import annotations

import functools
import multiprocessing

import pytest
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import Compose, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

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
