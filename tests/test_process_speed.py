"""What a whole recipe process does to start fast: the compile choice, the GC, lazy imports.

See docs/performance.md, "Speed options of the recipe".
"""

from __future__ import annotations

import gc
import subprocess
import sys

import pytest
import torch
from recipe_train import ROOT, compose_config, load_recipe, train_in_process

from torchrl_sd.training import validation
from torchrl_sd.training.builders import (
    COMPILE_BREAK_EVEN_STEPS,
    compiles_minibatch_step,
    planned_minibatch_steps,
    start_vector_isa_probe,
)
from torchrl_sd.training.heap import FrozenHeap
from torchrl_sd.training.validation import ConfigError, validate_config

# -- compile=auto ---------------------------------------------------------------------------------


def test_planned_steps_are_iterations_times_the_steps_of_one():
    # SD-PPO on HalfCheetah: batches of 2,048 frames, 10 epochs of 2,048 / 512 = 4 minibatches
    cfg = compose_config("algo=sd_ppo", "env=halfcheetah", "total_frames=102400")
    assert planned_minibatch_steps(cfg) == 50 * 10 * 4
    # the frames past the last whole batch are not trained on
    cfg = compose_config("algo=sd_ppo", "env=halfcheetah", "total_frames=104447")
    assert planned_minibatch_steps(cfg) == 50 * 10 * 4
    # SD-ESPO: minibatches of the whole batch, 10 epochs at most
    cfg = compose_config("algo=sd_espo", "env=halfcheetah", "total_frames=20480")
    assert planned_minibatch_steps(cfg) == 10 * 10 * 1
    # SD-TRPO: 80 critic steps per batch of 1,024 frames; the actor's step is not Adam's
    cfg = compose_config("algo=sd_trpo", "env=halfcheetah", "total_frames=20480")
    assert planned_minibatch_steps(cfg) == 20 * 80


def test_auto_compiles_from_the_break_even_on():
    assert COMPILE_BREAK_EVEN_STEPS == 2500
    # 40 steps an iteration: 62 iterations plan 2,480 steps, 63 plan 2,520
    below = compose_config("algo=sd_ppo", "env=halfcheetah", f"total_frames={62 * 2048}")
    above = compose_config("algo=sd_ppo", "env=halfcheetah", f"total_frames={63 * 2048}")
    assert not compiles_minibatch_step(below)
    assert compiles_minibatch_step(above)
    # 5 epochs, 20 steps an iteration: 125 iterations plan exactly 2,500
    exactly = compose_config("algo=sd_ppo", "algo.epochs=5", f"total_frames={125 * 2048}")
    assert planned_minibatch_steps(exactly) == 2500
    assert compiles_minibatch_step(exactly)
    assert not compiles_minibatch_step(above, compiler_available=False)
    # the default: the 1M-frame run compiles
    assert compiles_minibatch_step(compose_config("algo=sd_ppo", "env=halfcheetah"))


@pytest.mark.parametrize("value", [True, False])
def test_compile_true_and_false_are_obeyed_whatever_the_length(value):
    for frames in (2048, 10_000_000):
        cfg = compose_config(
            "env=halfcheetah", f"compile={str(value).lower()}", f"total_frames={frames}"
        )
        assert compiles_minibatch_step(cfg) is value


@pytest.mark.parametrize(("frames", "compiled"), [(2048, False), (63 * 2048, True)])
def test_the_recipe_builds_its_step_as_auto_decides(monkeypatch, frames, compiled):
    recipe = load_recipe()
    built = []

    def minibatch_step(*args, compile, **kwargs):
        built.append(compile)

    monkeypatch.setattr(recipe, "MinibatchStep", minibatch_step)
    cfg = compose_config("algo=sd_ppo", "env=halfcheetah", "device=cpu", f"total_frames={frames}")
    module = torch.nn.Linear(2, 2)
    recipe.make_optimizer(cfg, module, module)
    assert built == [compiled]


def test_auto_without_a_compiler_trains_eagerly_and_true_is_refused(monkeypatch):
    monkeypatch.setattr(validation, "_cxx_compiler", lambda: None)
    validate_config(compose_config("env=hopper", "device=cpu", "compile=auto"))
    with pytest.raises(ConfigError, match="C\\+\\+ compiler"):
        validate_config(compose_config("env=hopper", "device=cpu", "compile=true"))
    assert not validation.cxx_compiler_available(compose_config("device=cpu"))


