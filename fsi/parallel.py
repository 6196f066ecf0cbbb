"""Failing cleanly under ``mpiexec``.

:func:`find_mpiexec` finds the launcher. A Python exception on one MPI rank ends that rank, while the
others wait in the next collective call for ever. :func:`abort_all_ranks` ends every rank of
``MPI.COMM_WORLD`` instead, with an exit code. It imports nothing: when mpi4py was never loaded the run is
serial and there is nothing to end.
"""

from __future__ import annotations

import sys
import time


def find_mpiexec() -> str | None:
    """The ``mpiexec`` next to the Python interpreter (the MPI the solver wheel ships), else on PATH."""
    import shutil
    from pathlib import Path

    return shutil.which("mpiexec", path=str(Path(sys.executable).parent)) or shutil.which("mpiexec")


def world_size() -> int:
    """Number of processes of ``MPI.COMM_WORLD`` (1 when mpi4py is not loaded)."""
    mpi = sys.modules.get("mpi4py.MPI")
    return 1 if mpi is None else int(mpi.COMM_WORLD.size)


def rank_label() -> str:
    """``" (rank 1 of 2)"`` under mpiexec, else ``""``: which process an error message comes from."""
    mpi = sys.modules.get("mpi4py.MPI")
    if mpi is None or mpi.COMM_WORLD.size == 1:
        return ""
    return f" (rank {mpi.COMM_WORLD.rank} of {mpi.COMM_WORLD.size})"


def abort_all_ranks(exit_code: int) -> None:
    """End every rank with ``exit_code`` when running on more than one; return at once when serial."""
    if world_size() > 1:
        sys.stdout.flush()
        sys.stderr.flush()
        # mpiexec forwards each rank's output asynchronously, and the abort ends its forwarders: give them a
        # moment to pass on the error line just written (once in a while it was lost, and the user with it)
        time.sleep(0.3)
        sys.modules["mpi4py.MPI"].COMM_WORLD.Abort(exit_code)
