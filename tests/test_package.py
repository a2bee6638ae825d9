import ast
import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_envs_and_trainers_are_inside_the_package_namespace(tmp_path):
    code = (
        "import importlib.util, vlar_torchrl.envs, vlar_torchrl.trainers, os;"
        "print(os.environ['MUJOCO_GL']);"
        "find = importlib.util.find_spec;"
        "print(find('envs') is None, find('trainers') is None)"
    )
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["egl", "True", "True"]


def test_rendering_works_when_torchrl_imported_mujoco_first(tmp_path):
    code = (
        "import torchrl.envs, sys; assert 'mujoco' in sys.modules;"
        "from vlar_torchrl.envs import make_env;"
        "print(make_env('reach', image_size=16).reset()['observation', 'image'].float().std() > 1)"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("tensor(True)")


def _imports(path):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                yield "." * node.level + (node.module or "")
            else:
                yield node.module or ""


def test_import_graph_is_one_way():
    for folder in ("vlar_torchrl", "envs"):
        for path in (ROOT / folder).rglob("*.py"):
            if path.name == "cli.py" and folder == "vlar_torchrl":
                continue  # the application layer
            for name in _imports(path):
                assert "trainers" not in name, f"{path} imports {name}"
    for path in (ROOT / "envs").rglob("*.py"):
        for name in _imports(path):
            assert not name.startswith("vlar_torchrl.") or name.startswith("vlar_torchrl.envs"), (
                f"{path} imports {name}: the environments depend on nothing of the library"
            )
    # the method itself serves any environment: no Meta-World, MuJoCo or benchmark envs
    core = [ROOT / "vlar_torchrl" / "reasoner.py"]
    for folder in ("prior", "search", "world_models", "values"):
        core += list((ROOT / "vlar_torchrl" / folder).rglob("*.py"))
    for path in core:
        for name in _imports(path):
            root = name.lstrip(".").split(".")[0]
            assert (
                root not in ("metaworld", "mujoco", "envs") and "vlar_torchrl.envs" not in name
            ), f"{path} imports {name}: the reasoner's core must not depend on the benchmark"


def test_cli_help_and_clear_errors(tmp_path):
    run = lambda *a: subprocess.run(  # noqa: E731
        [sys.executable, "-m", "vlar_torchrl.cli", *a], capture_output=True, text=True, cwd=tmp_path
    )
    out = run("--help")
    assert out.returncode == 0 and "collect" in out.stdout and "eval" in out.stdout
    assert "fit-prior" not in out.stdout  # one command fits the prior: `vlar train prior`
    # each command described by its own text, `train` (a Union of subcommands) too
    assert "Train a part" in out.stdout and "Union" not in out.stdout
    bad = run("train", "prior", "--dataset", str(tmp_path / "none"), "--out", str(tmp_path / "p"))
    assert bad.returncode == 2 and "not a LeRobot dataset" in bad.stderr
    bad = run("eval", "--suite", "nosuch", "--out", str(tmp_path / "x"))
    assert bad.returncode == 2 and "unknown task or suite 'nosuch'" in bad.stderr
    (tmp_path / "exists").mkdir()
    bad = run("collect", "--suite", "reach", "--out", str(tmp_path / "exists"))
    assert bad.returncode == 2 and "already exists" in bad.stderr


def test_regular_install_imports_envs_and_trainers(tmp_path):
    wheel_dir, target = tmp_path / "wheel", tmp_path / "site"
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    build = subprocess.run(
        [*pip, "wheel", "--no-deps", "--no-build-isolation", "-w", str(wheel_dir), str(ROOT)],
        capture_output=True,
        text=True,
    )
    assert build.returncode == 0, build.stderr
    (wheel,) = wheel_dir.glob("*.whl")
    install = subprocess.run(
        [*pip, "install", "--no-deps", "--target", str(target), str(wheel)],
        capture_output=True,
        text=True,
    )
    assert install.returncode == 0, install.stderr
    code = (
        "import vlar_torchrl.envs as e, vlar_torchrl.trainers.collect as c;"
        "import vlar_torchrl.search, vlar_torchrl.world_models, vlar_torchrl.values;"
        "import vlar_torchrl.reasoner, vlar_torchrl.prior, vlar_torchrl.trainers.prior;"
        "print(e.__file__); print(c.__file__); print(len(e.all_tasks()))"
    )
    env = {**os.environ, "PYTHONPATH": str(target)}
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    envs_file, trainers_file, n = out.stdout.split()
    assert envs_file.startswith(str(target)) and trainers_file.startswith(str(target))
    assert n == "50"


def test_the_main_classes_are_exported_at_the_top_level_and_imported_lazily():
    import vlar_torchrl

    for name in vlar_torchrl.__all__:
        assert getattr(vlar_torchrl, name) is not None, name
    from vlar_torchrl.search.horizon import HorizonPlanner

    assert vlar_torchrl.HorizonPlanner is HorizonPlanner
    with pytest.raises(AttributeError, match="no attribute 'Nope'"):
        vlar_torchrl.Nope  # noqa: B018
    # importing the package alone imports neither torch nor torchrl
    code = "import sys, vlar_torchrl; print('torch' in sys.modules, 'torchrl' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]
