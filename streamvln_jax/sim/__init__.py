"""streamvln_jax.sim"""
