"""Builds the one native piece, the slicer's CPU sort (slicetr_jax/sort_kernel.cc), an XLA FFI
kernel. Everything else is in pyproject.toml.

The extension is optional: where it does not compile (no C++ compiler), the install goes on
and slicing sorts with NumPy (slicetr_jax/sort_kernel.py). The FFI headers come with jaxlib,
a build requirement.
"""

import pathlib

import setuptools
from setuptools.command.build_ext import build_ext


class BuildWithFfiHeaders(build_ext):
  def build_extensions(self):
    import jaxlib  # the build environment's (pyproject.toml's build-system requires)

    headers = pathlib.Path(jaxlib.__file__).parent / "include"  # as jax.ffi.include_dir()
    for extension in self.extensions:
      extension.include_dirs.append(str(headers))
    super().build_extensions()


setuptools.setup(
  ext_modules=[
    setuptools.Extension(
      "slicetr_jax._sort_kernel",
      ["slicetr_jax/sort_kernel.cc"],
      language="c++",
      extra_compile_args=["-std=c++17", "-O3"],
      extra_link_args=["-pthread"],
      optional=True,
    )
  ],
  cmdclass={"build_ext": BuildWithFfiHeaders},
)
