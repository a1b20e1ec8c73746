"""The package builds as an ordinary ament_python package and its executables start."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
EXECUTABLES = ("safety_filter", "franka_sim", "impedance_controller", "kecbf")


def test_colcon_build_installs_and_runs(tmp_path):
    colcon = Path(sys.executable).parent / "colcon"
    assert colcon.exists(), "colcon-common-extensions belongs in the venv (make setup)"
    src = tmp_path / "ws" / "src"
    src.mkdir(parents=True)
    # a copy of the package, as a user's workspace would hold it (no build artefacts)
    shutil.copytree(REPO, src / "kecbf_ros", ignore=shutil.ignore_patterns(
        ".venv", ".git", "runs", "build", "install", "log", "*.egg-info", "__pycache__",
        ".pytest_cache", ".hypothesis", ".ruff_cache", "bags"))
    ws = tmp_path / "ws"
    build = subprocess.run([str(colcon), "build", "--event-handlers", "console_direct-"],
                           cwd=ws, capture_output=True, text=True, timeout=600)
    assert build.returncode == 0, build.stdout + build.stderr
    prefix = ws / "install" / "kecbf_ros"
    for exe in EXECUTABLES:
        assert (prefix / "lib" / "kecbf_ros" / exe).is_file(), exe
    share = prefix / "share" / "kecbf_ros"
    assert (share / "package.xml").is_file()
    for cfg in ("filter.yaml", "sim.yaml", "controller.yaml"):
        assert (share / "config" / cfg).is_file()
    assert (ws / "install" / "share" / "ament_index" / "resource_index" / "packages"
            / "kecbf_ros").exists() or (prefix / "share" / "ament_index" / "resource_index"
                                        / "packages" / "kecbf_ros").exists()

    def sourced(command: str) -> subprocess.CompletedProcess:
        return subprocess.run(["bash", "-c", f"source {ws}/install/setup.bash && {command}"],
                              capture_output=True, text=True, timeout=120,
                              env=dict(os.environ), cwd=tmp_path)  # not the source tree

    lib = prefix / "lib" / "kecbf_ros"
    for exe in EXECUTABLES:
        result = sourced(f"{lib / exe} --help")
        assert result.returncode == 0, exe + result.stdout + result.stderr
        assert "usage" in result.stdout.lower()
    # a one-shot start: the filter loads its model and refuses a bad parameter, exit 2
    result = sourced(f"{lib / 'safety_filter'} --ros-args -p gamma:=-1.0")
    assert result.returncode == 2 and "gamma" in result.stderr
    # the installed package (not the source tree) is what runs, and finds its config
    result = sourced(f"{sys.executable} -c 'import kecbf_ros.paths as p; "
                     "import kecbf_ros.ros.filter_node as f, sim_bridge.sim_node as s; "
                     "print(p.__file__); print(f.__file__); print(s.__file__); "
                     "print(p.config_dir())'")
    lines = result.stdout.splitlines()
    assert len(lines) == 4 and all(str(prefix) in line for line in lines[:3]), result
    assert str(share / "config") in lines[3]
    # all of config/ is installed: a robot's description and the sweeps too
    for cfg in ("robots/ur5.yaml", "robots/xarm7.yaml", "sweeps/delay.yaml"):
        assert (share / "config" / cfg).is_file(), cfg
    # and a run on another arm works from the installed package alone
    out = tmp_path / "ur5_run"
    result = sourced(f"{sys.executable} -m kecbf_ros.cli run --robot ur5 --scenario step "
                     f"--duration 0.3 --transport inprocess --no-plots --out {out}")
    assert result.returncode == 0, result.stdout + result.stderr
    assert (out / "summary.json").is_file()