def test_a_bad_compile_value_names_the_choices():
    with pytest.raises(ConfigError, match="compile must be true, false or auto, got 'maybe'"):
        validate_config(compose_config("env=hopper", "device=cpu", "compile=maybe"))


# -- the cyclic GC ----------------------------------------------------------------------------


def test_frozen_heap_freezes_on_entry_and_on_demand_and_unfreezes_on_exit():
    before = [[] for _ in range(1000)]
    with FrozenHeap() as heap:
        on_entry = gc.get_freeze_count()
        assert on_entry >= len(before)
        heap.pause()
        assert not gc.isenabled()
        after = [[] for _ in range(1000)]
        heap.freeze()
        assert gc.isenabled()
        assert gc.get_freeze_count() >= on_entry + len(after)
    assert gc.get_freeze_count() == 0


def test_a_failure_while_paused_unfreezes_and_collects_again():
    with pytest.raises(RuntimeError), FrozenHeap() as heap:
        heap.pause()
        raise RuntimeError("compiling failed")
    assert gc.isenabled()
    assert gc.get_freeze_count() == 0


def test_training_hands_every_frozen_object_back(tmp_path):
    cfg = compose_config("env=hopper", "compile=false", "total_frames=2048", "progress=false")
    cfg.eval.interval_frames = 0
    gc.freeze()
    train_in_process(cfg, tmp_path / "run")
    assert gc.get_freeze_count() == 0
    assert gc.isenabled()


def test_the_recipe_imports_with_the_gc_on_afterwards_and_its_imports_frozen():
    # a fresh process: importing the recipe (torch, tensordict, TorchRL, Hydra) leaves the GC
    # enabled, the imported objects frozen (torch alone creates far more than 100,000), and
    # neither W&B nor TorchRL's trainers (ESPO's stopper) imported for a default CSV run
    script = (
        "import gc, sys\n"
        f"sys.path.insert(0, {str(ROOT / 'tests')!r})\n"
        "from recipe_train import load_recipe\n"
        "load_recipe()\n"
        "print(gc.isenabled(), gc.get_freeze_count() > 100_000,\n"
        "      [m for m in ('wandb', 'torchrl.trainers') if m in sys.modules])\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=300, cwd=ROOT
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.split("\n")[-2] == "True True []"


def test_the_vector_isa_probe_runs_in_its_thread():
    from torch._inductor.cpu_vec_isa import valid_vec_isa_list

    valid_vec_isa_list.cache_clear()
    thread = start_vector_isa_probe()
    assert thread.daemon
    thread.join(timeout=300)
    # the probe's answer is cached for Inductor to find: computed once, in that thread
    assert valid_vec_isa_list.cache_info().currsize == 1


class ProbeStarted(Exception):
    pass


def test_training_starts_the_probe_only_when_it_compiles_on_the_cpu(monkeypatch, tmp_path):
    recipe = load_recipe()

    def probe():
        raise ProbeStarted

    monkeypatch.setattr(recipe, "start_vector_isa_probe", probe)
    overrides = ("env=hopper", "device=cpu", "total_frames=2048", "progress=false")
    compiled = compose_config(*overrides, "compile=true")
    compiled.eval.interval_frames = 0
    with pytest.raises(ProbeStarted):
        train_in_process(compiled, tmp_path / "compiled")
    # compile=auto on one batch trains eagerly: no probe
    eager = compose_config(*overrides)
    eager.eval.interval_frames = 0
    train_in_process(eager, tmp_path / "eager")


def test_the_first_iteration_updates_without_collections_and_the_next_with(monkeypatch, tmp_path):
    recipe = load_recipe()
    run_epochs, collecting = recipe.run_epochs, []

    def recorded(*args, **kwargs):
        collecting.append(gc.isenabled())
        return run_epochs(*args, **kwargs)

    monkeypatch.setattr(recipe, "run_epochs", recorded)
    cfg = compose_config("env=hopper", "compile=false", "total_frames=4096", "progress=false")
    cfg.eval.interval_frames = 0
    train_in_process(cfg, tmp_path / "run")
    assert collecting == [False, True]
    assert gc.isenabled()
