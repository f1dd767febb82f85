"""Whether this process was started by an MPI launcher, from its environment alone.

Read before anything loads MPI, so that a process outside ``mpirun`` / ``srun`` never does
(the server decides from it whether it is a shard, the mock DEM whether it is one DEM rank
of several).
"""

from __future__ import annotations

import os
from collections.abc import Mapping

#: Environment variables that give the number of ranks of an MPI job (Open MPI's mpirun,
#: MPICH / Intel MPI / PMI2, MVAPICH, a Slurm job step); the first one set is used.
WORLD_SIZE_VARIABLES = (
    "OMPI_COMM_WORLD_SIZE",
    "PMI_SIZE",
    "MV2_COMM_WORLD_SIZE",
    "SLURM_STEP_NUM_TASKS",
)


def mpi_world_size(environ: Mapping[str, str] = os.environ) -> int:
    """Ranks of the MPI job this process was started in (1: not started by mpirun/srun).

    Read from the launcher's environment, so that a process outside MPI never loads it.
    """
    for name in WORLD_SIZE_VARIABLES:
        value = environ.get(name, "")
        if value.isdigit():
            return int(value)
    return 1
