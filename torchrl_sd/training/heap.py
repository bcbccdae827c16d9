"""Keeping Python's cyclic garbage collector off a run's long-lived objects.

A process that has imported torch, tensordict and TorchRL holds about 600,000 objects that live
as long as it does (modules, classes, functions, Dynamo's and Inductor's tables), and compiling
the minibatch step adds more. Every full collection of the cyclic GC traverses all of them: on
a 2-core machine that was a quarter of the recipe's start-up and about a tenth of the first
iteration (docs/performance.md, "Speed options of the recipe"). Objects moved into the GC's
permanent generation (:func:`gc.freeze`) are not traversed; reference counting still frees
whatever is not in a cycle, so only cyclic garbage that exists when the heap is frozen waits
until :func:`gc.unfreeze`.
"""

from __future__ import annotations

import gc
from types import TracebackType


class FrozenHeap:
    """Freeze the objects alive on entry (and at each :meth:`freeze`); unfreeze them on exit.

    The exit hands every frozen object back to the collector, so a sweep worker running job
    after job does not keep the cyclic garbage of the jobs it has finished.

    Examples:
        >>> import gc
        >>> with FrozenHeap() as heap:
        ...     frozen_on_entry = gc.get_freeze_count()
        ...     kept = [[] for _ in range(1000)]
        ...     heap.freeze()
        ...     gc.get_freeze_count() >= frozen_on_entry + 1000
        True
        >>> gc.get_freeze_count()
        0
    """

    def __enter__(self) -> FrozenHeap:
        gc.freeze()
        return self

    def freeze(self) -> None:
        """Freeze what has been allocated since (after compiling the step, for instance)."""
        gc.freeze()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        gc.unfreeze()
