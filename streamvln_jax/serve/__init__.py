"""streamvln_jax.serve"""
