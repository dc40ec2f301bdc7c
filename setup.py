"""The one compiled part: the rod solver's Newton iteration (backend_sim/_rodkernel.c). Optional: where no
C compiler is found the install still succeeds and backend_sim/rod.py runs its numpy version (docs/rod.md)."""

from setuptools import Extension, setup

setup(ext_modules=[Extension("backend_sim._rodkernel", ["backend_sim/_rodkernel.c"], optional=True,
                             extra_compile_args=["-O2"] if __import__("os").name != "nt" else ["/O2"])])
