"""ament_python package kecbf_ros (also installable with pip for the venv workflow)."""

from pathlib import Path

from setuptools import Extension, find_packages, setup

try:  # _loops calls numpy's own dot (its C API): the bits of ndarray.dot
    import numpy

    NUMPY_INCLUDE = [numpy.get_include()]
except ImportError:  # a build without numpy (isolated): _loops, optional, is then not built
    NUMPY_INCLUDE = []

PACKAGE = "kecbf_ros"


def config_files() -> list[tuple[str, list[str]]]:
    """Every file of config/, its folders kept (robots/, sweeps/), under share/."""
    folders: dict[str, list[str]] = {}
    for path in sorted(Path("config").rglob("*")):
        if path.is_file():
            folders.setdefault(str(path.parent), []).append(str(path))
    return [(f"share/{PACKAGE}/{folder}", files) for folder, files in folders.items()]


# the solvers' inner loops and the sim's per-step arithmetic compiled (their Python, the
# reference, runs where no C compiler is: optional); no fused multiply-adds, so that an
# elementwise operation rounds as numpy's does whatever CFLAGS asks of the target; both
# share core/_buffers.h, their Python glue
FLAGS = ["-O2", "-std=c99", "-ffp-contract=off"]
SHARED = {"include_dirs": [f"{PACKAGE}/core"], "depends": [f"{PACKAGE}/core/_buffers.h"],
          "extra_compile_args": FLAGS, "optional": True}
LOOPS = Extension(f"{PACKAGE}.core._loops", [f"{PACKAGE}/core/_loops.c"],
                  **{**SHARED, "include_dirs": [*SHARED["include_dirs"], *NUMPY_INCLUDE]})
FCI_LOOPS = Extension("sim_bridge._fci_loops", ["sim_bridge/_fci_loops.c"], **SHARED)


setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=[PACKAGE, f"{PACKAGE}.*", "sim_bridge"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        *config_files(),
    ],
    ext_modules=[LOOPS, FCI_LOOPS],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="kecbf_ros developers",
    maintainer_email="kecbf@example.org",
    description="Kinetic-energy CBF safety filter for torque-controlled arms",
    license="BSD-3-Clause",
    entry_points={
        "console_scripts": [
            "safety_filter = kecbf_ros.ros.filter_node:main",
            "impedance_controller = kecbf_ros.ros.controller_node:main",
            "franka_sim = sim_bridge.sim_node:main",
            "kecbf = kecbf_ros.cli:main",
        ],
    },
)
