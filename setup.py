"""Build hook: ship the repository's ``schemas/`` and ``deploy/frames/`` inside the package.

The repository keeps the language-neutral contract at its top level (``schemas/``); an editable
install reads it there. A wheel has no repository around it, so ``build_py`` copies the schemas
to ``rfm_server/schemas/`` and the example frame networks to ``rfm_server/data/``, the fallback
locations that ``rfm_server.protocol.codec.schema_dir`` and ``rfm_server.__main__`` look in.
"""

from pathlib import Path
import shutil

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = Path(__file__).resolve().parent


class BuildPyWithContract(build_py):
    def run(self):
        super().run()
        if self.editable_mode:
            return
        pkg = Path(self.build_lib) / "rfm_server"
        for src, dst, pattern in ((HERE / "schemas", pkg / "schemas", "*.json"),
                                  (HERE / "deploy" / "frames", pkg / "data", "*.toml")):
            dst.mkdir(parents=True, exist_ok=True)
            for f in sorted(src.glob(pattern)):
                shutil.copy2(f, dst / f.name)


setup(cmdclass={"build_py": BuildPyWithContract})
