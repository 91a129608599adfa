"""Build step (the project's metadata is in pyproject.toml).

A wheel carries the study's scene and robot configs so that an installed peeropt runs `peeropt demo` and takes
config names on its own. They are copied from configs/ at build time into peeropt/_data/, so configs/ stays the
one source of truth; an editable install reads configs/ directly (peeropt/_resources.py).
"""

from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

CONFIG_KINDS = ("scenes", "robots")


class BuildPyWithConfigs(build_py):
    def run(self):
        super().run()
        if getattr(self, "editable_mode", False):
            return
        root = Path(__file__).resolve().parent
        for kind in CONFIG_KINDS:
            sources = sorted((root / "configs" / kind).glob("*.toml"))
            if not sources:
                raise SystemExit(f"build: no configs/{kind}/*.toml to package (is configs/ in the sdist?)")
            dest = Path(self.build_lib) / "peeropt" / "_data" / kind
            self.mkpath(str(dest))
            for src in sources:
                self.copy_file(str(src), str(dest / src.name))


setup(cmdclass={"build_py": BuildPyWithConfigs})
