"""Where the package's data lives: the Panda URDF of example-robot-data and config/."""

import copy
import os
import site
import sys
from functools import lru_cache
from pathlib import Path

PANDA_URDF_RELATIVE = "example-robot-data/robots/panda_description/urdf/panda.urdf"


def cmeel_share_dir() -> Path:
    """The `cmeel.prefix/share` folder that example-robot-data installs into."""
    roots = [*site.getsitepackages(), site.getusersitepackages(), *sys.path]
    for root in roots:
        share = Path(root) / "cmeel.prefix" / "share"
        if (share / PANDA_URDF_RELATIVE).is_file():
            return share
    raise FileNotFoundError(
        "example-robot-data's Panda URDF not found under any site-packages "
        f"(looked for cmeel.prefix/share/{PANDA_URDF_RELATIVE}); install example-robot-data"
    )


def panda_urdf_path() -> Path:
    """Absolute path of the 9-DoF Panda URDF shipped by example-robot-data."""
    return cmeel_share_dir() / PANDA_URDF_RELATIVE


def config_dir() -> Path:
    """The package's config/ folder: the colcon share dir when installed, else the source tree."""
    try:
        from ament_index_python.packages import get_package_share_directory

        share = Path(get_package_share_directory("kecbf_ros")) / "config"
        if share.is_dir():
            return share
    except Exception:  # noqa: BLE001 - not installed with colcon: fall back to the source tree
        pass
    return Path(__file__).resolve().parents[1] / "config"


def read_yaml(path: Path):
    """A YAML file's content, each text parsed once: a sweep checks every case against
    the same config files, then each case reads them again. A copy each call, which the
    caller may change. yaml.YAMLError if not YAML."""
    return copy.deepcopy(_parsed_yaml(Path(path).read_text()))


@lru_cache(maxsize=32)
def _parsed_yaml(text: str):
    import yaml

    return yaml.safe_load(text)


def resolve_urdf(urdf_path: str) -> Path:
    """`""` means the Panda of example-robot-data; otherwise the file must exist."""
    if not urdf_path:
        return panda_urdf_path()
    path = Path(os.path.expanduser(urdf_path))
    if not path.is_file():
        raise FileNotFoundError(f"urdf_path '{urdf_path}' is not a file")
    return path


def resolve_mesh_uri(uri: str) -> Path | None:
    """The file a URDF's ``package://PKG/PATH`` (or ``file://``) URI names: PKG under the
    share folders (example-robot-data's, then the sourced workspaces'); None if none has
    it. What a browser cannot resolve, so ``kecbf view`` serves it."""
    if uri.startswith("file://"):
        path = Path(uri[len("file://"):])
        return path if path.is_file() else None
    if not uri.startswith("package://"):
        return None
    relative = uri[len("package://"):]
    roots = [Path(p) / "share" for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)
             if p]
    try:
        roots.insert(0, cmeel_share_dir())
    except FileNotFoundError:
        pass
    for root in roots:
        path = (root / relative).resolve()
        if root.resolve() in path.parents and path.is_file():  # never outside the share
            return path
    return None
