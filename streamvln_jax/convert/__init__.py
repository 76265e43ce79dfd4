"""streamvln_jax.convert"""
