"""The native planner kernel, compiled when the package is installed (the rest of the metadata: pyproject.toml).

``comat_core/planning/kernels/build.py`` holds the compile (one library, one code path per CPU level, chosen at
run time); this only hands it setuptools' output path. Where the compile fails (no C compiler), the install goes
on and the planner builds the library on first use, or runs its pure-torch stepper.
"""

import importlib.util
import sys
import sysconfig
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

HERE = Path(__file__).parent


class BuildKernels(build_ext):
    def build_extension(self, ext: Extension) -> None:
        path = HERE / "comat_core" / "planning" / "kernels" / "build.py"
        spec = importlib.util.spec_from_file_location("comat_kernel_build", path)
        assert spec is not None and spec.loader is not None
        build = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(build)
        out = Path(self.get_ext_fullpath(ext.name))
        compiler = (sysconfig.get_config_var("CC") or "cc").split()
        try:
            build.compile_library(compiler, out)
        except (OSError, RuntimeError) as exc:
            print(f"warning: the native planner kernel was not compiled ({exc}); it is built on first use where a "
                  "C compiler is present, else the planner runs in pure torch", file=sys.stderr)


setup(
    ext_modules=[Extension("comat_core.planning.kernels._token_step", sources=[
        "comat_core/planning/kernels/token_step.c", "comat_core/planning/kernels/dispatch.c"])],
    cmdclass={"build_ext": BuildKernels},
)
