"""The package's two parts stay apart: the library imports no application code or extra."""

import ast
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import torchrl_sd

PACKAGE = Path(torchrl_sd.__file__).parent
REPO = Path(__file__).resolve().parents[1]
APPLICATION = ("training", "report")
# what only the extras install: the library must not import any of them
EXTRAS = ("gymnasium", "mujoco", "dm_control", "hydra", "omegaconf", "wandb", "tqdm")
EXTRAS += ("matplotlib", "pandas", "ale_py", "cv2", "tensorboard", "submitit")
EXTRAS += ("transformers", "tokenizers")


def library_files() -> list[Path]:
    return [
        path
        for path in PACKAGE.rglob("*.py")
        if path.relative_to(PACKAGE).parts[0] not in APPLICATION
    ]


def imported_modules(source: str) -> set[str]:
    modules = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            modules.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            modules.add(node.module)
    return modules


def test_library_files_are_found():
    names = {path.relative_to(PACKAGE).as_posix() for path in library_files()}
    assert {"masks.py", "stats.py", "objectives/ppo.py", "hooks.py"} <= names
    assert not any(name.startswith(APPLICATION) for name in names)


def test_no_library_module_names_the_application():
    """Imports, docstrings and doctests alike: the text never mentions the application."""
    for path in library_files():
        text = path.read_text()
        for part in ("torchrl_sd.training", "torchrl_sd.report", "recipes/"):
            assert part not in text, f"{path.relative_to(PACKAGE)} mentions {part}"
        for module in imported_modules(text):
            assert module.split(".")[0] not in EXTRAS, f"{path} imports {module}"


def run_python(code: str) -> str:
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=False, timeout=300
    )
    assert result.returncode == 0, result.stderr
    return result.stdout


def test_importing_every_public_name_loads_no_extra():
    """No extra beyond what TorchRL itself imports when it finds one installed (mujoco, tqdm)."""
    torchrl_alone = run_python(
        "import sys, torchrl, torchrl.envs, torchrl.modules, torchrl.objectives, torchrl.trainers\n"
        "print(' '.join(sorted(m.split('.')[0] for m in sys.modules)))\n"
    ).split()
    out = run_python(
        "import sys, torchrl_sd\n"
        "for name in torchrl_sd.__all__: getattr(torchrl_sd, name)\n"
        "print(' '.join(sorted(m.split('.')[0] for m in sys.modules)))\n"
        "print('training' if 'torchrl_sd.training' in sys.modules else '')\n"
    )
    loaded, training = out.splitlines()[0].split(), out.splitlines()[1]
    assert "torchrl" in loaded
    assert not (set(loaded) - set(torchrl_alone)) & set(EXTRAS)
    assert training == ""


def test_report_imports_without_torch():
    out = run_python(
        "import sys\n"
        "import torchrl_sd.report\n"
        "from torchrl_sd.report import cells, cli, plots\n"
        "from torchrl_sd.report import runs, stats, tables\n"
        "print('torch' in sys.modules, 'tensordict' in sys.modules)\n"
    )
    assert out.split() == ["False", "False"]


def test_train_summary_uses_the_shared_definitions():
    """recipes/train.py's summary.json and the report: one definition of the final returns."""
    tree = ast.parse((REPO / "recipes" / "train.py").read_text())
    [function] = [n for n in ast.walk(tree) if getattr(n, "name", "") == "final_summary"]
    calls = [n.func for n in ast.walk(function) if isinstance(n, ast.Call)]
    assert {"final_return", "final_eval_return"} <= {getattr(f, "id", "") for f in calls}
    assert not any(isinstance(node, ast.Slice) for node in ast.walk(function))  # no own window


def test_git_keeps_records_under_docs_results():
    """A record written where the docs say (docs/results/<sweep>/runs/) is not ignored by git."""
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout")
    for path in ("docs/results/main1m/runs/algo=ppo,seed=0.run.json.gz", "docs/results/x/runs/r"):
        check = subprocess.run(
            ["git", "check-ignore", "--no-index", "-v", path], cwd=REPO, capture_output=True
        )
        assert check.returncode == 1, f"git ignores {path}: {check.stdout.strip()}"
