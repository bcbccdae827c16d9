"""Single simulators behind one small interface, with an exact, restorable state.

A simulator is one environment instance: ``reset() -> obs``, ``step(action) -> (obs, reward,
terminated, truncated)``, and ``get_state()``/``set_state()`` that capture *everything* the next
steps depend on (physics, RNG, time limit, frame buffers), so a run resumed from a checkpoint
continues exactly where it was killed. The state is plain data (NumPy arrays, numbers, strings,
bytes, lists and dicts), never a pickled object: a checkpoint holding it loads without running
code (:mod:`torchrl_sd.training.checkpoint`).
"""

from __future__ import annotations

import copy
from collections import deque
from typing import Any, Protocol

import numpy as np


class Simulator(Protocol):
    """What :class:`~torchrl_sd.training.envs.SimulatorVectorEnv` needs of one environment."""

    observation_shape: tuple[int, ...]
    observation_dtype: np.dtype
    action_shape: tuple[int, ...]
    action_low: np.ndarray | None
    action_high: np.ndarray | None
    num_actions: int | None

    def reset(self) -> np.ndarray: ...

    def seed(self, seed: int) -> None: ...

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool]: ...

    def get_state(self) -> Any: ...

    def set_state(self, state: Any) -> None: ...


def wrapper_state_attributes() -> dict[type, tuple[str, ...]]:
    """Per Gymnasium wrapper class, the attributes that carry its state between steps.

    Keyed by the classes themselves: a wrapper not listed here (a new one after a Gymnasium
    upgrade, or a subclass) is refused by :class:`GymnasiumSimulator`, since its state would
    be missing from a checkpoint and a resumed run would not continue exactly.
    """
    from gymnasium import wrappers

    return {
        wrappers.TimeLimit: ("_elapsed_steps",),
        wrappers.OrderEnforcing: ("_has_reset",),
        wrappers.AtariPreprocessing: ("obs_buffer", "lives", "game_over"),
        # stacked_obs is only the buffer that obs_queue is concatenated into
        wrappers.FrameStackObservation: ("obs_queue",),
    }


class GymnasiumSimulator:
    """A Gymnasium environment (MuJoCo or ALE) seeded once at its first reset.

    Args:
        env_id: a registered Gymnasium id, e.g. ``"HalfCheetah-v5"`` or ``"ALE/Pong-v5"``.
        seed: the seed of the first reset (later resets continue the environment's RNG).
        atari: apply the standard Atari preprocessing (no-op reset up to 30, frame skip 4,
            84x84 grayscale, frame stack 4, no sticky actions).
        **kwargs: forwarded to ``gymnasium.make``.
    """

    def __init__(self, env_id: str, seed: int, *, atari: bool = False, **kwargs: Any) -> None:
        import gymnasium as gym

        self._state_attributes = wrapper_state_attributes()

        if atari:
            import ale_py

            gym.register_envs(ale_py)
            env = gym.make(
                env_id,
                frameskip=1,
                repeat_action_probability=0.0,
                disable_env_checker=True,
                **kwargs,
            )
            env = gym.wrappers.AtariPreprocessing(
                env, noop_max=30, frame_skip=4, screen_size=84, grayscale_obs=True
            )
            env = gym.wrappers.FrameStackObservation(env, 4)
        else:
            # the passive checker costs time every step and its state is not worth restoring
            env = gym.make(env_id, disable_env_checker=True, **kwargs)
        self.env = env
        self._wrapper_attributes()  # refuse an unknown wrapper now, not at the first checkpoint
        self._seed: int | None = seed
        space = env.observation_space
        self.observation_shape = tuple(space.shape)
        self.observation_dtype = space.dtype
        action_space = env.action_space
        if isinstance(action_space, gym.spaces.Discrete):
            self.num_actions = int(action_space.n)
            self.action_shape = ()
            self.action_low = self.action_high = None
        else:
            self.num_actions = None
            self.action_shape = tuple(action_space.shape)
            self.action_low = action_space.low.astype(np.float32)
            self.action_high = action_space.high.astype(np.float32)

    def reset(self) -> np.ndarray:
        observation, _ = self.env.reset(seed=self._seed)
        self._seed = None
        return np.asarray(observation)

    def seed(self, seed: int) -> None:
        """Seed the next reset, as ``seed`` at construction does."""
        self._seed = seed

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool]:
        observation, reward, terminated, truncated, _ = self.env.step(action)
        return np.asarray(observation), float(reward), bool(terminated), bool(truncated)

    def _wrappers(self) -> list[Any]:
        chain, env = [], self.env
        while hasattr(env, "env"):
            chain.append(env)
            env = env.env
        return chain

    def get_state(self) -> dict[str, Any]:
        import mujoco

        unwrapped = self.env.unwrapped
        state: dict[str, Any] = {
            "seed": self._seed,
            "np_random": copy.deepcopy(unwrapped.np_random.bit_generator.state),
            "wrappers": [
                {name: _plain_copy(getattr(wrapper, name)) for name in attributes}
                for wrapper, attributes in self._wrapper_attributes()
            ],
        }
        if hasattr(unwrapped, "ale"):
            state["ale"] = unwrapped.ale.cloneState(include_rng=True).serialize()
        elif hasattr(unwrapped, "data"):
            spec = mujoco.mjtState.mjSTATE_INTEGRATION
            physics = np.empty(mujoco.mj_stateSize(unwrapped.model, spec))
            mujoco.mj_getState(unwrapped.model, unwrapped.data, physics, spec)
            state["mujoco"] = physics
        else:
            raise TypeError(
                f"{type(unwrapped).__qualname__} is neither a MuJoCo nor an ALE environment: "
                "GymnasiumSimulator cannot save its state as plain data."
            )
        return state

    def set_state(self, state: dict[str, Any]) -> None:
        import mujoco

        unwrapped = self.env.unwrapped
        self._seed = state["seed"]
        unwrapped.np_random.bit_generator.state = state["np_random"]
        for wrapper, attributes in zip(self._wrappers(), state["wrappers"], strict=True):
            for name, value in attributes.items():
                current = getattr(wrapper, name)
                if isinstance(current, deque):  # saved as a list
                    value = deque(copy.deepcopy(value), maxlen=current.maxlen)
                setattr(wrapper, name, copy.deepcopy(value))
        if "ale" in state:
            from ale_py import ALEState

            unwrapped.ale.restoreState(ALEState(bytes(state["ale"])))
        else:
            spec = mujoco.mjtState.mjSTATE_INTEGRATION
            physics = np.asarray(state["mujoco"], dtype=np.float64)
            mujoco.mj_setState(unwrapped.model, unwrapped.data, physics, spec)
            mujoco.mj_forward(unwrapped.model, unwrapped.data)

    def _wrapper_attributes(self) -> list[tuple[Any, tuple[str, ...]]]:
        """Each wrapper with its state attributes; ``TypeError`` for a wrapper not known."""
        known = []
        for wrapper in self._wrappers():
            cls = type(wrapper)
            if cls not in self._state_attributes:
                raise TypeError(
                    f"{cls.__module__}.{cls.__qualname__} wraps the simulator, and "
                    "GymnasiumSimulator does not know which of its attributes are state: a "
                    "checkpoint would miss them and a resumed run would not continue exactly. "
                    "List them in torchrl_sd.training.envs.simulators.wrapper_state_attributes."
                )
            known.append((wrapper, self._state_attributes[cls]))
        return known


