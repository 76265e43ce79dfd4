"""streamvln_jax.eval"""
