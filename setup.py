"""The compiled parts: the rod solver's Newton iteration (backend_sim/_rodkernel.c), the dynamic rods' time
steps, planar and 3-D (backend_sim/_dynkernel.c), and the camera's ray casting (backend_sim/_camkernel.c).
All optional: where no C compiler is found the install still succeeds and backend_sim/rod.py,
rod_dynamics.py, rod_dynamics_3d.py and camera.py run their numpy versions (docs/rod.md, docs/camera.md)."""

import os

from setuptools import Extension, setup

# The camera's loops over a block of rays vectorize only where floating-point operations may be
# computed on both sides of a select (-fno-trapping-math) and sqrtf needs no errno; no -ffast-math:
# the tracer relies on infinities.
FLAGS = {"_rodkernel": ["/O2"] if os.name == "nt" else ["-O2"],
         "_dynkernel": ["/O2"] if os.name == "nt" else ["-O3"],
         "_camkernel": ["/O2"] if os.name == "nt" else ["-O3", "-fno-math-errno", "-fno-trapping-math"]}
setup(ext_modules=[Extension(f"backend_sim.{name}", [f"backend_sim/{name}.c"], optional=True, extra_compile_args=flags,
                             depends=["backend_sim/_buffers.h"])
                   for name, flags in FLAGS.items()])