class DMControlSimulator:
    """A DeepMind Control Suite task with its observation dictionary flattened into one vector.

    ``dm_control`` time limits end episodes as truncations; a zero discount is a termination.

    Args:
        domain: e.g. ``"dog"`` or ``"walker"``.
        task: e.g. ``"run"`` or ``"walk"``.
        seed: the task's random seed.
    """

    def __init__(self, domain: str, task: str, seed: int) -> None:
        from dm_control import suite

        self.env = suite.load(domain, task, task_kwargs={"random": seed})
        spec = self.env.action_spec()
        self.action_shape = tuple(spec.shape)
        self.action_low = spec.minimum.astype(np.float32)
        self.action_high = spec.maximum.astype(np.float32)
        self.num_actions = None
        size = sum(int(np.prod(s.shape)) for s in self.env.observation_spec().values())
        self.observation_shape = (size,)
        self.observation_dtype = np.dtype(np.float64)

    @staticmethod
    def _flatten(observation: dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate(
            [np.asarray(v, dtype=np.float64).ravel() for v in observation.values()]
        )

    def reset(self) -> np.ndarray:
        return self._flatten(self.env.reset().observation)

    def seed(self, seed: int) -> None:
        """Reseed the task's random state (episode initialisation), as at construction."""
        self.env.task.random.seed(seed)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool]:
        time_step = self.env.step(action)
        last = time_step.last()
        terminated = bool(last and time_step.discount == 0)
        return (
            self._flatten(time_step.observation),
            float(time_step.reward or 0.0),
            terminated,
            last and not terminated,
        )

    def get_state(self) -> dict[str, Any]:
        import mujoco

        physics = self.env.physics
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        task = self.env.task
        return {
            "physics": physics.get_state(sig=spec),
            "step_count": int(self.env._step_count),
            "reset_next_step": bool(self.env._reset_next_step),
            "random": list(task.random.get_state(legacy=True)),
            # what a task measures at the start of an episode (e.g. the dog's stand height)
            "task": {
                name: _plain_copy(value)
                for name, value in vars(task).items()
                if isinstance(value, (bool, int, float, np.generic, np.ndarray))
            },
        }

    def set_state(self, state: dict[str, Any]) -> None:
        import mujoco

        physics = self.env.physics
        physics.set_state(
            np.asarray(state["physics"], dtype=np.float64), sig=mujoco.mjtState.mjSTATE_INTEGRATION
        )
        physics.forward()
        self.env._step_count = int(state["step_count"])
        self.env._reset_next_step = bool(state["reset_next_step"])
        name, key, position, has_gauss, cached_gaussian = state["random"]
        self.env.task.random.set_state(
            (str(name), np.asarray(key, dtype=np.uint32), position, has_gauss, cached_gaussian)
        )
        for name, value in state["task"].items():
            setattr(self.env.task, name, copy.deepcopy(value))


def _plain_copy(value: Any) -> Any:
    """A deep copy of ``value`` with deques as lists: plain data for a checkpoint."""
    if isinstance(value, deque):
        return [copy.deepcopy(item) for item in value]
    return copy.deepcopy(value)
