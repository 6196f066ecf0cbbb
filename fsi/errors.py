"""Named errors of the FSI solver.

Every solve checks PETSc's converged reason and raises one of these with a one-line message naming what
failed and what was expected; the CLI prints that first line.

- :class:`SolverDivergedError` (RuntimeError): a nonlinear or linear solve did not converge; carries
  ``reason`` (PETSc converged reason, negative), ``iteration`` (Newton iterations done) and ``step``
  (continuation, load or coupling step, or ``None``).
- :class:`MeshError` (ValueError): a geometry or mesh that cannot be built or is not what the solver needs
  (missing physical group, overlapping bodies, a gap too thin to mesh).
- :class:`InvertedElementError` (RuntimeError): a moved or deformed mesh has cells with non-positive
  Jacobian determinant; carries ``num_inverted`` and ``step``.
"""

from __future__ import annotations


class FsiError(Exception):
    """Base class of every named error raised by :mod:`cellmap.fsi`."""


class SolverDivergedError(FsiError, RuntimeError):
    """A solve did not converge.

    Parameters
    ----------
    message : str
        What was solved and why it failed (one line).
    reason : int
        PETSc converged reason (negative on divergence), or 0 when the failure was detected by cellmap
        (for example a non-finite solution or a coupling loop out of iterations).
    iteration : int
        Newton (or coupling) iterations performed before the failure.
    step : int or None
        Continuation, load or coupling step at which it failed.
    """

    def __init__(self, message: str, *, reason: int = 0, iteration: int = 0, step: int | None = None):
        detail = f"(reason {reason}, iteration {iteration}" + ("" if step is None else f", step {step}") + ")"
        super().__init__(f"{message} {detail}")
        self.reason = int(reason)
        self.iteration = int(iteration)
        self.step = step


class MeshError(FsiError, ValueError):
    """A geometry or mesh that cannot be built or lacks what the solver needs."""


class InvertedElementError(FsiError, RuntimeError):
    """A moved or deformed mesh contains inverted cells (Jacobian determinant <= 0).

    Parameters
    ----------
    message : str
        Which mesh was moved and by what (one line).
    num_inverted : int
        Number of cells with non-positive Jacobian determinant.
    step : int or None
        Coupling step at which the inversion was detected.
    """

    def __init__(self, message: str, *, num_inverted: int, step: int | None = None):
        detail = f"({num_inverted} inverted cells" + ("" if step is None else f", step {step}") + ")"
        super().__init__(f"{message} {detail}")
        self.num_inverted = int(num_inverted)
        self.step = step
