"""A perception backend that may fail: errors and overruns become abstentions, counted (the backend fault policy).

:class:`GuardedBackend` wraps any backend of the cascade (detector, VLM
locator, depth). A call that raises, or that has not returned within
``time_budget_s`` seconds, is answered with the backend kind's abstention
instead:

* detector: no detection for any query (``[[]] * len(queries)``): the slot
  stays unlocated, and the cascade asks its VLM fallback as for any miss;
* locator: ``LocatorAnswer()`` (no coordinates, no description): the slot is
  described as not located;
* depth: a NaN map of the image's size: no 3-D position for that frame.

The episode goes on; ``errors`` and ``timeouts`` count the faults (``faults``
their sum) and the first ones are logged as warnings. A call over budget
keeps running in its daemon thread and its late result is dropped (a Python
thread cannot be stopped); without ``time_budget_s`` the backend runs
inline and only errors are caught.
"""
from __future__ import annotations

import logging
import threading
import time
from typing import Any, Literal

import numpy as np

from talker_rl.tools._types import LocatorAnswer

__all__ = ["GuardedBackend", "BACKEND_KINDS"]

BACKEND_KINDS = ("detector", "locator", "depth")
_log = logging.getLogger("talker_rl")
_LOGGED = 5  # warnings per guard; the counters keep counting


class GuardedBackend:
    """Wrap a perception backend so that its errors and overruns abstain (see the module docstring).

    Args:
        backend (callable): ``backend(image, queries, context)`` (detector),
            ``backend(image, query, context)`` (locator) or
            ``backend(image, context)`` (depth).
        kind (str): ``"detector"``, ``"locator"`` or ``"depth"``.

    Keyword Args:
        time_budget_s (float, optional): seconds a call may take (``None``: no limit).

    Raises:
        TypeError: for a non-callable backend.
        ValueError: for an unknown kind or a budget <= 0.

    Examples:
        >>> def broken(image, queries, context):
        ...     raise RuntimeError("CUDA error")
        >>> guard = GuardedBackend(broken, "detector")
        >>> guard(np.zeros((8, 8, 3), np.uint8), ["red cube"], {}), guard.errors
        ([[]], 1)
    """

    def __init__(self, backend, kind: Literal["detector", "locator", "depth"], *,
                 time_budget_s: float | None = None) -> None:
        if not callable(backend):
            raise TypeError(f"GuardedBackend: backend must be callable, got {type(backend).__name__}.")
        if kind not in BACKEND_KINDS:
            raise ValueError(f"Unknown backend kind {kind!r}. Available: {list(BACKEND_KINDS)}.")
        if time_budget_s is not None and not float(time_budget_s) > 0:
            raise ValueError(f"time_budget_s must be > 0 seconds (or None), got {time_budget_s}.")
        self.backend = backend
        self.kind = kind
        self.time_budget_s = None if time_budget_s is None else float(time_budget_s)
        self.calls = 0
        self.errors = 0
        self.timeouts = 0

    @property
    def faults(self) -> int:
        """Calls answered with an abstention because the backend raised or overran its budget."""
        return self.errors + self.timeouts

    def __getstate__(self) -> dict:
        return dict(self.__dict__)

    def _abstain(self, args: tuple) -> Any:
        if self.kind == "detector":
            return [[] for _ in args[1]]
        if self.kind == "locator":
            return LocatorAnswer()
        image = np.asarray(args[0])
        return np.full(image.shape[:2], np.nan, dtype=np.float32)

    def _warn(self, what: str) -> None:
        if self.faults <= _LOGGED:
            _log.warning("%s backend %s %s; this slot abstains (fault %d of this backend)%s", self.kind,
                         type(self.backend).__name__, what, self.faults,
                         "; further faults are only counted" if self.faults == _LOGGED else "")

    def __call__(self, *args):
        self.calls += 1
        if self.time_budget_s is None:
            try:
                return self.backend(*args)
            except Exception as error:  # noqa: BLE001 - the fault policy: any backend error abstains
                self.errors += 1
                self._warn(f"raised {type(error).__name__}: {error}")
                return self._abstain(args)
        box: dict[str, Any] = {}

        def target() -> None:
            try:
                box["value"] = self.backend(*args)
            except BaseException as error:  # noqa: BLE001 - handed back to the caller's thread
                box["error"] = error

        start = time.perf_counter()
        thread = threading.Thread(target=target, name=f"guarded-{self.kind}", daemon=True)
        thread.start()
        thread.join(self.time_budget_s)
        if thread.is_alive():
            self.timeouts += 1
            self._warn(f"took more than its budget of {self.time_budget_s:g} s")
            return self._abstain(args)
        if "error" in box:
            error = box["error"]
            if not isinstance(error, Exception):
                raise error
            self.errors += 1
            self._warn(f"raised {type(error).__name__}: {error} after {time.perf_counter() - start:.3f} s")
            return self._abstain(args)
        return box["value"]
