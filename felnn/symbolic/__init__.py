"""A linear-in-parameters subsystem basis for any revolute serial arm, derived symbolically.

- :mod:`~felnn.symbolic.derivation`: the symbolic Newton-Euler recursion and the
  merging of its terms into subsystems (plain data, no torch).
- :mod:`~felnn.symbolic.codegen`: the derivation as a generated module, and its cache.
- :mod:`~felnn.symbolic.basis`: :func:`symbolic_basis` and :class:`SymbolicBasis`.

The weights of the exact inverse model are ground truth and live on the plant side
(:func:`felnn.plant.symbolic_true_weights`).
"""

from felnn.symbolic.basis import SymbolicBasis, symbolic_basis
from felnn.symbolic.derivation import KINDS, SNAP, Derivation, derive, lumped_parameters

__all__ = ["KINDS", "SNAP", "Derivation", "SymbolicBasis", "derive", "lumped_parameters", "symbolic_basis"]
