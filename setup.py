"""The files an install puts beside the Python packages; everything else is in ``pyproject.toml``.

colcon (``colcon build``, build type ``ament_python`` of ``package.xml``) runs this file; pip runs it through
the setuptools build backend. Both install, under ``<prefix>/share/``: the package marker of the ament
resource index, ``package.xml`` and every file of ``config/`` that the code loads (``system.yaml``, the
feeder and profile tables, the nodes' parameter files in ``config/ros/``), so that an installed node finds
them through ``ament_index_python`` without a checkout (``grid_sim_node.config.find_config_dir``).
"""

from __future__ import annotations

from pathlib import Path

from setuptools import setup
from setuptools.dist import Distribution

PACKAGE = "bess_dist_ctrl"  # the ROS package name of package.xml
HERE = Path(__file__).resolve().parent
# what the code loads; config/tools/ (the scripts that made the data) is not installed
CONFIG_PATTERNS = {"config": ("*.yaml", "*.csv"), "config/ros": ("*.yaml", "*.xml")}


class TextRequiresPython(Distribution):
    """setuptools' Distribution with ``requires-python`` kept as text once pyproject.toml is applied.

    setuptools turns it into a ``SpecifierSet``; colcon reads the configured distribution back with
    ``ast.literal_eval`` of its repr, which a ``SpecifierSet(...)`` breaks ("invalid syntax"; known to
    colcon-python-setup-py, its issues 33 and 56). The text is what the metadata writes anyway.
    """

    def parse_config_files(self, filenames: list[str] | None = None, ignore_option_errors: bool = False) -> None:
        if filenames is None and not Path("pyproject.toml").is_file():
            # colcon build --symlink-install runs this file, linked, in its build directory, where it links
            # setup.py and setup.cfg but not pyproject.toml: read the metadata from the checkout's
            filenames = [*self.find_config_files(), str(HERE / "pyproject.toml")]
        super().parse_config_files(filenames, ignore_option_errors)
        for holder in (self, self.metadata):
            value = getattr(holder, "python_requires", None)
            if value is not None:
                holder.python_requires = str(value)


def config_data_files() -> list[tuple[str, list[str]]]:
    """``(share/<package>/<folder>, [files])`` for each installed folder of ``config/``, paths relative to here."""
    out: list[tuple[str, list[str]]] = []
    for folder, patterns in CONFIG_PATTERNS.items():
        files = sorted(str(p.relative_to(HERE)) for pattern in patterns for p in (HERE / folder).glob(pattern))
        if not files:
            raise FileNotFoundError(f"setup.py: no {patterns} in {HERE / folder}")
        out.append((f"share/{PACKAGE}/{folder}", files))
    return out


setup(
    distclass=TextRequiresPython,
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        *config_data_files(),
    ],
)
