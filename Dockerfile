# mpic_fenicsx on the official DOLFINx 0.11 image.
#   docker build -t mpic_fenicsx .
#   docker run --rm mpic_fenicsx                                  # the test suite
#   docker run --rm mpic_fenicsx mpiexec -n 2 python3 demos/swarm_flow.py
FROM ghcr.io/fenics/dolfinx/dolfinx:v0.11.0

WORKDIR /src
COPY . /src
# The image provides DOLFINx, FFCx, basix, UFL, PETSc and MPI: install only this
# package and the demo/test tools, not the PyPI wheel of DOLFINx.
RUN python3 -m pip install --no-cache-dir --no-deps -e . \
 && python3 -m pip install --no-cache-dir scipy cffi pytest matplotlib tqdm pyvista gmsh

ENV PYVISTA_OFF_SCREEN=true MPLBACKEND=Agg
CMD ["sh", "-c", "python3 -m mpi4py -m pytest -q tests && mpiexec -n 2 python3 -m mpi4py -m pytest -q tests"]
