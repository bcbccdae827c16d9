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

    :meth:`pause` stops collections until the next :meth:`freeze`, for a phase that allocates
    mostly long-lived objects (compiling the minibatch step: its cyclic garbage is a few MiB,
    against a second of collections). The exit hands every frozen object back to the collector,
    and collections back on if they were, so a sweep worker running job after job does not keep
    the cyclic garbage of the jobs it has finished.

    Examples:
        >>> import gc
        >>> with FrozenHeap() as heap:
        ...     frozen_on_entry = gc.get_freeze_count()
        ...     heap.pause()
        ...     kept = [[] for _ in range(1000)]
        ...     paused = not gc.isenabled()
        ...     heap.freeze()
        ...     paused, gc.isenabled(), gc.get_freeze_count() >= frozen_on_entry + 1000
        (True, True, True)
        >>> gc.get_freeze_count(), gc.isenabled()
        (0, True)
    """

    def __enter__(self) -> FrozenHeap:
        self._collecting = gc.isenabled()
        gc.freeze()
        return self

    def pause(self) -> None:
        """Collect nothing until :meth:`freeze`."""
        gc.disable()

    def freeze(self) -> None:
        """Freeze what has been allocated since (after compiling the step, for instance), and
        collect again after a :meth:`pause`."""
        gc.freeze()
        if self._collecting:
            gc.enable()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        gc.unfreeze()
        if self._collecting:
            gc.enable()
