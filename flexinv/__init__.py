"""flexinv: noncausal feedforward for flexible-link robots by model inversion.

The public Python API lives here; the subpackages are ``flexinv.solvers`` (numerics, no
I/O), ``flexinv.schemas`` (documents), ``flexinv.service``, ``flexinv.client`` and
``flexinv.plant_sim``. ``docs/architecture.md`` describes how they fit together.
"""

#: The one version string of the distribution (pyproject.toml reads it from here).
__version__ = "0.2.0"
