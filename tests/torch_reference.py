"""PyTorch reference modules for parity tests; the implementation lives in streamvln_jax.convert.reference
(shared with `streamvln-jax parity`)."""

from streamvln_jax.convert.reference import Reference, rel_err

__all__ = ["Reference", "rel_err"]
