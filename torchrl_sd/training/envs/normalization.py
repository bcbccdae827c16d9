"""Running statistics for observation normalisation and reward scaling (see docs/theory.md)."""

from __future__ import annotations

import numpy as np

EPSILON = 1e-8


def _clip(x: np.ndarray, bound: float | None) -> np.ndarray:
    """``np.clip(x, -bound, bound)`` (no clip for ``None``) in two ufuncs, without its wrappers."""
    return x if bound is None else np.minimum(np.maximum(x, -bound), bound)


class RunningMeanStd:
    """Running mean and variance of a stream of batches (the parallel update of Chan et al.).

    NumPy float64 arrays: the environment updates them every step, where small-tensor overhead
    would dominate. The initial count is ``1e-4`` as in OpenAI baselines.

    Args:
        shape: the shape of one sample.

    Examples:
        >>> import numpy as np
        >>> rms = RunningMeanStd(())
        >>> rms.update(np.array([1.0, 2.0, 3.0]))
        >>> round(float(rms.mean), 3), round(float(rms.var), 3)
        (2.0, 0.667)
    """

    def __init__(self, shape: tuple[int, ...]) -> None:
        self.mean = np.zeros(shape)
        self.var = np.ones(shape)
        self.count = 1e-4

    def update(self, batch: np.ndarray) -> None:
        """Fold a batch (first dimension = samples) into the statistics."""
        # plain arithmetic: np.mean/np.var cost more than the maths on one env's batch
        batch_count = batch.shape[0]
        if batch_count == 1:
            # the general update with batch_mean = x and batch_var = 0, to the same bits
            delta = batch[0] - self.mean
            total = self.count + 1
            self.mean = self.mean + delta / total
            self.var = (self.var * self.count + delta**2 * self.count / total) / total
            self.count = total
            return
        batch_mean = batch.sum(0) / batch_count
        centred = batch - batch_mean
        batch_var = (centred * centred).sum(0) / batch_count
        delta = batch_mean - self.mean
        total = self.count + batch_count
        self.mean = self.mean + delta * batch_count / total
        moment = self.var * self.count + batch_var * batch_count
        self.var = (moment + delta**2 * self.count * batch_count / total) / total
        self.count = total

    def standardize(self, x: np.ndarray, clip: float | None) -> np.ndarray:
        """``clip((x - mean) / sqrt(var + 1e-8), -clip, clip)`` as float32."""
        y = (x - self.mean) / np.sqrt(self.var + EPSILON)
        return _clip(y, clip).astype(np.float32)

    def scale(self, x: np.ndarray, clip: float | None) -> np.ndarray:
        """``clip(x / sqrt(var + 1e-8), -clip, clip)`` as float32 (no centring: reward scaling)."""
        y = x / np.sqrt(self.var + EPSILON)
        return _clip(y, clip).astype(np.float32)

    def state_dict(self) -> dict[str, np.ndarray | float]:
        """The statistics, copied."""
        return {"mean": self.mean.copy(), "var": self.var.copy(), "count": self.count}

    def load_state_dict(self, state: dict[str, np.ndarray | float]) -> None:
        """Restore :meth:`state_dict`."""
        self.mean = np.array(state["mean"], dtype=np.float64)
        self.var = np.array(state["var"], dtype=np.float64)
        self.count = float(state["count"])
