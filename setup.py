"""The native kernels of jaxyield, compiled when the package is built (``pip install .``,
``pip install -e .``, ``make venv``) as one C++ extension module, ``jaxyield._native._kernels``,
against the XLA FFI headers that jaxlib ships.  Everything else is in pyproject.toml.

``JAXYIELD_NATIVE=0`` at build time installs the pure-XLA package (no compiler needed);
otherwise a failed build is an install error that carries the compiler's message.
"""

import os

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

SOURCES = ["jaxyield/_native/thermal_queue.cc", "jaxyield/_native/athermal_queue.cc",
           "jaxyield/_native/athermal_rebuild.cc", "jaxyield/_native/struct_solve.cc",
           "jaxyield/_native/module.cc"]
PURE = os.environ.get("JAXYIELD_NATIVE", "1").strip().lower() in ("0", "false", "no", "off")


class build_native(build_ext):
    """build_ext with jaxlib's FFI headers, C++17, and a one-paragraph error on failure."""

    def build_extension(self, ext):
        import jaxlib  # a build requirement (pyproject.toml); only its headers are used

        ext.include_dirs.append(os.path.join(os.path.dirname(os.path.abspath(jaxlib.__file__)), "include"))
        ext.define_macros.append(("JY_JAXLIB_VERSION", f'"{jaxlib.__version__}"'))
        try:
            super().build_extension(ext)
        except Exception as e:  # CompileError, LinkError, a missing compiler: all alike here
            raise SystemExit(
                f"jaxyield: building the native kernel ({', '.join(SOURCES)}) failed: {e}\n"
                "jaxyield needs a C++17 compiler to build it (set CC and CXX to choose one). "
                "To install without it (SGR ageing then runs its XLA yield queue, same physics, "
                "slower on the CPU): JAXYIELD_NATIVE=0 pip install ...") from None


ext_modules = [] if PURE else [
    Extension("jaxyield._native._kernels", SOURCES, depends=["jaxyield/_native/queue_common.h"],
              language="c++", py_limited_api=True,
              define_macros=[("Py_LIMITED_API", "0x030A0000")],
              extra_compile_args=["-O2", "-g0", "-fno-math-errno", "-std=c++17", "-fvisibility=hidden"]),
]

setup(ext_modules=ext_modules, cmdclass={"build_ext": build_native},
      options={} if PURE else {"bdist_wheel": {"py_limited_api": "cp310"}})
